"""One run of ``auv estimate``: filters side by side on one sensor record, the model learned along it.

A record holds the truth nu [T, 3], the thruster inputs n [T, N] (n_k held over step k) and the
measurements z [T, 3] (NaN where missing), at period dt. ``sim``: the simulated vehicle (``--params``,
else ``--vehicle``) driven by the log-like sinusoidal inputs under the scenario; ukf-physics and the
physics model predict with ``--vehicle``. ``dagon``: the real log's recorded velocities as the
truth, the sensor model's noise and dropouts added to them, its thruster speeds as the inputs.

At each step every filter predicts under n_{k-1} and updates with z_k; then the learner gets the
transition of step k - 3 from the measurements (never from an estimate). The fixed-Q filters take
their Q from a grid search on a calibration record (another seed; ``estimation.tuning``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from dynamics.learned.evidence import EvidenceSettings, prior_weight_summary
from dynamics.learned.health import HealthSettings
from dynamics.learned.online import LearnerSettings, build_learner
from dynamics.learned.targets import MeasuredLearning
from dynamics.plant import scenarios
from dynamics.plant.equations import Plant
from dynamics.plant.params import PlantParams, check_vehicle, load_vehicle, vehicle_names
from dynamics.plant.scaling import accel_ratio, vehicle_accel
from dynamics.plant.sensors import Sensors, for_vehicle
from dynamics.rosio import FORMATS
from dynamics.settings import lower, table
from estimation.estimators import ESTIMATORS, EstimatorContext, UKFSettings, make_estimator
from estimation.metrics import consistency, nees
from estimation.runner import Record, run_filters

from .config import ConfigError, Seed, check_fields, ge, gt, opt, within

# of a seed's summary.json; a summary of another schema is not reused (3: the learner's and filters' tables; 4: the
# vehicle in the run's config; 5: the residual's shrink and the dropout coverage target; 6: the [evidence] table and
# --model auto's prior weights; 7: the DVL dropout windows used, dvl_dropouts)
SCHEMA = 7
SOURCES = ("sim", "log", "dagon")  # dagon: the former name of log (the real Dagon log is the default --data)
MODES = ("online", "pretrained", "physics", "auto")
# --model's name of each of auv track's --prior values (none: learned from random weights; dagon: --prior log)
MODE_OF_PRIOR = {"none": "online", "dagon": "pretrained", "log": "pretrained", "physics": "physics", "auto": "auto"}


def _track_prior() -> str:
    """auv track's default --prior (TrackConfig's declaration), which is --model's default here too."""
    from dataclasses import fields

    from .closed_loop import TrackConfig

    return next(f.default for f in fields(TrackConfig) if f.name == "prior")  # type: ignore[return-value]


DEFAULT_MODEL = MODE_OF_PRIOR[_track_prior()]

# the default DVL dropouts (default_dropouts): their length in seconds (a DVL's outage, as long on any
# vehicle: not a count of control periods) and where in the run they start
DROPOUT_LENGTH = 20.0
DROPOUT_AT = (0.3, 0.55, 0.8)


