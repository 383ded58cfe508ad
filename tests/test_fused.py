"""The fused engine (one compiled C call per fit): the torch engine's arithmetic to float32
rounding, a run's bits the same batched or alone, and its errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from dynamics import metrics
from dynamics.data import load_dagon
from dynamics.learned import fused
from dynamics.learned.buffers import make_strategy
from dynamics.learned.lockstep import run_streams
from dynamics.learned.models import ModelConfig, make_model
from dynamics.learned.nn import stack_from
from dynamics.learned.online import METRIC_COLUMNS, OnlineLearner, make_stream, run_stream
from dynamics.learned.presets import default_params
from dynamics.learned.training import Trainer, _epoch_loss, fit_many
from experiments.cli import main

from .conftest import needs_cc

CASES = [((32, 32), 16), ((64, 64), 1), ((8,), 1), ((16, 16, 16), 3), ((4, 4, 4, 4), 7), ((64, 64, 64), 32)]


def _pair(hidden, seed=0, members=5, lr=1e-3):
    stack = stack_from(6, 3, hidden)
    return [Trainer(stack, members, torch.Generator().manual_seed(seed), lr, engine=e) for e in ("torch", "fused")]


@needs_cc
@pytest.mark.parametrize("hidden,bs", CASES)
def test_an_epoch_is_the_torch_engines_to_float32_rounding(hidden, bs):
    """One epoch from the same start and the same shuffle (37 points: a short last batch)."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(37, 6, generator=g)
    y = torch.randn(37, 3, generator=g) * 0.3 + x[:, :3]
    t, f = _pair(hidden)
    rt = t.fit(x, y, batch_size=bs, max_epochs=1, patience=3)
    rf = f.fit(x, y, batch_size=bs, max_epochs=1, patience=3)
    assert not torch.equal(t.theta, f.theta)  # it is another summation order ...
    assert torch.allclose(f.theta, t.theta, rtol=0, atol=2e-6)  # ... of the same arithmetic
    assert torch.allclose(f.v, t.v, rtol=1e-4, atol=1e-12)
    assert torch.equal(f.steps, t.steps) and torch.equal(f.gen.get_state(), t.gen.get_state())
    np.testing.assert_allclose(rf.loss, rt.loss, rtol=1e-5)
    moved = (f.theta - t.theta).abs().max() / (t.theta - _pair(hidden)[0].theta).abs().max()
    assert moved < 1e-3  # the engines differ by far less than the epoch moved the weights


@needs_cc
@pytest.mark.parametrize("hidden", [(32, 32), (8,), (64, 64, 64), (4, 4, 4, 4), (7, 5)])
def test_the_fused_prediction_is_the_torch_engines_to_float32_rounding(hidden):
    """The C forward (the test-set evaluation and each point's uncertainty under --engine fused):
    the same mean and spread over the members as torch's, a few rows or thousands, any width."""
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(120, 6)), rng.normal(size=(120, 3))
    cfg = {"hidden": hidden, "members": 5, "max_epochs": 2}
    t = make_model("ensemble", 6, 3, ModelConfig(**cfg), seed=3)
    f = make_model("ensemble", 6, 3, ModelConfig(**cfg, engine="fused"), seed=3)
    t.fit(X, Y)
    f.fit(X, Y)
    f.trainer.theta.copy_(t.trainer.theta)  # the same weights: only the forward differs
    for rows in (1, 3, 64, 2314):
        Xt = rng.normal(size=(rows, 6)) * 2
        (mt, st), (mf, sf) = t.predict(Xt), f.predict(Xt)
        assert mf.shape == mt.shape == (rows, 3) and mf.dtype == np.float64
        np.testing.assert_allclose(mf, mt, rtol=0, atol=2e-6 * np.abs(mt).max())
        np.testing.assert_allclose(sf, st, rtol=0, atol=2e-6 * np.abs(mt).max())
        np.testing.assert_allclose(f.uncertainty(Xt), st.mean(axis=1), rtol=1e-4)
    assert np.abs(sf).max() > 1e-3  # the members disagree: the spread is measured, not zero
    bad = rng.normal(size=(3, 6))
    bad[1, 2] = np.nan  # a broken row stays broken (the evaluation keeps the last good metrics on NaN)
    for model in (t, f):
        mean, std = model.predict(bad)
        assert np.isnan(mean[1]).all() and np.isnan(std[1]).all() and np.isfinite(mean[[0, 2]]).all()


