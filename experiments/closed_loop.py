"""The closed loop of ``auv track``: one run, one control period at a time.

Each period k (:meth:`ClosedLoop.step`):

1. ``measure``: the sensors measure the plant (DVL and gyro noise, dropouts);
2. ``estimate``: the estimator (``ukf-learned-q`` by default: the UKF on the learned model with its
   own uncertainty as process noise; ``raw``: the measurement) turns the measurement into the state
   the controller acts on, predicting with the controller's disturbance estimate;
3. ``learn``: the transition of step j = k - 3, x = (nu_j, n_j) with n_j the command held over the
   period (what the planner's Euler step assumes) and y its mean acceleration, both from a
   least-squares line through the measurements around it (``dynamics.learned.targets``), is offered
   to the selection strategy, and the model retrains when it is stored. The model learns from the
   measurements, never from the estimate (no feedback of the filter into its own model);
4. ``act``: the controller plans (or, before a model with no prior has had its first fit, an
   open-loop excitation drives the plant); a failure falls back to a safe command;
5. ``record``: the time series;
6. ``advance``: the plant steps under the scenario's conditions.

A controller with no learned model still gets one for a learned estimator, so every row of a
comparison acts on the same kind of estimate.

The vehicle (``--vehicle``, a vehicle file or a shipped vehicle's name) is the model every part but the
oracles knows: the nominal rows plan on it, the physics prior starts from it, ukf-physics predicts
with it, PID and LQR take their gains from it, the limits and the excitation are its. It is also the
simulated vehicle unless ``--params`` names a variant of it (or a file), which only the oracles see.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import torch

from dynamics.learned.evidence import EvidenceSettings, prior_weight_summary
from dynamics.learned.health import HealthSettings
from dynamics.learned.online import PRIORS, LearnerSettings, OnlineLearner, build_learner, default_anchor
from dynamics.learned.targets import MeasuredLearning
from dynamics.plant import scenarios
from dynamics.plant.equations import Plant, PlantState
from dynamics.plant.params import PlantParams, check_vehicle, load_vehicle, vehicle_names
from dynamics.plant.sensors import Sensors, for_vehicle
from dynamics.rosio import FORMATS
from dynamics.settings import ConfigError, Seed, check_fields, ge, lower, opt, table, within
from estimation.estimators import ESTIMATORS, UKFSettings, make_estimator
from mpc.base import CONTROLLERS, ControlInfo, Limits, speed_envelope
from mpc.baselines import PIDSettings
from mpc.build import make_controller
from mpc.linear import LinearSettings
from mpc.mppi import CEMSettings, MPPISettings
from mpc.references import make_reference, window

from .config import build, flat_fields, identity

# of a run's summary.json; a summary of another schema is not reused (5: each part's settings a table; 6: the
# vehicle, --vehicle, in the run's identity, and n1..nN columns for its N thrusters; 7: the [evidence] table,
# the prior_weight columns and summary keys of --prior auto)
SCHEMA = 7


# a run's length: at most a day (345,600 steps of 0.25 s: 70 MB of time series, about an hour of wall time)
MAX_DURATION = 86_400.0
Duration = Annotated[float, within(0, MAX_DURATION, lo_open=True, why="simulated seconds, at most a day")]


@dataclass(frozen=True)
class TrackConfig:
    """The settings of one ``auv track`` run (its identity: every field with ``run`` True). Each part's
    own settings are a table: ``[learner]``, ``[evidence]``, ``[linear]``, ``[mppi]``, ``[cem]``, ``[pid]``,
    ``[ukf]``."""

    controller: str = opt("linear", "the controller", choices=CONTROLLERS.names)
    scenario: str = opt("nominal", f"scenario preset ({', '.join(scenarios.preset_names())}), a TOML file, or a+b")
    vehicle: str = opt(
        "dagon",
        f"the vehicle: a shipped one ({', '.join(vehicle_names())}) or a vehicle file. The model every part but the "
        "oracles uses (nominal rows, physics prior, ukf-physics, PID/LQR, limits, excitation), and the simulated "
        "vehicle unless --params is given",
        metavar="FILE|NAME",
    )
    params: str | None = opt(
        None,
        "the simulated vehicle: a parameter file or a shipped variant of --vehicle (heavy, weak-thruster, slow-lag); "
        "default: the --vehicle itself. Only oracles see it; every other controller plans on --vehicle",
        metavar="FILE",
    )
    reference: str = opt(
        "survey",
        "the set points: a built-in reference (survey, steps, sine, random-smooth, zigzag, figure-eight, sprint), "
        "log (a log's recorded velocities, from --data: the real Dagon log by default, or one written by auv "
        "ingest; dagon is the same) or a CSV with u,v,r",
    )
    reference_speeds: str = opt(
        "as-written",
        "the built-in references' speeds: as-written (their m/s, sized for Dagon's range) or vehicle (scaled per "
        "axis by the vehicle's speed range over Dagon's, the same share of any vehicle's range)",
        choices=("as-written", "vehicle"),
    )
    duration: Duration = opt(300.0, "simulated seconds")
    seed: Seed = opt(0, "seed of every random draw of the run")
    prior: str = opt(
        "auto",
        "the learned model's start: physics (the calibrated plant plus a residual learned online), auto (that "
        "model with its thruster map weighed between the vehicle file's and one fitted on the buffer, by how well "
        "each predicted the points no fit had seen: docs/evidence.md), none "
        "(random weights and an excitation phase) or log (pretrained on the log at --data: the real Dagon log "
        "by default; dagon is the same)",
        choices=(*PRIORS, "log"),
    )
    anchor: float | None = opt(
        None,
        "pull of each online fit's weight matrices back toward the first model's (L2-SP, biases free; 0: "
        "none; with --prior physics or auto the physics residual's first fit is pulled toward a zero output layer, "
        "later ones toward it) (default: the prior's own: physics and auto 10, none and dagon 0)",
        check=ge(0),
    )
    data: str | None = opt(
        None,
        "the log for --prior log and --reference log: the real Dagon log by default ($AUV_DAGON_CSV), or one "
        "written by auv ingest",
        metavar="CSV",
    )
    warmup: float = opt(60.0, "seconds left out of the RMSE", check=ge(0))
    estimator: str = opt("ukf-learned-q", "the state the controller acts on", choices=ESTIMATORS.names)
    excitation: float = opt(
        0.0,
        "seconds of open-loop random thruster levels first (always until the first fit with --prior none)",
        check=ge(0),
    )
    # fifo: the lowest tracking error on the benchmark's tune split
    learner: LearnerSettings = table(LearnerSettings, "the online learner")
    evidence: EvidenceSettings = table(EvidenceSettings, "the weighing of the file's thruster map (--prior auto)")
    health: HealthSettings = table(HealthSettings, "each thruster's effectiveness, estimated online (docs/health.md)")
    linear: LinearSettings = table(LinearSettings, "the linearised QP: linear, oracle-linear, nominal-linear")
    mppi: MPPISettings = table(MPPISettings, "MPPI: mppi, oracle, nominal")
    cem: CEMSettings = table(CEMSettings, "CEM: cem, oracle-cem, nominal-cem")
    pid: PIDSettings = table(PIDSettings, "PID")
    ukf: UKFSettings = table(UKFSettings, "the filter the controller acts on")
    out: str = opt("runs/track", "output folder", run=False, sweep=False)
    format: str = opt(
        "csv",
        "mcap: also DIR/timeseries/, a ROS 2 bag (MCAP) of the time series beside timeseries.csv (docs/tracking.md)",
        choices=FORMATS,
        run=False,
        sweep=False,
    )
    no_progress: bool = opt(False, "no progress bar", run=False, sweep=False)

    def __post_init__(self) -> None:
        lower(self, "controller", "estimator", "prior")
        check_fields(self)
        if self.prior == "log":
            object.__setattr__(self, "prior", "dagon")  # one model: pretrained on the log at --data
        if self.warmup >= self.duration:
            raise ConfigError("warmup", f"must be below the duration {self.duration:g} s (got {self.warmup:g})")
        if self.excitation >= self.duration:
            raise ConfigError("excitation", f"must be below the duration {self.duration:g} s (got {self.excitation:g})")
        n_thrusters = check_vehicle(self.vehicle, self.params)
        try:
            scenarios.load(self.scenario).validate(self.duration, n_thrusters)
        except ValueError as exc:
            raise ConfigError("scenario", str(exc)) from None
        from mpc.references import REFERENCES

        if self.reference.lower() not in (*REFERENCES.names(), "dagon", "log") and not Path(self.reference).is_file():
            raise ConfigError(
                "reference",
                f"unknown reference {self.reference!r} (known: "
                f"{', '.join(REFERENCES.names())}, log; or a CSV file with u,v,r)",
            )
        if self.prior == "dagon" or self.reference.lower() in ("dagon", "log"):
            from dynamics.data import DataError, header_thrusters, resolve_path

            try:
                object.__setattr__(self, "data", str(resolve_path(self.data)))
                n_log = header_thrusters(self.data)
            except DataError as exc:
                raise ConfigError("data", str(exc)) from None
            if n_log != n_thrusters:  # every command checks a log's thrusters against the vehicle's
                use = "--prior log pretrains on it" if self.prior == "dagon" else "--reference log follows it"
                raise ConfigError(
                    "data", f"{self.data}: the log has {n_log} thruster columns, the vehicle {n_thrusters} ({use})"
                )

    @property
    def learned(self) -> bool:
        """Whether the controller plans on the online-learned model."""
        return CONTROLLERS.get(self.controller).model == "learned"

    @property
    def planner_settings(self):
        """The settings of the controller's planner (its class's table), None for one without."""
        table_ = CONTROLLERS.get(self.controller).table
        return None if table_ is None else getattr(self, table_)

    @property
    def horizon(self) -> int:
        """The steps of reference the controller looks at (1 for one without a horizon)."""
        return int(getattr(self.planner_settings, "horizon", 1))

    @property
    def strategy(self) -> str:
        return self.learner.strategy

    @classmethod
    def of(cls, **flat) -> TrackConfig:
        """Settings by their option names (``TrackConfig.of(controller="mppi", horizon=10)``: each table
        that has a name gets it)."""
        return build(cls, flat)

    def with_engine(self, engine: str) -> TrackConfig:
        return replace(self, learner=replace(self.learner, engine=engine))

    def to_dict(self) -> dict:
        """The run's identity (what determines its numbers), as stored in its summary."""
        return identity(self)


