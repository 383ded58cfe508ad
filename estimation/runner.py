"""Filters side by side along a sensor record, with the model learned along it.

A :class:`Record` holds the truth nu [T, 3], the thruster inputs n [T, N] (n_k held over step k) and
the measurements z [T, 3] (NaN where missing) at period dt. At each step every filter predicts under
n_{k-1} and updates with z_k; then the learner gets the transition of step k - 3 from the
measurements (never from an estimate).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dynamics.learned.targets import MeasuredLearning


@dataclass
class Record:
    t: np.ndarray
    truth: np.ndarray
    n: np.ndarray
    z: np.ndarray
    dropout: np.ndarray  # [T] bool: inside a DVL dropout window
    dt: float
    windows: tuple[tuple[float, float], ...] = ()  # the DVL dropout windows (start, length) in s
    stamp: np.ndarray | None = None  # [T] a recorded log's clock at each row [s since the epoch]; None: simulated


def run_filters(
    rec: Record,
    filters: Mapping[str, Any],
    stream: MeasuredLearning | None,
    progress: Callable[[int, int], None] | None = None,
    prior_weight: np.ndarray | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Step every filter along the record (and the learner, if any) -> per filter x [T, 3],
    P [T, 3, 3], nis [T], nz [T]. ``prior_weight`` [T, 3], if given, gets the learned model's weight
    of its physics prior per output after each step (an evidence-weighted model's; left as it is for
    another)."""
    T = len(rec.t)
    out = {
        k: {"x": np.zeros((T, 3)), "P": np.zeros((T, 3, 3)), "nis": np.full(T, np.nan), "nz": np.zeros(T, int)}
        for k in filters
    }
    z0 = np.nan_to_num(rec.z[0])
    for f in filters.values():
        unknown = 0.04 * np.asarray(getattr(f.ctx, "speed_scale", np.ones(3)), dtype=float) ** 2  # Dagon's (0.2 m/s)^2
        f.reset(z0, np.diag(np.where(np.isfinite(rec.z[0]), 4 * np.diag(f.ctx.R), unknown)))
    for k in range(T):
        u = rec.n[k - 1] if k > 0 else np.zeros_like(rec.n[0])
        for name, f in filters.items():
            x, P = (f.x.copy(), f.P.copy()) if k == 0 else f.step(u, rec.z[k])
            o = out[name]
            o["x"][k], o["P"][k], o["nis"][k], o["nz"][k] = x, P, f.nis, f.nz
        if stream is not None:
            stream.push_measurement(rec.z[k])
            stream.push_command(rec.n[k])
            weights = getattr(stream.learner.model, "weights_now", None)
            if prior_weight is not None and weights is not None:
                prior_weight[k] = weights
        if progress is not None:
            progress(k + 1, T)
    return out