@needs_cc
def test_the_c_twister_draws_torch_rand_and_leaves_the_generator_where_torch_would():
    g, ref = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.rand(37, generator=g), torch.rand(37, generator=ref)  # somewhere inside the state's 624 words
    tw = fused.Twister(g)
    got = tw.uniform(7003)  # past several refills of the state
    tw.put_back()
    np.testing.assert_array_equal(got, torch.rand(7003, generator=ref).numpy())
    assert torch.equal(torch.rand(10, 100, generator=g), torch.rand(10, 100, generator=ref))


WHOLE = [((32, 32), 16, 1e-2, 2), ((8,), 16, 1e-2, 3), ((16, 16), 1, 1e-2, 5)]


@needs_cc
@pytest.mark.parametrize("hidden,bs,lr,patience", WHOLE)
def test_a_whole_fit_in_one_call_is_the_epoch_loops_bits(hidden, bs, lr, patience):
    """Trainer.fit on the fused engine runs its epochs, shuffles and early stopping in one C call; with
    an on_epoch hook it loops over epochs in Python. Warm fits give the same bits either way, the
    generator included."""
    stack = stack_from(6, 3, hidden)
    whole, loop = (Trainer(stack, 6, torch.Generator().manual_seed(2), lr, engine="fused") for _ in range(2))
    g = torch.Generator().manual_seed(0)
    apart = False  # members stopped at different epochs (some before the cap) in some fit
    for _ in range(4):
        x = torch.randn(100, 6, generator=g)
        y = torch.randn(100, 3, generator=g) * 0.3 + x[:, :3]
        rw = whole.fit(x, y, batch_size=bs, max_epochs=60, patience=patience)
        rl = loop.fit(x, y, batch_size=bs, max_epochs=60, patience=patience, on_epoch=lambda k: None)
        assert rw.epochs.tolist() == rl.epochs.tolist()
        apart |= len(set(rw.epochs.tolist())) > 1
        np.testing.assert_array_equal(rw.loss, rl.loss)
        for a, b in zip((whole.theta, whole.m, whole.v, whole.steps), (loop.theta, loop.m, loop.v, loop.steps)):
            assert torch.equal(a, b)
        assert torch.equal(whole.gen.get_state(), loop.gen.get_state())
    assert apart


@needs_cc
def test_a_whole_fit_rolls_back_a_diverging_member_like_the_loop():
    stack = stack_from(6, 3, (8,))
    whole, loop = (Trainer(stack, 3, torch.Generator().manual_seed(2), 1e-2, engine="fused") for _ in range(2))
    x, y = torch.randn(20, 6), torch.randn(20, 3)
    y[3, 0] = float("inf")  # every member meets it in its first epoch
    rw = whole.fit(x, y, batch_size=5, max_epochs=10, patience=3)
    rl = loop.fit(x, y, batch_size=5, max_epochs=10, patience=3, on_epoch=lambda k: None)
    assert rw.rollbacks == rl.rollbacks == 3 and rw.epochs.tolist() == rl.epochs.tolist() == [1, 1, 1]
    assert torch.equal(whole.theta, loop.theta) and torch.equal(whole.steps, loop.steps)
    assert torch.isfinite(whole.theta).all()


@needs_cc
def test_warm_fits_with_early_stopping_stay_together():
    """Warm-started fits whose members stop at different epochs: each member stops where the torch
    engine's does and the weights stay within float32 noise of each other."""
    g = torch.Generator().manual_seed(2)
    t, f = _pair((16, 16), members=6, lr=1e-2)
    for _ in range(3):
        x = torch.randn(50, 6, generator=g)
        y = torch.tanh(x[:, :3]) + 0.05 * torch.randn(50, 3, generator=g)
        rt = t.fit(x, y, batch_size=8, max_epochs=40, patience=3)
        rf = f.fit(x, y, batch_size=8, max_epochs=40, patience=3)
        assert rf.epochs.tolist() == rt.epochs.tolist() and len(set(rt.epochs.tolist())) > 1
        np.testing.assert_allclose(rf.loss, rt.loss, rtol=1e-4)
    assert torch.allclose(f.theta, t.theta, atol=1e-4)


