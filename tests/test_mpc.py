"""Controllers and the closed loop: limits, cost improvement, fallback, the track command."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dynamics.learned.models import ModelConfig, make_model
from dynamics.learned.targets import transition
from dynamics.plant.equations import Plant
from dynamics.plant.params import dagon
from experiments.cli import main
from experiments.closed_loop import TrackConfig, run_track
from mpc.base import Limits
from mpc.mppi import CEM, MPPI
from mpc.predictors import LearnedPredictor, PlantPredictor, fused_rollout, rollout
from mpc.references import REFERENCES, make_reference, window


@pytest.fixture(scope="module")
def plant() -> Plant:
    return Plant(dagon())


@pytest.fixture(scope="module")
def model(plant):
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.uniform(-0.3, 0.3, (300, 3)), rng.uniform(-10, 10, (300, 3))], 1)
    Y = plant.accel(X[:, :3], X[:, 3:])
    m = make_model("ensemble", 6, 3, ModelConfig(hidden=(16, 16), members=4), seed=0)
    m.fit(X, Y, max_epochs=30)
    return m


def test_fused_rollout_equals_the_generic_one(model, plant):
    U = torch.randn(16, 7, 3) * 5
    pred = LearnedPredictor(model, plant.dt)
    x = torch.tensor([[0.1, -0.05, 0.2]]).expand(4, 16, 3)
    out = [x]
    for k in range(7):
        x = pred.step(x, U[:, k])
        out.append(x)
    np.testing.assert_allclose(
        fused_rollout(model.dense_params(), plant.dt, np.array([0.1, -0.05, 0.2]), U).numpy(),
        torch.stack(out, 2).numpy(),
        atol=1e-5,
    )


@pytest.mark.parametrize(
    "cls, kw",
    [
        (MPPI, {"qp_seed": False}),  # the sampler alone, from the previous plan
        (CEM, {"iterations": 3, "qp_seed": False}),
        (MPPI, {"propagation": "ts1", "qp_seed": False}),
        (MPPI, {}),  # the default: around the linear MPC's plan
    ],
)
def test_sampling_mpc_lowers_the_cost_against_a_zero_plan_and_respects_limits(plant, model, cls, kw):
    limits = Limits.from_plant(plant)
    ctrl = cls(LearnedPredictor(model, plant.dt), limits, cls.Settings(horizon=10, samples=256, **kw), seed=1)
    ref = np.tile([0.2, 0.0, 0.1], (10, 1))
    state = np.zeros(3)
    cmd, info = ctrl.act(state, ref)
    zero = torch.zeros(1, 10, 3)
    with torch.inference_mode():
        ctrl.prev = torch.zeros(3)
        c_zero = float(ctrl.cost(ctrl.simulate(state, zero), zero, torch.tensor(ref, dtype=torch.float32))[0])
    assert info.cost < c_zero
    assert np.all(cmd <= limits.n_max) and np.all(cmd >= limits.n_min)
    assert np.all(np.abs(cmd) <= limits.rate + 1e-6)  # from a zero previous command
    assert info.predicted.shape == (11, 3) and info.uncertainty.shape == (10,)


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("scenario", ["nominal", "thruster-failure+current", "payload"])
def test_the_oracle_rolls_out_exactly_what_the_simulator_does(plant, scenario, native, monkeypatch):
    """The oracle's model is the simulator's: its thruster lag, its sub-steps, the scenario's
    conditions at each step of the horizon, from the true thruster speeds and heading."""
    from dynamics.plant import scenarios
    from dynamics.plant.equations import PlantState

    scen = scenarios.load(scenario)
    rng = np.random.default_rng(1)
    U = rng.uniform(-10, 10, (3, 12, 3))
    state = PlantState(np.array([[0.1, 0.03, -0.1]]), np.array([[2.0, -4.0, 6.0]]), np.array([[0.0, 0.0, 0.7]]))
    t0 = 148.0  # the faults and the payload come at 150 s, inside the horizon
    pred = PlantPredictor(plant, scen, truth=True)
    if native and not pred.native:
        pytest.skip("no C compiler: the numpy and torch path only")
    monkeypatch.setattr(PlantPredictor, "_native", native)  # the compiled periods, or the numpy/torch path
    pred.observe(t0, state, np.zeros(3))
    traj = rollout(pred, torch.tensor(state.nu[0]), torch.tensor(U))  # float64
    for i in range(3):
        s = PlantState(np.repeat(state.nu, 2, 0), np.repeat(state.n, 2, 0), np.repeat(state.pose, 2, 0))
        for k in range(12):
            s = plant.step(s, np.repeat(U[i, k][None], 2, 0), scen.conditions(t0 + k * plant.dt))
            np.testing.assert_allclose(traj[0, i, k + 1].numpy(), s.nu[0], rtol=1e-9, atol=1e-12)
    # the nominal model is never told: under the fault its prediction differs, before it they agree
    nominal = PlantPredictor(plant, None, truth=False)
    nominal.n = state.n[0].copy()
    traj_n = rollout(nominal, torch.tensor(state.nu[0]), torch.tensor(U))
    np.testing.assert_allclose(
        traj_n[0, :, : 12 if scenario == "nominal" else 1], traj[0, :, : 12 if scenario == "nominal" else 1]
    )
    if scenario != "nominal":
        assert (traj_n[0, :, -1] - traj[0, :, -1]).abs().max() > 1e-3


@pytest.mark.parametrize("native", [True, False])
def test_the_oracle_linearisation_is_the_simulators_one_period_map(plant, native, monkeypatch):
    """z' = A z + B u + c (z: velocities and thruster speeds) against the simulator's period map."""
    from dynamics.plant import scenarios
    from dynamics.plant.equations import PlantState

    pred = PlantPredictor(plant.__class__(plant.params.with_thrusters(tau=0.4)), scenarios.load("current"), truth=True)
    if native and not pred.native:
        pytest.skip("no C compiler: the numpy path only")
    monkeypatch.setattr(PlantPredictor, "_native", native)
    state = PlantState(np.array([[0.15, 0.0, 0.05]]), np.array([[3.0, 3.0, -2.0]]), np.array([[0.0, 0.0, 0.3]]))
    pred.observe(20.0, state, np.zeros(3))
    plan = np.tile([6.0, 5.0, -3.0], (8, 1))
    A, B, c = pred.linearise(state.nu[0], plan, np.zeros(3))
    z = pred.initial(state.nu[0])
    du = np.array([0.05, -0.03, 0.02])  # a small change of the first command
    z1 = A[0] @ z + B[0] @ (plan[0] + du) + c[0]
    nu, n, _ = pred.plant.period(state.nu, state.n, np.array([0.3]), (plan[0] + du)[None], pred.conditions(1)[0])
    np.testing.assert_allclose(z1, np.concatenate([nu[0], n[0]]), rtol=1e-5, atol=1e-7)
    assert np.abs(A[0][3:, 3:]).max() > 0.1  # a slow lag carries the thruster speeds into the next period


def test_references_are_reachable_and_windowed(plant):
    for name in REFERENCES.names():
        ref = make_reference(name, 300.0, seed=0)
        vals = ref(np.arange(0, 300, plant.dt))
        assert vals.shape[1] == 3 and plant.reachable(vals).mean() > 0.97, name
    w = window(make_reference("sine"), 10.0, 20, plant.dt)
    assert w.shape == (20, 3)


def test_reference_from_csv(tmp_path):
    f = tmp_path / "ref.csv"
    f.write_text("t,u,v,r,other\n0,0.1,0,0,9\n10,0.2,0.05,0.1,9\n")
    ref = make_reference(str(f))
    np.testing.assert_allclose(ref([5.0])[0], [0.15, 0.025, 0.05])


def test_transition_recovers_the_acceleration_of_a_line():
    dt = 0.25
    zs = [np.array([0.1 * k * dt, -0.02 * k * dt, 0.0]) for k in range(8)]
    cmds = [np.full(3, float(k)) for k in range(8)]
    x, y = transition(zs[:6], cmds, dt)  # j = 2
    np.testing.assert_allclose(y, [0.1, -0.02, 0.0], atol=1e-12)
    np.testing.assert_allclose(x, [0.1 * 2 * dt, -0.02 * 2 * dt, 0.0, 2.0, 2.0, 2.0], atol=1e-12)
    assert transition(zs[:6], cmds, dt) is not None and transition(zs[:3], cmds, dt) is None


# RMSE of these 40 s loops when the test was written: a bound of 1.5x catches a 2x regression
SHORT_LOOP_RMSE = {"pid": 0.0026, "lqr": 0.0078, "mppi": 0.0089}


@pytest.mark.parametrize("controller", ["pid", "lqr", "mppi"])
def test_short_closed_loop_stays_within_the_limits(controller):
    cfg = TrackConfig.of(controller=controller, duration=40.0, warmup=30.0, samples=128, horizon=8, buffer=40)
    cols, s = run_track(cfg)
    plant = Plant(dagon())
    n = np.stack([cols["n1"], cols["n2"], cols["n3"]], 1)
    assert np.all(n <= plant.n_max + 1e-9) and np.all(n >= plant.n_min - 1e-9)
    assert s["violations"] == 0 and s["fallbacks"] == 0
    assert np.isfinite(s["rmse_total"]) and s["rmse_total"] < 1.5 * SHORT_LOOP_RMSE[controller]
    if controller == "mppi":
        assert s["retrains"] > 0 and 0 < s["dataset_use"] <= 1


def test_the_loop_acts_on_the_filter_estimate_or_on_the_raw_measurement():
    common = dict(controller="linear", duration=45.0, warmup=30.0, horizon=8, buffer=40)
    cols_f, s_f = run_track(TrackConfig.of(estimator="ukf-learned-q", **common))
    cols_r, s_r = run_track(TrackConfig.of(estimator="raw", **common))
    # before the first fit both see the same plant; the raw estimate is the measurement, the filter's is not
    for cols in (cols_f, cols_r):
        assert np.all(np.isfinite(cols["est_u"])) and np.all(np.isfinite(cols["std_u"])) and np.all(cols["std_u"] > 0)
    err_f = np.sqrt(np.mean((cols_f["est_u"] - cols_f["u"]) ** 2))
    err_r = np.sqrt(np.mean((cols_r["est_u"] - cols_r["u"]) ** 2))
    assert err_r == pytest.approx(0.005, rel=0.15)  # the DVL noise
    assert err_f < err_r  # the filter removes part of it
    assert s_f["config"]["estimator"] == "ukf-learned-q" and s_f["estimate_ms_median"] > 0


def test_injected_solver_failure_falls_back_and_is_counted():
    class Flaky:
        def __init__(self, inner):
            self.inner, self.calls = inner, 0
            self.limits = inner.limits

        @property
        def plan(self):
            return self.inner.plan

        @property
        def bias(self):
            return self.inner.bias

        def observe(self, t, state, applied):
            self.inner.observe(t, state, applied)

        def reset(self):
            self.inner.reset()

        def act(self, state, ref, t):
            self.calls += 1
            if self.calls % 5 == 0:
                raise RuntimeError("solver failed")
            if self.calls % 7 == 0:
                return np.full(3, np.nan), None
            return self.inner.act(state, ref, t)

    cfg = TrackConfig.of(controller="mppi", duration=40.0, warmup=30.0, samples=64, horizon=6, buffer=40)
    cols, s = run_track(cfg, controller_hook=Flaky)
    assert s["fallbacks"] >= 10
    assert set(cols["status"][cols["status"] != None]) >= {"ok", "fallback-shift"}  # noqa: E711
    n = np.stack([cols["n1"], cols["n2"], cols["n3"]], 1)
    assert np.all(np.isfinite(n))


def test_track_command_writes_its_files_and_is_reproducible(tmp_path, capsys):
    args = [
        "track",
        "--duration",
        "35",
        "--warmup",
        "30",
        "--samples",
        "64",
        "--horizon",
        "6",
        "--buffer",
        "40",
        "--no-progress",
        "--seed",
        "3",
    ]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    for key in (
        "rmse_u",
        "rmse_v",
        "rmse_r",
        "rmse_total",
        "effort",
        "violations",
        "solve_ms_median",
        "solve_ms_p95",
        "realtime_factor",
        "dataset_use",
        "retrains",
        "config",
    ):
        assert key in s
    a = (tmp_path / "a" / "timeseries.csv").read_text().splitlines()
    b = (tmp_path / "b" / "timeseries.csv").read_text().splitlines()
    header = a[0].split(",")
    for col in ("t", "ref_u", "u", "est_u", "std_u", "n1", "unc", "stored", "retrained", "solve_ms"):
        assert col in header
    drop = {header.index("solve_ms"), header.index("estimate_ms")}  # wall-clock times differ; the rest is the same
    strip = lambda rows: [",".join(c for i, c in enumerate(r.split(",")) if i not in drop) for r in rows]  # noqa: E731
    assert strip(a) == strip(b)
    assert (tmp_path / "a" / "track.png").stat().st_size > 20_000
    assert "RMSE total" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["track", "--controller", "magic"], "--controller: unknown name 'magic'"),
        (["track", "--strategy", "lifo"], "--strategy: unknown name 'lifo'"),
        (["track", "--strategy", "offline"], "--strategy: unknown name 'offline'"),
        (["track", "--scenario", "storm"], "--scenario: unknown scenario 'storm'"),
        (["track", "--reference", "spiral"], "--reference: unknown reference 'spiral'"),
        (["track", "--horizon", "0"], "--horizon: must be an integer in [1, 200] (steps ahead) (got 0)"),
        (["track", "--horizon", "2.5"], "--horizon: expected an integer, got '2.5'"),
        (["track", "--estimator", "kalman"], "--estimator: unknown name 'kalman'"),
        (["track", "--anchor", "-1"], "--anchor: must be a finite number >= 0"),
        (["track", "--error-scale", "0.02,0.02"], "--error-scale: expected 3 comma-separated values"),
        (["track", "--error-scale", "a,b,c"], "--error-scale: expected a comma list of numbers"),
        (["track", "--error-scale", "1e-200,1,1"], "--error-scale: must be a number in [1e-06, 1000000]"),
        (["track", "--rate-weight", "inf"], "--rate-weight: must be a finite number >= 0"),
        (["track", "--warmup", "400"], "--warmup: must be below the duration 300 s"),
        (["compare", "--anchor", "nan"], "--anchor: must be a finite number >= 0"),
        (["compare", "--max-epochs", "0"], "--max-epochs: must be a finite number >= 1"),
        (["compare", "--horizon", "10,0"], "--horizon: must be an integer in [1, 200] (steps ahead) (got 0)"),
        (["compare", "--controllers", "pid"], "--controllers: unknown name 'pid'"),
        (["track", "--scenario", "thruster-degradation", "--duration", "100"], "beyond the duration 100 s"),
    ],
)
def test_track_bad_options(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_error_scales_per_controller_and_override(plant, model):
    """The QP weighs u, v, r errors alike (the score pools them); sampling keeps a looser yaw-rate
    scale; ``error_scale`` overrides both, also for the oracles that share the planner's settings."""
    from mpc.build import make_controller

    limits = Limits.from_plant(plant)

    def build(controller="mppi", error_scale=None):
        given = {"horizon": 4, "samples": 8} | ({} if error_scale is None else {"error_scale": error_scale})
        return make_controller(
            controller, plant, model, limits, TrackConfig.of(controller=controller, **given).planner_settings
        )

    q = lambda **kw: np.array(build(**kw).weights.q)  # noqa: E731
    np.testing.assert_allclose(q(controller="linear"), [2500.0, 2500.0, 2500.0])
    np.testing.assert_allclose(q(controller="oracle-linear"), [2500.0, 2500.0, 2500.0])
    np.testing.assert_allclose(q(controller="mppi"), [2500.0, 2500.0, 400.0])
    np.testing.assert_allclose(q(controller="oracle"), [2500.0, 2500.0, 400.0])
    np.testing.assert_allclose(q(controller="linear", error_scale=(0.1, 0.05, 0.01)), [100.0, 400.0, 1e4])
    # the sampling planner's uncertainty term is scaled by the same error scales
    mppi = lambda **kw: build("mppi", **kw)  # noqa: E731
    np.testing.assert_allclose(mppi().err_scale.numpy(), [0.02, 0.02, 0.05], rtol=1e-6)
    np.testing.assert_allclose(mppi(error_scale=(0.1, 0.05, 0.01)).err_scale.numpy(), [0.1, 0.05, 0.01], rtol=1e-6)


