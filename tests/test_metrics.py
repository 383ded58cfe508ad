"""The paper's metrics against an independent, element-by-element computation."""

import math

import numpy as np
import pytest

from dynamics.metrics import mse, r2, r2_per_output


def _by_hand(pred, Y):
    n, d = len(Y), len(Y[0])
    total = 0.0
    for i in range(n):
        total += sum((pred[i][j] - Y[i][j]) ** 2 for j in range(d))
    m = total / n
    r2s = []
    for j in range(d):
        mean = sum(Y[i][j] for i in range(n)) / n
        ss_res = sum((Y[i][j] - pred[i][j]) ** 2 for i in range(n))
        ss_tot = sum((Y[i][j] - mean) ** 2 for i in range(n))
        r2s.append(1 - ss_res / ss_tot)
    return m, r2s


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mse_and_r2_equal_an_independent_computation(seed):
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(37, 3)) * [0.01, 0.02, 0.1] + [0.0, 0.005, -0.02]
    pred = Y + rng.normal(size=Y.shape) * [0.004, 0.01, 0.03]
    m, r2s = _by_hand(pred.tolist(), Y.tolist())
    assert mse(pred, Y) == pytest.approx(m, rel=1e-12)
    np.testing.assert_allclose(r2_per_output(pred, Y), r2s, rtol=1e-12)
    assert r2(pred, Y) == pytest.approx(sum(r2s) / 3, rel=1e-12)


def test_mse_sums_the_outputs_and_r2_averages_them():
    Y = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 8.0]])
    pred = Y + np.array([[1.0, 2.0], [0.0, 0.0], [0.0, 0.0]])
    assert mse(pred, Y) == pytest.approx((1 + 4) / 3)  # summed over outputs, averaged over points
    # output 0: ss_res 1, ss_tot 8; output 1: ss_res 4, ss_tot 26
    assert r2(pred, Y) == pytest.approx(((1 - 1 / 8) + (1 - 4 / 26)) / 2)
    assert r2(Y, Y) == 1.0 and mse(Y, Y) == 0.0
    mean_pred = np.broadcast_to(Y.mean(0), Y.shape)
    assert math.isclose(r2(mean_pred, Y), 0.0, abs_tol=1e-15)  # predicting the mean: R² = 0
