"""The closed-loop benchmark's suite on both training engines in one run: ``auv benchmark`` with
``--engine torch`` (the default) and ``--engine fused`` (each retrain of the loop's anchored
learner one compiled C call), the same cases, rows and pool size.

    python bench/bench_closed_loop.py [--split test] [--quick] [--workers 2] [--reverse]
        [--out runs/bench/closed_loop.json] [-- more auv benchmark options]

Every run of the suite trains a learner (the learned rows plan on it; every row's filter,
ukf-learned-q, takes its process noise from it). The script reports each engine's wall time, their
ratio, and how far the fused engine's figures are from the torch engine's, run by run: a closed loop
that learns online is chaotic (tests/test_golden.py), so a last-bit difference in a retrain moves
its RMSE by percents, as another seed would; the median and the largest relative difference of each
run's tracking RMSE and estimate RMSE are given. The machine's speed drifts, so the engines run back
to back and ``--reverse`` runs them in the opposite order.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from experiments.cli import main as auv  # noqa: E402

FIGURES = ("rmse_total", "estimate_rmse_total")


def summaries(root: Path) -> dict[str, dict]:
    """Each run's summary (under ``root``/<split>/, where auv benchmark writes them), by its folder."""
    return {str(p.parent.relative_to(root)): json.loads(p.read_text()) for p in sorted(root.rglob("*/summary.json"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="test", choices=("tune", "test"))
    ap.add_argument("--quick", action="store_true", help="auv benchmark --quick (4 cases x 7 rows)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reverse", action="store_true", help="fused first")
    ap.add_argument("--out", default="runs/bench/closed_loop.json")
    args, extra = ap.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    engines = ["fused", "torch"] if args.reverse else ["torch", "fused"]
    walls: dict[str, float] = {}
    got: dict[str, dict[str, dict]] = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_closed_loop_"))
    try:
        for engine in engines:
            cmd = ["benchmark", "--split", args.split, "--engine", engine, "--workers", str(args.workers)]
            cmd += ["--out", str(tmp / engine), "--no-progress", *(["--quick"] if args.quick else []), *extra]
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = auv(cmd)
            walls[engine] = time.perf_counter() - t0
            if rc != 0:
                raise SystemExit(f"auv {' '.join(cmd)}: exit {rc}")
            got[engine] = summaries(tmp / engine / args.split)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    runs = sorted(set(got["torch"]) & set(got["fused"]))
    if not runs or len(runs) != len(got["torch"]):
        raise SystemExit(f"the engines wrote different runs: {len(got['torch'])} and {len(got['fused'])}")
    diffs = {k: [abs(got["fused"][r][k] - got["torch"][r][k]) / abs(got["torch"][r][k]) for r in runs] for k in FIGURES}
    ratio = walls["torch"] / walls["fused"]
    quick = " --quick" if args.quick else ""
    print(f"auv benchmark --split {args.split}{quick}: {len(runs)} runs, {args.workers} workers")
    print(f"  {'engine':<6}  {'wall s':>8}")
    for e in ("torch", "fused"):
        print(f"  {e:<6}  {walls[e]:8.1f}")
    print(f"  fused vs torch: {ratio:.2f}x")
    for k in FIGURES:
        med, top = statistics.median(diffs[k]), max(diffs[k])
        print(f"  {k}: fused vs torch, relative difference median {med:.1%}, largest {top:.1%}")
    record = {
        "split": args.split,
        "quick": args.quick,
        "extra": extra,
        "runs": len(runs),
        "workers": args.workers,
        "order": engines,
        "wall_s": walls,
        "speedup": ratio,
        "rel_diff": {k: {"median": statistics.median(v), "max": max(v)} for k, v in diffs.items()},
        "machine": platform.platform(),
    }
    write_record(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