def simulated_vehicle(cfg) -> PlantParams:
    """The simulated vehicle of a run: ``--params`` (a variant of ``--vehicle`` or a file), else the vehicle."""
    return PlantParams.load(cfg.params, vehicle=cfg.vehicle)


def unreachable_share(cfg: TrackConfig) -> float:
    """The share of the reference's steps that ask for more than the simulated vehicle's thrusters can
    hold in steady state (``auv track`` warns about it)."""
    plant = Plant(simulated_vehicle(cfg))
    T = int(round(cfg.duration / plant.dt))
    # the run's references, sized for the vehicle where the settings say so
    speeds = speed_envelope(Plant(load_vehicle(cfg.vehicle))) if cfg.reference_speeds == "vehicle" else None
    ref = make_reference(cfg.reference, cfg.duration, seed=cfg.seed, dt=plant.dt, data=cfg.data, speeds=speeds)
    return float(1 - plant.reachable(ref(plant.dt * np.arange(T))).mean())


def safe_command(controller, prev: np.ndarray, limits: Limits) -> tuple[np.ndarray, str]:
    """The fallback after a failure: the next step of the previous plan if there is one, else a
    gentle decay of the previous command toward zero."""
    plan = controller.plan
    if plan is not None:
        p = np.asarray(plan[0], dtype=float)
        if np.all(np.isfinite(p)):
            return limits.clip(p, prev), "fallback-shift"
    return limits.clip(0.5 * np.nan_to_num(prev), prev), "fallback-safe"


