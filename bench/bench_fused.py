"""The fused engine against the torch engine, fit by fit, in one run: ``Trainer.fit`` of a 10-member
ensemble on 100 points (the replay buffer) for the architectures and batch sizes of the presets and
of the paper's search, warm-started three times, one torch thread.

    python bench/bench_fused.py [--repeats 3] [--out runs/bench/fused.json] [--against OLD.c]

Reports each engine's time per member-step (a fit's time over the steps its members took, the best
of ``--repeats``: early stopping may end the engines' fits an epoch apart), their ratio, and the
largest weight difference after the fits (float32 rounding grown over the epochs).

``--against OLD.c`` also times another version of the C epoch (e.g. ``git show
ffdfa08:dynamics/learned/_fused.c > /tmp/old.c``), compiled alike, against this one: the same epochs
from the same start and draws, one after the other, the best of ``--repeats``; and says whether the
two give the same bits.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from dynamics.learned import fused  # noqa: E402
from dynamics.learned.nn import stack_from  # noqa: E402
from dynamics.learned.training import Trainer  # noqa: E402

CASES = [  # (hidden, batch size, points): the presets, then corners of the paper's search space, then Offline
    ((32, 32), 16, 100),
    ((16, 16), 16, 100),
    ((8,), 16, 100),
    ((64, 64), 1, 100),
    ((8,), 1, 100),
    ((16, 16, 16), 4, 100),
    ((64, 64, 64, 64), 2, 100),
    ((64, 64, 64), 32, 3000),
]


def fits(engine: str, hidden, bs: int, n: int) -> tuple[float, int, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 6, generator=g)
    y = torch.tanh(x[:, :3]) + 0.05 * torch.randn(n, 3, generator=g)
    t = Trainer(stack_from(6, 3, hidden), 10, torch.Generator().manual_seed(1), 1e-3, engine=engine)
    t.fit(x, y, bs, 1, 3)  # warm-up (the fused library is loaded)
    s0 = float(t.steps.sum())
    t0 = time.perf_counter()
    for _ in range(3):
        t.fit(x, y, bs, 20 if n <= 1000 else 3, 3)
    return (time.perf_counter() - t0) / 3, int(float(t.steps.sum()) - s0), t.theta.clone()


def epochs(lib, hidden, bs: int, n: int, count: int) -> tuple[float, torch.Tensor]:
    """Seconds per member-step of ``count`` epochs of a 10-member ensemble through ``lib``'s C epoch
    (every member training), and the weights after them."""
    dims, e = [6, *hidden, 3], 10
    g = torch.Generator().manual_seed(0)
    theta = stack_from(6, 3, hidden).init(torch.Generator().manual_seed(1), e)
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    x = torch.randn(n, 6, generator=g)
    y = torch.tanh(x[:, :3]) + 0.05 * torch.randn(n, 3, generator=g)
    steps = torch.zeros(e, dtype=torch.float64)
    run = fused.Epochs(dims, e, theta, m, v, x, y, bs, steps, 1e-3, (0.9, 0.999), 1e-7, lib=lib)
    keys = [torch.rand(e, n, generator=g) for _ in range(count)]
    active = torch.ones(e, dtype=torch.bool)
    batches = -(-n // bs)
    t0 = time.perf_counter()
    for k in keys:
        run(k, active)
        steps += batches
    return (time.perf_counter() - t0) / (count * e * batches), theta


def against(source: str, repeats: int) -> list[dict]:
    """The C epoch of ``source`` against this one's, case by case."""
    with tempfile.TemporaryDirectory() as tmp:
        fused.compile_library(Path(source), Path(tmp) / "other.so")
        other = fused.open_library(Path(tmp) / "other.so")
        here = fused.load()
        print(f"\n  the C epoch of {source} against this one's (µs per member-step)")
        print(f"  {'hidden':<14} {'batch':>5} {'points':>6}  {'other':>9}  {'this':>9}  {'ratio':>6}  bits")
        rows = []
        for hidden, bs, n in CASES:
            count = max(3, 20000 // n)
            best = {"other": float("inf"), "this": float("inf")}
            thetas = {}
            for _ in range(repeats):  # alternating, so that drifts of the machine's speed hit both
                for name, lib in (("other", other), ("this", here)):
                    dt, thetas[name] = epochs(lib, hidden, bs, n, count)
                    best[name] = min(best[name], dt)
            same = bool(torch.equal(thetas["other"], thetas["this"]))
            name = "x".join(map(str, hidden))
            ratio = best["other"] / best["this"]
            print(
                f"  {name:<14} {bs:>5} {n:>6}  {best['other'] * 1e6:9.2f}  {best['this'] * 1e6:9.2f}  {ratio:5.2f}x"
                f"  {'same' if same else 'differ'}"
            )
            rows.append(
                {"hidden": hidden, "batch_size": bs, "points": n, "other_s_per_step": best["other"]}
                | {"this_s_per_step": best["this"], "ratio": ratio, "same_bits": same}
            )
        del other
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/bench/fused.json")
    ap.add_argument("--against", metavar="OLD.c", help="another version of _fused.c to time against this one")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    head = f"  {'hidden':<14} {'batch':>5} {'points':>6}  {'torch us':>9}  {'fused us':>9}  {'ratio':>6}"
    print(head + f"  {'max |dθ|':>9}")
    for hidden, bs, n in CASES:
        best = {}
        for engine in ("torch", "fused"):
            runs = [fits(engine, hidden, bs, n) for _ in range(args.repeats)]
            best[engine] = min(runs, key=lambda r: r[0] / r[1])
        (ft, st, th_t), (ff, sf, th_f) = best["torch"], best["fused"]
        tt, tf = ft / st * 3, ff / sf * 3  # seconds per member-step (a fit is a third of the steps)
        diff = float((th_t - th_f).abs().max())
        name = "x".join(map(str, hidden))
        print(f"  {name:<14} {bs:>5} {n:>6}  {tt * 1e6:9.2f}  {tf * 1e6:9.2f}  {tt / tf:5.1f}x  {diff:9.1e}")
        rows.append(
            {"hidden": hidden, "batch_size": bs, "points": n, "torch_s_per_step": tt, "fused_s_per_step": tf}
            | {"ratio": tt / tf, "member_steps": [st, sf], "max_weight_diff": diff}
        )
    result: dict = {"cases": rows, "machine": platform.platform()}
    if args.against:
        result["against"] = {"source": args.against, "cases": against(args.against, args.repeats)}
    write_record(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
