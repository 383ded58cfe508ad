"""examples/realistic_bag.py: a ROS bag like a real vehicle's (a DVL in its own yawed, offset frame with a
dropout, a biased z-up IMU, six normalised commands, /tf_static, a 2025 clock) from a simulation of
examples/vehicles/hexa.toml; its topics, types, frames and rates checked, and ``auv ingest`` with
examples/maps/hexa-realistic.toml giving back the simulated truth within the sensors' noise, from an MCAP,
a sqlite3 and a ROS 1 bag alike."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from dynamics.data import load_csv, load_dagon, thruster_kind, time_origin
from experiments.cli import main

from .bags import read_messages

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "examples" / "maps" / "hexa-realistic.toml"
DURATION, SEED = 120.0, 1
TH = tuple(f"th{j}" for j in range(1, 7))


def load_example():
    """examples/realistic_bag.py as a module (examples/ is not a package)."""
    name = "realistic_bag"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / "realistic_bag.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # before running it: its dataclasses look their module up
        spec.loader.exec_module(module)
    return sys.modules[name]


rb = load_example()


@pytest.fixture(scope="module")
def mcap(tmp_path_factory):
    return rb.write_realistic_bag(tmp_path_factory.mktemp("rb") / "hexa", duration=DURATION, seed=SEED)


read = read_messages  # topic -> (message type, receive times [ns], messages)


def stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_the_bag_is_like_a_vehicles(mcap):
    truth = mcap.truth
    bag = read(mcap.path)
    assert {t: typ for t, (typ, _, _) in bag.items()} == {
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/dvl/twist": "geometry_msgs/msg/TwistWithCovarianceStamped",
        "/imu/data": "sensor_msgs/msg/Imu",
        "/thrusters/command": "std_msgs/msg/Float64MultiArray",
    }
    assert {t: len(m) for t, (_, _, m) in bag.items()} == mcap.counts
    # /tf_static: once, at the start; base_link -> dvl_link and imu_link in REP 103
    (tf,) = bag["/tf_static"][2]
    dvl_tf, imu_tf = tf.transforms
    assert [(x.header.frame_id, x.child_frame_id) for x in tf.transforms] == [
        ("base_link", "dvl_link"),
        ("base_link", "imu_link"),
    ]
    tr, q = dvl_tf.transform.translation, dvl_tf.transform.rotation
    assert (tr.x, tr.y, tr.z) == (-0.25, -0.12, -0.18)
    assert 2 * math.degrees(math.atan2(q.z, q.w)) == pytest.approx(45.0) and q.x == q.y == 0
    assert imu_tf.transform.rotation.w == 1.0 and stamp(dvl_tf) == rb.START
    # header stamps on a 2025 clock, at the sensors' rates; the bag received each message after its stamp
    for topic, frame, hz in (("/dvl/twist", "dvl_link", 5.0), ("/imu/data", "imu_link", 50.0)):
        _, recv, msgs = bag[topic]
        st = np.array([stamp(m) for m in msgs])
        assert {m.header.frame_id for m in msgs} == {frame}
        assert st[0] > 1.7e9 and np.all(np.diff(st) > 0) and np.all(np.array(recv) * 1e-9 > st)
        assert np.median(np.diff(st)) == pytest.approx(1 / hz, rel=0.01), topic
    recv = np.array(bag["/thrusters/command"][1]) * 1e-9
    assert np.median(np.diff(recv)) == pytest.approx(0.1, rel=0.01)
    # the DVL's dropout: 20 s with no message, from 40% of the run
    st = np.array([stamp(m) for m in bag["/dvl/twist"][2]])
    gap = np.argmax(np.diff(st))
    assert st[gap] < mcap.dropout[0] and st[gap + 1] >= mcap.dropout[1]
    assert mcap.dropout[0] - rb.START == 0.4 * DURATION and np.diff(st)[gap] == pytest.approx(20.0, abs=0.3)
    # the DVL: the velocity at its point, in its axes (yawed 45 degrees to port), within its noise
    v = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y] for m in bag["/dvl/twist"][2]])
    nu = truth.at(st, "nu")
    u_p, v_p = nu[:, 0] + nu[:, 2] * -0.12, -nu[:, 1] - nu[:, 2] * -0.25  # the point's (x, y left) velocity
    c = math.cos(math.radians(45.0))
    want = np.stack([c * u_p + c * v_p, -c * u_p + c * v_p], 1)
    assert np.sqrt(np.mean((v - want) ** 2, 0)).max() < 1.2 * rb.DVL_STD
    cov = np.array(bag["/dvl/twist"][2][0].twist.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(cov)[:3], rb.DVL_STD**2)
    # the IMU: z up, the gyro biased by 4 mrad/s; gravity on +z
    imu = bag["/imu/data"][2]
    st = np.array([stamp(m) for m in imu])
    z = np.array([m.angular_velocity.z for m in imu])
    bias = np.mean(z + truth.at(st, "nu")[:, 2])  # z up: -r, plus the bias
    assert abs(bias - rb.GYRO_BIAS) < 4 * rb.GYRO_STD / math.sqrt(len(z)) and rb.GYRO_BIAS == 0.004
    assert np.mean([m.linear_acceleration.z for m in imu]) == pytest.approx(9.80665, abs=0.01)
    # the commands: six normalised ones, the plant's own at each 10 Hz tick
    cmd = np.array([m.data for m in bag["/thrusters/command"][2]])
    assert cmd.shape[1] == 6 and np.abs(cmd).max() <= 1.0
    np.testing.assert_array_equal(cmd, truth.cmd[:: round(0.1 / rb.FINE)][: len(cmd)])
    # ... with each thruster moving on its own (the dither): six independent directions
    sv = np.linalg.svd(cmd - cmd.mean(0), compute_uv=False)
    assert sv[-1] > 0.1 * sv[0], sv


def ingest(bag: Path, out: Path) -> Path:
    argv = ["ingest", str(bag), "--map", str(MAP), "--vehicle", str(rb.VEHICLE), "--out", str(out)]
    assert main(argv) == 0
    return out


def test_ingest_with_the_map_gives_the_truth_within_the_sensors_noise(mcap, tmp_path, capsys):
    log = ingest(mcap.path, tmp_path / "hexa.csv")
    capsys.readouterr()
    truth = mcap.truth
    data = load_dagon(log, n_thrusters=6)
    cols = load_csv(log, ("t", "segment"))
    t = time_origin(log) + cols["t"]  # the recording's clock
    assert t[0] > 1.7e9 and thruster_kind(log) == "commands"
    assert set(cols["segment"]) == {0.0, 1.0}  # split at the DVL's dropout, no row inside it
    assert not np.any((t > mcap.dropout[0] + 0.5) & (t < mcap.dropout[1] - 0.5))
    err = data.X[:, :3] - truth.at(t, "nu")
    rmse = np.sqrt(np.mean(err**2, 0))
    # u, v: the mount's yaw and lever undone, within the DVL's noise (the gyro's bias, through the lever
    # arm, moves them by at most 0.004 * 0.25 = 1 mm/s); r: the gyro's noise about its bias
    assert rmse[0] < rb.DVL_STD and rmse[1] < rb.DVL_STD, rmse
    assert np.mean(err[:, 2]) == pytest.approx(-rb.GYRO_BIAS, abs=0.0005)
    assert np.std(err[:, 2]) < rb.GYRO_STD
    # the commands held: each row the last tick's, the plant's own (a row within the 3 ms after a tick
    # may still hold the one before)
    tick = np.floor((t - rb.START) * 10 + 1e-9) / 10
    late = (t - rb.START) - tick < 0.003
    want = truth.cmd[np.round(tick / rb.FINE).astype(int)]
    np.testing.assert_array_equal(data.X[~late, 3:], want[~late])


@pytest.mark.parametrize("fmt, name", [("sqlite3", "hexa-db"), ("ros1", "hexa.bag")])
def test_every_format_ingests_alike(fmt, name, mcap, tmp_path, capsys):
    """The script's command line writes the same recording as sqlite3 and ROS 1; each ingests to the MCAP
    bag's log, number for number."""
    argv = [str(tmp_path / name), "--format", fmt, "--duration", str(DURATION), "--seed", str(SEED)]
    assert rb.main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"wrote {tmp_path / name} ({fmt}, ") and "DVL dropout 48-68 s" in out
    assert read(tmp_path / name)["/dvl/twist"][0] == "geometry_msgs/msg/TwistWithCovarianceStamped"
    got = ingest(tmp_path / name, tmp_path / "got.csv")
    ref = ingest(mcap.path, tmp_path / "ref.csv")
    assert got.read_text() == ref.read_text()


