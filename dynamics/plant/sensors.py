"""Sensors: a DVL measuring (u, v) and a gyro measuring r, with noise, rates, dropouts and outliers.

A measurement is z [3] = (u, v, r) with NaN where a sensor gives nothing this step (below its rate,
or the DVL inside a dropout window). One seeded generator draws every noise sample, so a seed fixes
the whole sensor record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np


class SensorError(ValueError):
    """A sensor setting is malformed; the message names the field."""


@dataclass(frozen=True)
class SensorSpec:
    """dvl_std [m/s] on u and v, gyro_std [rad/s] on r; rates in Hz (0: every control step);
    dvl_dropouts ((start_s, length_s), ...) with no DVL; each measurement is an outlier with
    probability outlier_prob, offset by outlier_scale times a standard normal draw."""

    dvl_std: float = 0.005
    gyro_std: float = 0.003
    dvl_rate: float = 0.0
    gyro_rate: float = 0.0
    dvl_dropouts: tuple[tuple[float, float], ...] = ()
    outlier_prob: float = 0.0
    outlier_scale: float = 0.1

    @property
    def R(self) -> np.ndarray:
        """[3, 3] measurement noise covariance diag(dvl^2, dvl^2, gyro^2)."""
        return np.diag([self.dvl_std**2, self.dvl_std**2, self.gyro_std**2])

    def in_dropout(self, t: float) -> bool:
        return any(s <= t < s + length for s, length in self.dvl_dropouts)

    def validate(self, duration: float, scenario: str = "") -> None:
        for i, (s, _length) in enumerate(self.dvl_dropouts):
            if s > duration:
                raise SensorError(
                    f"scenario {scenario!r}: sensors.dvl_dropouts[{i}] starts at {s:g} s, "
                    f"beyond the duration {duration:g} s"
                )

    @staticmethod
    def parse(table: dict, where: str) -> dict:
        known = {f.name for f in fields(SensorSpec)}
        out: dict = {}
        for k, v in table.items():
            if k not in known:
                raise SensorError(f"{where}.{k}: unknown field (known: {', '.join(sorted(known))})")
            if k == "dvl_dropouts":
                try:
                    windows = tuple((float(a), float(b)) for a, b in v)
                except (TypeError, ValueError):
                    raise SensorError(f"{where}.dvl_dropouts: expected [[start, length], ...], got {v!r}") from None
                for i, (a, b) in enumerate(windows):
                    if a < 0 or b <= 0:
                        raise SensorError(f"{where}.dvl_dropouts[{i}]: need start >= 0 and length > 0, got {[a, b]}")
                out[k] = windows
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SensorError(f"{where}.{k}: expected a number >= 0, got {v!r}")
            if k == "outlier_prob" and v > 1:
                raise SensorError(f"{where}.outlier_prob: must be in [0, 1], got {v!r}")
            out[k] = float(v)
        return out


# the sensor settings a vehicle file's [sensors] table may give (its own DVL and gyro); the defaults
# above (SensorSpec's) are Dagon's
VEHICLE_SENSOR_KEYS = ("dvl_std", "gyro_std", "outlier_scale")


def for_vehicle(spec: SensorSpec, vehicle) -> SensorSpec:
    """A scenario's sensors on a vehicle: each of VEHICLE_SENSOR_KEYS the scenario leaves at its default
    is the vehicle's (its file's [sensors], ``vehicle``: PlantParams or that dict); one the scenario
    sets wins. On a vehicle without [sensors] (Dagon) ``spec`` itself."""
    own = getattr(vehicle, "sensors", vehicle) or {}
    default = SensorSpec()
    changes: dict[str, Any] = {k: float(v) for k, v in own.items() if getattr(spec, k) == getattr(default, k)}
    return replace(spec, **changes) if changes else spec


class Sensors:
    """Measure the true velocities at control step k (time k * dt)."""

    def __init__(self, spec: SensorSpec, dt: float, seed: int = 0) -> None:
        self.spec = spec
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.dvl_every = 1 if spec.dvl_rate <= 0 else max(1, round(1.0 / (spec.dvl_rate * dt)))
        self.gyro_every = 1 if spec.gyro_rate <= 0 else max(1, round(1.0 / (spec.gyro_rate * dt)))

    def available(self, k: int) -> np.ndarray:
        """[3] bool: which of (u, v, r) are measured at step k."""
        dvl = (k % self.dvl_every == 0) and not self.spec.in_dropout(k * self.dt)
        gyro = k % self.gyro_every == 0
        return np.array([dvl, dvl, gyro])

    def measure(self, nu: np.ndarray, k: int) -> np.ndarray:
        """z [3] from the true nu [3]; NaN where no measurement. Draws the same numbers whether or
        not a sensor is available, so a dropout does not shift the rest of the record."""
        s = self.spec
        std = np.array([s.dvl_std, s.dvl_std, s.gyro_std])
        z = np.asarray(nu, dtype=float) + std * self.rng.standard_normal(3)
        out = self.rng.random(3) < s.outlier_prob
        z = z + out * s.outlier_scale * self.rng.standard_normal(3)
        return np.where(self.available(k), z, np.nan)
