"""The uncertainty models: shapes, warm start, per-member early stopping, NaN rollback, determinism,
and epistemic uncertainty that grows away from the data."""

import logging

import numpy as np
import pytest
import torch

from dynamics.learned.models import MODELS, ModelConfig, base_models, make_model

SMALL = ModelConfig(hidden=(16, 16), lr=1e-2, batch_size=8, patience=3, max_epochs=60, members=5, samples=6)


def toy(n=60, lo=0.0, hi=np.pi, seed=0):
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(lo, hi, n))[:, None]
    return x, np.sin(x) + 0.02 * rng.standard_normal(x.shape)


@pytest.mark.parametrize("uq", ["ensemble", "dropout", "flipout"])
def test_shapes_and_units(uq, rng):
    X = rng.normal(size=(50, 6)) * [0.2, 0.1, 0.3, 9, 9, 8]
    Y = X[:, :3] * 0.1 + 5.0  # far from zero: the scaler must restore the offset
    m = make_model(uq, 6, 3, SMALL, seed=0)
    m.fit(X, Y)
    mean, std = m.predict(X[:7])
    assert mean.shape == (7, 3) and std.shape == (7, 3)
    assert np.all(std >= 0) and np.all(np.isfinite(mean))
    assert np.abs(mean - 5.0).max() < 1.0  # original units
    s = m.sample(X[:7])
    assert s.shape == ((SMALL.members if uq == "ensemble" else SMALL.samples), 7, 3)
    assert m.uncertainty(X[:7]).shape == (7,)
    if uq == "ensemble":  # deterministic: the same members give the same std
        np.testing.assert_allclose(m.uncertainty(X[:7]), std.mean(axis=1), rtol=1e-12)


def test_registry_lists_the_models_whatever_was_imported_first():
    assert set(MODELS.names()) == {"ensemble", "dropout", "flipout", "physics", "evidence"}
    assert set(base_models()) == {"ensemble", "dropout", "flipout"}  # what a physics residual can be


