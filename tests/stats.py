"""A statistical check shared by the tests that compare runs across engines or machines: two sets of
per-seed figures agree when Welch's t statistic of their means stays under the two-sided critical
value of level ``alpha`` (Bonferroni-divided by the caller over its figures).

Runs on another engine or CPU part as another seed's would (early stopping decides on last bits), so
bit equality is not the question; whether the means differ by more than the seed spread is. On the
machine and engine that made a reference, the figures are equal and the check passes exactly."""

from __future__ import annotations

import functools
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


FALSE_ALARM = 0.005  # two-sided: the nominal false-alarm rate the check is sized for (half the 1% target)


def log_spread(a, b) -> tuple[float, int]:
    """The pooled sample standard deviation of the two samples' log figures (each about its own mean)
    and its degrees of freedom. (A robust spread, median absolute deviations, was tried: on 3-4 seeds
    and on heavy-tailed figures it ran low and fresh seeds failed 1.5-7% of the time.)"""
    la, lb = np.log(np.asarray(a, dtype=float)), np.log(np.asarray(b, dtype=float))
    ss = float(((la - la.mean()) ** 2).sum() + ((lb - lb.mean()) ** 2).sum())
    df = len(la) + len(lb) - 2
    return (math.sqrt(ss / df) if df > 0 else 0.0), df


TRIM = 0.25  # the share of seeds cut from each end before the mean (the interquartile mean)
TRIM_VARIANCE = 1.19  # its variance over sigma^2 / n for normal figures (the mean's 1, the median's pi / 2)


def center(x) -> float:
    """The interquartile mean of the figures' logs (scipy's trim_mean, TRIM from each end), as a
    figure: robust as a median to a 2-3x seed, less coarse on a figure of few values (a share of 60
    points), and closer to the mean's efficiency."""
    lx = np.sort(np.log(np.asarray(x, dtype=float)))
    cut = int(TRIM * len(lx))  # as scipy.stats.trim_mean
    return math.exp(float(lx[cut : len(lx) - cut].mean()))


def median_tolerance(a, b, floor: float) -> float:
    """The factor two samples' centers may lie apart: ``floor``, or where the seeds spread more, the
    two-sided FALSE_ALARM bound of the difference of two interquartile means of n log-normal figures
    (standard deviation sqrt(2 TRIM_VARIANCE / n) times the pooled standard deviation of the logs;
    Student's quantile for the spread's own uncertainty)."""
    n = min(len(a), len(b))
    if min(np.min(a), np.min(b)) <= 0:
        return floor
    s, df = log_spread(a, b)
    if s == 0 or df == 0:
        return floor
    return max(floor, math.exp(_t_quantile(df) * math.sqrt(2 * TRIM_VARIANCE / n) * s))


@functools.cache
def _t_quantile(df: int) -> float:
    return float(stats.t.ppf(1 - FALSE_ALARM / 2, df))


def median_ratio(a, b) -> float:
    """max/min of the centers (``center``) of ``a`` and ``b`` (positive figures); 1 when equal, inf when
    one is 0."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if np.array_equal(a, b):
        return 1.0
    if min(a.min(), b.min()) <= 0:
        return 1.0 if float(np.median(a)) == float(np.median(b)) else math.inf
    ca, cb = center(a), center(b)
    return max(ca, cb) / min(ca, cb)


def median_ratio_fails(a, b, floor: float) -> bool:
    """Whether the centers of ``a`` and ``b`` lie further apart than ``median_tolerance``."""
    return median_ratio(a, b) > median_tolerance(a, b, floor)


def check_median(name: str, a, b, floor: float) -> None:
    """Fail unless the interquartile means over seeds (``center``) of ``a`` (the reference) and ``b``
    lie within ``median_tolerance`` (at least ``floor``).

    The interquartile mean of enough seeds is not moved by an occasional 2-3x seed (a heavy tail), as
    a mean is, so such a seed does not fail fresh runs; it does widen the tolerance (the spread is a
    standard deviation), the price of a false-alarm rate held under 1% on 3-4 seeds.
    bench/golden_false_alarm.py measures the false-alarm rate on fresh seeds and the detection rate
    of a 1.2x shift of each golden figure."""
    r, tol = median_ratio(a, b), median_tolerance(a, b, floor)
    assert r <= tol, (
        f"{name}: interquartile mean {center(b):.6g} against {center(a):.6g} (seeds {list(np.round(a, 6))} and "
        f"{list(np.round(b, 6))}): {r:.3f}x apart, beyond {tol:.3f}x"
    )