@pytest.mark.parametrize("name, cls", [("mppi", MPPI), ("cem", CEM)])
def test_a_sampling_planner_built_by_auv_track_plans_as_its_class_does_by_default(plant, model, name, cls):
    """A planner's defaults live in its settings class only: the controller ``auv track`` builds from
    its default settings and the class built with nothing but the model act alike."""
    from mpc.build import make_controller

    limits, cfg = Limits.from_plant(plant), TrackConfig.of(controller=name)
    track = make_controller(name, plant, model, limits, cfg.planner_settings)
    plain = cls(LearnedPredictor(model, plant.dt), limits)
    assert (track.K, track.H, plain.guide is not None) == (256, 20, True)  # the tuned defaults (docs/benchmark.md)
    assert (plain.K, plain.H, track.guide is not None) == (256, 20, True)
    if name == "mppi":
        assert track.lam == plain.lam == 1.0 and track.iterations == plain.iterations == 1
    else:
        assert track.iterations == plain.iterations == 4
    state, ref = np.array([0.1, 0.0, 0.05]), np.tile([0.3, 0.05, 0.1], (20, 1))
    for _ in range(3):  # the whole plan, not just the first command (which the rate limit may clip alike)
        a, _ = track.act(state, ref)
        b, _ = plain.act(state, ref)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(track.plan.numpy(), plain.plan.numpy())


