"""Constants that were Dagon's in disguise, sized for the vehicle (dynamics.plant.scaling): exactly Dagon's
on Dagon, the vehicle's share elsewhere (the BlueROV2 Heavy here)."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import pytest

from dynamics.plant.equations import Plant
from dynamics.plant.params import ParamError, PlantParams, dagon, load_vehicle
from dynamics.plant.scaling import (
    DAGON_ACCEL,
    DAGON_SPEEDS,
    accel_ratio,
    speed_ratio,
    vehicle_accel,
    vehicle_speeds,
)
from dynamics.plant.sensors import Sensors, SensorSpec, for_vehicle
from mpc.base import speed_envelope, thrust_accel
from mpc.references import REFERENCES, from_log, make_reference

BLUEROV = "bluerov2-heavy"


@pytest.fixture(scope="module")
def dagon_plant() -> Plant:
    return Plant(dagon())


@pytest.fixture(scope="module")
def rov() -> Plant:
    return Plant(load_vehicle(BLUEROV))


def test_dagon_is_the_reference_point_exactly(dagon_plant):
    """The written Dagon envelope and thrust acceleration are what the functions give on the shipped file,
    to the bit: every ratio is exactly 1 on Dagon (its figures unchanged)."""
    np.testing.assert_array_equal(speed_envelope(dagon_plant), DAGON_SPEEDS)
    np.testing.assert_array_equal(thrust_accel(dagon_plant), DAGON_ACCEL)
    assert np.all(speed_ratio(vehicle_speeds(dagon_plant)) == 1.0)
    assert np.all(accel_ratio(vehicle_accel(dagon_plant)) == 1.0)
    assert np.all(speed_ratio(None) == 1.0)
    assert speed_ratio([np.inf, 0.5, 1.0])[0] == 1.0  # an axis without a bound keeps Dagon's


# -- references -----------------------------------------------------------------------------------
def _write_log(path, dt: float, n: int, with_t: bool = True, preamble: bool = True):
    t = dt * np.arange(n)
    u = 0.1 + 0.05 * np.sin(2 * np.pi * t / 40)
    v = 0.03 * np.sin(2 * np.pi * t / 55 + 1.0)
    r = 0.1 * np.sin(2 * np.pi * t / 30 + 2.0)
    head = "# thrusters: speeds\n" if preamble else ""
    cols = ("t," if with_t else "") + "u,v,r,th1,th2,th3,udot,vdot,rdot\n"
    rows = "".join(
        (f"{float(t[k])!r}," if with_t else "") + f"{float(u[k])!r},{float(v[k])!r},{float(r[k])!r},0,0,0,0,0,0\n"
        for k in range(n)
    )
    path.write_text(head + cols + rows)
    return path


def test_a_log_with_a_clock_plays_at_its_own_time_on_any_vehicle(tmp_path):
    """A log recorded at 0.25 s followed by a 0.1 s vehicle gives the same reference-vs-time curve as on a
    0.25 s one (the window starts at the same row); without a t column rows are dt apart, as before."""
    log = _write_log(tmp_path / "log.csv", 0.25, 1600)
    slow = from_log(log, 120.0, seed=3, dt=0.25)
    fast = from_log(log, 120.0, seed=3, dt=0.1)
    assert slow.name == fast.name
    t = np.arange(0.0, 120.0, 0.05)
    np.testing.assert_allclose(fast(t), slow(t), rtol=0, atol=2e-3)
    # the same log without its clock: rows dt apart (today's behaviour), so at 0.1 s it plays 2.5x fast
    bare = _write_log(tmp_path / "bare.csv", 0.25, 1600, with_t=False, preamble=False)
    old = from_log(bare, 120.0, seed=3, dt=0.1)
    np.testing.assert_array_equal(old.times, 0.1 * np.arange(len(old.times)))
    assert np.abs(old(t) - slow(t)).max() > 0.01
    # rows dt apart need the vehicle's dt
    with pytest.raises(ValueError, match="dt"):
        from_log(bare, 120.0, seed=3)


def test_the_built_in_references_are_sized_for_the_vehicle(dagon_plant, rov):
    """With the vehicle's speeds (auv track --reference-speeds vehicle) every built-in reference is exactly
    what it was on Dagon; on the BlueROV2 each axis is scaled by its envelope over Dagon's (the survey's
    peak surge 0.832 / 0.596 times Dagon's)."""
    t = np.arange(0.0, 300.0, 0.1)
    ratio = speed_envelope(rov) / speed_envelope(dagon_plant)
    for name in REFERENCES.names():
        base = REFERENCES.create(name, duration=300.0, seed=2)
        on_dagon = make_reference(name, 300.0, seed=2, dt=dagon_plant.dt, speeds=speed_envelope(dagon_plant))
        np.testing.assert_array_equal(on_dagon.values, base.values)
        np.testing.assert_array_equal(make_reference(name, 300.0, seed=2).values, base.values)
        on_rov = make_reference(name, 300.0, seed=2, dt=rov.dt, speeds=speed_envelope(rov))
        np.testing.assert_allclose(on_rov(t), base(t) * ratio, rtol=1e-12, atol=0)
        assert rov.reachable(on_rov(t)).mean() > 0.97, name
    dag = make_reference("survey", 300.0, dt=dagon_plant.dt, speeds=speed_envelope(dagon_plant))(t)
    blue = make_reference("survey", 300.0, dt=rov.dt, speeds=speed_envelope(rov))(t)
    assert blue[:, 0].max() / dag[:, 0].max() == pytest.approx(0.832 / 0.596, rel=2e-3)


