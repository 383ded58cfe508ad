"""One run of ``auv estimate``: filters side by side on one sensor record, the model learned along it.

A record holds the truth nu [T, 3], the thruster inputs n [T, 3] (n_k held over step k) and the
measurements z [T, 3] (NaN where missing), at period dt. ``sim``: the calibrated plant driven by the
log-like sinusoidal inputs under the scenario. ``dagon``: the real log's recorded velocities as the
truth, the sensor model's noise and dropouts added to them, its thruster speeds as the inputs.

At each step every filter predicts under n_{k-1} and updates with z_k; then the learner gets the
transition of step k - 3 from the measurements (never from an estimate). The fixed-Q filters take
their Q from a grid search on a calibration record (another seed; ``estimation.tuning``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from dynamics import scenarios
from dynamics.plant import Plant
from dynamics.plant_params import PlantParams
from dynamics.sensors import Sensors
from dynamics.targets import MeasuredLearning
from estimation.estimators import NEEDS_MODEL, TUNED, EstimatorContext, make_estimator
from estimation.metrics import consistency, nees
from estimation.runner import Record, run_filters

from .learning import build_learner

SOURCES = ("sim", "dagon")
MODES = ("online", "pretrained")


@dataclass(frozen=True)
class EstimateConfig:
    source: str = "sim"
    scenario: str = "nominal"
    estimators: tuple[str, ...] = ("ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk")
    strategy: str = "reservoir"
    uq: str = "ensemble"
    model: str = "online"  # or "pretrained" (on the real log's first 60%, tested on the rest)
    dvl_dropouts: tuple[tuple[float, float], ...] | None = None  # None: three 20 s windows
    duration: float | None = None  # None: sim 600 s, dagon the whole log
    seed: int = 0
    data: str | None = None
    params: str | None = None
    buffer: int = 100
    max_epochs: int | None = 20
    calibration: float = 600.0  # seconds of the calibration record (the fixed-Q grid, the dropout scale)
    q_mode: str = "estimate"
    central_mean: bool = True  # the UKF's predicted mean from the central sigma point (estimation.ukf)
    warmup: float = 30.0  # seconds left out of the metrics

    def to_dict(self) -> dict:
        return asdict(self)


def default_dropouts(duration: float) -> tuple[tuple[float, float], ...]:
    """Three 20 s DVL dropouts at 30%, 55% and 80% of the run (shorter in a run under 200 s, so
    that they stay apart)."""
    length = min(20.0, round(duration / 10, 1))
    return tuple((round(f * duration, 1), length) for f in (0.3, 0.55, 0.8))


def calibration_dropouts(duration: float) -> tuple[tuple[float, float], ...]:
    """The calibration record's DVL dropouts: 20 s every 60 s from 60 s on (more dropouts than a
    test record has, so that the dropout scale is estimated from several)."""
    return tuple((float(s), 20.0) for s in np.arange(60.0, duration - 20.0 + 1e-9, 60.0)) or default_dropouts(duration)


def make_record(cfg: EstimateConfig, plant: Plant, seed: int, duration: float | None = None) -> Record:
    scen = scenarios.load(cfg.scenario)
    dt = plant.dt
    if cfg.source == "sim":
        from dynamics.simulate import make_inputs, simulate

        dur = duration or cfg.duration or 600.0
        spec = replace(scen.sensors, dvl_dropouts=cfg.dvl_dropouts if cfg.dvl_dropouts is not None else default_dropouts(dur))
        scen = replace(scen, sensors=spec)
        T = int(round(dur / dt)) + 1
        cmd = make_inputs("sinusoid", dt * np.arange(T), plant, seed).cmd
        log = simulate(plant, scen, cmd, dur, seed=seed)
        truth, n, z = log.nu, log.cmd, log.meas
    elif cfg.source == "dagon":
        from dynamics.data import load_dagon, sequential

        d = load_dagon(cfg.data)
        rows = np.arange(len(d)) if cfg.model == "online" else sequential(len(d), (0.6, 0.0)).test
        if duration or cfg.duration:
            rows = rows[: int(round((duration or cfg.duration) / dt)) + 1]
        dur = dt * (len(rows) - 1)
        spec = replace(scen.sensors, dvl_dropouts=cfg.dvl_dropouts if cfg.dvl_dropouts is not None else default_dropouts(dur))
        truth, n = d.X[rows, :3], d.X[rows, 3:]
        sens = Sensors(spec, dt, seed=seed)
        z = np.stack([sens.measure(nu, k) for k, nu in enumerate(truth)])
    else:
        raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {cfg.source!r}")
    T = len(truth)
    t = dt * np.arange(T)
    dropout = np.array([spec.in_dropout(x) for x in t])
    return Record(t, truth, n, z, dropout, dt)


def make_stream(cfg: EstimateConfig, seed: int) -> MeasuredLearning:
    train_rows = None
    prior = "none"
    if cfg.model == "pretrained":
        from dynamics.data import load_dagon, sequential

        prior = "dagon"
        train_rows = sequential(len(load_dagon(cfg.data)), (0.6, 0.0)).train
    learner = build_learner(cfg.uq, cfg.strategy, cfg.buffer, seed, cfg.max_epochs, prior, cfg.data, train_rows)
    return MeasuredLearning(learner, PlantParams.load(cfg.params).dt, warm=not learner.fitted)


def filter_context(cfg: EstimateConfig, plant: Plant, model, name: str, g=None, c=None) -> EstimatorContext:
    """The context of estimator ``name``: g [3] its fixed Q (the floor for ``ukf-learned-q``), c [3]
    the learned filter's dropout scale; None keeps the defaults."""
    kw: dict = {"q_mode": cfg.q_mode, "central_mean": cfg.central_mean}
    if g is not None:
        kw["floor_g" if name == "ukf-learned-q" else "g"] = g
    if c is not None and name == "ukf-learned-q":
        kw["dropout_inflation"] = c
    return EstimatorContext(dt=plant.dt, R=scenarios.load(cfg.scenario).sensors.R, model=model, plant=plant, **kw)


