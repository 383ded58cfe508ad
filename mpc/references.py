"""Velocity references (u, v, r set points) for tracking, by name or from a CSV file.

A reference is a callable ``ref(t) -> [len(t), 3]`` for times t [T] in seconds; ``window(ref, t0,
H, dt)`` gives the [H, 3] set points an MPC sees over its horizon. Every built-in reference stays
inside what the Dagon thrusters can hold in steady state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics.data import DataError, load_csv
from dynamics.registry import Registry

REFERENCES: Registry = Registry("reference")


@dataclass(frozen=True)
class Reference:
    """Set points by linear interpolation of samples ``values`` [K, 3] at times ``times`` [K]; held
    constant beyond the ends."""

    times: np.ndarray
    values: np.ndarray
    name: str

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


def from_csv(path: str | Path, dt: float = 0.252) -> Reference:
    """Columns u, v, r (others ignored); times from a ``t`` column, else rows ``dt`` apart."""
    cols = load_csv(path, ("u", "v", "r"))
    vals = np.stack([cols["u"], cols["v"], cols["r"]], 1)
    try:
        t = load_csv(path, ("t",))["t"]
        if np.any(np.diff(t) <= 0):
            raise DataError(f"{path}: column 't' must increase strictly")
    except DataError as exc:
        if "column 't' must" in str(exc):
            raise
        t = dt * np.arange(len(vals))
    return Reference(t - t[0], vals, Path(path).name)


def make_reference(spec: str, duration: float = 300.0, seed: int = 0, dt: float = 0.252) -> Reference:
    """A built-in reference by name, or a CSV file's u, v, r."""
    if spec.lower() in REFERENCES.names():
        return REFERENCES.create(spec.lower(), duration=duration, seed=seed)
    if not Path(spec).is_file():
        raise DataError(f"unknown reference {spec!r} (known: {', '.join(REFERENCES.names())}; or a CSV file)")
    return from_csv(spec, dt)
