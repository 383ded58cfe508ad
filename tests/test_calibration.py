"""Calibration: recovers a known plant; the committed Dagon set meets its floors; the commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dynamics.data import load_dagon, subsampled_sequential
from dynamics.metrics import r2_per_output
from dynamics.plant import calibration as cal
from dynamics.plant.equations import Plant, PlantState
from dynamics.plant.params import dagon
from dynamics.plant.simulate import make_inputs
from experiments.cli import main


def known_log(seconds: float = 150.0, batch: int = 4):
    """Noise-free (nu, n) -> nu_dot rows from the Dagon plant under sinusoids, several runs at once."""
    p = dagon().with_thrusters(tau=0.0)
    plant = Plant(p)
    T = int(seconds / p.dt)
    t = p.dt * np.arange(T)
    cmds = np.stack([make_inputs("sinusoid", t, plant, seed=s).cmd for s in range(batch)], 1)  # [T, B, 3]
    state = PlantState.zeros(batch)
    X, Y = [], []
    for k in range(T):
        state = plant.step(state, cmds[k])
        X.append(np.concatenate([state.nu, state.n], 1))
        Y.append(plant.accel(state.nu, state.n))
    return p, np.concatenate(X), np.concatenate(Y)


@pytest.mark.slow
def test_calibration_recovers_a_known_plant_within_5_percent():
    truth, X, Y = known_log()
    f = cal.fit(X, Y, dt=truth.dt, max_nfev=300)
    est = f.params
    rel = lambda a, b: np.abs(a - b) / np.maximum(np.abs(b), 0.05 * np.abs(b).max())  # noqa: E731
    assert rel(est.M, truth.M).max() < 0.05
    assert rel(est.d_lin, truth.d_lin).max() < 0.05
    assert rel(est.d_quad, truth.d_quad).max() < 0.05
    assert rel(est.lift, truth.lift).max() < 0.05
    k_est = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in est.thrusters])
    k_true = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in truth.thrusters])
    assert rel(k_est, k_true).max() < 0.05
    np.testing.assert_allclose([t.alpha for t in est.thrusters], [t.alpha for t in truth.thrusters], atol=0.02)
    np.testing.assert_allclose([t.arm for t in est.thrusters], [t.arm for t in truth.thrusters], rtol=0.05)


def test_committed_dagon_parameters_meet_the_floors(dagon_csv):
    data = load_dagon(dagon_csv)
    split = subsampled_sequential(len(data))
    p = dagon()
    r2 = cal.onestep_r2(p, data.X[split.test], data.Y[split.test])
    assert np.all(r2 >= 0.80), r2
    # free run from the recorded state under the recorded speeds, 2,000-row segments, all at once
    starts = np.arange(0, len(data) - 1999, 2000)
    sims = cal.free_run(p, data.X[starts, :3], np.stack([data.X[s : s + 2000, 3:] for s in starts], 1))
    for i, s in enumerate(starts):
        seg = r2_per_output(sims[:, i], data.X[s : s + 2000, :3])
        assert np.all(seg >= 0.5), (s, seg)


def test_calibrate_command_writes_params_and_report(dagon_csv, tmp_path, capsys):
    out = tmp_path / "params.toml"
    rc = main(["calibrate", "--data", str(dagon_csv), "--out", str(out), "--max-nfev", "3", "--segment", "3000"])
    assert rc == 0
    rep = json.loads((tmp_path / "calibration.json").read_text())
    assert set(rep["onestep_r2"]) == {"u", "v", "r"} and set(rep["freerun_r2"]) == {"u", "v", "r"}
    assert (tmp_path / "calibration.png").stat().st_size > 10_000
    from dynamics.plant.params import PlantParams

    assert PlantParams.load(out).dt == pytest.approx(0.252, abs=1e-3)
    assert "one-step R2 (held out)" in capsys.readouterr().out


def test_calibrate_on_the_first_rows_of_a_log(dagon_csv, tmp_path, capsys):
    """--split sequential --train-fraction F fits on the log's first F of the rows only (a held-out
    estimation then evaluates after them); the fraction without the sequential split is refused."""
    out = tmp_path / "p36.toml"
    args = ["calibrate", "--data", str(dagon_csv), "--out", str(out), "--max-nfev", "2", "--segment", "3000"]
    assert main([*args, "--split", "sequential", "--train-fraction", "0.36"]) == 0
    rep = json.loads((tmp_path / "calibration.json").read_text())
    n = len(np.loadtxt(dagon_csv, delimiter=",", skiprows=1, usecols=0))
    assert rep["split"] == "sequential" and rep["fit_rows"] == round(0.36 * n)
    capsys.readouterr()
    assert main([*args, "--train-fraction", "0.36"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--train-fraction" in err[0] and "sequential" in err[0]


def test_simulate_then_replay_round_trip(tmp_path, capsys):
    log = tmp_path / "log.csv"
    assert main(["simulate", "--duration", "60", "--seed", "1", "--out", str(log)]) == 0
    data = load_dagon(log)
    assert len(data) == round(60 / dagon().dt) + 1
    header = next(ln for ln in log.read_text().splitlines() if not ln.startswith("#")).split(",")  # after a preamble
    assert header[:10] == ["t", "u", "v", "r", "th1", "th2", "th3", "udot", "vdot", "rdot"]
    # the recorded accelerations are central differences of the recorded velocities
    np.testing.assert_allclose(
        data.Y[1:-1], (data.X[2:, :3] - data.X[:-2, :3]) / (2 * dagon().dt), rtol=1e-3, atol=1e-9
    )
    out = tmp_path / "replay"
    assert (
        main(
            [
                "replay",
                "--data",
                str(log),
                "--strategy",
                "fifo",
                "--limit",
                "30",
                "--out",
                str(out),
                "--workers",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "ensemble" / "fifo" / "seed0" / "summary.json").read_text())
    assert np.isfinite(s["cumulative_mse"]) and s["dataset_use"] == 1.0


def test_simulate_is_reproducible(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for p in (a, b):
        assert (
            main(["simulate", "--duration", "20", "--seed", "7", "--scenario", "process-noise", "--out", str(p)]) == 0
        )
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["simulate", "--scenario", "storm"], "auv simulate: error: unknown scenario 'storm'"),
        (
            ["simulate", "--scenario", "thruster-failure", "--duration", "60"],
            "fault[0].time = 150 s is beyond the duration 60 s",
        ),
        (["simulate", "--duration", "-1"], "auv simulate: error: --duration: must be a number in (0, 86400]"),
        (["simulate", "--inputs", "noise"], "--inputs: 'noise' is neither"),
        (["simulate", "--params", "nope.toml"], "nope.toml: no such parameter file"),
        (["calibrate", "--data", "nope.csv"], "auv calibrate: error: nope.csv: no such file"),
    ],
)
def test_bad_options_give_one_line_and_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "log.csv").exists()


def test_bad_parameter_file_is_refused_by_simulate(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(dagon().to_toml().replace("d_lin = [", "d_lin = [-1.0, 0.0, 0.0] #", 1))
    assert main(["simulate", "--params", str(bad), "--out", str(tmp_path / "x.csv")]) == 2
    assert "d_lin[0]: negative damping" in capsys.readouterr().err
    short = tmp_path / "short.toml"
    short.write_text("\n".join(ln for ln in dagon().to_toml().splitlines() if not ln.startswith("M =")))
    assert main(["track", "--params", str(short), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("short.toml: [plant].M: missing") and len(err.splitlines()) == 1 and "__init__" not in err


# -- a log of commands (issue 34): the thrusters' lag and rate limit ---------------------------------
TRUE_TAU, TRUE_RATE = 0.25, 2.0  # s, normalised command units per second (the BlueROV2's -1 .. 1)


def command_truth():
    """The shipped BlueROV2 Heavy (four vectored thrusters) with a slower lag and a rate limit."""
    from dynamics.plant.params import load_vehicle

    return load_vehicle("bluerov2-heavy").with_thrusters(tau=TRUE_TAU, rate_limit=TRUE_RATE)


def write_command_log(path, seconds: float = 300.0, seed: int = 0, commands: bool = True):
    """300 s at the vehicle's 0.1 s of independent random command levels per thruster (uniform in
    -1 .. 1, each held 0.3-3 s), through the plant with its lag and rate limit; velocities as the
    default sensors measure them (DVL 0.005 m/s, gyro 0.003 rad/s), accelerations their central
    differences, th1..th4 the commands, the preamble ``thrusters: commands`` (none: the old reading)."""
    from dynamics.data import thruster_columns
    from dynamics.io import atomic_write_csv
    from dynamics.plant.scenarios import Scenario
    from dynamics.plant.sensors import Sensors, SensorSpec
    from dynamics.plant.simulate import simulate

    truth = command_truth()
    rng = np.random.default_rng(seed)
    T = int(round(seconds / truth.dt)) + 1
    cmd = np.zeros((T, truth.n_thrusters))
    for j in range(truth.n_thrusters):
        k = 0
        while k < T:
            hold = int(rng.uniform(0.3, 3.0) / truth.dt) + 1
            cmd[k : k + hold, j] = rng.uniform(-1.0, 1.0)
            k += hold
    log = simulate(Plant(truth), Scenario(), cmd, seconds, seed=seed)
    sensors = Sensors(SensorSpec(), truth.dt, seed=seed + 7)
    z = np.stack([sensors.measure(nu, k) for k, nu in enumerate(log.nu)])
    acc = np.gradient(z, log.t, axis=0)
    cols = {"t": log.t, "u": z[:, 0], "v": z[:, 1], "r": z[:, 2]}
    cols |= {c: log.cmd[:, j] for j, c in enumerate(thruster_columns(truth.n_thrusters))}
    cols |= {c: acc[:, j] for j, c in enumerate(("udot", "vdot", "rdot"))}
    atomic_write_csv(path, cols, metadata={"thrusters": "commands"} if commands else None)
    return log


@pytest.fixture(scope="module")
def command_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("commands")
    write_command_log(d / "commands.csv")
    write_command_log(d / "as-speeds.csv", commands=False)  # the same rows, read as actual speeds
    return d


def per_command_error(path) -> np.ndarray:
    """[3, 4] |relative error| of the calibrated file's acceleration per command (u, v, r rows; one
    column per thruster; :func:`calibration.accel_per_command`) against the truth's."""
    from dynamics.plant.params import PlantParams

    truth = cal.accel_per_command(command_truth())
    return np.abs(cal.accel_per_command(PlantParams.load(path)) - truth) / np.abs(truth)


