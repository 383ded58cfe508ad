"""Estimators by name, behind one protocol: ``reset(x0, P0)``, ``step(u, z) -> (x [3], P [3, 3])``.

- ``ukf-learned-q`` (the mission): the learned mean as process model, Q_k = diag(c dt^2 sigma^2) + Q_floor
  from the ensemble's own predicted std at the estimate (or, with ``q_mode="sigma"``, the spread
  through the sigma points), c
  larger on an axis with no measurement this step (``estimation.process``);
- ``ukf-fixed-q``: the learned mean with a fixed Q (chosen by ``estimation.tuning`` on a calibration run);
- ``ukf-physics``: the calibrated plant as process model, fixed Q;
- ``random-walk``: no model (nu stays), fixed Q;
- ``raw``: the measurement itself, holding the last value where one is missing, P = R (a
  missing axis keeps its last variance plus ``Q`` per step).

The learned filters predict with the random walk (and its Q) until the model has been fitted.
u [N] is the thruster input held over the step that ends at z [3] (NaN: missing).

What an estimator is, is declared on its class: ``needs_model`` (it runs on the online-learned model),
``tuned`` (a calibration run picks its fixed Q, or for ``ukf-learned-q`` its floor and dropout scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from dynamics.plant.scaling import speed_ratio, vehicle_speeds
from dynamics.registry import Registry
from dynamics.settings import check_fields, each, ge, gt, opt, within

from .process import LearnedProcess, PlantProcess, RandomWalk
from .ukf import UKF

# defaults where no calibration run picks them (``auv track``): what the calibration of ``auv estimate``
# picks on the simulated Dagon (README). Fixed Q as an acceleration std per axis [m/s^2, m/s^2,
# rad/s^2], Q = diag(dt^2 g^2); the learned filter's floor under its own Q (what the ensemble
# cannot know: sensor-noise-driven fit error, process noise, the thruster lag) and the scale of
# its variance. These are Dagon's and stay absolute on every vehicle: scaled by the vehicle's full-thrust
# acceleration over Dagon's (x53-106 on the BlueROV2 Heavy) the BlueROV2's `auv track` went from RMSE 0.002
# to 0.26, and even the floor its own calibration picks (about 3x, 2.5x, 13x these) made it 7x worse
# (docs/plant.md, "Vehicle-scaled constants"). The initial covariances scale with the speed envelope
# (``EstimatorContext.speed_scale``), the calibration's grid reaches up by the thrust (``tuning.grid_for``).
DEFAULT_G = np.array([0.02, 0.02, 0.045])
DEFAULT_FLOOR_G = np.array([0.02, 0.02, 0.04])
DEFAULT_DROPOUT_INFLATION = np.array([16.0, 16.0, 2.0])


@dataclass(frozen=True)
class UKFSettings:
    """The filters' settings (table ``[ukf]``): the fixed Q and the learned Q's floor and dropout scale
    where no calibration run picks them, how the learned Q is formed, and the unscented transform's."""

    g: tuple[float, float, float] = opt(
        tuple(DEFAULT_G),
        "fixed Q as an acceleration std per axis [m/s^2, m/s^2, rad/s^2]",
        check=each(gt(0)),
        cli=False,
    )
    floor_g: tuple[float, float, float] = opt(
        tuple(DEFAULT_FLOOR_G), "the learned Q's floor, as an acceleration std per axis", check=each(ge(0)), cli=False
    )
    dropout_inflation: tuple[float, float, float] = opt(
        tuple(DEFAULT_DROPOUT_INFLATION),
        "scale of the learned variance on an axis not measured",
        check=each(gt(0)),
        cli=False,
    )
    q_mode: str = opt(
        "estimate",
        "learned Q from the std at the estimate, or the spread through the sigma points",
        choices=("estimate", "sigma"),
    )
    ut_mean: bool = opt(True, "the UKF's predicted mean as the weighted mean of the images (else the central image)")
    ut_alpha: float = opt(0.5, "unscented transform: alpha", check=gt(0), cli=False)
    ut_beta: float = opt(2.0, "unscented transform: beta", check=ge(0), cli=False)
    ut_kappa: float = opt(
        0.0, "unscented transform: kappa", check=within(-2, 100, why="3 + kappa > 0 for the 3 states"), cli=False
    )
    cross_update: bool = opt(False, "a partial measurement also corrects the unmeasured components", cli=False)
    residual_shrink: float = opt(
        0.0,
        "with a physics prior: the learned filter's residual weighted by m^2 / (m^2 + k s^2) per axis (its mean m, "
        "its members' spread s; 0: the residual as it is)",
        check=within(0, 100, why="a weight on the members' variance"),
        metavar="K",
    )

    def __post_init__(self) -> None:
        for name in ("g", "floor_g", "dropout_inflation"):
            object.__setattr__(self, name, tuple(float(x) for x in getattr(self, name)))
        check_fields(self)

    def context(self, dt: float, R: np.ndarray, model=None, plant=None, **overrides) -> EstimatorContext:
        """An estimator's context: these settings, with ``overrides`` (a calibration's g, floor_g,
        dropout_inflation) of its own. With ``plant``, the context's ``speed_scale`` is its speed
        envelope over Dagon's (exactly 1 on Dagon): the scale of the initial covariances."""
        speeds = np.ones(3) if plant is None else speed_ratio(vehicle_speeds(plant))
        kw = dict(
            g=np.asarray(self.g),
            floor_g=np.asarray(self.floor_g),
            speed_scale=speeds,
            dropout_inflation=np.asarray(self.dropout_inflation),
            q_mode=self.q_mode,
            central_mean=not self.ut_mean,
            alpha=self.ut_alpha,
            beta=self.ut_beta,
            kappa=self.ut_kappa,
            cross_update=self.cross_update,
            residual_shrink=self.residual_shrink,
        )
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return EstimatorContext(dt=dt, R=R, model=model, plant=plant, **kw)  # type: ignore[arg-type]