def excitation_signal(steps: int, plant: Plant, seed: int) -> np.ndarray:
    """[steps, N] random levels in [-0.8, 0.8] of each thruster's range, each held 4-12 steps: the
    short open-loop phase that fills the buffer of a model with no prior."""
    rng = np.random.default_rng([seed, 7])
    N = len(plant.n_max)
    out = np.zeros((steps, N))
    for j in range(N):
        k = 0
        while k < steps:
            hold = int(rng.integers(4, 13))
            level = rng.uniform(-0.8, 0.8)
            out[k : k + hold, j] = level * (plant.n_max[j] if level >= 0 else -plant.n_min[j])
            k += hold
    return out


def command_columns(n_thrusters: int) -> tuple[str, ...]:
    """The command columns of a run's time series: n1 .. nN."""
    return tuple(f"n{j + 1}" for j in range(n_thrusters))


def health_columns(n_thrusters: int) -> tuple[str, ...]:
    """The thrusters' health columns of a run's time series: health_n1 .. health_nN (NaN where none is estimated)."""
    return tuple(f"health_{c}" for c in command_columns(n_thrusters))


def columns(n_thrusters: int = 3) -> tuple[str, ...]:
    """The columns of a run's time series for a vehicle of N thrusters (n1..nN between the estimate and
    its std, their healths last)."""
    return COLUMNS[:10] + command_columns(n_thrusters) + COLUMNS[10:] + health_columns(n_thrusters)


