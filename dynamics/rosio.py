"""A command's time series as a ROS 2 bag with MCAP storage, in standard message types, so that Foxglove,
PlotJuggler and ``ros2 bag play`` open it.

The bag is a folder (``metadata.yaml`` and one ``.mcap`` file with zstd-compressed chunks, rosbag2 format
version 8: read by ROS 2 Humble and later) written through ``rosbags``, without a ROS install. It is built
in a temporary folder beside its place and renamed into it, so a reader never sees half a bag.

A topic carries a group of columns of the command's time series (:class:`Topic`); each row gives one
message, stamped (header and bag time) with ``t0 + t``: the row's time ``t`` (seconds from the run's start)
after the clock ``t0`` at t = 0 (seconds since the UNIX epoch: the recording's time base for a run on a
log, :func:`dynamics.data.time_origin`; 0 for a simulation without one, so its bag starts at the epoch).
A row whose values in the group are all NaN gives no message (a DVL dropout is a
gap in ``/dvl/twist``, as a recorder would see it); a NaN among finite values stays NaN. Frames: every
velocity is in the body frame ``base_link`` in ROS's convention (REP 103: x forward, y left, z up), so
linear.y = -v and angular.z = -r of this project's frame (Fossen's: y starboard, z down). The topics of
each command: :func:`track_topics`,
:func:`estimate_topics`, :func:`simulate_topics` (the table in docs/tracking.md).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("csv", "mcap")  # a command's --format: mcap writes the bag beside the CSV
FRAME = "base_link"
TWIST = "geometry_msgs/msg/TwistStamped"
TWIST_COV = "geometry_msgs/msg/TwistWithCovarianceStamped"
IMU = "sensor_msgs/msg/Imu"
ARRAY = "std_msgs/msg/Float64MultiArray"
FLOAT = "std_msgs/msg/Float64"
STRING = "std_msgs/msg/String"


class BagError(ValueError):
    """The time series cannot be written as a bag (a missing column, a bad time column, a bad path)."""


@dataclass(frozen=True)
class Topic:
    """One topic: its name, message type and the columns it carries, in the order its builder reads them.

    ``kind`` picks the builder: ``twist`` (u, v, r), ``twist_cov`` (u, v, r, std_u, std_v, std_r),
    ``dvl`` (u, v), ``imu`` (r), ``array`` (any number), ``float`` (one), ``string`` (one)."""

    name: str
    kind: str
    columns: tuple[str, ...]

    @property
    def msgtype(self) -> str:
        return KINDS[self.kind][0]


# -- message builders: (typestore types, header, the row's values) -> message --------------------------------
def _vector(T, x=0.0, y=0.0, z=0.0):
    return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _flu(T, u, v, r=0.0):
    """A body velocity (u forward, v starboard, r yaw rate about z down: this project's frame, Fossen's) in
    ROS's base_link (REP 103: x forward, y left, z up): y = -v, z = -r."""
    return T["geometry_msgs/msg/Twist"](linear=_vector(T, u, -v), angular=_vector(T, z=-r))


def _twist(T, header, v, _names):
    tw = _flu(T, v[0], v[1], v[2])
    return T[TWIST](header=header, twist=tw)


def _twist_cov(T, header, v, _names):
    tw = _flu(T, v[0], v[1], v[2])
    cov = np.zeros(36)  # row-major 6x6 over (x, y, z, rot x, rot y, rot z)
    cov[[0, 7, 35]] = np.asarray(v[3:6], dtype=float) ** 2
    return T[TWIST_COV](header=header, twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=cov))


def _dvl(T, header, v, _names):
    tw = _flu(T, v[0], v[1])
    return T[TWIST](header=header, twist=tw)


def _imu(T, header, v, _names):
    unknown = np.zeros(9)
    unknown[0] = -1.0  # the message's convention: element 0 at -1, no estimate of this quantity
    return T[IMU](
        header=header,
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=unknown,
        angular_velocity=_vector(T, z=-v[0]),  # z up (REP 103): -r
        angular_velocity_covariance=np.zeros(9),  # all 0: covariance not known
        linear_acceleration=_vector(T),
        linear_acceleration_covariance=unknown.copy(),
    )


def _array(T, _header, v, names):
    dim = T["std_msgs/msg/MultiArrayDimension"](label=",".join(names), size=len(names), stride=len(names))
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
    return T[ARRAY](layout=layout, data=np.asarray(v, dtype=np.float64))


def _float(T, _header, v, _names):
    return T[FLOAT](data=float(v[0]))


def _string(T, _header, v, _names):
    return T[STRING](data=str(v[0]))


KINDS: dict[str, tuple[str, Callable[..., Any]]] = {
    "twist": (TWIST, _twist),
    "twist_cov": (TWIST_COV, _twist_cov),
    "dvl": (TWIST, _dvl),
    "imu": (IMU, _imu),
    "array": (ARRAY, _array),
    "float": (FLOAT, _float),
    "string": (STRING, _string),
}


