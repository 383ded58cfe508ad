"""Write a ROS bag like a real vehicle's recording, from a simulation of a vehicle file.

    python examples/realistic_bag.py runs/hexa-bag                      # ROS 2, MCAP storage (a folder)
    python examples/realistic_bag.py runs/hexa.db --format sqlite3      # ROS 2, sqlite3 storage
    python examples/realistic_bag.py runs/hexa.bag --format ros1        # ROS 1
    auv ingest runs/hexa-bag --map examples/maps/hexa-realistic.toml \\
        --vehicle examples/vehicles/hexa.toml --out hexa.csv

What is in it (the vehicle: examples/vehicles/hexa.toml by default, run under pilot-like excitation: per
axis a held force, plus each thruster's own dither, allocated on the file's B, as ``auv simulate
--inputs pilot`` makes them), every frame REP 103 (x forward, y left, z up):

- ``/dvl/twist`` geometry_msgs/msg/TwistWithCovarianceStamped at 5 Hz, frame ``dvl_link``: the velocity of
  the sensor's own point, in the sensor's axes (the DVL sits aft, to starboard and below ``base_link``,
  yawed 45 degrees to port: :data:`DVL_XYZ`, :data:`DVL_YAW_DEG`), with white noise (:data:`DVL_STD`) and
  a 20 s dropout (no messages, :data:`DROPOUT_AT` of the way in); received 20-40 ms after its stamp.
- ``/imu/data`` sensor_msgs/msg/Imu at 50 Hz, frame ``imu_link`` (z up, not rotated from base_link): the
  yaw rate about z up with a constant gyro bias (:data:`GYRO_BIAS`) and noise, the specific force at the
  sensor's point (gravity on +z), the heading as a quaternion about z.
- ``/thrusters/command`` std_msgs/msg/Float64MultiArray at 10 Hz (the control loop's tick, no header):
  the six normalised commands (-1 .. 1) the plant was driven with, held between ticks.
- ``/tf_static`` tf2_msgs/msg/TFMessage, once at the start (transient-local in ROS 2, latched in ROS 1):
  base_link -> dvl_link and base_link -> imu_link.

Header stamps are the times the sensors sampled (jittered about their nominal rates) on a realistic
clock (:data:`START`, 2025), the bag's times when the messages arrived. The truth (velocities,
accelerations, speeds and commands on a 20 ms grid) comes back from :func:`write_realistic_bag` for
checking what an ingest recovers (tests/test_realistic_bag.py).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere: the project's packages
    sys.path.insert(0, str(ROOT))

from dynamics.plant import scenarios  # noqa: E402
from dynamics.plant.equations import Plant  # noqa: E402
from dynamics.plant.params import PlantParams, load_vehicle  # noqa: E402
from dynamics.plant.simulate import pilot, simulate  # noqa: E402

VEHICLE = ROOT / "examples" / "vehicles" / "hexa.toml"
FORMATS = ("mcap", "sqlite3", "ros1")
START = 1_750_000_000.0  # the recording's clock at the simulation's t = 0 [s since the epoch]: June 2025
FINE = 0.02  # s: the truth's step (the sensors sample it between steps by linear interpolation)
DVL_HZ, IMU_HZ, CMD_HZ = 5.0, 50.0, 10.0
# the DVL's mount, base_link -> dvl_link in REP 103 (x forward, y left, z up): 0.25 m aft, 0.12 m to
# starboard, 0.18 m below the origin, its x axis yawed 45 degrees to port (about z up). In the map's body
# terms (Fossen's: y starboard, yaw positive to starboard): lever = [-0.25, 0.12], yaw_deg = -45.
DVL_XYZ = (-0.25, -0.12, -0.18)
DVL_YAW_DEG = 45.0
IMU_XYZ = (0.10, 0.0, 0.05)  # base_link -> imu_link: 0.10 m forward, 0.05 m above; not rotated
DVL_STD = 0.005  # m/s, per axis
GYRO_STD, GYRO_BIAS = 0.002, 0.004  # rad/s: noise, and the bias on angular_velocity.z (z up)
ACCEL_STD, HEADING_STD = 0.02, 0.01  # m/s^2, rad
GRAVITY = 9.80665
DROPOUT_AT, DROPOUT_LENGTH = 0.4, 20.0  # the DVL's dropout: from 40% of the duration, 20 s long
HEADING0 = 0.6  # rad: the heading (about z up) at t = 0


@dataclass
class Truth:
    """The simulated run on the FINE grid: t [T] (on the recording's clock), nu [T, 3] (u, v, r in the
    vehicle file's frame, Fossen's), accel [T, 3], n [T, N] (thruster speeds), cmd [T, N] (the held
    commands), psi [T] (heading, Fossen's: positive to starboard)."""

    t: np.ndarray
    nu: np.ndarray
    accel: np.ndarray
    n: np.ndarray
    cmd: np.ndarray
    psi: np.ndarray

    def at(self, t, what: str) -> np.ndarray:
        a = getattr(self, what)
        if a.ndim == 1:
            return np.interp(t, self.t, a)
        return np.stack([np.interp(t, self.t, a[:, j]) for j in range(a.shape[1])], 1)


@dataclass(frozen=True)
class RealisticBag:
    """What :func:`write_realistic_bag` wrote: the bag's path, its format, the truth, the DVL's dropout
    (start, end) on the recording's clock, and each topic's message count."""

    path: Path
    format: str
    truth: Truth
    dropout: tuple[float, float]
    counts: dict[str, int]


def simulate_truth(params: PlantParams, duration: float, seed: int, start: float = START) -> Truth:
    """The vehicle under pilot-like commands, made on the control loop's 10 Hz ticks and held between
    them, simulated on the FINE grid (its lag and rate limit included)."""
    ticks = np.arange(int(round(duration * CMD_HZ)) + 1) / CMD_HZ
    cmd10 = pilot(ticks, Plant(params), np.random.default_rng([seed, 1])).cmd
    plant = Plant(params.with_(dt=FINE, substeps=1))
    T = int(round(duration / FINE)) + 1
    t = FINE * np.arange(T)
    held = cmd10[np.minimum(np.floor(t * CMD_HZ + 1e-9).astype(int), len(cmd10) - 1)]
    log = simulate(plant, scenarios.load("nominal"), held, duration, seed=seed)
    return Truth(start + log.t, log.nu, log.accel, log.n, log.cmd, log.pose[:, 2])


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _flu(x_fossen: np.ndarray) -> np.ndarray:
    """Vectors [K, 3] in Fossen's body axes (y starboard, z down) in REP 103's (y left, z up)."""
    return x_fossen * np.array([1.0, -1.0, -1.0])


def dvl_measurement(truth: Truth, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[K, 3] the velocity of the DVL's point in dvl_link's axes (REP 103), with noise: v + w x p, rotated
    by the mount's yaw."""
    nu = truth.at(t, "nu")
    v = _flu(np.stack([nu[:, 0], nu[:, 1], np.zeros(len(t))], 1))
    w = _flu(np.stack([np.zeros(len(t)), np.zeros(len(t)), nu[:, 2]], 1))
    at_point = v + np.cross(w, np.asarray(DVL_XYZ))
    in_sensor = at_point @ _yaw_matrix(math.radians(DVL_YAW_DEG))  # R^T x, row-wise
    return in_sensor + DVL_STD * rng.standard_normal(in_sensor.shape)


def imu_measurement(truth: Truth, t: np.ndarray, rng: np.random.Generator):
    """(angular velocity [K, 3], specific force [K, 3], heading [K]) in imu_link (REP 103, z up)."""
    nu, acc, psi = truth.at(t, "nu"), truth.at(t, "accel"), truth.at(t, "psi")
    u, v, r = nu.T
    ud, vd, rd = acc.T
    x, y = IMU_XYZ[0], -IMU_XYZ[1]  # the point in Fossen's axes
    ax = ud - r * v - rd * y - r * r * x  # a rigid body's acceleration at (x, y), body axes
    ay = vd + r * u + rd * x - r * r * y
    K = len(t)
    gyro = _flu(np.stack([np.zeros(K), np.zeros(K), r], 1)) + GYRO_STD * rng.standard_normal((K, 3))
    gyro[:, 2] += GYRO_BIAS
    force = _flu(np.stack([ax, ay, np.zeros(K)], 1)) + np.array([0.0, 0.0, GRAVITY])
    force += ACCEL_STD * rng.standard_normal((K, 3))
    heading = HEADING0 - psi + HEADING_STD * rng.standard_normal(K)
    return gyro, force, heading


def _sample_times(t0: float, t1: float, hz: float, jitter: float, rng: np.random.Generator) -> np.ndarray:
    k = np.arange(int(math.floor((t1 - t0) * hz)))
    return t0 + k / hz + rng.uniform(-jitter, jitter, len(k))


# -- messages ----------------------------------------------------------------------------------------------
class _Messages:
    """Builds the messages for one typestore (ROS 2 Humble, or ROS 1 Noetic with tf2_msgs added)."""

    def __init__(self, ros1: bool):
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1 and "tf2_msgs/msg/TFMessage" not in self.store.types:
            from rosbags.typesys import get_types_from_msg

            self.store.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.T = self.store.types
        self.seq = 0

    def serialize(self, msg, msgtype: str):
        if self.ros1:
            return self.store.serialize_ros1(msg, msgtype)
        return self.store.serialize_cdr(msg, msgtype)

    def header(self, stamp: float, frame: str):
        T = self.T
        sec = int(math.floor(stamp))
        ns = int(round((stamp - sec) * 1e9))
        sec, ns = sec + ns // 10**9, ns % 10**9
        kw: dict = {"stamp": T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), "frame_id": frame}
        if self.ros1:  # ROS 1's header counts its messages
            self.seq += 1
            kw["seq"] = self.seq
        return T["std_msgs/msg/Header"](**kw)

    def vec(self, x):
        return self.T["geometry_msgs/msg/Vector3"](x=float(x[0]), y=float(x[1]), z=float(x[2]))

    def quat_z(self, yaw: float):
        return self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def dvl(self, stamp: float, v: np.ndarray):
        T = self.T
        cov = np.zeros(36)
        cov[[0, 7, 14]] = DVL_STD**2
        cov[[21, 28, 35]] = -1.0  # no angular velocity measured (sensor_msgs' convention for "no estimate")
        twist = T["geometry_msgs/msg/Twist"](linear=self.vec(v), angular=self.vec((0.0, 0.0, 0.0)))
        return T["geometry_msgs/msg/TwistWithCovarianceStamped"](
            header=self.header(stamp, "dvl_link"),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )

    def imu(self, stamp: float, gyro: np.ndarray, force: np.ndarray, heading: float):
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(stamp, "imu_link"),
            orientation=self.quat_z(heading),
            orientation_covariance=np.diag([HEADING_STD**2] * 3).ravel(),
            angular_velocity=self.vec(gyro),
            angular_velocity_covariance=np.diag([GYRO_STD**2] * 3).ravel(),
            linear_acceleration=self.vec(force),
            linear_acceleration_covariance=np.diag([ACCEL_STD**2] * 3).ravel(),
        )

    def commands(self, c: np.ndarray, names: str):
        T = self.T
        dim = T["std_msgs/msg/MultiArrayDimension"](label=names, size=len(c), stride=len(c))
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
        return T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.asarray(c, dtype=np.float64))

    def tf_static(self, stamp: float):
        T = self.T

        def transform(child: str, xyz, yaw_deg: float):
            tr = T["geometry_msgs/msg/Transform"](
                translation=self.vec(xyz), rotation=self.quat_z(math.radians(yaw_deg))
            )
            return T["geometry_msgs/msg/TransformStamped"](
                header=self.header(stamp, "base_link"), child_frame_id=child, transform=tr
            )

        return T["tf2_msgs/msg/TFMessage"](
            transforms=[transform("dvl_link", DVL_XYZ, DVL_YAW_DEG), transform("imu_link", IMU_XYZ, 0.0)]
        )


