"""The physics-informed learned model: the calibrated plant plus a residual learned online.

    F(nu, n) = F_nominal(nu, n) + R(nu, n)

F_nominal is the vehicle's plant acceleration (the shipped calibrated Dagon unless a plant is given;
nominal conditions, the command taken as the thruster speed: what the learner's points hold), R any
registered uncertainty model (ensemble, dropout, flipout) fitted online on the residual targets y -
F_nominal(x). The uncertainty is R's spread, so the selection strategies, the MPC's uncertainty term and
the UKF's process noise work unchanged; before R's first fit the model is the nominal plant with no
spread (the controller can act on it from the first step: no open-loop excitation is needed). The linear
MPC's Jacobians are the nominal's plus the residual's (both through ``torch_forward``, differentiable);
the sampling MPC calls it once per horizon step for every sample and member.

This is the cautious-GP-MPC / neural-residual-MPC pattern (Hewing et al.): the physics that is known
carries the structure (thrust gains, damping), the data corrects what it gets wrong.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch

from ..plant.equations import Plant
from ..plant.scaling import speed_ratio, vehicle_speeds
from .models import MODELS, DenseParams, ModelConfig, UncertaintyModel, _NetModel, make_model
from .training import FitReport


class NominalAccel:
    """F_nominal(nu, n) of a plant for inputs X [..., 3 + N] = (nu, n), numpy (float64) or torch."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant

    def __call__(self, X):
        lead = X.shape[:-1]
        flat = X.reshape(-1, X.shape[-1])
        return self.plant.accel_batch(flat[:, :3], flat[:, 3:]).reshape(*lead, 3)


# Dagon's velocity scales [m/s, m/s, rad/s] and residual-acceleration scales [m/s^2, m/s^2, rad/s^2]: about
# half the real log's spread of the velocities and of what the calibrated plant gets wrong (docs/estimation.md).
# Another vehicle's velocity scales are these per axis times its speed envelope over Dagon's (velocity_scale,
# exactly these on Dagon); the residual's stay (residual_scale).
VELOCITY_SCALE = np.array([0.1, 0.05, 0.15])
RESIDUAL_SCALE = np.array([0.005, 0.005, 0.015])


def velocity_scale(plant: Plant) -> np.ndarray:
    """[3] the vehicle's velocity scales: VELOCITY_SCALE times its speed envelope over Dagon's."""
    return VELOCITY_SCALE * speed_ratio(vehicle_speeds(plant))


def residual_scale(plant: Plant) -> np.ndarray:
    """[3] the residual-acceleration scales: RESIDUAL_SCALE on every vehicle. What a calibrated file gets wrong
    is not in proportion to its full-thrust acceleration: scaled by it (x53-106 on the BlueROV2), the floors
    made the learned QP 1.46x its oracle on the BlueROV2's nominal survey, against 1.17x (docs/plant.md)."""
    return RESIDUAL_SCALE.copy()


