"""A replay sweep several ways in one run: every run alone (the per-run path, ``auv replay --batch 1``),
runs of one model configuration stepped together (the batched engine, the default), and the fused
engine (``--engine fused``: each retrain one compiled C call; its runs always go alone).

    python bench/bench_sweep.py --data ../shared/data/dagon_dataset.csv [--strategies all]
        [--seeds 0,1,2] [--limit 500] [--workers 2] [--paths per-run,batched,fused] [--reverse]

Every path runs the same runs on the same pool size, one torch thread per worker process. The
script reports the wall times, the throughput in runs per minute, each path's ratio to the per-run
path and the largest relative difference of a run's cumulative MSE from the per-run path's, and whose (zero
for the batched engine, which is bit-equal: tests/test_lockstep.py; float32 rounding grown over the
stream for the fused one). The machine's speed drifts, so the paths run back to back and
``--reverse`` runs them in the opposite order. The JSON record keeps every run's own time
(``run_wall_s``).
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from experiments.replay import sweep  # noqa: E402
from experiments.replay_cmd import ReplayConfig, build_specs  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--strategies", default="fifo,firo,riro,threshold,reservoir,adaptive-threshold")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--limit", type=int, default=500, help="stream points per run (0: the whole stream)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--paths", default="per-run,batched", help="of per-run, batched, fused")
    ap.add_argument("--reverse", action="store_true", help="run the paths in the opposite order")
    ap.add_argument("--out", default="runs/bench/sweep.json")
    args = ap.parse_args(argv)
    strategies = tuple(args.strategies.split(","))
    cfg = ReplayConfig(
        data=args.data,
        strategy=strategies,
        seeds=tuple(int(s) for s in args.seeds.split(",")),
        limit=args.limit or None,
    )
    known = {"per-run": ("torch", 1), "batched": ("torch", None), "fused": ("fused", None)}
    paths = [x for x in args.paths.split(",") if x]
    if "per-run" not in paths or any(x not in known for x in paths):
        raise SystemExit(f"--paths: per-run and any of {', '.join(known)}, got {args.paths!r}")
    order = list(reversed(paths)) if args.reverse else paths
    walls, summaries = {}, {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        for name in order:
            engine, batch = known[name]
            specs = build_specs(replace(cfg, engine=engine))
            t0 = time.perf_counter()
            res = sweep(specs, tmp / name, workers=args.workers, show_progress=False, batch=batch)
            walls[name] = time.perf_counter() - t0
            if res.failed:
                raise SystemExit(f"{name}: runs failed: {res.failed}")
            summaries[name] = [res.summaries[sp.key] for sp in specs]  # build_specs' order: run by run
            keys = [sp.key for sp in specs]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def figure(s: dict) -> float:  # the Offline bound has no cumulative MSE: its final MSE
        return s["cumulative_mse"] if s["cumulative_mse"] is not None else s["final_mse"]

    base = summaries["per-run"]
    diffs = {
        name: [abs(figure(mine) - figure(s)) / abs(figure(s)) for mine, s in zip(summaries[name], base)]
        for name in paths
    }
    worst = {name: max(d) for name, d in diffs.items()}
    worst_run = {name: keys[max(range(len(d)), key=d.__getitem__)] for name, d in diffs.items()}
    n = len(base)
    print(
        f"{n} runs ({', '.join(strategies)}; seeds {args.seeds}; {args.limit or 'all'} points), {args.workers} workers"
    )
    print(f"  {'path':<13}  {'wall s':>8}  {'runs/min':>9}  {'vs per-run':>10}  {'max rel. diff':>13}  its run")
    for name in paths:
        ratio = walls["per-run"] / walls[name]
        print(
            f"  {name:<13}  {walls[name]:8.1f}  {60 * n / walls[name]:9.2f}  {ratio:9.2f}x  {worst[name]:13.1e}"
            f"  {worst_run[name] if worst[name] > 0 else '-'}"
        )
    record = {
        "runs": n,
        "strategies": strategies,
        "seeds": args.seeds,
        "limit": args.limit,
        "workers": args.workers,
        "order": order,
        "wall_s": walls,
        "speedup": {name: walls["per-run"] / walls[name] for name in paths},
        "max_rel_diff_cumulative_mse": worst,
        "max_rel_diff_run": worst_run,
        "run_wall_s": {name: {k: summ["wall_s"] for k, summ in zip(keys, summaries[name])} for name in paths},
        "machine": platform.platform(),
    }
    write_record(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
