"""A replay sweep two ways in one run: every run alone (the per-run path, ``auv replay --batch 1``)
against runs of one model configuration stepped together (the batched engine, the default).

    python bench/bench_sweep.py --data ../shared/data/dagon_dataset.csv [--strategies all]
        [--seeds 0,1,2] [--limit 500] [--workers 2] [--order batched-first]

Both paths run the same runs on the same pool size, one torch thread per worker process; the
script checks that every run's cumulative MSE agrees (the engine is bit-equal: tests/test_lockstep.py)
and reports the wall times, the throughput in runs per minute and their ratio. The machine's speed
drifts, so the two paths run back to back and ``--order`` swaps which goes first.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.replay import sweep  # noqa: E402
from experiments.replay_cmd import ReplayConfig, build_specs  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--strategies", default="fifo,firo,riro,threshold,reservoir,adaptive-threshold")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--limit", type=int, default=500, help="stream points per run (0: the whole stream)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--order", choices=("per-run-first", "batched-first"), default="per-run-first")
    ap.add_argument("--out", default="runs/bench/sweep.json")
    args = ap.parse_args(argv)
    strategies = tuple(args.strategies.split(","))
    cfg = ReplayConfig(
        data=args.data,
        strategy=strategies,
        seeds=tuple(int(s) for s in args.seeds.split(",")),
        limit=args.limit or None,
    )
    specs = build_specs(cfg)
    paths = {"per-run": 1, "batched": None}
    order = list(paths) if args.order == "per-run-first" else list(reversed(paths))
    walls, summaries = {}, {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        for name in order:
            t0 = time.perf_counter()
            res = sweep(specs, tmp / name, workers=args.workers, show_progress=False, batch=paths[name])
            walls[name] = time.perf_counter() - t0
            if res.failed:
                raise SystemExit(f"{name}: runs failed: {res.failed}")
            summaries[name] = res.summaries
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def figure(s: dict) -> float:  # the Offline bound has no cumulative MSE: its final MSE
        return s["cumulative_mse"] if s["cumulative_mse"] is not None else s["final_mse"]

    worst = max(
        abs(figure(summaries["batched"][k]) - figure(s)) / abs(figure(s)) for k, s in summaries["per-run"].items()
    )
    n = len(specs)
    print(
        f"{n} runs ({', '.join(strategies)}; seeds {args.seeds}; {args.limit or 'all'} points), {args.workers} workers"
    )
    print(f"  {'path':<8}  {'wall s':>8}  {'runs/min':>9}")
    for name in paths:
        print(f"  {name:<8}  {walls[name]:8.1f}  {60 * n / walls[name]:9.2f}")
    ratio = walls["per-run"] / walls["batched"]
    print(f"  batched throughput / per-run: {ratio:.2f}x; largest relative difference in cumulative MSE {worst:.1e}")
    p = Path(args.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "runs": n,
        "strategies": strategies,
        "seeds": args.seeds,
        "limit": args.limit,
        "workers": args.workers,
        "order": args.order,
        "wall_s": walls,
        "speedup": ratio,
        "max_rel_diff_cumulative_mse": worst,
        "machine": platform.platform(),
    }
    p.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
