"""Thruster health: each thruster's effectiveness, estimated online on a fast time scale, and the learned
model as the planners and the filter use it (commands through the healths).

A failure is a step, and the learner's model follows a step slowly: its buffer holds the points before the
step beside the ones after it, and its thruster map moves as the evidence accumulates (tens of seconds).
The health h [N] is a fast layer over the model: thruster j gives h_j times the thrust the model expects
of its command, so the model is evaluated at the speeds that give that thrust (``Plant.speeds_for``):

    F_acting(nu, n) = F_model(nu, s_h(n)),   g(s_h(n)) = h g(n) per thruster.

h is the state of a Kalman filter fed by the same points as the learner (x = (nu, n), y the measured
acceleration), with three biases beside it (a disturbance or a model error that is not a thruster's is
not taken for one):

    y - F_model(nu, s_h(n)) = C (h' - h) + (d' - d) + noise,   C[:, j] = g_j(n) G_j,

G [N, 3] the model's accelerations per unit thrust (its input map), h a slow random walk
(``health_rate`` per sqrt(s)) that drifts back to 1 over ``health_recovery`` seconds where its thruster
idles (a thruster the planner stopped using is tried again), d a walk in units of the measured noise,
0 <= h <= ``health_ceiling``. A failure is a step: a CUSUM of the innovations finds it, and the one
thruster whose step explains the run best (at least STEP_EXPLAINS of it, STEP_APART seconds after a step
on another thruster) has its variance opened. The noise variance per output follows the innovations
(clipped, so that a step does not hide itself by raising it). The learner stores each point at the speeds
the healths give its commands (what the thrusters delivered), and holds its points while a step is being
explained (``changing``); a health within DEAD_BAND of 1 is taken as 1 (``used``).

``HealthAdjusted`` is the model seen through the healths, behind the same protocol; ``dense_params``
carries them to the planners' fused rollout and Jacobians (``DenseParams.commands``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..plant.equations import Plant
from ..settings import check_fields, gt, opt, within

HEALTH_MODES = ("on", "off")


@dataclass(frozen=True)
class HealthSettings:
    """The online estimate of each thruster's effectiveness (the table ``[health]``); chosen on the
    benchmark's tune split (Dagon: nominal, current, thruster degradation at 50 s) and on the BlueROV2's
    thruster 2 failing on survey and steps, seeds 0 and 1 (docs/health.md)."""

    health: str = opt(
        "on", "estimate each thruster's effectiveness online and plan and filter with it", choices=HEALTH_MODES
    )
    health_rate: float = opt(
        0.005,
        "how fast a health may drift (a step is the step detector's): the std of its random walk per sqrt(second)",
        check=gt(0),
    )
    health_recovery: float = opt(
        120.0,
        "s: the time constant of a health's drift back to 1 where the stream does not show it",
        check=gt(0),
    )
    health_ceiling: float = opt(1.5, "the largest health (1: as the model expects)", check=within(1, 10, why="a ratio"))

    def __post_init__(self) -> None:
        check_fields(self)

    @property
    def enabled(self) -> bool:
        return self.health == "on"


# the biases' random walk per sqrt(second), and their std when the healths start, in standard deviations of
# the innovations' noise: slow beside the healths (a step is a health's, a drift the bias's)
BIAS_RATE = 0.2
BIAS_START = 1.0
# the innovations' variance per output: its forgetting per point, and its floor as a share of the
# thrusters' full acceleration per output (squared)
NOISE_MEMORY = 0.99
NOISE_FLOOR = 0.001
# the weights of the five periods' accelerations in a learning point's target (the slope of a line through
# six samples, dynamics.learned.targets)
SLOPE_WEIGHTS = np.array([5.0, 8.0, 9.0, 8.0, 5.0]) / 35.0
# a thruster run at under this share of its full acceleration does not show its health
IDLE = 0.05
# points that only measure the noise (and the biases) before the healths move
SETTLE_POINTS = 40
# the step detector: a CUSUM of the innovations' normalised square (3 degrees of freedom) less its mean and
# this allowance per point; past the threshold the healths' variance is raised by STEP_VAR and the sum restarts
CUSUM_ALLOWANCE = 6.0
CUSUM_THRESHOLD = 60.0
STEP_VAR = 0.25
# the learner holds its points while a change is being explained: HOLD_S after a step, HOLD_MAX_S at most
HOLD_S = 3.0
HOLD_MAX_S = 10.0
# the share of a CUSUM run's normalised square a thruster's step must explain to be taken for a failure
STEP_EXPLAINS = 0.5
STEP_APART = 60.0
# healths this close to 1 are taken as 1 where the model is seen through them
DEAD_BAND = 0.1
# the most points of a CUSUM run a step is fitted on
RUN_POINTS = 40
# an innovation counts up to this many of its standard deviations (Huber): one outlier moves no health
HUBER = 2.5


class ThrusterHealth:
    """The Kalman filter of the healths h [N] (and three biases) of a vehicle's thrusters (``plant``: the
    vehicle file's), fed one learning point at a time by :meth:`update`; ``thrust_map()`` gives the
    model's input map G [N, 3] at that time."""

    def __init__(
        self, plant: Plant, dt: float, settings: HealthSettings | None = None, thrust_map: Callable | None = None
    ) -> None:
        self.plant, self.dt = plant, float(dt)
        self.settings = settings or HealthSettings()
        self.thrust_map = thrust_map or plant.thrust_map
        N = plant.params.n_thrusters
        self.N = N
        p = plant.params
        g_full = np.abs(plant.gains(np.stack([p.n_min, p.n_max]).astype(float))).max(0)  # [N]
        full = np.abs(g_full[:, None] * plant.thrust_map())  # [N, 3] each thruster's full acceleration
        self.scale = np.maximum(full.sum(0), 1e-9)  # [3] all thrusters' per output
        self.thrust_full = np.maximum(full.sum(1), 1e-12)  # [N]
        self.h = np.ones(N)
        self.d = np.zeros(3)
        self.P = np.diag(np.r_[np.full(N, 1e-4), np.ones(3)])  # the biases' part set when the noise is measured
        self.r = (NOISE_FLOOR * self.scale) ** 2  # [3]
        self._e2 = np.zeros(3)
        self.cusum = 0.0
        self.steps = 0  # steps the detector found
        self.rejected = 0  # runs no one thruster explained
        self.last_step = -1  # the thruster of the last step
        self.since_step = 10**9  # points scored since the last step
        self.held = 0  # points in a row the learner was told to hold
        self._run: list = []  # (innovation, C, S^-1) of the points of the CUSUM's present run
        self._window: list = []  # the last five points' (prediction, C, healths then, target)
        self.updates = 0

    @property
    def used(self) -> np.ndarray:
        """[N] the healths the model is seen through: within DEAD_BAND of 1 a health is taken as 1 (the
        model's own error is of that size, and a model at its own speeds costs the planners nothing)."""
        return np.where(np.abs(self.h - 1.0) < DEAD_BAND, 1.0, self.h)

    def speeds(self, n):
        """The speeds [..., N] at which the model sees commands n [..., N] (numpy or torch)."""
        h = self.used
        if np.all(h == 1.0):
            return n
        return self.plant.speeds_for(n, h)

    def update(self, x: np.ndarray, y: np.ndarray, model) -> None:
        """One learning point x = (nu, n) [3 + N], y [3], and the model that predicts it (as it is now).

        The point's target is the slope of a line through six measurements: the mean of the five periods'
        accelerations around it, weighted (5, 8, 9, 8, 5) / 35, each driven by its own command. So a point is
        scored once the two after it have come, against the same weighted mean of the five points' predictions
        and of their accelerations per unit health."""
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            self._window.clear()  # a gap: the periods around it are not the next points'
            return
        nu, n = x[:3], x[3:]
        pred = model.predict(np.concatenate([nu, self.speeds(n)])[None])[0][0]
        C = (self.plant.gains(n)[:, None] * self.thrust_map()).T  # [3, N]
        self._window.append((pred, C, self.h.copy(), y))
        if len(self._window) > len(SLOPE_WEIGHTS):
            self._window.pop(0)
        if len(self._window) < len(SLOPE_WEIGHTS):
            return
        # each prediction as the healths now would have made it (to first order), then their weighted mean
        pred = np.sum([w * (p + Ci @ (self.h - hi)) for w, (p, Ci, hi, _) in zip(SLOPE_WEIGHTS, self._window)], 0)
        C = np.sum([w * Ci for w, (_, Ci, _, _) in zip(SLOPE_WEIGHTS, self._window)], 0)
        y = self._window[2][3]  # the middle point's target
        self._score(y, pred, C)

    def _score(self, y: np.ndarray, pred: np.ndarray, C: np.ndarray) -> None:
        s, N, dt = self.settings, self.N, self.dt
        H = np.hstack([C, np.eye(3)])  # [3, N + 3]
        e = y - pred - self.d
        self.updates += 1
        self.since_step += 1
        if self.updates <= SETTLE_POINTS:  # the noise first, from the mean square of the first points
            self._e2 += e * e
            self.r = np.maximum(self._e2 / self.updates, (NOISE_FLOOR * self.scale) ** 2)
            if self.updates < SETTLE_POINTS:
                return
            self.P[N:, N:] = np.diag(BIAS_START**2 * self.r)
        # predict: a health its thruster does not show (run at under IDLE of its full acceleration) drifts back
        # toward 1; all walk
        idle = np.abs(C).sum(0) < IDLE * self.thrust_full
        a = np.where(idle, dt / s.health_recovery, 0.0)
        self.h = self.h + a * (1.0 - self.h)
        Q = np.diag(np.r_[np.full(N, s.health_rate**2 * dt), BIAS_RATE**2 * self.r * dt])
        F = np.diag(np.r_[1 - a, np.ones(3)])
        P = F @ self.P @ F.T + Q
        S = H @ P @ H.T + np.diag(self.r)
        # a step: the CUSUM of the innovations' normalised square past its threshold. One thruster failed (a
        # step is one thruster's): the one whose change explains the innovations of the CUSUM's run best
        # (the largest drop of their normalised square, each step within its bounds) has its variance opened,
        # and the filter fits it to the new points
        Si = np.linalg.inv(S)
        nis = float(e @ Si @ e)
        self.cusum = max(0.0, self.cusum + nis - 3.0 - CUSUM_ALLOWANCE)
        if self.cusum == 0.0:
            self._run.clear()
        else:
            self._run.append((e, C, Si))
            del self._run[:-RUN_POINTS]
        if self.cusum > CUSUM_THRESHOLD:
            a = np.sum([Ck.T @ Sk @ ek for ek, Ck, Sk in self._run], 0)  # [N]
            b = np.sum([np.einsum("ij,ik,kj->j", Ck, Sk, Ck) for _, Ck, Sk in self._run], 0)  # [N]
            step = np.clip(a / np.maximum(b, 1e-30), -self.h, s.health_ceiling - self.h)  # within the bounds
            drop = 2 * step * a - step * step * b
            j = int(np.argmax(drop))
            total = float(np.sum([ek @ Sk @ ek for ek, _, Sk in self._run]))
            # a thruster's step must explain most of the run: innovations no one thruster explains are a
            # model error (another hull, a current), not a failure, and open no health
            # and failures are rare: a step on another thruster within STEP_APART s of the last is not taken
            apart = self.since_step * self.dt >= STEP_APART or j == self.last_step
            if drop[j] >= STEP_EXPLAINS * total and apart:
                P[j, j] += STEP_VAR
                S = H @ P @ H.T + np.diag(self.r)
                self.steps += 1
                self.since_step = 0
                self.last_step = j
            else:
                self.rejected += 1
            self.cusum = 0.0
            self._run.clear()
        # an innovation counts up to HUBER of its std; the noise follows the innovations so clipped (a step
        # must not hide itself by raising it)
        sd = np.sqrt(np.diag(S))
        e = np.clip(e, -HUBER * sd, HUBER * sd)
        self.r = np.maximum(
            NOISE_MEMORY * self.r + (1 - NOISE_MEMORY) * np.minimum(e * e, 9 * self.r), (NOISE_FLOOR * self.scale) ** 2
        )
        K = np.linalg.solve(S, H @ P).T  # [N + 3, 3]
        state = np.r_[self.h, self.d] + K @ e
        P = P - K @ H @ P
        self.P = 0.5 * (P + P.T)
        self.h = np.clip(state[:N], 0.0, s.health_ceiling)
        self.d = state[N:]

    @property
    def changing(self) -> bool:
        """Whether the stream shows a change the healths do not yet explain: the step detector's sum above a
        third of its threshold, or a step found within the last HOLD_S seconds. The learner stores no point
        then (it would learn the change with the thruster's speed as the healths had it before), for at
        most HOLD_MAX_S seconds in a row (an error the healths never explain must not stop learning)."""
        hold = self.cusum > CUSUM_THRESHOLD / 3 or self.since_step * self.dt < HOLD_S
        self.held = self.held + 1 if hold else 0
        return hold and self.held * self.dt <= HOLD_MAX_S


