"""Thruster health (issue 35): the speeds that give a share of the thrust, the Kalman filter and its step
detector on points of a known vehicle, the model seen through the healths in every planner path, and the
closed loop reporting them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dynamics.learned.health import HealthAdjusted, HealthSettings, ThrusterHealth
from dynamics.learned.models import ModelConfig
from dynamics.learned.online import LearnerSettings, build_learner
from dynamics.learned.physics import PhysicsResidual
from dynamics.plant.equations import Plant
from dynamics.plant.params import dagon, load_vehicle
from dynamics.settings import ConfigError
from experiments.cli import main
from mpc.predictors import LearnedPredictor, dense_jacobians, fused_rollout, jacobians, rollout

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def plant() -> Plant:
    return Plant(dagon())


@pytest.mark.parametrize("vehicle", ["dagon", "bluerov2-heavy"])
def test_speeds_for_give_the_share_of_the_thrust(vehicle):
    p = Plant(dagon() if vehicle == "dagon" else load_vehicle(vehicle))
    N = p.params.n_thrusters
    rng = np.random.default_rng(0)
    n = rng.uniform(p.params.n_min, p.params.n_max, (200, N))
    for h in (1.0, 0.75, 0.3, 0.0):
        ne = p.speeds_for(n, np.full(N, h))
        np.testing.assert_allclose(p.gains(ne), h * p.gains(n), atol=1e-9)
        assert np.all(np.abs(ne) <= np.abs(n) + 1e-12)  # a weaker thruster is a slower one, never a reversed one
    np.testing.assert_allclose(p.speeds_for(n, np.ones(N)), n, atol=1e-12)
    # torch: the same, and differentiable at zero command (the QP linearises about a vehicle at rest)
    z = torch.zeros(3, N, requires_grad=True)
    p.speeds_for(z, np.full(N, 0.5)).sum().backward()
    assert torch.isfinite(z.grad).all() and (z.grad > 0).all()


def _points(plant: Plant, eff: np.ndarray, k: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """k learning points of ``plant`` with its thrusters at efficiencies ``eff`` [k, N] (or [N]): commands
    and velocities that wander, each target the (5, 8, 9, 8, 5) / 35 mean of the accelerations of the five
    periods around it (as the closed loop's slopes are) with noise at the closed loop's level (0.004)."""
    N = plant.params.n_thrusters
    eff = np.broadcast_to(eff, (k + 4, N))
    n = np.clip(np.cumsum(rng.normal(0, 1.0, (k + 4, N)), 0), plant.params.n_min * 0.8, plant.params.n_max * 0.8)
    nu = 0.2 * np.tanh(np.cumsum(rng.normal(0, 0.05, (k + 4, 3)), 0))
    a = plant.accel_batch(nu, np.stack([plant.speeds_for(n[i], eff[i]) for i in range(k + 4)]))
    w = np.array([5.0, 8.0, 9.0, 8.0, 5.0]) / 35.0
    y = np.stack([w @ a[i : i + 5] for i in range(k)]) + rng.normal(0, 0.004, (k, 3))
    return np.hstack([nu[2 : k + 2], n[2 : k + 2]]), y


def test_a_step_in_a_thruster_is_found_within_five_seconds_and_no_healthy_one_falls(plant):
    """On points of the file's own vehicle (the model right), thruster 2 losing all its thrust at point
    400: its health below 0.3 within 5 s (20 points of 0.25 s), the others above 0.8 throughout; without a
    fault no health leaves [0.85, 1.15]."""
    model = PhysicsResidual(6, 3, ModelConfig(), plant=plant)  # no residual fit: the file's plant
    rng = np.random.default_rng(3)
    for fault in (False, True):
        health = ThrusterHealth(plant, plant.dt)
        eff = np.ones((604, 3))
        if fault:
            eff[402:, 1] = 0.0  # from point 400 on (the targets' windows reach two periods back)
        X, Y = _points(plant, eff, 600, rng)
        H = []
        for x, y in zip(X, Y):
            health.update(x, y, model)
            H.append(health.h.copy())
        H = np.array(H)
        assert np.all(H[:400] > 0.85) and np.all(H[:400] < 1.15)
        if not fault:
            assert np.all(H > 0.85) and np.all(H < 1.15)
            assert health.steps == 0
            continue
        seen = np.flatnonzero(H[400:, 1] < 0.3)
        assert len(seen) and seen[0] <= 20, seen[:3]
        assert np.all(H[420:, 1] < 0.3)
        assert np.all(H[:, [0, 2]] > 0.8)


def test_the_healths_reach_every_planner_path(plant):
    """With a health below 1, the fused rollout and the dense Jacobians (what the planners use) equal the
    generic torch path through ``torch_forward``, and a dead thruster has no effect on the prediction."""
    learner = build_learner(LearnerSettings(buffer=30, max_epochs=3), seed=0, prior="physics", plant=plant)
    rng = np.random.default_rng(1)
    X, Y = _points(plant, np.ones(3), 30, rng)
    learner.warm_start(X, Y + rng.normal(0, 0.01, Y.shape))  # a residual that is not zero
    health = learner.health
    assert health is not None
    health.h = np.array([1.0, 0.0, 0.6])
    acting = learner.acting
    assert isinstance(acting, HealthAdjusted)
    U = torch.as_tensor(rng.uniform(-8, 8, (5, 7, 3)), dtype=torch.float32)
    x0 = np.array([0.2, 0.01, -0.05])
    pred = LearnedPredictor(acting, plant.dt)
    fused = fused_rollout(acting.dense_params(), plant.dt, x0, U)
    generic = rollout(pred, x0, U, copies=acting.copies)  # the per-step torch path
    torch.testing.assert_close(fused, generic, atol=2e-5, rtol=1e-4)
    # thruster 2 dead: any command of it predicts as zero
    U2 = U.clone()
    U2[..., 1] = 0.0
    torch.testing.assert_close(fused_rollout(acting.dense_params(), plant.dt, x0, U2), fused, atol=1e-6, rtol=0)
    Xs = torch.as_tensor(rng.normal(0, 0.1, (4, 3)), dtype=torch.float32)
    Us = U[0, :4]
    Fd, Jxd, Jud = dense_jacobians(acting.dense_params(), Xs, Us)
    Fg, Jxg, Jug = jacobians(pred, Xs, Us)
    torch.testing.assert_close(Fd, Fg, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(Jud, Jug, atol=1e-4, rtol=1e-3)
    assert torch.all(Jud[:, :, 1] == 0)  # the QP sees no use in the dead thruster: it re-allocates
    # the learner stores what the thrusters delivered: thruster 2's speed as zero
    x, y = X[0], Y[0]
    d = learner.offer(x, y)
    assert d.slot is not None and learner.buffer.X[d.slot, 4] == 0.0


def test_health_settings_are_checked(capsys):
    with pytest.raises(ConfigError) as e:
        HealthSettings(health_rate=0)
    assert e.value.key == "health_rate"
    with pytest.raises(ConfigError) as e:
        HealthSettings(health="maybe")
    assert e.value.key == "health"
    assert not HealthSettings(health="off").enabled
    assert main(["track", "--health-rate", "-1", "--duration", "80"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--health-rate" in err[0]


def test_track_reports_the_healths(tmp_path):
    """auv track with a thruster losing half its thrust: the time series has a health per thruster, the
    summary the time to see it and the healths' least values, the bag a /learner/thruster_health topic; with
    --health off there is none."""
    out = tmp_path / "on"
    args = ["track", "--scenario", "thruster-degradation@50", "--duration", "90", "--warmup", "30", "--no-progress"]
    assert main([*args, "--out", str(out), "--format", "mcap"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert len(s["health_final"]) == 3 and len(s["health_min"]) == 3
    assert s["health_detect_s"][0] is not None and s["health_detect_s"][0] < 5.0
    assert s["health_final"][0] < 0.7 and s["health_min_unfaulted"] > 0.8
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert {"health_n1", "health_n2", "health_n3"} <= set(header)
    from .test_mcap import read_bag

    bag = read_bag(out / "timeseries")
    assert "/learner/thruster_health" in bag
    off = tmp_path / "off"
    assert main([*args, "--out", str(off), "--health", "off"]) == 0
    s_off = json.loads((off / "summary.json").read_text())
    assert "health_final" not in s_off


def _rmse(tmp_path, name: str, *args: str) -> dict:
    out = tmp_path / name
    assert main(["track", *args, "--out", str(out), "--no-progress"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_the_default_on_a_thruster_failure_and_on_a_wrong_prior_vehicle(tmp_path):
    """The default closed loop (issue 35): on the BlueROV2 with thruster 2 stopping at 50 s (a tune case of
    the health), its health is below 0.3 within 5 s, the others stay above 0.8, and the default's RMSE is
    below PID's and under half of what it is without the health (measured 0.0053 against 0.0349 and PID's
    0.04 over 150 s); on Dagon's file driving a vehicle with thruster 1 reversed (wrong-reversed-1), it is
    within 1.3x the better of --prior physics and --prior none."""
    rov = ["--vehicle", "bluerov2-heavy", "--scenario", "thruster-failure@50", "--duration", "110", "--warmup", "40"]
    on = _rmse(tmp_path, "on", *rov)
    off = _rmse(tmp_path, "off", *rov, "--health", "off")
    pid = _rmse(tmp_path, "pid", *rov, "--controller", "pid")
    assert on["health_detect_s"][0] is not None and on["health_detect_s"][0] <= 5.0
    assert on["health_min_unfaulted"] > 0.8
    assert on["rmse_total"] < 0.5 * off["rmse_total"] and on["rmse_total"] < pid["rmse_total"]
    wrong = ["--params", "wrong-reversed-1", "--reference", "steps", "--duration", "120", "--warmup", "40"]
    auto = _rmse(tmp_path, "auto", *wrong)
    physics = _rmse(tmp_path, "physics", *wrong, "--prior", "physics")
    none = _rmse(tmp_path, "none", *wrong, "--prior", "none")
    assert auto["rmse_total"] <= 1.3 * min(physics["rmse_total"], none["rmse_total"])