COLUMNS = (  # every column but the commands (see :func:`columns`)
    "t",
    "ref_u",
    "ref_v",
    "ref_r",
    "u",
    "v",
    "r",
    "est_u",
    "est_v",
    "est_r",
    "std_u",
    "std_v",
    "std_r",
    "pred_u",
    "pred_v",
    "pred_r",
    "unc",
    "uncertainty_in",
    "stored",
    "retrained",
    "solve_ms",
    "estimate_ms",
    "prior_weight_u",
    "prior_weight_v",
    "prior_weight_r",
)


class ClosedLoop:
    """Plant, sensors, estimator, controller and (optionally) the online learner, stepped together.

    Build it from a :class:`TrackConfig` with :meth:`from_config`, or from parts (a script composing its
    own model, strategy, controller and estimator): ``learning`` feeds the learner, ``excitation``
    [T, N] is the open-loop phase (``excite_steps`` steps, and until the learner's first fit).
    """

    def __init__(
        self,
        plant: Plant,
        scenario: scenarios.Scenario,
        sensors: Sensors,
        estimator,
        controller,
        reference,
        duration: float,
        horizon: int,
        learning: MeasuredLearning | None = None,
        excitation: np.ndarray | None = None,
        excite_steps: int = 0,
        seed: int = 0,
        share_disturbance: bool = True,
    ) -> None:
        self.plant, self.scenario, self.sensors = plant, scenario, sensors
        self.estimator, self.controller, self.reference = estimator, controller, reference
        self.learning, self.excitation, self.excite_steps = learning, excitation, int(excite_steps)
        self.share_disturbance = share_disturbance
        self.dt = plant.dt
        self.T = int(round(duration / self.dt))
        self.horizon = int(horizon)
        self.limits = Limits.from_plant(plant)
        self.rng = np.random.default_rng([seed, 5])  # process noise
        self.N = plant.params.n_thrusters
        self.cols = {k: np.full(self.T, np.nan) for k in columns(self.N)}
        self.status = np.empty(self.T, dtype=object)
        self.state = PlantState.zeros(1, self.N)
        self.prev_cmd = np.zeros(self.N)
        self.k = 0
        self.events = {"fallbacks": 0, "nan_estimates": 0}
        R = scenario.sensors.R
        estimator.reset(np.zeros(3), 4 * R + 1e-4 * np.eye(3))

    @classmethod
    def from_config(cls, cfg: TrackConfig, controller_hook: Callable | None = None) -> ClosedLoop:
        nominal = Plant(load_vehicle(cfg.vehicle))  # the vehicle's model every non-oracle part knows
        plant = Plant(simulated_vehicle(cfg))  # the simulated vehicle (the same unless --params)
        scen = scenarios.load(cfg.scenario)
        scen.validate(cfg.duration, plant.params.n_thrusters)
        scen = replace(scen, sensors=for_vehicle(scen.sensors, nominal.params))  # the vehicle's [sensors]
        dt = plant.dt
        T = int(round(cfg.duration / dt))
        limits = Limits.from_plant(nominal)
        ref = make_reference(
            cfg.reference,
            cfg.duration + (cfg.horizon + 2) * dt,
            seed=cfg.seed,
            dt=dt,
            data=cfg.data,
            speeds=limits.speeds if cfg.reference_speeds == "vehicle" else None,
        )
        sensors = Sensors(scen.sensors, dt, seed=cfg.seed)
        learner: OnlineLearner | None = None
        learning = None
        if cfg.learned or ESTIMATORS.get(cfg.estimator).needs_model:
            anchor = default_anchor(cfg.prior) if cfg.anchor is None else cfg.anchor
            learner = build_learner(
                cfg.learner,
                cfg.seed,
                cfg.prior,
                cfg.data,
                anchor=anchor,
                plant=nominal,
                evidence=cfg.evidence,
                health=cfg.health,
            )
            learning = MeasuredLearning(learner, dt, warm=not learner.fitted, anchor=anchor)
        model = learner.acting if learner is not None else None  # the model through the thrusters' healths
        controller = make_controller(
            cfg.controller, nominal, model, limits, cfg.planner_settings, seed=cfg.seed, truth=plant, scenario=scen
        )
        if controller_hook is not None:
            controller = controller_hook(controller)
        # a learned controller with no prior drives the plant open loop until its first fit
        excite_steps = int(round(cfg.excitation / dt))
        excitation = (
            excitation_signal(T, nominal, cfg.seed) if cfg.learned and (cfg.prior == "none" or excite_steps) else None
        )
        estimator = make_estimator(cfg.estimator, cfg.ukf.context(dt, scen.sensors.R, model, nominal))
        return cls(
            plant,
            scen,
            sensors,
            estimator,
            controller,
            ref,
            cfg.duration,
            cfg.horizon,
            learning,
            excitation,
            excite_steps,
            cfg.seed,
            share_disturbance=cfg.learned,
        )

    # -- the phases of one control period -----------------------------------------------------------------
    def measure(self) -> np.ndarray:
        z = self.sensors.measure(self.state.nu[0], self.k)
        self.events["nan_estimates"] += int(np.isnan(z).all())
        return z

    def estimate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        # offset-free: the filter predicts with the disturbance the controller has estimated, or it
        # would pull the estimate toward the uncorrected model and hide the miss from the controller
        bias = self.controller.bias
        if self.share_disturbance and bias is not None:
            self.estimator.set_disturbance(np.asarray(bias, dtype=float).reshape(3))
        if getattr(type(self.estimator), "needs_truth", False):  # the bound: the simulated vehicle's own state
            self.estimator.truth = self.state.nu[0]
        est, P = self.estimator.step(self.prev_cmd, z)
        self.cols["estimate_ms"][self.k] = 1e3 * (time.perf_counter() - t0)
        return est, P

    def learn(self, z: np.ndarray) -> None:
        """Offer the transition of step k - 3 (its acceleration from the measurements around it)."""
        if self.learning is None:
            return
        offer = self.learning.push_measurement(z)
        if offer is not None and offer.decision is not None:
            d = offer.decision
            self.cols["stored"][offer.step], self.cols["retrained"][offer.step] = d.stored, d.retrained
            self.cols["uncertainty_in"][offer.step] = d.uncertainty

    @property
    def open_loop(self) -> bool:
        if self.excitation is None:
            return False
        return self.k < self.excite_steps or (self.learning is not None and not self.learning.fitted)

    def act(self, est: np.ndarray) -> tuple[np.ndarray, ControlInfo]:
        t = self.k * self.dt
        refw = window(self.reference, t, self.horizon, self.dt)
        info = ControlInfo()
        t0 = time.perf_counter()
        if self.excitation is not None and self.open_loop:
            cmd, info.status = self.limits.clip(self.excitation[self.k], self.prev_cmd), "open-loop"
        else:
            try:
                self.controller.observe(t, self.state, self.prev_cmd)
                cmd, info = self.controller.act(est, refw, t)
                if not np.all(np.isfinite(cmd)):
                    raise FloatingPointError("non-finite command")
            except Exception as exc:  # noqa: BLE001 - a failure must never stop the loop
                cmd, st = safe_command(self.controller, self.prev_cmd, self.limits)
                info = ControlInfo(status=st, extra={"error": repr(exc)})
                self.events["fallbacks"] += 1
        info.solve_ms = info.solve_ms or 1e3 * (time.perf_counter() - t0)
        return self.limits.clip(cmd, self.prev_cmd), info

    def record(self, est: np.ndarray, P: np.ndarray, cmd: np.ndarray, info: ControlInfo) -> None:
        c, k, t = self.cols, self.k, self.k * self.dt
        c["t"][k] = t
        c["std_u"][k], c["std_v"][k], c["std_r"][k] = np.sqrt(np.diag(P))
        c["ref_u"][k], c["ref_v"][k], c["ref_r"][k] = self.reference(t)[0]
        c["u"][k], c["v"][k], c["r"][k] = self.state.nu[0]
        c["est_u"][k], c["est_v"][k], c["est_r"][k] = est
        for j, name in enumerate(command_columns(self.N)):
            c[name][k] = cmd[j]
        if info.predicted is not None and len(info.predicted) > 1:
            c["pred_u"][k], c["pred_v"][k], c["pred_r"][k] = info.predicted[1]
        if info.uncertainty is not None and len(info.uncertainty):
            c["unc"][k] = float(info.uncertainty[0])
        c["solve_ms"][k] = info.solve_ms
        weights = getattr(self.learner.model, "weights_now", None) if self.learner is not None else None
        if weights is not None:  # the evidence-weighted model's weight of its physics prior, per output
            c["prior_weight_u"][k], c["prior_weight_v"][k], c["prior_weight_r"][k] = weights
        health = self.learner.health if self.learner is not None else None
        if health is not None:
            for j, name in enumerate(health_columns(self.N)):
                c[name][k] = health.h[j]
        self.status[k] = info.status

    def advance(self, cmd: np.ndarray) -> None:
        """Step the plant over one period under the scenario's conditions now."""
        scen = self.scenario
        self.state = self.plant.step(self.state, cmd[None], scen.conditions(self.k * self.dt, self.N))
        if np.any(scen.process_std > 0):
            self.state.nu = self.state.nu + self.dt * scen.process_std * self.rng.standard_normal(3)
        if self.learning is not None:
            self.learning.push_command(cmd)
        self.prev_cmd = cmd
        self.k += 1

    def step(self) -> None:
        z = self.measure()
        est, P = self.estimate(z)
        self.learn(z)
        cmd, info = self.act(est)
        self.record(est, P, cmd, info)
        self.advance(cmd)

    def run(self, progress: Callable[[int, int], None] | None = None) -> tuple[dict[str, np.ndarray], float]:
        """Every period; returns (time series columns, wall seconds)."""
        wall0 = time.perf_counter()
        while self.k < self.T:
            self.step()
            if progress is not None:
                progress(self.k, self.T)
        cols = dict(self.cols)
        cols["status"] = self.status
        return cols, time.perf_counter() - wall0

    @property
    def learner(self) -> OnlineLearner | None:
        return self.learning.learner if self.learning is not None else None


