"""The closed loop: measure, estimate, act, step the plant, learn; one run of ``auv track``.

Each control period k: the sensors measure the plant; the estimate is the measurement (a missing
one holds the last value; the UKF issue replaces this); the controller plans on the learned model;
the plant steps under the scenario; the transition of step j (three steps back), x = (nu_j, n_j)
with n_j the command held over the period (what the planner's Euler step assumes) and y its mean
acceleration, both from a least-squares line through the measurements around it (``transition``),
is offered to the selection strategy, and the model retrains when it is stored.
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
from dynamics.buffers import make_strategy
from dynamics.models import ModelConfig, make_model
from dynamics.online import OnlineLearner
from dynamics.plant import Plant, PlantState
from dynamics.plant_params import PlantParams
from dynamics.sensors import Sensors
from mpc.base import ControlInfo, Limits, Weights
from mpc.references import make_reference, window

from .paper import default_params, model_preset

LEARNED = ("mppi", "cem", "linear")
CONTROLLER_NAMES = ("mppi", "cem", "linear", "oracle", "oracle-linear", "pid", "lqr")
# weight of the command's rate of change (per unit of n / n_max, squared): the QP wants a large one
# (smooth commands: 0.0098 against 0.0226 RMSE at 0.5 on survey); sampling degrades with it, as its
# uncorrelated sampling noise then pays the rate cost on every sample
RATE_WEIGHT = {"linear": 50.0, "mppi": 0.5, "cem": 0.5}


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
    propagation: str = "all"
    prior: str = "none"
    data: str | None = None
    buffer: int = 100
    max_epochs: int | None = 20
    warmup: float = 60.0

    def to_dict(self) -> dict:
        return asdict(self)


def make_controller(cfg: TrackConfig, plant: Plant, model, limits: Limits):
    from mpc.base import CONTROLLERS
    from mpc.predictors import LearnedPredictor, PlantPredictor

    name = cfg.controller
    kind = {"oracle": "mppi", "oracle-linear": "linear"}.get(name, name)
    w = Weights(beta=cfg.beta, rd=RATE_WEIGHT.get(kind, 0.5) if cfg.rate_weight is None else cfg.rate_weight)
    if name in ("pid", "lqr"):
        return CONTROLLERS.create(name, plant, limits)
    pred = PlantPredictor(plant) if name.startswith("oracle") else LearnedPredictor(model, plant.dt)
    kw = dict(horizon=cfg.horizon, weights=w, seed=cfg.seed)
    if kind in ("mppi", "cem"):
        kw.update(samples=cfg.samples, propagation=cfg.propagation)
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


SLOPE_TAU = np.arange(-2.5, 3.0)  # sample times of the 6-point window around j + 1/2, in steps


def transition(z_hist: list, cmd_hist: list, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The learning point of step j = len(z_hist) - 4: x = (nu_j, n_j), y = the mean acceleration over
    [t_j, t_j+1], both from a least-squares line through the measurements z_{j-2} .. z_{j+3} (noise
    std 0.24 sigma / dt instead of 1.41 sigma / dt for a plain difference). None while the window
    is incomplete or has a gap."""
    j = len(z_hist) - 4
    if j < 2 or j >= len(cmd_hist):
        return None
    w = np.array(z_hist[j - 2:j + 4])
    if not np.all(np.isfinite(w)):
        return None
    mean = w.mean(0)
    slope = (SLOPE_TAU @ (w - mean)) / (SLOPE_TAU @ SLOPE_TAU) / dt
    nu_j = mean - 0.5 * dt * slope
    return np.concatenate([nu_j, cmd_hist[j]]), slope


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

    model = learner = None
    if cfg.controller in LEARNED:
        mcfg = ModelConfig(**model_preset(cfg.uq, cfg.strategy))
        model = make_model(cfg.uq, 6, 3, mcfg, seed=cfg.seed)
        strat = make_strategy(cfg.strategy, np.random.default_rng([cfg.seed, 6]), **default_params(cfg.uq, cfg.strategy))
        learner = OnlineLearner(model, strat, cfg.buffer, 6, 3, max_epochs=cfg.max_epochs)
        if cfg.prior == "dagon":
            from dynamics.data import load_dagon, subsampled_sequential

            data = load_dagon(cfg.data)
            tr = subsampled_sequential(len(data)).train
            model.fit(data.X[tr], data.Y[tr], max_epochs=30)
            learner.fitted = True
    controller = make_controller(cfg, plant, model, limits)
    if controller_hook is not None:
        controller = controller_hook(controller)
    excitation = excitation_signal(T, plant, cfg.seed) if (learner is not None and cfg.prior == "none") else None

    cols = {k: np.full(T, np.nan) for k in
            ("t", "ref_u", "ref_v", "ref_r", "u", "v", "r", "est_u", "est_v", "est_r", "n1", "n2", "n3",
             "pred_u", "pred_v", "pred_r", "unc", "uncertainty_in", "stored", "retrained", "solve_ms")}
    status = np.empty(T, dtype=object)
    state = PlantState.zeros(1)
    est = np.zeros(3)
    prev_cmd = np.zeros(3)
    z_hist: list = []
    cmd_hist: list = []
    warm_X: list = []
    warm_Y: list = []
    events = {"fallbacks": 0, "nan_estimates": 0}
    wall0 = time.perf_counter()
    for k in range(T):
        t = k * dt
        z = sensors.measure(state.nu[0], k)
        if np.any(np.isnan(z)):
            events["nan_estimates"] += int(np.isnan(z).all())
        est = np.where(np.isfinite(z), z, est)
        # learn from the transition of step j = k - 3, its acceleration from the measurements around it
        z_hist.append(z)
        point = transition(z_hist, cmd_hist, dt)
        if point is not None:
            x_prev, y = point
            if excitation is not None and len(warm_X) < cfg.buffer:
                warm_X.append(x_prev)
                warm_Y.append(y)
                if len(warm_X) == cfg.buffer:
                    learner.warm_start(np.array(warm_X), np.array(warm_Y))
                    # the first fit is not capped by the real-time budget: train until it converges
                    model.fit(learner.buffer.X, learner.buffer.Y, max_epochs=500, patience=20)
            elif learner is not None and learner.fitted:
                d = learner.observe(x_prev, y)
                cols["stored"][k - 3], cols["retrained"][k - 3] = d.stored, d.retrained
                cols["uncertainty_in"][k - 3] = d.uncertainty
        # act
        refw = window(ref, t, cfg.horizon, dt)
        info = ControlInfo()
        t_act = time.perf_counter()
        if excitation is not None and (learner is None or not learner.fitted):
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
        cmd_hist.append(cmd)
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
