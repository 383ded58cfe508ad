"""The closed loop: measure, estimate, act, step the plant, learn; one run of ``auv track``.

Each control period k: the sensors measure the plant; the estimator (``ukf-learned-q`` by default:
the UKF on the learned model with its own uncertainty as process noise; ``raw``: the measurement)
turns the measurement into the state the controller acts on; the controller plans on the learned
model; the plant steps under the scenario; the transition of step j (three steps back),
x = (nu_j, n_j) with n_j the command held over the period (what the planner's Euler step assumes)
and y its mean acceleration, both from a least-squares line through the measurements around it
(``dynamics.targets``), is offered to the selection strategy, and the model retrains when it is
stored. The model learns from the measurements, never from the estimate (no feedback of the filter
into its own model). A controller with no learned model still gets one for a learned estimator.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from dynamics import scenarios
from dynamics.plant import Plant, PlantState
from dynamics.plant_params import PlantParams
from dynamics.sensors import Sensors
from dynamics.targets import MeasuredLearning
from estimation.estimators import NEEDS_MODEL, EstimatorContext, make_estimator
from mpc.base import ControlInfo, Limits, Weights
from mpc.references import make_reference, window

from .learning import build_learner

LEARNED = ("mppi", "cem", "linear")
CONTROLLER_NAMES = ("mppi", "cem", "linear", "oracle", "oracle-linear", "pid", "lqr")
# weight of the command's rate of change (per unit of n / n_max, squared): the QP wants a large one
# (smooth commands: 0.0098 against 0.0226 RMSE at 0.5 on survey); sampling degrades with it, as its
# uncorrelated sampling noise then pays the rate cost on every sample
RATE_WEIGHT = {"linear": 50.0, "mppi": 0.5, "cem": 0.5}
# the error scales of u [m/s], v [m/s], r [rad/s] in the tracking cost (weight 1 / scale^2): the QP
# weighs the three as the score does (RMSE pools them; 3 seeds on survey: oracle-linear 0.0038 against
# 0.0048, the learned one with the prior 0.0050 against 0.0066). Sampling loses with a heavy yaw
# weight (0.0437 against 0.0243 for the default track), so it keeps a looser yaw-rate scale.
# DEFAULT_ERROR_SCALE: the sampling planners' (and, in runs written before error_scale existed, every controller's)
DEFAULT_ERROR_SCALE = (0.02, 0.02, 0.05)
ERROR_SCALE = {"linear": (0.02, 0.02, 0.02), "mppi": DEFAULT_ERROR_SCALE, "cem": DEFAULT_ERROR_SCALE}


def planner(controller: str) -> str:
    """The planner a controller runs: the oracles plan like mppi and linear, on the true plant."""
    return {"oracle": "mppi", "oracle-linear": "linear"}.get(controller, controller)


def resolved_error_scale(controller: str, error_scale) -> tuple[float, ...]:
    """The u, v, r error scales a controller runs with: ``error_scale``, else its planner's default."""
    return tuple(float(s) for s in (ERROR_SCALE.get(planner(controller), DEFAULT_ERROR_SCALE)
                                    if error_scale is None else error_scale))


@dataclass(frozen=True)
class TrackConfig:
    controller: str = "mppi"
    strategy: str = "reservoir"
    uq: str = "ensemble"
    scenario: str = "nominal"
    params: str | None = None
    reference: str = "survey"
    duration: float = 300.0
    seed: int = 0
    horizon: int = 20
    samples: int = 1024
    beta: float = 1.0
    rate_weight: float | None = None  # None: the controller's default (RATE_WEIGHT)
    error_scale: tuple[float, float, float] | None = None  # None: the controller's default (ERROR_SCALE)
    propagation: str = "all"
    prior: str = "none"
    data: str | None = None
    buffer: int = 100
    max_epochs: int | None = 20
    warmup: float = 60.0
    estimator: str = "ukf-learned-q"
    excitation: float = 0.0  # s of open-loop random thruster levels at the start (and always until the first fit)
    anchor: float = 0.0  # pull of the online fits' weight matrices toward the first model's (L2-SP; 0: none)

    def to_dict(self) -> dict:
        return asdict(self)


def make_controller(cfg: TrackConfig, plant: Plant, model, limits: Limits):
    from mpc.base import CONTROLLERS
    from mpc.predictors import LearnedPredictor, PlantPredictor

    name = cfg.controller
    kind = planner(name)
    scale = resolved_error_scale(name, cfg.error_scale)
    w = Weights(q=tuple(1.0 / float(s) ** 2 for s in scale), beta=cfg.beta,
                rd=RATE_WEIGHT.get(kind, 0.5) if cfg.rate_weight is None else cfg.rate_weight)
    if name in ("pid", "lqr"):
        return CONTROLLERS.create(name, plant, limits)
    pred = PlantPredictor(plant) if name.startswith("oracle") else LearnedPredictor(model, plant.dt)
    kw = dict(horizon=cfg.horizon, weights=w, seed=cfg.seed)
    if kind in ("mppi", "cem"):
        kw.update(samples=cfg.samples, propagation=cfg.propagation, error_scale=np.asarray(scale, dtype=np.float32))
    return CONTROLLERS.create(kind, pred, limits, **kw)


