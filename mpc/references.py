"""Velocity references (u, v, r set points) for tracking, by name or from a CSV file.

A reference is a callable ``ref(t) -> [len(t), 3]`` for times t [T] in seconds; ``window(ref, t0,
H, dt)`` gives the [H, 3] set points an MPC sees over its horizon. Every built-in reference is sized
for Dagon and stays inside what its thrusters can hold in steady state; ``make_reference`` scales it
per axis by the vehicle's speed envelope over Dagon's (``speeds``), so it asks the same share of any
vehicle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics.data import DataError, load_csv
from dynamics.plant.scaling import speed_ratio
from dynamics.registry import Registry

REFERENCES: Registry = Registry("reference")


@dataclass(frozen=True)
class Reference:
    """Set points by linear interpolation of samples ``values`` [K, 3] at times ``times`` [K]; held
    constant beyond the ends. ``start_row``: the log row the set points start at (a log's window; 0
    otherwise), where a run on it takes the recording's clock from."""

    times: np.ndarray
    values: np.ndarray
    name: str
    start_row: int = 0

    def __call__(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack([np.interp(t, self.times, self.values[:, j]) for j in range(3)], 1)


def window(ref: Callable[[np.ndarray], np.ndarray], t0: float, horizon: int, dt: float) -> np.ndarray:
    """[H, 3] set points at t0 + dt, ..., t0 + H dt (the states the plan reaches)."""
    return ref(t0 + dt * np.arange(1, horizon + 1))


def _grid(duration: float, dt: float = 0.1) -> np.ndarray:
    return np.arange(0.0, duration + dt, dt)


def _smooth(values: np.ndarray, t: np.ndarray, tau: float) -> np.ndarray:
    """First-order smoothing with time constant tau [s], forward and backward (no lag)."""
    if tau <= 0:
        return values
    a = np.exp(-(t[1] - t[0]) / tau)
    out = values.copy()
    for _ in range(2):
        for k in range(1, len(out)):
            out[k] = a * out[k - 1] + (1 - a) * out[k]
        out = out[::-1].copy()
    return out


@REFERENCES.register("steps")
def steps(duration: float = 300.0, seed: int = 0, hold: float = 30.0) -> Reference:
    """A new random set point every ``hold`` seconds (u in [-0.1, 0.2], v in [-0.06, 0.06],
    r in [-0.2, 0.2]), smoothed over 2 s."""
    rng = np.random.default_rng([seed, 11])
    t = _grid(duration)
    k = (t // hold).astype(int)
    levels = np.stack(
        [
            rng.uniform(-0.1, 0.2, k.max() + 1),
            rng.uniform(-0.06, 0.06, k.max() + 1),
            rng.uniform(-0.2, 0.2, k.max() + 1),
        ],
        1,
    )
    levels[0] = 0.0
    return Reference(t, _smooth(levels[k], t, 1.0), "steps")


@REFERENCES.register("sine")
def sine(duration: float = 300.0, seed: int = 0) -> Reference:
    """u = 0.1 + 0.08 sin(2 pi t / 60), v = 0.05 sin(2 pi t / 45), r = 0.2 sin(2 pi t / 30)."""
    t = _grid(duration)
    vals = np.stack(
        [0.1 + 0.08 * np.sin(2 * np.pi * t / 60), 0.05 * np.sin(2 * np.pi * t / 45), 0.2 * np.sin(2 * np.pi * t / 30)],
        1,
    )
    return Reference(t, vals, "sine")


@REFERENCES.register("survey")
def survey(
    duration: float = 300.0,
    seed: int = 0,
    leg: float = 40.0,
    turn: float = 20.0,
    speed: float = 0.25,
    sidestep: float = 10.0,
) -> Reference:
    """A lawnmower pattern: straight legs at ``speed`` (``leg`` s), a sway side-step of ``sidestep``
    seconds at 0.1 m/s, then a 180 degree turn in ``turn`` s (r = pi / turn at reduced surge),
    alternating left and right; transitions smoothed over 1.5 s."""
    t = _grid(duration)
    period = leg + sidestep + turn
    vals = np.zeros((len(t), 3))
    for i, ti in enumerate(t):
        k, s = divmod(ti, period)
        sign = 1.0 if int(k) % 2 == 0 else -1.0
        if s < leg:
            vals[i] = (speed, 0.0, 0.0)
        elif s < leg + sidestep:
            vals[i] = (0.1, 0.1 * sign, 0.0)
        else:
            vals[i] = (0.6 * speed, 0.0, sign * np.pi / turn)
    vals[t < 5.0] *= (t[t < 5.0] / 5.0)[:, None]
    return Reference(t, _smooth(vals, t, 0.75), "survey")


@REFERENCES.register("random-smooth")
def random_smooth(duration: float = 300.0, seed: int = 0) -> Reference:
    """Band-limited random set points: five random sinusoids per axis (periods 20-120 s)."""
    rng = np.random.default_rng([seed, 12])
    t = _grid(duration)
    amp = np.array([0.08, 0.05, 0.2])
    vals = np.zeros((len(t), 3))
    for j in range(3):
        x = sum(np.sin(2 * np.pi * t / rng.uniform(20, 120) + rng.uniform(0, 2 * np.pi)) for _ in range(5))
        vals[:, j] = amp[j] * x / 5 * 2.0
    vals[:, 0] += 0.08
    return Reference(t, vals, "random-smooth")


@REFERENCES.register("zigzag")
def zigzag(duration: float = 300.0, seed: int = 0, period: float = 30.0) -> Reference:
    """Surge at 0.15 m/s with the yaw rate switching between +0.15 and -0.15 rad/s every half
    ``period`` and a 0.04 m/s sway set point that switches with it (a heading zigzag with crabbing),
    smoothed over 1 s; the first switch at a seeded phase."""
    rng = np.random.default_rng([seed, 13])
    t = _grid(duration)
    phase = rng.uniform(0, period)
    sign = np.where(((t + phase) // (period / 2)) % 2 == 0, 1.0, -1.0)
    vals = np.stack([np.full_like(t, 0.15), 0.04 * sign, 0.15 * sign], 1)
    vals[t < 5.0] *= (t[t < 5.0] / 5.0)[:, None]
    return Reference(t, _smooth(vals, t, 1.0), "zigzag")


@REFERENCES.register("figure-eight")
def figure_eight(duration: float = 300.0, seed: int = 0, period: float = 60.0) -> Reference:
    """A figure eight: surge 0.12 + 0.04 cos(4 pi t / T), yaw rate 0.3 sin(2 pi t / T), sway 0.03 cos(2 pi t / T)
    (the turn direction reverses every half period), a seeded phase."""
    rng = np.random.default_rng([seed, 14])
    t = _grid(duration)
    w = 2 * np.pi / period
    ph = rng.uniform(0, 2 * np.pi)
    vals = np.stack([0.12 + 0.04 * np.cos(2 * w * t + 2 * ph), 0.03 * np.cos(w * t + ph), 0.3 * np.sin(w * t + ph)], 1)
    ramp = np.clip(t / 5.0, 0, 1)[:, None]
    return Reference(t, vals * ramp, "figure-eight")


@REFERENCES.register("sprint")
def sprint(duration: float = 300.0, seed: int = 0, hold: float = 20.0) -> Reference:
    """Surge set points drawn from {-0.05, 0.05, 0.15, 0.25, 0.3} m/s, a new one every ``hold`` s, with
    small sway and yaw-rate set points (|v| <= 0.03 m/s, |r| <= 0.08 rad/s), smoothed over 1.5 s: hard
    accelerations and stops."""
    rng = np.random.default_rng([seed, 15])
    t = _grid(duration)
    k = (t // hold).astype(int)
    n = k.max() + 1
    levels = np.stack(
        [rng.choice([-0.05, 0.05, 0.15, 0.25, 0.3], n), rng.uniform(-0.03, 0.03, n), rng.uniform(-0.08, 0.08, n)], 1
    )
    levels[0] = 0.0
    return Reference(t, _smooth(levels[k], t, 1.5), "sprint")


def _log_times(path, n: int) -> np.ndarray | None:
    """A log's ``t`` column [n] from 0 (None without one); DataError unless it increases strictly."""
    try:
        t = load_csv(path, ("t",))["t"]
    except DataError as exc:
        if "missing column" in str(exc):
            return None
        raise
    if len(t) != n or np.any(np.diff(t) <= 0):
        raise DataError(f"{path}: column 't' must increase strictly")
    return t - t[0]


def from_log(path: str | Path | None, duration: float, seed: int = 0, dt: float | None = None) -> Reference:
    """The real log's recorded velocities as set points (the closed loop on replayed data): a window of
    ``duration`` s starting at a seeded row, smoothed over 1 s (the log's velocities are measured),
    from rest over the first 5 s. A log with a ``t`` column plays at its own clock: its window is
    resampled at the controller's period ``dt`` (the vehicle's); one without is taken as rows ``dt``
    apart."""
    cols = load_csv(path, ("u", "v", "r"))
    vals = np.stack([cols["u"], cols["v"], cols["r"]], 1)
    if dt is None or not dt > 0:
        raise ValueError(f"from_log needs the controller's period dt > 0 (the vehicle's), got {dt!r}")
    t_log = _log_times(path, len(vals))
    period = dt if t_log is None else float(t_log[-1] / max(len(vals) - 1, 1))
    rows = int(np.ceil(duration / period)) + 1
    if rows >= len(vals):
        raise DataError(f"{path}: {len(vals)} rows, a {duration:g} s reference needs {rows}")
    start = int(np.random.default_rng([seed, 16]).integers(0, len(vals) - rows))
    if t_log is None:
        t = dt * np.arange(rows)
        w = vals[start : start + rows].copy()
    else:  # the log's own clock, resampled at the controller's period
        tw = t_log[start : start + rows] - t_log[start]
        t = dt * np.arange(int(np.ceil(max(duration, tw[-1]) / dt)) + 1)
        w = np.stack([np.interp(t, tw, vals[start : start + rows, j]) for j in range(3)], 1)
    w = _smooth(w, t, 1.0)
    w[t < 5.0] *= (t[t < 5.0] / 5.0)[:, None]
    return Reference(t, w, f"dagon[{start}:{start + rows}]", start)


def from_csv(path: str | Path, dt: float | None = None) -> Reference:
    """Columns u, v, r (others ignored); times from a ``t`` column, else rows ``dt`` apart (the
    vehicle's period: needed then)."""
    cols = load_csv(path, ("u", "v", "r"))
    vals = np.stack([cols["u"], cols["v"], cols["r"]], 1)
    t = _log_times(path, len(vals))
    if t is None:
        if dt is None or not dt > 0:
            raise DataError(f"{path}: no column 't': rows are taken dt apart, pass the vehicle's dt")
        t = dt * np.arange(len(vals))
    return Reference(t, vals, Path(path).name)


def make_reference(
    spec: str,
    duration: float = 300.0,
    seed: int = 0,
    dt: float | None = None,
    data: str | Path | None = None,
    speeds=None,
) -> Reference:
    """A built-in reference by name, ``dagon`` (the real log's recorded velocities, from ``data`` or
    $AUV_DAGON_CSV), or a CSV file's u, v, r. ``dt``: the controller's period (the vehicle's), which a
    log or a CSV file without a ``t`` column is replayed at. ``speeds`` [3]: the vehicle's steady speed
    envelope (``mpc.base.speed_envelope``); the built-in references, sized for Dagon, are scaled per
    axis by it over Dagon's (exactly 1 on Dagon and for None); a log or file plays as recorded."""
    if spec.lower() in ("dagon", "log"):
        return from_log(data, duration, seed, dt)
    if spec.lower() in REFERENCES.names():
        ref = REFERENCES.create(spec.lower(), duration=duration, seed=seed)
        return Reference(ref.times, ref.values * speed_ratio(speeds), ref.name)
    if not Path(spec).is_file():
        raise DataError(f"unknown reference {spec!r} (known: {', '.join(REFERENCES.names())}, dagon; or a CSV file)")
    return from_csv(spec, dt)
