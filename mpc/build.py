"""Building a controller by name from its settings, reading what it is from its class.

``make_controller`` gives each registered controller the model its class declares (``model``): the
online-learned one, the simulator's truth (an oracle: the simulated vehicle and the scenario), the
calibrated nominal plant, or, for a baseline with no model of its own (PID, LQR), the nominal plant to
build its gains from: a practitioner's baseline never sees the simulated vehicle's parameters. Unset
weights come from the class (``default_error_scale``, ``default_rate_weight``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dynamics.plant.equations import Plant

from .base import CONTROLLERS, Controller, Limits, Weights
from .baselines import PID
from .mppi import SamplingMPC
from .predictors import LearnedPredictor, PlantPredictor


def resolved_error_scale(name: str, error_scale: Sequence[float] | None) -> tuple[float, float, float]:
    """The u, v, r error scales controller ``name`` runs with: ``error_scale``, else its class default."""
    scale = CONTROLLERS.get(name).default_error_scale if error_scale is None else error_scale
    out: tuple = tuple(float(s) for s in scale)
    if len(out) != 3:
        raise ValueError(f"error scale needs three values (u, v, r), got {list(scale)}")
    return out


def resolved_rate_weight(name: str, rate_weight: float | None) -> float:
    return float(CONTROLLERS.get(name).default_rate_weight if rate_weight is None else rate_weight)


def make_controller(
    name: str,
    nominal: Plant,
    model,
    limits: Limits,
    *,
    horizon: int,
    samples: int,
    beta: float,
    rate_weight: float | None,
    error_scale: Sequence[float] | None,
    propagation: str,
    seed: int,
    truth: Plant | None = None,
    scenario=None,
    pid_omega: float | None = None,
    pid_kd: float | None = None,
    sampling: dict | None = None,
) -> Controller:
    """Controller ``name``, given what its class says it may know: an oracle plans on ``truth`` (the
    simulated vehicle) under ``scenario``; a nominal-model MPC on ``nominal``, the calibrated plant; a
    learned one on ``model``; PID and LQR take their gains from ``nominal``. ``truth`` defaults to
    ``nominal`` (the simulated vehicle is the calibrated one)."""
    cls: Any = CONTROLLERS.get(name)  # a ControllerFacts class; constructors differ by kind
    if cls.model is None:
        if issubclass(cls, PID):
            gains = {k: v for k, v in (("omega", pid_omega), ("kd", pid_kd)) if v is not None}
            return cls(nominal, limits, **gains)
        return cls(nominal, limits)
    scale = resolved_error_scale(name, error_scale)
    w = Weights.from_scales(scale, rd=resolved_rate_weight(name, rate_weight), beta=beta)
    pred: LearnedPredictor | PlantPredictor
    if cls.model == "learned":
        if model is None:
            raise ValueError(f"controller {name!r} plans on a learned model; none was given")
        pred = LearnedPredictor(model, nominal.dt)
    elif cls.model == "truth":
        pred = PlantPredictor(nominal if truth is None else truth, scenario, truth=True)
    else:
        pred = PlantPredictor(nominal, None, truth=False)
    kw: dict[str, Any] = dict(horizon=horizon, weights=w, seed=seed)
    if issubclass(cls, SamplingMPC):
        kw.update(samples=samples, propagation=propagation, error_scale=np.asarray(scale, dtype=np.float32))
        # the sampling planner's own settings (sigma, temperature, noise_beta, iterations, qp_seed): the
        # ones its class takes, None meaning its default
        import inspect

        takes = {p for c in cls.__mro__ for p in inspect.signature(c.__init__).parameters if c is not object}
        kw.update({k: v for k, v in (sampling or {}).items() if v is not None and k in takes})
    return cls(pred, limits, **kw)