def parse_dropouts(text: str | None) -> tuple[tuple[float, float], ...] | None:
    """'START:LENGTH,...' -> ((start, length), ...); 'none' -> (); None -> None (the default)."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    out = []
    for item in text.split(","):
        try:
            a, b = (float(x) for x in item.split(":"))
        except ValueError:
            raise ValueError(f"expected START:LENGTH[,...] in seconds, got {item!r}") from None
        if not (a >= 0 and b > 0):
            raise ValueError(f"need START >= 0 and LENGTH > 0, got {item!r}")
        out.append((a, b))
    return tuple(out)


@dataclass(frozen=True)
class EstimateConfig:
    """The settings of ``auv estimate``; one run per seed (:meth:`run_config`)."""

    source: str = opt(
        "sim",
        "sim: the vehicle's plant; log: a log's velocities as the truth (--data: the real Dagon log by default, or "
        "one written by auv ingest; dagon is the same)",
        choices=SOURCES,
    )
    scenario: str = opt("nominal", "preset or TOML (sim: plant faults; both: sensor settings)")
    estimator: tuple[str, ...] = opt(
        ("ukf-learned-q", "ukf-fixed-q", "ukf-physics", "random-walk"),
        "estimators side by side",
        choices=lambda: [n for n in ESTIMATORS.names() if not ESTIMATORS.get(n).needs_truth],
    )
    model: str = opt(
        DEFAULT_MODEL,
        "the model (by default auv track's default --prior): online: learned along the record from random "
        "weights; physics: the calibrated plant plus a residual learned along the record; auto: that model with "
        "its thruster map weighed between the vehicle file's and one fitted on the buffer, by how well each "
        "predicted the points no fit had seen (docs/evidence.md); pretrained: on the real log's first 60% (dagon: "
        "tested on the rest)",
        choices=MODES,
    )
    dvl_dropout: str | None = opt(
        None,
        "START:LENGTH[,...] in s (default: the scenario's, else three at "
        f"{', '.join(f'{100 * f:g}%' for f in DROPOUT_AT)} of the run, {DROPOUT_LENGTH:g} s each, or a tenth of the "
        f"run if that is shorter (under {10 * DROPOUT_LENGTH:g} s, so that they stay apart: said when so); 'none')",
        metavar="WINDOWS",
    )
    duration: float | None = opt(None, "seconds (default: sim 600, dagon the whole log)", check=gt(0))
    calibration: float = opt(600.0, "seconds of the calibration record (the Q grid and the dropout scale)", check=gt(0))
    dropout_coverage: float = opt(
        0.99,
        "the calibration's target: the learned filter's dropout scale is the smallest whose 2-sigma band covers the "
        "truth on this share of the calibration record's dropout steps",
        check=within(0.5, 0.999, why="a share of steps"),
        metavar="SHARE",
    )
    seed: tuple[Seed, ...] = opt((0,), "one seed or a comma list")
    data: str | None = opt(
        None,
        "the log for --source log and --model pretrained: the real Dagon log by default ($AUV_DAGON_CSV), or one "
        "written by auv ingest",
        metavar="CSV",
    )
    vehicle: str = opt(
        "dagon",
        f"the vehicle: a shipped one ({', '.join(vehicle_names())}) or a vehicle file: ukf-physics's and the physics "
        "model's plant, and the simulated vehicle unless --params",
        metavar="FILE|NAME",
    )
    params: str | None = opt(
        None, "the simulated vehicle: a variant of --vehicle or a parameter file (default: --vehicle)", metavar="FILE"
    )
    eval_from: float = opt(
        30.0,
        "seconds of the record left out of the metrics: the metrics are over t >= SECONDS (on a log, e.g. the "
        "last 40% after a calibration on the first 60%)",
        check=ge(0),
        metavar="SECONDS",
    )
    learner: LearnerSettings = table(lambda: LearnerSettings(strategy="reservoir"), "the online learner")
    evidence: EvidenceSettings = table(EvidenceSettings, "the weighing of the file's thruster map of --model auto")
    health: HealthSettings = table(HealthSettings, "each thruster's effectiveness, estimated online (docs/health.md)")
    # the central image by default here (auv track's filter: the weighted mean); the physics model's residual
    # weighed by its members' agreement (k = 1, chosen on the estimation tune cases: docs/estimation.md; auv
    # track's filter keeps the residual as it is, the closed loop's defaults were chosen with it)
    ukf: UKFSettings = table(lambda: UKFSettings(ut_mean=False, residual_shrink=1.0), "the filters")
    out: str = opt("runs/estimate", "output folder", run=False)
    format: str = opt(
        "csv",
        "mcap: also a ROS 2 bag (MCAP) of each seed's time series, timeseries/ beside timeseries.csv "
        "(docs/estimation.md)",
        choices=FORMATS,
        run=False,
    )
    force: bool = opt(False, "redo finished seeds", run=False)
    no_progress: bool = opt(False, "no progress bars", run=False)

    def __post_init__(self) -> None:
        lower(self, "estimator", "source", "model")
        check_fields(self)
        if self.source == "dagon":
            object.__setattr__(self, "source", "log")
        if not self.estimator:
            raise ConfigError("estimator", "expected at least one estimator")
        if not self.seed:
            raise ConfigError("seed", "expected at least one seed")
        n_thrusters = check_vehicle(self.vehicle, self.params)
        try:
            scen = scenarios.load(self.scenario)
            scen.check_thrusters(n_thrusters)
            if self.duration:
                scen.validate(self.duration)
        except ValueError as exc:
            raise ConfigError("scenario", str(exc)) from None
        try:
            drop = parse_dropouts(self.dvl_dropout)
        except ValueError as exc:
            raise ConfigError("dvl_dropout", str(exc)) from None
        if drop is None and scen.sensors.dvl_dropouts:
            drop = tuple(scen.sensors.dvl_dropouts)  # the scenario's own windows
        horizon = self.duration or (600.0 if self.source == "sim" else None)
        if horizon and self.eval_from >= horizon:
            raise ConfigError("eval_from", f"must be below the run's {horizon:g} s (got {self.eval_from:g})")
        if drop and horizon:
            for a, _ in drop:
                if a >= horizon:
                    raise ConfigError(
                        "dvl_dropout", f"a window starts at {a:g} s, beyond the run's {horizon:g} s (--duration)"
                    )
        object.__setattr__(self, "_dropouts", drop)
        if self.source == "log" or self.model == "pretrained":
            from dynamics.data import DataError, header_thrusters, resolve_path

            try:
                object.__setattr__(self, "data", str(resolve_path(self.data)))
                n_log = header_thrusters(self.data)
            except DataError as exc:
                raise ConfigError("data", str(exc)) from None
            if n_log != n_thrusters:
                raise ConfigError(
                    "data", f"{self.data}: the log has {n_log} thruster columns, the vehicle {n_thrusters} (--vehicle)"
                )

    @property
    def estimators(self) -> tuple[str, ...]:
        return self.estimator

    @property
    def dvl_dropouts(self) -> tuple[tuple[float, float], ...] | None:
        """The DVL dropout windows ((start, length), ...); None: the default three."""
        return self._dropouts  # type: ignore[attr-defined]

    def run_config(self, seed: int) -> RunConfig:
        return RunConfig(
            source=self.source,
            scenario=self.scenario,
            estimators=self.estimator,
            model=self.model,
            dvl_dropouts=self.dvl_dropouts,
            duration=self.duration,
            seed=seed,
            data=self.data,
            vehicle=self.vehicle,
            params=self.params,
            calibration=self.calibration,
            dropout_coverage=self.dropout_coverage,
            warmup=self.eval_from,
            learner=self.learner,
            evidence=self.evidence,
            health=self.health,
            ukf=self.ukf,
        )


@dataclass(frozen=True)
class RunConfig:
    """One seed of ``auv estimate`` (what its summary records as its config)."""

    source: str
    scenario: str
    estimators: tuple[str, ...]
    model: str
    dvl_dropouts: tuple[tuple[float, float], ...] | None
    duration: float | None
    seed: int
    data: str | None
    vehicle: str
    params: str | None
    calibration: float
    dropout_coverage: float
    warmup: float
    learner: LearnerSettings
    evidence: EvidenceSettings
    health: HealthSettings
    ukf: UKFSettings

    def to_dict(self) -> dict:
        return asdict(self)


def default_dropouts(duration: float) -> tuple[tuple[float, float], ...]:
    """Three DVL dropouts of DROPOUT_LENGTH (20 s) at DROPOUT_AT (30%, 55% and 80%) of the run, each a
    tenth of the run instead in a run under 10 DROPOUT_LENGTH (200 s), so that they stay apart."""
    length = min(DROPOUT_LENGTH, round(duration / 10, 1))
    return tuple((round(f * duration, 1), length) for f in DROPOUT_AT)


def shortened_dropouts_note(windows) -> str | None:
    """The line ``auv estimate`` prints when the default dropouts are shorter than DROPOUT_LENGTH (a
    run under 10 DROPOUT_LENGTH); None when they are not."""
    if not windows or min(b for _, b in windows) >= DROPOUT_LENGTH:
        return None
    length = min(b for _, b in windows)
    at = ", ".join(f"{a:g}" for a, _ in windows)
    return (
        f"DVL dropouts: {length:g} s at {at} s (a tenth of the run: the default's {DROPOUT_LENGTH:g} s only in a run "
        f"of {10 * DROPOUT_LENGTH:g} s or more; --dvl-dropout sets them)"
    )


def calibration_dropouts(duration: float) -> tuple[tuple[float, float], ...]:
    """The calibration record's DVL dropouts: 20 s every 60 s from 60 s on (more dropouts than a
    test record has, so that the dropout scale is estimated from several)."""
    return tuple((float(s), 20.0) for s in np.arange(60.0, duration - 20.0 + 1e-9, 60.0)) or default_dropouts(duration)


def make_record(cfg: RunConfig, plant: Plant, seed: int, duration: float | None = None) -> Record:
    scen = vehicle_scenario(cfg)
    dt = plant.dt
    stamp: np.ndarray | None = None  # the recording's clock: a log's only
    if cfg.source == "sim":
        from dynamics.plant.simulate import make_inputs, simulate

        dur = duration or cfg.duration or 600.0
        spec = replace(
            scen.sensors, dvl_dropouts=cfg.dvl_dropouts if cfg.dvl_dropouts is not None else default_dropouts(dur)
        )
        scen = replace(scen, sensors=spec)
        T = int(round(dur / dt)) + 1
        cmd = make_inputs("sinusoid", dt * np.arange(T), plant, seed).cmd
        log = simulate(plant, scen, cmd, dur, seed=seed)
        truth, n, z = log.nu, log.cmd, log.meas
    elif cfg.source == "log":
        from dynamics.data import load_dagon, sequential

        d = load_dagon(cfg.data, n_thrusters=plant.params.n_thrusters)
        rows = np.arange(len(d)) if cfg.model != "pretrained" else sequential(len(d), (0.6, 0.0)).test
        span = duration or cfg.duration
        if span:
            rows = rows[: int(round(span / dt)) + 1]
        dur = dt * (len(rows) - 1)
        spec = replace(
            scen.sensors, dvl_dropouts=cfg.dvl_dropouts if cfg.dvl_dropouts is not None else default_dropouts(dur)
        )
        truth, n = d.X[rows, :3], d.X[rows, 3:]
        stamp = log_clock(cfg.data, len(d), dt)[rows]
        sens = Sensors(spec, dt, seed=seed)
        z = np.stack([sens.measure(nu, k) for k, nu in enumerate(truth)])
    else:
        raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {cfg.source!r}")
    T = len(truth)
    t = dt * np.arange(T)
    dropout = np.array([spec.in_dropout(x) for x in t])
    return Record(t, truth, n, z, dropout, dt, tuple(spec.dvl_dropouts), stamp)


def log_clock(path, n: int, dt: float) -> np.ndarray:
    """[n] a log's clock at each row [s since the epoch]: its preamble's t0 plus its t column (across its
    gaps), or rows dt apart from t0 where it has no t column."""
    from dynamics.data import DataError, load_csv, time_origin

    try:
        t = load_csv(path, ("t",))["t"]
    except DataError:
        t = dt * np.arange(n)
    return time_origin(path) + t


def make_stream(cfg: RunConfig, seed: int, plant: Plant | None = None) -> MeasuredLearning:
    """The learner along a record; ``plant`` the vehicle's model (the physics prior's; None: --vehicle's)."""
    plant = Plant(load_vehicle(cfg.vehicle)) if plant is None else plant
    train_rows = None
    prior = cfg.model if cfg.model in ("physics", "auto") else "none"
    if cfg.model == "pretrained":
        from dynamics.data import load_dagon, sequential

        prior = "dagon"
        train_rows = sequential(len(load_dagon(cfg.data)), (0.6, 0.0)).train
    # no anchor, with the physics prior too: in the filter the residual's own spread is the process noise, and
    # an anchored residual (the closed loop's default) covered the truth in the log's DVL dropouts on 86-89%
    # of the steps instead of 97-98% (docs/estimation.md)
    learner = build_learner(
        cfg.learner, seed, prior, cfg.data, train_rows, plant=plant, evidence=cfg.evidence, health=cfg.health
    )
    return MeasuredLearning(learner, plant.dt, warm=not learner.fitted)


