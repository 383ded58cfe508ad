"""The online learner's loop: retrain only on store, carry metrics forward, count what it should."""

import numpy as np
import pytest

from dynamics.data import make_split
from dynamics.learned.buffers import make_strategy
from dynamics.learned.models import ModelConfig, make_model
from dynamics.learned.online import OnlineLearner, Stream, make_stream, run_offline, run_stream

CFG = ModelConfig(hidden=(8,), lr=1e-2, batch_size=8, patience=2, max_epochs=10, members=3)


def synthetic_stream(n=60, b=10, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n + b + 40, 6))
    Y = np.stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2], np.tanh(X[:, 3])], 1)
    return Stream(X[:b], Y[:b], X[b : b + n], Y[b : b + n], X[b + n :], Y[b + n :])


def learner(name, seed=0, **params):
    model = make_model("ensemble", 6, 3, CFG, seed=seed)
    return OnlineLearner(model, make_strategy(name, np.random.default_rng(seed), **params), 10, 6, 3)


class CountingModel:
    """Wraps a model and records the row count of every prediction and every fit."""

    def __init__(self, model):
        self.inner, self.predict_rows, self.fits = model, [], 0
        self.config = model.config

    def fit(self, X, Y, **kw):
        self.fits += 1
        return self.inner.fit(X, Y, **kw)

    def predict(self, X):
        self.predict_rows.append(len(X))
        return self.inner.predict(X)

    def uncertainty(self, X):
        return self.predict(X)[1].mean(axis=1)

    def sample(self, X):
        return self.inner.sample(X)

    @property
    def rollbacks(self):
        return self.inner.rollbacks


@pytest.mark.parametrize(
    "name, params",
    [
        ("fifo", {}),
        ("riro", {"p": 0.3}),
        ("threshold", {"t": 0.05}),
        ("greedy", {}),
        ("threshold-greedy", {"t": 0.02}),
        ("adaptive-threshold", {"q": 0.7}),
    ],
)
def test_record_semantics(name, params):
    s = synthetic_stream()
    lr = learner(name, **params)
    counting = CountingModel(lr.model)
    lr.model = counting
    res = run_stream(lr, s)
    m = res.metrics
    stored = m["stored"].astype(bool)
    assert counting.fits == 1 + stored.sum()  # the initial fit, then one retrain per stored point
    assert res.summary["retrains"] == stored.sum()
    skipped = np.flatnonzero(~stored[1:]) + 1
    np.testing.assert_array_equal(m["mse"][skipped], m["mse"][skipped - 1])  # carried forward
    np.testing.assert_array_equal(m["r2"][skipped], m["r2"][skipped - 1])
    np.testing.assert_allclose(m["cumulative_mse"], np.cumsum(m["mse"]))
    assert res.summary["cumulative_mse"] == pytest.approx(m["mse"].sum())
    assert res.summary["dataset_use"] == pytest.approx(stored.mean())
    assert res.summary["min_mse"] == pytest.approx(m["mse"].min())
    assert res.summary["mean_r2"] == pytest.approx(m["r2"].mean())
    assert res.summary["final_mse"] == pytest.approx(m["mse"][-1])
    assert np.all(np.isfinite(m["uncertainty"])) and np.all(m["uncertainty"] >= 0)
    assert list(m["iteration"]) == list(range(1, len(s.X) + 1))


def test_greedy_predicts_the_buffer_in_one_batch_and_only_after_a_retrain():
    s = synthetic_stream()
    lr = learner("greedy")
    counting = CountingModel(lr.model)
    lr.model = counting
    res = run_stream(lr, s)
    rows = counting.predict_rows
    n_test = len(s.test_X)
    buffer_calls = sum(r == 10 for r in rows)
    assert buffer_calls == 1 + res.summary["retrains"]  # after the initial fit and after each retrain
    assert sum(r == 1 for r in rows) == len(s.X)  # the incoming point, once per step
    assert sum(r == n_test for r in rows) == 1 + res.summary["retrains"]
    assert set(rows) == {1, 10, n_test}


def test_non_uncertainty_strategies_never_predict_the_buffer():
    s = synthetic_stream()
    lr = learner("fifo")
    counting = CountingModel(lr.model)
    lr.model = counting
    run_stream(lr, s)
    assert 10 not in counting.predict_rows


def test_fill_phase_stores_everything_until_full():
    lr = learner("threshold", t=1e9)  # would reject everything once full
    rng = np.random.default_rng(0)
    decisions = [lr.observe(rng.normal(size=6), rng.normal(size=3)) for _ in range(14)]
    assert [d.stored for d in decisions] == [True] * 10 + [False] * 4
    assert np.isnan(decisions[0].uncertainty) and np.isfinite(decisions[1].uncertainty)


def test_same_seed_same_summary():
    s = synthetic_stream()
    a = run_stream(learner("firo", seed=3), s)
    b = run_stream(learner("firo", seed=3), s)
    for k in ("cumulative_mse", "min_mse", "mean_r2", "dataset_use", "final_mse", "retrains"):
        assert a.summary[k] == b.summary[k]
    np.testing.assert_array_equal(a.metrics["mse"], b.metrics["mse"])


def test_offline_trains_on_everything_once():
    s = synthetic_stream()
    model = make_model("ensemble", 6, 3, CFG, seed=0)
    res = run_offline(model, s, max_epochs=30, patience=3, eval_every=5)
    assert res.summary["dataset_use"] == 1.0 and res.summary["retrains"] == 1
    assert res.summary["cumulative_mse"] is None
    assert res.summary["final_mse"] == pytest.approx(res.metrics["mse"][-1])
    assert res.metrics["iteration"][-1] == res.summary["epochs"]


def test_make_stream_follows_the_protocol(dagon):
    st = make_stream(dagon, buffer=100)
    split = make_split("subsampled_sequential", len(dagon))
    assert len(st.init_X) == 100 and len(st.X) == 6840 and len(st.test_X) == 2314
    np.testing.assert_array_equal(st.init_X, dagon.X[split.train[:100]])
    np.testing.assert_array_equal(st.X[0], dagon.X[split.train[100]])
    assert len(make_stream(dagon, buffer=100, limit=200).X) == 200
    with pytest.raises(ValueError, match="leaves no stream"):
        make_stream(dagon, buffer=7000)
