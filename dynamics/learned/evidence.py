"""The default prior (``--prior auto``): the physics-informed model whose thruster map is weighed
against the stream's evidence (docs/evidence.md).

    F(nu, n) = A_file(nu) + g(n) G + R(nu, n),   G[:, j] = w_j G_file[:, j] + (1 - w_j) G_data[:, j]

A_file is the vehicle file's plant with no thrust (damping, Coriolis, lift, bias), g(n) [N] the thrust of
each thruster from its speed, G [N, 3] the accelerations per unit thrust (the file's: B^T M^-T), R the
residual ensemble of ``--prior physics`` (``dynamics.learned.physics``). The file's input map is where a
rough vehicle file is grossly wrong (a thruster mounted reversed or elsewhere, masses guessed), and where
a residual learned on the controller's own data cannot see it: at one operating point the residual
absorbs a wrong thrust, and what other commands would do is counterfactual. So the input map is
re-identified on the buffer and the file's is kept in proportion to the evidence for it:

- **Two linear hypotheses** of the targets with the thrust-free plant taken out, z = y - A_file(nu), on
  the learner's buffer (the same points as the residual): *file*: z = psi(nu) a + (g(n) G_file) diag(k),
  with a gain k >= 0.1 per output (the targets are slopes over several samples, so a fast axis's
  effective gain is below the plant's; a gain is not a new map); *data*: z = psi(nu) a' + g(n) G_data;
  psi(nu) = (nu, |nu| nu, 1) in both (the part of the plant's error that is not the input map, so it
  does not decide between them). Each fit solves both by least squares,
  pulled toward the last fit by ``map_inertia`` pseudo-points (in standardised features): directions the
  buffer does not excite (a thruster held at one speed) keep what earlier points showed, instead of
  falling back to the file.
- **The evidence**: every point offered to the learner, before it is stored or trained on, scores both
  hypotheses as they were ``evidence_lead`` to twice that many points before: per output, a Student t
  log density with each hypothesis' own recent mean squared error as its squared scale. The log odds of
  the file per output forget toward the prior odds at ``evidence_memory`` per point and stay within
  ``evidence_clip``; w_j is their logistic (``weights_now``, reported every step).
- **One model behind the protocol**: the nominal plant of every fit is the file's with the input map G
  (its B replaced), so ``dense_params``, the planners' fused rollout and Jacobians, ``predict_parts`` and
  ``--residual-shrink`` work as for ``--prior physics``. ``predict``'s spread adds the doubt about which
  input map is right, w (1 - w) (m_file - m_data)^2 per output, so the selection strategies'
  uncertainty and the UKF's process noise carry it (the planners' rollouts do not: their spread is the
  residual members' around the one weighed map).

One ensemble, one buffer: the cost over ``--prior physics`` is two small least-squares solves per fit
and two linear predictions per point.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant.equations import Plant
from ..settings import check_fields, gt, opt, within
from .models import MODELS, ModelConfig
from .physics import NominalAccel, PhysicsResidual, velocity_scale
from .training import FitReport


@dataclass(frozen=True)
class EvidenceSettings:
    """The default prior's weighing of the vehicle file's input map (``--prior auto``; the table
    ``[evidence]``); chosen on the wrong-prior family's tune members and Dagon (docs/evidence.md)."""

    prior_weight: float = opt(
        0.999,
        "P(the file's input map is right) before any evidence, and where the log odds forget toward",
        check=within(0, 1, lo_open=True, hi_open=True, why="a probability"),
    )
    evidence_memory: float = opt(
        0.98,
        "per point: the forgetting factor of the log odds (toward the prior's; 1: none)",
        check=within(0, 1, lo_open=True, why="a factor per point"),
    )
    evidence_lead: int = opt(
        10,
        "points between the fits that score a point and the present ones (a point is scored by the fits as "
        "they were LEAD to 2 LEAD points before it; 0: as they are)",
        check=within(0, 100_000, integer=True, why="points"),
        metavar="LEAD",
    )
    # the targets (slopes through six noisy measurements) have heavy tails at a manoeuvre's start, where a
    # Gaussian would rule a right hypothesis out on one point
    evidence_dof: float = opt(4.0, "degrees of freedom of the Student t predictive density", check=gt(0))
    evidence_clip: float = opt(30.0, "bound on |log odds|: neither input map is ever ruled out for good", check=gt(0))
    map_inertia: float = opt(
        5.0,
        "pseudo-points pulling each least-squares fit of the input map toward the last one (standardised "
        "features); what the buffer does not excite stays as earlier points showed",
        check=gt(0),
    )

    residual_gain: str = opt(
        "one",
        "the residual's weight per output: evidence (its out-of-sample gain on the points no fit had seen: a "
        "residual that does not predict them counts for nothing) or one (as fitted)",
        choices=("evidence", "one"),
    )

    def __post_init__(self) -> None:
        check_fields(self)