def test_linearisation_jacobians_match_finite_differences(model, plant):
    from mpc.linear import jacobians

    pred = LearnedPredictor(model, plant.dt)
    g = torch.Generator().manual_seed(0)
    X = torch.rand(20, 3, generator=g) * 0.4 - 0.2
    U = torch.rand(20, 3, generator=g) * 16 - 8
    F, Jx, Ju = jacobians(pred, X, U)
    xu = torch.cat([X, U], -1).double()
    f = lambda z: pred.accel_mean(z.float()).double()  # noqa: E731
    eps = torch.tensor([1e-3] * 3 + [1e-2] * 3, dtype=torch.float64)
    num = torch.stack(
        [
            (
                f(xu + eps[j] * torch.eye(6, dtype=torch.float64)[j])
                - f(xu - eps[j] * torch.eye(6, dtype=torch.float64)[j])
            )
            / (2 * eps[j])
            for j in range(6)
        ],
        -1,
    )
    # ReLU kinks make a few rows disagree; the bulk must match
    err_x = (num[:, :, :3] - Jx.double()).abs().amax(dim=(1, 2))
    err_u = (num[:, :, 3:] - Ju.double()).abs().amax(dim=(1, 2))
    assert torch.median(err_x) < 0.02 * Jx.abs().max() and torch.median(err_u) < 0.02 * Ju.abs().max()
    np.testing.assert_allclose(F.numpy(), pred.accel_mean(torch.cat([X, U], -1)).detach().numpy(), rtol=1e-6)


