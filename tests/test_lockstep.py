"""The batched sweep engine: many runs' fits as one tensor program give each run its own numbers."""

import json

import numpy as np
import pytest
import torch

from dynamics.data import load_dagon
from dynamics.learned.buffers import make_strategy
from dynamics.learned.lockstep import groups, run_streams
from dynamics.learned.models import ModelConfig, fit_together, make_model
from dynamics.learned.nn import stack_from
from dynamics.learned.online import METRIC_COLUMNS, OnlineLearner, make_stream, run_stream
from dynamics.learned.presets import default_params
from dynamics.learned.training import SharedFits, Trainer, fit_many
from experiments.cli import main
from experiments.replay import RunSpec, _cost, batch_key, plan_batches


def _state(t: Trainer):
    return [t.theta.clone(), t.m.clone(), t.v.clone(), t.steps.clone(), t.gen.get_state()]


@pytest.mark.parametrize("anchor", [0.0, 10.0])
def test_fit_many_equals_each_trainer_alone(anchor):
    stack = stack_from(6, 3, (16, 16))
    make = lambda: [Trainer(stack, 5, torch.Generator().manual_seed(k), 1e-2) for k in range(4)]  # noqa: E731
    alone, batched = make(), make()
    if anchor:
        for t in alone + batched:
            t.set_anchor(anchor)
    for t in (alone[1], batched[1], alone[2], batched[2]):  # past the bias corrections: flat step sizes
        t.steps[:] = Trainer.saturated_steps
    alone[2].steps[0] = batched[2].steps[0] = 5.0  # ... but for one member: its trainer's are not flat
    g = torch.Generator().manual_seed(0)
    for _ in range(3):  # warm-started fits: Adam state and step counts carry over
        xs = [torch.randn(37, 6, generator=g) for _ in alone]
        ys = [torch.randn(37, 3, generator=g) * 0.2 + x[:, :3] for x in xs]
        want = [t.fit(x, y, batch_size=8, max_epochs=60, patience=3) for t, x, y in zip(alone, xs, ys)]
        got = fit_many(batched, xs, ys, batch_size=8, max_epochs=60, patience=3, chunk=7)  # chunks split runs
        for a, b, ra, rb in zip(alone, batched, want, got):
            assert rb.epochs.tolist() == ra.epochs.tolist()
            assert len(set(ra.epochs.tolist())) > 1  # members stopped at different epochs: they left the batch
            for x, y in zip(_state(a), _state(b)):
                assert torch.equal(x, y)
            np.testing.assert_array_equal(ra.loss, rb.loss)


@pytest.mark.parametrize("members,hidden", [(3, (8, 8)), (1, (8,)), (2, (4, 4))])
def test_fit_many_is_bit_equal_whatever_the_chunk_buffers_alignment(members, hidden):
    """On some CPUs (AMD's, through MKL) a batched product's bits depend on where its output starts
    (mod 16 bytes); a chunk's gradient buffer once started mid-row, so the batched fits of 3-member
    8x8 ensembles parted from the trainers' own by an ulp. Every chunk buffer now starts aligned."""
    stack = stack_from(6, 3, hidden)
    make = lambda: [Trainer(stack, members, torch.Generator().manual_seed(k), 1e-3) for k in range(3)]  # noqa: E731
    alone, batched = make(), make()
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(100, 6, generator=g), torch.randn(100, 3, generator=g)
    for t in alone:
        t.fit(x, y, batch_size=16, max_epochs=5, patience=3)
    fit_many(batched, [x] * 3, [y] * 3, batch_size=16, max_epochs=5, patience=3)
    for a, b in zip(alone, batched):
        for u, w in zip(_state(a), _state(b)):
            assert torch.equal(u, w)


def test_fit_many_rolls_back_a_diverging_member_like_the_trainer():
    stack = stack_from(2, 1, (4,))
    make = lambda: [Trainer(stack, 3, torch.Generator().manual_seed(k), 1e-2) for k in range(2)]  # noqa: E731
    alone, batched = make(), make()
    xs = [torch.randn(10, 2), torch.randn(10, 2)]
    ys = [torch.randn(10, 1), torch.randn(10, 1)]
    ys[1][3] = float("inf")  # trainer 1's members all see a non-finite loss
    want = [t.fit(x, y, batch_size=5, max_epochs=5, patience=10) for t, x, y in zip(alone, xs, ys)]
    got = fit_many(batched, xs, ys, batch_size=5, max_epochs=5, patience=10)
    assert want[1].rollbacks == got[1].rollbacks == 3 and got[0].rollbacks == 0
    for a, b in zip(alone, batched):
        assert torch.equal(a.theta, b.theta) and torch.equal(a.steps, b.steps)
    assert batched[1].rollbacks == 3


