"""Ingesting a vehicle's own log: ROS 2 bags (MCAP or sqlite3), ROS 1 bags and CSVs with other column
names, turned into this project's log layout (``t, segment, u, v, r, th1..thN, udot, vdot, rdot``).

A *map* (a TOML file, see docs/ingest.md) names, for each of u, v, r and each thruster, the topic and
field (or the CSV column) it comes from, a unit conversion, and the mount frame of the velocity
sensor. Bags are read with ``rosbags.highlevel.AnyReader`` (no ROS install).

The steps, each stated once:

- **time**: a message's header stamp where its type has a header (``time="header"``, the default),
  else, or with ``time="receive"``, the time the bag recorded it; a CSV's ``time_column``, or row k at
  k * ``period``. A stream whose time goes backwards is refused; of repeated stamps the last is kept.
- **conversion**: value = scale * raw + offset; for a thruster, ``pwm = {neutral, range}`` instead
  gives c = (raw - neutral) / range and ``normalised = true`` takes c = raw, and c in [-1, 1] maps
  onto the vehicle file's [n_min, n_max] (c * n_max for c >= 0, -c * n_min below).
- **frame**: (u, v) measured in a sensor frame yawed from the body axes are rotated into the body
  frame, and the sensor's lever arm (x, y) is removed with the yaw rate: u = u_s + r y, v = v_s - r x
  (a point at (x, y) moves at (u - r y, v + r x)), all in the vehicle file's axes (Fossen's: x
  forward, y starboard, yaw positive to starboard). The mount comes from the map (``yaw_deg`` and
  ``lever`` with their ``convention``: ``body``, those axes, or ``rep103``, a ROS transform's: y left,
  yaw counter-clockwise seen from above, z up) or from the bag's ``/tf_static`` (``frame``, or
  ``from_tf = true`` for the DVL message's ``header.frame_id``, looked up from ``base_frame``, a chain
  of static transforms composed). A mount tilted more than MAX_TILT_DEG is refused (a 3-DOF model
  takes a yaw only). On the rows, :func:`check_mount` warns where the velocities look rotated or the
  lever mirrored (a sign or convention error).
- **thrusters**: the log says what its thruster columns hold (``[thrusters] recorded``: commands or
  speeds; a PWM or normalised map means commands, a bag defaults to commands, a CSV to speeds), in
  the preamble written before its header with ``t0``, the clock at its t = 0 (its first row).
- **resampling** onto the vehicle's period dt: states (u, v, r) linearly interpolated, thruster
  commands held (zero-order hold: the last value at or before the row's time), over the span every
  stream covers.
- **gaps**: where a state stream is silent for more than ``gap`` times its median period, no row is
  made inside the silence; the rows split into segments (the ``segment`` column), never interpolated
  across. Commands are held through their own silences (a command topic may publish on change only).
- **accelerations**: the Savitzky-Golay derivative (scipy.signal.savgol_filter, ``deriv=1``) of each
  state, per segment; a segment shorter than the filter window is dropped.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import STATES, TARGETS, DataError, load_csv, thruster_columns
from .plant.params import PlantParams

BAG_SUFFIXES = (".mcap", ".db3", ".bag")
TIME_SOURCES = ("header", "receive")
DEFAULT_WINDOW = 11  # rows: 2.5 s at Dagon's 0.2524 s (docs/ingest.md: why, with the R² tables)
DEFAULT_ORDER = 2
DEFAULT_GAP = 3.0  # a silence longer than 3 median periods is a gap
MOUNT_CONVENTIONS = ("body", "rep103")  # the vehicle file's axes (y starboard), a ROS transform's (y left)
RECORDED = ("commands", "speeds")  # what the thruster channels hold (the log's ``thrusters`` preamble)
TF_TOPIC = "/tf_static"
TF_TYPE = "tf2_msgs/msg/TFMessage"
MAX_TILT_DEG = 5.0  # a mount rolled or pitched more than this is refused (a 3-DOF model takes a yaw)


class IngestError(DataError):
    """A log or a map cannot be ingested; the message names the topic, column or key."""


# -- the map ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Conversion:
    """Raw field value -> the log's units (see the module docstring)."""

    scale: float = 1.0
    offset: float = 0.0
    pwm: tuple[float, float] | None = None  # (neutral, range)
    normalised: bool = False

    def apply(self, raw: np.ndarray, n_min: float = -1.0, n_max: float = 1.0) -> np.ndarray:
        raw = np.asarray(raw, dtype=float)
        if self.pwm is None and not self.normalised:
            return self.scale * raw + self.offset
        c = (raw - self.pwm[0]) / self.pwm[1] if self.pwm is not None else raw
        return np.where(c >= 0, c * n_max, -c * n_min)


@dataclass(frozen=True)
class Channel:
    """One column of the output: where it comes from (``source``: a topic, or a CSV column) and how."""

    key: str
    source: str
    field: str = ""  # a field path in the message ("" for a CSV column)
    type: str | None = None  # the message type the map expects (checked when given)
    conv: Conversion = dataclasses.field(default_factory=Conversion)