@dataclass
class EstimatorContext:
    """What an estimator may use: dt, R [3, 3]; model (the online-learned one) and plant (the
    calibrated one) where there are; g [3] the fixed-Q acceleration std; UKF settings."""

    dt: float
    R: np.ndarray
    model: object | None = None
    plant: object | None = None
    g: np.ndarray = field(default_factory=lambda: DEFAULT_G.copy())
    floor_g: np.ndarray = field(default_factory=lambda: DEFAULT_FLOOR_G.copy())
    q_mode: str = "estimate"
    inflation: object = 1.0  # scale of the learned variance on a measured axis, scalar or [3]
    dropout_inflation: object = field(default_factory=lambda: DEFAULT_DROPOUT_INFLATION.copy())  # ... on a missing one
    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0
    cross_update: bool = False  # False: a partial measurement corrects only its own components
    central_mean: bool = False  # the predicted mean from the central sigma point (estimation.ukf)
    residual_shrink: float = 0.0  # the learned filter's residual weighted by its members' agreement (process.py)
    # the vehicle's speed envelope over Dagon's [3]: the initial covariances (0.01 and 0.04 (m/s)^2 on Dagon)
    speed_scale: np.ndarray = field(default_factory=lambda: np.ones(3))

    @property
    def P0(self) -> np.ndarray:
        """[3, 3] the UKF's covariance before its first reset: 0.01 (m/s)^2 per axis on Dagon."""
        return np.diag(0.01 * np.asarray(self.speed_scale, dtype=float) ** 2)

    def Q(self, g=None) -> np.ndarray:
        g = self.g if g is None else np.asarray(g, dtype=float)
        return np.diag((self.dt * g) ** 2)


