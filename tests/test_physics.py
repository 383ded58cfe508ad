"""The physics-informed model: the calibrated plant plus a residual learned online."""

import numpy as np
import pytest
import torch

from dynamics.learned.models import ModelConfig, make_model
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, dagon
from mpc.predictors import LearnedPredictor, fused_rollout, jacobians

CFG = ModelConfig(hidden=(16, 16), members=4, samples=4)


def data(plant, n=400, seed=0):
    rng = np.random.default_rng(seed)
    X = np.concatenate([rng.uniform(-0.3, 0.3, (n, 3)), rng.uniform(-10, 10, (n, 3))], 1)
    return X, plant.accel(X[:, :3], X[:, 3:])


@pytest.mark.parametrize("base", ["ensemble", "dropout", "flipout"])
def test_it_is_the_nominal_plant_plus_a_residual_fitted_on_what_the_plant_gets_wrong(base):
    nominal = Plant(dagon())
    truth = Plant(PlantParams.load("heavy"))  # the data come from another vehicle
    X, Y = data(truth)
    m = make_model("physics", 6, 3, CFG, seed=0, base=base)
    mean0, std0 = m.predict(X[:5])
    np.testing.assert_allclose(mean0, nominal.accel(X[:5, :3], X[:5, 3:]), atol=1e-12)  # before a fit: the plant
    assert np.all(std0 == 0) and m.fitted and np.all(m.uncertainty(X[:5]) == 0)
    m.fit(X, Y, max_epochs=60)
    mean, std = m.predict(X)
    if base == "ensemble":  # (dropout and flipout draw new passes at every call)
        residual = m.base.predict(X)[0]
        np.testing.assert_allclose(mean, nominal.accel(X[:, :3], X[:, 3:]) + residual, atol=1e-9)
    err_nominal = np.mean((nominal.accel(X[:, :3], X[:, 3:]) - Y) ** 2)
    assert np.mean((mean - Y) ** 2) < 0.5 * err_nominal  # the residual learned the heavier vehicle
    assert np.all(std > 0) and m.sample(X[:3]).shape == (m.copies, 3, 3)
    xt = torch.tensor(np.repeat(X[None, :7], m.copies, 0), dtype=torch.float32)
    if base == "ensemble":  # deterministic members: torch_forward is predict's function
        np.testing.assert_allclose(m.torch_forward(xt).mean(0).numpy(), mean[:7], rtol=1e-4, atol=1e-6)