TOPICS = {
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/dvl/twist": "geometry_msgs/msg/TwistWithCovarianceStamped",
    "/imu/data": "sensor_msgs/msg/Imu",
    "/thrusters/command": "std_msgs/msg/Float64MultiArray",
}


def _open(path: Path, fmt: str, m: _Messages):
    """The writer and (topic -> connection)."""
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        w1 = Writer1(path)
        w1.open()
        conns = {
            tp: w1.add_connection(tp, mt, typestore=m.store, latching=1 if tp == "/tf_static" else None)
            for tp, mt in TOPICS.items()
        }
        return w1, conns
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    w2 = Writer(path, version=8, storage_plugin=plugin)
    if fmt == "mcap":
        w2.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    w2.open()
    never = QosTime(sec=0, nsec=0)

    def qos(durability, reliability, depth):
        return Qos(
            QosHistory.KEEP_LAST, depth, reliability, durability, never, never, QosLiveliness.AUTOMATIC, never, False
        )

    offered = {
        "/tf_static": qos(QosDurability.TRANSIENT_LOCAL, QosReliability.RELIABLE, 1),  # tf2's static broadcaster
        "/dvl/twist": qos(QosDurability.VOLATILE, QosReliability.BEST_EFFORT, 5),  # rclcpp's SensorDataQoS
        "/imu/data": qos(QosDurability.VOLATILE, QosReliability.BEST_EFFORT, 5),
        "/thrusters/command": qos(QosDurability.VOLATILE, QosReliability.RELIABLE, 10),  # the default QoS
    }
    conns = {
        tp: w2.add_connection(tp, mt, typestore=m.store, offered_qos_profiles=[offered[tp]])
        for tp, mt in TOPICS.items()
    }
    return w2, conns