def physical_scales(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """Floors of the residual's input and target scalers: the vehicle's velocity scales and a sixth of
    each thruster's range, and its residual-acceleration scales. The first online fit often sees a vehicle
    near rest (the controller acts from the first step): standardised by that narrow buffer alone, the next
    manoeuvre would be tens of standard deviations out and the residual's extrapolation would swamp the
    physics."""
    p = plant.params
    n_scale = (np.asarray(p.n_max, dtype=float) - np.asarray(p.n_min, dtype=float)) / 6.0
    return np.concatenate([velocity_scale(plant), n_scale]), residual_scale(plant)


@MODELS.register("physics")
class PhysicsResidual:
    """F_nominal + R with R a ``base`` model (``ensemble``, ``dropout``, ``flipout``) of ``config``; the
    inputs are (u, v, r, n1..nN) for the plant's N thrusters (d_in = 3 + N)."""

    wraps_base = True  # not a plain uncertainty model: it wraps one (``base``)

    def __init__(
        self,
        d_in: int,
        d_out: int,
        config: ModelConfig | None = None,
        seed: int = 0,
        base: str = "ensemble",
        plant: Plant | None = None,
    ) -> None:
        from ..plant.params import dagon

        plant = Plant(dagon()) if plant is None else plant
        N = plant.params.n_thrusters
        if (d_in, d_out) != (3 + N, 3):
            raise ValueError(
                f"the physics model of a {N}-thruster vehicle maps (u, v, r, n1..n{N}) to accelerations "
                f"({3 + N} -> 3), not {d_in} -> {d_out}"
            )
        if base == "physics":
            raise ValueError("the residual of the physics model must be a plain uncertainty model")
        self.base: UncertaintyModel = make_model(base, d_in, d_out, config, seed)
        self.plant = plant
        self.nominal = NominalAccel(self.plant)
        self.config = self.base.config
        # the residual's weight per output [3] in every prediction (1: as fitted; the evidence model sets it)
        self.gain = np.ones(d_out)
        if isinstance(self.base, _NetModel):
            self.base.scale_floor = physical_scales(self.plant)
            self.base.trainer.zero_output()  # a zero output layer; an anchor set now pulls the first fit toward it

    # -- what the learner, the planners and the filter use ----------------------------------------------
    @property
    def fitted(self) -> bool:
        return True  # the nominal plant predicts from the start; R is zero until its first fit

    @property
    def copies(self) -> int:
        return self.base.copies

    @property
    def rollbacks(self) -> int:
        return self.base.rollbacks

    def fit(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        max_epochs: int | None = None,
        patience: int | None = None,
        batch_size: int | None = None,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        X = np.asarray(X, dtype=float)
        return self.base.fit(
            X,
            np.asarray(Y, dtype=float) - self.nominal(X),
            max_epochs=max_epochs,
            patience=patience,
            batch_size=batch_size,
            on_epoch=on_epoch,
        )

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f, m, s = self.predict_parts(X)
        return f + m, s

    def predict_parts(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the nominal plant's acceleration, the residual's mean, its spread) [..., 3] each; predict's mean
        is their first two summed."""
        X = np.asarray(X, dtype=float)
        f = self.nominal(X)
        if not self.base.fitted:
            return f, np.zeros_like(f), np.zeros_like(f)
        m, s = self.base.predict(X)
        return f, m * self.gain, s * self.gain

    def weights(self):
        """The residual's weights now (None before its first fit or for a base without them)."""
        take = getattr(self.base, "weights", None)
        return take() if take is not None and self.base.fitted else None

    def predict_at(self, theta, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` with the residual's weights ``theta`` (from :meth:`weights`)."""
        X = np.asarray(X, dtype=float)
        m, s = self.base.predict_at(theta, X)  # type: ignore[attr-defined]
        return self.nominal(X) + m * self.gain, s * self.gain

    def sample(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        f = self.nominal(X)
        if not self.base.fitted:
            return np.broadcast_to(f, (self.copies, *f.shape)).copy()
        return f[None] + self.gain * self.base.sample(X)

    def uncertainty(self, X: np.ndarray) -> np.ndarray:
        if not self.base.fitted:
            return np.zeros(len(X))
        if np.all(self.gain == 1.0):
            return self.base.uncertainty(X)
        return (self.base.predict(X)[1] * self.gain).mean(axis=1)

    def torch_forward(self, X: torch.Tensor) -> torch.Tensor:
        f = self.nominal(X)
        return f if not self.base.fitted else f + self.base.torch_forward(X) * torch.as_tensor(self.gain, dtype=X.dtype)

    def dense_params(self) -> DenseParams | None:
        """The residual's weights with the nominal plant beside them (the planners' fused rollout adds
        its accelerations); None before the residual's first fit (then ``torch_forward``)."""
        p = self.base.dense_params()
        g = self.gain
        return None if p is None else replace(p, y_mean=p.y_mean * g, y_std=p.y_std * g, nominal=self.plant)

    def set_anchor(self, decay: float, bias_decay: float = 0.0) -> None:
        self.base.set_anchor(decay, bias_decay)
