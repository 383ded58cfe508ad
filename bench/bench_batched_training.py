"""Retrains of R runs of a sweep: one trainer per run, against all R x E members in one trainer.

    python bench/bench_batched_training.py [--runs 1,3,9,27] [--epochs 20] [--fits 5] [--threads 1]

Each run has its own 100-point buffer (as a replay run does at capacity) and an E = 10 ensemble of
2x32 nets, batch 16, a fixed number of epochs per retrain (patience off, so that both paths do the
same arithmetic). The per-run path is today's: R trainers, one after another. The batched path is
one trainer of R x E members, each member given its own run's points (``Trainer.fit`` with x [R*E,
N, in]). The first measurement for the batched sweep engine (issue 14): how much of a retrain's
time is kernel launches that R runs can share.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from dynamics.learned.nn import stack_from  # noqa: E402
from dynamics.learned.training import Trainer, _Chunk, _Home  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="1,3,9,27", help="comma list of R")
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--fits", type=int, default=5, help="retrains timed per configuration")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="runs/bench/batched_training.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    E, N = args.members, args.points
    stack = stack_from(6, 3, (32, 32))
    rows = []
    print(f"E = {E}, {N} points per run, batch 16, {args.epochs} epochs per retrain, {args.threads} thread(s)")
    print(f"  {'R':>3}  {'per-run s/retrain':>18}  {'batched s/retrain':>18}  {'speed-up':>8}")
    for R in (int(r) for r in args.runs.split(",")):
        g = torch.Generator().manual_seed(R)
        xs, ys = torch.randn(R, N, 6, generator=g), torch.randn(R, N, 3, generator=g)
        singles = [Trainer(stack, E, torch.Generator().manual_seed(r), 1e-3) for r in range(R)]
        batched = Trainer(stack, R * E, torch.Generator().manual_seed(0), 1e-3)
        bx = xs.repeat_interleave(E, 0).contiguous()  # member r*E + j trains on run r's points
        by = ys.repeat_interleave(E, 0).contiguous()
        kw = {"batch_size": 16, "max_epochs": args.epochs, "patience": args.epochs + 1}
        for tr, x, y in zip(singles, xs, ys):  # warm-up (first-call allocations)
            tr.fit(x, y, **kw)
        batched.fit(bx, by, **kw)
        t0 = time.perf_counter()
        for _ in range(args.fits):
            for tr, x, y in zip(singles, xs, ys):
                tr.fit(x, y, **kw)
        per_run = (time.perf_counter() - t0) / args.fits
        t0 = time.perf_counter()
        for _ in range(args.fits):
            batched.fit(bx, by, **kw)
        one = (time.perf_counter() - t0) / args.fits
        rows.append({"runs": R, "per_run_s": per_run, "batched_s": one, "speedup": per_run / one})
        print(f"  {R:>3}  {per_run:18.4f}  {one:18.4f}  {per_run / one:7.2f}x")
    # one mini-batch step (forward, backward, Adam) of the sweep engine's chunk, by members in the chunk
    print(f"\n  one step of the engine's chunk (batch 16), {args.threads} thread(s)")
    print(f"  {'members':>7}  {'ms/step':>8}  {'us per member':>13}")
    steps = []
    for R in (1, 2, 4, 6, 12, 27):
        trs = [Trainer(stack, E, torch.Generator().manual_seed(r), 1e-3) for r in range(R)]
        home = _Home(trs)
        for r, t in enumerate(trs):
            home.load(r, t)
        c = _Chunk(home, torch.arange(R * E))
        step = stack.residual_step(c.params, c.grads, None)
        x, y, d = torch.randn(c.size, 16, 6), torch.randn(c.size, 16, 3), torch.empty(c.size, 16, 3)
        lr = torch.full((c.size,), 1e-3)
        lr[0] = 2e-3  # step sizes per member (the bias corrections not yet saturated)
        for _ in range(20):
            step(x, y, d, 0.1)
            c.adam_step(lr, 1e-7)
        t0 = time.perf_counter()
        for _ in range(300):
            step(x, y, d, 0.1)
            c.adam_step(lr, 1e-7)
        dt = (time.perf_counter() - t0) / 300
        steps.append({"members": c.size, "ms_per_step": dt * 1e3, "us_per_member": dt / c.size * 1e6})
        print(f"  {c.size:>7}  {dt * 1e3:8.3f}  {dt / c.size * 1e6:13.2f}")
    meta = {"members": E, "points": N, "epochs": args.epochs, "threads": args.threads, "torch": torch.__version__}
    record = {"rows": rows, "chunk_steps": steps, "config": meta, "machine": platform.platform()}
    write_record(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
