"""Uncertainty models behind one protocol: deep ensemble, MC dropout and a Flipout last layer.

Every model takes and returns arrays in the original units; inputs and targets are standardised
inside with statistics frozen at the first ``fit`` (so a warm-started model keeps meaning the same
function). ``fit`` is continual: the weights and Adam state carry over from one call to the next.

Shapes: X [N, d_in], Y [N, d_out]; ``predict`` -> (mean [N, d_out], std [N, d_out]);
``sample`` -> [S, N, d_out] (S = ensemble members or stochastic passes); ``uncertainty`` -> [N], the
mean over outputs of the predictive std (the paper's definition).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from ..registry import Registry
from . import engine as c_engine
from .nn import MLPStack, stack_from
from .training import FitReport, Trainer


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters; the defaults come from the paper's search space (see README, "Defaults")."""

    hidden: tuple[int, ...] = (32, 32)
    lr: float = 1e-3
    batch_size: int = 16
    patience: int = 3
    max_epochs: int = 100
    members: int = 10  # ensemble size E
    samples: int = 10  # stochastic passes for dropout / flipout prediction
    dropout: float = 0.2
    # standardise inputs and targets inside the model (False: learn in the data's own units, as the
    # paper's code did: its ensemble saw m/s and rad/s^2 as they are)
    standardise: bool = True
    # the training engine (dynamics/learned/engine.py): auto (C where it builds, else torch), c, torch
    engine: str = "auto"

    def __post_init__(self) -> None:
        checks = {
            # at most 15 hidden layers: the C engine's bound (MAXL), far beyond any search space here
            "hidden": 1 <= len(self.hidden) <= 15 and all(int(h) >= 1 for h in self.hidden),
            "lr": self.lr > 0 and np.isfinite(self.lr),
            "batch_size": self.batch_size >= 1,
            "patience": self.patience >= 1,
            "max_epochs": self.max_epochs >= 1,
            "members": self.members >= 2,
            "samples": self.samples >= 2,
            "dropout": 0.0 <= self.dropout < 1.0,
            "engine": self.engine in c_engine.ENGINES,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"model config: invalid {name} = {getattr(self, name)!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


@dataclass(frozen=True)
class DenseParams:
    """What the planners' fused rollout needs of a plain dense ReLU ensemble: its layers
    [(W [E, in, out], b [E, 1, out]), ...] (views of the live weights) and the standardisation of its
    inputs and targets (mean, std per column, original units)."""

    layers: list[tuple[torch.Tensor, torch.Tensor]]
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    # a physics-informed model: the plant whose nominal accelerations are added to the ensemble's
    nominal: Any = None
    # the thrusters' healths (``dynamics.learned.health.ThrusterHealth``): the commands are taken to the
    # speeds the model sees by its ``speeds`` before the layers (None: as they are)
    commands: Any = None


@runtime_checkable
class UncertaintyModel(Protocol):
    """What the online learner, the MPC and the UKF need from a learned model.

    Arrays in original units: X [N, d_in], Y [N, d_out]. ``copies`` predictions per input (members or
    stochastic passes); ``torch_forward`` the same function in torch for the planners (per-copy inputs
    [S, N, d_in] -> [S, N, d_out], differentiable); ``dense_params`` the weights for the fused rollout,
    or None where the model is not a plain dense ensemble; ``set_anchor`` pulls later fits toward the
    present weights (L2-SP).
    """

    config: ModelConfig

    @property
    def fitted(self) -> bool: ...

    @property
    def copies(self) -> int: ...

    @property
    def rollbacks(self) -> int: ...

    def fit(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        max_epochs: int | None = None,
        patience: int | None = None,
        batch_size: int | None = None,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport: ...

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def sample(self, X: np.ndarray) -> np.ndarray: ...

    def uncertainty(self, X: np.ndarray) -> np.ndarray: ...

    def torch_forward(self, X: torch.Tensor) -> torch.Tensor: ...

    def dense_params(self) -> DenseParams | None: ...

    def set_anchor(self, decay: float, bias_decay: float = 0.0) -> None: ...


MODELS: Registry[Callable[..., UncertaintyModel]] = Registry("uncertainty model", group="auv.models")


@dataclass
class Scaler:
    """Affine standardisation per column, fitted once."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, a: np.ndarray, floor: np.ndarray | None = None) -> Scaler:
        """Mean and std of the columns of ``a``; a std below ``floor`` (per column) is raised to it."""
        std = a.std(axis=0)
        if floor is not None:
            std = np.maximum(std, floor)
        return cls(mean=a.mean(axis=0), std=np.where(std > 1e-12, std, 1.0))


@dataclass
class _Stats:
    fits: int = 0
    epochs: int = 0  # sum over fits of the longest-training member's epochs
    rollbacks: int = 0


class _NetModel:
    """Shared machinery: scaling, the trainer, and prediction through the stack."""

    engines: tuple[str, ...] = ("c", "torch")  # the training engines that can train the model
    train_copies: int  # parameter copies trained together (E for the ensemble, 1 otherwise)
    # lower bounds on the scalers' std (inputs, targets), set before the first fit by a caller that knows
    # the physical scales: a first fit on a narrow buffer (a vehicle at rest) must not blow up the inputs
    scale_floor: tuple[np.ndarray, np.ndarray] | None = None

    def __init__(self, d_in: int, d_out: int, config: ModelConfig | None = None, seed: int = 0) -> None:
        self.config = config or ModelConfig()
        self.d_in, self.d_out = d_in, d_out
        self.gen = torch.Generator().manual_seed(int(seed))
        self.stack = self._make_stack()
        self.trainer = Trainer(self.stack, self.train_copies, self.gen, self.config.lr, self.config.engine)
        self.x_scaler: Scaler | None = None
        self.y_scaler: Scaler | None = None
        self._tscale: tuple[torch.Tensor, ...] | None = None  # the scalers as float32 tensors
        self.stats = _Stats()

    def _make_stack(self) -> MLPStack:
        raise NotImplementedError

    # -- training -------------------------------------------------------------------------------
    def fit(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        max_epochs: int | None = None,
        patience: int | None = None,
        batch_size: int | None = None,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        """Continue training on X [N, d_in], Y [N, d_out] (warm start). The keyword arguments
        override the config for this call; ``on_epoch(k)`` runs after epoch k."""
        xt, yt = self._training_data(X, Y)
        cfg = self.config
        report = self.trainer.fit(
            xt,
            yt,
            batch_size=cfg.batch_size if batch_size is None else int(batch_size),
            max_epochs=cfg.max_epochs if max_epochs is None else int(max_epochs),
            patience=cfg.patience if patience is None else int(patience),
            on_epoch=on_epoch,
        )
        self._count(report)
        return report

    def _training_data(self, X: np.ndarray, Y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """X [N, d_in], Y [N, d_out] checked and standardised (the first fit sets the scaling)."""
        X, Y = self._check(X, "X", self.d_in), self._check(Y, "Y", self.d_out)
        if len(X) != len(Y):
            raise ValueError(f"fit: X has {len(X)} rows but Y has {len(Y)}")
        if self.x_scaler is None:
            finite = np.isfinite(X).all(1) & np.isfinite(Y).all(1)
            if not finite.any():
                raise ValueError("fit: the first fit needs at least one finite row to set the scaling")
            if self.config.standardise:
                xf, yf = self.scale_floor if self.scale_floor is not None else (None, None)
                self.x_scaler, self.y_scaler = Scaler.fit(X[finite], xf), Scaler.fit(Y[finite], yf)
            else:  # the data's own units
                self.x_scaler = Scaler(np.zeros(self.d_in), np.ones(self.d_in))
                self.y_scaler = Scaler(np.zeros(self.d_out), np.ones(self.d_out))
        return self._xt(X), torch.as_tensor((Y - self._y.mean) / self._y.std, dtype=torch.float32)

    def _count(self, report: FitReport) -> None:
        self.stats.fits += 1
        self.stats.epochs += int(report.epochs.max())
        self.stats.rollbacks += report.rollbacks

    # -- prediction -----------------------------------------------------------------------------
    def _check(self, a: np.ndarray, name: str, width: int) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"{name} must have shape [N, {width}], got {list(a.shape)}")
        return a

    def _xt(self, X: np.ndarray) -> torch.Tensor:
        assert self.x_scaler is not None
        return torch.as_tensor((X - self.x_scaler.mean) / self.x_scaler.std, dtype=torch.float32)

    def _forward_std(self, xn: torch.Tensor) -> torch.Tensor:
        """Standardised inputs [N, d_in] -> standardised outputs of every copy [S, N, d_out]."""
        raise NotImplementedError

    # rows per forward pass (None: all at once). The ensemble's forward is deterministic, so its test
    # set of thousands of rows can go through in slices that stay in the cache; the stochastic models'
    # passes would draw their masks and weights differently sliced, so they keep one pass
    rows_per_pass: int | None = None

    def _copies(self, X: np.ndarray) -> torch.Tensor:
        if self.x_scaler is None:
            raise RuntimeError("the model has not been fitted yet")
        xn = self._xt(self._check(X, "X", self.d_in))
        step = self.rows_per_pass
        if step is None or len(xn) <= step:
            return self._forward_std(xn)
        # row by row the same arithmetic, twice as fast for 2,314 rows (activations [E, 512, 32] fit in L2)
        return torch.cat([self._forward_std(xn[i : i + step]) for i in range(0, len(xn), step)], dim=1)

    @property
    def _y(self) -> Scaler:
        if self.y_scaler is None:
            raise RuntimeError("the model has not been fitted yet")
        return self.y_scaler

    def sample(self, X: np.ndarray) -> np.ndarray:
        """Predictions of each member / stochastic pass in original units: [S, N, d_out]."""
        with torch.inference_mode():
            out = self._copies(X).double().numpy()
        return out * self._y.std + self._y.mean

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean [N, d_out], std [N, d_out]) over the members / passes (population std), original units."""
        if self.trainer.engine == "c":  # one call of the C engine
            if self.x_scaler is None:
                raise RuntimeError("the model has not been fitted yet")
            xn = (self._check(X, "X", self.d_in) - self.x_scaler.mean) / self.x_scaler.std
            dims = [self.d_in, *self.stack.spec.hidden, self.d_out]
            mean32, std32 = c_engine.predict(dims, self.train_copies, self.trainer.theta, xn)
            return mean32 * self._y.std + self._y.mean, std32 * self._y.std
        with torch.inference_mode():
            out = self._copies(X)
            # (torch.std_mean over the leading axis is ~30x slower for a test set of thousands of rows)
            mean = out.mean(dim=0)
            std = (out - mean).square_().mean(dim=0).sqrt_()
        return (
            mean.double().numpy() * self._y.std + self._y.mean,
            std.double().numpy() * self._y.std,
        )

    def uncertainty(self, X: np.ndarray) -> np.ndarray:
        """Mean over the outputs of the predictive std: [N]."""
        return self.predict(X)[1].mean(axis=1)

    def weights(self) -> torch.Tensor:
        """A copy of the present weights, for :meth:`predict_at` later (the scaling is frozen at the first fit)."""
        return self.trainer.theta.clone()

    def predict_at(self, theta: torch.Tensor, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` with the weights ``theta`` (from :meth:`weights`); the present weights are kept."""
        live = self.trainer.theta
        saved = live.clone()
        live.copy_(theta)
        try:
            return self.predict(X)
        finally:
            live.copy_(saved)

    @property
    def fitted(self) -> bool:
        """Whether a first fit has set the scaling (before it the model cannot predict)."""
        return self.x_scaler is not None

    @property
    def rollbacks(self) -> int:
        return self.trainer.rollbacks

    def set_anchor(self, decay: float, bias_decay: float = 0.0) -> None:
        """Pull every later fit toward the present weights (``Trainer.set_anchor``; 0 removes it)."""
        self.trainer.set_anchor(decay, bias_decay)

    def dense_params(self) -> DenseParams | None:
        """The weights for the fused rollout: only a fitted ensemble of plain dense ReLU layers."""
        return None

    @property
    def copies(self) -> int:
        """Predictions per input: members of the ensemble, stochastic passes otherwise."""
        return self.train_copies if self.train_copies > 1 else self.config.samples

    def torch_forward(self, X: torch.Tensor) -> torch.Tensor:
        """Per-copy inputs X [S, N, d_in] (float32, original units; S = ``copies``, each member may see
        its own inputs) -> outputs [S, N, d_out] in original units. Differentiable in X; the planners
        call it inside ``torch.inference_mode`` or with autograd for Jacobians."""
        if self.x_scaler is None or self.y_scaler is None:
            raise RuntimeError("the model has not been fitted yet")
        if self._tscale is None:  # the scaling is frozen at the first fit: converted once
            f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
            self._tscale = (f(self.x_scaler.mean), f(self.x_scaler.std), f(self.y_scaler.mean), f(self.y_scaler.std))
        xm, xs, ym, ys = self._tscale
        y = self.stack.forward(self.trainer.params, (X - xm) / xs, self.gen)[0]
        return y * ys + ym


@MODELS.register("ensemble")
class EnsembleModel(_NetModel):
    """E independent MLPs (own initialisation, own shuffling), trained in one vectorised pass."""

    rows_per_pass = 512

    def __init__(self, d_in: int, d_out: int, config: ModelConfig | None = None, seed: int = 0) -> None:
        self.train_copies = (config or ModelConfig()).members
        super().__init__(d_in, d_out, config, seed)

    def _make_stack(self) -> MLPStack:
        return stack_from(self.d_in, self.d_out, self.config.hidden)

    def _forward_std(self, xn: torch.Tensor) -> torch.Tensor:
        x = xn.unsqueeze(0).expand(self.train_copies, -1, -1)
        return self.stack.forward(self.trainer.params, x, self.gen)[0]

    def dense_params(self) -> DenseParams | None:
        if self.x_scaler is None or self.y_scaler is None or not self.stack.dense:
            return None
        return DenseParams(
            [(p[0], p[1]) for p in self.trainer.params],
            self.x_scaler.mean,
            self.x_scaler.std,
            self.y_scaler.mean,
            self.y_scaler.std,
        )


class _SingleNet(_NetModel):
    """One network whose prediction is ``samples`` stochastic passes, batched as copies."""

    engines = ("torch",)  # the C engine trains plain dense stacks only
    train_copies = 1

    def _forward_std(self, xn: torch.Tensor) -> torch.Tensor:
        x = xn.unsqueeze(0).expand(self.config.samples, -1, -1)
        return self.stack.forward(self.trainer.params, x, self.gen)[0]


@MODELS.register("dropout")
class DropoutModel(_SingleNet):
    """Monte Carlo dropout (rate ``config.dropout`` after every hidden layer, kept at prediction)."""

    def _make_stack(self) -> MLPStack:
        return stack_from(self.d_in, self.d_out, self.config.hidden, dropout=self.config.dropout)


@MODELS.register("flipout")
class FlipoutModel(_SingleNet):
    """Deterministic hidden layers and a Flipout variational last layer; KL weight 1/(batches per epoch)."""

    def _make_stack(self) -> MLPStack:
        return stack_from(self.d_in, self.d_out, self.config.hidden, flipout=True)


def for_model(name: str, config: ModelConfig) -> ModelConfig:
    """``config`` with the engine that trains the model ``name`` (``ensemble``, ``dropout``,
    ``flipout``): a run asked to train on C trains dropout and flipout on torch, and says so in its
    record."""
    engines = getattr(MODELS.get(name), "engines", ("c", "torch"))
    return config if config.engine in ("auto", *engines) else replace(config, engine="torch")


def base_models() -> tuple[str, ...]:
    """The plain uncertainty models (the physics and evidence models wrap them: ``wraps_base`` on their
    classes; the package's ``__init__`` registers both)."""
    return tuple(n for n in MODELS.names() if not getattr(MODELS.get(n), "wraps_base", False))


def make_model(
    name: str, d_in: int, d_out: int, config: ModelConfig | None = None, seed: int = 0, **kw
) -> UncertaintyModel:
    """Build a registered model by name (``ensemble``, ``dropout``, ``flipout``, ``physics`` with
    ``base=`` one of the others); ``kw`` goes to the model's constructor."""
    return MODELS.create(name, d_in, d_out, config, seed, **kw)