@dataclass(frozen=True)
class Mount:
    """The velocity sensor's frame, in the vehicle file's (body) axes: its x axis yawed by ``yaw`` [rad,
    positive to starboard] from the body's, at ``lever`` (x forward, y starboard) [m]. ``source`` says
    where it came from; ``frame`` (or ``from_tf``: the DVL message's frame_id) asks for it from the
    bag's /tf_static, looked up from ``base_frame`` (then ``yaw`` and ``lever`` are filled in there)."""

    yaw: float = 0.0
    lever: tuple[float, float] = (0.0, 0.0)
    source: str = "map"
    frame: str | None = None
    base_frame: str = "base_link"
    from_tf: bool = False
    z: float = 0.0  # height [m, up] of a /tf_static mount (reported, unused by the 3-DOF model)
    tilt: tuple[float, float] = (0.0, 0.0)  # roll, pitch [rad] of a /tf_static mount (reported)

    @property
    def from_bag(self) -> bool:
        return self.frame is not None or self.from_tf

    def describe(self) -> str:
        """One line: where the mount came from, its yaw and lever in both conventions."""
        y, (x, ly) = math.degrees(self.yaw), self.lever
        tilt = ""
        if self.source.startswith(TF_TOPIC):
            tilt = f", roll {_deg(math.degrees(self.tilt[0]))} deg, pitch {_deg(math.degrees(self.tilt[1]))} deg"
        return (
            f"mount ({self.source}): yaw {_deg(y)} deg body (to starboard) = {_deg(-y)} deg REP 103 "
            f"(counter-clockwise); lever body [{x:.3f}, {ly:.3f}] m = REP 103 [{x:.3f}, {_m(-ly)}] m{tilt}"
        )


def _deg(x: float) -> str:
    return f"{round(x, 1) + 0.0:+.1f}"  # no "-0.0"


def _m(x: float) -> str:
    return f"{round(x, 3) + 0.0:.3f}"


@dataclass(frozen=True)
class LogMap:
    channels: tuple[Channel, ...]  # u, v, r, th1..thN
    mount: Mount | None
    source: str
    recorded: str = "speeds"  # what the thruster channels hold: "commands" or "speeds"
    recorded_why: str = ""  # where that came from (the report)
    time_column: str | None = None  # CSV only
    time_scale: float = 1.0  # CSV only: seconds per unit of the time column
    period: float | None = None  # CSV only, without a time column

    @property
    def n_thrusters(self) -> int:
        return len(self.channels) - 3

    def channel(self, key: str) -> Channel:
        return next(c for c in self.channels if c.key == key)


_CHANNEL_KEYS = {"topic", "field", "column", "type", "scale", "offset", "pwm", "normalised"}
_TOP_KEYS = {"time_column", "time_scale", "period"}
_MOUNT_KEYS = ("yaw_deg", "lever", "convention", "frame", "base_frame", "from_tf")


