"""The false-alarm and detection rates of tests/test_golden.py's check of runs that learn.

Runs each learning golden configuration (the replay, ``auv track`` linear none/physics/auto and mppi
none, ``auv estimate``'s learned filter) on fresh seeds, disjoint from the golden's (100 on), keeps
every run's figures, then resamples: a "golden" subset and a disjoint "fresh" subset, each of the
golden test's seed count, are drawn from the pool (as another machine's runs part like other seeds),
and the check of ``tests/stats.py`` (``median_ratio_fails``) is applied to (golden, fresh) -- the
false-alarm rate -- and to (golden, 1.2 x fresh) -- the detection rate of a 20% regression.

    python bench/golden_false_alarm.py run --config all --out runs/golden_fa   # the runs (~21 min, one core)
    python bench/golden_false_alarm.py run --config mppi-none --out runs/golden_fa  # one configuration
    python bench/golden_false_alarm.py report runs/golden_fa --draws 4000      # the rates, report.json

``run`` writes one JSON per configuration (per-seed figures) into the folder; ``report`` reads them
all and writes ``report.json`` there (and prints a table).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from tests import test_golden as g  # noqa: E402
from tests.stats import median_ratio_fails, median_tolerance  # noqa: E402

torch.set_num_threads(1)

TRACK = {f"{c}-{p}": (c, p) for c, p in g.TRACK_LEARNING}
CONFIGS = ("replay", *TRACK, "estimate")
POOL = {"replay": 40, "estimate": 12, "linear-none": 20, "mppi-none": 20, "linear-physics": 8, "linear-auto": 8}
FIRST_SEED = 100


def run_config(name: str, seeds: list[int], tmp: Path) -> dict[str, list[float]]:
    """Per-seed figures of one golden configuration on ``seeds`` (the golden test's own runner)."""
    if name == "replay":
        return g.replay_figures(tmp, g.dagon_path(), seeds)
    if name == "estimate":
        return g.estimate_figures(tmp, seeds)["learned"]
    controller, prior = TRACK[name]
    return g.track_figures(tmp, controller, prior, seeds)


def cmd_run(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = CONFIGS if args.config == "all" else args.config.split(",")
    for name in names:
        n = args.seeds or POOL[name]
        seeds = list(range(FIRST_SEED, FIRST_SEED + n))
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            figs = run_config(name, seeds, Path(tmp))
        wall = time.perf_counter() - t0
        (out / f"{name}.json").write_text(json.dumps({"config": name, "seeds": seeds, "wall_s": wall, "figures": figs}))
        print(f"{name}: {len(seeds)} seeds in {wall:.0f} s", flush=True)


def rates(values: list[float], n: int, ratio: float, draws: int, rng) -> tuple[float, float, float]:
    """(false-alarm rate, 1.2x detection rate, median tolerance) of the check on disjoint subsets of
    ``n`` from ``values``."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2 * n:
        raise ValueError(f"a pool of {len(v)} seeds cannot give two disjoint subsets of {n}")
    fa = det = 0
    tols = []
    for _ in range(draws):
        idx = rng.permutation(len(v))
        a, b = v[idx[:n]], v[idx[n : 2 * n]]
        fa += median_ratio_fails(a, b, ratio)
        det += median_ratio_fails(a, 1.2 * b, ratio)
        tols.append(median_tolerance(a, b, ratio))
    return fa / draws, det / draws, float(np.median(tols))


def cmd_report(args) -> None:
    folder = Path(args.folder)
    rng = np.random.default_rng(0)
    report = {}
    for path in sorted(folder.glob("*.json")):
        if path.name == "report.json":
            continue
        data = json.loads(path.read_text())
        name = data["config"]
        n = g.SEEDS[name]
        for k, values in data["figures"].items():
            v = np.asarray(values, dtype=float)
            cv = float(v.std(ddof=1) / v.mean()) if v.mean() else float("nan")
            row = {"seeds_in_test": n, "pool": len(v), "median": float(np.median(v)), "cv": cv}
            if 2 * n <= len(v):
                row["false_alarm"], row["detect_1.2x"], row["tolerance"] = rates(
                    values, n, g.MEDIAN_RATIO, args.draws, rng
                )
            else:  # a pool too small for two disjoint subsets: overlapping draws, marked
                row["note"] = "pool < 2x the test's seeds"
            report[f"{name}: {k}"] = row
    (folder / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"{'figure':48s} {'n':>3s} {'pool':>4s} {'cv':>6s} {'tol':>6s} {'false alarm':>11s} {'detect 1.2x':>11s}")
    for k, r in report.items():
        fa, det = r.get("false_alarm", float("nan")), r.get("detect_1.2x", float("nan"))
        tol = r.get("tolerance", float("nan"))
        print(f"{k:48s} {r['seeds_in_test']:3d} {r['pool']:4d} {r['cv']:6.3f} {tol:6.3f} {fa:11.4f} {det:11.4f}")


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--config", default="all", help=f"all or a comma list of {', '.join(CONFIGS)}")
    r.add_argument("--seeds", type=int, default=0, help="fresh seeds per configuration (default: POOL's)")
    r.add_argument("--out", default="runs/golden_fa")
    r.set_defaults(func=cmd_run)
    q = sub.add_parser("report")
    q.add_argument("folder", nargs="?", default="runs/golden_fa")
    q.add_argument("--draws", type=int, default=4000)
    q.set_defaults(func=cmd_report)
    return p.parse_args(argv)


if __name__ == "__main__":
    a = parse()
    a.func(a)
