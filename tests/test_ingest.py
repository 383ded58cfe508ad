"""``auv ingest``: simulated runs written as ROS 2 MCAP, ROS 2 sqlite3 and ROS 1 bags with rosbags'
writers (a DVL in a yawed, offset mount frame, an IMU, thruster commands; other rates, jittered
stamps), ingested and checked against the simulated truth; the real Dagon log read as a CSV; bad
bags and maps refused in one line; a four-thruster vehicle calibrated from its ingested bag."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dynamics import ingest
from dynamics.data import load_csv, load_dagon, read_metadata, thruster_kind, time_origin
from dynamics.metrics import r2_per_output
from dynamics.plant import calibration as cal
from dynamics.plant import scenarios
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, ThrusterParams, dagon
from dynamics.plant.simulate import make_inputs, simulate, sinusoid
from experiments.cli import main

ROOT = Path(__file__).resolve().parents[1]
BLUEROV_MAP = ROOT / "examples" / "maps" / "bluerov2-heavy.toml"
DAGON_MAP = ROOT / "examples" / "maps" / "dagon-csv.toml"
T0 = 1_700_000_000.0  # the bags' clock: seconds since the epoch, as a real recording's
DVL_STD, GYRO_STD = 0.005, 0.003  # m/s, rad/s (the simulator's sensors)
MOUNT_YAW, LEVER = math.radians(45.0), (0.15, -0.05)  # as in examples/maps/bluerov2-heavy.toml
FINE = 0.02  # s: the truth's step (sensors sample it between steps by linear interpolation)


# -- the truth ----------------------------------------------------------------------------------------
class Truth:
    """A simulated run on a fine grid: t [T], nu [T, 3], n [T, N] (actual speeds), accel [T, 3]."""

    def __init__(self, t, nu, n, accel, params):
        self.t, self.nu, self.n, self.accel, self.params = T0 + t, nu, n, accel, params

    def at(self, t, what):
        a = getattr(self, what)
        return np.stack([np.interp(t, self.t, a[:, j]) for j in range(a.shape[1])], 1)


def dagon_truth(duration: float = 150.0, seed: int = 3) -> Truth:
    """A Dagon run through dynamics/plant/simulate.py at a 20 ms step (the sensors are faster than
    the vehicle's 0.2524 s period)."""
    plant = Plant(dagon().with_(dt=FINE, substeps=1))
    t = FINE * np.arange(int(round(duration / FINE)) + 1)
    log = simulate(plant, scenarios.load("nominal"), make_inputs("sinusoid", t, plant, seed).cmd, duration, seed=seed)
    return Truth(log.t, log.nu, log.n, log.accel, dagon())


def four_thruster_vehicle() -> PlantParams:
    """Dagon's hull and thrusters plus a fourth thruster pushing sideways, aft: a vectored layout."""
    d = dagon()
    fourth = ThrusterParams(
        alpha=1.2, arm=-0.45, k_fwd_lin=0.02, k_fwd_quad=0.02, k_rev_lin=0.03, k_rev_quad=0.015, n_min=-12.0, n_max=12.0
    )
    ths = tuple(replace(t, tau=0.0) for t in (*d.thrusters, fourth))
    return d.with_(thrusters=ths)


def rollout_truth(params: PlantParams, duration: float, seed: int) -> Truth:
    """An N-thruster run from the Plant's own RK4 and accelerations (N-generic; no thruster lag, so
    the speeds are the commands)."""
    plant = Plant(params.with_(dt=FINE, substeps=1))
    t = FINE * np.arange(int(round(duration / FINE)) + 1)
    n = sinusoid(t, Plant(params), np.random.default_rng(seed)).cmd  # the simulator's own input
    nu = plant.rollout(np.zeros((1, 3)), n[:-1, None, :])[:, 0]
    return Truth(t, nu, n, plant.accel(nu, n), params)


# -- sensors and bags -----------------------------------------------------------------------------------
def records(truth: Truth, seed: int = 0, pwm: bool = False, dropout: tuple[float, float] | None = None, imu_hz=50.0):
    """(topic, kind, header stamp or None, receive time, values) of each message, in ROS's FLU frames:
    the DVL in its mount frame at 5 Hz, the IMU at imu_hz, the thrusters at 20 Hz (no header); the
    stamps jittered, the messages received 0-15 ms after them."""
    dvl_hz = 5.0
    rng = np.random.default_rng(seed)
    start, end = truth.t[0] + 0.5, truth.t[-1] - 0.5
    out = []
    k = np.arange(int((end - start) * dvl_hz))
    stamps = start + k / dvl_hz + rng.uniform(-0.02, 0.02, len(k))
    if dropout is not None:
        stamps = stamps[(stamps < T0 + dropout[0]) | (stamps > T0 + dropout[0] + dropout[1])]
    nu = truth.at(stamps, "nu")
    up, vp = nu[:, 0] - nu[:, 2] * LEVER[1], nu[:, 1] + nu[:, 2] * LEVER[0]  # the point the DVL sits at
    c, s = math.cos(MOUNT_YAW), math.sin(MOUNT_YAW)
    a, b = c * up + s * vp, -s * up + c * vp  # in the mount's axes
    a, b = a + DVL_STD * rng.standard_normal(len(a)), b + DVL_STD * rng.standard_normal(len(b))
    for st, x, y in zip(stamps, a, b):
        out.append(("/dvl/twist", "dvl", st, st + rng.uniform(0.005, 0.015), (x, -y)))  # FLU: y left
    k = np.arange(int((end - start) * imu_hz))
    stamps = start + k / imu_hz + rng.uniform(-0.002, 0.002, len(k))
    r = truth.at(stamps, "nu")[:, 2] + GYRO_STD * rng.standard_normal(len(k))
    for st, z in zip(stamps, r):
        out.append(("/imu/data", "imu", st, st + 0.002, (-z,)))  # FLU: z up
    k = np.arange(int((end - start) * 20))
    sent = start + k / 20
    n = truth.at(sent, "n")
    if pwm:
        lo, hi = truth.params.n_min, truth.params.n_max
        n = 1500 + 400 * np.where(n >= 0, n / hi, n / -lo)
    for st, row in zip(sent, n):
        out.append(("/thrusters/pwm", "thr", None, st + rng.uniform(0.0, 0.004), tuple(row)))
    return sorted(out, key=lambda m: m[3])


DVL_TYPES = {"dvl": "geometry_msgs/msg/TwistStamped", "dvl_cov": "geometry_msgs/msg/TwistWithCovarianceStamped"}
TYPES = {
    "imu": "sensor_msgs/msg/Imu",
    "thr": "std_msgs/msg/Float64MultiArray",
    "odom": "nav_msgs/msg/Odometry",
    "tf": "tf2_msgs/msg/TFMessage",
}


def build(ts, kind: str, stamp: float | None, values, seq: int):
    T = ts.types

    def header(frame="dvl_link"):
        ns = int(round(stamp * 1e9))
        kw = {"stamp": T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), "frame_id": frame}
        if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:  # ROS 1
            kw["seq"] = seq
        return T["std_msgs/msg/Header"](**kw)

    def vec(x=0.0, y=0.0, z=0.0):
        return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def twist():
        return T["geometry_msgs/msg/Twist"](linear=vec(*values), angular=vec())

    quat = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    cov = T["geometry_msgs/msg/TwistWithCovariance"]
    if kind == "dvl":
        return T[DVL_TYPES["dvl"]](header=header(), twist=twist())
    if kind == "dvl_cov":
        return T[DVL_TYPES["dvl_cov"]](header=header(), twist=cov(twist=twist(), covariance=np.zeros(36)))
    if kind == "odom":
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0), orientation=quat
            ),
            covariance=np.zeros(36),
        )
        return T[TYPES["odom"]](
            header=header(), child_frame_id="base", pose=pose, twist=cov(twist=twist(), covariance=np.zeros(36))
        )
    if kind == "imu":
        z = np.zeros(9)
        return T[TYPES["imu"]](
            header=header("base_link"),
            orientation=quat,
            orientation_covariance=z,
            angular_velocity=vec(0.0, 0.0, values[0]),
            angular_velocity_covariance=z,
            linear_acceleration=vec(),
            linear_acceleration_covariance=z,
        )
    if kind == "f64":
        return T["std_msgs/msg/Float64"](data=float(values[0]))
    if kind == "tf":  # values: (parent, child, translation, quaternion x y z w) of each static transform
        return T[TYPES["tf"]](
            transforms=[
                T["geometry_msgs/msg/TransformStamped"](
                    header=header(parent),
                    child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=vec(*xyz),
                        rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                    ),
                )
                for parent, child, xyz, q in values
            ]
        )
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return T[TYPES["thr"]](layout=layout, data=np.asarray(values, dtype=np.float64))