def _number(v, where: str, positive: bool = False, nonzero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise IngestError(f"{where}: expected a number, got {v!r}")
    if positive and not v > 0:
        raise IngestError(f"{where}: must be > 0 (got {v!r})")
    if nonzero and v == 0:
        raise IngestError(f"{where}: must not be 0")
    return float(v)


def _string(v, where: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise IngestError(f"{where}: expected a non-empty string, got {v!r}")
    return v.strip()


def load_map(path: str | Path, n_thrusters: int, kind: str = "bag", vehicle: str = "the vehicle") -> LogMap:
    """Read and check a map for a vehicle with ``n_thrusters``; ``kind`` "bag" (channels name topic and
    field) or "csv" (channels name a column); ``vehicle`` names the vehicle in the errors. Every error
    names the file and the key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise IngestError(f"{p}: cannot read the map: {exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise IngestError(f"{p}: {exc}") from None
    keys = STATES + thruster_columns(n_thrusters)
    for k, v in doc.items():
        if k in keys or k in ("mount", "thrusters"):
            if not isinstance(v, dict):
                raise IngestError(f"{p}: [{k}]: expected a table")
            continue
        if re.fullmatch(r"th\d+", k):
            raise IngestError(f"{p}: [{k}]: {vehicle} has {n_thrusters} thrusters (th1..th{n_thrusters})")
        if k not in _TOP_KEYS:
            raise IngestError(
                f"{p}: {k}: unknown key (known: {', '.join(keys)}, mount, thrusters, {', '.join(sorted(_TOP_KEYS))})"
            )
    missing = [k for k in keys if k not in doc]
    if missing:
        if missing[0] in STATES:
            raise IngestError(f"{p}: [{missing[0]}]: missing (a state: the map names u, v and r)")
        raise IngestError(
            f"{p}: [{missing[0]}]: missing (a thruster: {vehicle} has {n_thrusters}, th1..th{n_thrusters})"
        )
    channels = []
    for k in keys:
        t = doc[k]
        at = f"{p}: [{k}]"
        for name in t:
            if name not in _CHANNEL_KEYS:
                raise IngestError(f"{at}.{name}: unknown key (known: {', '.join(sorted(_CHANNEL_KEYS))})")
        if kind == "csv":
            if "column" not in t:
                raise IngestError(f"{at}.column: missing (a CSV log's channels name their column)")
            for name in ("topic", "field", "type"):
                if name in t:
                    raise IngestError(f"{at}.{name}: a CSV log's channels name a column, not a topic")
            source, fld = _string(t["column"], f"{at}.column"), ""
        else:
            if "column" in t:
                raise IngestError(f"{at}.column: a bag's channels name a topic and a field, not a column")
            for name in ("topic", "field"):
                if name not in t:
                    raise IngestError(f"{at}.{name}: missing")
            source, fld = _string(t["topic"], f"{at}.topic"), _string(t["field"], f"{at}.field")
            parse_field(fld, f"{at}.field")
        typ = _msgtype(_string(t["type"], f"{at}.type")) if "type" in t else None
        pwm = None
        if "pwm" in t:
            w = t["pwm"]
            if not isinstance(w, dict) or set(w) != {"neutral", "range"}:
                raise IngestError(f"{at}.pwm: expected {{neutral = ..., range = ...}}, got {w!r}")
            pwm = (_number(w["neutral"], f"{at}.pwm.neutral"), _number(w["range"], f"{at}.pwm.range", nonzero=True))
        normalised = t.get("normalised", False)
        if not isinstance(normalised, bool):
            raise IngestError(f"{at}.normalised: expected true or false, got {normalised!r}")
        if (pwm is not None or normalised) and k in STATES:
            raise IngestError(f"{at}.{'pwm' if pwm else 'normalised'}: a command map, for thrusters only")
        if pwm is not None and normalised:
            raise IngestError(f"{at}: pwm and normalised: choose one")
        if (pwm is not None or normalised) and ("scale" in t or "offset" in t):
            raise IngestError(f"{at}: {'pwm' if pwm else 'normalised'} and scale/offset: choose one")
        conv = Conversion(
            scale=_number(t.get("scale", 1.0), f"{at}.scale", nonzero=True),
            offset=_number(t.get("offset", 0.0), f"{at}.offset"),
            pwm=pwm,
            normalised=normalised,
        )
        channels.append(Channel(k, source, fld, typ, conv))
    mount = _load_mount(doc["mount"], p, kind) if "mount" in doc else None
    recorded, why = _load_recorded(doc.get("thrusters", {}), channels, p, kind)
    if kind != "csv":
        for name in _TOP_KEYS:
            if name in doc:
                raise IngestError(f"{p}: {name}: for a CSV log only")
        return LogMap(tuple(channels), mount, str(p), recorded, why)
    time_column = _string(doc["time_column"], f"{p}: time_column") if "time_column" in doc else None
    period = _number(doc["period"], f"{p}: period", positive=True) if "period" in doc else None
    if time_column is None and period is None:
        raise IngestError(f"{p}: time_column or period: missing (a CSV log needs one to place its rows in time)")
    if time_column is not None and period is not None:
        raise IngestError(f"{p}: time_column and period: choose one")
    scale = _number(doc.get("time_scale", 1.0), f"{p}: time_scale", positive=True)
    return LogMap(
        tuple(channels), mount, str(p), recorded, why, time_column=time_column, time_scale=scale, period=period
    )


def _load_mount(m: dict, p: Path, kind: str) -> Mount:
    """The [mount] table: numbers with their convention, or the frames to look up in /tf_static."""
    at = f"{p}: [mount]"
    for name in m:
        if name not in _MOUNT_KEYS:
            raise IngestError(f"{at}.{name}: unknown key (known: {', '.join(sorted(_MOUNT_KEYS))})")
    from_tf = m.get("from_tf", False)
    if not isinstance(from_tf, bool):
        raise IngestError(f"{at}.from_tf: expected true or false, got {from_tf!r}")
    frame = _string(m["frame"], f"{at}.frame") if "frame" in m else None
    base = _string(m.get("base_frame", "base_link"), f"{at}.base_frame")
    if frame is not None or from_tf:
        what = "frame" if frame is not None else "from_tf"
        if frame is not None and from_tf:
            raise IngestError(f"{at}: frame and from_tf: choose one (from_tf takes the DVL message's frame_id)")
        if kind == "csv":
            raise IngestError(f"{at}.{what}: a CSV log has no /tf_static; give yaw_deg, lever and convention")
        for name in ("yaw_deg", "lever", "convention"):
            if name in m:
                raise IngestError(
                    f"{at}: {what} and {name}: choose one (the mount is read from {TF_TOPIC}, in REP 103)"
                )
        return Mount(source=TF_TOPIC, frame=frame, base_frame=base, from_tf=from_tf)
    if "base_frame" in m:
        raise IngestError(f"{at}.base_frame: for a mount read from {TF_TOPIC} (with frame or from_tf) only")
    lever = m.get("lever", [0.0, 0.0])
    if not isinstance(lever, list) or len(lever) not in (2, 3):
        raise IngestError(f"{at}.lever: expected [x, y] (or a transform's [x, y, z]) in metres, got {lever!r}")
    x, y = _number(lever[0], f"{at}.lever[0]"), _number(lever[1], f"{at}.lever[1]")
    z = _number(lever[2], f"{at}.lever[2]") if len(lever) == 3 else 0.0
    yaw = _number(m.get("yaw_deg", 0.0), f"{at}.yaw_deg")
    if "convention" not in m:
        if yaw != 0.0 or y != 0.0:
            raise IngestError(
                f'{at}.convention: missing: say which axes yaw_deg and lever are in: convention = "body" '
                f'(the vehicle file\'s: y starboard, yaw positive to starboard) or "rep103" (a ROS '
                f"transform's: y left, yaw counter-clockwise seen from above)"
            )
        convention = "body"  # a mount straight ahead on the centre line reads the same in both
    else:
        convention = m["convention"]
        if convention not in MOUNT_CONVENTIONS:
            raise IngestError(f"{at}.convention: expected one of {', '.join(MOUNT_CONVENTIONS)}, got {convention!r}")
    sign = -1.0 if convention == "rep103" else 1.0
    return Mount(yaw=sign * math.radians(yaw), lever=(x, sign * y), source=f"map, convention {convention}", z=-sign * z)


def _load_recorded(t: dict, channels: list[Channel], p: Path, kind: str) -> tuple[str, str]:
    """What the thruster channels hold ([thrusters] recorded), and why (for the report)."""
    at = f"{p}: [thrusters]"
    for name in t:
        if name != "recorded":
            raise IngestError(f"{at}.{name}: unknown key (known: recorded)")
    commands = [c.key for c in channels if c.key not in STATES and (c.conv.pwm is not None or c.conv.normalised)]
    if "recorded" in t:
        rec = t["recorded"]
        if rec not in RECORDED:
            raise IngestError(f"{at}.recorded: expected one of {', '.join(RECORDED)}, got {rec!r}")
        if rec == "speeds" and commands:
            raise IngestError(
                f'{at}.recorded: "speeds", but [{commands[0]}] maps a PWM or normalised command: those are commands'
            )
        return rec, "the map's [thrusters] recorded"
    if commands:
        return "commands", f"[{commands[0]}] maps a PWM or normalised command"
    if kind == "bag":
        return "commands", 'a bag\'s default; [thrusters] recorded = "speeds" to say otherwise'
    return "speeds", 'a CSV\'s default; [thrusters] recorded = "commands" to say otherwise'


def _msgtype(name: str) -> str:
    """'geometry_msgs/TwistStamped' -> 'geometry_msgs/msg/TwistStamped' (rosbags' spelling)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def parse_field(path: str, where: str = "field") -> tuple[str | int, ...]:
    """'twist.twist.linear.x' -> ('twist', 'twist', 'linear', 'x'); 'data[2]' -> ('data', 2)."""
    steps: list[str | int] = []
    for part in path.split("."):
        m = _STEP.fullmatch(part)
        if not m:
            raise IngestError(f"{where}: {path!r} is not a field path (e.g. twist.linear.x or data[2])")
        steps.append(m.group(1))
        steps += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return tuple(steps)


def _fields_of(obj) -> list[str]:
    """A message's field names (rosbags' messages are dataclasses)."""
    if dataclasses.is_dataclass(obj):
        return [f.name for f in dataclasses.fields(obj) if not f.name.startswith("__")]  # not __msgtype__
    return []


def extract(msg, steps: tuple[str | int, ...], where: str, msgtype: str) -> float:
    """The number at ``steps`` in ``msg``; one-line errors naming what is missing."""
    obj = msg
    done = ""
    for s in steps:
        if isinstance(s, int):
            try:
                n = len(obj)
            except TypeError:
                raise IngestError(f"{where}: {done} of {msgtype} is not an array") from None
            if s >= n:
                raise IngestError(f"{where}: {done}[{s}]: {done} of {msgtype} has {n} elements")
            obj = obj[s]
            done += f"[{s}]"
            continue
        if not hasattr(obj, s) or s not in _fields_of(obj):
            what = f"{done} of {msgtype}" if done else msgtype
            raise IngestError(f"{where}: {what} has no field {s!r} (its fields: {', '.join(_fields_of(obj))})")
        obj = getattr(obj, s)
        done = f"{done}.{s}" if done else s
    if isinstance(obj, np.ndarray):
        raise IngestError(f"{where}: {done} of {msgtype} is an array of {obj.size}; name one element ({done}[0])")
    if isinstance(obj, (bool, np.bool_)) or not isinstance(obj, (int, float, np.integer, np.floating)):
        raise IngestError(f"{where}: {done} of {msgtype} is a {type(obj).__name__.split('__')[-1]}, not a number")
    return float(obj)


# -- reading ----------------------------------------------------------------------------------------
@dataclass
class Stream:
    """One channel's samples: times t [s] (the log's own clock) and converted values x."""

    key: str
    t: np.ndarray
    x: np.ndarray
    source: str
    time_source: str


def log_kind(path: Path) -> str:
    """The kind of log: "bag" (a ROS 2 bag folder, .mcap, .db3, a ROS 1 .bag) or "csv"; refuses other paths."""
    if not path.exists():
        raise IngestError(f"{path}: no such file or folder")
    if path.is_dir() or path.suffix in BAG_SUFFIXES:
        return "bag"
    if path.suffix.lower() == ".csv":
        return "csv"
    raise IngestError(f"{path}: not a log this reads (a ROS 2 bag folder, .mcap, .db3, a ROS 1 .bag, or a .csv)")


def _ordered(key: str, source: str, t: np.ndarray, x: np.ndarray, time_source: str) -> Stream:
    """The stream with its time checked: refused where it goes backwards; of equal stamps the last kept."""
    if len(t) == 0:
        raise IngestError(f"[{key}] {source}: no messages")
    d = np.diff(t)
    if np.any(d < 0):
        i = int(np.argmax(d < 0)) + 1
        hint = " (try --time receive)" if time_source == "header" else ""
        raise IngestError(
            f"[{key}] {source}: time goes backwards at message {i + 1} ({t[i]:.6f} s after {t[i - 1]:.6f} s, "
            f"{time_source} time){hint}"
        )
    keep = np.append(d > 0, True)
    if keep.sum() < 2:
        hint = " (unset header stamps? try --time receive)" if time_source == "header" else ""
        raise IngestError(f"[{key}] {source}: fewer than two distinct times{hint}")
    return Stream(key, t[keep], x[keep], source, time_source)


def _bag_format(path: Path) -> str:
    """ "mcap", "sqlite3" or "ros1" (for the hints of a bag that cannot be read)."""
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap"))):
        return "mcap"
    return "sqlite3"


def _bag_error(path: Path, exc: Exception) -> IngestError:
    """One line for a bag rosbags cannot read: corrupt (a length field that is garbage) or cut short,
    with the tool that repairs it."""
    text = str(exc).splitlines()[0].rstrip(".") if str(exc) else type(exc).__name__
    fmt = _bag_format(path)
    if fmt == "ros1":
        hint = f"if it was cut short, `rosbag reindex {path}` rebuilds its index"
    elif fmt == "mcap" and "metadata" not in text:
        name = path.name if path.suffix == ".mcap" else "FILE.mcap"
        hint = f"if it was cut short, `mcap recover {name} -o recovered.mcap` keeps what is intact"
    else:
        hint = f"`ros2 bag reindex {path}` rebuilds a bag folder's missing or stale metadata.yaml"
    if isinstance(exc, (OverflowError, MemoryError)) or "ssize_t" in text or "index-sized" in text:
        return IngestError(f"{path}: cannot read the bag: it is corrupt (a record's length is garbage); {hint}")
    return IngestError(f"{path}: cannot read the bag: {text}; {hint}")


def _open_bag(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([path], default_typestore=get_typestore(Stores.LATEST))


def list_bag(path: str | Path) -> list[tuple[str, str, int, float]]:
    """(topic, type, message count, rate [Hz] from its receive times) of each topic of a bag."""
    path = Path(path)
    if log_kind(path) != "bag":
        raise IngestError(f"{path}: --list reads a bag (a ROS 2 bag folder, .mcap, .db3, a ROS 1 .bag)")
    seen: dict[str, list] = {}
    try:
        with _open_bag(path) as reader:
            for conn in reader.connections:
                seen.setdefault(conn.topic, [conn.msgtype, 0, None, None])
            for conn, ts, _ in reader.messages():
                e = seen[conn.topic]
                e[1] += 1
                e[2] = ts if e[2] is None else min(e[2], ts)
                e[3] = ts if e[3] is None else max(e[3], ts)
    except IngestError:
        raise
    except Exception as exc:  # rosbags' reader errors, a truncated or foreign file
        raise _bag_error(path, exc) from None
    out = []
    for topic, (typ, n, a, b) in sorted(seen.items()):
        rate = (n - 1) / ((b - a) * 1e-9) if n > 1 and b > a else 0.0
        out.append((topic, typ, n, rate))
    return out


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = (float(q.x), float(q.y), float(q.z), float(q.w))
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0:
        raise IngestError(f"{TF_TOPIC}: a transform's rotation is the zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def tf_chain(
    tree: dict[str, tuple[str, np.ndarray, np.ndarray]], base: str, frame: str
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The pose (R, p) of ``frame`` in ``base`` from static transforms ``tree`` (child -> (parent, R,
    p): a point x in the child's axes is at R x + p in the parent's), composed up the chain; and the
    chain's frames, base first."""
    R, p, chain = np.eye(3), np.zeros(3), [frame]
    f = frame
    while f != base:
        if f not in tree:
            known = ", ".join(sorted(set(tree) | {v[0] for v in tree.values()})) or "none"
            where = f"{frame!r}" if f == frame else f"{frame!r} (through {f!r})"
            raise IngestError(f"[mount]: {TF_TOPIC} has no transform from {base!r} to {where} (its frames: {known})")
        parent, Rp, pp = tree[f]
        R, p = Rp @ R, Rp @ p + pp
        f = parent
        if f in chain:
            raise IngestError(f"[mount]: {TF_TOPIC}: the transforms loop at {f!r}")
        chain.append(f)
    return R, p, chain[::-1]


def mount_from_tf(R: np.ndarray, p: np.ndarray, chain: list[str]) -> Mount:
    """The body-axes Mount of a sensor at pose (R, p) in a REP 103 base frame; refused where its z
    axis is tilted more than MAX_TILT_DEG from the vertical."""
    yaw = math.atan2(R[1, 0], R[0, 0])  # REP 103: counter-clockwise seen from above
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2]))))
    if tilt > MAX_TILT_DEG:
        raise IngestError(
            f"[mount]: {TF_TOPIC} {' -> '.join(chain)} is rolled {_deg(math.degrees(roll))} deg and pitched "
            f"{_deg(math.degrees(pitch))} deg ({tilt:.1f} deg off level, over {MAX_TILT_DEG:g}): the 3-DOF model "
            f"takes a sensor's yaw only; give the level mount's numbers in [mount] (yaw_deg, lever, convention)"
        )
    return Mount(
        yaw=-yaw,
        lever=(float(p[0]), -float(p[1])),
        source=f"{TF_TOPIC} {' -> '.join(chain)}",
        z=float(p[2]),
        tilt=(roll, pitch),
    )