def run_estimate(cfg: EstimateConfig, progress: Callable[[int, int], None] | None = None) -> tuple[dict, dict]:
    """Returns (timeseries columns, summary)."""
    from estimation.tuning import G_GRID, tune_fixed_q

    plant = Plant(PlantParams.load(cfg.params))
    names = tuple(cfg.estimators)
    needs_model = any(n in NEEDS_MODEL for n in names)
    # the fixed Q (and the learned Q's floor and scale): a grid on a calibration record (seed + 1000,
    # a dropout every 60 s), the model learned along it too
    g: dict[str, np.ndarray] = {}
    tuned = [n for n in names if n in TUNED]
    if tuned:
        cal = make_record(replace(cfg, dvl_dropouts=calibration_dropouts(cfg.calibration)), plant, cfg.seed + 1000,
                          duration=cfg.calibration)
        cstream = make_stream(cfg, cfg.seed + 1000) if any(n in NEEDS_MODEL for n in tuned) else None

        def context(name, gg, c):
            return filter_context(cfg, plant, cstream.learner.model if cstream else None, name, gg, c)

        g = tune_fixed_q(cal, tuned, context, cstream, warmup=cfg.warmup)
    rec = make_record(cfg, plant, cfg.seed)
    stream = make_stream(cfg, cfg.seed) if needs_model else None
    model = stream.learner.model if stream else None
    filters = {n: make_estimator(n, filter_context(cfg, plant, model, n, g.get(n), g.get("dropout_inflation")))
               for n in names}
    res = run_filters(rec, filters, stream, progress)
    cols = {"t": rec.t, "dropout": rec.dropout.astype(int)}
    for j, a in enumerate("uvr"):
        cols[f"true_{a}"] = rec.truth[:, j]
        cols[f"z_{a}"] = rec.z[:, j]
    summary: dict = {"config": cfg.to_dict(), "tuned_g": {k: v.tolist() for k, v in g.items()}, "grid": list(G_GRID)}
    keep = rec.t >= cfg.warmup
    for n, r in res.items():
        for j, a in enumerate("uvr"):
            cols[f"{n}:{a}"] = r["x"][:, j]
            cols[f"{n}:std_{a}"] = np.sqrt(r["P"][:, j, j])
        cols[f"{n}:nees"] = nees(rec.truth, r["x"], r["P"])
        cols[f"{n}:nis"] = r["nis"]
        m = consistency(rec.truth, r["x"], r["P"], r["nis"], r["nz"], keep)
        m["repairs"] = int(filters[n].repairs)
        m["in_dropout"] = consistency(rec.truth, r["x"], r["P"], r["nis"], r["nz"], keep & rec.dropout)
        m["outside_dropout"] = consistency(rec.truth, r["x"], r["P"], r["nis"], r["nz"], keep & ~rec.dropout)
        summary[n] = m
    if stream is not None:
        summary["retrains"] = stream.learner.retrains
    return cols, summary
