"""Learning from a stream of measurements: the transition of each step and the learner that takes it.

Used by the closed loop (``auv track``) and by the estimation runs (``auv estimate``): each step the
measurement z [3] (NaN where missing) and the thruster input n [N] held over the step are pushed; the
transition of step j = k - 3, x = (nu_j, n_j) and y its mean acceleration, both from a least-squares
line through the measurements z_{j-2} .. z_{j+3}, is offered to the online learner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .online import Decision, OnlineLearner

SLOPE_TAU = np.arange(-2.5, 3.0)  # sample times of the 6-point window around j + 1/2, in steps


def transition(z_hist: list, cmd_hist: list, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The learning point of step j = len(z_hist) - 4: x = (nu_j, n_j) [6], y = the mean acceleration
    over [t_j, t_j+1] [3], both from a least-squares line through z_{j-2} .. z_{j+3} (noise std
    0.24 sigma / dt instead of 1.41 sigma / dt for a plain difference). None while the window is
    incomplete or has a gap."""
    j = len(z_hist) - 4
    if j < 2 or j >= len(cmd_hist):
        return None
    w = np.array(z_hist[j - 2 : j + 4])
    if not np.all(np.isfinite(w)):
        return None
    mean = w.mean(0)
    slope = (SLOPE_TAU @ (w - mean)) / (SLOPE_TAU @ SLOPE_TAU) / dt
    nu_j = mean - 0.5 * dt * slope
    return np.concatenate([nu_j, cmd_hist[j]]), slope


@dataclass
class Offer:
    """What happened to the point of step ``step`` (None fields: no point this step)."""

    step: int
    decision: Decision | None = None
    warm: bool = False  # went into the initial buffer fill


class MeasuredLearning:
    """Feeds an :class:`OnlineLearner` from measurements. With ``warm`` (a model with no prior), the
    first ``capacity`` points fill the buffer and one long fit (up to 500 epochs, not capped by the
    real-time budget) starts the model; after that each point goes to the strategy. ``anchor`` > 0
    then pulls the later fits toward the weights of that first fit (``Trainer.set_anchor``)."""

    def __init__(self, learner: OnlineLearner, dt: float, warm: bool, anchor: float = 0.0) -> None:
        self.learner, self.dt, self.warm, self.anchor = learner, float(dt), bool(warm), float(anchor)
        self.z_hist: list = []
        self.cmd_hist: list = []
        self._wx: list = []
        self._wy: list = []

    @property
    def fitted(self) -> bool:
        return self.learner.fitted

    def push_measurement(self, z: np.ndarray) -> Offer | None:
        """Add z_k [3]; returns what was done with the point of step k - 3 (None: no point)."""
        self.z_hist.append(np.asarray(z, dtype=float))
        point = transition(self.z_hist, self.cmd_hist, self.dt)
        if point is None:
            return None
        x, y = point
        k = len(self.z_hist) - 4
        L = self.learner
        if self.warm and not L.fitted:
            self._wx.append(x)
            self._wy.append(y)
            if len(self._wx) == L.buffer.capacity:
                L.warm_start(np.array(self._wx), np.array(self._wy))
                L.model.fit(L.buffer.X, L.buffer.Y, max_epochs=500, patience=20)
                if self.anchor > 0:
                    L.model.set_anchor(self.anchor)
            return Offer(k, None, True)
        if not L.fitted:
            return None
        return Offer(k, L.observe(x, y))

    def push_command(self, n: np.ndarray) -> None:
        """The input n_k [N] held over step k (after the measurement z_k)."""
        self.cmd_hist.append(np.asarray(n, dtype=float))
