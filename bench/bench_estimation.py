"""Step time of the filters (predict + update) on one thread, against filterpy's stock UKF, in one run.

    python bench/bench_estimation.py [--steps 2000] [--members 10] [--out runs/bench/estimation.json]

An ensemble (E members, 2x32) is trained on a simulated log of the calibrated plant; each filter
then runs along the log's measurements (every 5th step without the DVL). Timed per step:
- ``ukf-learned-q``: our UKF, all 2n+1 sigma points through every member in one model call, Q from
  the members' spread;
- baseline: filterpy's ``UnscentedKalmanFilter`` as shipped (``fx`` called once per sigma point,
  the model's mean on one row each time; its own update), same model, fixed Q;
- ``ukf-fixed-q``, ``ukf-physics``, ``random-walk``.
Reports median and 95th percentile per step, and the speed of ours as a ratio to the baseline.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_mpc import trained_ensemble  # noqa: E402
from bench.record import write_record  # noqa: E402
from dynamics.plant.equations import Plant  # noqa: E402
from dynamics.plant.params import dagon  # noqa: E402
from estimation.estimators import EstimatorContext, make_estimator  # noqa: E402


def stock_filterpy(model, dt, R, Q):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    def fx(x, dt, u):
        return x + dt * model.predict(np.concatenate([x, u])[None])[0][0]

    kf = UnscentedKalmanFilter(3, 3, dt, hx=lambda x: x, fx=fx, points=MerweScaledSigmaPoints(3, 0.5, 2.0, 0.0))
    kf.Q, kf.R = Q, R

    class Stock:
        def step(self, u, z):
            kf.predict(u=u)
            if np.all(np.isfinite(z)):
                kf.update(z)
            return kf.x, kf.P

    return Stock()


def time_filter(f, log, steps):
    times = []
    for k in range(1, steps):
        z = log.meas[k].copy()
        if k % 5 == 0:
            z[:2] = np.nan
        t0 = time.perf_counter()
        f.step(log.cmd[k - 1], z)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.array(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument("--out", default="runs/bench/estimation.json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    plant = Plant(dagon())
    model, log = trained_ensemble(plant, a.members)
    steps = min(a.steps, len(log.t))
    R = np.diag([0.005**2, 0.005**2, 0.003**2])
    ctx = EstimatorContext(dt=plant.dt, R=R, model=model, plant=plant)
    rows = {}
    for name in ("ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk"):
        f = make_estimator(name, ctx)
        f.reset(log.nu[0], 1e-4 * np.eye(3))
        rows[name] = time_filter(f, log, steps)
    rows["filterpy stock UKF (per-sigma-point fx)"] = time_filter(
        stock_filterpy(model, plant.dt, R, ctx.Q()), log, steps
    )
    base = np.median(rows["filterpy stock UKF (per-sigma-point fx)"])
    print(f"filter step (predict + update), E = {a.members}, {steps - 1} steps, one thread")
    print(f"{'filter':<42} {'median ms':>10} {'p95 ms':>8} {'speed-up vs stock':>18}")
    out = {}
    for name, t in rows.items():
        med = float(np.median(t))
        out[name] = {"median_ms": med, "p95_ms": float(np.percentile(t, 95)), "speedup_vs_stock": base / med}
        print(f"{name:<42} {med:>10.3f} {np.percentile(t, 95):>8.3f} {base / med:>17.2f}x")
    write_record(a.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
