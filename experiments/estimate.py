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


@dataclass
class Record:
    t: np.ndarray
    truth: np.ndarray
    n: np.ndarray
    z: np.ndarray
    dropout: np.ndarray  # [T] bool: inside a DVL dropout window
    dt: float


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


def run_filters(rec: Record, filters: dict[str, object], stream: MeasuredLearning | None,
                progress: Callable[[int, int], None] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Step every filter along the record (and the learner, if any) -> per filter x [T, 3],
    P [T, 3, 3], nis [T], nz [T]."""
    T = len(rec.t)
    out = {k: {"x": np.zeros((T, 3)), "P": np.zeros((T, 3, 3)), "nis": np.full(T, np.nan), "nz": np.zeros(T, int)}
           for k in filters}
    z0 = np.nan_to_num(rec.z[0])
    for f in filters.values():
        f.reset(z0, np.diag(np.where(np.isfinite(rec.z[0]), 4 * np.diag(f.ctx.R), 0.04)))
    for k in range(T):
        u = rec.n[k - 1] if k > 0 else np.zeros(3)
        for name, f in filters.items():
            x, P = (f.x.copy(), f.P.copy()) if k == 0 else f.step(u, rec.z[k])
            o = out[name]
            o["x"][k], o["P"][k], o["nis"][k], o["nz"][k] = x, P, getattr(f, "nis", np.nan), getattr(f, "nz", 0)
        if stream is not None:
            stream.push_measurement(rec.z[k])
            stream.push_command(rec.n[k])
        if progress is not None:
            progress(k + 1, T)
    return out


def make_stream(cfg: EstimateConfig, seed: int) -> MeasuredLearning:
    train_rows = None
    prior = "none"
    if cfg.model == "pretrained":
        from dynamics.data import load_dagon, sequential

        prior = "dagon"
        train_rows = sequential(len(load_dagon(cfg.data)), (0.6, 0.0)).train
    learner = build_learner(cfg.uq, cfg.strategy, cfg.buffer, seed, cfg.max_epochs, prior, cfg.data, train_rows)
    return MeasuredLearning(learner, PlantParams.load(cfg.params).dt, warm=not learner.fitted)


def tuned_kwargs(name: str, g: dict) -> dict:
    if name not in g:
        return {}
    if name == "ukf-learned-q":
        return {"floor_g": g[name], "dropout_inflation": g.get("dropout_inflation", np.ones(3))}
    return {"g": g[name]}


def run_estimate(cfg: EstimateConfig, progress: Callable[[int, int], None] | None = None) -> tuple[dict, dict]:
    """Returns (timeseries columns, summary)."""
    from estimation.tuning import G_GRID, tune_fixed_q

    plant = Plant(PlantParams.load(cfg.params))
    scen = scenarios.load(cfg.scenario)
    R = scen.sensors.R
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
            cm = cstream.learner.model if cstream else None
            if name == "ukf-learned-q":
                return EstimatorContext(dt=plant.dt, R=R, model=cm, plant=plant, q_mode=cfg.q_mode, dropout_inflation=c,
                                        central_mean=cfg.central_mean,
                                        **({} if gg is None else {"floor_g": gg}))
            return EstimatorContext(dt=plant.dt, R=R, model=cm, plant=plant, g=gg, central_mean=cfg.central_mean)

        g = tune_fixed_q(cal, tuned, context, cstream, warmup=cfg.warmup)
    rec = make_record(cfg, plant, cfg.seed)
    stream = make_stream(cfg, cfg.seed) if needs_model else None
    model = stream.learner.model if stream else None
    filters = {n: make_estimator(n, EstimatorContext(dt=plant.dt, R=R, model=model, plant=plant, q_mode=cfg.q_mode,
                                                     central_mean=cfg.central_mean,
                                                     **tuned_kwargs(n, g)))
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