# the residual's gain: the forgetting factor per point of its sums, and the points it needs before it moves
GAIN_MEMORY = 0.99
GAIN_POINTS = 20

# per point: the forgetting factor of each hypothesis' recent squared error (about the last 50 points)
ERROR_MEMORY = 0.98
# the pull of each fit toward the file's input map (and no correction of the rest), as a share of the
# inertia: what nothing has ever excited drifts back to the file over a few hundred fits
FILE_PULL = 0.01


# the least gain per output of the file's hypothesis on its own map
GAIN_MIN = 0.1


def _log_density(y: np.ndarray, m: np.ndarray, var: np.ndarray, dof: float) -> np.ndarray:
    """log p(y) per output: Student's t with ``dof`` degrees of freedom, location m and squared scale
    var (the normalising constant in dof is left out: it cancels between two hypotheses)."""
    return -0.5 * np.log(var) - 0.5 * (dof + 1) * np.log1p((y - m) ** 2 / (dof * var))


class InputMapHypotheses:
    """The file's and the data's input map as linear regressions of z = y - A_file(nu) (see the module
    docstring), in standardised features; ``fit`` is one proximal least-squares step on a buffer."""

    def __init__(self, plant: Plant, inertia: float) -> None:
        self.plant, self.inertia = plant, float(inertia)
        self.G_file = plant.thrust_map()  # [N, 3]
        p = plant.params
        g_max = np.abs(plant.gains(np.stack([p.n_min, p.n_max]).astype(float))).max(0)
        self.g_scale = np.maximum(g_max / 2, 1e-9)  # [N]
        self.n_psi = 7
        self.v_scale = velocity_scale(plant)  # [3] the features' velocity scales (Dagon's VELOCITY_SCALE on Dagon)
        # the rest's corrections (psi) start at 0, the data's map at the file's
        self.Gs = self.G_file * self.g_scale[:, None]  # the file's map per standardised thrust
        self.h_scale = np.maximum(np.abs(self.Gs).sum(0), 1e-12)  # [3]
        self.theta0 = np.vstack([np.zeros((self.n_psi, 3)), self.Gs])
        # the file's: the rest's corrections, then the gain on its map (1: as drawn)
        self.a_file0 = np.vstack([np.zeros((self.n_psi, 3)), self.h_scale[None]])
        self.a_file = self.a_file0.copy()
        self.theta = self.theta0.copy()
        self.fitted = False

    def features(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(psi [K, 7], g(n) standardised [K, N], z's thrust-free plant A_file [K, 3]) of rows X [K, 3 + N]."""
        nu, n = X[:, :3], X[:, 3:]
        psi = np.hstack([nu / self.v_scale, np.abs(nu) * nu / self.v_scale**2, np.ones((len(X), 1))])
        return psi, self.plant.gains(n) / self.g_scale, self.plant.accel_batch(nu, np.zeros_like(n))

    def fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        psi, g, A = self.features(X)
        z = Y - A
        k, e = self.inertia, FILE_PULL
        # the file's hypothesis, per output: the rest and a gain on the file's map (the targets are slopes
        # over several samples, so a fast axis's effective gain is below the plant's; a gain is not a new map)
        h = g @ self.Gs / self.h_scale  # [K, 3]
        for a in range(3):
            P = np.hstack([psi, h[:, a : a + 1]])
            H = P.T @ P + k * (1 + e) * np.eye(P.shape[1])
            rhs = P.T @ z[:, a] + k * self.a_file[:, a] + k * e * self.a_file0[:, a]
            sol = np.linalg.solve(H, rhs)
            lo = GAIN_MIN * self.h_scale[a]
            if sol[-1] < lo:  # the gain is bounded below: the file's map flipped is not the file's map
                sol[-1] = lo
                sol[:-1] = np.linalg.solve(H[:-1, :-1], rhs[:-1] - H[:-1, -1] * lo)
            self.a_file[:, a] = sol
        # the data's: the rest and the input map
        Phi = np.hstack([psi, g])
        H = Phi.T @ Phi + k * (1 + e) * np.eye(Phi.shape[1])
        self.theta = np.linalg.solve(H, Phi.T @ z + k * self.theta + k * e * self.theta0)
        self.fitted = True

    @property
    def G_data(self) -> np.ndarray:
        return self.theta[self.n_psi :] / self.g_scale[:, None]

    def params(self) -> tuple[np.ndarray, np.ndarray]:
        return self.a_file.copy(), self.theta.copy()

    def predict(self, X: np.ndarray, params=None) -> tuple[np.ndarray, np.ndarray]:
        """(the file's, the data's) predictions of y [K, 3] each, by ``params`` (from :meth:`params`) or now."""
        a_file, theta = (self.a_file, self.theta) if params is None else params
        psi, g, A = self.features(X)
        h = g @ self.Gs / self.h_scale
        return A + psi @ a_file[:-1] + h * a_file[-1], A + np.hstack([psi, g]) @ theta


@MODELS.register("evidence")
class EvidenceWeighted(PhysicsResidual):
    """The physics model (``base`` residual of ``config``) whose input map is the evidence-weighted mix
    of the file's and the buffer's; inputs (u, v, r, n1..nN)."""

    def __init__(
        self,
        d_in: int,
        d_out: int,
        config: ModelConfig | None = None,
        seed: int = 0,
        base: str = "ensemble",
        plant: Plant | None = None,
        settings: EvidenceSettings | None = None,
    ) -> None:
        super().__init__(d_in, d_out, config, seed=seed, base=base, plant=plant)
        self.file = self.plant
        self.settings = settings or EvidenceSettings()
        self.maps = InputMapHypotheses(self.file, self.settings.map_inertia)
        self.log_odds0 = float(np.log(self.settings.prior_weight / (1 - self.settings.prior_weight)))
        self.log_odds = np.full(d_out, self.log_odds0)  # [d_out]: one weight per output
        self.noise_var: np.ndarray | None = None  # [2, d_out] each hypothesis' recent squared error
        self.scored = 0
        self.offered = 0
        self._older: tuple | None = None  # the fits that score a point, taken `lead` points apart
        self._newer: tuple | None = None
        self.w_fit = np.ones(d_out)  # the weights of the last fit's nominal plant
        # the residual's out-of-sample gain per output (PhysicsResidual.gain): sum z m / sum m^2 (z = y - the
        # nominal plant, m the residual's mean as it was `lead` to 2 `lead` points before), clipped to [0, 1]
        self._zm = np.zeros(d_out)
        self._mm = np.zeros(d_out)
        self._gain_points = 0
        self._res_older = None
        self._res_newer = None

    # -- the weight ----------------------------------------------------------------------------------
    @property
    def weights_now(self) -> np.ndarray:
        """P(the file's input map is right) per output [d_out]."""
        return 1.0 / (1.0 + np.exp(-self.log_odds))

    @property
    def weight(self) -> float:
        return float(self.weights_now.mean())

    def weigh(self, x: np.ndarray, y: np.ndarray) -> None:
        """Score a point (x [d_in], y [d_out]) no fit has seen, and update the weight: by the fits as
        they were ``lead`` to 2 ``lead`` points ago (0: as they are)."""
        if not self.maps.fitted:
            return
        lead = self.settings.evidence_lead
        if lead and self.offered % lead == 0:  # the scoring fits move on every `lead` points
            self._older, self._newer = self._newer, self.maps.params()
            self._res_older, self._res_newer = self._res_newer, self.weights()
        self.offered += 1
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            return
        if lead and self._older is None:
            return  # no fit `lead` points old yet
        mf, md = self.maps.predict(np.asarray(x, dtype=float)[None], None if lead == 0 else self._older)
        mf, md = mf[0], md[0]
        s = self.settings
        err = np.stack([(y - mf) ** 2, (y - md) ** 2])
        old = err + 1e-12 if self.noise_var is None else self.noise_var
        self.noise_var = ERROR_MEMORY * old + (1 - ERROR_MEMORY) * err
        nv = np.maximum(self.noise_var, 1e-12)
        delta = _log_density(y, mf, nv[0], s.evidence_dof) - _log_density(y, md, nv[1], s.evidence_dof)
        lo = self.log_odds0 + s.evidence_memory * (self.log_odds - self.log_odds0) + delta
        self.log_odds = np.clip(lo, -s.evidence_clip, s.evidence_clip)
        self.scored += 1
        self._weigh_residual(np.asarray(x, dtype=float), y)

    def _weigh_residual(self, x: np.ndarray, y: np.ndarray) -> None:
        """The residual's gain: how much of what its older fit predicts at a point no fit had seen is there."""
        if self.settings.residual_gain != "evidence":
            return
        theta = self._res_older if self.settings.evidence_lead else self.weights()
        if theta is None:
            return
        m = self.base.predict_at(theta, x[None])[0][0]  # type: ignore[attr-defined]
        z = y - self.nominal(x[None])[0]
        self._zm = GAIN_MEMORY * self._zm + z * m
        self._mm = GAIN_MEMORY * self._mm + m * m
        self._gain_points += 1
        if self._gain_points >= GAIN_POINTS:
            self.gain = np.clip(self._zm / np.maximum(self._mm, 1e-30), 0.0, 1.0)

    def input_map(self, w: np.ndarray | None = None) -> np.ndarray:
        """G [N, 3]: per output the file's and the data's maps mixed by the weight (now by default)."""
        w = self.weights_now if w is None else w
        return w * self.maps.G_file + (1 - w) * self.maps.G_data

    # -- the protocol ----------------------------------------------------------------------------------
    def fit(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        max_epochs: int | None = None,
        patience: int | None = None,
        batch_size: int | None = None,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        X, Y = np.asarray(X, dtype=float), np.asarray(Y, dtype=float)
        self.maps.fit(X, Y)
        self.w_fit = self.weights_now.copy()
        self.plant = self.plant.with_thrust_map(self.input_map(self.w_fit))  # the last fit's caches kept
        self.nominal = NominalAccel(self.plant)
        return super().fit(X, Y, max_epochs=max_epochs, patience=patience, batch_size=batch_size, on_epoch=on_epoch)

    def _doubt(self, X: np.ndarray) -> np.ndarray:
        """w (1 - w) (m_file - m_data)^2 [K, d_out]: the variance of the mixture of the two input maps."""
        if not self.maps.fitted:
            return np.zeros((len(X), 3))
        mf, md = self.maps.predict(X)
        w = self.w_fit
        return w * (1 - w) * (mf - md) ** 2

    def predict_parts(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the nominal plant's acceleration, the residual's mean, the spread with the doubt about the
        input map) [K, 3] each for rows X [K, d_in]."""
        X = np.asarray(X, dtype=float)
        f, m, s = super().predict_parts(X)
        flat = X.reshape(-1, X.shape[-1])
        doubt = self._doubt(flat).reshape(s.shape)
        return f, m, np.sqrt(s**2 + doubt)

    def uncertainty(self, X: np.ndarray) -> np.ndarray:
        return self.predict(X)[1].mean(axis=1)

    # -- what a run reports -----------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "prior_weight": self.weights_now.tolist(),
            "scored": self.scored,
            "log_odds": self.log_odds.tolist(),
            "input_map": self.input_map(self.w_fit).tolist(),  # the last fit's nominal plant's
            "residual_gain": self.gain.tolist(),
        }


def prior_weight_summary(t: np.ndarray, w: np.ndarray, warmup: float) -> dict:
    """The default model's weight of its vehicle file's input map (w [T, 3], per output): after the
    warm-up its mean over the outputs and steps, per output its mean and its last value (NaN for a
    model with no such weight)."""
    keep = (t >= warmup) & np.isfinite(w).all(1)
    out = {"prior_weight_mean": float(np.mean(w[keep])) if keep.any() else float("nan")}
    for j, a in enumerate("uvr"):
        out[f"prior_weight_{a}_mean"] = float(np.mean(w[keep, j])) if keep.any() else float("nan")
        out[f"prior_weight_{a}_final"] = float(w[keep, j][-1]) if keep.any() else float("nan")
    return out
