"""Semantics of every selection strategy, and buffer invariants as properties (hypothesis)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynamics.learned.buffers import STRATEGIES, Buffer, make_strategy
from dynamics.registry import UnknownNameError

STREAMING = [n for n in STRATEGIES.names() if not STRATEGIES.get(n).offline]


def full_buffer(capacity=5, unc=None):
    b = Buffer(capacity, 2, 1)
    for i in range(capacity):
        b.seen += 1
        b.put(i, np.array([i, i]), np.array([i]), arrival=i, uncertainty=np.nan if unc is None else unc[i])
    return b


def offer(strategy, buf, u, x=None, label=None):
    """What the learner does: count the point, ask the strategy, write it."""
    buf.seen += 1
    slot = strategy.select(buf, u) if buf.full else buf.size
    if slot is not None:
        buf.put(
            slot,
            np.zeros(2) if x is None else x,
            np.zeros(1),
            arrival=buf.seen - 1 if label is None else label,
            uncertainty=u,
        )
    return slot


def test_registry_names_and_unknown():
    for name in [
        "offline",
        "fifo",
        "firo",
        "riro",
        "greedy",
        "threshold",
        "threshold-greedy",
        "reservoir",
        "adaptive-threshold",
    ]:
        assert name in STRATEGIES
    with pytest.raises(UnknownNameError, match="unknown strategy 'lifo'.*fifo"):
        STRATEGIES.get("lifo")


def test_fifo_drops_the_oldest():
    b = full_buffer()
    s = make_strategy("fifo", np.random.default_rng(0))
    for _ in range(12):
        slot = offer(s, b, 0.0)
        assert slot is not None
    # after 12 more points in a buffer of 5, it holds exactly the last 5 arrivals
    assert sorted(b.arrival.tolist()) == list(range(12, 17))


def test_firo_always_stores_and_drops_uniformly():
    s = make_strategy("firo", np.random.default_rng(0))
    counts = np.zeros(5)
    for _ in range(5000):
        b = full_buffer()
        counts[offer(s, b, 0.0)] += 1
    assert counts.min() > 850 and counts.max() < 1150


def test_riro_acceptance_rate_near_p():
    s = make_strategy("riro", np.random.default_rng(1), p=0.2)
    b = full_buffer()
    stored = sum(offer(s, b, 0.0) is not None for _ in range(10000))
    assert stored / 10000 == pytest.approx(0.2, abs=0.015)


def test_greedy_replaces_least_uncertain_only_when_more_uncertain():
    s = make_strategy("greedy", np.random.default_rng(0))
    b = full_buffer(unc=[0.5, 0.2, 0.9, 0.4, 0.3])
    assert s.select(b, 0.1) is None  # below the minimum
    assert s.select(b, 0.2) is None  # equal is not "exceeds"
    assert s.select(b, 0.25) == 1  # slot of the least uncertain (0.2)


def test_threshold_rejects_below_t_and_drops_randomly():
    s = make_strategy("threshold", np.random.default_rng(0), t=0.3)
    b = full_buffer()
    assert s.select(b, 0.29) is None
    slots = {s.select(b, 0.3) for _ in range(200)}  # u >= t is accepted
    assert slots == set(range(5))


def test_threshold_greedy_needs_both_conditions():
    s = make_strategy("threshold-greedy", np.random.default_rng(0), t=0.35)
    b = full_buffer(unc=[0.5, 0.4, 0.9, 0.45, 0.6])
    assert s.select(b, 0.3) is None  # below t
    assert s.select(b, 0.38) is None  # above t, not above the stored minimum 0.4
    assert s.select(b, 0.41) == 1


def test_reservoir_keeps_each_point_with_probability_b_over_n():
    B, n, trials = 5, 40, 3000
    hits = np.zeros(n)
    for k in range(trials):
        s = make_strategy("reservoir", np.random.default_rng(k))
        b = Buffer(B, 2, 1)
        for i in range(n):
            offer(s, b, 0.0, label=i)
        hits[b.arrival] += 1
    freq = hits / trials
    assert freq == pytest.approx(np.full(n, B / n), abs=0.035)


def test_adaptive_threshold_accepts_above_running_quantile():
    s = make_strategy("adaptive-threshold", np.random.default_rng(0), q=0.8, window=50)
    b = full_buffer(unc=[0.0] * 5)
    rng = np.random.default_rng(3)
    stored = sum(offer(s, b, float(u)) is not None for u in rng.random(5000))
    assert stored / 5000 == pytest.approx(0.2, abs=0.03)
    # a point above every recent uncertainty is accepted, one below all of them is not
    assert s.select(b, 2.0) is not None
    assert s.select(b, -1.0) is None


def test_adaptive_threshold_adapts_to_the_scale():
    """Unlike a fixed t, the acceptance rate does not depend on the units of the uncertainty."""
    rates = []
    for scale in (1e-3, 1.0, 1e3):
        s = make_strategy("adaptive-threshold", np.random.default_rng(0), q=0.7, window=100)
        b = full_buffer(unc=[0.0] * 5)
        us = np.random.default_rng(5).random(3000) * scale
        rates.append(np.mean([offer(s, b, float(u)) is not None for u in us]))
    assert max(rates) - min(rates) < 1e-9


@pytest.mark.parametrize(
    "name, kwargs, match",
    [
        ("riro", {"p": 0.0}, "accept probability"),
        ("riro", {"p": 1.5}, "accept probability"),
        ("threshold", {"t": -0.1}, "threshold t"),
        ("threshold-greedy", {"t": -1}, "threshold t"),
        ("adaptive-threshold", {"q": 1.0}, "quantile"),
    ],
)
def test_bad_parameters_are_refused(name, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_strategy(name, np.random.default_rng(0), **kwargs)


def test_offline_is_not_a_streaming_strategy():
    s = make_strategy("offline", np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="not a streaming strategy"):
        s.select(full_buffer(), 0.1)


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(STREAMING),
    capacity=st.integers(1, 12),
    us=st.lists(st.floats(0, 1, allow_nan=False), min_size=1, max_size=80),
    seed=st.integers(0, 2**16),
)
def test_buffer_invariants(name, capacity, us, seed):
    """For any strategy and stream: size never exceeds capacity, the fill phase stores everything,
    stored points are ones that were offered, no point is stored twice, and the buffer's content
    changes only in the returned slot."""
    s = make_strategy(name, np.random.default_rng(seed), p=0.5, t=0.5, q=0.5, window=5)
    b = Buffer(capacity, 2, 1)
    for i, u in enumerate(us):
        before = b.arrival.copy()
        slot = offer(s, b, u, x=np.array([i, i]), label=i)
        assert b.size <= capacity
        if i < capacity:
            assert slot == i and b.size == i + 1
        after = b.arrival
        if slot is None:
            assert np.array_equal(before, after)
        else:
            assert after[slot] == i
            changed = np.flatnonzero(before != after[: len(before)])
            assert set(changed.tolist()) <= {slot}
        assert len(set(after.tolist())) == b.size  # no duplicates
        assert np.all(after <= i) and np.all(after >= 0)
        np.testing.assert_array_equal(b.X[:, 0], b.arrival)  # rows stay with their labels
    assert b.seen == len(us)


@settings(max_examples=40, deadline=None)
@given(us=st.lists(st.floats(0, 1, allow_nan=False), min_size=6, max_size=60), seed=st.integers(0, 999))
def test_greedy_never_lowers_the_stored_minimum(us, seed):
    """With fixed per-point uncertainties, Greedy's stored minimum uncertainty never decreases."""
    s = make_strategy("greedy", np.random.default_rng(seed))
    b = Buffer(5, 2, 1)
    last_min = -np.inf
    for i, u in enumerate(us):
        offer(s, b, u, label=i)
        if b.full:
            assert b.uncertainty.min() >= last_min
            last_min = b.uncertainty.min()


def test_a_new_strategy_is_one_class_and_one_line(capsys, dagon_csv, tmp_path):
    """The README's example: register LIFO, then `auv replay --strategy test-lifo` runs it."""
    from dynamics.learned.buffers import BaseStrategy
    from experiments.cli import main

    @STRATEGIES.register("test-lifo")
    class LIFO(BaseStrategy):
        def select(self, buffer, u):
            return int(buffer.arrival.argmax())

    try:
        code = main(
            [
                "replay",
                "--data",
                str(dagon_csv),
                "--strategy",
                "test-lifo",
                "--limit",
                "15",
                "--workers",
                "0",
                "--no-progress",
                "--hidden",
                "8",
                "--members",
                "3",
                "--max-epochs",
                "3",
                "--out",
                str(tmp_path),
            ]
        )
        assert code == 0
        assert "test-lifo" in capsys.readouterr().out
        assert (tmp_path / "ensemble/test-lifo/seed0/summary.json").is_file()
    finally:
        STRATEGIES.unregister("test-lifo")