def test_lagged_speeds_are_the_plants_own():
    """lagged_speeds runs Plant.thruster_update: the speeds at the end of each period are those of
    Plant.step under the same commands, lag and rate limit (several candidates in one pass too)."""
    truth = command_truth()
    plant = Plant(truth)
    rng = np.random.default_rng(3)
    cmds = np.repeat(rng.uniform(-1, 1, (20, 4)), 5, axis=0)  # 100 periods, a level every 0.5 s
    state = PlantState.at(np.zeros(3), cmds[0], n_thrusters=4)
    ends = []
    for k in range(len(cmds)):
        state = plant.step(state, cmds[k][None])
        ends.append(state.n[0].copy())
    sub = cal.lagged_speeds(truth, cmds, truth.dt)
    np.testing.assert_allclose(sub[:, -1], np.array(ends), atol=1e-12)
    both = cal.lagged_speeds(truth, cmds, truth.dt, [(0.0, None), (TRUE_TAU, TRUE_RATE)])
    np.testing.assert_allclose(both[1], sub, atol=1e-12)
    np.testing.assert_allclose(both[0], np.repeat(cmds[:, None], truth.substeps, 1), atol=1e-12)
    # the rate limit binds: no sub-step moves a speed by more than rate * h
    assert np.abs(np.diff(sub.reshape(-1, 4), axis=0)).max() <= TRUE_RATE * truth.dt / truth.substeps + 1e-12