@needs_cc
def test_the_epoch_loss_is_the_mean_squared_residual():
    stack = stack_from(6, 3, (8,))
    trainer = Trainer(stack, 4, torch.Generator().manual_seed(0), 0.0 + 1e-30, engine="fused")  # ~no step
    x, y = torch.randn(21, 6), torch.randn(21, 3)
    before = trainer.theta.clone()
    report = trainer.fit(x, y, batch_size=5, max_epochs=1, patience=2)
    out = stack.forward(stack.bind(before, 4), x.expand(4, -1, -1), trainer.gen)[0]
    want = _epoch_loss(torch.empty(0, 4, 5, 3), out - y, 21 * 3).numpy()
    np.testing.assert_allclose(report.loss, want, rtol=1e-5)


@needs_cc
def test_frozen_members_are_not_touched():
    stack = stack_from(6, 3, (8, 8))
    t = Trainer(stack, 4, torch.Generator().manual_seed(0), 1e-2, engine="fused")
    theta, m = t.theta.clone(), t.m.clone()
    active = torch.tensor([True, False, True, False])
    fused.epoch([6, 8, 8, 3], 4, t.theta, t.m, t.v, torch.randn(10, 6), torch.randn(10, 3), 4, torch.rand(4, 10),
                t.steps, 1e-2, (0.9, 0.999), active, 1e-7)  # fmt: skip
    member = stack.member_index(4)
    for j in range(4):
        sel = member == j
        assert torch.equal(t.theta[sel], theta[sel]) != bool(active[j])
        assert torch.equal(t.m[sel], m[sel]) != bool(active[j])


def _fused_trainers(stack, anchored):
    out = [Trainer(stack, 5, torch.Generator().manual_seed(k), 1e-2, engine="fused") for k in range(4)]
    g = torch.Generator().manual_seed(9)
    for k, t in enumerate(out):
        if anchored:  # each its own anchor (a first fit of its own) and pull
            x, y = torch.randn(20, 6, generator=g), torch.randn(20, 3, generator=g)
            t.fit(x, y, batch_size=8, max_epochs=2, patience=3)
            t.set_anchor(5.0 + k, 1.0)
    return out


@needs_cc
@pytest.mark.parametrize("anchored", [False, True])
def test_batched_fits_give_each_trainers_bits_alone(anchored):
    stack = stack_from(6, 3, (16, 16))
    alone, batched = _fused_trainers(stack, anchored), _fused_trainers(stack, anchored)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        xs = [torch.randn(37, 6, generator=g) for _ in alone]
        ys = [torch.randn(37, 3, generator=g) * 0.2 + x[:, :3] for x in xs]
        want = [t.fit(x, y, batch_size=8, max_epochs=60, patience=3) for t, x, y in zip(alone, xs, ys)]
        got = fit_many(batched, xs, ys, batch_size=8, max_epochs=60, patience=3)
        for a, b, ra, rb in zip(alone, batched, want, got):
            assert rb.epochs.tolist() == ra.epochs.tolist()
            for u, w in zip((a.theta, a.m, a.v, a.steps), (b.theta, b.m, b.v, b.steps)):
                assert torch.equal(u, w)
            np.testing.assert_array_equal(ra.loss, rb.loss)


@needs_cc
def test_other_stacks_keep_the_torch_arithmetic():
    """Dropout stacks have no fused epoch: the engine falls back, bit for bit."""
    stack = stack_from(6, 3, (8,), dropout=0.2)
    t, f = (Trainer(stack, 3, torch.Generator().manual_seed(0), 1e-2, engine=e) for e in ("torch", "fused"))
    x, y = torch.randn(20, 6), torch.randn(20, 3)
    t.fit(x, y, batch_size=4, max_epochs=5, patience=2)
    f.fit(x, y, batch_size=4, max_epochs=5, patience=2)
    assert torch.equal(t.theta, f.theta)


def _anchored(engine, decay, bias_decay=0.0, seed=0):
    """A 5-member 16x16 trainer fitted once, then anchored there (the closed loop's learners)."""
    t = Trainer(stack_from(6, 3, (16, 16)), 5, torch.Generator().manual_seed(seed), 1e-2, engine=engine)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(40, 6, generator=g)
    t.fit(x, x[:, :3] * 0.5, batch_size=8, max_epochs=3, patience=3)
    t.set_anchor(decay, bias_decay)
    return t