class LinearPredictor:
    """nu_dot = A nu + B n, Euler over dt: a linear plant for the QP-vs-LQR check."""

    copies = 1
    ready = True
    nx = 3

    def __init__(self, A, B, dt):
        self.A, self.B, self.dt = torch.tensor(A, dtype=torch.float32), torch.tensor(B, dtype=torch.float32), dt

    def initial(self, x0):
        return np.asarray(x0, dtype=float)

    def linearise(self, x0, plan, bias):
        H = len(plan)
        A, B = np.eye(3) + self.dt * self.A.double().numpy(), self.dt * self.B.double().numpy()
        return np.repeat(A[None], H, 0), np.repeat(B[None], H, 0), np.repeat(self.dt * np.asarray(bias)[None], H, 0)

    def accel_mean(self, xu):
        return xu[:, :3] @ self.A.T + xu[:, 3:] @ self.B.T

    def step(self, x, u):
        if u.dim() == 2:
            u = u.unsqueeze(0).expand(x.shape[0], -1, -1)
        return x + self.dt * (x @ self.A.T + u @ self.B.T)


def test_linear_mpc_on_a_linear_plant_gives_the_lqr_gain():
    import control

    from mpc.base import Weights
    from mpc.linear import LinearMPC, LinearSettings

    dt = 0.25
    A = np.array([[-0.2, 0.05, 0.0], [0.0, -0.15, 0.1], [0.02, 0.0, -0.3]])
    B = np.array([[0.02, 0.01, 0.0], [0.0, 0.015, 0.005], [0.004, -0.004, 0.03]])
    big = np.full(3, 1e3)
    limits = Limits(-big, big, np.full(3, 1e5))
    w = Weights(q=(100.0, 100.0, 30.0), r=2e4, rd=0.0, beta=0.0)
    ctrl = LinearMPC(LinearPredictor(A, B, dt), limits, LinearSettings(horizon=80, offset_free=0.0), weights=w)
    Ad, Bd = np.eye(3) + dt * A, dt * B
    K, _, _ = control.dlqr(Ad, Bd, np.diag(w.q), w.r * np.eye(3) / 1e6)
    for x0 in (np.array([0.1, -0.05, 0.2]), np.array([-0.2, 0.1, 0.0])):
        ctrl.reset()
        cmd, info = ctrl.act(x0, np.zeros((80, 3)))
        np.testing.assert_allclose(cmd, -K @ x0, rtol=2e-3, atol=1e-3 * np.abs(K @ x0).max())