def read_bag(path: Path, logmap: LogMap, time: str = "header") -> dict[str, Stream]:
    """Every channel's stream from a ROS 1 or ROS 2 bag; one pass over the mapped topics. A mount to
    read from /tf_static is read there (``bag_mount``)."""
    return _read_bag(path, logmap, time)[0]


def bag_mount(path: Path, logmap: LogMap, time: str = "header") -> tuple[dict[str, Stream], Mount | None]:
    """The streams and the mount, with a /tf_static mount resolved."""
    return _read_bag(path, logmap, time)


def _read_bag(path: Path, logmap: LogMap, time: str) -> tuple[dict[str, Stream], Mount | None]:
    by_topic: dict[str, list[Channel]] = {}
    for c in logmap.channels:
        by_topic.setdefault(c.source, []).append(c)
    stamps: dict[str, list[float]] = {t: [] for t in by_topic}
    values: dict[str, list[list[float]]] = {t: [] for t in by_topic}
    tsource: dict[str, str] = {}
    steps = {c.key: parse_field(c.field) for c in logmap.channels}
    mount = logmap.mount
    want_tf = mount is not None and mount.from_bag
    tree: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
    dvl_frame = ""
    u_topic = logmap.channel("u").source
    try:
        with _open_bag(path) as reader:
            conns: dict[str, list] = {}
            for conn in reader.connections:
                conns.setdefault(conn.topic, []).append(conn)
            for topic, chans in by_topic.items():
                if topic not in conns:
                    known = ", ".join(sorted(conns)) or "none"
                    raise IngestError(f"[{chans[0].key}].topic: {topic!r} is not in {path} (its topics: {known})")
                have = {c.msgtype for c in conns[topic]}
                for c in chans:
                    if c.type is not None and c.type not in have:
                        raise IngestError(
                            f"[{c.key}].type: topic {topic!r} is {', '.join(sorted(have))}, the map says {c.type}"
                        )
            if mount is not None and u_topic != logmap.channel("v").source:
                raise IngestError(
                    f"{logmap.source}: [mount]: u and v must come from one topic (one sensor's message), "
                    f"got {u_topic!r} and {logmap.channel('v').source!r}"
                )
            if want_tf:
                if TF_TOPIC not in conns:
                    what = "frame" if mount.frame is not None else "from_tf"  # type: ignore[union-attr]
                    raise IngestError(
                        f"{logmap.source}: [mount].{what}: {path} has no {TF_TOPIC} (give yaw_deg, lever and "
                        f"convention instead)"
                    )
                bad = {c.msgtype for c in conns[TF_TOPIC]} - {TF_TYPE}
                if bad:
                    raise IngestError(f"{TF_TOPIC}: expected {TF_TYPE}, the bag has {', '.join(sorted(bad))}")
            wanted = [c for t in by_topic for c in conns[t]] + (conns[TF_TOPIC] if want_tf else [])
            for conn, ts, raw in reader.messages(connections=wanted):
                msg = reader.deserialize(raw, conn.msgtype)
                topic = conn.topic
                if want_tf and topic == TF_TOPIC:
                    for tr in msg.transforms:
                        tt = tr.transform.translation
                        t_vec = np.array([float(tt.x), float(tt.y), float(tt.z)])
                        tree[tr.child_frame_id.lstrip("/")] = (
                            tr.header.frame_id.lstrip("/"),
                            _quat_matrix(tr.transform.rotation),
                            t_vec,
                        )
                    if topic not in by_topic:
                        continue
                if topic == u_topic and not dvl_frame and hasattr(msg, "header"):
                    dvl_frame = str(getattr(msg.header, "frame_id", "")).lstrip("/")
                if topic not in tsource:
                    has_header = hasattr(msg, "header") and hasattr(msg.header, "stamp")
                    tsource[topic] = "header" if time == "header" and has_header else "receive"
                if tsource[topic] == "header":
                    st = msg.header.stamp
                    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
                else:
                    ns = int(ts)
                stamps[topic].append(ns)
                row = [
                    extract(msg, steps[c.key], f"[{c.key}].field {c.field!r} of topic {topic!r}", conn.msgtype)
                    for c in by_topic[topic]
                ]
                values[topic].append(row)
    except IngestError:
        raise
    except Exception as exc:  # rosbags' reader and deserialiser errors, a truncated or foreign file
        raise _bag_error(path, exc) from None
    out = {}
    for topic, chans in by_topic.items():
        if not stamps[topic]:
            raise IngestError(f"[{chans[0].key}].topic: {topic!r} has no messages in {path}")
        t = np.asarray(stamps[topic], dtype=np.int64) * 1e-9
        x = np.asarray(values[topic], dtype=float)
        for j, c in enumerate(chans):
            out[c.key] = _ordered(c.key, f"topic {topic!r}", t, x[:, j], tsource[topic])
    if want_tf:
        assert mount is not None
        frame = mount.frame
        if frame is None:
            if not dvl_frame:
                raise IngestError(
                    f"{logmap.source}: [mount].from_tf: topic {u_topic!r}'s messages have no header.frame_id "
                    f'(name the sensor\'s frame: frame = "...")'
                )
            frame = dvl_frame
        R, p, chain = tf_chain(tree, mount.base_frame, frame)
        mount = mount_from_tf(R, p, chain)
    return out, mount


