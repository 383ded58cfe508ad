"""The online learner: a model, a selection strategy and a rehearsal buffer, fed one point at a time.

:class:`OnlineLearner` is the reusable core (the closed loop of ``auv track`` feeds it transitions);
:func:`run_stream` is the paper's replay protocol on top of it, and :func:`run_offline` its upper bound.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import metrics
from ..data import Dataset, make_split
from ..settings import check_fields, ge, lower, opt, within
from .buffers import Buffer, SelectionStrategy, online_strategies
from .engine import ENGINES
from .health import HealthAdjusted, HealthSettings, ThrusterHealth
from .models import UncertaintyModel, base_models

Progress = Callable[[int, int], None]  # (done, total)


@dataclass(frozen=True)
class Decision:
    """What the learner did with one incoming point."""

    uncertainty: float
    stored: bool
    slot: int | None
    retrained: bool


class OnlineLearner:
    """Keeps at most ``capacity`` points chosen by ``strategy`` and retrains ``model`` when one is stored.

    ``max_epochs`` optionally caps the epochs of each retrain (the closed loop's real-time budget).
    """

    def __init__(
        self,
        model: UncertaintyModel,
        strategy: SelectionStrategy,
        capacity: int,
        d_in: int,
        d_out: int,
        max_epochs: int | None = None,
        health: ThrusterHealth | None = None,
    ) -> None:
        self.model, self.strategy = model, strategy
        self.buffer = Buffer(capacity, d_in, d_out)
        self.max_epochs = max_epochs
        self.retrains = 0
        self.fitted = False
        # the thrusters' healths, fed by the same points (None: not estimated); the points stored carry the
        # speeds the healths give their commands, and the model seen through the healths is ``acting``
        self.health = health
        self.acting = model if health is None else HealthAdjusted(model, health)

    def _retrain(self) -> None:
        self.model.fit(self.buffer.X, self.buffer.Y, max_epochs=self.max_epochs)
        self.retrained()

    def retrained(self) -> None:
        """Bookkeeping after the model was fitted on the buffer."""
        self.fitted = True
        self.retrains += 1
        if self.strategy.needs_uncertainty:  # one batched prediction for the whole buffer
            self.buffer.set_uncertainty(self.model.uncertainty(self.buffer.X))

    def warm_start(self, X: np.ndarray, Y: np.ndarray) -> None:
        """Store the initial points X [B, d_in], Y [B, d_out] and train on them (not a stream step)."""
        for x, y in zip(X, Y):
            self.buffer.seen += 1
            self.buffer.put(self.buffer.size, x, y, arrival=self.buffer.seen - 1)
        self._retrain()
        self.retrains -= 1  # the initial fit is not a stream retrain

    def observe(self, x: np.ndarray, y: np.ndarray) -> Decision:
        """Offer one point x [d_in], y [d_out]: measure its uncertainty, ask the strategy, retrain if stored."""
        d = self.offer(x, y)
        if d.stored:
            self._retrain()
            return Decision(d.uncertainty, True, d.slot, True)
        return d

    def offer(self, x: np.ndarray, y: np.ndarray) -> Decision:
        """:meth:`observe` without the retrain (the point stored or not, its slot)."""
        buf = self.buffer
        buf.seen += 1
        if self.health is not None and self.fitted:
            # the healths first; the point is then what the thrusters delivered: its commands at the speeds
            # that give the thrust they gave (the model learns the vehicle, the healths what changed in it)
            self.health.update(x, y, self.model)
            x = np.concatenate([x[:3], self.health.speeds(x[3:])])
            if self.health.changing:  # a change the healths do not yet explain: the point is not learned from
                return Decision(float("nan"), False, None, False)
        weigh = getattr(self.model, "weigh", None)
        if weigh is not None and self.fitted:  # a model that learns from its own prediction of the point
            weigh(x, y)
        u = float(self.model.uncertainty(x[None, :])[0]) if self.fitted else float("nan")
        if not buf.full:
            slot: int | None = buf.size
        else:
            slot = self.strategy.select(buf, u)
        if slot is None:
            return Decision(u, False, None, False)
        buf.put(slot, x, y, arrival=buf.seen - 1, uncertainty=u)
        return Decision(u, True, slot, False)


# -- the paper's replay -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Stream:
    """The protocol's data: initial buffer [B, .], stream [T, .] (time order), test set [N_test, .]."""

    init_X: np.ndarray
    init_Y: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    test_X: np.ndarray
    test_Y: np.ndarray


SCALINGS = ("none", "minmax")


def scale_columns(data: Dataset, scaling: str = "none") -> Dataset:
    """The data in the units a run learns in: ``none`` keeps the file's (m/s, m/s^2, rad/s^2);
    ``minmax`` maps every column, targets included, to [0, 1] with the min and max over the whole file,
    as the paper's code did for its flipout runs (its flipout MSEs and t = 0.02 are in those units)."""
    if scaling == "none":
        return data
    if scaling != "minmax":
        raise ValueError(f"scaling must be one of {', '.join(SCALINGS)}, got {scaling!r}")

    def mm(a: np.ndarray) -> np.ndarray:
        lo, hi = a.min(0), a.max(0)
        return (a - lo) / np.where(hi > lo, hi - lo, 1.0)

    return Dataset(X=mm(data.X), Y=mm(data.Y), source=data.source)


def make_stream(
    data: Dataset,
    buffer: int = 100,
    split: str = "subsampled_sequential",
    limit: int | None = None,
    evaluate_on: str = "test",
    scaling: str = "none",
) -> Stream:
    """The first ``buffer`` training rows start the buffer; the rest of the training rows stream in.
    Metrics are computed on the test rows, or on the validation rows (``evaluate_on="val"``, for tuning),
    in the units of ``scaling`` (:func:`scale_columns`)."""
    if evaluate_on not in ("test", "val"):
        raise ValueError(f"evaluate_on must be 'test' or 'val', got {evaluate_on!r}")
    data = scale_columns(data, scaling)
    s = make_split(split, len(data))
    if len(s.train) <= buffer:
        raise ValueError(f"--buffer {buffer} leaves no stream: the training split has {len(s.train)} rows")
    tr = s.train
    stream = tr[buffer:] if limit is None else tr[buffer : buffer + int(limit)]
    return Stream(
        init_X=data.X[tr[:buffer]],
        init_Y=data.Y[tr[:buffer]],
        X=data.X[stream],
        Y=data.Y[stream],
        test_X=data.X[s.test if evaluate_on == "test" else s.val],
        test_Y=data.Y[s.test if evaluate_on == "test" else s.val],
    )


METRIC_COLUMNS = ("iteration", "mse", "r2", "cumulative_mse", "uncertainty", "stored")


@dataclass
class RunResult:
    """Per-iteration ``metrics`` (columns METRIC_COLUMNS, arrays [T]) and the ``summary`` dict."""

    metrics: dict[str, np.ndarray]
    summary: dict


def evaluate(model: UncertaintyModel, stream: Stream) -> tuple[float, float]:
    """(test MSE, test R²) of the mean prediction; NaN when the prediction is not finite."""
    pred = model.predict(stream.test_X)[0]
    if not np.all(np.isfinite(pred)):
        return float("nan"), float("nan")
    return metrics.mse(pred, stream.test_Y), metrics.r2(pred, stream.test_Y)


class Record:
    """One run's metrics as the stream goes: the test MSE and R² carried forward between retrains."""

    def __init__(self, learner: OnlineLearner, stream: Stream) -> None:
        self.learner, self.stream = learner, stream
        self.mse, self.r2 = evaluate(learner.model, stream)
        self.initial_mse = self.mse
        self.T = len(stream.X)
        self.out = {c: np.zeros(self.T) for c in METRIC_COLUMNS}
        self.cum = 0.0

    def add(self, i: int, d: Decision) -> None:
        """Point i was offered with decision ``d`` (and the model retrained when ``d.retrained``)."""
        if d.retrained:
            new_mse, new_r2 = evaluate(self.learner.model, self.stream)
            if np.isfinite(new_mse):  # a non-finite prediction keeps the last good metrics
                self.mse, self.r2 = new_mse, new_r2
        self.cum += self.mse
        out = self.out
        out["iteration"][i] = i + 1
        out["mse"][i], out["r2"][i], out["cumulative_mse"][i] = self.mse, self.r2, self.cum
        out["uncertainty"][i], out["stored"][i] = d.uncertainty, d.stored

    def result(self, wall_s: float) -> RunResult:
        out, T = self.out, self.T
        summary = {
            "min_mse": float(out["mse"].min()) if T else self.initial_mse,
            "mean_r2": float(out["r2"].mean()) if T else float("nan"),
            "cumulative_mse": self.cum,
            "dataset_use": float(out["stored"].mean()) if T else 0.0,
            "final_mse": self.mse,
            "retrains": self.learner.retrains,
            "wall_s": wall_s,
            "initial_mse": self.initial_mse,
            "iterations": T,
            "nan_rollbacks": self.learner.model.rollbacks,
        }
        return RunResult(metrics=out, summary=summary)


def run_stream(learner: OnlineLearner, stream: Stream, progress: Progress | None = None) -> RunResult:
    """Protocol steps 1-2: warm start, then one point at a time; metrics carried forward on skips."""
    t0 = time.perf_counter()
    learner.warm_start(stream.init_X, stream.init_Y)
    rec = Record(learner, stream)
    for i in range(rec.T):
        rec.add(i, learner.observe(stream.X[i], stream.Y[i]))
        if progress is not None:
            progress(i + 1, rec.T)
    return rec.result(time.perf_counter() - t0)


def run_offline(
    model: UncertaintyModel,
    stream: Stream,
    max_epochs: int,
    patience: int,
    batch_size: int | None = None,
    eval_every: int = 10,
    progress: Progress | None = None,
) -> RunResult:
    """Train once on every training point (initial buffer + stream); one metrics row per evaluated epoch."""
    t0 = time.perf_counter()
    X = np.concatenate([stream.init_X, stream.X])
    Y = np.concatenate([stream.init_Y, stream.Y])
    rows: list[tuple[int, float, float]] = []

    def on_epoch(k: int) -> None:
        if (k + 1) % eval_every == 0:
            rows.append((k + 1, *evaluate(model, stream)))
        if progress is not None:
            progress(k + 1, max_epochs)

    report = model.fit(X, Y, max_epochs=max_epochs, patience=patience, batch_size=batch_size, on_epoch=on_epoch)
    return offline_result(model, stream, rows, report, time.perf_counter() - t0, len(X))


def offline_result(model: UncertaintyModel, stream: Stream, rows: list, report, wall_s: float, n: int) -> RunResult:
    """The Offline bound's metrics and summary from its evaluations ``rows`` [(epoch, mse, r2)] during
    its one fit (``report``), with a last one after the final epoch."""
    epochs = int(report.epochs.max())
    if not rows or rows[-1][0] != epochs:
        rows.append((epochs, *evaluate(model, stream)))
    it = np.array([r[0] for r in rows], float)
    mse = np.array([r[1] for r in rows])
    r2 = np.array([r[2] for r in rows])
    out = {
        "iteration": it,
        "mse": mse,
        "r2": r2,
        "cumulative_mse": np.full(len(rows), np.nan),
        "uncertainty": np.full(len(rows), np.nan),
        "stored": np.ones(len(rows)),
    }
    summary = {
        # the final model's test MSE: the best checkpoint on the test set would be chosen on the test set
        "min_mse": float(mse[-1]),
        "best_checkpoint_mse": float(np.nanmin(mse)),
        "mean_r2": float(r2[-1]),
        "cumulative_mse": None,
        "dataset_use": 1.0,
        "final_mse": float(mse[-1]),
        "retrains": 1,
        "wall_s": wall_s,
        "epochs": epochs,
        "iterations": n,
        "nan_rollbacks": model.rollbacks,
    }
    return RunResult(metrics=out, summary=summary)


# -- building a learner --------------------------------------------------------------------------------
PRIORS = ("auto", "none", "dagon", "physics")


def _strategies() -> tuple[str, ...]:
    return online_strategies()


def _models() -> tuple[str, ...]:
    return base_models()


# The anchor of each prior by default (chosen on the benchmark's tune split, docs/benchmark.md): the
# physics residual is pulled toward zero (the calibrated plant; auto's residual too), the others are free
DEFAULT_ANCHOR = {"auto": 10.0, "none": 0.0, "dagon": 0.0, "physics": 10.0}


def default_anchor(prior: str) -> float:
    return DEFAULT_ANCHOR[prior]


@dataclass(frozen=True)
class LearnerSettings:
    """The online learner's own settings: which points it keeps, what it learns with, how long a retrain
    may run and on which engine (``auv track`` and ``auv estimate``: the table ``[learner]``)."""

    strategy: str = opt("fifo", "buffer selection strategy of the online-learned model", choices=_strategies)
    uq: str = opt("ensemble", "uncertainty model (of the residual, with a physics prior)", choices=_models)
    buffer: int = opt(100, "rehearsal buffer size", check=within(2, 1_000_000, why="points kept"))
    max_epochs: int = opt(20, "cap on epochs per retrain (the real-time budget)", check=ge(1))
    engine: str = opt(
        "auto",
        "training engine: auto (c where a C compiler builds it, else torch), c (one compiled call per fit) or "
        "torch (the reference)",
        choices=ENGINES,
    )
    repeat: int = opt(
        0,
        "a repeat of the run: another draw of the learner's initial weights, shuffles and strategy, the case "
        "(reference, noise, sensors) unchanged; 0 is the run itself",
        check=within(0, 1000, why="repeats"),
    )

    def __post_init__(self) -> None:
        lower(self, "strategy", "uq", "engine")
        check_fields(self)


def build_learner(
    settings: LearnerSettings,
    seed: int,
    prior: str = "none",
    data: str | None = None,
    train_rows: np.ndarray | None = None,
    anchor: float = 0.0,
    plant=None,
    evidence=None,
    health: HealthSettings | None = None,
) -> OnlineLearner:
    """An :class:`OnlineLearner` of ``settings`` on a fresh model with the presets of its strategy
    (``dynamics.learned.presets``). ``prior``: ``none`` (random weights), ``dagon`` (fitted first, 30
    epochs, on the real log's rows ``train_rows``, default the paper's train split; with ``anchor`` > 0
    later fits are anchored there), ``physics`` (the calibrated plant plus a residual learned online:
    ``dynamics.learned.physics``), ``auto`` (that model with its thruster map weighed between the file's
    and the buffer's by the stream's evidence: ``dynamics.learned.evidence``, with ``evidence`` its
    :class:`~dynamics.learned.evidence.EvidenceSettings`, None the defaults). ``health``: the thrusters'
    healths estimated beside the model (:mod:`dynamics.learned.health`; None: the defaults, on). ``plant``:
    the vehicle's model (a :class:`dynamics.plant.equations.Plant`; None: the calibrated Dagon): the physics prior's
    nominal plant, and its N thrusters give the
    inputs (u, v, r, n1..nN), d_in = 3 + N. The ``dagon`` prior is fitted on the log at ``data`` (the real
    Dagon log by default, or one written by ``auv ingest``): its thruster columns must be the vehicle's."""
    from .buffers import make_strategy
    from .models import ModelConfig, for_model, make_model
    from .presets import default_params, model_preset

    uq, strategy = settings.uq, settings.strategy
    if settings.repeat:  # another learner on the same case: its own seed, drawn from (seed, repeat)
        seed = int(np.random.SeedSequence([seed, settings.repeat, 11]).generate_state(1)[0] >> 1)
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    from ..plant.equations import Plant
    from ..plant.params import dagon

    plant = Plant(dagon()) if plant is None else plant
    d_in = 3 + plant.params.n_thrusters
    config = for_model(uq, ModelConfig(**{**model_preset(uq, strategy), "engine": settings.engine}))
    if prior in ("physics", "auto"):
        kw = {} if prior == "physics" else {"settings": evidence}
        model = make_model(
            "physics" if prior == "physics" else "evidence", d_in, 3, config, seed=seed, base=uq, plant=plant, **kw
        )
        # the first fit is pulled toward a zero output layer (the closed loop's MeasuredLearning then
        # re-anchors at that first fit: later fits are pulled toward it)
        model.set_anchor(anchor)
    else:
        model = make_model(uq, d_in, 3, config, seed=seed)
    strat = make_strategy(strategy, np.random.default_rng([seed, 6]), **default_params(uq, strategy))
    health = HealthSettings() if health is None else health
    tracker = None
    if health.enabled:  # the input map the healths scale: the model's own where it has one (its nominal plant's)
        inner: Any = model
        thrust_map = (lambda: inner.plant.thrust_map()) if prior in ("physics", "auto") else plant.thrust_map
        tracker = ThrusterHealth(plant, plant.dt, health, thrust_map)
    learner = OnlineLearner(model, strat, settings.buffer, d_in, 3, max_epochs=settings.max_epochs, health=tracker)
    if prior == "dagon":
        from ..data import load_dagon, subsampled_sequential

        d = load_dagon(data, n_thrusters=plant.params.n_thrusters)
        tr = subsampled_sequential(len(d)).train if train_rows is None else train_rows
        model.fit(d.X[tr], d.Y[tr], max_epochs=30)
        learner.fitted = True
        model.set_anchor(anchor)
    return learner
