"""The UKF and the estimators: equality with the linear Kalman filter, repairs, missing data, NEES
consistency, the learned process noise, the Q grid and the estimate command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from dynamics.learned.models import ModelConfig, make_model
from dynamics.plant.equations import Plant
from dynamics.plant.params import dagon
from estimation.estimators import ESTIMATORS, EstimatorContext, make_estimator
from estimation.metrics import chi2_bounds, consistency, nees, window_fraction
from estimation.process import LearnedProcess
from estimation.ukf import UKF
from experiments.cli import main

A = np.array([[0.95, 0.02, 0.0], [0.0, 0.9, 0.05], [0.01, 0.0, 0.97]])
B = 0.01 * np.eye(3)
Q = np.diag([1e-4, 2e-4, 3e-4])
R = np.diag([0.01, 0.02, 0.005])


def linear_fx(s, dt, u):
    return s @ A.T + u @ B.T, None


def simulate_linear(steps, rng):
    x = np.zeros(3)
    xs, zs, us = [], [], []
    for _ in range(steps):
        u = rng.normal(size=3)
        x = A @ x + B @ u + rng.multivariate_normal(np.zeros(3), Q)
        xs.append(x)
        us.append(u)
        zs.append(x + rng.multivariate_normal(np.zeros(3), R))
    return np.array(xs), np.array(zs), np.array(us)


@pytest.fixture(scope="module")
def model():
    plant = Plant(dagon())
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.uniform(-0.3, 0.3, (300, 3)), rng.uniform(-10, 10, (300, 3))], 1)
    m = make_model("ensemble", 6, 3, ModelConfig(hidden=(16, 16), members=4), seed=0)
    m.fit(X, plant.accel(X[:, :3], X[:, 3:]), max_epochs=20)
    return m


@pytest.mark.parametrize("central_mean", [False, True])
def test_ukf_equals_the_kalman_filter_on_a_linear_gaussian_model(rng, central_mean):
    xs, zs, us = simulate_linear(300, rng)
    zs[50:60] = np.nan  # predict only
    ukf = UKF(linear_fx, 0.25, R, Q=Q, P0=0.1 * np.eye(3), cross_update=True, central_mean=central_mean)
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.F, kf.B, kf.H, kf.Q, kf.R, kf.P, kf.x = A, B, np.eye(3), Q, R, 0.1 * np.eye(3), np.zeros(3)
    for z, u in zip(zs, us):
        x, P = ukf.step(u, z)
        kf.predict(u=u)
        if np.all(np.isfinite(z)):
            kf.update(z)
        np.testing.assert_allclose(x, kf.x.ravel(), rtol=0, atol=1e-8)
        np.testing.assert_allclose(P, kf.P, rtol=0, atol=1e-8)
    assert ukf.repairs == 0


def test_a_partial_measurement_updates_the_present_subset(rng):
    for cross in (True, False):
        ukf = UKF(linear_fx, 0.25, R, Q=Q, P0=0.1 * np.eye(3) + 0.02, cross_update=cross)
        ukf.predict(np.zeros(3))
        x0, P0 = ukf.x.copy(), ukf.P.copy()
        ukf.update(np.array([np.nan, np.nan, 0.5]))
        assert ukf.nz == 1 and np.isfinite(ukf.nis)
        # the measured component moves toward z by the scalar Kalman gain
        k = P0[2, 2] / (P0[2, 2] + R[2, 2])
        assert ukf.x[2] == pytest.approx(x0[2] + k * (0.5 - x0[2]), abs=1e-10)
        if cross:
            assert np.all(np.abs(ukf.x[:2] - x0[:2]) > 1e-6)  # correlated components follow
        else:
            np.testing.assert_allclose(ukf.x[:2], x0[:2], atol=1e-15)
            np.testing.assert_allclose(ukf.P[:2, :2], P0[:2, :2], atol=1e-15)
        assert np.all(np.linalg.eigvalsh(ukf.P) > 0)
    ukf.update(np.full(3, np.nan))  # nothing measured: nothing changes
    assert ukf.nz == 0 and np.isnan(ukf.nis)


def test_the_repair_path_on_a_non_positive_definite_covariance():
    ukf = UKF(linear_fx, 0.25, R, Q=Q)
    ukf.kf.P = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # eigenvalues 3, 1, -1
    x, P = ukf.step(np.ones(3), np.array([0.1, 0.2, np.nan]))
    assert ukf.repairs >= 1
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)
    ukf.kf.P = np.full((3, 3), np.nan)  # garbage: the last good state comes back, never NaN
    before = ukf.repairs
    x, P = ukf.step(np.ones(3), np.array([0.1, 0.2, 0.3]))
    assert ukf.repairs > before and np.all(np.isfinite(x)) and np.all(np.isfinite(P))


def test_nees_of_a_consistent_filter_falls_inside_its_bounds():
    rng = np.random.default_rng(7)
    xs, zs, us = simulate_linear(3000, rng)
    ukf = UKF(linear_fx, 0.25, R, Q=Q, P0=1e-6 * np.eye(3))
    est, nis_values = [], []
    for u, z in zip(us, zs):
        est.append(ukf.step(u, z))
        nis_values.append(ukf.nis)
    X = np.array([e[0] for e in est])
    P = np.array([e[1] for e in est])
    v = nees(xs, X, P)
    lo, hi = chi2_bounds(3, 100)  # successive NEES are correlated: far fewer than 3000 independent draws
    assert lo <= v.mean() <= hi
    m = consistency(xs, X, P)
    assert 0.93 <= m["nees_in_bounds"] <= 0.97  # 95% per step, +- sampling noise
    nis = np.array([ukf_nis for ukf_nis in nis_values])
    assert window_fraction(nis, 3, 20) >= 0.9
    assert all(0.93 <= c <= 0.97 for c in m["coverage_2sigma"].values())


def test_chi_square_bounds_are_the_textbook_ones():
    assert chi2_bounds(3) == pytest.approx((0.216, 9.348), abs=1e-3)
    lo, hi = chi2_bounds(3, 50)
    assert (lo, hi) == pytest.approx((2.360, 3.716), abs=2e-3)  # chi2(0.025 | 0.975, 150) / 50


def test_the_learned_process_propagates_every_sigma_point_in_one_call(model):
    calls = []

    class Counting:
        fitted = True

        def predict(self, X):
            calls.append(X.shape)
            return model.predict(X)

    ctx = EstimatorContext(dt=0.25, R=np.diag([2.5e-5, 2.5e-5, 9e-6]), model=Counting(), floor_g=np.zeros(3))
    est = make_estimator("ukf-learned-q", ctx)
    x0 = np.array([0.1, 0.0, 0.05])
    est.reset(x0, 1e-4 * np.eye(3))
    u = np.array([5.0, -3.0, 2.0])
    est.step(u, np.full(3, np.nan))
    assert calls == [(7, 6)]  # 2n + 1 sigma points, one batched call
    _, std = model.predict(np.concatenate([x0, u])[None])
    np.testing.assert_allclose(est.process.last_std, std[0], rtol=1e-4)  # sigma at the estimate (sigma point 0)


def test_learned_process_noise_is_the_model_variance_plus_floor(model):
    floor = np.diag([1e-6, 2e-6, 3e-6])
    proc = LearnedProcess(
        model,
        q="estimate",
        q_floor=floor,
        inflation=np.array([1.0, 2.0, 4.0]),
        dropout_inflation=np.array([10.0, 20.0, 40.0]),
    )
    sig = np.array([[0.1, 0.0, 0.05]] * 7) + 0.01 * np.arange(7)[:, None]
    u = np.array([5.0, -3.0, 2.0])
    nxt, Qk = proc(sig, 0.25, u)
    X = np.concatenate([sig, np.broadcast_to(u, (7, 3))], 1)
    mean, std = model.predict(X)
    np.testing.assert_allclose(nxt, sig + 0.25 * mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(Qk, np.diag(0.25**2 * np.array([1.0, 2.0, 4.0]) * std[0] ** 2) + floor, rtol=1e-4)
    proc.missing = np.array([True, True, False])  # the DVL is out: its axes take the dropout scale
    _, Qd = proc(sig, 0.25, u)
    np.testing.assert_allclose(Qd, np.diag(0.25**2 * np.array([10.0, 20.0, 4.0]) * std[0] ** 2) + floor, rtol=1e-4)
    with pytest.raises(ValueError, match="q must be one of"):
        LearnedProcess(model, q="magic")


def test_the_shrunk_residual_counts_where_its_members_agree():
    """residual_shrink k: the mean is f + w m, w = m^2 / (m^2 + k s^2) per axis: a residual its members agree on
    (m >> s) is kept, one they disagree on (s >> m) fades toward the physics; a model without a prior ignores k."""

    class Parts:
        fitted = True

        def predict_parts(self, X):
            n = len(X)
            f = np.tile([0.1, 0.2, 0.3], (n, 1))
            m = np.tile([0.05, 0.05, 0.0], (n, 1))
            s = np.tile([0.0005, 0.5, 0.1], (n, 1))  # u: sure, v: unsure, r: no residual at all
            return f, m, s

        def predict(self, X):
            f, m, s = self.predict_parts(X)
            return f + m, s

    sig = np.zeros((7, 3))
    u = np.zeros(3)
    plain, _ = LearnedProcess(Parts())(sig, 1.0, u)
    np.testing.assert_allclose(plain[0], [0.15, 0.25, 0.3])
    shrunk, Q = LearnedProcess(Parts(), shrink=1.0)(sig, 1.0, u)
    w = 0.05**2 / (0.05**2 + np.array([0.0005, 0.5]) ** 2)
    np.testing.assert_allclose(shrunk[0], [0.1 + 0.05 * w[0], 0.2 + 0.05 * w[1], 0.3])
    assert shrunk[0, 0] == pytest.approx(0.15, abs=1e-5) and shrunk[0, 1] == pytest.approx(0.2, abs=1e-3)
    # the members' spread plus the doubt between the two hypotheses, w (1 - w) m^2
    np.testing.assert_allclose(np.diag(Q), [0.0005**2, 0.5**2, 0.1**2] + np.r_[w * (1 - w) * 0.05**2, 0.0], rtol=1e-9)

    class NoPrior:
        fitted = True

        def predict(self, X):
            return np.full((len(X), 3), 0.5), np.full((len(X), 3), 1.0)

    np.testing.assert_allclose(LearnedProcess(NoPrior(), shrink=1.0)(sig, 1.0, u)[0], 0.5)


def test_every_estimator_is_registered_and_stays_finite(model, rng):
    plant = Plant(dagon())
    ctx = EstimatorContext(dt=plant.dt, R=np.diag([2.5e-5, 2.5e-5, 9e-6]), model=model, plant=plant)
    assert set(ESTIMATORS.names()) >= {"ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk", "raw"}
    nu = np.array([0.1, 0.0, 0.02])
    for name in ESTIMATORS.names():
        est = make_estimator(name, ctx)
        est.reset(nu, 1e-3 * np.eye(3))
        truth = ESTIMATORS.get(name).needs_truth
        for k in range(30):
            z = nu + 0.005 * rng.standard_normal(3)
            if k % 4 == 0:
                z[:2] = np.nan
            if truth:  # the bound's estimator: the state the simulator hands it, known exactly
                est.truth = nu + 0.001 * k
            x, P = est.step(np.array([5.0, 5.0, 0.0]), z)
            assert np.all(np.isfinite(x)), name
            if truth:
                np.testing.assert_array_equal(x, nu + 0.001 * k)
                assert np.all(P == 0)
            else:
                assert np.all(np.linalg.eigvalsh(P) > 0), name
    bound = make_estimator("truth", ctx)
    with pytest.raises(RuntimeError, match="only in a simulation"):
        bound.step(np.zeros(3), nu)
    raw = make_estimator("raw", ctx)
    raw.reset(np.zeros(3), ctx.R)
    raw.step(np.zeros(3), np.array([0.3, 0.2, 0.1]))
    x, P = raw.step(np.zeros(3), np.array([np.nan, np.nan, 0.4]))
    np.testing.assert_allclose(x, [0.3, 0.2, 0.4])
    assert P[0, 0] > ctx.R[0, 0] and P[2, 2] == ctx.R[2, 2]
    with pytest.raises(ValueError, match="needs a learned model"):
        make_estimator("ukf-learned-q", EstimatorContext(dt=0.25, R=ctx.R))


def test_the_q_grid_picks_the_process_noise_of_a_known_random_walk():
    from estimation.runner import Record
    from estimation.tuning import G_GRID, tune_fixed_q

    rng = np.random.default_rng(3)
    dt, g_true = 0.25, G_GRID[5]
    truth = np.cumsum(dt * g_true * rng.standard_normal((4000, 3)), 0)
    Rm = np.diag([1e-4, 1e-4, 1e-4])
    z = truth + 0.01 * rng.standard_normal((4000, 3))
    rec = Record(dt * np.arange(4000), truth, np.zeros((4000, 3)), z, np.zeros(4000, bool), dt)
    g = tune_fixed_q(rec, ["random-walk"], lambda n, gg, c: EstimatorContext(dt=dt, R=Rm, g=gg), warmup=10)
    assert np.all(np.abs(np.log10(g["random-walk"]) - np.log10(g_true)) <= 0.36)  # within one grid step


def test_estimate_command_on_the_real_log(tmp_path, dagon_csv, capsys):
    out = tmp_path / "e"
    args = [
        "estimate",
        "--source",
        "dagon",
        "--data",
        str(dagon_csv),
        "--duration",
        "60",
        "--calibration",
        "40",
        "--dvl-dropout",
        "30:10",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    for name in ("ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk"):
        for key in (
            "rmse_u",
            "rmse_v",
            "rmse_r",
            "nees_mean",
            "nees_in_bounds",
            "nis_in_bounds",
            "coverage_2sigma",
            "repairs",
        ):
            assert key in s[name], (name, key)
        assert s[name]["in_dropout"]["steps"] > 0 and s[name]["outside_dropout"]["steps"] > 0
        assert s[name]["rmse_r"] < 0.01  # the gyro is there all along
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert {"t", "dropout", "true_u", "z_u", "ukf-learned-q:u", "ukf-learned-q:std_u", "ukf-learned-q:nees"} <= set(
        header
    )
    assert (out / "estimate.png").stat().st_size > 20_000
    assert "ukf-learned-q" in capsys.readouterr().out
    # the same command again: the finished run is kept, not redone
    assert main(args) == 0
    assert "finished earlier" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["estimate", "--dvl-dropout", "abc"], "--dvl-dropout: expected START:LENGTH"),
        (["estimate", "--dvl-dropout", "10:-1"], "need START >= 0 and LENGTH > 0"),
        (["estimate", "--estimator", "kalman"], "--estimator: unknown name 'kalman'"),
        (["estimate", "--dropout-coverage", "1.2"], "--dropout-coverage: must be"),
        (["estimate", "--residual-shrink", "-1"], "--residual-shrink: must be"),
        (["estimate", "--duration", "100", "--dvl-dropout", "200:20"], "beyond the run's 100 s"),
        (["estimate", "--dvl-dropout", "700:20"], "beyond the run's 600 s"),
        (["estimate", "--seed", "-1"], "--seed: must be an integer in [0, 4294967295] (a seed: 32 bits) (got -1)"),
        (["estimate", "--duration", "inf"], "--duration: must be a finite number > 0"),
        (["estimate", "--calibration", "nan"], "--calibration: must be a finite number > 0"),
        (["estimate", "--source", "sim", "--strategy", "lifo"], "--strategy: unknown name 'lifo'"),
        (["estimate", "--source", "radar"], "--source: unknown name 'radar'"),
    ],
)
def test_estimate_bad_options(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_eval_from_sets_where_the_metrics_start(tmp_path):
    """--eval-from S: the metrics are over the steps at t >= S (a held-out tail of a log), and a start
    beyond the run is refused in one line."""
    from experiments.cli import main

    steps = {}
    for start in (10, 40):
        out = tmp_path / f"e{start}"
        argv = ["estimate", "--source", "sim", "--duration", "60", "--calibration", "30", "--eval-from", str(start)]
        assert main([*argv, "--estimator", "ukf-physics", "--no-progress", "--out", str(out)]) == 0
        steps[start] = json.loads((out / "summary.json").read_text())["ukf-physics"]["steps"]
    dt = 0.2524
    assert abs(steps[10] - (60 - 10) / dt) <= 2 and abs(steps[40] - (60 - 40) / dt) <= 2
    assert main(["estimate", "--duration", "60", "--eval-from", "60"]) == 2


def test_the_dropout_scale_meets_the_calibration_coverage_target(model):
    """c is the smallest of C_GRID whose 2-sigma band covers the calibration record's dropout steps on the
    target share: a higher target never gives a smaller c, and the chosen c meets its target there."""
    from estimation.runner import Record, run_filters
    from estimation.tuning import tune_fixed_q

    rng = np.random.default_rng(5)
    dt, T = 0.25, 1200
    plant = Plant(dagon())
    t = dt * np.arange(T)
    n = np.stack([6 * np.sin(0.05 * t), 5 * np.sin(0.07 * t + 1), 4 * np.sin(0.03 * t + 2)], 1)
    truth = np.zeros((T, 3))
    for k in range(T - 1):  # the plant the model was fitted to, with a disturbance it does not know
        a = plant.accel(truth[k][None], n[k][None])[0] + 0.01 * rng.standard_normal(3)
        truth[k + 1] = truth[k] + dt * a
    z = truth + 0.005 * rng.standard_normal((T, 3))
    drop = ((t % 60) >= 40) & (t > 60)
    z[drop, :2] = np.nan  # the DVL out 20 s in every 60
    rec = Record(t, truth, n, z, drop, dt)
    Rm = np.diag([2.5e-5, 2.5e-5, 2.5e-5])

    def ctx(name, g, c):
        kw = {} if c is None else {"dropout_inflation": np.broadcast_to(c, (3,))}
        return EstimatorContext(dt=dt, R=Rm, model=model, floor_g=np.full(3, 1e-3) if g is None else g, **kw)

    lo = tune_fixed_q(rec, ["ukf-learned-q"], ctx, warmup=60, coverage=0.5)["dropout_inflation"]
    hi = tune_fixed_q(rec, ["ukf-learned-q"], ctx, warmup=60, coverage=0.99)["dropout_inflation"]
    assert np.all(hi[:2] >= lo[:2]) and np.any(hi[:2] > lo[:2])
    assert hi[2] == 1.0  # the gyro is never missing: its scale is never used
    est = make_estimator("ukf-learned-q", ctx("ukf-learned-q", None, hi))
    r = run_filters(rec, {"f": est}, None)["f"]
    inside = drop & (t >= 60)
    for j in range(2):
        e = np.abs(r["x"][inside, j] - truth[inside, j])
        assert np.mean(e <= 2 * np.sqrt(r["P"][inside, j, j])) >= 0.99 or hi[j] == 64.0


def test_estimate_default_model_is_auv_tracks_default_prior():
    """One default for both commands: auv estimate's --model is auv track's --prior default (auto)."""
    from experiments.closed_loop import TrackConfig
    from experiments.estimate import MODE_OF_PRIOR, EstimateConfig

    assert EstimateConfig().model == MODE_OF_PRIOR[TrackConfig().prior] == "auto"
    assert EstimateConfig().run_config(0).model == "auto"


def test_default_dropouts_are_20_s_or_a_tenth_of_a_short_run_and_say_so():
    from experiments.estimate import default_dropouts, shortened_dropouts_note

    assert default_dropouts(600.0) == ((180.0, 20.0), (330.0, 20.0), (480.0, 20.0))
    assert default_dropouts(200.0) == ((60.0, 20.0), (110.0, 20.0), (160.0, 20.0))
    assert shortened_dropouts_note(default_dropouts(600.0)) is None
    assert default_dropouts(150.0) == ((45.0, 15.0), (82.5, 15.0), (120.0, 15.0))
    note = shortened_dropouts_note(default_dropouts(150.0))
    assert note is not None and note.startswith("DVL dropouts: 15 s at 45, 82.5, 120 s (a tenth of the run")


def test_estimate_says_when_the_default_dropouts_are_shortened(tmp_path, capsys):
    """--duration 150: the default dropouts are 15 s (a tenth of the run), one line says so and the
    summary records them; 250 s keeps 20 s and says nothing, nor do windows given with --dvl-dropout."""
    argv = ["estimate", "--source", "sim", "--calibration", "30", "--estimator", "random-walk", "--no-progress"]
    assert main([*argv, "--duration", "150", "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("DVL dropouts")]
    assert lines == [
        "DVL dropouts: 15 s at 45, 82.5, 120 s (a tenth of the run: the default's 20 s only in a run of 200 s or "
        "more; --dvl-dropout sets them)"
    ]
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["dvl_dropouts"] == [[45.0, 15.0], [82.5, 15.0], [120.0, 15.0]]
    assert s["random-walk"]["in_dropout"]["steps"] > 0
    assert main([*argv, "--duration", "250", "--out", str(tmp_path / "b")]) == 0
    assert "DVL dropouts" not in capsys.readouterr().out
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["dvl_dropouts"] == [
        [75.0, 20.0],
        [137.5, 20.0],
        [200.0, 20.0],
    ]
    assert main([*argv, "--duration", "150", "--dvl-dropout", "50:10", "--out", str(tmp_path / "c")]) == 0
    assert "DVL dropouts" not in capsys.readouterr().out