def safe_command(controller, prev: np.ndarray, limits: Limits) -> tuple[np.ndarray, str]:
    """The fallback after a failure: the next step of the previous plan if there is one, else a
    gentle decay of the previous command toward zero."""
    plan = getattr(controller, "plan", None)
    if plan is not None:
        p = np.asarray(plan[0], dtype=float)
        if np.all(np.isfinite(p)):
            return limits.clip(p, prev), "fallback-shift"
    return limits.clip(0.5 * np.nan_to_num(prev), prev), "fallback-safe"


def excitation_signal(steps: int, plant: Plant, seed: int) -> np.ndarray:
    """[steps, 3] random levels in [-0.8, 0.8] of each thruster's range, each held 1-3 s: the
    short open-loop phase that fills the buffer of a model with no prior."""
    rng = np.random.default_rng([seed, 7])
    out = np.zeros((steps, 3))
    for j in range(3):
        k = 0
        while k < steps:
            hold = int(rng.integers(4, 13))
            level = rng.uniform(-0.8, 0.8)
            out[k:k + hold, j] = level * (plant.n_max[j] if level >= 0 else -plant.n_min[j])
            k += hold
    return out


def run_track(cfg: TrackConfig, progress: Callable[[int, int], None] | None = None,
              controller_hook: Callable | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Run one closed loop; returns (timeseries columns, summary)."""
    torch.manual_seed(cfg.seed)
    plant = Plant(PlantParams.load(cfg.params))
    scen = scenarios.load(cfg.scenario)
    scen.validate(cfg.duration)
    dt = plant.dt
    T = int(round(cfg.duration / dt))
    ref = make_reference(cfg.reference, cfg.duration + (cfg.horizon + 2) * dt, seed=cfg.seed, dt=dt)
    ref_t = ref(dt * np.arange(T))
    reach = plant.reachable(ref_t)
    if not reach.all():
        print(f"warning: reference {cfg.reference!r} asks for more than the thrusters can hold in steady state "
              f"on {100 * (1 - reach.mean()):.1f}% of its steps", file=sys.stderr)
    limits = Limits.from_plant(plant)
    sensors = Sensors(scen.sensors, dt, seed=cfg.seed)
    rng = np.random.default_rng([cfg.seed, 5])

    model = learner = stream = None
    needs_model = cfg.controller in LEARNED or cfg.estimator in NEEDS_MODEL
    if needs_model:
        learner = build_learner(cfg.uq, cfg.strategy, cfg.buffer, cfg.seed, cfg.max_epochs, cfg.prior, cfg.data,
                                anchor=cfg.anchor)
        model = learner.model
        stream = MeasuredLearning(learner, dt, warm=not learner.fitted, anchor=cfg.anchor)
    controller = make_controller(cfg, plant, model, limits)
    if controller_hook is not None:
        controller = controller_hook(controller)
    # a learned controller with no prior drives the plant open loop until its first fit
    excite_steps = int(round(cfg.excitation / dt))
    excitation = excitation_signal(T, plant, cfg.seed) if (cfg.controller in LEARNED and (cfg.prior == "none" or excite_steps)) else None
    R = scen.sensors.R
    estimator = make_estimator(cfg.estimator, EstimatorContext(dt=dt, R=R, model=model, plant=plant))
    estimator.reset(np.zeros(3), 4 * R + 1e-4 * np.eye(3))

    cols = {k: np.full(T, np.nan) for k in
            ("t", "ref_u", "ref_v", "ref_r", "u", "v", "r", "est_u", "est_v", "est_r", "n1", "n2", "n3",
             "std_u", "std_v", "std_r", "pred_u", "pred_v", "pred_r", "unc", "uncertainty_in", "stored", "retrained",
             "solve_ms", "estimate_ms")}
    status = np.empty(T, dtype=object)
    state = PlantState.zeros(1)
    est = np.zeros(3)
    prev_cmd = np.zeros(3)
    events = {"fallbacks": 0, "nan_estimates": 0}
    wall0 = time.perf_counter()
    for k in range(T):
        t = k * dt
        z = sensors.measure(state.nu[0], k)
        events["nan_estimates"] += int(np.isnan(z).all())
        t_est = time.perf_counter()
        # offset-free: the filter predicts with the disturbance the controller has estimated, or
        # it would pull the estimate toward the uncorrected model and hide the miss from the controller
        proc = getattr(estimator, "process", None)
        if cfg.controller in LEARNED and hasattr(proc, "bias") and getattr(controller, "bias", None) is not None:
            proc.bias = np.asarray(controller.bias, dtype=float).reshape(3)
        est, P = estimator.step(prev_cmd, z)
        cols["estimate_ms"][k] = 1e3 * (time.perf_counter() - t_est)
        cols["std_u"][k], cols["std_v"][k], cols["std_r"][k] = np.sqrt(np.diag(P))
        # learn from the transition of step j = k - 3, its acceleration from the measurements around it
        if stream is not None:
            offer = stream.push_measurement(z)
            if offer is not None and offer.decision is not None:
                d = offer.decision
                cols["stored"][offer.step], cols["retrained"][offer.step] = d.stored, d.retrained
                cols["uncertainty_in"][offer.step] = d.uncertainty
        # act
        refw = window(ref, t, cfg.horizon, dt)
        info = ControlInfo()
        t_act = time.perf_counter()
        if excitation is not None and (k < excite_steps or not learner.fitted):
            cmd, info.status = limits.clip(excitation[k], prev_cmd), "open-loop"
        else:
            try:
                cmd, info = controller.act(est, refw, t)
                if not np.all(np.isfinite(cmd)):
                    raise FloatingPointError("non-finite command")
            except Exception as exc:  # noqa: BLE001 - a failure must never stop the loop
                cmd, st = safe_command(controller, prev_cmd, limits)
                info = ControlInfo(status=st, extra={"error": repr(exc)})
                events["fallbacks"] += 1
        info.solve_ms = info.solve_ms or 1e3 * (time.perf_counter() - t_act)
        cmd = limits.clip(cmd, prev_cmd)
        # record
        cols["t"][k] = t
        cols["ref_u"][k], cols["ref_v"][k], cols["ref_r"][k] = ref(t)[0]
        cols["u"][k], cols["v"][k], cols["r"][k] = state.nu[0]
        cols["est_u"][k], cols["est_v"][k], cols["est_r"][k] = est
        cols["n1"][k], cols["n2"][k], cols["n3"][k] = cmd
        if info.predicted is not None and len(info.predicted) > 1:
            cols["pred_u"][k], cols["pred_v"][k], cols["pred_r"][k] = info.predicted[1]
        if info.uncertainty is not None and len(info.uncertainty):
            cols["unc"][k] = float(info.uncertainty[0])
        cols["solve_ms"][k] = info.solve_ms
        status[k] = info.status
        # step
        cond = scen.conditions(t)
        state = plant.step(state, cmd[None], cond)
        if np.any(scen.process_std > 0):
            state.nu = state.nu + dt * scen.process_std * rng.standard_normal(3)
        if stream is not None:
            stream.push_command(cmd)
        prev_cmd = cmd
        if progress is not None:
            progress(k + 1, T)
    wall = time.perf_counter() - wall0
    cols["status"] = status
    return cols, summarise(cfg, cols, plant, limits, learner, events, wall)


def rmse(cols: dict, mask: np.ndarray) -> dict[str, float]:
    out = {}
    sq = []
    for a in "uvr":
        e = cols[a][mask] - cols[f"ref_{a}"][mask]
        out[f"rmse_{a}"] = float(np.sqrt(np.mean(e ** 2))) if mask.any() else float("nan")
        sq.append(e ** 2)
    out["rmse_total"] = float(np.sqrt(np.mean(np.concatenate(sq)))) if mask.any() else float("nan")
    return out


def summarise(cfg, cols, plant, limits, learner, events, wall) -> dict:
    t = cols["t"]
    n = np.stack([cols["n1"], cols["n2"], cols["n3"]], 1)
    scale = np.maximum(np.abs(limits.n_min), np.abs(limits.n_max))
    violations = int(np.sum((n > limits.n_max + 1e-9) | (n < limits.n_min - 1e-9)))
    solve = cols["solve_ms"][cols["status"] != "open-loop"]
    offered = np.isfinite(cols["stored"])  # NaN where no point was offered
    summary = {
        **rmse(cols, t >= cfg.warmup),
        **{f"estimate_{k}": v for k, v in rmse({**{a: cols[f"est_{a}"] for a in "uvr"},
                                                 **{f"ref_{a}": cols[a] for a in "uvr"}}, t >= cfg.warmup).items()},
        "estimate_ms_median": float(np.median(cols["estimate_ms"])),
        "effort": float(np.mean((n / scale) ** 2)),
        "violations": violations,
        "solve_ms_median": float(np.median(solve)) if len(solve) else float("nan"),
        "solve_ms_p95": float(np.percentile(solve, 95)) if len(solve) else float("nan"),
        "realtime_factor": float(cfg.duration / wall) if wall > 0 else float("inf"),
        "dataset_use": float(np.nansum(cols["stored"]) / max(1, int(offered.sum()))) if learner is not None else float("nan"),
        "retrains": int(learner.retrains) if learner is not None else 0,
        "fallbacks": events["fallbacks"],
        "nan_estimates": events["nan_estimates"],
        "wall_s": wall,
        "config": cfg.to_dict(),
    }
    faults = scenarios.load(cfg.scenario).fault_times
    if faults:
        f = faults[0]
        summary["fault_time"] = f
        summary.update({f"after_fault_{k}": v for k, v in rmse(cols, (t >= f) & (t < f + 60.0)).items()})
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in summary.items()}
