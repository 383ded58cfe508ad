"""The rehearsal buffer (storage) and the selection strategies (policy), kept apart as in avalanche.

:class:`Buffer` stores at most ``capacity`` points with their arrival index and the model's cached
uncertainty on them. A :class:`SelectionStrategy` looks at the buffer and the incoming point's
uncertainty and answers which slot to overwrite, or ``None`` to skip the point. While the buffer is
not full every point is stored (the fill phase); strategies are consulted only on a full buffer.

Strategies (registry ``STRATEGIES``): the paper's ``offline``, ``fifo``, ``firo``, ``riro`` (p),
``greedy``, ``threshold`` (t), ``threshold-greedy`` (t); beyond it ``reservoir`` (Vitter's algorithm R)
and ``adaptive-threshold`` (a running quantile q of recent uncertainties instead of a tuned t).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from ..registry import Registry


class Buffer:
    """Fixed-capacity storage: X [capacity, d_in], Y [capacity, d_out], arrival [capacity],
    uncertainty [capacity] (the model's uncertainty on each stored point, refreshed after a retrain)."""

    def __init__(self, capacity: int, d_in: int, d_out: int) -> None:
        if capacity < 1:
            raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._X = np.zeros((capacity, d_in))
        self._Y = np.zeros((capacity, d_out))
        self._arrival = np.full(capacity, -1, dtype=np.int64)
        self._unc = np.full(capacity, np.nan)
        self.size = 0
        self.seen = 0  # points offered so far (stored or not), the n of reservoir sampling

    @property
    def full(self) -> bool:
        return self.size == self.capacity

    @property
    def X(self) -> np.ndarray:
        return self._X[: self.size]

    @property
    def Y(self) -> np.ndarray:
        return self._Y[: self.size]

    @property
    def arrival(self) -> np.ndarray:
        return self._arrival[: self.size]

    @property
    def uncertainty(self) -> np.ndarray:
        return self._unc[: self.size]

    def put(self, slot: int, x: np.ndarray, y: np.ndarray, arrival: int, uncertainty: float = np.nan) -> None:
        """Write a point into ``slot`` (``slot == size`` appends)."""
        if not 0 <= slot <= self.size or slot >= self.capacity:
            raise IndexError(f"slot {slot} outside the buffer (size {self.size}, capacity {self.capacity})")
        self._X[slot], self._Y[slot] = x, y
        self._arrival[slot] = arrival
        self._unc[slot] = uncertainty
        if slot == self.size:
            self.size += 1

    def set_uncertainty(self, u: np.ndarray) -> None:
        """Refresh the cached uncertainty of every stored point: u [size]."""
        self._unc[: self.size] = u


@runtime_checkable
class SelectionStrategy(Protocol):
    """Decides, for a full buffer and an incoming point of uncertainty ``u``, which slot to drop."""

    needs_uncertainty: ClassVar[bool]  # the strategy reads the stored points' uncertainty

    def select(self, buffer: Buffer, u: float) -> int | None:
        """Slot index to overwrite with the incoming point, or None to skip it."""
        ...


@dataclass
class BaseStrategy:
    """Common fields of the built-in strategies: the random generator; what a strategy is (it reads the
    stored points' uncertainty, it is the offline bound) is declared on its class."""

    rng: np.random.Generator
    needs_uncertainty: ClassVar[bool] = False
    offline: ClassVar[bool] = False

    def params(self) -> dict:
        return {}


STRATEGIES: Registry[type[BaseStrategy]] = Registry("strategy", group="auv.strategies")


@STRATEGIES.register("offline")
@dataclass
class Offline(BaseStrategy):
    """Not a streaming policy: the learner trains once on all training data (the upper bound)."""

    offline: ClassVar[bool] = True

    def select(self, buffer: Buffer, u: float) -> int | None:
        raise RuntimeError("offline is not a streaming strategy; run_offline trains on all data at once")


@STRATEGIES.register("fifo")
@dataclass
class FIFO(BaseStrategy):
    """Always store; drop the oldest stored point."""

    def select(self, buffer: Buffer, u: float) -> int | None:
        return int(np.argmin(buffer.arrival))


@STRATEGIES.register("firo")
@dataclass
class FIRO(BaseStrategy):
    """Always store; drop a uniformly random stored point."""

    def select(self, buffer: Buffer, u: float) -> int | None:
        return int(self.rng.integers(buffer.size))


def _check_prob(p: float) -> float:
    if not 0.0 < p <= 1.0:
        raise ValueError(f"accept probability p must be in (0, 1], got {p}")
    return float(p)


def _check_threshold(t: float) -> float:
    if not t >= 0.0:
        raise ValueError(f"threshold t must be >= 0, got {t}")
    return float(t)


@STRATEGIES.register("riro")
@dataclass
class RIRO(BaseStrategy):
    """Store with probability p; drop a uniformly random stored point."""

    p: float = 0.2

    def __post_init__(self) -> None:
        self.p = _check_prob(self.p)

    def params(self) -> dict:
        return {"p": self.p}

    def select(self, buffer: Buffer, u: float) -> int | None:
        if self.rng.random() >= self.p:
            return None
        return int(self.rng.integers(buffer.size))


@STRATEGIES.register("greedy")
@dataclass
class Greedy(BaseStrategy):
    """Store when u exceeds the smallest stored uncertainty; drop that least uncertain point."""

    needs_uncertainty: ClassVar[bool] = True

    def select(self, buffer: Buffer, u: float) -> int | None:
        j = int(np.argmin(buffer.uncertainty))
        return j if u > buffer.uncertainty[j] else None


@STRATEGIES.register("threshold")
@dataclass
class Threshold(BaseStrategy):
    """Store when u >= t; drop a uniformly random stored point."""

    t: float = 0.0156  # m/s^2, the paper's on the Dagon log, on every vehicle

    def __post_init__(self) -> None:
        self.t = _check_threshold(self.t)

    def params(self) -> dict:
        return {"t": self.t}

    def select(self, buffer: Buffer, u: float) -> int | None:
        return int(self.rng.integers(buffer.size)) if u >= self.t else None


@STRATEGIES.register("threshold-greedy")
@dataclass
class ThresholdGreedy(BaseStrategy):
    """Store when u >= t and u exceeds the smallest stored uncertainty; drop that point."""

    t: float = 0.0228  # m/s^2, the paper's on the Dagon log, on every vehicle
    needs_uncertainty: ClassVar[bool] = True

    def __post_init__(self) -> None:
        self.t = _check_threshold(self.t)

    def params(self) -> dict:
        return {"t": self.t}

    def select(self, buffer: Buffer, u: float) -> int | None:
        if u < self.t:
            return None
        j = int(np.argmin(buffer.uncertainty))
        return j if u > buffer.uncertainty[j] else None


@STRATEGIES.register("reservoir")
@dataclass
class Reservoir(BaseStrategy):
    """Vitter's algorithm R: the n-th point offered replaces slot j ~ U{0..n-1} when j < capacity,
    so every point seen is kept with probability capacity / n."""

    def select(self, buffer: Buffer, u: float) -> int | None:
        j = int(self.rng.integers(buffer.seen))
        return j if j < buffer.capacity else None


@STRATEGIES.register("adaptive-threshold")
@dataclass
class AdaptiveThreshold(BaseStrategy):
    """Store when u exceeds the q-quantile of the last ``window`` incoming uncertainties (no tuned t),
    so about a share 1 - q of the stream is stored whatever the units or the scale of u. ``drop``:
    ``random`` (as Threshold) or ``least-uncertain`` (as Threshold-Greedy). Until ``window``
    uncertainties have been seen the quantile is taken over those available."""

    q: float = 0.8
    window: int = 100
    drop: str = "random"
    needs_uncertainty: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.q < 1.0:
            raise ValueError(f"quantile q must be in [0, 1), got {self.q}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.drop not in ("random", "least-uncertain"):
            raise ValueError(f"drop must be 'random' or 'least-uncertain', got {self.drop!r}")
        # an instance attribute shadows the class default: only least-uncertain reads the buffer's u
        self.needs_uncertainty = self.drop == "least-uncertain"  # type: ignore[misc]
        self._recent: deque[float] = deque(maxlen=int(self.window))

    def params(self) -> dict:
        return {"q": self.q, "window": self.window, "drop": self.drop}

    def select(self, buffer: Buffer, u: float) -> int | None:
        recent = self._recent
        level = float(np.quantile(np.fromiter(recent, float), self.q)) if recent else -np.inf
        recent.append(u)
        if u <= level:
            return None
        if self.drop == "random":
            return int(self.rng.integers(buffer.size))
        return int(np.argmin(buffer.uncertainty))


def online_strategies() -> tuple[str, ...]:
    """The registered streaming strategies (every one but the offline bound)."""
    return tuple(n for n in STRATEGIES.names() if not STRATEGIES.get(n).offline)


def make_strategy(name: str, rng: np.random.Generator, **params) -> SelectionStrategy:
    """Build a strategy by name, passing only the parameters it takes (p, t, q, window, drop)."""
    cls = STRATEGIES.get(name)
    fields = getattr(cls, "__dataclass_fields__", {})
    kwargs = {k: v for k, v in params.items() if k in fields and v is not None and k != "rng"}
    return cls(rng=rng, **kwargs)  # type: ignore[return-value]
