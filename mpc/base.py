"""The controller protocol, its registry, and what every controller shares.

``act(state [3], reference [H, 3], t) -> (command [3], ControlInfo)``: the state is the current (u, v, r)
estimate, the reference the set points at the next H control steps (``mpc.references.window``), the
command thruster speeds within the limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dynamics.registry import Registry

CONTROLLERS: Registry = Registry("controller")


@dataclass
class ControlInfo:
    """predicted [H + 1, 3] planned (u, v, r) from the current state; uncertainty [H] the model's mean
    predicted std along the plan; cost of the plan; solve_ms; status "ok", "fallback-shift",
    "fallback-safe" (after a failure) or "open-loop" (excitation)."""

    predicted: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    cost: float = float("nan")
    solve_ms: float = 0.0
    status: str = "ok"
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Limits:
    """Thruster speed bounds n_min, n_max [3] and the largest change per control step rate [3]."""

    n_min: np.ndarray
    n_max: np.ndarray
    rate: np.ndarray

    @classmethod
    def from_plant(cls, plant, rate_fraction: float = 0.5) -> Limits:
        """The plant's limits; by default a command moves at most half its range per step."""
        span = plant.n_max - plant.n_min
        return cls(np.asarray(plant.n_min, float), np.asarray(plant.n_max, float), rate_fraction * span)

    def clip(self, cmd: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        cmd = np.asarray(cmd, dtype=float)
        if previous is not None:
            cmd = np.clip(cmd, previous - self.rate, previous + self.rate)
        return np.clip(cmd, self.n_min, self.n_max)


class Controller(Protocol):
    limits: Limits

    def reset(self) -> None: ...

    def act(self, state: np.ndarray, reference: np.ndarray, t: float) -> tuple[np.ndarray, ControlInfo]: ...


@dataclass(frozen=True)
class Weights:
    """Tracking weights q [3] (1 / scale^2 of u, v, r errors), effort r (per unit of n / n_max,
    squared), rate rd (per unit of change / n_max, squared), beta (per unit of predicted std /
    error scale), all summed over the horizon."""

    q: tuple[float, float, float] = (1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.05 ** 2)
    r: float = 0.02
    rd: float = 0.5
    beta: float = 1.0