def test_linear_mpc_solver_failure_raises_for_the_loop_to_catch(plant, model):
    from mpc.linear import LinearMPC, LinearSettings, SolverFailure

    ctrl = LinearMPC(LearnedPredictor(model, plant.dt), Limits.from_plant(plant), LinearSettings(horizon=5))
    ctrl.solver = lambda **kw: {"x": np.full(ctrl.lbx.shape, np.nan), "f": np.nan}
    ctrl.solver.stats = lambda: {"success": False, "return_status": "injected"}
    ctrl._w0 = np.full(ctrl.lbx.shape, 1e20)  # a diverged iterate of an earlier solve
    with pytest.raises(SolverFailure, match="injected"):
        ctrl.act(np.zeros(3), np.zeros((5, 3)))
    assert ctrl._w0 is None  # a failed solve never seeds the next one
    # a linearisation that diverged along the plan is refused before the solver sees it
    ctrl.linearise = lambda x0, plan: tuple(np.full(s, np.inf) for s in ((5, 3, 3), (5, 3, 3), (5, 3)))
    ctrl.solver = lambda **kw: pytest.fail("the solver was called on a non-finite problem")
    with pytest.raises(SolverFailure, match="non-finite"):
        ctrl.act(np.zeros(3), np.zeros((5, 3)))


