"""The linear MPC's soft state bound: the vehicle's steady speed envelope, not Dagon's 0.6 m/s, and a
setting that overrides it (issue 34)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dynamics.plant.equations import Plant, PlantState
from dynamics.plant.params import dagon, load_vehicle
from dynamics.settings import ConfigError
from experiments.cli import main
from mpc.base import Limits, speed_envelope, thrust_accel
from mpc.baselines import CRUISE_SHARE, LQR
from mpc.build import make_controller
from mpc.disturbance import OffsetFree
from mpc.linear import ENVELOPE_MARGIN, LinearSettings

torch.set_num_threads(1)

BLUEROV = "bluerov2-heavy"


@pytest.fixture(scope="module")
def bluerov() -> Plant:
    return Plant(load_vehicle(BLUEROV))


def test_the_speed_envelope_bounds_every_steady_motion_and_is_reached():
    """Every velocity whose steady command is within the limits lies inside the envelope, and the
    envelope's edge on each axis is held by some command (Dagon's, where the old constant came from)."""
    plant = Plant(dagon())
    env = speed_envelope(plant)
    np.testing.assert_allclose(env, [0.596, 0.235, 1.315], rtol=0.02)
    axes = [np.linspace(-1.25 * e, 1.25 * e, 81) for e in env]  # a lattice 3% of the envelope apart
    nu = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    held = nu[plant.reachable(nu)]
    assert len(held) > 1000
    assert np.all(np.abs(held) <= env * 1.001)
    # the edge: within 4% of the envelope on each axis the lattice holds a steady motion
    assert np.all(np.abs(held).max(0) >= 0.96 * env)
    np.testing.assert_allclose(Limits.from_plant(plant).speeds, env)


def test_the_bluerov_envelope_is_its_own(bluerov):
    env = Limits.from_plant(bluerov).speeds
    assert env is not None
    np.testing.assert_allclose(env, [0.832, 0.709, 4.406], rtol=0.01)
    assert bluerov.reachable(np.array([0.99 * env[0], 0, 0])) and not bluerov.reachable(np.array([1.01 * env[0], 0, 0]))


@pytest.fixture(scope="module")
def fast_dagon() -> Plant:
    """Dagon with a third of its damping: it holds 1.48 m/s in surge (Dagon 0.6)."""
    p = dagon()
    return Plant(replace(p, d_lin=0.3 * p.d_lin, d_quad=0.3 * p.d_quad))


def _surge(plant: Plant, settings: LinearSettings, target: float, steps: int, nominal: Plant | None = None) -> float:
    """The mean surge speed over the last 2 s of the oracle QP's closed loop on the true plant (limits
    from ``nominal``, the vehicle file, default the plant itself)."""
    limits = Limits.from_plant(plant if nominal is None else nominal)
    c = make_controller("oracle-linear", nominal or plant, None, limits, settings, truth=plant)
    ref = np.tile([target, 0.0, 0.0], (settings.horizon, 1))
    state, prev = PlantState.at([0.0, 0.0, 0.0], n_thrusters=plant.params.n_thrusters), np.zeros(len(limits.n_min))
    u = []
    for k in range(steps):
        c.observe(k * plant.dt, state, prev)
        cmd, _ = c.act(state.nu[0], ref, k * plant.dt)
        prev = limits.clip(cmd, prev)
        state = plant.step(state, prev[None])
        u.append(float(state.nu[0, 0]))
    return float(np.mean(u[-int(round(2.0 / plant.dt)) :]))


def test_the_oracle_qp_reaches_a_surge_set_point_above_dagons_cap(bluerov):
    """A faster vehicle and a 0.75 m/s surge set point it can hold: the oracle QP reaches it (it stopped
    at about 0.63 m/s under the old fixed bound 0.6, 0.5, 1.2, which the setting still gives)."""
    target = 0.75
    assert bluerov.reachable(np.array([target, 0.0, 0.0]))
    s = LinearSettings(horizon=15)
    assert _surge(bluerov, s, target, 250) == pytest.approx(target, rel=0.02)
    capped = _surge(bluerov, LinearSettings(horizon=15, state_bound=(0.6, 0.5, 1.2)), target, 250)
    assert 0.6 < capped < 0.68


def test_an_oracle_on_a_faster_simulated_vehicle_takes_the_truths_envelope(fast_dagon):
    """``--params`` a faster vehicle than the file: the oracle QP plans with the truth's envelope and
    reaches 0.9 m/s (under the Dagon file's 0.66 m/s bound it would stop short); a learned row keeps
    the file's."""
    nominal = Plant(dagon())
    limits = Limits.from_plant(nominal)
    oracle = make_controller("oracle-linear", nominal, None, limits, LinearSettings(horizon=3), truth=fast_dagon)
    np.testing.assert_allclose(oracle.state_bound, ENVELOPE_MARGIN * speed_envelope(fast_dagon))
    np.testing.assert_allclose(oracle.disturbance.limit, thrust_accel(fast_dagon))
    assert speed_envelope(fast_dagon)[0] > 1.4
    nom = make_controller("nominal-linear", nominal, None, limits, LinearSettings(horizon=3), truth=fast_dagon)
    np.testing.assert_allclose(nom.state_bound, ENVELOPE_MARGIN * np.asarray(limits.speeds))
    assert _surge(fast_dagon, LinearSettings(horizon=20), 0.9, 240, nominal=nominal) == pytest.approx(0.9, rel=0.02)


def test_the_disturbance_bound_is_the_vehicles_full_thrust(bluerov):
    """The offset-free estimate is clipped at the acceleration full thrust gives on each axis (it was
    Dagon's 0.2 m/s^2 and rad/s^2 for every vehicle): a 1 m/s^2 surge miss on the BlueROV is kept."""
    for plant in (Plant(dagon()), bluerov):
        acc = thrust_accel(plant)
        G = plant.thrust_map()
        for a in range(3):  # each thruster at the limit that pushes axis a one way, then the other, at rest
            ahead = np.where(G[:, a] > 0, plant.n_max, plant.n_min)
            astern = np.where(G[:, a] > 0, plant.n_min, plant.n_max)
            got = plant.accel(np.zeros((2, 3)), np.stack([ahead, astern]))[:, a]
            assert max(got[0], -got[1]) == pytest.approx(acc[a], rel=1e-9)
    np.testing.assert_allclose(thrust_accel(Plant(dagon())), [0.103, 0.050, 0.537], rtol=0.01)
    limits = Limits.from_plant(bluerov)
    assert limits.accel is not None and limits.accel[0] > 5
    for torch_state in (False, True):
        d = OffsetFree(1.0, 0.1, limits.accel, torch_state=torch_state)
        zero = torch.zeros(3) if torch_state else np.zeros(3)
        miss = torch.tensor([0.1, 0.0, -10.0]) if torch_state else np.array([0.1, 0.0, -10.0])
        d.expect(zero)
        d.update(miss)  # 1 m/s^2 surge, -100 rad/s^2 yaw
        b = d.numpy()
        assert b[0] == pytest.approx(1.0, rel=1e-6) and b[2] == pytest.approx(-limits.accel[2], rel=1e-6)
    assert np.all(np.isinf(OffsetFree(0.5, 0.1).limit))  # no vehicle known: no clip


def test_lqr_linearises_at_a_share_of_the_vehicles_surge_envelope(bluerov):
    for plant in (Plant(dagon()), bluerov):
        limits = Limits.from_plant(plant)
        assert limits.speeds is not None
        lqr = LQR(plant, limits)
        np.testing.assert_allclose(lqr.operating_point, [CRUISE_SHARE * limits.speeds[0], 0, 0])
    assert LQR(bluerov, limits).operating_point[0] == pytest.approx(0.208, abs=0.002)
    assert LQR(Plant(dagon()), Limits(limits.n_min[:3], limits.n_max[:3], limits.rate[:3])).operating_point[
        0
    ] == pytest.approx(0.149, abs=0.002)


def test_the_state_bound_setting_overrides_the_vehicles_and_is_checked(bluerov):
    limits = Limits.from_plant(bluerov)
    assert limits.speeds is not None
    np.testing.assert_allclose(LinearSettings().bound(limits), ENVELOPE_MARGIN * limits.speeds)
    np.testing.assert_allclose(LinearSettings(state_bound=(1, 0.5, 2)).bound(limits), [1.0, 0.5, 2.0])
    bare = Limits(limits.n_min, limits.n_max, limits.rate)  # no vehicle known: no state bound
    assert np.all(np.isinf(LinearSettings().bound(bare)))
    c = make_controller("oracle-linear", bluerov, None, limits, LinearSettings(horizon=3, state_bound=(0.7, 0.4, 3)))
    np.testing.assert_allclose(c.state_bound, [0.7, 0.4, 3.0])
    for bad, why in [((0.5, 0.5), "three values"), ((0.0, 1, 1), "(0, 1000]"), ((1, float("nan"), 1), "got nan")]:
        with pytest.raises(ConfigError, match=None) as err:
            LinearSettings(state_bound=bad)
        assert err.value.key == "state_bound" and why in err.value.message


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--state-bound", "0.8,0.5"], "--state-bound: expected 3 comma-separated values"),
        (["--state-bound", "0.8,-0.5,1"], "--state-bound: must be a number in (0, 1000]"),
    ],
)
def test_a_bad_state_bound_is_refused_by_its_option(argv, message, capsys, tmp_path):
    assert main(["track", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_bad_state_bound_in_a_config_file_is_refused_by_its_key(capsys, tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text("[linear]\nstate_bound = [0.9, 0.0, 1.2]\n")
    assert main(["track", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "run.toml:2: [linear] key 'state_bound': must be a number in (0, 1000]" in err