def test_predict_before_fit_and_bad_shapes_are_refused():
    m = make_model("ensemble", 6, 3, SMALL)
    with pytest.raises(RuntimeError, match="not been fitted"):
        m.predict(np.zeros((1, 6)))
    with pytest.raises(ValueError, match=r"X must have shape \[N, 6\]"):
        m.fit(np.zeros((4, 5)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="4 rows but Y has 3"):
        m.fit(np.zeros((4, 6)), np.zeros((3, 3)))


@pytest.mark.parametrize(
    "field, value", [("hidden", ()), ("lr", 0.0), ("batch_size", 0), ("patience", 0), ("members", 1), ("dropout", 1.0)]
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"invalid {field}"):
        ModelConfig(**{field: value})


def test_ensemble_std_grows_away_from_the_data():
    x, y = toy()
    m = make_model(
        "ensemble",
        1,
        1,
        ModelConfig(hidden=(32, 32), lr=1e-2, batch_size=8, patience=10, max_epochs=200, members=10),
        seed=0,
    )
    m.fit(x, y)
    inside = m.uncertainty(np.linspace(0.3, 2.8, 20)[:, None]).mean()
    outside = m.uncertainty(np.linspace(2 * np.pi, 3 * np.pi, 20)[:, None]).mean()
    assert outside > 5 * inside
    mean, _ = m.predict(np.linspace(0.3, 2.8, 20)[:, None])
    np.testing.assert_allclose(mean[:, 0], np.sin(np.linspace(0.3, 2.8, 20)), atol=0.15)


def test_members_differ_and_have_their_own_shuffling():
    x, y = toy()
    m = make_model("ensemble", 1, 1, SMALL, seed=0)
    m.fit(x, y, max_epochs=1)
    s = m.sample(np.array([[4 * np.pi]]))[:, 0, 0]
    assert np.unique(np.round(s, 6)).size == SMALL.members


def test_fit_is_warm_started():
    x, y = toy()
    m = make_model("ensemble", 1, 1, SMALL, seed=0)
    m.fit(x, y)
    before = m.predict(x)[0]
    r = m.fit(x, y, max_epochs=1)  # one more epoch moves the weights a little, not back to random
    after = m.predict(x)[0]
    assert np.abs(after - before).max() < 0.1
    fresh = make_model("ensemble", 1, 1, SMALL, seed=0)
    fresh.fit(x, y, max_epochs=1)
    assert np.mean((after - y) ** 2) < 0.5 * np.mean((fresh.predict(x)[0] - y) ** 2)
    assert r.epochs.tolist() == [1] * SMALL.members


def test_anchor_pulls_later_fits_back_toward_the_anchored_weights():
    """L2-SP: after set_anchor, fits on other data stay closer to the anchored weights (and so to
    the anchored function), the more so the larger the decay; decay 0 is a plain fit."""
    x, y = toy()
    x2, y2 = toy(lo=0.0, hi=np.pi, seed=1)
    y2 = y2 + 0.5  # the new data disagree with the old
    dist, shift = {}, {}
    for decay in (0.0, 30.0, 3000.0):
        m = make_model("ensemble", 1, 1, SMALL, seed=0)
        m.fit(x, y)
        before = m.predict(x)[0]
        m.trainer.set_anchor(decay, bias_decay=decay)
        theta0 = m.trainer.theta.clone()
        m.fit(x2, y2, max_epochs=20, patience=100)
        dist[decay] = float((m.trainer.theta - theta0).norm())
        shift[decay] = float(np.mean(m.predict(x)[0] - before))
    assert dist[3000.0] < dist[30.0] < dist[0.0]
    assert shift[0.0] > 0.3 and shift[3000.0] < 0.5 * shift[0.0]
    with pytest.raises(ValueError, match="anchor decay must be >= 0"):
        m.trainer.set_anchor(-1.0)
    with pytest.raises(ValueError, match="anchor bias decay must be >= 0"):
        m.trainer.set_anchor(1.0, float("nan"))
    m.trainer.set_anchor(0.0)
    assert m.trainer.anchor is None


def test_anchor_leaves_the_biases_free_by_default():
    """With a weight-only anchor a shifted target is still followed (through the biases), while the
    weight matrices stay near the anchor; anchoring the biases too holds the function back."""
    x, y = toy()
    out = {}
    for bias_decay in (0.0, 1000.0):
        m = make_model("ensemble", 1, 1, SMALL, seed=0)
        m.fit(x, y)
        before = m.predict(x)[0]
        m.trainer.set_anchor(1000.0, bias_decay)  # lr_t x 1000 > 1: each step all the way back
        rate = m.trainer.anchor_rate
        assert m.stack.is_bias == [False, True, False, True, False, True]  # W, b per layer (W1 is [1, 16] here)
        biases = torch.cat([torch.full((SMALL.members * n,), b) for b, n in zip(m.stack.is_bias, m.stack.numel)])
        assert torch.all(rate[biases] == bias_decay) and torch.all(rate[~biases] == 1000.0)
        theta0 = m.trainer.theta.clone()
        m.fit(x, y + 0.5, max_epochs=30, patience=100)
        d = (m.trainer.theta - theta0).abs()
        out[bias_decay] = (float(np.mean(m.predict(x)[0] - before)), float(d[~biases].max()), float(d[biases].max()))
    assert out[0.0][0] > 0.3 and abs(out[1000.0][0]) < 1e-6  # free biases follow the shift
    assert out[0.0][1] < 1e-6 and out[0.0][2] > 0.1  # weights held, biases moved


def test_early_stopping_runs_at_least_patience_plus_one_epochs_per_member():
    x, y = toy()
    m = make_model("ensemble", 1, 1, SMALL, seed=0)
    m.fit(x, y)
    r = m.fit(x, y)
    assert np.all(r.epochs >= SMALL.patience + 1) and np.all(r.epochs <= SMALL.max_epochs)
    assert len(set(r.epochs.tolist())) > 1  # members stop at their own epoch


def test_a_stopped_member_is_frozen_while_the_others_go_on():
    x, y = toy()
    m = make_model("ensemble", 1, 1, SMALL, seed=1)
    m.fit(x, y)
    tr = m.trainer
    snapshots = []
    r = m.fit(x, y, on_epoch=lambda k: snapshots.append(tr.theta.clone()))
    stop = r.epochs.min()
    first = int(np.argmin(r.epochs))
    assert stop < r.epochs.max()
    sel = tr._member == first
    for snap in snapshots[stop:]:  # after its last epoch the member never moves
        assert torch.equal(snap[sel], snapshots[stop - 1][sel])
    last = int(np.argmax(r.epochs))
    assert not torch.equal(snapshots[-1][tr._member == last], snapshots[stop - 1][tr._member == last])


@pytest.mark.parametrize("uq", ["ensemble", "dropout", "flipout"])
def test_non_finite_loss_rolls_back_and_is_counted(uq, caplog):
    x, y = toy()
    m = make_model(uq, 1, 1, SMALL, seed=0)
    m.fit(x, y)
    grid = np.linspace(0, 3, 9)[:, None]
    before = m.sample(grid) if uq == "ensemble" else None
    bad = y.copy()
    bad[3] = np.inf
    with caplog.at_level(logging.WARNING):
        r = m.fit(x, bad)
    assert r.rollbacks == m.trainer.members and m.rollbacks == r.rollbacks
    assert "rolled back" in caplog.text
    assert np.all(np.isfinite(m.predict(grid)[0]))
    if before is not None:
        np.testing.assert_array_equal(m.sample(grid), before)  # exactly the last good weights
    r2 = m.fit(x, y)  # and training goes on afterwards
    assert r2.rollbacks == 0


def test_overflowing_learning_rate_never_yields_nan_predictions():
    x, y = toy()
    m = make_model("ensemble", 1, 1, ModelConfig(hidden=(16,), lr=1e30, batch_size=8, patience=3, members=3), seed=0)
    m.fit(x, y)
    assert np.all(np.isfinite(m.predict(x)[0]))


@pytest.mark.parametrize("uq", ["ensemble", "dropout", "flipout"])
def test_same_seed_same_numbers(uq):
    x, y = toy()
    out = []
    for _ in range(2):
        m = make_model(uq, 1, 1, SMALL, seed=7)
        m.fit(x, y)
        m.fit(x[:30], y[:30])
        out.append(m.predict(x))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    other = make_model(uq, 1, 1, SMALL, seed=8)
    other.fit(x, y)
    assert not np.array_equal(other.predict(x)[0], out[0][0])


@pytest.mark.parametrize("uq", ["dropout", "flipout"])
def test_stochastic_models_vary_between_passes(uq):
    x, y = toy()
    m = make_model(uq, 1, 1, SMALL, seed=0)
    m.fit(x, y)
    s = m.sample(x[:5])
    assert np.all(s.std(axis=0) > 0)


def test_raw_units_leave_the_data_unscaled():
    """standardise=False (auv replay --units raw, the paper's code's way): the networks see the data as it is."""
    rng = np.random.default_rng(0)
    X = rng.normal(5.0, 3.0, size=(64, 6))
    Y = X[:, :3] * 0.01
    raw = make_model("ensemble", 6, 3, ModelConfig(members=3, standardise=False), seed=0)
    std = make_model("ensemble", 6, 3, ModelConfig(members=3), seed=0)
    raw.fit(X, Y, max_epochs=3)
    std.fit(X, Y, max_epochs=3)
    assert np.array_equal(raw.x_scaler.mean, np.zeros(6)) and np.array_equal(raw.y_scaler.std, np.ones(3))
    assert not np.allclose(std.x_scaler.mean, 0.0)
    dp = raw.dense_params()
    assert np.array_equal(dp.x_std, np.ones(6))
    assert not np.allclose(raw.predict(X)[0], std.predict(X)[0])
