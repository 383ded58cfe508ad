"""The physics plant: energy, symmetry, integration order, thrusters, parameter checks and files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynamics.plant.equations import Conditions, Plant, PlantState
from dynamics.plant.params import DAGON_PARAMS, ParamError, PlantParams, ThrusterParams, dagon


@pytest.fixture(scope="module")
def plant() -> Plant:
    return Plant(dagon())


def random_nu(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform([-0.5, -0.35, -1.0], [0.5, 0.35, 1.0], (n, 3))


def test_calibrated_parameters_are_physical():
    p = dagon()
    assert np.allclose(p.M, p.M.T)
    assert np.linalg.eigvalsh(p.M).min() > 0
    assert np.all(p.d_lin >= 0) and np.all(p.d_quad >= 0)
    for t in p.thrusters:
        assert min(t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad) >= 0
    assert 0.24 < p.dt < 0.26


def test_coriolis_and_lift_do_no_work_damping_dissipates(plant):
    nu = random_nu(500)
    f = plant.forces(nu)  # -C nu - D nu + L nu
    power = np.sum(nu * f, axis=1)
    damping = np.sum(nu * (plant.params.d_lin + plant.params.d_quad * np.abs(nu)) * nu, axis=1)
    np.testing.assert_allclose(power, -damping, rtol=1e-9, atol=1e-12)
    assert np.all(power <= 0)


def test_kinetic_energy_never_increases_without_thrust(plant):
    state = PlantState.at(random_nu(64, seed=1))
    e_prev = plant.kinetic_energy(state.nu)
    for _ in range(200):
        state = plant.step(state, np.zeros((64, 3)))
        e = plant.kinetic_energy(state.nu)
        assert np.all(e <= e_prev + 1e-15)
        e_prev = e
    assert e_prev.max() < 0.05 * plant.kinetic_energy(random_nu(64, seed=1)).max()


def test_mirror_symmetry_of_a_symmetric_plant():
    """A port/starboard-symmetric vehicle (diagonal M, no lift, mirrored thrusters): mirrored
    inputs give mirrored motion (u, v, r) -> (u, -v, -r)."""
    th = lambda a, arm: ThrusterParams(
        alpha=a,
        arm=arm,
        k_fwd_lin=0.02,
        k_fwd_quad=0.02,
        k_rev_lin=0.02,  # noqa: E731
        k_rev_quad=0.02,
        n_min=-10,
        n_max=10,
        tau=0.0,
    )
    p = PlantParams(
        M=np.diag([80.0, 110.0, 20.0]),
        d_lin=np.array([10.0, 20.0, 3.0]),
        d_quad=np.array([5.0, 15.0, 2.0]),
        lift=np.zeros((3, 3)),
        thrusters=(th(0.3, 0.5), th(-0.3, -0.5), th(np.pi / 2, 0.0)),
    )
    pl = Plant(p)
    rng = np.random.default_rng(0)
    n = rng.uniform(-10, 10, (50, 3))
    nu = random_nu(50, seed=2)
    mirror_nu = nu * [1, -1, -1]
    mirror_n = np.stack([n[:, 1], n[:, 0], -n[:, 2]], 1)
    a = pl.accel(nu, n)
    b = pl.accel(mirror_nu, mirror_n)
    np.testing.assert_allclose(b, a * [1, -1, -1], atol=1e-12)


def test_rk4_converges_at_fourth_order(plant):
    nu0 = random_nu(4, seed=3)
    n = np.random.default_rng(4).uniform(-10, 10, (4, 3))

    def integrate(h, T=2.0):
        nu = nu0.copy()
        for _ in range(int(round(T / h))):
            nu, _ = plant.rk4(nu, n, h)
        return nu

    ref = integrate(0.25 / 256)
    errs = [np.abs(integrate(h) - ref).max() for h in (0.25, 0.125, 0.0625)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.6), (errs, orders)


def test_numpy_torch_and_batch_agree(plant):
    nu = random_nu(32, seed=5)
    n = np.random.default_rng(6).uniform(-12, 12, (32, 3))
    a = plant.accel(nu, n)
    at = plant.accel(torch.tensor(nu), torch.tensor(n)).numpy()
    np.testing.assert_allclose(at, a, rtol=1e-12, atol=1e-14)
    one = np.stack([plant.accel(nu[i : i + 1], n[i : i + 1])[0] for i in range(5)])
    np.testing.assert_allclose(one, a[:5], rtol=1e-12)
    # a batch of thousands through the same rollout code, in torch
    seq = torch.tensor(np.random.default_rng(7).uniform(-10, 10, (5, 2048, 3)))
    traj = plant.rollout(torch.zeros(2048, 3, dtype=torch.float64), seq)
    assert traj.shape == (6, 2048, 3) and torch.isfinite(traj).all()


@pytest.mark.parametrize("scenario", ["nominal", "thruster-failure+current", "payload+thruster-degradation"])
def test_single_state_fast_path_equals_the_batched_path(plant, scenario):
    """Plant.step on one state runs plain-float equations (the closed loop's hot path); the same
    state in a batch goes through the vectorised numpy code: they must agree under every condition."""
    from dynamics.plant import scenarios
    from dynamics.plant.equations import PlantState

    scen = scenarios.load(scenario)
    rng = np.random.default_rng(3)
    one = PlantState(np.array([[0.1, -0.05, 0.2]]), np.array([[2.0, -3.0, 1.0]]), np.array([[1.0, -2.0, 0.4]]))
    batch = PlantState(np.repeat(one.nu, 2, 0), np.repeat(one.n, 2, 0), np.repeat(one.pose, 2, 0))
    for k in range(60):
        t = 150.0 + 0.5 * k  # the faults and the payload act from 150 s
        cmd = rng.uniform(-12, 12, 3)
        cond = scen.conditions(t)
        one = plant.step(one, cmd[None], cond)
        batch = plant.step(batch, np.repeat(cmd[None], 2, 0), cond)
    np.testing.assert_allclose(one.nu[0], batch.nu[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(one.pose[0], batch.pose[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(one.n[0], batch.n[0], rtol=0, atol=0)
    assert np.abs(one.nu).max() > 0.05  # it moved: the comparison is not of two resting states


def test_thruster_map_is_monotone_and_inverse(plant):
    n = np.linspace(-12, 13, 501)[:, None].repeat(3, 1)
    g = plant.gains(n)
    assert np.all(np.diff(g, axis=0) >= 0)
    np.testing.assert_allclose(plant.thrust_inverse(g), n, atol=1e-9)
    nu = np.array([[0.2, 0.05, 0.1]])
    hold = plant.steady_command(nu)
    np.testing.assert_allclose(plant.accel(nu, hold), 0.0, atol=1e-12)


def test_thruster_lag_saturation_and_rate_limit():
    p = dagon().with_thrusters(tau=0.5, rate_limit=4.0)
    pl = Plant(p)
    n = pl.thruster_update(np.zeros((1, 3)), np.full((1, 3), 100.0), 0.05)
    assert np.all(n <= 4.0 * 0.05 + 1e-12)  # rate-limited
    n = np.zeros((1, 3))
    for _ in range(2000):
        n = pl.thruster_update(n, np.full((1, 3), 100.0), 0.05)
    np.testing.assert_allclose(n[0], pl.n_max)  # saturated at the limits seen in the log
    lag = Plant(dagon().with_thrusters(tau=0.5))
    n1 = lag.thruster_update(np.zeros((1, 3)), np.full((1, 3), 5.0), 0.5)
    np.testing.assert_allclose(n1, 5.0 * (1 - np.exp(-1.0)))
    stuck = lag.thruster_update(
        np.ones((1, 3)), np.full((1, 3), 5.0), 0.1, Conditions(stuck=np.array([False, True, False]))
    )
    assert stuck[0, 1] == 0.0 and stuck[0, 0] > 1.0


def test_current_makes_a_still_vehicle_drift_with_the_water(plant):
    cond = Conditions(current=np.array([0.05, 0.0]))
    state = PlantState.zeros(1)
    for _ in range(400):
        state = plant.step(state, np.zeros((1, 3)), cond)
    # over the ground the vehicle ends up moving with the water (heading turns it in the body frame)
    psi = state.pose[0, 2]
    world = np.array(
        [
            state.nu[0, 0] * np.cos(psi) - state.nu[0, 1] * np.sin(psi),
            state.nu[0, 0] * np.sin(psi) + state.nu[0, 1] * np.cos(psi),
        ]
    )
    np.testing.assert_allclose(world, [0.05, 0.0], atol=5e-3)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"M": np.diag([1.0, -1.0, 1.0])}, "M: not positive definite"),
        ({"M": np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]])}, "M: not symmetric"),
        ({"d_lin": np.array([1.0, -0.1, 1.0])}, "d_lin[1]: negative damping"),
        ({"d_quad": np.array([-1.0, 0.1, 1.0])}, "d_quad[0]: negative damping"),
        ({"dt": 0.0}, "dt: must be > 0"),
        ({"substeps": 0}, "substeps: must be an integer >= 1"),
    ],
)
def test_bad_parameters_are_refused_naming_the_field(change, field):
    with pytest.raises(ParamError, match=field.replace("[", r"\[").replace("]", r"\]")):
        dagon().with_(**change)


def test_bad_thruster_is_refused():
    with pytest.raises(ParamError, match=r"thrusters\[2\].k_rev_quad: must be >= 0"):
        p = dagon()
        dagon().with_(thrusters=p.thrusters[:2] + (ThrusterParams(**{**p.thrusters[2].__dict__, "k_rev_quad": -1.0}),))


def test_parameter_file_round_trip_and_errors(tmp_path):
    p = dagon()
    path = tmp_path / "p.toml"
    p.save(path, "test")
    q = PlantParams.load(path)
    np.testing.assert_array_equal(q.M, p.M)
    np.testing.assert_array_equal(q.lift, p.lift)
    assert q.thrusters == p.thrusters
    (tmp_path / "bad.toml").write_text(path.read_text().replace("substeps = 4", "substeps = 4\nmass = 3"))
    with pytest.raises(ParamError, match=r"bad.toml: \[plant\].mass: unknown field"):
        PlantParams.load(tmp_path / "bad.toml")
    with pytest.raises(ParamError, match="no such parameter file"):
        PlantParams.load(tmp_path / "missing.toml")
    assert DAGON_PARAMS.is_file()
    # a missing field is named in the file's terms, not as a constructor's arguments
    text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith(("M =", "lift =", "d_quad =")))
    (tmp_path / "short.toml").write_text(text)
    with pytest.raises(ParamError, match=r"short.toml: \[plant\].M: missing \(also missing: d_quad, lift\)$"):
        PlantParams.load(tmp_path / "short.toml")
    (tmp_path / "none.toml").write_text(path.read_text().split("[[thruster]]")[0])
    with pytest.raises(ParamError, match=r"none.toml: no \[\[thruster\]\] tables"):
        PlantParams.load(tmp_path / "none.toml")


@pytest.mark.parametrize("scenario, rate_limit", [("nominal", None), ("thruster-failure+current+payload", 20.0)])
def test_the_compiled_periods_are_the_plants(scenario, rate_limit):
    """dynamics/plant/fast.py (the planners' plant rollouts in C) against Plant.period applied period by
    period: faults that hold a thruster, a current, a payload, a rate limit, a drift; one shared start
    and one start per sequence."""
    from dynamics.plant import fast, scenarios

    if not fast.available():
        pytest.skip("no C compiler")
    plant = Plant(dagon().with_thrusters(tau=0.4, rate_limit=rate_limit))
    conds = [scenarios.load(scenario).conditions(148.0 + 0.25 * k) for k in range(12)]
    rng = np.random.default_rng(0)
    U = rng.uniform(-12, 12, (40, 12, 3))
    drift = np.array([1e-3, 0.0, 2e-3])
    starts = [
        (np.array([0.1, 0.02, -0.05]), np.array([2.0, -3.0, 1.0]), 0.4),
        (rng.normal(0, 0.1, (40, 3)), rng.uniform(-5, 5, (40, 3)), rng.uniform(-3, 3, 40)),
    ]
    for nu0, n0, psi0 in starts:
        got, n_got, psi_got = fast.periods(plant, nu0, n0, psi0, U, conds, drift)
        nu, n, psi = np.broadcast_to(nu0, (40, 3)), np.broadcast_to(n0, (40, 3)), np.broadcast_to(psi0, 40)
        want = [nu]
        for k, cond in enumerate(conds):
            nu, n, psi = plant.period(nu, n, psi, U[:, k], cond)
            nu = nu + drift
            want.append(nu)
        np.testing.assert_allclose(got, np.stack(want, 1), rtol=0, atol=1e-12)
        np.testing.assert_allclose(n_got, n, rtol=0, atol=1e-12)
        np.testing.assert_allclose(psi_got, psi, rtol=0, atol=1e-12)
    assert np.abs(got[:, -1] - got[:, 0]).max() > 0.05  # the sequences went somewhere
