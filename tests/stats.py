"""A statistical check shared by the tests that compare runs across engines or machines: two sets of
per-seed figures agree when Welch's t statistic of their means stays under the two-sided critical
value of level ``alpha`` (Bonferroni-divided by the caller over its figures).

Runs on another engine or CPU part as another seed's would (early stopping decides on last bits), so
bit equality is not the question; whether the means differ by more than the seed spread is. On the
machine and engine that made a reference, the figures are equal and the check passes exactly."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def welch(a, b) -> tuple[float, float]:
    """(t, degrees of freedom) of Welch's test of mean(a) == mean(b); t 0 for equal samples."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    diff = abs(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if diff == 0:
        return 0.0, float(len(a) + len(b) - 2)
    if se == 0:  # constant figures that differ: infinitely far apart
        return math.inf, float(len(a) + len(b) - 2)
    df = (va + vb) ** 2 / ((va**2 / (len(a) - 1) if va else 0.0) + (vb**2 / (len(b) - 1) if vb else 0.0))
    return diff / se, df


def check_same(name: str, a, b, alpha: float) -> None:
    """Fail unless ``a`` and ``b`` (per-seed figures) have the same mean at level ``alpha``."""
    t, df = welch(a, b)
    crit = float(stats.t.ppf(1 - alpha / 2, df))
    assert t <= crit, (
        f"{name}: mean {np.mean(b):.6g} against {np.mean(a):.6g} (seeds {list(np.round(a, 6))} and "
        f"{list(np.round(b, 6))}): Welch t {t:.2f} > {crit:.2f}, the level-{alpha:g} bound"
    )