def test_a_bad_duration_is_one_line(tmp_path, capsys):
    assert rb.main([str(tmp_path / "x"), "--duration", "30"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "duration must be at least 60 s" in err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_a_real_vehicles_bag_through_the_five_commands(tmp_path):
    """docs/vehicle.md's walk-through on a shorter recording: the bag as a real vehicle records it (the
    DVL's mount only in /tf_static, commands that lag), a vehicle file written by hand, then ingest,
    calibrate, replay, estimate and track, each step checked for what it gives."""
    import json

    from dynamics.plant.calibration import accel_per_command
    from dynamics.plant.params import load_vehicle

    truth_file = ROOT / "examples" / "vehicles" / "hexa.toml"
    rough_file = ROOT / "examples" / "vehicles" / "hexa-rough.toml"
    bag, log, fit = tmp_path / "hexa-bag", tmp_path / "hexa.csv", tmp_path / "hexa-fit.toml"
    assert rb.main([str(bag), "--duration", "300", "--seed", "3"]) == 0
    assert main(["ingest", str(bag), "--map", str(MAP), "--vehicle", str(rough_file), "--out", str(log)]) == 0
    assert thruster_kind(log) == "commands" and time_origin(log) > 1.7e9
    argv = ["calibrate", "--vehicle", str(rough_file), "--start", "vehicle", "--data", str(log), "--out", str(fit)]
    assert main([*argv, "--report", str(tmp_path / "cal")]) == 0
    true, rough, fitted = (load_vehicle(p) for p in (truth_file, rough_file, fit))
    a = np.asarray(accel_per_command(true))
    err = [np.linalg.norm(np.asarray(accel_per_command(p)) - a, axis=0) for p in (rough, fitted)]
    err = [e / np.linalg.norm(a, axis=0) for e in err]
    # every thruster's acceleration per command within 10% of the truth (the hand-written file: 47-80% off)
    assert err[0].min() > 0.3 and err[1].max() < 0.10, err
    assert 0.1 < fitted.thrusters[0].tau < 0.4  # the lag is fitted (the truth 0.25 s, the rough file 0.1 s)
    assert [t.name for t in fitted.thrusters] == [t.name for t in true.thrusters]
    argv = ["replay", "--vehicle", str(fit), "--data", str(log), "--strategy", "reservoir", "--limit", "200"]
    assert main([*argv, "--workers", "0", "--no-progress", "--out", str(tmp_path / "replay")]) == 0
    argv = ["estimate", "--vehicle", str(fit), "--source", "log", "--data", str(log), "--duration", "200"]
    argv += ["--calibration", "100", "--estimator", "ukf-physics,random-walk", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "est")]) == 0
    est = json.loads((tmp_path / "est" / "summary.json").read_text())
    assert est["ukf-physics"]["rmse_u"] < 0.3 * est["random-walk"]["rmse_u"]
    argv = ["track", "--vehicle", str(fit), "--params", str(truth_file), "--reference", "log", "--data", str(log)]
    assert main([*argv, "--duration", "60", "--warmup", "20", "--no-progress", "--out", str(tmp_path / "track")]) == 0
    trk = json.loads((tmp_path / "track" / "summary.json").read_text())
    assert trk["rmse_u"] < 0.05 and trk["rmse_v"] < 0.05 and math.isfinite(trk["rmse_total"])