# -- sensors --------------------------------------------------------------------------------------
SENSORS_TOML = """
[sensors]
dvl_std = 0.02
gyro_std = 0.01
"""


def test_a_vehicle_file_sets_its_own_sensor_noise(tmp_path):
    """[sensors] in the vehicle file: the simulated noise is the vehicle's where the scenario sets none (a
    scenario's own value wins), it survives to_toml, and Dagon (no table) keeps the defaults."""
    text = load_vehicle(BLUEROV).to_toml() + SENSORS_TOML
    p = PlantParams.from_toml(text, source="rov.toml")
    assert p.sensors == {"dvl_std": 0.02, "gyro_std": 0.01}
    assert PlantParams.from_toml(p.to_toml()).sensors == p.sensors
    spec = for_vehicle(SensorSpec(), p)
    assert (spec.dvl_std, spec.gyro_std, spec.outlier_scale) == (0.02, 0.01, 0.1)
    assert for_vehicle(SensorSpec(dvl_std=0.001), p).dvl_std == 0.001
    assert for_vehicle(SensorSpec(), dagon()) == SensorSpec() and dagon().sensors == {}
    s_own, s_def = Sensors(spec, 0.1, seed=1), Sensors(SensorSpec(), 0.1, seed=1)
    own = np.stack([s_own.measure(np.zeros(3), k) for k in range(4000)])
    dflt = np.stack([s_def.measure(np.zeros(3), k) for k in range(4000)])
    np.testing.assert_allclose(own.std(0), [0.02, 0.02, 0.01], rtol=0.05)
    np.testing.assert_allclose(dflt.std(0), [0.005, 0.005, 0.003], rtol=0.05)
    np.testing.assert_allclose(np.diag(spec.R), [0.02**2, 0.02**2, 0.01**2])


@pytest.mark.parametrize(
    "table, key",
    [
        ("[sensors]\ndvl_sdt = 0.01\n", "[sensors].dvl_sdt"),
        ("[sensors]\ngyro_std = -1.0\n", "[sensors].gyro_std"),
        ('[sensors]\noutlier_scale = "big"\n', "[sensors].outlier_scale"),
        ("sensors = 3\n", "sensors"),
    ],
)
def test_a_bad_sensors_key_is_refused_naming_it(table, key):
    toml = load_vehicle(BLUEROV).to_toml()
    text = toml + table if table.startswith("[") else table + toml
    with pytest.raises(ParamError) as exc:
        PlantParams.from_toml(text, source="rov.toml")
    msg = str(exc.value)
    assert key in msg and "\n" not in msg