def write_realistic_bag(
    path: str | Path,
    vehicle: str | Path | PlantParams = VEHICLE,
    duration: float = 300.0,
    seed: int = 0,
    fmt: str = "mcap",
    start: float = START,
) -> RealisticBag:
    """Simulate ``vehicle`` (a vehicle file, a shipped vehicle's name, or parameters) for ``duration`` s
    and write its recording as the bag ``path`` (``fmt``: mcap or sqlite3, a ROS 2 bag folder; ros1, a
    .bag file), replacing one there. The clock starts at ``start`` [s since the epoch]."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if duration < 3 * DROPOUT_LENGTH:
        raise ValueError(f"duration must be at least {3 * DROPOUT_LENGTH:g} s (a {DROPOUT_LENGTH:g} s dropout inside)")
    params = vehicle if isinstance(vehicle, PlantParams) else load_vehicle(str(vehicle))
    truth = simulate_truth(params, duration, seed, start)
    rng = np.random.default_rng([seed, 7])
    t_end = truth.t[-1]
    dropout = (start + DROPOUT_AT * duration, start + DROPOUT_AT * duration + DROPOUT_LENGTH)
    m = _Messages(ros1=fmt == "ros1")
    names = ",".join(th.name or f"th{j + 1}" for j, th in enumerate(params.thrusters))
    queue: list[tuple[float, str, object]] = [(start, "/tf_static", m.tf_static(start))]
    # the DVL: 5 Hz, none in the dropout, arriving 20-40 ms after its stamp
    st = _sample_times(start + 0.3, t_end - 0.3, DVL_HZ, 0.01, rng)
    st = st[(st < dropout[0]) | (st >= dropout[1])]
    for s, v in zip(st, dvl_measurement(truth, st, rng)):
        queue.append((s + rng.uniform(0.02, 0.04), "/dvl/twist", m.dvl(float(s), v)))
    # the IMU: 50 Hz, 1-3 ms after its stamp
    st = _sample_times(start + 0.1, t_end - 0.1, IMU_HZ, 0.001, rng)
    gyro, force, heading = imu_measurement(truth, st, rng)
    for k, s in enumerate(st):
        queue.append((s + rng.uniform(0.001, 0.003), "/imu/data", m.imu(float(s), gyro[k], force[k], heading[k])))
    # the commands: each control tick's, received 0.5-3 ms after the tick (the plant took it at the tick)
    ticks = np.arange(int(round((t_end - start) * CMD_HZ)) + 1) / CMD_HZ
    idx = np.minimum(np.round(ticks / FINE).astype(int), len(truth.t) - 1)
    for k, tick in enumerate(ticks):
        queue.append(
            (start + tick + rng.uniform(0.0005, 0.003), "/thrusters/command", m.commands(truth.cmd[idx[k]], names))
        )
    queue.sort(key=lambda q: q[0])
    path = Path(path)
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    writer, conns = _open(path, fmt, m)
    counts = dict.fromkeys(TOPICS, 0)
    try:
        for recv, topic, msg in queue:
            writer.write(conns[topic], int(round(recv * 1e9)), m.serialize(msg, TOPICS[topic]))
            counts[topic] += 1
    finally:
        writer.close()
    return RealisticBag(path, fmt, truth, dropout, counts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="the bag: a folder (mcap, sqlite3) or a .bag file (ros1)")
    p.add_argument("--vehicle", default=str(VEHICLE), help="a vehicle file or a shipped vehicle's name")
    p.add_argument("--duration", type=float, default=300.0, help="seconds (at least 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=FORMATS, default="mcap")
    p.add_argument("--start", type=float, default=START, help="the clock at t = 0, seconds since the epoch")
    a = p.parse_args(argv)
    began = time.perf_counter()
    try:
        bag = write_realistic_bag(a.out, a.vehicle, a.duration, a.seed, a.format, a.start)
    except (ValueError, OSError) as exc:
        print(f"realistic_bag: error: {exc}", file=sys.stderr)
        return 2
    counts = ", ".join(f"{t} {n}" for t, n in bag.counts.items())
    print(
        f"wrote {bag.path} ({bag.format}, {time.perf_counter() - began:.1f} s): {counts}; "
        f"DVL dropout {bag.dropout[0] - a.start:g}-{bag.dropout[1] - a.start:g} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