def read_csv_log(path: Path, logmap: LogMap) -> dict[str, Stream]:
    """Every channel's stream from a CSV with its own column names (all on the rows' times)."""
    names = [c.source for c in logmap.channels] + ([logmap.time_column] if logmap.time_column else [])
    cols = tuple(dict.fromkeys(names))
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            header = {h.strip() for h in next(csv.reader(f), [])}
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise IngestError(f"{path}: cannot read: {exc}") from None
    for c in logmap.channels:
        if c.source not in header:
            raise IngestError(f"[{c.key}].column: {c.source!r} is not a column of {path}")
    if logmap.time_column is not None and logmap.time_column not in header:
        raise IngestError(f"time_column: {logmap.time_column!r} is not a column of {path}")
    data = load_csv(path, cols)
    n = len(next(iter(data.values())))
    if logmap.time_column is not None:
        t = data[logmap.time_column] * logmap.time_scale
        tsrc = f"column {logmap.time_column!r}"
    else:
        t = float(logmap.period) * np.arange(n)  # type: ignore[arg-type]
        tsrc = f"period {logmap.period:g} s"
    return {c.key: _ordered(c.key, f"column {c.source!r}", t, data[c.source], tsrc) for c in logmap.channels}


# -- resampling, gaps, derivatives ------------------------------------------------------------------
@dataclass
class Ingested:
    """The ingested log: its columns, and what was done (for the command's report)."""

    columns: dict[str, np.ndarray]
    streams: dict[str, Stream]
    dt: float
    gaps: list[tuple[str, float, float]]  # (state key, silent from, to) [s]
    dropped: list[int]  # row counts of the segments shorter than the window
    window: int
    order: int
    t0: float | None = None  # the log's clock at its t = 0 (its first row) [s]; None: a CSV's period only
    recorded: str = "speeds"  # what the thruster columns hold
    recorded_why: str = ""
    mount: Mount | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)  # check_mount's

    @property
    def n_segments(self) -> int:
        seg = self.columns["segment"]
        return int(seg.max()) + 1 if len(seg) else 0

    @property
    def metadata(self) -> dict[str, str]:
        """The log's preamble: what its thruster columns hold, and its clock at t = 0."""
        meta = {"thrusters": self.recorded}
        if self.t0 is not None:
            meta["t0"] = repr(float(self.t0))
        return meta

    def write(self, path: str | Path) -> None:
        from .io import atomic_write_csv

        atomic_write_csv(path, self.columns, metadata=self.metadata)


