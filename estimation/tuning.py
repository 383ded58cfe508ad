"""The filters' fixed process noise, by grid search on a calibration record.

Q = diag((dt g)^2) with g [3] an acceleration std per axis: the whole Q of the fixed-Q filters, the
floor Q_floor under the learned Q of ``ukf-learned-q``. Each grid value G_GRID[i] is run as
g = (G, G, G) on the calibration record (all candidates side by side, the model learned along the
record once); per axis the g with the lowest RMSE of that axis is kept. The axes are chosen
independently: Q and R are diagonal and the axes' coupling is weak, so one pass of len(G_GRID)
filters replaces a len(G_GRID)^3 grid. The RMSE is taken outside the record's DVL dropouts.

The learned variance is an uncalibrated signal; its scale on steps with no measurement of an axis,
c [3] (Q = diag(c dt^2 sigma^2) + Q_floor there), is the smallest of C_GRID whose 2-sigma band
covers the truth on ``coverage`` (99% by default) of the calibration record's dropout steps, per
axis (variance calibration, as temperature scaling is for classifiers). On measured steps the scale
is 1. The c candidates run in the same pass as the floor grid, so they use the default floor
(estimators.DEFAULT_FLOOR_G), not the floor that pass picks; the two are close on the Dagon records,
and the coverage reported by ``auv estimate`` is measured on the test record with the pair actually
used.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .estimators import EstimatorContext, make_estimator
from .runner import run_filters

# m/s^2 (rad/s^2 for r), steps of 1.5x: Dagon's; grid_for extends it for a vehicle of more thrust
G_GRID = tuple(float(x) for x in np.logspace(-3.5, -1, 15))
GRID_STEP = 10 ** (2.5 / 14)  # G_GRID's ratio, about 1.5


def grid_for(accel_scale) -> tuple[float, ...]:
    """G_GRID for a vehicle whose full-thrust acceleration is ``accel_scale`` [3] times Dagon's
    (``dynamics.plant.scaling.accel_ratio``): Dagon's grid, extended by its steps above its top until it
    reaches that top times the largest scale (the BlueROV2 Heavy's calibration picks up to 0.5 rad/s^2 on
    r, five times Dagon's top); the bottom is kept (it picks 0.03-0.06 m/s^2 on u and v). Exactly G_GRID
    for a scale <= 1 (Dagon)."""
    top = float(np.max(np.asarray(accel_scale, dtype=float)))
    extra = int(np.ceil(np.log(top) / np.log(GRID_STEP) - 1e-9)) if top > 1 else 0
    return G_GRID + tuple(G_GRID[-1] * GRID_STEP ** (k + 1) for k in range(extra))


C_GRID = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)  # inflation of the learned variance
# the calibration's coverage target: 90% missed the 90% bar on the test records of the estimation tune cases (the
# calibration record's dropouts were easier than a test record's), 99% met it on more of them (docs/estimation.md)
COVERAGE = 0.99


def tune_fixed_q(
    record,
    names: list[str],
    context: Callable[[str, np.ndarray | None, object], EstimatorContext],
    stream=None,
    warmup: float = 30.0,
    grid=G_GRID,
    coverage: float = COVERAGE,
) -> dict[str, np.ndarray]:
    """{estimator name: g [3]} minimising the per-axis RMSE after ``warmup`` s on ``record``."""
    filters = {f"{n}@{i}": make_estimator(n, context(n, np.full(3, g), 1.0)) for n in names for i, g in enumerate(grid)}
    learned = "ukf-learned-q" in names
    if learned:
        filters.update(
            {
                f"c@{i}": make_estimator("ukf-learned-q", context("ukf-learned-q", None, c))  # c: dropout_inflation
                for i, c in enumerate(C_GRID)
            }
        )
    res = run_filters(record, filters, stream)
    warmup = min(warmup, 0.25 * float(record.t[-1]))  # a short record keeps three quarters
    keep = (record.t >= warmup) & ~record.dropout
    if not keep.any():
        keep = ~record.dropout if (~record.dropout).any() else np.ones(len(record.t), bool)
    out = {}
    for n in names:
        rmse = np.array(
            [np.sqrt(np.mean((res[f"{n}@{i}"]["x"][keep] - record.truth[keep]) ** 2, 0)) for i in range(len(grid))]
        )  # [G, 3]
        out[n] = np.asarray(grid)[np.argmin(rmse, 0)]
    if learned:
        out["dropout_inflation"] = np.full(3, C_GRID[-1])
        for j in range(3):
            inside = (record.t >= warmup) & ~np.isfinite(record.z[:, j])  # steps where axis j is not measured
            if not inside.any():  # never missing on this record (the gyro): the scale is never used
                out["dropout_inflation"][j] = 1.0
                continue
            for i, c in enumerate(C_GRID):
                r = res[f"c@{i}"]
                e = np.abs(r["x"][inside, j] - record.truth[inside, j])
                if np.mean(e <= 2 * np.sqrt(r["P"][inside, j, j])) >= coverage:
                    out["dropout_inflation"][j] = c
                    break
    return out