@runtime_checkable
class Estimator(Protocol):
    needs_model: ClassVar[bool]
    tuned: ClassVar[bool]
    repairs: int
    nis: float  # of the last update (NaN: none)
    nz: int  # measurements in the last update

    def reset(self, x0: np.ndarray, P0: np.ndarray) -> None: ...

    def step(self, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def set_disturbance(self, bias: np.ndarray) -> None:
        """An acceleration [3] the process model should add (the offset-free MPC's estimate)."""
        ...


class EstimatorFacts:
    """What an estimator is, declared on its class."""

    needs_model: ClassVar[bool] = False  # runs on the online-learned model
    tuned: ClassVar[bool] = False  # a calibration run picks its fixed Q (or its floor and dropout scale)
    needs_truth: ClassVar[bool] = False  # the simulator hands it the true state each step (``truth``)


ESTIMATORS: Registry[type[EstimatorFacts]] = Registry("estimator", group="auv.estimators")


class _UKFEstimator(EstimatorFacts):
    """A UKF whose process model falls back to the random walk while ``process.ready`` is False."""

    tuned = True

    def __init__(self, ctx: EstimatorContext, process, Q: np.ndarray | None) -> None:
        self.ctx, self.process = ctx, process
        self.fallback = RandomWalk()
        self.Q_fixed = ctx.Q() if Q is None else Q
        self.ukf = UKF(
            self._fx,
            ctx.dt,
            ctx.R,
            Q=self.Q_fixed,
            P0=ctx.P0,
            alpha=ctx.alpha,
            beta=ctx.beta,
            kappa=ctx.kappa,
            cross_update=ctx.cross_update,
            central_mean=ctx.central_mean,
        )
        if isinstance(process, LearnedProcess):
            process.weights = self.ukf.kf.Wc

    def _fx(self, sigmas, dt, u):
        if self.process.ready:
            return self.process(sigmas, dt, u)
        return self.fallback(sigmas, dt, u)[0], self.ctx.Q()

    @property
    def repairs(self) -> int:
        return self.ukf.repairs

    @property
    def x(self) -> np.ndarray:
        return self.ukf.x

    @property
    def P(self) -> np.ndarray:
        return self.ukf.P

    @property
    def nis(self) -> float:
        return self.ukf.nis

    @property
    def nz(self) -> int:
        return self.ukf.nz

    def reset(self, x0, P0) -> None:
        self.ukf.kf.x = np.asarray(x0, dtype=float).copy()
        self.ukf.kf.P = np.asarray(P0, dtype=float).copy()

    def set_disturbance(self, bias: np.ndarray) -> None:
        if isinstance(self.process, LearnedProcess):
            self.process.bias = np.asarray(bias, dtype=float).reshape(3)

    def step(self, u, z):
        if isinstance(self.process, LearnedProcess):
            self.process.missing = ~np.isfinite(np.asarray(z, dtype=float))
        return self.ukf.step(u, z)


@ESTIMATORS.register("ukf-learned-q")
class LearnedQ(_UKFEstimator):
    needs_model = True

    def __init__(self, ctx: EstimatorContext) -> None:
        if ctx.model is None:
            raise ValueError("estimator 'ukf-learned-q' needs a learned model")
        proc = LearnedProcess(
            ctx.model,
            q=ctx.q_mode,
            q_floor=ctx.Q(ctx.floor_g),
            inflation=ctx.inflation,
            dropout_inflation=ctx.dropout_inflation,
            shrink=ctx.residual_shrink,
        )
        super().__init__(ctx, proc, None)


@ESTIMATORS.register("ukf-fixed-q")
class FixedQ(_UKFEstimator):
    needs_model = True

    def __init__(self, ctx: EstimatorContext) -> None:
        if ctx.model is None:
            raise ValueError("estimator 'ukf-fixed-q' needs a learned model")
        super().__init__(ctx, LearnedProcess(ctx.model, q="fixed"), None)


@ESTIMATORS.register("ukf-physics")
class Physics(_UKFEstimator):
    def __init__(self, ctx: EstimatorContext) -> None:
        if ctx.plant is None:
            raise ValueError("estimator 'ukf-physics' needs the calibrated plant")
        super().__init__(ctx, PlantProcess(ctx.plant), None)  # type: ignore[arg-type]


@ESTIMATORS.register("random-walk")
class Walk(_UKFEstimator):
    def __init__(self, ctx: EstimatorContext) -> None:
        super().__init__(ctx, RandomWalk(), None)


@ESTIMATORS.register("raw")
class Raw(EstimatorFacts):
    """The measurement as the estimate (what ``auv track`` did before the filter)."""

    repairs = 0
    nis = float("nan")  # no innovation
    nz = 0

    def __init__(self, ctx: EstimatorContext) -> None:
        self.ctx = ctx
        self.reset(np.zeros(3), ctx.R.copy())

    def reset(self, x0, P0) -> None:
        self.x = np.asarray(x0, dtype=float).copy()
        self.P = np.asarray(P0, dtype=float).copy()

    def set_disturbance(self, bias: np.ndarray) -> None:
        pass  # no process model

    def step(self, u, z):
        z = np.asarray(z, dtype=float)
        have = np.isfinite(z)
        self.nz = int(have.sum())
        d = np.diag(self.P) + np.diag(self.ctx.Q())
        d = np.where(have, np.diag(self.ctx.R), d)
        self.x = np.where(have, z, self.x)
        self.P = np.diag(d)
        return self.x.copy(), self.P.copy()


@ESTIMATORS.register("truth")
class TrueState(EstimatorFacts):
    """The simulated vehicle's true velocities, handed over by the closed loop before each step (``truth``):
    what the bound oracle acts on. Only a simulator has it."""

    needs_truth = True
    repairs = 0
    nis = float("nan")
    nz = 0

    def __init__(self, ctx: EstimatorContext) -> None:
        self.ctx = ctx
        self.truth: np.ndarray | None = None
        self.x = np.zeros(3)

    def reset(self, x0, P0) -> None:
        self.x = np.asarray(x0, dtype=float).copy()

    def set_disturbance(self, bias: np.ndarray) -> None:
        pass  # no process model

    def step(self, u, z):
        if self.truth is None:
            raise RuntimeError("estimator 'truth' runs only in a simulation that hands it the true state")
        self.x = np.asarray(self.truth, dtype=float).copy()
        return self.x.copy(), np.zeros((3, 3))


def make_estimator(name: str, ctx: EstimatorContext) -> Estimator:
    return ESTIMATORS.create(name.lower(), ctx)
