"""Process models for the UKF: fx(sigmas [S, 3], dt, u [N]) -> (next sigmas [S, 3], Q [3, 3] or None),
u the N thruster commands held over the step.

- ``LearnedProcess``: nu + dt * mean_e F_e(nu, u) with the online-learned model; all sigma points
  through every member in one batched call (``predict``: the C engine's, for a dense ensemble). Its
  Q is its own: ``q="estimate"`` gives diag(c dt^2 sigma^2(x_hat, u)) + Q_floor with sigma the
  members' std at the estimate (the mean sigma point); ``q="sigma"`` the members' variance averaged
  over the sigma points with the positive UT covariance weights (the outer points; the spread pushed
  through the sigma points); ``q="fixed"`` returns None (the filter's Q).
  c [3] is ``inflation`` on an axis that is measured this step and ``dropout_inflation`` on one
  that is not: the model's error is correlated in time, so over a run of steps with no correction
  it adds up faster than a white per-step variance says; the scale is calibrated
  (``estimation.tuning``).
  With ``shrink`` = k > 0 and a model with a physics prior (``predict_parts``: the nominal plant's
  acceleration f, the residual's mean m and spread s), the mean is f + w m, w = m^2 / (m^2 + k s^2) per
  axis: the residual counts where its members agree on it and fades toward the physics where they do
  not (the posterior mean of a residual with a zero-mean prior of variance m^2 observed with noise k s^2);
  its variance adds w (1 - w) m^2 to the members' s^2, the spread between the two hypotheses.
- ``PlantProcess``: one RK4 step of the vehicle's plant (the --vehicle file; nominal conditions).
- ``RandomWalk``: nu stays (no model).
"""

from __future__ import annotations

import numpy as np

from dynamics.plant.equations import Plant

Q_MODES = ("estimate", "sigma", "fixed")


class LearnedProcess:
    def __init__(
        self,
        model,
        q: str = "estimate",
        q_floor: np.ndarray | None = None,
        inflation=1.0,
        dropout_inflation=1.0,
        weights: np.ndarray | None = None,
        shrink: float = 0.0,
    ) -> None:
        if q not in Q_MODES:
            raise ValueError(f"learned process noise: q must be one of {', '.join(Q_MODES)}, got {q!r}")
        self.model, self.q = model, q
        self.inflation = np.broadcast_to(np.asarray(inflation, dtype=float), (3,)).copy()  # [3]
        self.dropout_inflation = np.broadcast_to(np.asarray(dropout_inflation, dtype=float), (3,)).copy()  # [3]
        self.missing = np.zeros(3, bool)  # [3]: axes with no measurement this step (set by the filter)
        self.bias = np.zeros(3)  # [3] an acceleration added to the model (the offset-free MPC's disturbance)
        self.q_floor = np.zeros((3, 3)) if q_floor is None else np.asarray(q_floor, dtype=float)
        self.weights = weights  # Wc of the sigma points, for q="sigma"
        self.shrink = float(shrink) if hasattr(model, "predict_parts") else 0.0
        self.last_std = np.full(3, np.nan)  # sigma(x_hat, u) of the last call [3]

    @property
    def ready(self) -> bool:
        return bool(self.model.fitted)

    def __call__(self, sigmas: np.ndarray, dt: float, u: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        S = len(sigmas)
        u = np.asarray(u, dtype=float)
        X = np.concatenate([sigmas, np.broadcast_to(u, (S, len(u)))], 1)
        if self.shrink > 0:
            f, m, std = self.model.predict_parts(X)  # [S, 3] each: nominal, residual mean and spread
            w = m * m / (m * m + self.shrink * std * std + 1e-30)
            mean = f + w * m
            # the doubt about which is right, the physics alone or with the residual, weighed w : 1 - w
            var = std**2 + w * (1 - w) * m * m
        else:
            mean, std = self.model.predict(X)  # [S, 3] each: the members' mean and spread, one batched call
            var = std**2
        self.last_std = np.sqrt(var[0])
        nxt = sigmas + dt * (mean + self.bias)
        if self.q == "fixed":
            return nxt, None
        if self.q == "sigma" and self.weights is not None:
            v = np.clip(self.weights, 0, None) @ var / max(np.clip(self.weights, 0, None).sum(), 1e-12)
        else:
            v = var[0]
        c = np.where(self.missing, self.dropout_inflation, self.inflation)
        return nxt, np.diag(c * dt**2 * v) + self.q_floor


class PlantProcess:
    ready = True

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def __call__(self, sigmas: np.ndarray, dt: float, u: np.ndarray) -> tuple[np.ndarray, None]:
        u = np.asarray(u, dtype=float)
        nxt, _ = self.plant.rk4(np.asarray(sigmas, dtype=float), np.broadcast_to(u, (len(sigmas), len(u))), dt)
        return np.asarray(nxt, dtype=float), None


class RandomWalk:
    ready = True

    def __call__(self, sigmas: np.ndarray, dt: float, u: np.ndarray) -> tuple[np.ndarray, None]:
        return np.array(sigmas, dtype=float), None