def run_track(
    cfg: TrackConfig, progress: Callable[[int, int], None] | None = None, controller_hook: Callable | None = None
) -> tuple[dict[str, np.ndarray], dict]:
    """Run one closed loop; returns (timeseries columns, summary)."""
    torch.manual_seed(cfg.seed)
    loop = ClosedLoop.from_config(cfg, controller_hook)
    cols, wall = loop.run(progress)
    summary = summarise(cfg, cols, loop.limits, loop.learner, loop.events, wall)
    summary["reference_start_row"] = int(loop.reference.start_row)  # a log reference's first row (its clock)
    return cols, summary


def rmse(cols: dict, mask: np.ndarray) -> dict[str, float]:
    out = {}
    sq = []
    for a in "uvr":
        e = cols[a][mask] - cols[f"ref_{a}"][mask]
        out[f"rmse_{a}"] = float(np.sqrt(np.mean(e**2))) if mask.any() else float("nan")
        sq.append(e**2)
    out["rmse_total"] = float(np.sqrt(np.mean(np.concatenate(sq)))) if mask.any() else float("nan")
    return out


def summarise(cfg: TrackConfig, cols, limits: Limits, learner, events, wall) -> dict:
    t = cols["t"]
    n = np.stack([cols[name] for name in command_columns(len(limits.n_min))], 1)
    scale = np.maximum(np.abs(limits.n_min), np.abs(limits.n_max))
    violations = int(np.sum((n > limits.n_max + 1e-9) | (n < limits.n_min - 1e-9)))
    solve = cols["solve_ms"][cols["status"] != "open-loop"]
    offered = np.isfinite(cols["stored"])  # NaN where no point was offered
    summary = {
        "schema": SCHEMA,
        **rmse(cols, t >= cfg.warmup),
        **{
            f"estimate_{k}": v
            for k, v in rmse(
                {**{a: cols[f"est_{a}"] for a in "uvr"}, **{f"ref_{a}": cols[a] for a in "uvr"}}, t >= cfg.warmup
            ).items()
        },
        "estimate_ms_median": float(np.median(cols["estimate_ms"])),
        "effort": float(np.mean((n / scale) ** 2)),
        "violations": violations,
        "solve_ms_median": float(np.median(solve)) if len(solve) else float("nan"),
        "solve_ms_p95": float(np.percentile(solve, 95)) if len(solve) else float("nan"),
        "realtime_factor": float(cfg.duration / wall) if wall > 0 else float("inf"),
        "dataset_use": float(np.nansum(cols["stored"]) / max(1, int(offered.sum())))
        if learner is not None
        else float("nan"),
        "retrains": int(learner.retrains) if learner is not None else 0,
        **prior_weight_summary(t, np.stack([cols[f"prior_weight_{a}"] for a in "uvr"], 1), cfg.warmup),
        "fallbacks": events["fallbacks"],
        "nan_estimates": events["nan_estimates"],
        "wall_s": wall,
        "config": cfg.to_dict(),
    }
    scen = scenarios.load(cfg.scenario)
    summary.update(health_summary(cols, t, cfg.warmup, scen, len(limits.n_min)))
    faults = scen.fault_times
    if faults:
        f = faults[0]
        summary["fault_time"] = f
        summary.update({f"after_fault_{k}": v for k, v in rmse(cols, (t >= f) & (t < f + 60.0)).items()})
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summary.items()}