# -- the filter -----------------------------------------------------------------------------------
def test_the_filters_initial_covariance_is_the_vehicles_and_its_process_noise_stays(dagon_plant, rov):
    """P0 (0.01 (m/s)^2 on Dagon) scales with the speed envelope; the default process noise stays Dagon's
    absolute numbers on every vehicle (scaled by the thrust it broke the BlueROV2's closed loop)."""
    from estimation.estimators import DEFAULT_FLOOR_G, DEFAULT_G, UKFSettings, make_estimator
    from estimation.runner import Record, run_filters

    R = np.diag([1e-4, 1e-4, 1e-4])
    ctx = UKFSettings().context(0.25, R, None, dagon_plant)
    np.testing.assert_array_equal(ctx.g, DEFAULT_G)
    np.testing.assert_array_equal(ctx.floor_g, DEFAULT_FLOOR_G)
    np.testing.assert_array_equal(ctx.P0, 0.01 * np.eye(3))
    spd = speed_envelope(rov) / speed_envelope(dagon_plant)
    blue = UKFSettings().context(rov.dt, R, None, rov)
    np.testing.assert_array_equal(blue.g, DEFAULT_G)
    np.testing.assert_array_equal(blue.floor_g, DEFAULT_FLOOR_G)
    np.testing.assert_allclose(np.diag(blue.P0), 0.01 * spd**2, rtol=1e-12)
    assert blue.P0[2, 2] == pytest.approx(0.01 * (4.406 / 1.315) ** 2, rel=2e-3)
    np.testing.assert_allclose(cast(Any, make_estimator("ukf-physics", blue)).P, blue.P0)
    # an axis not measured at the first step starts at 0.04 (m/s)^2 on Dagon, the envelope's share elsewhere
    z = np.array([[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    rec = Record(np.array([0.0, 0.1]), np.zeros((2, 3)), np.zeros((2, 4)), z, np.zeros(2, bool), 0.1)
    for c, want in ((ctx, 0.04), (blue, 0.04 * spd[0] ** 2)):
        P = run_filters(rec, {"f": make_estimator("random-walk", c)}, None)["f"]["P"][0]
        assert P[0, 0] == pytest.approx(want, rel=1e-12) and P[1, 1] == pytest.approx(4e-4)


def test_the_q_grid_reaches_up_by_the_vehicles_thrust(dagon_plant, rov):
    """The calibration's grid is Dagon's on Dagon; on the BlueROV2 it keeps Dagon's bottom and steps on up
    to Dagon's top times the largest thrust ratio (the yaw floor its calibration picks, ~0.5, is inside)."""
    from estimation.tuning import G_GRID, grid_for

    assert grid_for(accel_ratio(thrust_accel(dagon_plant))) == G_GRID
    g = np.array(grid_for(accel_ratio(thrust_accel(rov))))
    assert g[: len(G_GRID)].tolist() == list(G_GRID)
    np.testing.assert_allclose(np.diff(np.log(g)), np.log(G_GRID[1] / G_GRID[0]), rtol=1e-9)
    assert G_GRID[-1] * accel_ratio(thrust_accel(rov)).max() <= g[-1] < 1.6 * G_GRID[-1] * 106.0
    assert g.min() < 0.03 < 0.5 < g.max()


# -- the learner ----------------------------------------------------------------------------------
def test_the_learners_scales_and_thresholds_are_the_vehicles(dagon_plant, rov):
    """The residual's input scaler floors and a threshold strategy's t: Dagon's exactly on Dagon (and in
    ``auv replay``, which keeps the paper's), scaled by the envelope / thrust acceleration elsewhere; the
    residual's target floors stay Dagon's."""
    from dynamics.learned.online import LearnerSettings, build_learner
    from dynamics.learned.physics import RESIDUAL_SCALE, VELOCITY_SCALE, physical_scales
    from dynamics.learned.presets import default_params

    x_d, y_d = physical_scales(dagon_plant)
    np.testing.assert_array_equal(x_d[:3], VELOCITY_SCALE)
    np.testing.assert_array_equal(y_d, RESIDUAL_SCALE)
    x_r, y_r = physical_scales(rov)
    np.testing.assert_allclose(x_r[:3], VELOCITY_SCALE * speed_envelope(rov) / DAGON_SPEEDS, rtol=1e-12)
    np.testing.assert_array_equal(y_r, RESIDUAL_SCALE)  # not scaled: see residual_scale's docstring
    for strategy, t in (("threshold", 0.0156), ("threshold-greedy", 0.0228)):
        s = LearnerSettings(strategy=strategy, buffer=20, max_epochs=1)
        assert vars(build_learner(s, 0, "physics", plant=dagon_plant).strategy)["t"] == t
        assert vars(build_learner(s, 0, "physics").strategy)["t"] == t  # no vehicle: Dagon
        # not scaled: by full thrust (x87 on the BlueROV2) the threshold stored no point at all there
        assert vars(build_learner(s, 0, "physics", plant=rov).strategy)["t"] == t
        assert default_params("ensemble", strategy)["t"] == t  # replay's: the paper's
    assert default_params("dropout", "threshold")["t"] == 0.018


def test_track_sizes_the_references_only_when_told(tmp_path):
    """auv track's default plays the built-in references as written (m/s); --reference-speeds vehicle sizes
    them by the vehicle's range (the BlueROV2's survey surge 1.397x)."""
    import json

    from dynamics.io import read_csv_columns
    from experiments.cli import main

    peaks = {}
    for mode in ("as-written", "vehicle"):
        out = tmp_path / mode
        argv = ["track", "--vehicle", "bluerov2-heavy", "--controller", "pid", "--estimator", "raw"]
        argv += ["--duration", "40", "--warmup", "5", "--reference-speeds", mode, "--no-progress", "--out", str(out)]
        assert main(argv) == 0
        assert json.loads((out / "summary.json").read_text())["rmse_total"] > 0
        peaks[mode] = float(np.abs(read_csv_columns(out / "timeseries.csv")["ref_u"]).max())
    assert peaks["vehicle"] / peaks["as-written"] == pytest.approx(0.832 / 0.596, rel=5e-3)
