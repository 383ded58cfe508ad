"""The training engines, and the candidates for it, measured in one run on one thread.

    python bench/bench_training.py [--data PATH] [--points 100] [--candidates compile,numba]
        [--out runs/bench/training.json]

Part 1, the fits. A warm-started fit of the shapes the project trains (an ensemble of E = 10 members:
2x32 at batch 16 on a 100-point buffer, the preset; 1x8 at batch 16, Greedy's; 3x64 at batch 32 on
2,000 points, the Offline bound's), timed per member-step (one mini-batch step of one member), the
best of three:
- ``c``: the production engine (``Trainer(engine="c")``, one compiled call per fit);
- ``torch``: the reference (``Trainer(engine="torch")``, every member in one batched product per
  layer, a hand-written backward);
- ``compile``: the reference's step (forward, backward, Adam) as one ``torch.compile``d function,
  its compile time reported apart;
- ``numba``: the C engine's member loop written for numba (``numba.njit``; skipped when numba is not
  installed: it is no dependency of the project);
- ``per-member loop``: the straightforward PyTorch way, ten ``nn.Sequential`` nets with their own
  ``torch.optim.Adam``, trained one after another with autograd.
The candidates run fixed epochs (no early stopping) so that every one does the same arithmetic.

Part 2, the learner on the real log: seconds per stream point of FIFO (uncertainty of the incoming
point, the strategy, the retrain) on each engine, the same stream.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.record import write_record  # noqa: E402
from dynamics.data import load_dagon  # noqa: E402
from dynamics.learned.buffers import make_strategy  # noqa: E402
from dynamics.learned.models import ModelConfig, make_model  # noqa: E402
from dynamics.learned.nn import stack_from  # noqa: E402
from dynamics.learned.online import OnlineLearner, make_stream  # noqa: E402
from dynamics.learned.training import Trainer  # noqa: E402

SHAPES = [((32, 32), 16, 100), ((8,), 16, 100), ((64, 64, 64), 32, 2000)]
EPOCHS = 10


def _data(n: int):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 6, generator=g)
    return x, torch.randn(n, 3, generator=g) * 0.3 + x[:, :3]


def best_of(f, repeats: int = 3) -> float:
    f()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return min(out)


def trainer_time(engine: str, hidden, bs: int, n: int) -> float:
    x, y = _data(n)
    t = Trainer(stack_from(6, 3, hidden), 10, torch.Generator().manual_seed(0), 1e-3, engine=engine)
    return best_of(lambda: t.fit(x, y, batch_size=bs, max_epochs=EPOCHS, patience=10**6))


def compiled_time(hidden, bs: int, n: int) -> tuple[float, float]:
    """(seconds for EPOCHS epochs, seconds of compilation) of a torch.compile'd step."""
    x, y = _data(n)
    E, dims = 10, [6, *hidden, 3]
    g = torch.Generator().manual_seed(0)
    Ws = [torch.randn(E, a, b, generator=g) * (2 / (a + b)) ** 0.5 for a, b in zip(dims[:-1], dims[1:])]
    bs_ = [torch.zeros(E, 1, b) for b in dims[1:]]
    params = Ws + bs_
    m = [torch.zeros_like(p) for p in params]
    v = [torch.zeros_like(p) for p in params]

    def step(params, m, v, xb, yb, lr_t):
        L = len(params) // 2
        W, b = params[:L], params[L:]
        acts, h = [xb], xb
        for i in range(L - 1):
            h = torch.relu(torch.baddbmm(b[i], h, W[i]))
            acts.append(h)
        g_ = (torch.baddbmm(b[-1], h, W[-1]) - yb) * (2.0 / yb[0].numel())
        gW, gb = [None] * L, [None] * L
        for i in range(L - 1, -1, -1):
            gW[i] = torch.bmm(acts[i].transpose(1, 2), g_)
            gb[i] = g_.sum(1, keepdim=True)
            if i:
                g_ = torch.bmm(g_, W[i].transpose(1, 2)) * (acts[i] > 0)
        out = []
        for p, mm, vv, gr in zip(params, m, v, gW + gb):
            mm = mm + 0.1 * (gr - mm)
            vv = vv + 0.001 * (gr * gr - vv)
            out.append((p - lr_t * mm / (vv.sqrt() + 1e-7), mm, vv))
        return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out]

    fast = torch.compile(step, dynamic=False, fullgraph=True)
    order = [torch.randperm(n, generator=g) for _ in range(E)]
    xp = torch.stack([x[o] for o in order])
    yp = torch.stack([y[o] for o in order])
    batches = [(xp[:, s : s + bs].contiguous(), yp[:, s : s + bs].contiguous()) for s in range(0, n - bs + 1, bs)]
    with torch.inference_mode():
        t0 = time.perf_counter()
        params, m, v = fast(params, m, v, *batches[0], 1e-3)
        compile_s = time.perf_counter() - t0

        def epochs():
            nonlocal params, m, v
            for _ in range(EPOCHS):
                for xb, yb in batches:
                    params, m, v = fast(params, m, v, xb, yb, 1e-3)

        return best_of(epochs), compile_s


