"""The controller protocol, its registry, and what every controller shares.

``act(state [3], reference [H, 3], t) -> (command [3], ControlInfo)``: the state is the current (u, v, r)
estimate, the reference the set points at the next H control steps (``mpc.references.window``), the
command thruster speeds within the limits.

What a controller is, is declared once on its registered class (``ControllerFacts``): which model it
plans on (``model``: the online-learned one, the simulator's truth, the calibrated nominal plant, or
none: a baseline built from the nominal plant), which planner it runs (an oracle's is the planner it is
the bound of), and its settings (``Settings``, a dataclass whose defaults are the controller's, and the
TOML table they go in). ``mpc.build`` reads them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol

import numpy as np

from dynamics.plant.scaling import speed_envelope, thrust_accel  # noqa: F401  (the vehicle's range, re-exported)
from dynamics.registry import Registry
from dynamics.settings import bounded, each, opt, within

ModelKind = Literal["learned", "truth", "nominal"]
# the error scales of u [m/s], v [m/s], r [rad/s] in the tracking cost (weight 1 / scale^2) unless a
# controller's settings say otherwise
DEFAULT_ERROR_SCALE: tuple[float, float, float] = (0.02, 0.02, 0.05)

# A planner's horizon: at most 200 steps (50 s ahead at the Dagon's 0.25 s, ten times its slowest time
# constant). The linearised QP costs about 0.5 ms a step of horizon (0.1 s a solve at 200) and its
# symbolic build grows alike; the sampling planner's memory is samples x horizon x members.
MAX_HORIZON = 200
Horizon = bounded(int, 1, MAX_HORIZON, why="steps ahead")


def horizon_opt(default: int = 20):
    return opt(default, "MPC horizon H (steps)")


def _three_scales(v) -> str | None:
    if v is None:
        return None
    if len(v) != 3:
        return f"expected three values (u, v, r), got {len(v)}"
    return each(within(1e-6, 1e6))(v)


def error_scale_opt(default: tuple[float, float, float], help_: str):
    return opt(
        default,
        f"error scales of u, v, r in the tracking cost, weight 1/scale^2 ({help_})",
        metavar="U,V,R",
        check=_three_scales,
    )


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
    """Thruster speed bounds n_min, n_max [3] and the largest change per control step rate [3]; what
    the vehicle can do (None: not known): ``speeds`` [3], its steady speed envelope |u|, |v|, |r|
    (:func:`speed_envelope`, which the linear MPC's soft state bound is made from), and ``accel`` [3],
    the largest acceleration its thrusters give per axis (:func:`thrust_accel`, the bound of the
    offset-free disturbance estimate)."""

    n_min: np.ndarray
    n_max: np.ndarray
    rate: np.ndarray
    speeds: np.ndarray | None = None
    accel: np.ndarray | None = None

    @classmethod
    def from_plant(cls, plant, rate_fraction: float = 0.5) -> Limits:
        """The plant's limits; by default a command moves at most half its range per step."""
        span = plant.n_max - plant.n_min
        n_min, n_max = np.asarray(plant.n_min, float), np.asarray(plant.n_max, float)
        return cls(n_min, n_max, rate_fraction * span, speed_envelope(plant), thrust_accel(plant))

    def clip(self, cmd: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        cmd = np.asarray(cmd, dtype=float)
        if previous is not None:
            cmd = np.clip(cmd, previous - self.rate, previous + self.rate)
        return np.clip(cmd, self.n_min, self.n_max)


class ControllerFacts:
    """What a controller is, declared on its class (a mixin of class attributes only)."""

    model: ClassVar[ModelKind | None] = None  # what it plans on; None: a baseline on the nominal plant
    planner: ClassVar[str] = ""  # the planner it runs (for an oracle: the learned planner it bounds)
    Settings: ClassVar[type | None] = None  # its settings dataclass (None: it has none)
    table: ClassVar[str | None] = None  # the TOML table of auv track they go in (shared by a planner's oracle)
    # what a planner exposes to the loop (None for a controller without): the shifted previous plan
    # [H, 3], the loop's fallback; the offset-free disturbance [3], shared with the filter
    plan: Any = None
    bias: Any = None

    def observe(self, t: float, state, applied: np.ndarray) -> None:
        """Before each plan, the loop hands over the time, the plant's state and the command applied
        over the last period; each controller takes only what its model may know (an oracle: the true
        thruster speeds and heading; a nominal model: its own lag estimate from the commands)."""


CONTROLLERS: Registry[type[ControllerFacts]] = Registry("controller", group="auv.controllers")


class Controller(Protocol):
    limits: Limits
    plan: Any
    bias: Any

    def observe(self, t: float, state, applied: np.ndarray) -> None: ...

    model: ClassVar[ModelKind | None]
    planner: ClassVar[str]
    Settings: ClassVar[type | None]
    table: ClassVar[str | None]

    def reset(self) -> None: ...

    def act(self, state: np.ndarray, reference: np.ndarray, t: float) -> tuple[np.ndarray, ControlInfo]: ...


def learned_controllers() -> tuple[str, ...]:
    """The registered controllers that plan on the online-learned model."""
    return CONTROLLERS.select(model="learned")


@dataclass(frozen=True)
class Weights:
    """Tracking weights q [3] (1 / scale^2 of u, v, r errors), effort r (per unit of n / n_max,
    squared), rate rd (per unit of change / n_max, squared), beta (per unit of predicted std /
    error scale), all summed over the horizon."""

    q: tuple[float, float, float] = tuple(1 / s**2 for s in DEFAULT_ERROR_SCALE)  # type: ignore[assignment]
    r: float = 0.02
    rd: float = 0.5
    beta: float = 1.0

    @classmethod
    def from_scales(cls, error_scale, rd: float, beta: float = 1.0, r: float = 0.02) -> Weights:
        return cls(q=tuple(1.0 / float(s) ** 2 for s in error_scale), r=r, rd=rd, beta=beta)  # type: ignore[arg-type]