def _axis_deg(x: float) -> float:
    """An angle [deg] as an axis's: in (-90, 90]."""
    return -((-x + 90.0) % 180.0 - 90.0)


def check_mount(u: np.ndarray, v: np.ndarray, r: np.ndarray, mount: Mount | None) -> list[str]:
    """Warnings (one line each) where the body velocities look like a mount's sign or convention error.

    A vehicle moves mostly along its x axis, so the principal axis of the (u, v) scatter lies near
    0 deg (within 20 deg on the simulated Dagon runs, 33 deg for a vehicle with a lateral thruster); a
    mount's yaw error rotates it by that error. Where the axis is at least 15 deg off and closer to
    where a mirrored yaw (-yaw typed for yaw) puts it than to 0, the mount's yaw is said to look
    mirrored, with the convention to try; with no mount and a clearly elongated scatter (eigenvalues
    2:1) more than 30 deg off, the velocities are said to look rotated. ``r`` is unused: a lever's
    sign alone cannot be checked from one DVL and a gyro (docs/ingest.md, "Checking the mount").
    """
    del r
    out: list[str] = []
    if len(u) < 20:
        return out
    yaw = math.degrees(mount.yaw) if mount is not None else 0.0
    conv = mount.source.split("convention ")[-1] if mount is not None and "convention" in mount.source else ""
    other = {"body": "rep103", "rep103": "body"}.get(conv, "")
    C = np.cov(np.stack([u, v]))
    ev = np.linalg.eigvalsh(C)
    ratio = float(ev[1] / ev[0]) if ev[0] > 0 else math.inf
    axis = math.degrees(0.5 * math.atan2(2 * C[0, 1], C[0, 0] - C[1, 1]))
    if not ratio > 1.3:
        return out  # no main direction of motion to check against
    mirrored = abs(yaw) >= 7.5 and abs(axis) >= 15.0 and abs(_axis_deg(axis - _axis_deg(2 * yaw))) < abs(axis)
    if mirrored:
        if other:
            fix = f'try convention = "{other}" (or, if only the yaw is wrong, yaw_deg = {-yaw:+.1f} alone)'
        elif mount is not None and mount.source.startswith(TF_TOPIC):
            fix = "check the transform's yaw (its frames, or a driver's own rotation of the DVL's output)"
        else:
            fix = f"try yaw_deg = {-yaw:+.1f} (body)"
        out.append(
            f"warning: the mount's yaw looks mirrored: the vehicle's motion lies {axis:+.0f} deg from its x axis, "
            f"as a yaw of {-yaw:+.1f} deg typed as {yaw:+.1f} deg (body, to starboard) would make: {fix}"
        )
    elif mount is None and ratio > 2.0 and abs(axis) > 30.0:
        out.append(
            f"warning: the velocities look rotated: with no [mount], the vehicle's motion lies {axis:+.0f} deg from "
            f'its x axis (a vehicle moves mostly along it): is the DVL yawed? ([mount] convention = "body", '
            f"yaw_deg = {-axis:+.0f} would put the motion on the axis)"
        )
    return out