def test_compare_runs_resumes_and_tabulates(tmp_path, capsys):
    args = [
        "compare",
        "--strategies",
        "fifo",
        "--controllers",
        "linear",
        "--baselines",
        "pid",
        "--scenarios",
        "nominal",
        "--seeds",
        "0,1",
        "--duration",
        "65",
        "--out",
        str(tmp_path),
        "--workers",
        "0",
        "--no-progress",
    ]
    assert main(args) == 0
    table = (tmp_path / "table.md").read_text()
    assert "| linear | fifo |" in table and "| pid | - |" in table and "±" in table
    summary = tmp_path / "nominal" / "linear" / "fifo" / "seed1" / "summary.json"
    before = summary.stat().st_mtime_ns
    assert main(args) == 0  # resumes: nothing is redone
    assert summary.stat().st_mtime_ns == before
    s0 = json.loads((tmp_path / "nominal" / "linear" / "fifo" / "seed0" / "summary.json").read_text())
    assert s0["rmse_total"] != json.loads(summary.read_text())["rmse_total"]  # seeds differ
    assert (tmp_path / "compare.png").is_file() and (tmp_path / "table.csv").is_file()
    changed = [("70" if a == "65" else a) for a in args]
    assert main(changed) == 2
    assert "another configuration" in capsys.readouterr().err
    # a summary of another schema (an older version) is refused, not patched; --force redoes it
    s1 = json.loads(summary.read_text())
    summary.write_text(json.dumps({**s1, "schema": 1}))
    assert main(args) == 2
    assert "written by another version" in capsys.readouterr().err
    summary.write_text(json.dumps({**s1, "config": ["not", "a", "dict"]}))
    assert main(args) == 2
    assert "another configuration" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    assert json.loads(summary.read_text())["rmse_total"] == s1["rmse_total"]  # redone, the same numbers
    assert (tmp_path / "config.toml").is_file()


def test_compare_sweeps_a_track_setting(tmp_path, capsys):
    """A comma list of any track setting sweeps it: one row (and one folder) per value."""
    out = tmp_path / "c"
    args = [
        "compare",
        "--strategies",
        "reservoir",
        "--controllers",
        "linear",
        "--baselines",
        "",
        "--scenarios",
        "nominal",
        "--seeds",
        "0",
        "--duration",
        "62",
        "--horizon",
        "6,10",
        "--out",
        str(out),
        "--workers",
        "0",
        "--no-progress",
    ]
    assert main(args) == 0
    table = (out / "table.md").read_text()
    assert "| linear | reservoir | horizon=6 |" in table and "| linear | reservoir | horizon=10 |" in table
    a = json.loads((out / "nominal/linear/reservoir/horizon-6/seed0/summary.json").read_text())
    b = json.loads((out / "nominal/linear/reservoir/horizon-10/seed0/summary.json").read_text())
    assert (a["config"]["linear"]["horizon"], b["config"]["linear"]["horizon"]) == (6, 10)
    assert a["rmse_total"] != b["rmse_total"]