NUMBA_STEP = """
import numpy as np
from numba import njit

@njit(cache=False)
def adam(P, M, V, G, lr_t):
    p, m, v, g = P.ravel(), M.ravel(), V.ravel(), G.ravel()
    for q in range(p.size):
        m[q] += 0.1 * (g[q] - m[q])
        v[q] += 0.001 * (g[q] * g[q] - v[q])
        p[q] -= lr_t * m[q] / (np.sqrt(v[q]) + 1e-7)

@njit(cache=False)
def member_epochs(Ws, Bs, MW, VW, MB, VB, x, y, order, bsz, epochs, lr):
    L = len(Ws)
    n = x.shape[0]
    steps = 0
    for ep in range(epochs):
        for s0 in range(0, n - bsz + 1, bsz):
            rows = order[ep, s0 : s0 + bsz]
            acts = [np.ascontiguousarray(x[rows])]
            for i in range(L):
                z = acts[i] @ Ws[i] + Bs[i]
                if i < L - 1:
                    z = np.maximum(z, np.float32(0.0))
                acts.append(np.ascontiguousarray(z))
            g = np.ascontiguousarray((acts[L] - y[rows]) * np.float32(2.0 / (bsz * y.shape[1])))
            steps += 1
            lr_t = np.float32(lr * np.sqrt(1 - 0.999**steps) / (1 - 0.9**steps))
            for i in range(L - 1, -1, -1):
                gW = np.ascontiguousarray(acts[i].T) @ g
                gb = np.ascontiguousarray(g.sum(axis=0).reshape(1, -1))
                if i > 0:
                    g = np.ascontiguousarray((g @ np.ascontiguousarray(Ws[i].T)) * (acts[i] > 0))
                adam(Ws[i], MW[i], VW[i], gW, lr_t)
                adam(Bs[i], MB[i], VB[i], gb, lr_t)
    return steps
"""


def numba_time(hidden, bs: int, n: int) -> tuple[float, float] | None:
    """(seconds for EPOCHS epochs of 10 members, seconds of compilation), None without numba."""
    try:
        import numba  # noqa: F401
        from numba.typed import List
    except ImportError:
        return None
    ns: dict = {}
    exec(NUMBA_STEP, ns)  # noqa: S102 - the candidate's code, kept in this bench only
    member_epochs = ns["member_epochs"]
    x, y = (a.double().numpy().astype(np.float32) for a in _data(n))
    dims = [6, *hidden, 3]
    rng = np.random.default_rng(0)
    members = []
    for _ in range(10):
        Ws = List(
            [(rng.normal(size=(a, b)) * (2 / (a + b)) ** 0.5).astype(np.float32) for a, b in zip(dims[:-1], dims[1:])]
        )
        Bs = List([np.zeros((1, b), dtype=np.float32) for b in dims[1:]])
        zeros = lambda arrs: List([np.zeros_like(p) for p in arrs])  # noqa: E731
        members.append((Ws, Bs, zeros(Ws), zeros(Ws), zeros(Bs), zeros(Bs)))
    order = np.stack([rng.permutation(n) for _ in range(EPOCHS)]).astype(np.int64)
    t0 = time.perf_counter()
    member_epochs(*members[0], x, y, order[:1], bs, 1, 1e-3)
    compile_s = time.perf_counter() - t0
    return best_of(lambda: [member_epochs(*mb, x, y, order, bs, EPOCHS, 1e-3) for mb in members]), compile_s


