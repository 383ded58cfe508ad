"""Building a controller by name from its settings, reading what it is from its class.

``make_controller`` gives each registered controller the model its class declares (``model``): the
online-learned one, the simulator's truth (an oracle: the simulated vehicle and the scenario), the
calibrated nominal plant, or, for a baseline with no model of its own (PID, LQR), the nominal plant to
build its gains from: a practitioner's baseline never sees the simulated vehicle's parameters. Its
settings are an instance of the class's ``Settings`` (default: their defaults).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from dynamics.plant.equations import Plant

from .base import CONTROLLERS, Controller, Limits, speed_envelope, thrust_accel
from .predictors import LearnedPredictor, PlantPredictor


def make_controller(
    name: str,
    nominal: Plant,
    model,
    limits: Limits,
    settings=None,
    *,
    seed: int = 0,
    truth: Plant | None = None,
    scenario=None,
) -> Controller:
    """Controller ``name`` with ``settings`` (its class's ``Settings``), given what its class says it
    may know: an oracle plans on ``truth`` (the simulated vehicle) under ``scenario``; a nominal-model
    MPC on ``nominal``, the calibrated plant; a learned one on ``model``; PID and LQR take their gains
    from ``nominal``. ``truth`` defaults to ``nominal`` (the simulated vehicle is the calibrated one).
    An oracle's speed envelope and thrust accelerations (``limits.speeds``, ``limits.accel``: its soft
    state bound, its disturbance bound) are the truth's, where ``limits`` carries a vehicle's; the
    thruster limits stay ``limits``'."""
    cls: Any = CONTROLLERS.get(name)  # a ControllerFacts class; constructors differ by kind
    if settings is not None and (cls.Settings is None or not isinstance(settings, cls.Settings)):
        raise TypeError(f"controller {name!r} takes {cls.Settings}, not {type(settings).__name__}")
    if cls.model is None:
        return cls(nominal, limits) if cls.Settings is None else cls(nominal, limits, settings)
    pred: LearnedPredictor | PlantPredictor
    if cls.model == "learned":
        if model is None:
            raise ValueError(f"controller {name!r} plans on a learned model; none was given")
        pred = LearnedPredictor(model, nominal.dt)
    elif cls.model == "truth":
        pred = PlantPredictor(nominal if truth is None else truth, scenario, truth=True)
        if truth is not None and truth is not nominal and limits.speeds is not None:
            limits = replace(limits, speeds=speed_envelope(truth), accel=thrust_accel(truth))
    else:
        pred = PlantPredictor(nominal, None, truth=False)
    return cls(pred, limits, settings, seed=seed)