@pytest.mark.slow
def test_calibrate_on_commands_fits_the_lag_and_the_thrust_per_command(command_logs, tmp_path, capsys):
    """On a log of commands (lag 0.25 s, rate limit 2/s) `auv calibrate --lag fit` (the default there)
    finds the lag and gets every thruster's acceleration per command on every axis within 10% (measured:
    7.1% worst); read as actual speeds (the old behaviour), the same rows miss it by over 50% (69-81%)."""
    out = tmp_path / "rov.toml"
    args = ["calibrate", "--vehicle", "bluerov2-heavy", "--start", "vehicle", "--segment", "500"]
    assert main([*args, "--data", str(command_logs / "commands.csv"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    err = per_command_error(out)
    assert err.max() < 0.10, np.round(100 * err, 1)
    rep = json.loads((tmp_path / "calibration.json").read_text())
    assert rep["thrusters"] == "commands" and rep["lag"]["source"] == "fit"
    assert rep["lag"]["tau"] == pytest.approx([TRUE_TAU] * 4, rel=0.1)
    assert rep["lag"]["rate_limit"] == pytest.approx([TRUE_RATE] * 4, rel=0.1)
    assert rep["lag"]["search"]["rate_gain"] > 0.2  # the data shows the rate limit: kept
    assert min(rep["freerun_r2"].values()) > 0.95  # the free run drives the commands through the lag
    text = out.read_text()
    assert "records thruster commands" in text and "fitted on the log" in text
    assert "records thruster commands" in printed and "fitted on the log" in printed
    from dynamics.plant.params import PlantParams

    p = PlantParams.load(out)
    assert [t.tau for t in p.thrusters] == pytest.approx([TRUE_TAU] * 4, rel=0.1)
    # item 3: the vehicle's name, its thrusters' names and positions kept (the fit stays near the file)
    v = command_truth()
    assert p.name == f"{v.name} (calibrated on commands.csv)"
    assert [t.name for t in p.thrusters] == [t.name for t in v.thrusters]
    for a, b in zip(p.thrusters, v.thrusters):
        assert a.position is not None and np.hypot(*np.subtract(a.position, b.position)) < 0.03
    assert "position = [" in text and "\narm = " not in text

    old = tmp_path / "old"
    assert main([*args, "--data", str(command_logs / "as-speeds.csv"), "--out", str(old / "rov.toml")]) == 0
    assert "records actual thruster speeds" in capsys.readouterr().out
    old_err = per_command_error(old / "rov.toml")
    assert old_err.min() > 0.5 and old_err.min() > 5 * err.max(), np.round(100 * old_err, 1)


@pytest.mark.slow
def test_calibrate_on_commands_with_the_files_lag(command_logs, tmp_path, capsys):
    """--lag file takes tau and the rate limit from the vehicle file; a fit that leaves a thruster's
    line of action far from the file's position writes its arm and says why (--start data: the mass
    and the arms are not identifiable apart from the lift term, only their ratios are)."""
    veh = tmp_path / "rov-lag.toml"
    veh.write_text(command_truth().to_toml())
    out = tmp_path / "rov.toml"
    argv = ["calibrate", "--vehicle", str(veh), "--lag", "file", "--segment", "500", "--out", str(out)]
    assert main([*argv, "--data", str(command_logs / "commands.csv")]) == 0
    assert "(from rov-lag.toml)" in capsys.readouterr().out
    rep = json.loads((tmp_path / "calibration.json").read_text())
    assert rep["lag"]["source"] == "file" and rep["lag"]["tau"] == [TRUE_TAU] * 4
    assert per_command_error(out).max() < 0.10
    from dynamics.plant.params import PlantParams

    p, text = PlantParams.load(out), out.read_text()
    dropped = [j for j, t in enumerate(p.thrusters) if t.position is None]
    assert dropped  # measured: all four (their fitted arms are about 3.5 m, the file's 0.19 m)
    for j in dropped:
        assert f"# Thruster {j + 1} ({p.thrusters[j].name}): arm written, not position" in text
    assert text.count("\narm = ") == len(dropped) and text.count("position = [") == 4 - len(dropped)


def test_kept_position_is_on_the_fitted_line_of_action():
    from dynamics.plant.params import arm_from_position

    alpha, pos = 0.7853981633974483, (0.156, -0.111)
    arm = arm_from_position(alpha, pos)
    near = cal.kept_position(pos, alpha + 0.02, arm * 1.03)
    assert near is not None and arm_from_position(alpha + 0.02, near) == pytest.approx(arm * 1.03, abs=1e-12)
    assert np.hypot(near[0] - pos[0], near[1] - pos[1]) < 0.02
    assert cal.kept_position(pos, alpha, arm + 0.5) is None and cal.kept_position(None, alpha, arm) is None


def test_lag_fit_on_a_log_of_speeds_is_refused(command_logs, tmp_path, capsys):
    argv = ["calibrate", "--vehicle", "bluerov2-heavy", "--data", str(command_logs / "as-speeds.csv")]
    assert main([*argv, "--lag", "fit", "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--lag fit" in err and "records actual thruster speeds" in err
    assert main([*argv, "--lag", "guess", "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--lag" in err and "guess" in err
    assert not (tmp_path / "x.toml").exists()
