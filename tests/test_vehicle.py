"""Vehicles of any thruster count: the vehicle file (its [vehicle] table, thruster names and positions, its
one-line refusals), the plant's paths for N = 1, 2, 4, the planners, filters and baselines on four thrusters,
and the commands on the shipped BlueROV2 Heavy (``--vehicle bluerov2-heavy``)."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest
import torch

from dynamics.plant import scenarios
from dynamics.plant.equations import Conditions, Plant, PlantState
from dynamics.plant.params import (
    ParamError,
    PlantParams,
    ThrusterParams,
    dagon,
    load_vehicle,
    variant_names,
    vehicle_file,
    vehicle_names,
)
from experiments.cli import main

BLUEROV = "bluerov2-heavy"


def thruster(alpha: float, arm: float, **kw) -> ThrusterParams:
    base = dict(k_fwd_lin=0.3, k_fwd_quad=0.02, k_rev_lin=0.2, k_rev_quad=0.015, n_min=-10.0, n_max=12.0, tau=0.2)
    return ThrusterParams(alpha=alpha, arm=arm, **{**base, **kw})


def vehicle(n: int) -> PlantParams:
    """Dagon's hull with 1, 2 or 4 thrusters (4: the BlueROV2 Heavy's with a rate limit)."""
    if n == 4:
        return load_vehicle(BLUEROV).with_thrusters(rate_limit=6.0)
    ths = {
        1: (thruster(0.5, 0.3),),
        2: (thruster(0.3, 0.4), thruster(-1.2, -0.2, rate_limit=30.0)),
    }[n]
    return dagon().with_(thrusters=ths)


# -- the vehicle file -------------------------------------------------------------------------------------
def test_the_bluerov2_file_derives_its_arms_from_positions_and_round_trips(tmp_path):
    p = load_vehicle(BLUEROV)
    assert p.n_thrusters == 4 and p.B.shape == (3, 4)
    assert "BlueROV2" in p.name and "Wu" in p.reference and "von Benzon" in p.reference
    # Wu's allocation matrix: yaw arms -0.1888, 0.1888, 0.1888, -0.1888 m at 45 degrees
    np.testing.assert_allclose(p.B[2], [-0.1888, 0.1888, 0.1888, -0.1888], atol=1e-4)
    np.testing.assert_allclose(np.abs(p.B[:2]), math.sqrt(0.5), atol=1e-12)
    assert [t.name.split()[0] for t in p.thrusters] == ["T1", "T2", "T3", "T4"]
    assert p.weak_axes() == ()
    path = tmp_path / "again.toml"
    p.save(path, "round trip")
    q = PlantParams.load(path)
    assert q.thrusters == p.thrusters and q.name == p.name and q.reference == p.reference
    np.testing.assert_array_equal(q.M, p.M)
    assert set(vehicle_names()) >= {"dagon", BLUEROV}
    assert vehicle_file("dagon") == vehicle_file(None)
    assert tuple(v for v in variant_names(BLUEROV) if not v.startswith("gen-")) == (
        "heavy",
        "slow-lag",
        "weak-thruster",
    )
    heavy = PlantParams.load("heavy", vehicle=BLUEROV)
    np.testing.assert_allclose(heavy.M, 1.3 * p.M)
    weak = PlantParams.load("weak-thruster", vehicle=BLUEROV)
    assert weak.thrusters[1].k_fwd_quad == pytest.approx(0.6 * p.thrusters[1].k_fwd_quad)
    # Dagon's file is what it was: no [vehicle] table, arms given, the same numbers
    d = dagon()
    assert d.name == "" and all(t.position is None for t in d.thrusters)
    assert d.thrusters[0].arm == -0.5774748359552184 and d.M[0, 0] == 82.5


THRUSTER_3 = "[[thruster]]\nalpha = 1.0\narm = 0.2\nk_fwd_lin = 1.0\nk_fwd_quad = 1.0\nk_rev_lin = 1.0\n" + (
    "k_rev_quad = 1.0\nn_min = -1.0\nn_max = 1.0\n"
)


@pytest.mark.parametrize(
    "change, message",
    [
        (("arm = 0.2\n", "arm = 0.2\nposition = [0.1, 0.2]\n"), r"\[\[thruster\]\] 3: give arm or position, not both"),
        (("arm = 0.2\n", "position = [0.1]\n"), r"\[\[thruster\]\] 3: position: expected \[x, y\] in metres"),
        (("arm = 0.2\n", 'position = "front"\n'), r"\[\[thruster\]\] 3: position: expected \[x, y\]"),
        (("arm = 0.2\n", ""), r"\[\[thruster\]\] 3: arm: missing \(or give position"),
        (("alpha = 1.0\n", ""), r"\[\[thruster\]\] 3: alpha: missing"),
        (("arm = 0.2\n", "arm = 0.2\nname = 3\n"), r"\[\[thruster\]\] 3: name: expected a string"),
        (("arm = 0.2\n", "arm = 0.2\nspin = 1\n"), r"\[\[thruster\]\] 3: spin: unknown field"),
        (("n_max = 1.0\n", 'n_max = "full"\n'), r"\[\[thruster\]\] 3: n_max: expected a number"),
        (("n_max = 1.0\n", "n_max = 1.0\ntau = -0.5\n"), r"\[\[thruster\]\] 3: tau: must be >= 0"),
    ],
)
def test_a_bad_thruster_table_is_refused_in_the_files_terms(tmp_path, change, message):
    two = load_vehicle(BLUEROV).with_(thrusters=load_vehicle(BLUEROV).thrusters[:2]).to_toml()
    path = tmp_path / "bluerov2.toml"
    path.write_text(two + "\n" + THRUSTER_3.replace(*change))
    with pytest.raises(ParamError, match=r"^" + str(path).replace(".", r"\.") + ": " + message) as err:
        PlantParams.load(path)
    assert len(str(err.value).splitlines()) == 1


def test_a_bad_vehicle_table_is_refused(tmp_path):
    text = load_vehicle(BLUEROV).to_toml()
    for bad, message in (
        (text.replace("[vehicle]\n", "[vehicle]\nbuilder = 'me'\n"), r"\[vehicle\].builder: unknown field"),
        (text.replace("[vehicle]\n", "[vehicles]\n"), r"vehicles: unknown table"),
    ):
        (tmp_path / "v.toml").write_text(bad)
        with pytest.raises(ParamError, match=message):
            PlantParams.load(tmp_path / "v.toml")
    with pytest.raises(ParamError, match=r"no such vehicle file \(shipped vehicles: dagon, bluerov2-heavy"):
        load_vehicle("submarine")


# -- the plant for any N ------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 4])
def test_plant_paths_agree_for_any_number_of_thrusters(n):
    """The single-state hot path, the batched numpy path, torch, the folded batch, the period and the
    compiled periods give one model for N thrusters, under a fault on the last thruster and a current."""
    from dynamics.plant import fast

    plant = Plant(vehicle(n))
    lo, hi = plant.n_min, plant.n_max
    rng = np.random.default_rng(n)
    nu = rng.uniform(-0.2, 0.2, (16, 3))
    ns = rng.uniform(lo, hi, (16, n))
    a = plant.accel(nu, ns)
    np.testing.assert_allclose(plant.accel(torch.tensor(nu), torch.tensor(ns)).numpy(), a, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(plant.accel_batch(nu, ns), a, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose([plant.accel_one(nu[i], ns[i]) for i in range(16)], a, rtol=1e-12, atol=1e-14)
    text = f'name = "f"\n[[fault]]\nkind = "failure"\nthruster = {n}\ntime = 1.0\n[current]\nspeed = 0.05\n'
    scen = scenarios.compose([scenarios.parse(tomllib.loads(text), "f")])
    cond = scen.conditions(2.0, n)
    assert cond.efficiency.shape == (n,) and cond.stuck[-1]
    one = PlantState(np.array([[0.1, -0.05, 0.2]]), rng.uniform(lo, hi, (1, n)), np.array([[1.0, -2.0, 0.4]]))
    batch = PlantState(np.repeat(one.nu, 3, 0), np.repeat(one.n, 3, 0), np.repeat(one.pose, 3, 0))
    nu_p, n_p, psi_p = batch.nu, batch.n, batch.pose[:, 2]
    U = rng.uniform(lo, hi, (1, 12, n))
    for k in range(12):
        one = plant.step(one, U[:, k], cond)
        batch = plant.step(batch, np.repeat(U[:, k], 3, 0), cond)
        nu_p, n_p, psi_p = plant.period(nu_p, n_p, psi_p, np.repeat(U[:, k], 3, 0), cond)
    np.testing.assert_allclose(one.nu[0], batch.nu[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(nu_p[0], one.nu[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(n_p[0], one.n[0], atol=1e-12)
    assert one.n[0, -1] == 0.0  # the failed thruster is held at zero
    assert np.abs(one.nu).max() > 0.01
    if fast.available():
        x0, n0 = np.array([0.1, -0.05, 0.2]), rng.uniform(lo, hi)
        got, n_got, _ = fast.periods(plant, x0, n0, 0.4, np.repeat(U, 2, 0), [cond] * 12)
        nu_w, n_w, psi_w = x0[None], n0[None], np.array([0.4])
        for k in range(12):
            nu_w, n_w, psi_w = plant.period(nu_w, n_w, psi_w, U[:, k], cond)
        np.testing.assert_allclose(got[0, -1], nu_w[0], atol=1e-12)
        np.testing.assert_allclose(n_got[0], n_w[0], atol=1e-12)


def test_the_steady_command_of_four_thrusters_holds_the_velocity():
    plant = Plant(load_vehicle(BLUEROV))
    for nu in ([0.3, 0.0, 0.0], [0.2, 0.05, 0.2], [-0.1, 0.1, -0.3]):
        n = plant.steady_command(np.array(nu))
        assert n.shape == (4,)
        np.testing.assert_allclose(plant.accel(np.array([nu]), n[None])[0], 0.0, atol=1e-9)
    assert plant.reachable(np.array([0.6, 0.0, 0.0])) and not plant.reachable(np.array([1.2, 0.0, 0.0]))
    assert PlantState.zeros(2, 4).n.shape == (2, 4) and PlantState.at([0.1, 0, 0], n_thrusters=4).n.shape == (1, 4)
    assert Conditions().efficiency.shape == ()  # the nominal conditions hold for any N


def test_a_fault_names_a_thruster_the_vehicle_has():
    scen = scenarios.load("thruster-failure")  # thruster 2
    scen.validate(300.0, 2)
    message = r"fault\[0\].thruster = 2, but the vehicle has 1 thruster \(1..1\)"
    with pytest.raises(scenarios.ScenarioError, match=message):
        scen.validate(300.0, 1)


# -- the planners, baselines and filters on four thrusters ---------------------------------------------------
@pytest.fixture(scope="module")
def bluerov_model():
    """The physics model of the BlueROV2 with its residual fitted on a short simulated log."""
    from dynamics.learned.models import ModelConfig, make_model
    from dynamics.plant.simulate import make_inputs, simulate

    plant = Plant(load_vehicle(BLUEROV))
    t = plant.dt * np.arange(601)
    log = simulate(plant, scenarios.load("nominal"), make_inputs("sinusoid", t, plant, 0).cmd, 60.0, seed=0)
    model = make_model("physics", 7, 3, ModelConfig(hidden=(16,), members=4), seed=0, base="ensemble", plant=plant)
    model.fit(np.concatenate([log.nu, log.cmd], 1)[:-1], log.accel[:-1], max_epochs=5)
    return plant, model


def test_planners_and_baselines_act_on_four_thrusters(bluerov_model):
    from mpc.base import Limits
    from mpc.build import make_controller
    from mpc.linear import LinearSettings
    from mpc.mppi import CEMSettings, MPPISettings

    plant, model = bluerov_model
    limits = Limits.from_plant(plant)
    ref = np.tile([0.2, 0.0, 0.1], (8, 1))
    lin, mppi, cem = LinearSettings(horizon=8), MPPISettings(horizon=8, samples=64), CEMSettings(horizon=8, samples=64)
    settings = {"linear": lin, "oracle-linear": lin, "mppi": mppi, "nominal": mppi, "cem": cem, "nominal-cem": cem}
    reached = {}
    for name in ("linear", "mppi", "cem", "oracle-linear", "nominal", "nominal-cem", "pid", "lqr"):
        c = make_controller(name, plant, model, limits, settings.get(name), seed=0, truth=plant)
        state, prev = PlantState.at([0.05, 0.0, 0.0], n_thrusters=4), np.zeros(4)
        for k in range(30):  # 3 s of a closed loop on the true plant
            c.observe(k * plant.dt, state, prev)
            cmd, _ = c.act(state.nu[0], ref, k * plant.dt)
            assert cmd.shape == (4,) and np.all(np.isfinite(cmd)), name
            assert np.all(cmd <= limits.n_max + 1e-9) and np.all(cmd >= limits.n_min - 1e-9), name
            prev = limits.clip(cmd, prev)
            state = plant.step(state, prev[None])
        if c.plan is not None:
            assert np.asarray(c.plan).shape == (8, 4), name
        reached[name] = state.nu[0].round(3)
    for nu in reached.values():  # every one of them tracks the surge and yaw-rate set points
        assert abs(nu[0] - 0.2) < 0.05 and abs(nu[1]) < 0.03 and abs(nu[2] - 0.1) < 0.05, reached
    from mpc.predictors import PlantPredictor

    A, B, cc = PlantPredictor(plant).linearise(np.zeros(3), np.full((5, 4), 0.3), np.zeros(3))
    assert A.shape == (5, 7, 7) and B.shape == (5, 7, 4) and cc.shape == (5, 7)


def test_the_filters_predict_with_four_thruster_inputs(bluerov_model):
    from estimation.estimators import UKFSettings, make_estimator

    plant, model = bluerov_model
    R = np.diag([2.5e-5, 2.5e-5, 9e-6])
    u = np.array([0.4, 0.4, -0.4, -0.4])  # forward
    for name in ("ukf-learned-q", "ukf-physics", "ukf-fixed-q"):
        f = make_estimator(name, UKFSettings().context(plant.dt, R, model, plant))
        f.reset(np.zeros(3), R.copy())
        for _ in range(5):
            x, P = f.step(u, np.full(3, np.nan))
        assert x[0] > 0.02 and abs(x[1]) < 0.01 and np.all(np.isfinite(P)), name


def test_the_gymnasium_env_has_one_action_per_thruster():
    import gymnasium as gym

    env = gym.make("experiments.envs:auv/DagonTrack-v0", duration=5.0, vehicle=BLUEROV)
    assert env.action_space.shape == (4,)
    env.reset(seed=0)
    obs, reward, *_ = env.step(np.array([1.0, 1.0, -1.0, -1.0], dtype=np.float32))
    assert np.isfinite(reward) and obs.shape == (6,)


# -- the commands --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["track", "simulate", "estimate", "compare", "benchmark", "replay", "tune"])
def test_a_vehicle_with_no_yaw_force_is_refused_in_one_line(tmp_path, capsys, command):
    """Two thrusters through the centre: no moment. Refused before anything runs."""
    bad = tmp_path / "sled.toml"
    bad.write_text(
        dagon().to_toml().split("[[thruster]]")[0]
        + "[[thruster]]\nalpha = 0.0\nposition = [0.5, 0.0]\nk_fwd_lin = 1.0\nk_fwd_quad = 0.0\nk_rev_lin = 1.0\n"
        + "k_rev_quad = 0.0\nn_min = -1.0\nn_max = 1.0\n"
        + "[[thruster]]\nalpha = 1.5707963267948966\narm = 0.0\nk_fwd_lin = 1.0\nk_fwd_quad = 0.0\n"
        + "k_rev_lin = 1.0\nk_rev_quad = 0.0\nn_min = -1.0\nn_max = 1.0\n"
    )
    out = tmp_path / "out"
    assert main([command, "--vehicle", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no thruster produces force on the yaw axis" in err, err
    assert str(bad) in err and not out.exists()


def test_a_vehicle_with_a_weak_axis_is_warned_about(tmp_path, capsys):
    """Two thrusters: every axis is reached, but not each on its own (B has rank 2)."""
    p = dagon().with_(thrusters=(thruster(0.0, 0.4), thruster(math.pi / 2, -0.3)))
    path = tmp_path / "two.toml"
    p.save(path)
    assert main(["simulate", "--vehicle", str(path), "--duration", "5", "--out", str(tmp_path / "log.csv")]) == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning")]
    assert len(err) == 1 and "cannot act on surge, sway, yaw alone" in err[0]
    with open(tmp_path / "log.csv", newline="") as f:
        header = next(row for row in csv.reader(f) if not row[0].startswith("#"))  # past the log's preamble
    assert "th2" in header and "th3" not in header


def test_option_errors_name_the_vehicle(tmp_path, capsys, dagon_csv):
    fifth = tmp_path / "fifth.toml"
    fifth.write_text('[[fault]]\nkind = "failure"\nthruster = 5\ntime = 150.0\n')
    cases = [
        (
            ["track", "--vehicle", BLUEROV, "--prior", "log", "--data", str(dagon_csv)],
            "the log has 3 thruster columns, the vehicle 4",
        ),
        (["track", "--vehicle", BLUEROV, "--params", "dagon"], "--params: dagon: no such parameter file"),
        (["track", "--vehicle", "submarine"], "--vehicle: submarine: no such vehicle file"),
        (
            ["track", "--vehicle", BLUEROV, "--scenario", str(fifth), "--duration", "200"],
            "fault[0].thruster = 5, but the vehicle has 4 thrusters (1..4)",
        ),
        (
            ["estimate", "--vehicle", BLUEROV, "--source", "log", "--data", str(dagon_csv)],
            "--data: " + str(dagon_csv) + ": the log has 3 thruster columns, the vehicle 4",
        ),
        (
            ["replay", "--vehicle", BLUEROV, "--data", str(dagon_csv)],
            "the header has 3 thruster columns (th1..th3), the vehicle 4",
        ),
    ]
    for argv, message in cases:
        assert main([*argv, "--out", str(tmp_path / "o")]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, (argv, err)


def reference_rms(cols: dict, warmup: float) -> float:
    keep = np.asarray(cols["t"], dtype=float) >= warmup
    ref = np.stack([np.asarray(cols[f"ref_{a}"], dtype=float)[keep] for a in "uvr"])
    return float(np.sqrt(np.mean(ref**2)))


def read_columns(path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) if r[k] else math.nan for r in rows] for k in rows[0] if k != "status"}


@pytest.mark.slow
def test_track_on_the_bluerov2_beats_doing_nothing(tmp_path, capsys):
    out = tmp_path / "t"
    argv = ["track", "--vehicle", BLUEROV, "--duration", "40", "--warmup", "10", "--no-progress", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    cols = read_columns(out / "timeseries.csv")
    assert {"n1", "n2", "n3", "n4"} <= set(cols) and "n5" not in cols
    assert s["config"]["vehicle"] == BLUEROV and s["violations"] == 0 and s["fallbacks"] == 0
    idle = reference_rms(cols, 10.0)  # the RMSE of doing nothing: the vehicle at rest
    assert math.isfinite(s["rmse_total"]) and s["rmse_total"] < 0.1 * idle, (s["rmse_total"], idle)
    assert s["estimate_rmse_total"] < 0.02


@pytest.mark.slow
def test_benchmark_quick_on_the_bluerov2(tmp_path, capsys):
    out = tmp_path / "b"
    argv = [
        "benchmark", "--vehicle", BLUEROV, "--quick", "--references", "survey", "--duration", "54",
        "--warmup", "30", "--controllers", "linear,oracle-linear,nominal-linear,pid", "--workers", "0",
        "--no-progress", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    by = {r["row"]: r for r in s["rows"]}
    assert by["oracle-linear"]["ratio_mean"] == pytest.approx(1.0)
    assert not s["sanity"]["oracle_beaten"]
    with open(out / "cases.csv", newline="") as f:
        rows = {(r["controller"], r["scenario"]): float(r["rmse_total"]) for r in csv.DictReader(f)}
    assert len(rows) == 2 * 4 and all(0 < v < 0.05 for v in rows.values()), rows
    # nominal: the learned row plans on the vehicle's model plus a residual, near its oracle (1.09x here);
    # the nominal-model row plans on the true plant, so it is the oracle
    assert rows["linear", "nominal"] < 1.3 * rows["oracle-linear", "nominal"], rows
    assert rows["nominal-linear", "nominal"] == pytest.approx(rows["oracle-linear", "nominal"], rel=1e-3)
    # a thruster degrades at 50 s (the tune split's fault: CI runs no held-out case): the learned row
    # adapts (0.73x the nominal row's RMSE here), PID and the nominal row do not
    fail = "thruster-degradation@50"
    assert rows["linear", fail] < 0.85 * min(rows["nominal-linear", fail], rows["pid", fail]), rows


@pytest.mark.slow
def test_estimate_from_a_bluerov2_simulation(tmp_path, capsys):
    out = tmp_path / "e"
    argv = [
        "estimate", "--vehicle", BLUEROV, "--source", "sim", "--duration", "60", "--calibration", "40",
        "--dvl-dropout", "30:10", "--no-progress", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["vehicle"] == BLUEROV
    for name in ("ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk"):
        m, out_drop = s[name], s[name]["outside_dropout"]
        assert all(math.isfinite(m[k]) for k in ("rmse_u", "rmse_v", "rmse_r", "nees_mean")), name
        # with the DVL there every filter follows the vehicle to the sensors' noise (3-7 mm/s here)
        assert max(out_drop["rmse_u"], out_drop["rmse_v"], out_drop["rmse_r"]) < 0.015, (name, out_drop)
    # in the 10 s dropout the filter on the vehicle's own model coasts on it (3 mm/s here); the random walk
    # holds its last value (47 and 95 mm/s)
    phys, walk = s["ukf-physics"]["in_dropout"], s["random-walk"]["in_dropout"]
    assert max(phys["rmse_u"], phys["rmse_v"]) < 0.01 and phys["coverage_2sigma_all"] > 0.9, phys
    assert phys["rmse_u"] < 0.2 * walk["rmse_u"] and phys["rmse_v"] < 0.2 * walk["rmse_v"], (phys, walk)
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "ukf-physics:u" in header


def test_a_run_on_dagon_keeps_its_identity_but_for_the_vehicle():
    from experiments.closed_loop import SCHEMA, TrackConfig

    cfg = TrackConfig.of(duration=20.0, warmup=5.0)
    assert cfg.vehicle == "dagon" and cfg.to_dict()["vehicle"] == "dagon" and SCHEMA == 7
    assert replace(cfg, vehicle=BLUEROV).to_dict() != cfg.to_dict()


def test_from_a_bag_to_a_tracking_run(tmp_path):
    """docs/vehicle.md's five commands, on a shorter recording: a simulated BlueROV2 bag ingested,
    calibrated, replayed, filtered and tracked, each step checked for what it gives."""
    from pathlib import Path

    from dynamics.data import load_dagon
    from dynamics.plant.params import load_vehicle

    root = Path(__file__).resolve().parents[1]
    sim, log, fit = tmp_path / "rov-sim.csv", tmp_path / "rov.csv", tmp_path / "rov-fit.toml"
    argv = ["simulate", "--vehicle", BLUEROV, "--inputs", "pilot", "--duration", "300", "--format", "mcap"]
    assert main([*argv, "--out", str(sim)]) == 0
    mapping = root / "examples" / "maps" / "bluerov2-heavy-simulated.toml"
    argv = ["ingest", str(tmp_path / "rov-sim"), "--map", str(mapping), "--vehicle", BLUEROV, "--out", str(log)]
    assert main(argv) == 0
    truth, got = load_dagon(sim), load_dagon(log, n_thrusters=4)
    assert len(got) == len(truth)  # one segment: no gap in a simulated DVL stream
    # the bag carries the measurements (DVL and gyro noise), the CSV the truth: within the sensors' noise
    assert np.sqrt(np.mean((got.X[:, :3] - truth.X[:, :3]) ** 2, 0)).max() < 0.01
    # the thrusters' speeds held: each row the recorded one of its step or, where the stamp's rounding to
    # nanoseconds puts it a hair after the row's time, of the step before
    n, n_true = got.X[1:, 3:], truth.X[:, 3:]
    same = np.isclose(n, n_true[1:], atol=1e-9) | np.isclose(n, n_true[:-1], atol=1e-9)
    assert same.all()
    argv = ["calibrate", "--vehicle", BLUEROV, "--start", "vehicle", "--data", str(log), "--out", str(fit)]
    assert main([*argv, "--report", str(tmp_path / "cal"), "--max-nfev", "60"]) == 0
    report = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    true, fitted = load_vehicle(BLUEROV), load_vehicle(fit)
    assert fitted.n_thrusters == 4
    # the thrust directions from a rough start (the shipped file's) to 0.05 rad; sway's mass to 20%
    assert np.abs(np.array([t.alpha for t in fitted.thrusters]) - [t.alpha for t in true.thrusters]).max() < 0.05
    assert abs(fitted.M[1, 1] / true.M[1, 1] - 1) < 0.2
    # the fitted file explains held-out rows (0.88 / 0.76 / 0.98 on the 900 s recording of docs/vehicle.md)
    assert min(report["onestep_r2"].values()) > 0.5, report["onestep_r2"]
    argv = ["replay", "--vehicle", str(fit), "--data", str(log), "--strategy", "reservoir", "--limit", "300"]
    assert main([*argv, "--workers", "0", "--no-progress", "--out", str(tmp_path / "replay")]) == 0
    argv = ["estimate", "--vehicle", str(fit), "--source", "log", "--data", str(log), "--duration", "200"]
    argv += ["--calibration", "100", "--estimator", "ukf-physics,random-walk", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "est")]) == 0
    est = json.loads((tmp_path / "est" / "summary.json").read_text())  # one seed: its files at the top
    assert est["ukf-physics"]["rmse_u"] < 0.5 * est["random-walk"]["rmse_u"]
    argv = ["track", "--vehicle", str(fit), "--reference", "log", "--data", str(log), "--duration", "60"]
    assert main([*argv, "--warmup", "20", "--no-progress", "--out", str(tmp_path / "track")]) == 0
    trk = json.loads((tmp_path / "track" / "summary.json").read_text())
    assert math.isfinite(trk["rmse_total"]) and trk["rmse_u"] < 0.05 and trk["rmse_v"] < 0.05


def test_the_wrong_prior_family_is_shipped_as_made_and_split():
    """The shipped wrong-* variants are what dynamics.plant.family makes; tune and test share no member and
    each kind of error (mass, damping, a reversed thruster, the layout, several at once) is in both."""
    import math

    from dynamics.plant import family
    from dynamics.plant.params import PlantParams, dagon, variant_dir

    base = dagon()
    for m in family.FAMILY:
        shipped = (variant_dir() / f"{m.name}.toml").read_text()
        assert shipped == family.make(m).to_toml(family.header(m)), m.name  # python -m dynamics.plant.family
        PlantParams.load(m.name)  # a variant of Dagon by name
    tune, test = ({m.name for m in family.members(s)} for s in ("tune", "test"))
    assert tune and test and not tune & test and tune | test == {m.name for m in family.FAMILY}
    for split in ("tune", "test"):
        kinds = {m.name.split("-")[1] for m in family.members(split)}
        assert {"mass", "damping", "reversed", "mix"} <= kinds and kinds & {"swapped", "rotated"}
    heavy = family.make(next(m for m in family.FAMILY if m.name == "wrong-mass-x3"))
    np.testing.assert_allclose(heavy.M, 3 * base.M)
    rev = family.make(next(m for m in family.FAMILY if m.name == "wrong-reversed-2"))
    t0, t1 = base.thrusters[1], rev.thrusters[1]
    assert math.isclose(math.cos(t1.alpha), -math.cos(t0.alpha), abs_tol=1e-12) and t1.arm == -t0.arm
    assert rev.thrusters[0] == base.thrusters[0] and rev.thrusters[2] == base.thrusters[2]
