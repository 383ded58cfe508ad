"""The online-learned model of a run: model, strategy and learner from the paper's presets, with
an optional prior pretrained on the real log's train split."""

from __future__ import annotations

import numpy as np

from dynamics.buffers import make_strategy
from dynamics.models import ModelConfig, make_model
from dynamics.online import OnlineLearner

from .paper import default_params, model_preset

PRIORS = ("none", "dagon")


def build_learner(uq: str, strategy: str, buffer: int, seed: int, max_epochs: int | None = 20,
                  prior: str = "none", data: str | None = None, train_rows: np.ndarray | None = None,
                  anchor: float = 0.0) -> OnlineLearner:
    """An :class:`OnlineLearner` on a fresh ``uq`` model; ``prior="dagon"`` fits it first (30 epochs)
    on the real log's rows ``train_rows`` (default: the paper's train split)."""
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    model = make_model(uq, 6, 3, ModelConfig(**model_preset(uq, strategy)), seed=seed)
    strat = make_strategy(strategy, np.random.default_rng([seed, 6]), **default_params(uq, strategy))
    learner = OnlineLearner(model, strat, buffer, 6, 3, max_epochs=max_epochs)
    if prior == "dagon":
        from dynamics.data import load_dagon, subsampled_sequential

        d = load_dagon(data)
        tr = subsampled_sequential(len(d)).train if train_rows is None else train_rows
        model.fit(d.X[tr], d.Y[tr], max_epochs=30)
        learner.fitted = True
        model.trainer.set_anchor(anchor)
    return learner