def write_bag(path: Path, fmt: str, recs, dvl_kind: str = "dvl") -> Path:
    """The records as a ROS 2 MCAP bag (a folder), a ROS 2 sqlite3 bag (a folder) or a ROS 1 .bag."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = fmt == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
    conns = {}
    with writer:
        for seq, (topic, kind, stamp, recv, values) in enumerate(recs):
            kind = dvl_kind if kind == "dvl" else kind
            msgtype = DVL_TYPES.get(kind) or TYPES.get(kind) or "std_msgs/msg/Float64"
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            msg = build(ts, kind, stamp, values, seq)
            data = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], int(round(recv * 1e9)), data)
    return path


def bag_map(tmp: Path, dvl_field: str = "twist.linear", n: int = 3, pwm: bool = False, **edits) -> Path:
    """The BlueROV2 example map, with the DVL's field prefix, N thrusters and the edits given
    (table -> its new text, or None to leave the table out)."""
    tables = {
        "u": f'topic = "/dvl/twist"\nfield = "{dvl_field}.x"',
        "v": f'topic = "/dvl/twist"\nfield = "{dvl_field}.y"\nscale = -1.0',
        "r": 'topic = "/imu/data"\nfield = "angular_velocity.z"\ntype = "sensor_msgs/Imu"\nscale = -1.0',
        "mount": f'convention = "body"\nyaw_deg = 45.0\nlever = [{LEVER[0]}, {LEVER[1]}]',
    }
    for j in range(n):
        conv = "pwm = { neutral = 1500, range = 400 }" if pwm else "scale = 1.0"
        tables[f"th{j + 1}"] = f'topic = "/thrusters/pwm"\nfield = "data[{j}]"\n{conv}'
    tables.update(edits)
    text = "\n\n".join(f"[{k}]\n{v}" for k, v in tables.items() if v is not None)
    p = tmp / f"map{abs(hash(text)) % 10**8}.toml"
    p.write_text(text + "\n")
    return p


def zoh(recs, topic: str, t: np.ndarray) -> np.ndarray:
    """The last value received on ``topic`` at or before each time t (what a hold must give)."""
    got = [(m[3], m[4]) for m in recs if m[0] == topic]
    recv = np.round(np.array([g[0] for g in got]) * 1e9) * 1e-9  # as the bag stores them: integer ns
    vals = np.array([g[1] for g in got])
    return vals[np.searchsorted(recv, t, side="right") - 1]


# -- the three formats against the truth ------------------------------------------------------------
@pytest.fixture(scope="module")
def dagon_run():
    truth = dagon_truth()
    return truth, records(truth, seed=1)


@pytest.mark.parametrize(
    "fmt, dvl_kind, field",
    [("mcap", "dvl", "twist.linear"), ("sqlite3", "dvl_cov", "twist.twist.linear"), ("ros1", "dvl", "twist.linear")],
)
def test_each_bag_format_ingests_to_the_simulated_truth(fmt, dvl_kind, field, dagon_run, tmp_path, capsys):
    truth, recs = dagon_run
    bag = write_bag(tmp_path / ("run.bag" if fmt == "ros1" else "run"), fmt, recs, dvl_kind)
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path, field)), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "time: header" in printed and "time: receive" in printed  # DVL and IMU stamped, thrusters not
    data = load_dagon(out, n_thrusters=3)  # the project's loader reads the ingested log
    cols = load_csv(out, ("t", "segment"))
    t = cols["t"] + time_origin(out)  # the recording's clock
    assert cols["t"][0] == 0.0 and abs(time_origin(out) - (T0 + 0.52)) < 0.03  # the first row: the DVL's
    assert thruster_kind(out) == "commands"  # a bag's default
    assert np.all(cols["segment"] == 0)
    np.testing.assert_allclose(np.diff(t), dagon().dt, rtol=1e-6)  # the vehicle's period
    err = data.X[:, :3] - truth.at(t, "nu")
    rmse = np.sqrt(np.mean(err**2, axis=0))
    # interpolating between two noisy samples never adds noise; what else is off is the frames' fault
    assert rmse[0] < DVL_STD and rmse[1] < DVL_STD and rmse[2] < GYRO_STD, rmse
    # the thrusters held: the last command received at or before each row, exactly
    np.testing.assert_array_equal(data.X[:, 3:], zoh(recs, "/thrusters/pwm", t))
    r2 = r2_per_output(data.Y, truth.at(t, "accel"))
    assert np.all(r2 > np.array([0.98, 0.98, 0.99])), r2  # 0.992, 0.989, 0.998 (window 5: 0.967, 0.922)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_an_ingested_bag_calibrates_and_replays(fmt, dagon_run, tmp_path):
    """A bag of each format ingested, then the commands that read a log: calibrate (briefly) and replay
    (30 points)."""
    truth, recs = dagon_run
    bag = write_bag(tmp_path / ("run.bag" if fmt == "ros1" else "run"), fmt, recs)
    log = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path)), "--out", str(log)]) == 0
    fit = tmp_path / "fit.toml"
    argv = ["calibrate", "--data", str(log), "--out", str(fit), "--max-nfev", "3", "--segment", "100"]
    assert main(argv) == 0 and PlantParams.load(fit).n_thrusters == 3
    out = tmp_path / "replay"
    argv = ["replay", "--data", str(log), "--strategy", "fifo", "--limit", "30", "--out", str(out), "--workers", "0"]
    assert main([*argv, "--no-progress"]) == 0
    s = json.loads((out / "ensemble" / "fifo" / "seed0" / "summary.json").read_text())
    assert np.isfinite(s["cumulative_mse"])


def test_odometry_and_float64_topics_ingest(tmp_path, dagon_run):
    """nav_msgs/Odometry for the velocities and std_msgs/Float64 per thruster (receive time)."""
    truth, recs = dagon_run
    short = [m for m in recs if m[3] < T0 + 40]
    mixed = []
    for topic, kind, st, recv, vals in short:
        if kind == "dvl":
            mixed.append(("/odom", "odom", st, recv, vals))
        elif kind == "thr":
            mixed += [(f"/thruster{j}", "f64", None, recv, (v,)) for j, v in enumerate(vals)]
        else:
            mixed.append((topic, kind, st, recv, vals))
    bag = write_bag(tmp_path / "odom", "mcap", mixed)
    edits = {f"th{j + 1}": f'topic = "/thruster{j}"\nfield = "data"' for j in range(3)}
    m = bag_map(tmp_path, "twist.twist.linear", **edits)
    m.write_text(m.read_text().replace("/dvl/twist", "/odom"))
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(m), "--out", str(out)]) == 0
    data = load_dagon(out)
    t = load_csv(out, ("t",))["t"] + time_origin(out)
    assert np.sqrt(np.mean((data.X[:, 0] - truth.at(t, "nu")[:, 0]) ** 2)) < DVL_STD
    np.testing.assert_array_equal(data.X[:, 3:], zoh(short, "/thrusters/pwm", t))


def test_receive_time_option_uses_the_bags_times(tmp_path, dagon_run):
    truth, recs = dagon_run
    bag = write_bag(tmp_path / "run", "mcap", [m for m in recs if m[3] < T0 + 40])
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path)), "--out", str(out), "--time", "receive"]) == 0
    log = ingest.ingest(bag, bag_map(tmp_path), dagon(), time="receive")
    assert {s.time_source for s in log.streams.values()} == {"receive"}
    # the DVL's messages arrive 5-15 ms after their stamps: the rows see them that much later
    t = log.columns["t"] + log.t0
    late = log.columns["u"] - truth.at(t - 0.01, "nu")[:, 0]
    assert np.sqrt(np.mean(late**2)) < DVL_STD


def test_a_dvl_dropout_splits_the_log_into_two_segments(tmp_path, capsys):
    truth = dagon_truth(duration=100.0)
    recs = records(truth, seed=2, dropout=(50.0, 8.0))
    bag = write_bag(tmp_path / "drop", "mcap", recs)
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path)), "--out", str(out)]) == 0
    assert "gap in u (topic '/dvl/twist'): silent" in capsys.readouterr().out
    cols = load_csv(out, ("t", "segment"))
    cols["t"] = cols["t"] + time_origin(out)
    t, seg = cols["t"] - T0, cols["segment"]
    assert set(seg) == {0, 1} and np.all(np.diff(seg) >= 0)
    dvl = np.array([m[2] for m in recs if m[0] == "/dvl/twist"]) - T0
    before, after = dvl[dvl < 50.0].max(), dvl[dvl > 58.0].min()
    assert t[seg == 0].max() <= before and t[seg == 1].min() >= after  # no row inside the silence
    assert np.all(np.abs(np.diff(t[seg == 0]) - dagon().dt) < 1e-6)
    # the derivative is taken per segment: no jump at the gap leaks into either side
    acc = load_dagon(out).Y
    r2 = r2_per_output(acc, truth.at(cols["t"], "accel"))
    assert np.all(r2 > 0.9), r2


def test_short_segments_are_dropped_and_reported_in_one_line(tmp_path, capsys):
    truth = dagon_truth(duration=60.0)
    recs = records(truth, seed=4, dropout=(20.0, 4.0))  # silent 20-24 s, then 1 s of DVL, then silent to 29 s
    recs = [m for m in recs if not (m[0] == "/dvl/twist" and T0 + 25.0 <= m[2] < T0 + 29.0)]
    bag = write_bag(tmp_path / "short", "mcap", recs)
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path)), "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dropped 1 segment shorter than the 11-row window"), err
    assert set(load_csv(out, ("segment",))["segment"]) == {0, 1}


# -- the DVL's mount: from /tf_static, its convention, the plausibility checks ---------------------------
def quat_yaw(deg: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(math.radians(deg) / 2), math.cos(math.radians(deg) / 2))


# REP 103 (y left, yaw counter-clockwise): the simulated mount (45 deg to starboard, 0.05 m to port) through
# an intermediate frame, as a URDF's static transforms give it
TF_CHAIN = [
    ("base_link", "sensor_plate", (0.05, 0.02, -0.10), quat_yaw(0.0)),
    ("sensor_plate", "dvl_link", (0.10, 0.03, 0.0), quat_yaw(-45.0)),
]


def with_tf(recs, transforms=TF_CHAIN):
    """The records with one /tf_static message first (latched, as tf2's static broadcaster does)."""
    first = recs[0][3] - 0.01
    return [("/tf_static", "tf", first, first, transforms), *recs]


def mount_map(tmp: Path, mount: str | None, **edits) -> Path:
    return bag_map(tmp, "twist.twist.linear", mount=mount, **edits)


@pytest.fixture(scope="module")
def tf_bag(tmp_path_factory, dagon_run):
    """The Dagon run's bag (MCAP), the DVL as TwistWithCovarianceStamped in dvl_link, with /tf_static."""
    _, recs = dagon_run
    return write_bag(tmp_path_factory.mktemp("tf") / "run", "mcap", with_tf(recs), "dvl_cov")


def body_rmse(log: ingest.Ingested, truth: Truth) -> np.ndarray:
    t = log.columns["t"] + log.t0
    nu = truth.at(t, "nu")
    return np.sqrt(np.mean((np.stack([log.columns["u"], log.columns["v"]], 1) - nu[:, :2]) ** 2, axis=0))


@pytest.mark.parametrize(
    "mount", ['frame = "dvl_link"', "from_tf = true", 'frame = "dvl_link"\nbase_frame = "base_link"']
)
def test_the_mount_is_read_from_tf_static(mount, tf_bag, dagon_run, tmp_path, capsys):
    truth, _ = dagon_run
    out = tmp_path / "log.csv"
    assert main(["ingest", str(tf_bag), "--map", str(mount_map(tmp_path, mount)), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.err == ""  # no plausibility warning
    assert (
        "mount (/tf_static base_link -> sensor_plate -> dvl_link): yaw +45.0 deg body (to starboard) = -45.0 deg "
        "REP 103 (counter-clockwise); lever body [0.150, -0.050] m = REP 103 [0.150, 0.050] m, roll +0.0 deg, "
        "pitch +0.0 deg"
    ) in cap.out
    log = ingest.ingest(tf_bag, mount_map(tmp_path, mount), dagon())
    assert np.all(body_rmse(log, truth) < DVL_STD), body_rmse(log, truth)


def test_the_rep103_numbers_typed_as_body_are_warned_and_rep103_is_not(tf_bag, dagon_run, tmp_path, capsys):
    """The transform's numbers (yaw -45, lever y +0.05) typed as the vehicle's axes: 0.3 m/s off, and a
    warning naming the fix; the same numbers with convention = "rep103": right, and no warning."""
    truth, _ = dagon_run
    numbers = "yaw_deg = -45.0\nlever = [0.15, 0.05]"
    wrong = mount_map(tmp_path, f'convention = "body"\n{numbers}')
    out = tmp_path / "log.csv"
    assert main(["ingest", str(tf_bag), "--map", str(wrong), "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: the mount's yaw looks mirrored"), err
    assert 'try convention = "rep103"' in err[0]
    assert np.all(body_rmse(ingest.ingest(tf_bag, wrong, dagon()), truth) > 0.05)
    right = mount_map(tmp_path, f'convention = "rep103"\n{numbers}')
    assert main(["ingest", str(tf_bag), "--map", str(right), "--out", str(out)]) == 0
    assert capsys.readouterr().err == ""
    log = ingest.ingest(tf_bag, right, dagon())
    assert log.warnings == [] and np.all(body_rmse(log, truth) < DVL_STD)
    # and the body convention's own numbers are the same mount
    same = ingest.ingest(
        tf_bag, mount_map(tmp_path, 'convention = "body"\nyaw_deg = 45.0\nlever = [0.15, -0.05]'), dagon()
    )
    np.testing.assert_allclose(same.columns["u"], log.columns["u"], atol=1e-12)


def test_a_mirrored_yaw_alone_is_warned(tf_bag, tmp_path):
    log = ingest.ingest(
        tf_bag, mount_map(tmp_path, 'convention = "body"\nyaw_deg = -45.0\nlever = [0.15, -0.05]'), dagon()
    )
    assert len(log.warnings) == 1 and "yaw looks mirrored" in log.warnings[0], log.warnings


def test_a_yawed_dvl_with_no_mount_is_warned(tf_bag, tmp_path):
    log = ingest.ingest(tf_bag, mount_map(tmp_path, None), dagon())
    assert len(log.warnings) == 1 and "the velocities look rotated: with no [mount]" in log.warnings[0], log.warnings


def test_tf_chain_composes_rotated_transforms():
    a = math.radians(-20.0)
    Ra = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    t2 = Ra.T @ np.array([0.05, 0.05, 0.0])  # in the child's axes, so that the DVL sits at (0.15, 0.05)
    tree = {}
    for parent, child, xyz, q in [
        ("base_link", "mast", (0.10, 0.0, 0.0), quat_yaw(-20.0)),
        ("mast", "dvl_link", tuple(t2), quat_yaw(-25.0)),
    ]:
        Q = type("Q", (), dict(zip("xyzw", q)))
        tree[child] = (parent, ingest._quat_matrix(Q), np.array(xyz))
    R, p, chain = ingest.tf_chain(tree, "base_link", "dvl_link")
    m = ingest.mount_from_tf(R, p, chain)
    assert chain == ["base_link", "mast", "dvl_link"]
    assert math.degrees(m.yaw) == pytest.approx(45.0) and m.lever == pytest.approx((0.15, -0.05))


@pytest.mark.parametrize(
    "mount, recs_tf, message",
    [
        ("yaw_deg = 45.0\nlever = [0.15, -0.05]", None, "[mount].convention: missing: say which axes"),
        ('convention = "flu"\nyaw_deg = 45.0', None, "[mount].convention: expected one of body, rep103, got 'flu'"),
        ('frame = "dvl_link"\nyaw_deg = 45.0', None, "[mount]: frame and yaw_deg: choose one"),
        ('frame = "sonar_link"', None, "/tf_static has no transform from 'base_link' to 'sonar_link' (its frames:"),
        ('frame = "dvl_link"\nbase_frame = "odom"', None, "/tf_static has no transform from 'odom' to 'dvl_link'"),
        (
            'frame = "dvl_link"',
            [
                (
                    "base_link",
                    "dvl_link",
                    (0.15, 0.05, 0.0),
                    (math.sin(math.radians(10)), 0.0, 0.0, math.cos(math.radians(10))),
                )
            ],
            "dvl_link is rolled +20.0 deg and pitched +0.0 deg (20.0 deg off level, over 5)",
        ),
        ('frame = "dvl_link"', [], "has no /tf_static (give yaw_deg, lever and convention instead)"),
    ],
)
def test_bad_mounts_are_refused_in_one_line(mount, recs_tf, message, small_bag, tmp_path, capsys):
    _, recs = small_bag
    recs = with_tf(recs) if recs_tf is None else (with_tf(recs, recs_tf) if recs_tf else recs)
    bag = write_bag(tmp_path / "b", "mcap", recs)
    err = refused(["ingest", str(bag), "--map", str(bag_map(tmp_path, mount=mount))], tmp_path, capsys)
    assert message in err, err


def test_a_mount_with_no_yaw_nor_lateral_lever_needs_no_convention(small_bag, tmp_path):
    bag, _ = small_bag
    log = ingest.ingest(bag, bag_map(tmp_path, mount="lever = [0.15, 0.0]"), dagon())
    assert log.mount is not None and log.mount.lever == (0.15, 0.0)


# -- the preamble, --list, the other one-line errors -------------------------------------------------------
def test_the_log_says_what_its_thrusters_hold_and_its_time_origin(small_bag, tmp_path):
    bag, recs = small_bag
    out = tmp_path / "log.csv"
    assert main(["ingest", str(bag), "--map", str(bag_map(tmp_path, pwm=True)), "--out", str(out)]) == 0
    meta = read_metadata(out)
    assert meta["thrusters"] == "commands"  # a PWM map is commands
    first_dvl = min(m[2] for m in recs if m[0] == "/dvl/twist")
    assert abs(time_origin(out) - first_dvl) < 0.26 and load_csv(out, ("t",))["t"][0] == 0
    m = bag_map(tmp_path, thrusters='recorded = "speeds"')
    assert main(["ingest", str(bag), "--map", str(m), "--out", str(out)]) == 0
    assert thruster_kind(out) == "speeds"
    assert ingest.ingest(bag, m, dagon()).metadata == {"thrusters": "speeds", "t0": repr(time_origin(out))}


@pytest.mark.parametrize(
    "edits, message",
    [
        ({"thrusters": 'recorded = "rpm"'}, "[thrusters].recorded: expected one of commands, speeds, got 'rpm'"),
        ({"thrusters": 'kind = "speeds"'}, "[thrusters].kind: unknown key (known: recorded)"),
        # a topic typo on u alone names the topic, not the mount
        ({"u": 'topic = "/dvl/twst"\nfield = "twist.linear.x"'}, "[u].topic: '/dvl/twst' is not in"),
    ],
)
def test_more_bad_maps_are_refused_in_one_line(edits, message, small_bag, tmp_path, capsys):
    bag, _ = small_bag
    err = refused(["ingest", str(bag), "--map", str(bag_map(tmp_path, **edits))], tmp_path, capsys)
    assert message in err, err


def test_speeds_with_a_pwm_map_is_refused(small_bag, tmp_path, capsys):
    bag, _ = small_bag
    m = bag_map(tmp_path, pwm=True, thrusters='recorded = "speeds"')
    err = refused(["ingest", str(bag), "--map", str(m)], tmp_path, capsys)
    assert '[thrusters].recorded: "speeds", but [th1] maps a PWM or normalised command' in err


def test_list_prints_the_topics_types_counts_and_rates(tf_bag, capsys):
    assert main(["ingest", "--list", str(tf_bag)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {ln.split()[0]: ln.split() for ln in lines[1:-1]}
    assert lines[0].split() == ["topic", "type", "messages", "rate"]
    assert rows["/dvl/twist"][1] == "geometry_msgs/msg/TwistWithCovarianceStamped"
    assert rows["/imu/data"][1] == "sensor_msgs/msg/Imu" and rows["/tf_static"][2] == "1"
    assert float(rows["/dvl/twist"][3]) == pytest.approx(5.0, rel=0.01)
    assert float(rows["/imu/data"][3]) == pytest.approx(50.0, rel=0.01)
    assert float(rows["/thrusters/pwm"][3]) == pytest.approx(20.0, rel=0.01)
    assert lines[-1].startswith(f"{tf_bag}: 4 topics")


def test_a_thruster_count_error_names_the_default_vehicle(tmp_path, capsys):
    log = tmp_path / "rows.csv"
    from dynamics.io import atomic_write_csv

    atomic_write_csv(
        log, {c: np.zeros(20) for c in ("t", "u", "v", "r", "th1", "th2", "th3", "th4", "udot", "vdot", "rdot")}
    )
    assert main(["calibrate", "--data", str(log), "--out", str(tmp_path / "fit.toml")]) == 2
    assert "the vehicle 3 (the default vehicle, Dagon, unless --vehicle named another)" in capsys.readouterr().err


def test_corrupt_and_truncated_bags_say_so_with_the_repair_tool(small_bag, tmp_path, capsys):
    bag, recs = small_bag
    data = next(bag.glob("*.mcap")).read_bytes()
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(data[:16] + b"\xff" + data[17:])  # the header record's length: 2^63 and more
    err = refused(["ingest", str(corrupt), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert f"{corrupt}: cannot read the bag: it is corrupt" in err and "mcap recover corrupt.mcap" in err, err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    err = refused(["ingest", str(cut), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert f"{cut}: cannot read the bag: " in err and "`mcap recover cut.mcap -o recovered.mcap`" in err, err
    folder = tmp_path / "nometa"
    folder.mkdir()
    (folder / "nometa.db3").write_bytes(b"")
    err = refused(["ingest", str(folder), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert f"`ros2 bag reindex {folder}`" in err, err
    ros1 = write_bag(tmp_path / "run.bag", "ros1", recs[:200])
    short = tmp_path / "short.bag"
    short.write_bytes(ros1.read_bytes()[: ros1.stat().st_size // 2])
    err = refused(["ingest", str(short), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert f"`rosbag reindex {short}`" in err, err


# -- the real Dagon log as a CSV: the differentiator against the recorded accelerations -------------------
def test_dagon_log_as_a_csv_reproduces_its_recorded_accelerations(dagon_csv, dagon, tmp_path):
    out = tmp_path / "dagon.csv"
    assert main(["ingest", str(dagon_csv), "--map", str(DAGON_MAP), "--out", str(out)]) == 0
    got = load_dagon(out)
    assert len(got) == len(dagon)  # the rows are the log's: same period, no gap
    np.testing.assert_array_equal(got.X, dagon.X)
    r2 = r2_per_output(got.Y, dagon.Y)
    assert np.all(r2 > np.array([0.87, 0.89, 0.945])), r2  # 0.882, 0.906, 0.957: docs/ingest.md's table


# -- errors: one line, exit 2, nothing written -----------------------------------------------------------
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory, dagon_run):
    truth, recs = dagon_run
    d = tmp_path_factory.mktemp("small")
    return write_bag(d / "small", "mcap", [m for m in recs if m[3] < T0 + 30]), [m for m in recs if m[3] < T0 + 30]


def refused(argv, tmp_path, capsys) -> str:
    out = tmp_path / "out.csv"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))
    return err


@pytest.mark.parametrize(
    "edits, message",
    [
        (
            {
                "u": 'topic = "/dvl/nope"\nfield = "twist.linear.x"',
                "v": 'topic = "/dvl/nope"\nfield = "twist.linear.y"',
            },
            "[u].topic: '/dvl/nope' is not in",
        ),
        (
            {"r": 'topic = "/dvl/twist"\nfield = "angular_velocity.z"'},
            "geometry_msgs/msg/TwistStamped has no field 'angular_velocity' (its fields: header, twist)",
        ),
        (
            {"r": 'topic = "/dvl/twist"\nfield = "twist.angular.z"\ntype = "sensor_msgs/Imu"'},
            "[r].type: topic '/dvl/twist' is geometry_msgs/msg/TwistStamped, the map says sensor_msgs/msg/Imu",
        ),
        (
            {"u": 'topic = "/dvl/twist"\nfield = "twist.linear.w"'},
            "twist.linear of geometry_msgs/msg/TwistStamped has no field 'w'",
        ),
        (
            {"th2": 'topic = "/thrusters/pwm"\nfield = "data[7]"'},
            "data[7]: data of std_msgs/msg/Float64MultiArray has 3 elements",
        ),
        ({"th2": 'topic = "/thrusters/pwm"\nfield = "data"'}, "is an array of 3; name one element (data[0])"),
        ({"th3": None}, "[th3]: missing (a thruster: the default vehicle, Dagon (--vehicle names another), has 3"),
        (
            {"th4": 'topic = "/thrusters/pwm"\nfield = "data[3]"'},
            "[th4]: the default vehicle, Dagon (--vehicle names another), has 3 thrusters (th1..th3)",
        ),
        ({"u": 'topic = "/dvl/twist"\nfield = "twist..x"'}, "[u].field: 'twist..x' is not a field path"),
        ({"th1": 'topic = "/thrusters/pwm"\nfield = "data[0]"\npwm = { neutral = 1500 }'}, "[th1].pwm: expected"),
        ({"u": 'topic = "/dvl/twist"\nfield = "twist.linear.x"\nscael = 2.0'}, "[u].scael: unknown key"),
    ],
)
def test_bad_maps_are_refused_in_one_line(edits, message, small_bag, tmp_path, capsys):
    bag, _ = small_bag
    err = refused(["ingest", str(bag), "--map", str(bag_map(tmp_path, **edits))], tmp_path, capsys)
    assert err.startswith("auv ingest: error: ") and message in err, err


def test_time_going_backwards_is_refused_naming_the_topic(small_bag, tmp_path, capsys):
    _, recs = small_bag
    recs = list(recs)
    dvl = [i for i, m in enumerate(recs) if m[0] == "/dvl/twist"]
    i = dvl[40]
    m = recs[i]
    recs[i] = (m[0], m[1], m[2] - 0.5, m[3], m[4])  # stamped half a second before its predecessor
    bag = write_bag(tmp_path / "back", "mcap", recs)
    err = refused(["ingest", str(bag), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert "[u] topic '/dvl/twist': time goes backwards at message 41" in err and "--time receive" in err


@pytest.mark.parametrize(
    "name, content", [("junk.mcap", b"not a bag at all" * 10), ("junk.bag", b"#ROSBAG V2.0\n" + b"\0" * 64)]
)
def test_unreadable_bags_are_refused(name, content, tmp_path, capsys):
    bad = tmp_path / name
    bad.write_bytes(content)
    err = refused(["ingest", str(bad), "--map", str(bag_map(tmp_path))], tmp_path, capsys)
    assert f"{bad}: cannot read the bag" in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["ingest", "nope.mcap", "--map", "m.toml"], "nope.mcap: no such file or folder"),
        (["ingest", "--map", "m.toml"], "LOG: missing"),
        (["ingest", "x.mcap"], "--map: missing"),
        (["ingest", "x.mcap", "--map", "m.toml", "--window", "8"], "--window: must be odd (got 8)"),
        (["ingest", "x.mcap", "--map", "m.toml", "--window", "3", "--order", "3"], "--window: must be larger"),
        (["ingest", "x.mcap", "--map", "m.toml", "--time", "wall"], "--time: unknown name 'wall'"),
        (["ingest", "x.mcap", "--map", "m.toml", "--gap", "1"], "--gap: must be a finite number > 1"),
    ],
)
def test_bad_options_are_refused(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = refused(argv, tmp_path, capsys)
    assert message in err, err


def test_config_file_sets_the_options(small_bag, tmp_path):
    bag, _ = small_bag
    cfg = tmp_path / "ingest.toml"
    out = tmp_path / "log.csv"
    cfg.write_text(f'log = "{bag}"\nmap = "{bag_map(tmp_path)}"\nout = "{out}"\nwindow = 11\ndt = 0.5\n')
    assert main(["ingest", "--config", str(cfg)]) == 0
    t = load_csv(out, ("t",))["t"]
    np.testing.assert_allclose(np.diff(t), 0.5, rtol=1e-6)


def test_a_csv_with_other_column_names_and_a_time_column(tmp_path):
    truth = dagon_truth(duration=30.0)
    t = truth.t[::10]
    rows = ["stamp_ms,surge,sway,yaw_rate_deg,m1,m2,m3"]
    nu, n = truth.at(t, "nu"), truth.at(t, "n")
    table = np.column_stack([(t - T0) * 1000, nu[:, 0], nu[:, 1], np.degrees(nu[:, 2]), n])
    rows += [",".join(repr(float(x)) for x in row) for row in table]
    log = tmp_path / "other.csv"
    log.write_text("\n".join(rows) + "\n")
    m = tmp_path / "map.toml"
    m.write_text(
        'time_column = "stamp_ms"\ntime_scale = 0.001\n[u]\ncolumn = "surge"\n[v]\ncolumn = "sway"\n'
        f'[r]\ncolumn = "yaw_rate_deg"\nscale = {math.pi / 180!r}\n'
        '[th1]\ncolumn = "m1"\n[th2]\ncolumn = "m2"\n[th3]\ncolumn = "m3"\n'
    )
    got = ingest.ingest(log, m, dagon())
    assert got.t0 is not None and got.recorded == "speeds"  # a CSV's default
    tt = got.columns["t"] + got.t0 + T0
    np.testing.assert_allclose(got.columns["r"], truth.at(tt, "nu")[:, 2], atol=1e-3)
    np.testing.assert_allclose(got.columns["u"], truth.at(tt, "nu")[:, 0], atol=1e-3)


def test_conversions_pwm_and_normalised_map_onto_the_thruster_limits():
    c = ingest.Conversion(pwm=(1500.0, 400.0))
    np.testing.assert_allclose(
        c.apply(np.array([1100.0, 1300.0, 1500.0, 1700.0, 1900.0]), -10.0, 12.0), [-10, -5, 0, 6, 12]
    )
    n = ingest.Conversion(normalised=True)
    np.testing.assert_allclose(n.apply(np.array([-1.0, 0.5]), -10.0, 12.0), [-10.0, 6.0])
    np.testing.assert_allclose(ingest.Conversion(scale=2.0, offset=-1.0).apply(np.array([3.0])), [5.0])


# -- calibrating a four-thruster vehicle -----------------------------------------------------------------
def rel(a, b):
    return np.abs(a - b) / np.maximum(np.abs(b), 0.05 * np.abs(b).max())


def test_calibration_recovers_a_four_thruster_plant_from_its_accelerations():
    """Noise-free rows from the Plant's own accelerations: the N-generic fit recovers every parameter."""
    truth = rollout_truth(four_thruster_vehicle(), duration=600.0, seed=5)
    X = np.concatenate([truth.nu, truth.n], 1)[::12]
    Y = truth.accel[::12]
    assert X.shape[1] == 7 and cal.n_theta(4) == 47
    f = cal.fit(X, Y, m11=truth.params.M[0, 0], dt=0.2524, max_nfev=300)
    est, p = f.params, truth.params
    assert est.n_thrusters == 4
    assert rel(est.M, p.M).max() < 0.05 and rel(est.d_lin, p.d_lin).max() < 0.05
    assert rel(est.d_quad, p.d_quad).max() < 0.05 and rel(est.lift, p.lift).max() < 0.05
    np.testing.assert_allclose([t.alpha for t in est.thrusters], [t.alpha for t in p.thrusters], atol=0.02)
    np.testing.assert_allclose([t.arm for t in est.thrusters], [t.arm for t in p.thrusters], rtol=0.05)
    k_est = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in est.thrusters])
    k_true = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in p.thrusters])
    assert rel(k_est, k_true).max() < 0.05


def test_theta_layout_round_trips_for_any_number_of_thrusters():
    for n in (1, 3, 4, 6):
        p = four_thruster_vehicle()
        ths = tuple(p.thrusters[j % 4] for j in range(n))
        if n == 1:
            ths = (replace(ths[0], alpha=0.3),)
        q = p.with_(thrusters=ths, lift=cal.canonical_lift(p.lift))
        theta = cal.theta_from_params(q)
        assert len(theta) == 23 + 6 * n
        back = cal.params_from_theta(theta, q, m11=q.M[0, 0], n_limits=np.stack([q.n_min, q.n_max], 1), dt=q.dt)
        np.testing.assert_allclose(back.M, q.M, rtol=1e-12)
        assert back.thrusters == q.thrusters


@pytest.mark.slow
def test_four_thruster_bag_ingests_and_calibrates(tmp_path):
    """A BlueROV2-like bag (PWM commands, the documented map) of the four-thruster vehicle: ingested,
    then ``auv calibrate --vehicle`` fits its parameters from the ingested log."""
    vehicle = four_thruster_vehicle()
    truth = rollout_truth(vehicle, duration=600.0, seed=6)
    recs = records(truth, seed=7, pwm=True, imu_hz=20.0)
    bag = write_bag(tmp_path / "rov", "mcap", recs)
    vfile = tmp_path / "rov.toml"
    vehicle.save(vfile)
    log = tmp_path / "rov.csv"
    assert main(["ingest", str(bag), "--map", str(BLUEROV_MAP), "--vehicle", str(vfile), "--out", str(log)]) == 0
    data = load_dagon(log, n_thrusters=4)
    t = load_csv(log, ("t",))["t"] + time_origin(log)
    # the PWM commands come back in the vehicle's units (held, so to within 50 ms of the speed's change)
    assert np.abs(data.X[:, 3:] - truth.at(t, "n")).max() < 0.5
    out = tmp_path / "fit.toml"
    argv = ["calibrate", "--vehicle", str(vfile), "--data", str(log), "--out", str(out), "--segment", "200"]
    assert main(argv) == 0
    est = PlantParams.load(out)
    rep = json.loads((tmp_path / "calibration.json").read_text())
    assert est.n_thrusters == 4 and est.dt == pytest.approx(vehicle.dt)
    assert [(t.tau, t.n_min, t.n_max) for t in est.thrusters] == [(t.tau, t.n_min, t.n_max) for t in vehicle.thrusters]
    assert all(rep["onestep_r2"][a] > 0.98 for a in "uvr"), rep["onestep_r2"]  # 0.989, 0.988, 0.997
    # noisy velocities, held commands and smoothed accelerations: 10%, not the noise-free fit's 5%, and
    # on the forces rather than d_lin against d_quad (over the log's speeds, the two trade off)
    scale = np.sqrt(np.outer(np.diag(vehicle.M), np.diag(vehicle.M)))  # an entry against sqrt(m_ii m_jj)
    assert (np.abs(est.M - vehicle.M) / scale).max() < 0.05, (est.M, vehicle.M)
    speed = np.quantile(np.abs(data.X[:, :3]), 0.95, axis=0)

    def damping(p):
        return p.d_lin * speed + p.d_quad * speed**2

    assert np.all(np.abs(damping(est) / damping(vehicle) - 1) < 0.10), (damping(est), damping(vehicle))
    n = np.stack([0.8 * vehicle.n_min, 0.8 * vehicle.n_max])  # [2, 4]: hard astern, hard ahead

    def g(p):
        k = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in p.thrusters])
        return np.where(n >= 0, k[:, 0] * n + k[:, 1] * n * np.abs(n), k[:, 2] * n + k[:, 3] * n * np.abs(n))

    assert np.all(np.abs(g(est) / g(vehicle) - 1) < 0.10), (g(est), g(vehicle))
    np.testing.assert_allclose([t.alpha for t in est.thrusters], [t.alpha for t in vehicle.thrusters], atol=0.02)
    np.testing.assert_allclose([t.arm for t in est.thrusters], [t.arm for t in vehicle.thrusters], rtol=0.10)


def test_calibrate_starts_from_the_vehicle_file_when_asked(tmp_path, capsys):
    """--start vehicle on noise-free rows of that same vehicle: the fit starts at the optimum and stays."""
    vehicle = four_thruster_vehicle()
    truth = rollout_truth(vehicle, duration=120.0, seed=8)
    t = truth.t[::12]
    cols = {"t": t, **{c: truth.at(t, "nu")[:, j] for j, c in enumerate("uvr")}}
    cols |= {f"th{j + 1}": truth.at(t, "n")[:, j] for j in range(4)}
    cols |= {f"{c}dot": truth.at(t, "accel")[:, j] for j, c in enumerate("uvr")}
    from dynamics.io import atomic_write_csv

    log, vfile, out = tmp_path / "rows.csv", tmp_path / "v.toml", tmp_path / "fit.toml"
    atomic_write_csv(log, cols)
    vehicle.save(vfile)
    argv = ["calibrate", "--vehicle", str(vfile), "--data", str(log), "--out", str(out), "--segment", "50"]
    assert main([*argv, "--start", "vehicle", "--max-nfev", "2"]) == 0
    est = PlantParams.load(out)
    np.testing.assert_allclose(est.M, vehicle.M, rtol=1e-6)
    np.testing.assert_allclose(
        [t.k_rev_lin for t in est.thrusters], [t.k_rev_lin for t in vehicle.thrusters], rtol=1e-5
    )
    assert main(["calibrate", "--data", str(log), "--out", str(out)]) == 2  # Dagon's file: 3 thrusters
    assert (
        "the header has 4 thruster columns (th1..th4), the vehicle 3 (the default vehicle, Dagon"
        in capsys.readouterr().err
    )
