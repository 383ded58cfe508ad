"""Seconds per stream point of the online learner, against a per-member torch loop, in one run.

    python bench/bench_training.py [--data PATH] [--points 60] [--threads 1]

Both learners see the same FIFO stream of the real Dagon log (E = 10, 2x32 units, batch 16,
patience 5). The baseline is the straightforward PyTorch way: ten ``nn.Sequential`` MLPs with their
own ``torch.optim.Adam``, trained one after another with autograd, running exactly the epochs our
members ran at that step (same data, same epochs), so the ratio measures the training engine only.
Our time per point includes everything the learner does (uncertainty of the incoming point,
retrain, test evaluation); the baseline's includes only its training.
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
from dynamics.learned.online import OnlineLearner, evaluate, make_stream  # noqa: E402


def per_member_loop(members: int, hidden: tuple[int, ...], lr: float, seed: int):
    torch.manual_seed(seed)
    nets, opts = [], []
    for _ in range(members):
        layers, width = [], 6
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        layers.append(torch.nn.Linear(width, 3))
        net = torch.nn.Sequential(*layers)
        nets.append(net)
        opts.append(torch.optim.Adam(net.parameters(), lr=lr, eps=1e-7))
    return nets, opts


def train_baseline(nets, opts, x, y, epochs_per_member, batch_size):
    n = len(x)
    for net, opt, epochs in zip(nets, opts, epochs_per_member):
        for _ in range(int(epochs)):
            perm = torch.randperm(n)
            for j in range(0, n, batch_size):
                idx = perm[j : j + batch_size]
                opt.zero_grad(set_to_none=True)
                loss = torch.nn.functional.mse_loss(net(x[idx]), y[idx])
                loss.backward()
                opt.step()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--points", type=int, default=60, help="stream points timed (after the initial buffer)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="runs/bench/training.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = ModelConfig(hidden=(32, 32), lr=1e-3, batch_size=16, patience=5, max_epochs=100, members=10)
    data = load_dagon(args.data)
    stream = make_stream(data, buffer=100, limit=args.points)

    # ours: the learner loop (uncertainty, selection, retrain), then the same stream again with the
    # replay's test-set evaluation after every retrain (same seed: the same epochs and buffers)
    def run_ours(with_eval: bool):
        model = make_model("ensemble", 6, 3, cfg, seed=0)
        learner = OnlineLearner(model, make_strategy("fifo", np.random.default_rng(0)), 100, 6, 3)
        learner.warm_start(stream.init_X, stream.init_Y)
        epochs_log, buffers = [], []
        fit = model.fit

        def logged_fit(X, Y, **kw):
            r = fit(X, Y, **kw)
            epochs_log.append(r.epochs.copy())
            buffers.append((X.copy(), Y.copy()))
            return r

        model.fit = logged_fit
        t0 = time.perf_counter()
        for i in range(len(stream.X)):
            d = learner.observe(stream.X[i], stream.Y[i])
            if d.retrained and with_eval:
                evaluate(model, stream)
        return (time.perf_counter() - t0) / len(stream.X), model, epochs_log, buffers

    ours, model, epochs_log, buffers = run_ours(False)
    ours_eval, _, epochs_eval, _ = run_ours(True)
    assert all(np.array_equal(a, b) for a, b in zip(epochs_log, epochs_eval))

    # baseline: per-member loop, same buffers and the same epochs per member
    nets, opts = per_member_loop(cfg.members, cfg.hidden, cfg.lr, seed=0)
    xs, ys = model.x_scaler, model.y_scaler
    tx = lambda X: torch.as_tensor((X - xs.mean) / xs.std, dtype=torch.float32)  # noqa: E731
    ty = lambda Y: torch.as_tensor((Y - ys.mean) / ys.std, dtype=torch.float32)  # noqa: E731
    train_baseline(nets, opts, tx(stream.init_X), ty(stream.init_Y), [20] * cfg.members, cfg.batch_size)  # warm-up
    t0 = time.perf_counter()
    for (X, Y), ep in zip(buffers, epochs_log):
        train_baseline(nets, opts, tx(X), ty(Y), ep, cfg.batch_size)
    baseline = (time.perf_counter() - t0) / len(buffers)

    result = {
        "points": len(stream.X),
        "mean_epochs_per_retrain": float(np.mean([e.max() for e in epochs_log])),
        "ours_s_per_point": ours,
        "ours_with_test_evaluation_s_per_point": ours_eval,
        "per_member_loop_s_per_point": baseline,
        "speedup": baseline / ours,
        "threads": args.threads,
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    print(f"stream points timed:            {result['points']}")
    print(f"epochs per retrain (mean):      {result['mean_epochs_per_retrain']:.1f}")
    print(f"ours (vectorised ensemble):     {ours * 1e3:8.1f} ms per stream point")
    print(f"  plus the replay's test MSE:   {ours_eval * 1e3:8.1f} ms per stream point")
    print(f"per-member torch loop:          {baseline * 1e3:8.1f} ms per stream point")
    print(f"speed-up:                       {result['speedup']:8.1f}x")
    write_record(args.out, result)


if __name__ == "__main__":
    main()
