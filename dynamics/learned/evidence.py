"""The evidence-weighted model: the physics-informed model and a model with no prior, averaged per
output by how well each has predicted the stream's points before it trained on them (``--prior auto``;
docs/evidence.md).

    F_j(x) = w_j F_physics,j(x) + (1 - w_j) F_free,j(x),   w_j = P(physics is right on output j | stream)

Both models learn from the learner's one buffer (the same points, the same budget as either alone):
``fit`` fits each on it. Before its point is stored or trained on, every point the learner is offered
scores both (:meth:`EvidenceWeighted.weigh`), by the models as they were ``evidence_lead`` to twice that
many points before (copies of their weights): per output, the log density of its target under a
Student t centred on the model's mean whose squared scale is the members' variance plus that model's
own recent mean squared error (an ensemble that agrees with itself is not taken at its word). The log
odds forget toward the prior odds at ``evidence_memory`` per point and stay within ``evidence_clip``.
The fill of the buffer (an open-loop excitation, ``targets.MeasuredLearning``) is scored in halves: the
models fitted on the first half score the second.

What the planners, the filter and the strategies see is one model behind the protocol:
``predict`` gives the mixture's mean and its variance w s_p^2 + (1 - w) s_f^2 + w (1 - w) (m_p -
m_f)^2, the last term the doubt about which model is right; ``sample`` and ``torch_forward`` pair
member e of one with member e of the other (weighted); ``dense_params`` writes both ensembles as one
of twice the width (block-diagonal hidden layers, the weights in the last) with the nominal plant's
share w, so the planners' fused rollout runs on it. Until the free model's first fit, w = 1 (the
physics model alone).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..plant.equations import Plant
from ..settings import check_fields, gt, opt, within
from .models import MODELS, DenseParams, ModelConfig, UncertaintyModel, make_model
from .physics import PhysicsResidual
from .training import FitReport


@dataclass(frozen=True)
class EvidenceSettings:
    """The default prior's model average (``--prior auto``; the table ``[evidence]``); chosen on the
    wrong-prior family's tune members and the benchmark's tune split (docs/evidence.md)."""

    prior_weight: float = opt(
        0.9,
        "P(physics prior) before any evidence, and where the log odds forget toward",
        check=within(0, 1, lo_open=True, hi_open=True, why="a probability"),
    )
    evidence_memory: float = opt(
        0.98,
        "per point: the forgetting factor of the log odds (toward the prior's; 1: none)",
        check=within(0, 1, lo_open=True, why="a factor per point"),
    )
    evidence_lead: int = opt(
        40,
        "points between the models that score a point and the present ones (a point is scored by the models as "
        "they were LEAD to 2 LEAD points before it; 0: as they are)",
        check=within(0, 100_000, integer=True, why="points"),
        metavar="LEAD",
    )
    # the targets (slopes through six noisy measurements) have heavy tails at a manoeuvre's start, where a
    # Gaussian would rule a right model out on one point
    evidence_dof: float = opt(4.0, "degrees of freedom of the Student t predictive density", check=gt(0))
    evidence_clip: float = opt(12.0, "bound on |log odds|: neither model is ever ruled out for good", check=gt(0))

    def __post_init__(self) -> None:
        check_fields(self)


# per point: the forgetting factor of each model's recent squared error (about the last 50 points)
ERROR_MEMORY = 0.98


def _log_density(y: np.ndarray, m: np.ndarray, var: np.ndarray, dof: float) -> np.ndarray:
    """log p(y) per output: Student's t with ``dof`` degrees of freedom, location m and squared scale
    var (the normalising constant in dof is left out: it cancels between two models)."""
    return -0.5 * np.log(var) - 0.5 * (dof + 1) * np.log1p((y - m) ** 2 / (dof * var))


@MODELS.register("evidence")
class EvidenceWeighted:
    """w ``physics`` + (1 - w) ``base`` (both of ``config``, the physics model's residual a ``base``
    too); inputs (u, v, r, n1..nN)."""

    wraps_base = True  # not a plain uncertainty model: it wraps two (``base``)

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
        self.physics = PhysicsResidual(d_in, d_out, config, seed=seed, base=base, plant=plant)
        free_seed = int(np.random.SeedSequence([seed, 27]).generate_state(1)[0] >> 1)
        self.free: UncertaintyModel = make_model(base, d_in, d_out, config, seed=free_seed)
        if self.free.copies != self.physics.copies:
            raise ValueError("evidence: the two models must have as many copies")
        self.config = self.physics.config
        self.plant = self.physics.plant
        self.settings = settings or EvidenceSettings()
        self.log_odds0 = float(np.log(self.settings.prior_weight / (1 - self.settings.prior_weight)))
        self.log_odds = np.full(d_out, self.log_odds0)  # [d_out]: one average per output
        self.noise_var: np.ndarray | None = None  # [2, d_out] each model's recent squared error
        self.scored = 0
        self.offered = 0  # points offered since the free model's first fit
        # the weights that score a point: (physics residual's, free model's), taken `lead` points apart
        self._older: tuple | None = None
        self._newer: tuple | None = None

    # -- the weight ----------------------------------------------------------------------------------
    @property
    def weights_now(self) -> np.ndarray:
        """P(physics) per output [d_out]: 1 until the free model's first fit."""
        if not self.free.fitted:
            return np.ones_like(self.log_odds)
        return 1.0 / (1.0 + np.exp(-self.log_odds))

    @property
    def weight(self) -> float:
        """P(physics), the mean over the outputs."""
        return float(self.weights_now.mean())

    def weigh(self, x: np.ndarray, y: np.ndarray, present: bool = False) -> None:
        """Score a point (x [d_in], y [d_out]) neither model has trained on, and update the weight: by
        the models as they were ``lead`` to 2 ``lead`` points ago, or as they are (``present``: a
        held-out point of a fill whose models do not change meanwhile)."""
        if not self.free.fitted:
            return
        lead = 0 if present else self.settings.evidence_lead
        if lead and self.offered % lead == 0:  # the scoring weights move on every `lead` points
            self._older, self._newer = self._newer, self._snapshot()
        self.offered += 0 if present else 1
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            return
        X = np.asarray(x, dtype=float)[None]
        if lead == 0:
            mp, sp = self.physics.predict(X)
            mf, sf = self.free.predict(X)
        elif self._older is None:
            return  # no model `lead` points old yet
        else:
            mp, sp = self.physics.predict_at(self._older[0], X)
            mf, sf = self.free.predict_at(self._older[1], X)  # type: ignore[attr-defined]
        mp, sp, mf, sf = mp[0], sp[0], mf[0], sf[0]
        if not (np.all(np.isfinite(mp)) and np.all(np.isfinite(mf))):
            return
        s = self.settings
        # each model's recent squared error [2, d_out]: the noise its predictive density adds to its members'
        # spread (an ensemble that agrees with itself is not taken at its word)
        err = np.stack([(y - mp) ** 2, (y - mf) ** 2])
        self.noise_var = (
            err + 1e-12 if self.noise_var is None else ERROR_MEMORY * self.noise_var + (1 - ERROR_MEMORY) * err
        )
        nv = np.maximum(self.noise_var, 1e-12)
        dof = s.evidence_dof
        delta = _log_density(y, mp, sp**2 + nv[0], dof) - _log_density(y, mf, sf**2 + nv[1], dof)
        mem = s.evidence_memory
        lo = self.log_odds0 + mem * (self.log_odds - self.log_odds0) + delta
        self.log_odds = np.clip(lo, -s.evidence_clip, s.evidence_clip)
        self.scored += 1

    def _snapshot(self) -> tuple | None:
        wp = self.physics.weights()
        take = getattr(self.free, "weights", None)
        wf = take() if take is not None else None
        return None if wp is None or wf is None else (wp, wf)

    # -- the protocol ----------------------------------------------------------------------------------
    @property
    def fitted(self) -> bool:
        return True  # the physics model predicts from the start

    @property
    def copies(self) -> int:
        return self.physics.copies

    @property
    def rollbacks(self) -> int:
        return self.physics.rollbacks + self.free.rollbacks

    def fit(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        max_epochs: int | None = None,
        patience: int | None = None,
        batch_size: int | None = None,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        report = self.physics.fit(
            X, Y, max_epochs=max_epochs, patience=patience, batch_size=batch_size, on_epoch=on_epoch
        )
        self.free.fit(X, Y, max_epochs=max_epochs, patience=patience, batch_size=batch_size)
        return report

    def _mix(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(the nominal plant's acceleration, the physics residual's mean, the mixture's mean, its spread),
        each [N, d_out], from one prediction of each model."""
        f, m, sp = self.physics.predict_parts(X)
        mp = f + m
        if not self.free.fitted:
            return f, m, mp, sp
        mf, sf = self.free.predict(X)
        w = self.weights_now
        var = w * sp**2 + (1 - w) * sf**2 + w * (1 - w) * (mp - mf) ** 2
        return f, m, w * mp + (1 - w) * mf, np.sqrt(var)

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, _, mean, std = self._mix(X)
        return mean, std

    def predict_parts(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the part that is not the physics model's residual, w times that residual's mean, the mixture's
        spread): for w = 1 the physics model's own parts, for w = 0 the free model with no residual."""
        _, m, mean, std = self._mix(X)
        wm = self.weights_now * m
        return mean - wm, wm, std

    def sample(self, X: np.ndarray) -> np.ndarray:
        sp = self.physics.sample(X)
        if not self.free.fitted:
            return sp
        w = self.weights_now
        return w * sp + (1 - w) * self.free.sample(X)

    def uncertainty(self, X: np.ndarray) -> np.ndarray:
        return self.predict(X)[1].mean(axis=1)

    def torch_forward(self, X: torch.Tensor) -> torch.Tensor:
        yp = self.physics.torch_forward(X)
        if not self.free.fitted:
            return yp
        w = torch.as_tensor(self.weights_now, dtype=X.dtype)
        return w * yp + (1 - w) * self.free.torch_forward(X)

    def dense_params(self) -> DenseParams | None:
        """Both ensembles as one of twice the width: member e's hidden units are the physics residual's
        member e's, then the free model's (block-diagonal middle layers, the standardisations folded into
        the first and last layers), its output w (nominal + residual_e) + (1 - w) free_e; None where either
        is not a fitted dense ensemble (then ``torch_forward``)."""
        pp = self.physics.dense_params()
        if not self.free.fitted:
            return pp
        pf = self.free.dense_params()
        if pp is None or pf is None or len(pp.layers) != len(pf.layers):
            return None
        w = self.weights_now
        return combine(pp, pf, w)

    def set_anchor(self, decay: float, bias_decay: float = 0.0) -> None:
        """The physics model's residual is anchored (toward zero, then its first fit); the free model is not."""
        self.physics.set_anchor(decay, bias_decay)

    # -- what a run reports -----------------------------------------------------------------------------
    def state(self) -> dict:
        return {"prior_weight": self.weights_now.tolist(), "scored": self.scored, "log_odds": self.log_odds.tolist()}


def _unscaled(p: DenseParams) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The layers of ``p`` with its input and output standardisation folded in (original units)."""
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    xm, xs, ym, ys = f(p.x_mean), f(p.x_std), f(p.y_mean), f(p.y_std)
    (W1, b1), *rest = p.layers
    layers = [(W1 / xs[:, None], b1 - ((xm / xs) @ W1).unsqueeze(1))]
    layers += list(rest)
    WL, bL = layers[-1]
    layers[-1] = (WL * ys, bL * ys + ym)
    return layers


def combine(pp: DenseParams, pf: DenseParams, w: np.ndarray) -> DenseParams:
    """One dense ensemble computing w (physics residual + nominal) + (1 - w) free, member by member."""
    a, b = _unscaled(pp), _unscaled(pf)
    wt = torch.as_tensor(np.asarray(w), dtype=torch.float32)  # [d_out]
    layers = []
    L = len(a)
    for i, ((Wa, ba), (Wb, bb)) in enumerate(zip(a, b)):
        E = Wa.shape[0]
        if i == 0:  # the same inputs into both halves
            W = torch.cat([Wa, Wb], 2)
            bias = torch.cat([ba, bb], 2)
        elif i < L - 1:  # block-diagonal
            W = torch.zeros(E, Wa.shape[1] + Wb.shape[1], Wa.shape[2] + Wb.shape[2])
            W[:, : Wa.shape[1], : Wa.shape[2]] = Wa
            W[:, Wa.shape[1] :, Wa.shape[2] :] = Wb
            bias = torch.cat([ba, bb], 2)
        else:  # the weighted sum of the two outputs
            W = torch.cat([wt * Wa, (1 - wt) * Wb], 1)
            bias = wt * ba + (1 - wt) * bb
        layers.append((W, bias))
    d_in, d_out = a[0][0].shape[1], a[-1][0].shape[2]
    return DenseParams(
        layers,
        np.zeros(d_in),
        np.ones(d_in),
        np.zeros(d_out),
        np.ones(d_out),
        nominal=pp.nominal,
        nominal_weight=np.asarray(w, dtype=float),
    )


def prior_weight_summary(t: np.ndarray, w: np.ndarray, warmup: float) -> dict:
    """The evidence-weighted model's weight of its physics prior (w [T, 3], per output): after the
    warm-up its mean over the outputs and steps, per output its mean and its last value (NaN for a
    model with no such weight)."""
    keep = (t >= warmup) & np.isfinite(w).all(1)
    out = {"prior_weight_mean": float(np.mean(w[keep])) if keep.any() else float("nan")}
    for j, a in enumerate("uvr"):
        out[f"prior_weight_{a}_mean"] = float(np.mean(w[keep, j])) if keep.any() else float("nan")
        out[f"prior_weight_{a}_final"] = float(w[keep, j][-1]) if keep.any() else float("nan")
    return out
