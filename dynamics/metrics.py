"""Regression metrics in the paper's definitions. pred, Y: [N, d_out]."""

from __future__ import annotations

import numpy as np


def mse(pred: np.ndarray, Y: np.ndarray) -> float:
    """Sum over the outputs of the squared error, averaged over the points (the paper's test MSE)."""
    return float(np.mean(np.sum((pred - Y) ** 2, axis=1)))


def r2_per_output(pred: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """[d_out] coefficient of determination of each output."""
    ss_res = np.sum((Y - pred) ** 2, axis=0)
    ss_tot = np.sum((Y - Y.mean(axis=0)) ** 2, axis=0)
    return 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0)


def r2(pred: np.ndarray, Y: np.ndarray) -> float:
    """Mean over the outputs of each output's R² (the paper's R²)."""
    return float(np.mean(r2_per_output(pred, Y)))