@needs_cc
@pytest.mark.parametrize("decay,bias_decay", [(10.0, 0.0), (30.0, 5.0), (1e4, 0.0)])
def test_an_anchored_fit_is_the_torch_engines_to_float32_rounding(decay, bias_decay):
    """The closed loop's fits pull the weights back toward an anchor after each Adam step (L2-SP,
    Trainer.set_anchor): on the fused engine as on torch's, to float32 rounding, and the pull is
    really applied (1e4: a step of 1e-2 clamps the pull to all the way back, the weight matrices
    stay at the anchor)."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(37, 6, generator=g)
    y = torch.randn(37, 3, generator=g) * 0.3 - x[:, 3:]
    t = _anchored("torch", decay, bias_decay)
    f, free = _anchored("fused", decay, bias_decay), _anchored("fused", 0.0)  # free: no anchor
    for other in (f, free):  # both start from the torch trainer's state exactly
        for a, b in zip((other.theta, other.m, other.v, other.steps), (t.theta, t.m, t.v, t.steps)):
            a.copy_(b)
        other.gen.set_state(t.gen.get_state())
    f.anchor.copy_(t.anchor)  # type: ignore[union-attr]
    assert free.anchor is None and torch.equal(f.anchor_rate, t.anchor_rate)  # type: ignore[arg-type]
    start = t.theta.clone()
    rt = t.fit(x, y, batch_size=8, max_epochs=1, patience=3)
    rf = f.fit(x, y, batch_size=8, max_epochs=1, patience=3)
    free.fit(x, y, batch_size=8, max_epochs=1, patience=3)
    assert torch.allclose(f.theta, t.theta, rtol=0, atol=2e-6)
    np.testing.assert_allclose(rf.loss, rt.loss, rtol=1e-5)
    pulled = (free.theta - f.theta).abs().max()
    assert pulled > 100 * (f.theta - t.theta).abs().max()  # the anchor moved the weights, far beyond rounding
    if decay >= 1e4:  # weight matrices back at the anchor (biases free), to rounding
        w = t.anchor_rate > 0  # type: ignore[operator]
        assert torch.allclose(f.theta[w], t.anchor[w], rtol=0, atol=1e-6)  # type: ignore[index]
        assert not torch.allclose(f.theta[~w], start[~w], rtol=0, atol=1e-6)


@needs_cc
def test_an_anchored_whole_fit_is_the_epoch_loops_bits():
    """The anchored fit in one C call gives the bits of the per-epoch loop (warm fits, early stopping)."""
    whole, loop = _anchored("fused", 10.0, 1.0), _anchored("fused", 10.0, 1.0)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        x = torch.randn(50, 6, generator=g)
        y = torch.randn(50, 3, generator=g) * 0.3 + x[:, :3]
        rw = whole.fit(x, y, batch_size=16, max_epochs=30, patience=3)
        rl = loop.fit(x, y, batch_size=16, max_epochs=30, patience=3, on_epoch=lambda k: None)
        assert rw.epochs.tolist() == rl.epochs.tolist()
        np.testing.assert_array_equal(rw.loss, rl.loss)
        for a, b in zip((whole.theta, whole.m, whole.v, whole.steps), (loop.theta, loop.m, loop.v, loop.steps)):
            assert torch.equal(a, b)


def _learner(strategy, seed, config):
    model = make_model("ensemble", 6, 3, config, seed=seed)
    rng = np.random.default_rng([seed, 7919])
    return OnlineLearner(model, make_strategy(strategy, rng, **default_params("ensemble", strategy)), 40, 6, 3)


@needs_cc
@needs_cc
@pytest.mark.parametrize("hidden", [(32, 32), (8,), (64, 64, 64)])
def test_the_fused_test_set_score_is_predict_then_metrics_bit_for_bit(hidden):
    """The C score after each retrain (--engine fused): the MSE and R² that dynamics.metrics gives
    for the same prediction, to the bit (numpy's pairwise sum rebuilt in C), for test sets below,
    at and above numpy's 128-element block; NaN, NaN for a broken prediction, as online.evaluate."""
    rng = np.random.default_rng(1)
    X, Y = rng.normal(size=(120, 6)), rng.normal(size=(120, 3)) * [0.1, 0.05, 0.3]
    f = make_model("ensemble", 6, 3, ModelConfig(hidden=hidden, members=4, max_epochs=2, engine="fused"), seed=2)
    f.fit(X, Y)
    for rows in (1, 7, 128, 129, 2314):
        Xt, Yt = rng.normal(size=(rows, 6)), rng.normal(size=(rows, 3)) * [0.1, 0.05, 0.3]
        score = f.scorer(Xt, Yt)
        pred = f.predict(Xt)[0]
        assert score() == (metrics.mse(pred, Yt), metrics.r2(pred, Yt))
        f.fit(X, Y)  # the scorer reads the weights at each call
        pred = f.predict(Xt)[0]
        assert score() == (metrics.mse(pred, Yt), metrics.r2(pred, Yt))
    Xt = rng.normal(size=(5, 6))
    Xt[3, 1] = np.nan
    assert all(np.isnan(f.scorer(Xt, np.zeros((5, 3)))()))
    with pytest.raises(ValueError, match=r"y must be \[5, 3\]"):
        fused.Scorer([6, *hidden, 3], 4, f.trainer.theta, Xt, np.zeros((4, 3)), np.zeros(3), np.ones(3))
    t = make_model("ensemble", 6, 3, ModelConfig(hidden=hidden, members=4, max_epochs=2), seed=2)
    t.fit(X, Y)
    assert t.scorer(Xt, np.zeros((5, 3))) is None  # the torch engine: the caller predicts and scores


@needs_cc
@pytest.mark.parametrize("d_out", [1, 2, 5])
def test_the_c_score_is_numpys_for_any_number_of_outputs(d_out):
    """numpy sums a single output's column pairwise and several in row order: the C score follows."""
    rng = np.random.default_rng(d_out)
    dims, members = [6, 8, d_out], 3
    theta = torch.randn(members * fused._params(dims), generator=torch.Generator().manual_seed(d_out)) * 0.5
    for rows in (3, 200, 2314):
        x, y = rng.normal(size=(rows, 6)), rng.normal(size=(rows, d_out))
        ym, ys = rng.normal(size=d_out), rng.uniform(0.1, 2.0, size=d_out)
        pred = fused.predict(dims, members, theta, x)[0] * ys + ym
        got = fused.Scorer(dims, members, theta, x, y, ym, ys)()
        assert got == (metrics.mse(pred, y), metrics.r2(pred, y))


def test_member_finiteness_is_per_element():
    """A member is rolled back for a non-finite weight, not for finite weights whose sum overflows."""
    t = Trainer(stack_from(6, 3, (4,)), 3, torch.Generator().manual_seed(0), 1e-3)
    assert t._member_finite() == [True, True, True]
    t.params[0][0][0].fill_(3e38)  # member 0: huge but finite (their sum is inf)
    t.params[1][0][2, 1, 0] = float("nan")  # member 2: one NaN in the output layer
    assert t._member_finite() == [True, True, False]


def test_runs_in_lockstep_give_the_fused_bits_of_the_runs_alone(dagon_csv):
    stream = make_stream(load_dagon(dagon_csv), buffer=40, limit=60)
    config = ModelConfig(hidden=(16, 16), members=5, engine="fused")
    runs = [(s, seed) for s in ("fifo", "riro", "greedy") for seed in (0, 1)]
    alone = [run_stream(_learner(s, seed, config), stream) for s, seed in runs]
    together = run_streams([_learner(s, seed, config) for s, seed in runs], stream)
    for (s, seed), a, b in zip(runs, alone, together):
        for c in METRIC_COLUMNS:
            np.testing.assert_array_equal(b.metrics[c], a.metrics[c], err_msg=f"{s} seed {seed}: {c}")


@needs_cc
def test_the_stream_learns_as_with_the_torch_engine(dagon_csv):
    """Whole runs: early-stopping decisions are chaotic in the last bits, so the two engines' runs part
    like two seeds do; what must agree is how well they learn. FIFO over 200 points, 4 seeds: the
    mean cumulative MSE within 10% (a wrong gradient or step is off by far more), and every run
    within the spread of the torch engine's own seeds."""
    stream = make_stream(load_dagon(dagon_csv), buffer=40, limit=200)
    got = {}
    for engine in ("torch", "fused"):
        config = ModelConfig(hidden=(16, 16), members=5, engine=engine)
        got[engine] = [run_stream(_learner("fifo", s, config), stream).summary["cumulative_mse"] for s in range(4)]
    t, f = np.array(got["torch"]), np.array(got["fused"])
    assert f.mean() == pytest.approx(t.mean(), rel=0.10)
    assert (f > t.min() * 0.8).all() and (f < t.max() * 1.25).all()


@needs_cc
def test_replay_engine_option_and_its_errors(tmp_path, dagon_csv, capsys):
    base = ["replay", "--data", str(dagon_csv), "--strategy", "fifo,riro", "--seeds", "0,1", "--limit", "25"]
    base += ["--hidden", "8,8", "--members", "3", "--workers", "0", "--no-progress", "--engine", "fused"]
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    assert main([*base, "--batch", "1", "--out", str(tmp_path / "p")]) == 0
    for rel in ("ensemble/fifo/seed0", "ensemble/riro/seed1"):
        a = json.loads((tmp_path / "b" / rel / "summary.json").read_text())
        b = json.loads((tmp_path / "p" / rel / "summary.json").read_text())
        assert a["cumulative_mse"] == b["cumulative_mse"] and a["config"]["model"]["engine"] == "fused"
    assert main([*base[:-1], "cuda", "--out", str(tmp_path / "x")]) == 2
    assert "--engine" in capsys.readouterr().err
    with pytest.raises(ValueError, match="engine"):
        ModelConfig(engine="cuda")


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "--engine", "fused", "--limit", "5"],
        ["track", "--engine", "fused", "--duration", "5", "--warmup", "1"],
        ["benchmark", "--quick", "--controllers", "pid(engine=fused)"],  # a row's own engine
    ],
)
def test_no_compiler_is_one_line_and_exit_2(tmp_path, dagon_csv, argv):
    env = {**os.environ, "CC": "no-such-cc", "AUV_CACHE_DIR": str(tmp_path / "cache"), "AUV_DAGON_CSV": str(dagon_csv)}
    cmd = [sys.executable, "-c", "import sys; from experiments.cli import main; sys.exit(main())", *argv]
    cmd += ["--out", str(tmp_path / "o")]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    assert done.returncode == 2
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and "--engine fused" in err[0] and "no-such-cc" in err[0] and "Traceback" not in done.stderr
    assert not (tmp_path / "o").exists()  # nothing started