class HealthAdjusted:
    """A learned model seen through its thrusters' healths: every prediction takes commands n and
    evaluates the model at ``health.speeds(n)``. The rest of the model (its fit, its weights, what it
    reports) is the model's own."""

    def __init__(self, model, health: ThrusterHealth) -> None:
        self.model, self.health = model, health

    def __getattr__(self, name: str):
        if name == "predict_parts" and hasattr(self.model, "predict_parts"):
            return lambda X: self.model.predict_parts(self._speeds(X))
        return getattr(self.model, name)

    def _speeds(self, X):
        X = np.asarray(X, dtype=float)
        if np.all(self.health.used == 1.0):
            return X
        return np.concatenate([X[..., :3], self.health.speeds(X[..., 3:])], -1)

    @property
    def fitted(self) -> bool:
        return bool(self.model.fitted)

    @property
    def copies(self) -> int:
        return self.model.copies

    def predict(self, X):
        return self.model.predict(self._speeds(X))

    def sample(self, X):
        return self.model.sample(self._speeds(X))

    def uncertainty(self, X):
        return self.model.uncertainty(self._speeds(X))

    def torch_forward(self, X: torch.Tensor) -> torch.Tensor:
        if np.all(self.health.used == 1.0):
            return self.model.torch_forward(X)
        return self.model.torch_forward(torch.cat([X[..., :3], self.health.speeds(X[..., 3:])], -1))

    def dense_params(self):
        p = self.model.dense_params()
        return None if p is None else replace(p, commands=self.health)