def find_gaps(t: np.ndarray, factor: float) -> list[tuple[float, float]]:
    """(from, to) of each silence longer than ``factor`` times the stream's median period."""
    d = np.diff(t)
    limit = factor * float(np.median(d))
    return [(float(t[i]), float(t[i + 1])) for i in np.nonzero(d > limit)[0]]


def derivative(x: np.ndarray, dt: float, window: int, order: int) -> np.ndarray:
    """The Savitzky-Golay first derivative [per s] of samples x at period dt (scipy, edges by a fit
    to the first and last window)."""
    from scipy.signal import savgol_filter

    return savgol_filter(x, window, order, deriv=1, delta=dt, mode="interp")


def resample(
    streams: dict[str, Stream],
    logmap: LogMap,
    vehicle: PlantParams,
    dt: float | None = None,
    window: int = DEFAULT_WINDOW,
    order: int = DEFAULT_ORDER,
    gap: float = DEFAULT_GAP,
) -> Ingested:
    """The streams on one grid of period ``dt`` (default: the vehicle's), split at the state streams'
    gaps, with their Savitzky-Golay accelerations (see the module docstring)."""
    dt = float(vehicle.dt if dt is None else dt)
    if window % 2 == 0 or window <= order:
        raise IngestError(f"window: must be odd and larger than the order {order} (got {window})")
    n = logmap.n_thrusters
    start = max(float(s.t[0]) for s in streams.values())
    end = min(float(s.t[-1]) for s in streams.values())
    if end - start < dt:
        first = max(streams.values(), key=lambda s: s.t[0])
        last = min(streams.values(), key=lambda s: s.t[-1])
        raise IngestError(
            f"[{first.key}] {first.source} starts at {first.t[0]:.3f} s, after [{last.key}] {last.source} "
            f"ends at {last.t[-1]:.3f} s: the streams share no time span"
        )
    grid = start + dt * np.arange(int(math.floor((end - start) / dt + 1e-9)) + 1)
    keep = np.ones(len(grid), dtype=bool)
    gaps = []
    same = logmap.channel("u").source == logmap.channel("v").source
    for key in STATES:
        if key == "v" and same:
            continue  # u's silences (one message carries both)
        for g0, g1 in find_gaps(streams[key].t, gap):
            gaps.append((key, g0, g1))
            keep &= ~((grid > g0) & (grid < g1))
    out: dict[str, np.ndarray] = {c: np.interp(grid, streams[c].t, streams[c].x) for c in STATES}
    if logmap.mount is not None and logmap.mount.from_bag:
        raise IngestError(f"{logmap.source}: [mount]: read the bag's {TF_TOPIC} first (ingest.bag_mount)")
    if logmap.mount is not None:
        m = logmap.mount
        cs, sn = math.cos(m.yaw), math.sin(m.yaw)
        us, vs = out["u"], out["v"]
        u_b, v_b = cs * us - sn * vs, sn * us + cs * vs
        out["u"] = u_b + out["r"] * m.lever[1]
        out["v"] = v_b - out["r"] * m.lever[0]
    for key in thruster_columns(n):
        s = streams[key]
        idx = np.searchsorted(s.t, grid, side="right") - 1
        out[key] = s.x[np.clip(idx, 0, None)]
    # segments: runs of kept rows; those shorter than the window are dropped
    edges = np.diff(np.concatenate([[0], keep.astype(int), [0]]))
    runs = list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))
    longest = max((int(b - a) for a, b in runs), default=0)
    dropped = [int(b - a) for a, b in runs if b - a < window]
    runs = [(a, b) for a, b in runs if b - a >= window]
    if not runs:
        raise IngestError(
            f"no stretch of the log between gaps is as long as the window: {window} rows, longest {longest}"
        )
    t0 = float(grid[runs[0][0]])
    cols: dict[str, list[np.ndarray]] = {c: [] for c in ("t", "segment", *STATES, *thruster_columns(n), *TARGETS)}
    for i, (a, b) in enumerate(runs):
        cols["t"].append(grid[a:b] - t0)
        cols["segment"].append(np.full(b - a, i))
        for c in (*STATES, *thruster_columns(n)):
            cols[c].append(out[c][a:b])
        for c, d in zip(STATES, TARGETS):
            cols[d].append(derivative(out[c][a:b], dt, window, order))
    columns = {k: np.concatenate(v) for k, v in cols.items()}
    warnings = []
    if logmap.channel("u").source == logmap.channel("v").source or logmap.mount is not None:
        warnings = check_mount(columns["u"], columns["v"], columns["r"], logmap.mount)
    return Ingested(
        columns=columns,
        streams=streams,
        dt=dt,
        gaps=gaps,
        dropped=dropped,
        window=window,
        order=order,
        t0=None if logmap.period is not None else t0,
        recorded=logmap.recorded,
        recorded_why=logmap.recorded_why,
        mount=logmap.mount,
        warnings=warnings,
    )


