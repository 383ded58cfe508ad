"""Consistency of an estimate against the truth: RMSE, NEES, NIS, 2-sigma coverage.

Shapes: truth, x [T, 3]; P [T, 3, 3]; nis [T] (NaN where no update) with nz [T] its dimension.
Bounds are two-sided 95% chi-square intervals: per step for n = 3 NEES in [0.216, 9.348]; over a
window of N steps the mean NIS in chi2(0.025, nN) / N .. chi2(0.975, nN) / N (Bar-Shalom's
time-average test; it holds for the innovations, which are white, not for the time-correlated
estimation errors of the NEES).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2


def chi2_bounds(dof: int, steps: int = 1, p: float = 0.95) -> tuple[float, float]:
    """The two-sided p interval of the mean of ``steps`` chi-square(dof) variables."""
    a = (1 - p) / 2
    return float(chi2.ppf(a, dof * steps) / steps), float(chi2.ppf(1 - a, dof * steps) / steps)


def nees(truth: np.ndarray, x: np.ndarray, P: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per step: [T]."""
    e = x - truth
    return np.einsum("ti,ti->t", e, np.linalg.solve(P, e[..., None])[..., 0])


def window_fraction(values: np.ndarray, dof: int, window: int) -> float:
    """The fraction of non-overlapping windows of ``window`` steps whose mean lies in its bounds."""
    n = len(values) // window
    if n == 0:
        return float("nan")
    lo, hi = chi2_bounds(dof, window)
    m = values[: n * window].reshape(n, window).mean(1)
    return float(np.mean((m >= lo) & (m <= hi)))


def consistency(truth, x, P, nis=None, nz=None, mask=None, window: int = 20) -> dict:
    """The metrics over the steps in ``mask`` [T] bool (all by default)."""
    T = len(truth)
    mask = np.ones(T, bool) if mask is None else np.asarray(mask, bool)
    out: dict = {"steps": int(mask.sum())}
    if not mask.any():
        return out
    e = (x - truth)[mask]
    Pm = P[mask]
    for j, a in enumerate("uvr"):
        out[f"rmse_{a}"] = float(np.sqrt(np.mean(e[:, j] ** 2)))
    v = nees(truth[mask], x[mask], Pm)
    lo, hi = chi2_bounds(3)
    out["nees_mean"] = float(np.mean(v))
    out["nees_in_bounds"] = float(np.mean((v >= lo) & (v <= hi)))
    sd = np.sqrt(np.clip(np.einsum("tii->ti", Pm), 0, None))
    cov = np.abs(e) <= 2 * sd
    out["coverage_2sigma"] = {a: float(cov[:, j].mean()) for j, a in enumerate("uvr")}
    out["coverage_2sigma_all"] = float(cov.all(1).mean())
    if nis is not None and nz is not None:
        s, d = np.asarray(nis)[mask], np.asarray(nz)[mask]
        ok = np.isfinite(s) & (d > 0)
        if ok.any():
            b = {k: chi2_bounds(int(k)) for k in np.unique(d[ok])}
            inb = [b[k][0] <= val <= b[k][1] for val, k in zip(s[ok], d[ok])]
            out["nis_mean"] = float(np.mean(s[ok] / d[ok]))
            out["nis_in_bounds"] = float(np.mean(inb))
            full = s[ok & (d == 3)]  # innovations are white: their window means follow chi2(3N) / N
            out["nis_window_in_bounds"] = window_fraction(full, 3, window)
    return out