def filter_context(cfg: RunConfig, plant: Plant, model, name: str, g=None, c=None) -> EstimatorContext:
    """The context of estimator ``name``: g [3] its fixed Q (the floor for ``ukf-learned-q``), c [3]
    the learned filter's dropout scale; None keeps the defaults."""
    kw: dict = {}
    if g is not None:
        kw["floor_g" if name == "ukf-learned-q" else "g"] = g
    if c is not None and name == "ukf-learned-q":
        kw["dropout_inflation"] = c
    return cfg.ukf.context(plant.dt, vehicle_scenario(cfg).sensors.R, model, plant, **kw)


def vehicle_scenario(cfg: RunConfig):
    """The run's scenario, its sensors on --vehicle (the vehicle file's [sensors] where the scenario sets none)."""
    scen = scenarios.load(cfg.scenario)
    return replace(scen, sensors=for_vehicle(scen.sensors, load_vehicle(cfg.vehicle)))


def run_estimate(cfg: RunConfig, progress: Callable[[int, int], None] | None = None) -> tuple[dict, dict]:
    """Returns (timeseries columns, summary)."""
    from estimation.tuning import grid_for, tune_fixed_q

    truth = Plant(PlantParams.load(cfg.params, vehicle=cfg.vehicle))  # the simulated vehicle
    plant = Plant(load_vehicle(cfg.vehicle))  # the vehicle's model: ukf-physics, the physics prior
    names = tuple(cfg.estimators)
    needs_model = any(ESTIMATORS.get(n).needs_model for n in names)
    # the fixed Q (and the learned Q's floor and scale): a grid on a calibration record (seed + 1000,
    # a dropout every 60 s), the model learned along it too
    g: dict[str, np.ndarray] = {}
    tuned = [n for n in names if ESTIMATORS.get(n).tuned]
    grid = grid_for(accel_ratio(vehicle_accel(plant)))  # Dagon's, reaching up by the vehicle's thrust (Dagon: G_GRID)
    if tuned:
        cal = make_record(
            replace(cfg, dvl_dropouts=calibration_dropouts(cfg.calibration)),
            truth,
            cfg.seed + 1000,
            duration=cfg.calibration,
        )
        cstream = (
            make_stream(cfg, cfg.seed + 1000, plant) if any(ESTIMATORS.get(n).needs_model for n in tuned) else None
        )

        def context(name, gg, c):
            return filter_context(cfg, plant, cstream.learner.acting if cstream else None, name, gg, c)

        g = tune_fixed_q(cal, tuned, context, cstream, warmup=cfg.warmup, coverage=cfg.dropout_coverage, grid=grid)
    rec = make_record(cfg, truth, cfg.seed)
    stream = make_stream(cfg, cfg.seed, plant) if needs_model else None
    model = stream.learner.acting if stream else None  # the model through the thrusters' healths
    filters = {
        n: make_estimator(n, filter_context(cfg, plant, model, n, g.get(n), g.get("dropout_inflation"))) for n in names
    }
    weights = np.full((len(rec.t), 3), np.nan)
    res = run_filters(rec, filters, stream, progress, prior_weight=weights)
    cols = {"t": rec.t, "dropout": rec.dropout.astype(int)}
    if rec.stamp is not None:  # on a log: the recording's clock at each row, beside the run's own t
        cols["stamp"] = rec.stamp
    if np.isfinite(weights).any():  # the evidence-weighted model (--model auto): its prior's weight per output
        for j, a in enumerate("uvr"):
            cols[f"prior_weight_{a}"] = weights[:, j]
    for j, a in enumerate("uvr"):
        cols[f"true_{a}"] = rec.truth[:, j]
        cols[f"z_{a}"] = rec.z[:, j]
    for j in range(rec.n.shape[1]):
        cols[f"n{j + 1}"] = rec.n[:, j]  # the thruster input held over step k
    summary: dict = {
        "schema": SCHEMA,
        "config": cfg.to_dict(),
        "tuned_g": {k: v.tolist() for k, v in g.items()},
        "grid": list(grid),
        "dvl_dropouts": [list(w) for w in rec.windows],
    }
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
        if np.isfinite(weights).any():
            summary.update(prior_weight_summary(rec.t, weights, cfg.warmup))
    return cols, summary