def convert(streams: dict[str, Stream], logmap: LogMap, vehicle: PlantParams) -> dict[str, Stream]:
    """Each stream in the log's units (the map's conversions; thruster commands to the vehicle's units)."""
    out = {}
    for c in logmap.channels:
        s = streams[c.key]
        if c.key in STATES:
            x = c.conv.apply(s.x)
        else:
            th = vehicle.thrusters[int(c.key[2:]) - 1]
            x = c.conv.apply(s.x, th.n_min, th.n_max)
        out[c.key] = Stream(s.key, s.t, x, s.source, s.time_source)
    return out


def ingest(
    log: str | Path,
    map_path: str | Path,
    vehicle: PlantParams,
    dt: float | None = None,
    time: str = "header",
    window: int = DEFAULT_WINDOW,
    order: int = DEFAULT_ORDER,
    gap: float = DEFAULT_GAP,
) -> Ingested:
    """Read ``log`` (a bag or a CSV) through the map at ``map_path`` for ``vehicle``, resample it and
    derive its accelerations. Raises IngestError (one line, naming the topic, column or key)."""
    if time not in TIME_SOURCES:
        raise IngestError(f"time: expected one of {', '.join(TIME_SOURCES)}, got {time!r}")
    path = Path(log)
    kind = log_kind(path)
    logmap = load_map(map_path, vehicle.n_thrusters, kind, vehicle_label(vehicle))
    if kind == "bag":
        raw, mount = bag_mount(path, logmap, time)
        logmap = dataclasses.replace(logmap, mount=mount)
    else:
        raw = read_csv_log(path, logmap)
    return resample(convert(raw, logmap, vehicle), logmap, vehicle, dt, window, order, gap)


def vehicle_label(vehicle: PlantParams) -> str:
    """How the errors name the vehicle: "the default vehicle, Dagon," where no vehicle file was given."""
    from .plant.params import DAGON_PARAMS

    if vehicle.source and Path(vehicle.source) == Path(DAGON_PARAMS):
        return "the default vehicle, Dagon (--vehicle names another),"
    return f"the vehicle {Path(vehicle.source).name}" if vehicle.source else "the vehicle"