def per_member_loop_time(hidden, bs: int, n: int) -> float:
    x, y = _data(n)
    torch.manual_seed(0)
    nets, opts = [], []
    for _ in range(10):
        layers, width = [], 6
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        net = torch.nn.Sequential(*layers, torch.nn.Linear(width, 3))
        nets.append(net)
        opts.append(torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-7))

    def epochs():
        for net, opt in zip(nets, opts):
            for _ in range(EPOCHS):
                perm = torch.randperm(n)
                for j in range(0, n, bs):
                    idx = perm[j : j + bs]
                    opt.zero_grad(set_to_none=True)
                    torch.nn.functional.mse_loss(net(x[idx]), y[idx]).backward()
                    opt.step()

    return best_of(epochs, repeats=1 if n > 500 else 3)


def learner_time(stream, engine: str) -> float:
    cfg = ModelConfig(hidden=(32, 32), members=10, engine=engine)
    model = make_model("ensemble", 6, 3, cfg, seed=0)
    learner = OnlineLearner(model, make_strategy("fifo", np.random.default_rng(0)), 100, 6, 3)
    learner.warm_start(stream.init_X, stream.init_Y)
    t0 = time.perf_counter()
    for i in range(len(stream.X)):
        learner.observe(stream.X[i], stream.Y[i])
    return (time.perf_counter() - t0) / len(stream.X)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--points", type=int, default=100, help="stream points of the learner timed")
    ap.add_argument("--candidates", default="compile,numba", help="of compile, numba ('' for neither)")
    ap.add_argument("--shapes", type=int, default=len(SHAPES), help="the first N shapes only")
    ap.add_argument("--out", default="runs/bench/training.json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cands = {c for c in a.candidates.split(",") if c}
    rows = []
    for hidden, bs, n in SHAPES[: a.shapes]:
        steps = 10 * EPOCHS * (n // bs + (n % bs > 0))  # member-steps in the timed epochs
        row: dict = {"hidden": list(hidden), "batch": bs, "points": n}
        row["c"] = trainer_time("c", hidden, bs, n) / steps
        row["torch"] = trainer_time("torch", hidden, bs, n) / steps
        if "compile" in cands:
            t, comp = compiled_time(hidden, bs, n)
            row["compile"], row["compile_s"] = t / (10 * EPOCHS * (n // bs)), comp
        if "numba" in cands:
            got = numba_time(hidden, bs, n)
            if got is not None:
                row["numba"], row["numba_compile_s"] = got[0] / (10 * EPOCHS * (n // bs)), got[1]
        row["per-member loop"] = per_member_loop_time(hidden, bs, n) / steps
        rows.append(row)
        cells = "  ".join(
            f"{k} {1e6 * row[k]:8.2f}" for k in ("c", "torch", "compile", "numba", "per-member loop") if k in row
        )
        print(f"{str(hidden):>12} batch {bs:>2} points {n:>5}: us per member-step  {cells}", flush=True)
    stream = make_stream(load_dagon(a.data), buffer=100, limit=a.points)
    learner = {e: learner_time(stream, e) for e in ("c", "torch")}
    print(
        f"FIFO learner, {a.points} points of the real log: "
        + ", ".join(f"{e} {1e3 * s:.2f} ms a point" for e, s in learner.items())
    )
    write_record(
        a.out,
        {
            "us_per_member_step": [
                {k: (1e6 * v if isinstance(v, float) and not k.endswith("_s") else v) for k, v in r.items()}
                for r in rows
            ],
            "learner_ms_per_point": {e: 1e3 * s for e, s in learner.items()},
            "points": a.points,
            "threads": 1,
            "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(),
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
