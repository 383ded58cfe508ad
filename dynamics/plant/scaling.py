"""Constants that were Dagon's in disguise, made the vehicle's: Dagon as the reference point.

A constant tuned on Dagon (a reference's speeds, a filter's process noise, a threshold in m/s^2)
is scaled per axis by the vehicle's quantity relative to Dagon's: its steady speed envelope
(``mpc.base.speed_envelope``) or its full-thrust acceleration (``mpc.base.thrust_accel``). Dagon's
values are written here exactly as those functions give them on the shipped Dagon file, so the
ratio is exactly 1.0 on Dagon and every Dagon figure stays what it was (``tests/test_vehicle_scaled``
checks they still agree).
"""

from __future__ import annotations

import weakref

import numpy as np

# mpc.base.speed_envelope(Dagon): |u|, |v| [m/s], |r| [rad/s]
DAGON_SPEEDS = np.array([0.595681119011715, 0.23506045254180208, 1.31458131945692])
# mpc.base.thrust_accel(Dagon): |du/dt|, |dv/dt| [m/s^2], |dr/dt| [rad/s^2]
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


def threshold_ratio(accel) -> float:
    """The vehicle's mean full-thrust acceleration over Dagon's (1.0 for None): the scale of a threshold
    on a learned model's uncertainty, the mean over the axes of its predicted std."""
    if accel is None:
        return 1.0
    return float(np.mean(np.asarray(accel, dtype=float)) / np.mean(DAGON_ACCEL))


_SPEEDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def vehicle_speeds(plant) -> np.ndarray:
    """[3] ``mpc.base.speed_envelope`` of a Plant (kept per plant object: it takes a bisection)."""
    from mpc.base import speed_envelope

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
    """[3] ``mpc.base.thrust_accel`` of a Plant."""
    from mpc.base import thrust_accel

    return thrust_accel(plant)
