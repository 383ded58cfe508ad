"""Constants that were Dagon's in disguise, made the vehicle's: Dagon as the reference point.

A constant tuned on Dagon (a reference's speeds, a filter's process noise, a threshold in m/s^2)
is scaled per axis by the vehicle's quantity relative to Dagon's: its steady speed envelope
(:func:`speed_envelope`) or its full-thrust acceleration (:func:`thrust_accel`). Dagon's
values are written here exactly as those functions give them on the shipped Dagon file, so the
ratio is exactly 1.0 on Dagon and every Dagon figure stays what it was (``tests/test_vehicle_scaled``
checks they still agree).
"""

from __future__ import annotations

import weakref

import numpy as np

# speed_envelope(Dagon): |u|, |v| [m/s], |r| [rad/s]
DAGON_SPEEDS = np.array([0.595681119011715, 0.23506045254180208, 1.31458131945692])
# thrust_accel(Dagon): |du/dt|, |dv/dt| [m/s^2], |dr/dt| [rad/s^2]
DAGON_ACCEL = np.array([0.10280728508955676, 0.049903347708173465, 0.5373675120622918])


def _ratio(value, reference: np.ndarray, what: str) -> np.ndarray:
    if value is None:
        return np.ones(3)
    v = np.asarray(value, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"{what} must be three numbers, got {value!r}")
    ok = np.isfinite(v) & (v > 0)
    return np.where(ok, np.where(ok, v, 1.0) / reference, 1.0)  # an axis not known: Dagon's


def speed_ratio(speeds) -> np.ndarray:
    """[3] the vehicle's speed envelope over Dagon's (1 for None or an axis not bounded or not known)."""
    return _ratio(speeds, DAGON_SPEEDS, "a speed envelope")


def accel_ratio(accel) -> np.ndarray:
    """[3] the vehicle's full-thrust acceleration over Dagon's (ones for None)."""
    return _ratio(accel, DAGON_ACCEL, "a thrust acceleration")


def speed_envelope(plant, grid: int = 15, cap: float = 100.0) -> np.ndarray:
    """[3] the largest |u|, |v| [m/s], |r| [rad/s] the vehicle holds in any steady motion within its
    thruster limits: per axis and sign, the farthest velocity along that axis whose steady command
    (``plant.reachable``) is within the limits, found by bisection from each point of a ``grid`` x
    ``grid`` lattice of the other two velocities, that lattice spanning the envelope found so far
    (starting from motion along the one axis alone), until the envelope stops growing. inf on an axis
    a velocity of ``cap`` is still reachable on (no damping bounds it) or none is (the thrusters cannot
    hold the vehicle even at rest). Dagon: 0.596, 0.235, 1.315."""
    span, env = np.zeros(3), np.zeros(3)
    for _ in range(8):
        bases, dirs = [], []
        for a in range(3):
            other = [j for j in range(3) if j != a]
            axes = [np.linspace(-span[j], span[j], grid) for j in other]
            lattice = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
            for sign in (1.0, -1.0):
                b = np.zeros((len(lattice), 3))
                b[:, other] = lattice
                d = np.zeros((len(lattice), 3))
                d[:, a] = sign
                bases.append(b)
                dirs.append(d)
        base, d = np.concatenate(bases), np.concatenate(dirs)
        far = plant.reachable(base + cap * d)
        start = plant.reachable(base)
        lo, hi = np.zeros(len(base)), np.full(len(base), cap)
        for _ in range(36):  # cap / 2^36: well under 1e-9
            mid = 0.5 * (lo + hi)
            ok = plant.reachable(base + mid[:, None] * d)
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        reach = np.abs(d) * np.where(start, lo, 0.0)[:, None]
        reach[far] = np.where(d[far] != 0, np.inf, 0.0)
        new = np.maximum(env, reach.max(0))
        grown = not np.allclose(new, env, rtol=1e-3)
        env = span = new
        if not grown or not np.all(np.isfinite(env)):
            break
    return np.where(env > 0, env, np.inf)  # no steady motion at all (not even rest) on an axis: unknown


def thrust_accel(plant) -> np.ndarray:
    """[3] the largest |du/dt|, |dv/dt| [m/s^2], |dr/dt| [rad/s^2] the thrusters give at rest (nominal
    conditions), each thruster at whichever limit adds to that axis. Dagon: 0.103, 0.050, 0.537."""
    G = plant.thrust_map()  # [N, 3]
    at_max = G * plant.gains(np.asarray(plant.n_max, float))[:, None]
    at_min = G * plant.gains(np.asarray(plant.n_min, float))[:, None]
    forward = np.maximum(at_max, at_min).sum(0)
    backward = np.minimum(at_max, at_min).sum(0)
    return np.maximum(forward, -backward)


_SPEEDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def vehicle_speeds(plant) -> np.ndarray:
    """[3] :func:`speed_envelope` of a Plant (kept per plant object: it takes a bisection)."""
    try:
        return _SPEEDS[plant].copy()
    except (KeyError, TypeError):
        env = speed_envelope(plant)
    try:
        _SPEEDS[plant] = env.copy()
    except TypeError:
        pass
    return env


def vehicle_accel(plant) -> np.ndarray:
    """[3] :func:`thrust_accel` of a Plant."""
    return thrust_accel(plant)