# -- the topics of each command --------------------------------------------------------------------------------
def numbered(cols: Mapping[str, Any], prefix: str) -> tuple[str, ...]:
    """The columns ``prefix1..prefixN`` (the thrusters: as many as the columns hold), in order."""
    found = sorted((int(m.group(1)), c) for c in cols if (m := re.fullmatch(re.escape(prefix) + r"([1-9][0-9]*)", c)))
    names = tuple(c for _, c in found)
    if [i for i, _ in found] != list(range(1, len(found) + 1)):
        raise BagError(f"thruster columns {', '.join(names)}: expected {prefix}1..{prefix}{len(found)}")
    return names


def ros_name(name: str) -> str:
    """A name as a ROS 2 topic name allows it (letters, digits, underscores): ukf-learned-q -> ukf_learned_q."""
    return re.sub(r"[^A-Za-z0-9_]", "_", name)


def track_topics(cols: Mapping[str, Any]) -> list[Topic]:
    """``auv track``'s timeseries.csv (experiments/closed_loop.py COLUMNS)."""
    return [
        Topic("/reference/twist", "twist", ("ref_u", "ref_v", "ref_r")),
        Topic("/truth/twist", "twist", ("u", "v", "r")),
        Topic("/estimate/twist", "twist_cov", ("est_u", "est_v", "est_r", "std_u", "std_v", "std_r")),
        Topic("/model/prediction/twist", "twist", ("pred_u", "pred_v", "pred_r")),
        Topic("/model/uncertainty", "float", ("unc",)),
        Topic("/thrusters/command", "array", numbered(cols, "n")),
        Topic("/learner/uncertainty", "float", ("uncertainty_in",)),
        Topic("/learner/stored", "float", ("stored",)),
        Topic("/learner/retrained", "float", ("retrained",)),
        Topic("/controller/solve_ms", "float", ("solve_ms",)),
        Topic("/controller/status", "string", ("status",)),
        Topic("/estimator/estimate_ms", "float", ("estimate_ms",)),
        *prior_weight_topic(cols),
        *health_topic(cols),
    ]


PRIOR_WEIGHT_COLUMNS = ("prior_weight_u", "prior_weight_v", "prior_weight_r")


def prior_weight_topic(cols: Mapping[str, Any]) -> list[Topic]:
    """/learner/prior_weight (u, v, r) where the run's model weighs its prior (--prior auto, --model auto)."""
    have = all(c in cols for c in PRIOR_WEIGHT_COLUMNS) and any(
        np.isfinite(np.asarray(cols[c], dtype=float)).any() for c in PRIOR_WEIGHT_COLUMNS
    )
    return [Topic("/learner/prior_weight", "array", PRIOR_WEIGHT_COLUMNS)] if have else []


def health_topic(cols: Mapping[str, Any]) -> list[Topic]:
    """/learner/thruster_health (one per thruster, n1..nN) where the run estimated its thrusters' healths."""
    names = numbered(cols, "health_n")
    have = bool(names) and any(np.isfinite(np.asarray(cols[c], dtype=float)).any() for c in names)
    return [Topic("/learner/thruster_health", "array", names)] if have else []


def estimate_topics(cols: Mapping[str, Any]) -> list[Topic]:
    """``auv estimate``'s per-seed timeseries.csv: the truth, the measurements as a vehicle records them (the
    DVL's u, v, the gyro's r), the filters' input and, per estimator NAME (columns NAME:u, NAME:std_u, ...),
    /estimate/NAME/twist with its NEES and NIS."""
    out = [
        Topic("/truth/twist", "twist", ("true_u", "true_v", "true_r")),
        Topic("/dvl/twist", "dvl", ("z_u", "z_v")),
        Topic("/imu/data", "imu", ("z_r",)),
        Topic("/measurement/dvl_dropout", "float", ("dropout",)),
    ]
    if numbered(cols, "n"):
        out.append(Topic("/thrusters/input", "array", numbered(cols, "n")))
    out += prior_weight_topic(cols)
    names = [c[: -len(":u")] for c in cols if c.endswith(":u")]
    for n in names:
        topic = f"/estimate/{ros_name(n)}"
        twist = (*(f"{n}:{a}" for a in "uvr"), *(f"{n}:std_{a}" for a in "uvr"))
        out += [
            Topic(f"{topic}/twist", "twist_cov", twist),
            Topic(f"{topic}/nees", "float", (f"{n}:nees",)),
            Topic(f"{topic}/nis", "float", (f"{n}:nis",)),
        ]
    return out


def simulate_topics(cols: Mapping[str, Any], thrusters: str = "speeds") -> list[Topic]:
    """``auv simulate``'s log (t, u, v, r, th1..thN, ...): what a vehicle records, the DVL's velocities,
    the IMU's yaw rate and the thrusters' speeds (``thrusters="speeds"``: /thrusters/speed) or the commands
    they were given (``"commands"``: /thrusters/command), as the log's th columns hold them (the log's
    truth and accelerations stay in the CSV)."""
    if thrusters not in ("speeds", "commands"):
        raise BagError(f"thrusters: expected speeds or commands, got {thrusters!r}")
    return [
        Topic("/dvl/twist", "dvl", ("u", "v")),
        Topic("/imu/data", "imu", ("r",)),
        Topic("/thrusters/speed" if thrusters == "speeds" else "/thrusters/command", "array", numbered(cols, "th")),
    ]