def test_shared_fits_refuses_mixed_trainers():
    a = Trainer(stack_from(6, 3, (8,)), 5, torch.Generator().manual_seed(0), 1e-3)
    b = Trainer(stack_from(6, 3, (16,)), 5, torch.Generator().manual_seed(0), 1e-3)
    with pytest.raises(ValueError, match="architecture"):
        SharedFits([a, b], n=10, batch_size=4, max_epochs=3, patience=2)
    c = Trainer(stack_from(6, 3, (8,)), 5, torch.Generator().manual_seed(1), 1e-3)
    fits = SharedFits([a, c], n=10, batch_size=4, max_epochs=3, patience=2)
    with pytest.raises(ValueError, match="10"):
        fits.start(0, torch.randn(9, 6), torch.randn(9, 3))


def _learner(strategy: str, seed: int, config: ModelConfig) -> OnlineLearner:
    model = make_model("ensemble", 6, 3, config, seed=seed)
    rng = np.random.default_rng([seed, 7919])
    return OnlineLearner(model, make_strategy(strategy, rng, **default_params("ensemble", strategy)), 40, 6, 3)


def test_runs_in_lockstep_give_the_numbers_of_the_runs_alone(dagon_csv):
    """Every metric of every run, strategies that store always, sometimes and by uncertainty."""
    stream = make_stream(load_dagon(dagon_csv), buffer=40, limit=60)
    config = ModelConfig(hidden=(16, 16), members=5, patience=3)
    runs = [(s, seed) for s in ("fifo", "riro", "greedy", "threshold-greedy", "reservoir") for seed in (0, 1)]
    alone = [run_stream(_learner(s, seed, config), stream) for s, seed in runs]
    seen = []
    learners = [_learner(s, seed, config) for s, seed in runs]
    together = run_streams(learners, stream, progress=lambda d, t: seen.append(d))
    assert seen[-1] == 60 and seen == sorted(seen)
    for (s, seed), a, b in zip(runs, alone, together):
        for c in METRIC_COLUMNS:
            np.testing.assert_array_equal(b.metrics[c], a.metrics[c], err_msg=f"{s} seed {seed}: {c}")  # bit for bit
        # the criterion, should the kernels ever differ in the last bits: within 1%
        assert b.summary["cumulative_mse"] == pytest.approx(a.summary["cumulative_mse"], rel=0.01)
        assert b.summary["retrains"] == a.summary["retrains"] and b.summary["batch"] == len(runs)
    assert {a.summary["dataset_use"] for a in alone} != {1.0}  # some runs skipped points: they ran ahead


def test_fit_together_needs_one_configuration():
    a = make_model("ensemble", 6, 3, ModelConfig(hidden=(8,), members=2), seed=0)
    b = make_model("ensemble", 6, 3, ModelConfig(hidden=(16,), members=2), seed=0)
    X, Y = np.random.default_rng(0).normal(size=(2, 12, 6)), np.zeros((2, 12, 3))
    with pytest.raises(ValueError, match="one configuration"):
        fit_together([a, b], list(X), [y[:, :3] for y in Y])
    d = make_model("dropout", 6, 3, ModelConfig(members=2), seed=0)
    with pytest.raises(ValueError, match="one configuration"):
        fit_together([d, d], list(X), [y[:, :3] for y in Y])


def test_groups_split_each_key_evenly():
    items = list(range(10))
    out = groups(items, lambda i: None if i == 9 else i % 2, size=3)
    assert sorted(map(len, out)) == [1, 2, 2, 2, 3]  # 0,2,4,6,8 -> 3+2; 1,3,5,7 -> 2+2; 9 alone
    assert sorted(i for g in out for i in g) == items
    assert all(len({i % 2 for i in g}) == 1 for g in out)
    assert [0, 2, 4] in out and [6, 8] in out  # cut in order


def _spec(strategy, seed, hidden=(32, 32), uq="ensemble"):
    return RunSpec(uq, strategy, seed, {}, {"hidden": list(hidden)}, 100, "d.csv", "x")