@needs_cc
def test_tune_with_the_fused_engine_writes_it_into_best_toml(tmp_path, dagon_csv):
    import tomllib

    out = tmp_path / "t"
    args = ["tune", "--data", str(dagon_csv), "--strategy", "fifo", "--trials", "2", "--engine", "fused"]
    args += ["--buffer", "20", "--limit", "4", "--workers", "0", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    table = tomllib.loads((out / "best.toml").read_text())["ensemble"]["fifo"]
    assert table["engine"] == "fused"
    assert main([*args[:-2], "--engine", "torch", "--out", str(out)]) == 2  # another objective: refused
    pre = tmp_path / "presets.toml"
    pre.write_text((out / "best.toml").read_text())
    base = ["replay", "--data", str(dagon_csv), "--strategy", "fifo", "--seeds", "0", "--buffer", "20"]
    base += ["--limit", "4", "--eval-split", "val", "--workers", "0", "--no-progress", "--presets", str(pre)]
    assert main([*base, "--out", str(tmp_path / "r")]) == 0
    summary = json.loads((tmp_path / "r" / "ensemble" / "fifo" / "seed0" / "summary.json").read_text())
    assert summary["config"]["model"]["engine"] == "fused"


@needs_cc
def test_track_trains_its_anchored_learner_on_the_fused_engine(tmp_path, monkeypatch):
    """auv track --engine fused: every retrain of the closed loop's anchored residual is one C call
    with its anchor (none on the default torch engine), and the closed loop tracks as on torch's."""
    calls: list[bool] = []
    real = fused.fit

    def spy(run, *a, **k):
        calls.append(bool(run._anchor))
        return real(run, *a, **k)

    monkeypatch.setattr(fused, "fit", spy)
    args = ["track", "--duration", "35", "--warmup", "30", "--horizon", "6", "--buffer", "40", "--no-progress"]
    assert main([*args, "--engine", "fused", "--out", str(tmp_path / "f")]) == 0
    fits = len(calls)
    assert fits > 50 and all(calls)
    calls.clear()
    assert main([*args, "--out", str(tmp_path / "t")]) == 0
    assert not calls
    f, t = (json.loads((tmp_path / d / "summary.json").read_text()) for d in "ft")
    assert (f["config"]["engine"], t["config"]["engine"]) == ("fused", "torch")
    assert f["retrains"] == t["retrains"] and f["retrains"] <= fits <= f["retrains"] + 2  # plus the first fits
    for key in ("rmse_total", "estimate_rmse_total"):
        assert f[key] == pytest.approx(t[key], rel=0.1), key
