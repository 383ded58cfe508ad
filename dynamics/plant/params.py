"""Parameters of a 3-DOF vehicle (the calibrated Dagon by default), their physical checks, and their
TOML file: the vehicle file (docs/plant.md, "The vehicle file").

Units: masses kg (inertia kg m^2), velocities (u, v [m/s], r [rad/s]), forces N (moment N m); the
thruster commands n are in the vehicle's own units (Dagon: the log's, about -12 .. 13; the BlueROV2
Heavy: normalised, -1 .. 1). Every check names the field it refuses, so a bad parameter file gives
one clear line in the file's terms (``bluerov2.toml: [[thruster]] 3: position: ...``).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from dynamics.settings import ConfigError

AXES = ("surge", "sway", "yaw")
MAX_THRUSTERS = 64  # the C plant's bound (MAXN)


class ParamError(ValueError):
    """A parameter is physically inadmissible or malformed; the message names the field."""


def _arr(x, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ParamError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParamError(f"{name}: non-finite value")
    return a


@dataclass(frozen=True)
class ThrusterParams:
    """One thruster: force along the unit direction (cos alpha, sin alpha) with moment arm ``arm``.

    Thrust g(n) = k_fwd_lin n + k_fwd_quad n|n| for n >= 0, k_rev_lin n + k_rev_quad n|n| for n < 0,
    every coefficient >= 0 so g is monotone increasing. ``dead_zone`` d >= 0 (0: none, the default) is
    a band of speeds that give no thrust: the curve is then taken at sign(n) max(|n| - d, 0), so that
    |n| <= d gives none and the thrust rises from zero beyond it (an ESC's dead band, in command units).
    The speed saturates at [n_min, n_max], follows its command with a first-order lag ``tau`` [s]
    (0: none), and changes at most ``rate_limit`` units per second (None: no limit). ``name`` labels
    it; ``position`` (x forward, y starboard [m], body frame, horizontal plane) is where it sits, when
    the file gave it: ``arm`` is then derived from it, arm = x sin(alpha) - y cos(alpha) (the yaw
    moment of a unit force along its direction).
    """

    alpha: float
    arm: float
    k_fwd_lin: float
    k_fwd_quad: float
    k_rev_lin: float
    k_rev_quad: float
    n_min: float
    n_max: float
    tau: float = 0.1
    rate_limit: float | None = None
    dead_zone: float = 0.0
    name: str = ""
    position: tuple[float, float] | None = None


def arm_from_position(alpha: float, position) -> float:
    """The yaw moment arm of a unit force along (cos alpha, sin alpha) applied at (x, y)."""
    x, y = float(position[0]), float(position[1])
    return x * math.sin(alpha) - y * math.cos(alpha)


# the keys of a [[thruster]] table; ``arm`` or ``position`` (one of them) gives the moment arm
THRUSTER_KEYS = tuple(f.name for f in fields(ThrusterParams))
THRUSTER_NUMBERS = ("alpha", "arm", "k_fwd_lin", "k_fwd_quad", "k_rev_lin", "k_rev_quad", "n_min", "n_max", "tau")
VEHICLE_KEYS = ("name", "source")  # the optional [vehicle] table: what it is and where its numbers come from


@dataclass(frozen=True)
class PlantParams:
    """M nu_dot + C(nu) nu + D(nu) nu = B g(n) + L(nu) nu + tau_env.

    - ``M`` [3, 3] symmetric positive definite (rigid body plus added mass); C(nu) follows from it.
    - ``d_lin``, ``d_quad`` [3] >= 0: D(nu) = diag(d_lin) + diag(d_quad * |nu|).
    - ``lift`` [3, 3]: the lift / cross-flow term L(nu) nu with L(nu) skew-symmetric, its three
      free entries (s1, s2, s3) = lift @ nu: lift is perpendicular to the flow and does no work.
    - ``thrusters``: N >= 1 :class:`ThrusterParams` (the columns of B and the maps g).
    - ``tau_bias`` [3]: a constant force seen in the basin (tether, circulation), part of tau_env.
    - ``dt`` control period [s], ``substeps`` RK4 steps inside it.
    - ``name``, ``reference``: the file's [vehicle] table (its name and the published source of its
      numbers); ``source`` the file it was read from.
    - ``sensors``: the file's optional [sensors] table, the vehicle's own sensor noise (keys of
      ``sensors.VEHICLE_SENSOR_KEYS``; those not given keep :class:`~dynamics.plant.sensors.SensorSpec`'s
      defaults, Dagon's).
    """

    M: np.ndarray
    d_lin: np.ndarray
    d_quad: np.ndarray
    lift: np.ndarray
    thrusters: tuple[ThrusterParams, ...]  # N >= 1
    tau_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dt: float = 0.252
    substeps: int = 4
    source: str = ""
    name: str = ""
    reference: str = ""
    sensors: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "M", _arr(self.M, (3, 3), "M"))
        for name in ("d_lin", "d_quad", "tau_bias"):
            object.__setattr__(self, name, _arr(getattr(self, name), (3,), name))
        object.__setattr__(self, "lift", _arr(self.lift, (3, 3), "lift"))
        object.__setattr__(self, "thrusters", tuple(self.thrusters))
        self.validate()

    # -- checks ---------------------------------------------------------------------------------
    def validate(self) -> None:
        M = self.M
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-9):
            raise ParamError("M: not symmetric")
        if np.linalg.eigvalsh(M).min() <= 0:
            raise ParamError(f"M: not positive definite (smallest eigenvalue {np.linalg.eigvalsh(M).min():.4g})")
        for name in ("d_lin", "d_quad"):
            a = getattr(self, name)
            if np.any(a < 0):
                i = int(np.argmin(a))
                raise ParamError(f"{name}[{i}]: negative damping {a[i]:.4g}")
        if not 1 <= len(self.thrusters) <= MAX_THRUSTERS:
            raise ParamError(f"thrusters: expected 1 to {MAX_THRUSTERS} [[thruster]] tables, got {len(self.thrusters)}")
        for i, th in enumerate(self.thrusters):
            for f in ("k_fwd_lin", "k_fwd_quad", "k_rev_lin", "k_rev_quad", "tau"):
                val = getattr(th, f)
                if not math.isfinite(val) or val < 0:
                    raise ParamError(f"thrusters[{i}].{f}: must be >= 0 (got {val})")
            if not th.n_min < 0 < th.n_max:
                raise ParamError(f"thrusters[{i}].n_min/n_max: need n_min < 0 < n_max (got {th.n_min}, {th.n_max})")
            if th.rate_limit is not None and not th.rate_limit > 0:
                raise ParamError(f"thrusters[{i}].rate_limit: must be > 0 (got {th.rate_limit})")
            if not (math.isfinite(th.dead_zone) and 0 <= th.dead_zone < min(th.n_max, -th.n_min)):
                raise ParamError(
                    f"thrusters[{i}].dead_zone: must be >= 0 and below the limits' magnitudes (got {th.dead_zone})"
                )
            if th.position is not None and abs(arm_from_position(th.alpha, th.position) - th.arm) > 1e-9:
                raise ParamError(f"thrusters[{i}].arm: {th.arm} disagrees with its position {tuple(th.position)}")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ParamError(f"dt: must be > 0 (got {self.dt})")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ParamError(f"substeps: must be an integer >= 1 (got {self.substeps})")
        B = self.B
        for a, axis in enumerate(AXES):
            if not np.any(np.abs(B[a]) > 1e-9):
                raise ParamError(f"thrusters: no thruster produces force on the {axis} axis (row {a} of B is zero)")

    def weak_axes(self) -> tuple[str, ...]:
        """The axes on which the thrusters cannot act independently of the others: a unit force or
        moment on the axis alone is outside the range of B (e.g. two parallel thrusters on one line)."""
        B = self.B
        out = []
        for a, axis in enumerate(AXES):
            e = np.zeros(3)
            e[a] = 1.0
            x, *_ = np.linalg.lstsq(B, e, rcond=None)
            if np.linalg.norm(B @ x - e) > 1e-6:
                out.append(axis)
        return tuple(out)

    @property
    def n_thrusters(self) -> int:
        return len(self.thrusters)

    # -- derived arrays ---------------------------------------------------------------------------
    @property
    def B(self) -> np.ndarray:
        """[3, N] thrust allocation: column j = (cos alpha_j, sin alpha_j, arm_j)."""
        return np.array(
            [
                [math.cos(t.alpha) for t in self.thrusters],
                [math.sin(t.alpha) for t in self.thrusters],
                [t.arm for t in self.thrusters],
            ]
        )

    def thruster_array(self, name: str) -> np.ndarray:
        """[N] one thruster field for every thruster."""
        return np.array([np.inf if getattr(t, name) is None else getattr(t, name) for t in self.thrusters], dtype=float)

    @property
    def n_min(self) -> np.ndarray:
        return self.thruster_array("n_min")

    @property
    def n_max(self) -> np.ndarray:
        return self.thruster_array("n_max")

    def with_(self, **changes) -> PlantParams:
        return replace(self, **changes)

    def with_thrusters(self, **changes) -> PlantParams:
        """The same plant with a field changed on every thruster (e.g. ``tau=0``)."""
        return replace(self, thrusters=tuple(replace(t, **changes) for t in self.thrusters))

    # -- TOML -----------------------------------------------------------------------------------
    def to_toml(self, header: str = "") -> str:
        lines = [f"# {h}" for h in header.splitlines()] if header else []
        if self.name or self.reference:
            lines += ["[vehicle]", f"name = {_quote(self.name)}", f"source = {_quote(self.reference)}", ""]
        lines += ["[plant]", f"dt = {self.dt!r}", f"substeps = {int(self.substeps)}"]
        for name in ("M", "lift"):
            rows = ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in getattr(self, name))
            lines.append(f"{name} = [{rows}]")
        for name in ("d_lin", "d_quad", "tau_bias"):
            lines.append(f"{name} = [" + ", ".join(repr(float(x)) for x in getattr(self, name)) + "]")
        if self.sensors:
            lines += ["", "[sensors]", *(f"{k} = {float(v)!r}" for k, v in self.sensors.items())]
        for th in self.thrusters:
            lines += ["", "[[thruster]]"]
            if th.name:
                lines.append(f"name = {_quote(th.name)}")
            for f in fields(th):
                val = getattr(th, f.name)
                if val is None or f.name == "name" or (f.name == "arm" and th.position is not None):
                    continue
                if f.name == "dead_zone" and val == 0.0:  # none: the default, not written
                    continue
                if f.name == "position":
                    lines.append(f"position = [{float(val[0])!r}, {float(val[1])!r}]")
                else:
                    lines.append(f"{f.name} = {float(val)!r}")
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path, header: str = "") -> None:
        from dynamics.io import atomic_write_text

        atomic_write_text(Path(path), self.to_toml(header))

    @classmethod
    def from_toml(cls, text: str, source: str = "<toml>") -> PlantParams:
        """A vehicle file: ``[vehicle]`` (optional: name, source), ``[plant]`` and one ``[[thruster]]`` per
        thruster; every refusal is one line naming the table and key (``[[thruster]] 3: position: ...``)."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ParamError(f"{source}: {exc}") from None
        for key in doc:
            if key not in ("vehicle", "plant", "thruster", "sensors"):
                raise ParamError(f"{source}: {key}: unknown table (known: [vehicle], [plant], [sensors], [[thruster]])")
        sensors = _sensors(doc.get("sensors", {}), source)
        vehicle = doc.get("vehicle", {})
        if not isinstance(vehicle, dict):
            raise ParamError(f"{source}: vehicle: expected a [vehicle] table")
        for key, val in vehicle.items():
            if key not in VEHICLE_KEYS:
                raise ParamError(f"{source}: [vehicle].{key}: unknown field (known: {', '.join(VEHICLE_KEYS)})")
            if not isinstance(val, str):
                raise ParamError(f"{source}: [vehicle].{key}: expected a string, got {val!r}")
        if "plant" not in doc:
            raise ParamError(f"{source}: no [plant] table")
        plant = dict(doc["plant"])
        known = {f.name for f in fields(cls)} - {"thrusters", "source", "name", "reference", "sensors"}
        for key in plant:
            if key not in known:
                raise ParamError(f"{source}: [plant].{key}: unknown field (known: {', '.join(sorted(known))})")
        required = [
            f.name for f in fields(cls) if f.name in known and f.default is MISSING and f.default_factory is MISSING
        ]
        missing = [k for k in required if k not in plant]
        if missing:
            more = f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else ""
            raise ParamError(f"{source}: [plant].{missing[0]}: missing{more}")
        ths = doc.get("thruster", [])
        if not ths:
            raise ParamError(f"{source}: no [[thruster]] tables (one per thruster)")
        if not isinstance(ths, list):
            raise ParamError(f"{source}: thruster: expected [[thruster]] tables (an array of tables)")
        thrusters = [_thruster(t, f"{source}: [[thruster]] {i + 1}") for i, t in enumerate(ths)]
        try:
            return cls(
                thrusters=tuple(thrusters),
                source=source,
                name=vehicle.get("name", ""),
                reference=vehicle.get("source", ""),
                sensors=sensors,
                **plant,
            )
        except ParamError as exc:  # in the file's terms: thrusters[2].tau -> [[thruster]] 3: tau
            msg = re.sub(r"thrusters\[(\d+)\]\.(\w+)", lambda m: f"[[thruster]] {int(m[1]) + 1}: {m[2]}", str(exc))
            raise ParamError(f"{source}: {msg}") from None
        except TypeError as exc:
            raise ParamError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path | None = None, vehicle: str | None = None) -> PlantParams:
        """Read a parameter file; None gives the vehicle (``vehicle``: a shipped vehicle's name or a
        vehicle file; None: the calibrated Dagon set shipped with the package), and the name of one of
        that vehicle's shipped variants (``heavy``, ``weak-thruster``, ``slow-lag``) that variant."""
        if path is None:
            return load_vehicle(vehicle)
        names = variant_names(vehicle)
        if str(path) in names and not Path(path).is_file():
            p = variant_dir(vehicle) / f"{path}.toml"
        else:
            p = Path(path)
        if not p.is_file():
            of = "" if vehicle in (None, "dagon") else f" of {vehicle}"
            raise ParamError(f"{p}: no such parameter file (or variant{of}: {', '.join(names) or 'none shipped'})")
        return cls.from_toml(p.read_text(), source=str(p))

    def summary(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _number(t: dict, key: str, where: str) -> float:
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParamError(f"{where}: {key}: expected a number, got {v!r}")
    return float(v)


def _sensors(t, source: str) -> dict:
    """The optional [sensors] table: the vehicle's sensor noise, each a number >= 0."""
    from .sensors import VEHICLE_SENSOR_KEYS

    if not isinstance(t, dict):
        raise ParamError(f"{source}: sensors: expected a [sensors] table")
    for key, v in t.items():
        if key not in VEHICLE_SENSOR_KEYS:
            raise ParamError(f"{source}: [sensors].{key}: unknown field (known: {', '.join(VEHICLE_SENSOR_KEYS)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ParamError(f"{source}: [sensors].{key}: expected a number >= 0, got {v!r}")
    return {k: float(t[k]) for k in VEHICLE_SENSOR_KEYS if k in t}


def _thruster(t, where: str) -> ThrusterParams:
    """One [[thruster]] table (``where`` names it in the file's terms)."""
    if not isinstance(t, dict):
        raise ParamError(f"{where}: expected a table")
    for key in t:
        if key not in THRUSTER_KEYS:
            raise ParamError(f"{where}: {key}: unknown field (known: {', '.join(THRUSTER_KEYS)})")
    if "arm" in t and "position" in t:
        raise ParamError(f"{where}: give arm or position, not both (arm is derived from position)")
    need = [k for k in THRUSTER_NUMBERS if k not in ("arm", "tau")]
    missing = [k for k in need if k not in t]
    if missing:
        raise ParamError(f"{where}: {missing[0]}: missing")
    if "arm" not in t and "position" not in t:
        raise ParamError(f"{where}: arm: missing (or give position = [x, y], from which it is derived)")
    kw: dict = {k: _number(t, k, where) for k in THRUSTER_NUMBERS if k in t}
    if "rate_limit" in t:
        kw["rate_limit"] = _number(t, "rate_limit", where)
    if "dead_zone" in t:
        kw["dead_zone"] = _number(t, "dead_zone", where)
    if "name" in t:
        if not isinstance(t["name"], str):
            raise ParamError(f"{where}: name: expected a string, got {t['name']!r}")
        kw["name"] = t["name"]
    if "position" in t:
        pos = t["position"]
        ok = isinstance(pos, list) and len(pos) == 2
        ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pos)
        if not ok:
            raise ParamError(f"{where}: position: expected [x, y] in metres (x forward, y starboard), got {pos!r}")
        kw["position"] = (float(pos[0]), float(pos[1]))
        kw["arm"] = arm_from_position(kw["alpha"], kw["position"])
    return ThrusterParams(**kw)


DAGON_PARAMS = Path(__file__).with_name("dagon_params.toml")
VARIANT_DIR = Path(__file__).with_name("variants")  # Dagon's shipped variants (simulated vehicles)
VEHICLE_DIR = Path(__file__).with_name("vehicles")  # the other shipped vehicles; NAME/ holds NAME's variants


def vehicle_names() -> tuple[str, ...]:
    """The shipped vehicles, by the name ``--vehicle`` takes: dagon and every vehicles/*.toml."""
    return ("dagon", *sorted(p.stem for p in VEHICLE_DIR.glob("*.toml")))


def vehicle_file(spec: str | Path | None) -> Path:
    """The file of a vehicle: a shipped one's name (None: dagon) or a path."""
    if spec is None or str(spec).lower() == "dagon":
        return DAGON_PARAMS
    if str(spec).lower() in vehicle_names() and not Path(spec).is_file():
        return VEHICLE_DIR / f"{str(spec).lower()}.toml"
    p = Path(spec)
    if not p.is_file():
        raise ParamError(f"{spec}: no such vehicle file (shipped vehicles: {', '.join(vehicle_names())})")
    return p


def load_vehicle(spec: str | Path | None = None) -> PlantParams:
    """A vehicle by its shipped name (``dagon``, ``bluerov2-heavy``) or its file; None: Dagon."""
    p = vehicle_file(spec)
    return PlantParams.from_toml(p.read_text(), source=str(p))


def variant_dir(vehicle: str | Path | None = None) -> Path:
    """Where a shipped vehicle's variants live (Dagon's: variants/; another's: vehicles/NAME/)."""
    p = vehicle_file(vehicle)
    return VARIANT_DIR if p == DAGON_PARAMS else p.with_suffix("")


def variant_names(vehicle: str | Path | None = None) -> tuple[str, ...]:
    """The names of a vehicle's shipped variants (none for a vehicle file of one's own)."""
    d = variant_dir(vehicle)
    return tuple(sorted(p.stem for p in d.glob("*.toml"))) if d.is_dir() else ()


def dagon() -> PlantParams:
    """The calibrated Dagon plant (``dynamics/plant/dagon_params.toml``): the nominal model."""
    return PlantParams.load(None)


def check_vehicle(vehicle: str, params: str | None) -> int:
    """For a command's settings: refuse a vehicle (``--vehicle``) or a simulated variant of it
    (``--params``) that cannot be read, or a variant of another thruster count or control period (a
    :class:`ConfigError` naming the option); returns the vehicle's number of thrusters."""
    try:
        v = load_vehicle(vehicle)
    except ParamError as exc:
        raise ConfigError("vehicle", str(exc)) from None
    if params is not None:
        try:
            p = PlantParams.load(params, vehicle=vehicle)
        except ParamError as exc:
            raise ConfigError("params", str(exc)) from None
        if p.n_thrusters != v.n_thrusters:
            raise ConfigError("params", f"{params}: {p.n_thrusters} thrusters, the vehicle {vehicle!r} {v.n_thrusters}")
        if abs(p.dt - v.dt) > 1e-12:
            raise ConfigError("params", f"{params}: dt = {p.dt:g} s, the vehicle {vehicle!r} {v.dt:g} s")
    return v.n_thrusters