def test_the_fused_rollout_and_the_linearisation_include_the_physics():
    plant = Plant(dagon())
    X, Y = data(plant, seed=1)
    m = make_model("physics", 6, 3, CFG, seed=0)
    m.fit(X, 1.2 * Y, max_epochs=20)
    pred = LearnedPredictor(m, plant.dt)
    U = torch.randn(16, 7, 3) * 5
    x0 = np.array([0.1, -0.05, 0.2])
    x = torch.tensor(x0, dtype=torch.float32).reshape(1, 1, 3).expand(m.copies, 16, 3)
    out = [x]
    for k in range(7):
        x = pred.step(x, U[:, k])
        out.append(x)
    np.testing.assert_allclose(
        fused_rollout(m.dense_params(), plant.dt, x0, U).numpy(), torch.stack(out, 2).numpy(), atol=1e-5
    )
    # the linear MPC's Jacobians: the nominal's plus the residual's
    Xs, Us = torch.rand(6, 3) * 0.4 - 0.2, torch.rand(6, 3) * 16 - 8
    _, Jx, Ju = jacobians(pred, Xs, Us)
    _, Jx_r, Ju_r = jacobians(LearnedPredictor(m.base, plant.dt), Xs, Us)
    xu = torch.cat([Xs, Us], 1).double().requires_grad_(True)
    Jn = torch.autograd.functional.jacobian(lambda z: plant.accel(z[:3], z[3:]), xu[0].detach())
    np.testing.assert_allclose(Jx[0].numpy(), (Jx_r[0] + Jn[:, :3]).numpy(), rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(Ju[0].numpy(), (Ju_r[0] + Jn[:, 3:]).numpy(), rtol=1e-3, atol=1e-6)


def test_the_prior_physics_loop_acts_from_the_first_step():
    """No open-loop excitation: the nominal plant plans until the residual's first fit."""
    from experiments.closed_loop import TrackConfig, run_track

    cols, s = run_track(TrackConfig.of(controller="linear", prior="physics", duration=45.0, warmup=20.0, buffer=40))
    assert not np.any(cols["status"] == "open-loop") and s["retrains"] > 0 and s["fallbacks"] == 0
    assert s["rmse_total"] < 0.02


@pytest.mark.parametrize("name", ["ensemble", "physics"])
def test_the_written_out_jacobians_equal_autograd(name):
    from mpc.predictors import dense_jacobians

    plant = Plant(dagon())
    X, Y = data(plant, seed=2)
    m = make_model(name, 6, 3, CFG, seed=1)
    m.fit(X, 1.1 * Y, max_epochs=15)
    pred = LearnedPredictor(m, plant.dt)
    Xs, Us = torch.rand(9, 3) * 0.4 - 0.2, torch.rand(9, 3) * 16 - 8
    F, Jx, Ju = jacobians(pred, Xs, Us)  # autograd through torch_forward
    F2, Jx2, Ju2 = dense_jacobians(m.dense_params(), Xs, Us)
    np.testing.assert_allclose(F2.numpy(), F.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(Jx2.numpy(), Jx.numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(Ju2.numpy(), Ju.numpy(), rtol=1e-4, atol=1e-7)


def narrow_noise(plant, seed=0):
    """A buffer of a vehicle near rest (the closed loop's first points): pure sensor noise to fit."""
    rng = np.random.default_rng(seed)
    X = np.concatenate([rng.normal(0, 0.003, (100, 3)), rng.normal(0, 0.5, (100, 3))], 1)
    return X, plant.accel(X[:, :3], X[:, 3:]) + rng.normal(0, 0.005, (100, 3))


@pytest.mark.parametrize("base", ["ensemble", "dropout", "flipout"])
def test_a_first_fit_near_rest_does_not_make_the_residual_swamp_the_physics_elsewhere(base):
    plant = Plant(dagon())
    X, Y = narrow_noise(plant)
    rng = np.random.default_rng(1)
    wide = np.concatenate([rng.uniform(-0.3, 0.3, (200, 3)), rng.uniform(-10, 10, (200, 3))], 1)
    rms = {}
    for floor in (True, False):
        m = make_model("physics", 6, 3, CFG, seed=0, base=base)
        if not floor:
            m.base.scale_floor = None  # what the scaler did before: the buffer's own spread
        m.fit(X, Y, max_epochs=20)
        r = m.predict(wide)[0] - plant.accel(wide[:, :3], wide[:, 3:])
        rms[floor] = np.sqrt(np.mean(r**2))
        if floor:  # the inputs are scaled at least by the vehicle's velocity and thrust scales
            assert np.all(m.base.x_scaler.std[:3] >= [0.1, 0.05, 0.15])
            assert np.all(m.base.x_scaler.std[3:] >= (np.asarray(plant.params.n_max) - plant.params.n_min) / 6 - 1e-12)
    assert rms[True] < 0.004  # below the noise it was fitted on (0.005), over the whole range
    assert rms[True] < 0.6 * rms[False]


def test_the_residual_starts_at_zero_and_its_anchor_pulls_back_to_zero():
    plant = Plant(dagon())
    X, Y = narrow_noise(plant, seed=2)
    m = make_model("physics", 6, 3, CFG, seed=0)
    w, b = m.base.trainer.params[-1]
    assert torch.all(w == 0) and torch.all(b == 0)  # the output layer: R = 0 until trained
    spread = {}
    for anchor in (0.0, 300.0):
        m = make_model("physics", 6, 3, CFG, seed=0)
        m.set_anchor(anchor)
        m.fit(X, Y, max_epochs=50)
        r = m.predict(X)[0] - plant.accel(X[:, :3], X[:, 3:])
        spread[anchor] = np.sqrt(np.mean((r - r.mean(0)) ** 2))  # how much of the noise it fitted
    assert spread[300.0] < 0.3 * spread[0.0]


def test_the_physics_prior_anchors_its_first_fit_at_the_zero_output_layer():
    from dynamics.learned.online import LearnerSettings, build_learner, default_anchor

    learner = build_learner(LearnerSettings(), 0, "physics", anchor=default_anchor("physics"))
    tr = learner.model.base.trainer
    assert default_anchor("physics") == 10.0 and default_anchor("none") == 0.0 == default_anchor("dagon")
    assert tr.anchor is not None and torch.equal(tr.anchor, tr.theta)  # set before any fit
    w, b = tr.params[-1]
    assert torch.all(w == 0) and torch.all(b == 0)  # so the pull is toward a zero output layer
    assert build_learner(LearnerSettings(), 0, "physics").model.base.trainer.anchor is None