FAILED_HEALTH = 0.3  # a failed thruster is seen when its health is below this (issue 35's bar)


def health_summary(cols, t: np.ndarray, warmup: float, scen: scenarios.Scenario, n_thrusters: int) -> dict:
    """The thrusters' healths (where estimated): per thruster its least value after the warm-up and its last;
    per thruster fault of the scenario, the seconds from the fault until the thruster's health is below
    FAILED_HEALTH for a failure, below the middle of 1 and what is left for a partial loss (0.75 for half), and
    the least health of the thrusters with no fault after the warm-up (None where the health never gets there)."""
    H = np.stack([np.asarray(cols[c], dtype=float) for c in health_columns(n_thrusters)], 1)
    if not np.isfinite(H).any():
        return {}
    keep = t >= warmup
    out: dict = {
        "health_min": [float(np.nanmin(H[keep, j])) if keep.any() else None for j in range(n_thrusters)],
        "health_final": [float(H[-1, j]) for j in range(n_thrusters)],
    }
    faults = [f for f in scen.faults if f.kind in ("failure", "degradation")]
    if faults:
        hit = {f.thruster - 1 for f in faults}
        detect = []
        for f in faults:
            left = f.efficiency(f.time + 1e9)
            level = FAILED_HEALTH if left == 0.0 else 0.5 * (1.0 + left)
            below = np.flatnonzero((t >= f.time) & (H[:, f.thruster - 1] < level))
            detect.append(float(t[below[0]] - f.time) if len(below) else None)
        out["health_detect_s"] = detect
        others = [j for j in range(n_thrusters) if j not in hit]
        out["health_min_unfaulted"] = float(np.nanmin(H[keep][:, others])) if others and keep.any() else None
    return out


def run_cost(cfg: TrackConfig) -> float:
    """A run's rough cost, for a sweep's order: the plant-model planners cost most, then the learned
    ones; sampling planners twice a QP."""
    cls = CONTROLLERS.get(cfg.controller)
    kind = {"truth": 3.0, "nominal": 3.0, "learned": 2.0}.get(cls.model or "", 1.0)
    return kind * (2.0 if cls.planner in ("mppi", "cem") else 1.0) * cfg.duration


def track_fields() -> list[str]:
    """The flat names of TrackConfig a sweep can vary."""
    return [n for n, fl in flat_fields(TrackConfig).items() if fl.field.metadata.get("sweep", True)]