# -- writing ---------------------------------------------------------------------------------------------------
def bag_path(csv_path: str | os.PathLike) -> Path:
    """Where the bag of a CSV goes: beside it, named by its stem (runs/x/timeseries.csv -> runs/x/timeseries;
    a name without a suffix gets _bag: log -> log_bag)."""
    p = Path(csv_path)
    return p.with_name(p.stem if p.suffix else f"{p.name}_bag")


def check_bag_path(path: str | os.PathLike) -> Path:
    """``path`` as a bag's place: refused (:class:`BagError`) where it is a file or a folder that is not a
    ROS 2 bag (a bag there is replaced). Commands call it before they run, to fail before the work."""
    p = Path(path)
    if p.is_file() or (p.is_dir() and any(p.iterdir()) and not (p / "metadata.yaml").is_file()):
        raise BagError(f"{p}: exists and is not a ROS 2 bag; not overwriting it")
    for q in p.parents:
        if q.exists() and not q.is_dir():
            raise BagError(f"{q}: is a file, not a folder")
    return p


def stamp_origin(t0: float) -> int:
    """The clock ``t0`` [s since the epoch] in integer nanoseconds, its whole seconds and its fraction apart
    (``t0 * 1e9`` as one float would round a 2025 stamp to 256 ns)."""
    t0 = float(t0)
    if not (np.isfinite(t0) and t0 >= 0):
        raise BagError(f"t0 must be finite and non-negative (seconds since the epoch), got {t0!r}")
    sec = int(np.floor(t0))
    return sec * 10**9 + int(round((t0 - sec) * 1e9))


def log_time_base(log: str | os.PathLike, row: int = 0) -> float:
    """The recording's clock [s since the epoch] at row ``row`` of a log: its preamble's ``t0``
    (:func:`dynamics.data.time_origin`; 0 without one) plus its own ``t`` there (a log without a t column:
    ``t0``). What a run on the log stamps its bag from, so the bag keeps the recording's time base."""
    from dynamics.data import DataError, load_csv, time_origin

    origin = time_origin(log)
    try:
        t = load_csv(log, ("t",))["t"]
    except DataError:
        return origin
    return origin + float(t[min(max(row, 0), len(t) - 1)])


def write_bag(
    path: str | os.PathLike, cols: Mapping[str, Sequence | np.ndarray], topics: Sequence[Topic], t0: float = 0.0
) -> Path:
    """Write ``cols`` (equal-length columns with a time column ``t`` in seconds) as the ROS 2 bag folder
    ``path`` (MCAP storage): one topic per :class:`Topic`, each row stamped at ``t0 + t`` (``t0``: the
    clock at t = 0, seconds since the epoch). A bag already at ``path`` is replaced; any other folder or a
    file there is refused (:class:`BagError`)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = check_bag_path(path)
    missing = [c for tp in topics for c in tp.columns if c not in cols]
    if "t" not in cols or missing:
        raise BagError(f"no column {(['t'] if 't' not in cols else missing)[0]!r} for the bag")
    empty = [tp.name for tp in topics if not tp.columns]
    if empty:
        raise BagError(f"topic {empty[0]}: no columns to carry")
    t = np.asarray(cols["t"], dtype=float)
    ragged = [c for tp in topics for c in tp.columns if len(cols[c]) != len(t)]
    if ragged:
        raise BagError(f"column {ragged[0]!r}: {len(cols[ragged[0]])} rows, 't' has {len(t)}")
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0) and (len(t) == 0 or t[0] >= 0)):
        raise BagError("column 't' must be finite, non-negative and increasing")
    ns = stamp_origin(t0) + np.round(t * 1e9).astype(np.int64)
    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        built = tmp / path.name
        writer = Writer(built, version=8, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)  # MCAP's own zstd chunks
        with writer:
            streams = []
            for tp in topics:
                conn = writer.add_connection(tp.name, tp.msgtype, typestore=store)
                if tp.kind == "string":
                    values = np.asarray(cols[tp.columns[0]], dtype=object)[:, None]
                    keep = np.array([v is not None and str(v) != "" for v in values[:, 0]], dtype=bool)
                else:
                    values = np.stack([np.asarray(cols[c], dtype=float) for c in tp.columns], 1)
                    keep = ~np.all(np.isnan(values), axis=1)
                streams.append((tp, conn, values, keep))
            for k in range(len(t)):  # in time order, as a recorder writes them
                stamp = T["builtin_interfaces/msg/Time"](sec=int(ns[k] // 10**9), nanosec=int(ns[k] % 10**9))
                header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=FRAME)
                for tp, conn, values, keep in streams:
                    if keep[k]:
                        msg = KINDS[tp.kind][1](T, header, values[k], tp.columns)
                        writer.write(conn, int(ns[k]), store.serialize_cdr(msg, tp.msgtype))
        old = tmp / "old"
        if path.exists():
            path.rename(old)  # the old bag out of the way, the new one in, then the old one removed
        built.rename(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