def test_plan_batches_groups_by_model_and_spreads_each_model_over_the_workers():
    specs = [_spec(s, k) for s in ("fifo", "riro", "reservoir") for k in range(3)]
    specs += [_spec("greedy", k, hidden=(8,)) for k in range(3)] + [_spec("offline", k) for k in range(2)]
    specs += [_spec("fifo", 0, uq="dropout")]
    jobs = plan_batches(specs, workers=2, batch=None)
    assert sorted(map(len, jobs)) == [1, 1, 1, 1, 2, 4, 5]  # 9 -> 5 + 4, 3 -> 2 + 1, 2 -> 1 + 1, 1 alone
    for g in jobs:
        assert len({batch_key(s) for s in g}) == 1
    assert batch_key(_spec("offline", 0)) not in (None, batch_key(_spec("fifo", 0)))  # offline seeds batch apart
    assert batch_key(_spec("fifo", 0, uq="dropout")) is None
    five = next(g for g in jobs if len(g) == 5)
    assert sorted({s.strategy for s in five}) == ["fifo", "riro"]  # the costly runs together
    assert [_cost(g) for g in jobs] == sorted((_cost(g) for g in jobs), reverse=True)  # costliest batch first
    assert all(len(g) == 1 for g in plan_batches(specs, workers=2, batch=1))
    assert sorted(map(len, plan_batches(specs, workers=2, batch=4))) == [1, 2, 3, 3, 3, 3]  # even sizes
    assert sorted(map(len, plan_batches(specs, workers=1, batch=None))) == [1, 2, 3, 9]  # one worker: one per key


def test_replay_batched_and_per_run_write_the_same_results(tmp_path, dagon_csv):
    base = ["replay", "--data", str(dagon_csv), "--strategy", "fifo,riro,threshold", "--seeds", "0,1"]
    base += ["--limit", "25", "--hidden", "8,8", "--members", "3", "--workers", "0", "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    assert main([*base, "--batch", "1", "--out", str(tmp_path / "p")]) == 0
    for s in ("fifo", "riro", "threshold"):
        for k in (0, 1):
            rel = f"ensemble/{s}/seed{k}"
            got = np.genfromtxt(tmp_path / "b" / rel / "metrics.csv", delimiter=",", names=True)
            want = np.genfromtxt(tmp_path / "p" / rel / "metrics.csv", delimiter=",", names=True)
            for c in ("mse", "cumulative_mse", "uncertainty", "stored"):
                np.testing.assert_array_equal(got[c], want[c])
            summ = json.loads((tmp_path / "b" / rel / "summary.json").read_text())
            assert summ["batch"] == 6
            assert "batch" not in json.loads((tmp_path / "p" / rel / "summary.json").read_text())
    # a finished batch is resumed like finished runs
    assert main([*base, "--out", str(tmp_path / "b")]) == 0


def test_offline_seeds_together_give_the_numbers_of_each_alone(dagon_csv):
    """The Offline bound's long fits (evaluated every few epochs) batched: the same rows, epochs, MSE."""
    from dynamics.learned.lockstep import run_offline_many
    from dynamics.learned.online import run_offline

    stream = make_stream(load_dagon(dagon_csv), buffer=40, limit=200)
    config = ModelConfig(hidden=(8, 8), members=4, batch_size=32, lr=1e-2)
    alone = [run_offline(make_model("ensemble", 6, 3, config, seed=s), stream, 150, 2, 32, 7) for s in (0, 1, 2)]
    models = [make_model("ensemble", 6, 3, config, seed=s) for s in (0, 1, 2)]
    together = run_offline_many(models, stream, 150, 2, 32, 7)
    assert len({a.summary["epochs"] for a in alone}) > 1  # the seeds stopped at different epochs
    for a, b in zip(alone, together):
        assert b.summary["epochs"] == a.summary["epochs"] and b.summary["batch"] == 3
        for c in ("iteration", "mse", "r2"):
            np.testing.assert_array_equal(b.metrics[c], a.metrics[c])
        assert b.summary["final_mse"] == a.summary["final_mse"]


def test_shared_fits_refuse_no_epochs_and_a_changed_anchoring():
    t = Trainer(stack_from(6, 3, (8,)), 5, torch.Generator().manual_seed(0), 1e-3)
    with pytest.raises(ValueError, match="max_epochs"):
        SharedFits([t], n=10, batch_size=4, max_epochs=0, patience=2)
    fits = SharedFits([t], n=10, batch_size=4, max_epochs=3, patience=2)
    t.set_anchor(1.0)
    with pytest.raises(ValueError, match="anchoring"):
        fits.start(0, torch.randn(10, 6), torch.randn(10, 3))
