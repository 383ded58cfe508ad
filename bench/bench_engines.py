"""The default commands on this version against an earlier one's engines, in one run.

    python bench/bench_engines.py [--baseline REV] [--jobs table,track,benchmark-tune,benchmark-test]
        [--limit N] [--reverse] [--out runs/bench/engines.json]

REV (default ``d638d97``, the last version with the torch and fused engines side by side) is checked out
into a temporary git worktree, and each job runs there on each of ``--base-engines`` (default: its
default torch engine, then ``--engine fused``), then here with no flags (``auto``: the C engine where
it builds). Jobs:

- ``table``: ``auv replay --strategy all --seeds 0,1,2`` (the 27-run table; ``--limit`` shortens it);
- ``track``: ``auv track`` (the main job, 300 s simulated);
- ``benchmark-tune``, ``benchmark-test``: ``auv benchmark --split tune|test`` (only this version and the
  baseline's fused engine: the baseline's torch engine takes over an hour a split).

Every command runs in its own process, on the same two cores, one after the other (``--reverse``
runs this version first). The record holds each command's wall time, its ratio to the baseline's, and
the figures that say whether the results moved: per strategy the mean cumulative MSE over seeds, the
track's RMSE, the benchmark's mean ratio to the oracle per row.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.record import write_record  # noqa: E402

JOBS = {
    "table": ["replay", "--strategy", "all", "--seeds", "0,1,2", "--no-progress"],
    "track": ["track", "--no-progress"],
    "benchmark-tune": ["benchmark", "--split", "tune", "--no-progress"],
    "benchmark-test": ["benchmark", "--split", "test", "--no-progress"],
}


def auv(root: Path, args: list[str], out: Path) -> float:
    """``auv ARGS --out OUT`` with the code under ``root``; its wall seconds."""
    code = f"import sys; sys.path.insert(0, {str(root)!r}); from experiments.cli import main; sys.exit(main())"
    print(f"+ [{root.name}] auv {' '.join(args)}", flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *args, "--out", str(out)], check=True, cwd=root)
    return time.perf_counter() - t0


def figures(job: str, out: Path) -> dict:
    """What says whether a job's results moved."""
    if job == "table":
        by: dict[str, list[float]] = {}
        for p in sorted(out.glob("ensemble/*/seed*/summary.json")):
            s = json.loads(p.read_text())
            key = "min_mse" if p.parts[-3] == "offline" else "cumulative_mse"
            by.setdefault(p.parts[-3], []).append(s[key])
        return {k: sum(v) / len(v) for k, v in by.items()}
    if job == "track":
        s = json.loads((out / "summary.json").read_text())
        return {k: s[k] for k in ("rmse_total", "estimate_rmse_total", "realtime_factor", "wall_s")}
    s = json.loads((out / "summary.json").read_text())
    return {r["row"]: r["ratio_best_mean"] for r in s["rows"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="d638d97", help="the git revision to compare with")
    ap.add_argument("--jobs", default="table,track", help=f"of {', '.join(JOBS)}")
    ap.add_argument("--limit", type=int, default=None, help="table: stream points per run (default: all)")
    ap.add_argument("--reverse", action="store_true", help="this version first")
    ap.add_argument(
        "--base-engines",
        default="torch,fused",
        help="the baseline's engines, each run with --engine NAME ('torch' is its default; '': one run, no flag)",
    )
    ap.add_argument("--out", default="runs/bench/engines.json")
    a = ap.parse_args(argv)
    jobs = [j for j in a.jobs.split(",") if j]
    unknown = sorted(set(jobs) - set(JOBS))
    if unknown:
        raise SystemExit(f"--jobs: unknown {', '.join(unknown)} (known: {', '.join(JOBS)})")
    tmp = Path(tempfile.mkdtemp(prefix="bench_engines_"))
    base = tmp / "baseline"
    subprocess.run(["git", "worktree", "add", "--detach", str(base), a.baseline], cwd=ROOT, check=True)
    record: dict = {"baseline": a.baseline, "machine": platform.processor() or platform.machine(), "jobs": {}}
    try:
        for job in jobs:
            args = list(JOBS[job])
            if job == "table" and a.limit:
                args += ["--limit", str(a.limit)]
            paths = [("this", ROOT, [])]
            engines = [e for e in a.base_engines.split(",") if e] or [None]
            for e in engines:
                if e == "torch" and job.startswith("benchmark"):
                    continue  # over an hour a split
                flags = [] if e in (None, "torch") else ["--engine", e]
                paths.append(("baseline" if e is None else f"baseline {e}", base, flags))
            if not a.reverse:
                paths = paths[1:] + paths[:1]
            res: dict = {"wall_s": {}, "figures": {}}
            for name, root, extra in paths:
                out = tmp / job / name.replace(" ", "-")
                res["wall_s"][name] = auv(root, args + extra, out)
                res["figures"][name] = figures(job, out)
            res["ratio"] = {k: v / res["wall_s"]["this"] for k, v in res["wall_s"].items() if k != "this"}
            record["jobs"][job] = res
            walls = ", ".join(f"{k} {v:.1f} s" for k, v in res["wall_s"].items())
            ratios = ", ".join(f"{k} / this {v:.2f}x" for k, v in res["ratio"].items())
            print(f"{job}: {walls}; {ratios}", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    write_record(a.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
