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
    header = log.read_text().splitlines()[0].split(",")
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
