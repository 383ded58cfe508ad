"""CasADi MPC on the learned mean linearised along the previous plan (real-time iteration).

Along the shifted previous plan (x_k, u_k), k < H, the ensemble mean F gives

    x_{k+1} = A_k x_k + B_k u_k + c_k,  A_k = I + dt dF/dx,  B_k = dt dF/du,
    c_k = dt (F - dF/dx x_k - dF/du u_k + bias),

with the Jacobians of all H points from one batched torch call (``torch.func.vmap(jacrev)``). The
QP over (x_1..x_H, u_0..u_{H-1}, slack) is built once with A_k, B_k, c_k, x_0, the reference and the
previous command as CasADi parameters, and solved every step by OSQP (or qpOASES): hard bounds and
rate limits on the commands, state bounds softened by the slack. ``iterations`` > 1 re-linearises
around the new plan and solves again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from dynamics.settings import check_fields, each, ge, opt, within

from .base import CONTROLLERS, ControlInfo, ControllerFacts, Horizon, Limits, ModelKind, Weights, error_scale_opt
from .disturbance import OffsetFree
from .predictors import jacobians, rollout  # noqa: F401  (jacobians: the learned linearisation)

# the soft state bound |u|, |v| [m/s], |r| [rad/s] by default: this margin times the vehicle's steady speed
# envelope (``Limits.speeds``: Dagon 0.596, 0.235, 1.315, so 0.66, 0.26, 1.45; the bound was Dagon's 0.6,
# 0.5, 1.2 for every vehicle). Beyond it no command holds the vehicle, and no learned model has seen data.
ENVELOPE_MARGIN = 1.1


def _bound(v) -> str | None:
    if v is None:
        return None
    if len(v) != 3:
        return f"expected three values (u, v, r), got {len(v)}"
    return each(within(0, 1e3, lo_open=True, why="m/s, m/s, rad/s"))(v)


class SolverFailure(RuntimeError):
    """The QP solver did not return a solution."""


@dataclass(frozen=True)
class LinearSettings:
    """The linearised QP's settings (table ``[linear]``; its oracle and nominal rows use them too)."""

    horizon: Horizon = opt(20, "MPC horizon H (steps)")
    # the QP wants a large rate weight (smooth commands: 0.0098 against 0.0226 RMSE at 0.5 on survey),
    # chosen on the benchmark's tune split (docs/benchmark.md)
    rate_weight: float = opt(20.0, "weight of the command's rate of change in the cost", check=ge(0))
    # u, v, r errors weighed alike, as the score does (RMSE pools them; 3 seeds on survey: oracle-linear
    # 0.0038 against 0.0048 with 0.05 on r)
    error_scale: tuple[float, float, float] = error_scale_opt((0.02, 0.02, 0.02), "QP: 0.02,0.02,0.02")
    relinearise: int = opt(
        1,
        "QP solves per step, each linearised about the last one's plan",
        check=within(1, 20, integer=True, why="each is a QP solve in the step"),
        cli=False,
    )
    solver: str = opt("osqp", "the QP solver", choices=("osqp", "qpoases"), cli=False)
    offset_free: float = opt(
        0.05, "gain of the offset-free disturbance estimate (0: off)", check=within(0, 1), cli=False
    )
    state_bound: tuple[float, float, float] | None = opt(
        None,
        "soft bound on |u|, |v| [m/s], |r| [rad/s] along the plan (default: 1.1 times the vehicle's steady speed "
        "envelope, docs/tracking.md)",
        metavar="U,V,R",
        check=_bound,
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "error_scale", tuple(float(s) for s in self.error_scale))
        if self.state_bound is not None:
            object.__setattr__(self, "state_bound", tuple(float(b) for b in self.state_bound))
        check_fields(self)

    def weights(self, beta: float = 1.0) -> Weights:
        return Weights.from_scales(self.error_scale, rd=self.rate_weight, beta=beta)

    def bound(self, limits: Limits) -> np.ndarray:
        """[3] the soft state bound: ``state_bound`` if set, else ``ENVELOPE_MARGIN`` times the vehicle's
        steady speed envelope ``limits.speeds``; none (inf) where neither is known."""
        if self.state_bound is not None:
            return np.asarray(self.state_bound, dtype=float)
        if limits.speeds is None:
            return np.full(3, np.inf)
        return ENVELOPE_MARGIN * np.asarray(limits.speeds, dtype=float)


@CONTROLLERS.register("linear")
class LinearMPC(ControllerFacts):
    model: ClassVar[ModelKind | None] = "learned"
    planner = "linear"
    Settings = LinearSettings
    table = "linear"

    def __init__(
        self,
        predictor,
        limits: Limits,
        settings: LinearSettings | None = None,
        weights: Weights | None = None,
        seed: int = 0,
    ) -> None:
        """``weights`` (default: from the settings' error scales and rate weight) override the cost;
        ``seed`` is taken for the planners' common signature (the QP draws nothing)."""
        import casadi as ca

        s = settings or LinearSettings()
        self.settings = s
        weights = s.weights() if weights is None else weights
        solver = s.solver
        self.predictor, self.limits, self.H = predictor, limits, int(s.horizon)
        self.weights, self.iterations = weights, int(s.relinearise)
        self.dt = float(predictor.dt)
        self.disturbance = OffsetFree(s.offset_free, self.dt, limits.accel)
        self.scale = np.maximum(np.abs(limits.n_min), np.abs(limits.n_max))
        self.state_bound = bound = s.bound(limits)  # |u|, |v|, |r|, softened by the slack
        H = self.H
        nx = self.nx = int(predictor.nx)  # 3: (u, v, r); a plant model adds the N thruster speeds (their lag)
        nu = self.nu = len(limits.n_min)  # the N thruster commands
        X = ca.SX.sym("X", nx, H)
        U = ca.SX.sym("U", nu, H)
        S = ca.SX.sym("S", 3, H)
        x0 = ca.SX.sym("x0", nx)
        A = ca.SX.sym("A", nx * nx, H)
        B = ca.SX.sym("B", nx * nu, H)
        c = ca.SX.sym("c", nx, H)
        R = ca.SX.sym("ref", 3, H)
        up = ca.SX.sym("uprev", nu)
        q = ca.DM(weights.q)
        sc = ca.DM(self.scale)
        f: ca.SX = ca.SX(0)
        g = []
        prev_x, prev_u = x0, up
        for k in range(H):
            Ak = ca.reshape(A[:, k], nx, nx)
            Bk = ca.reshape(B[:, k], nx, nu)
            g.append(X[:, k] - (Ak @ prev_x + Bk @ U[:, k] + c[:, k]))
            e = X[:3, k] - R[:, k]
            f += (
                ca.sumsqr(ca.sqrt(q) * e)
                + weights.r * ca.sumsqr(U[:, k] / sc)
                + weights.rd * ca.sumsqr((U[:, k] - prev_u) / sc)
            )
            f += 1e4 * ca.sumsqr(S[:, k]) + 1e2 * ca.sum1(S[:, k])
            g.append(U[:, k] - prev_u)  # rate
            g.append(X[:3, k] - S[:, k])  # <= bound
            g.append(X[:3, k] + S[:, k])  # >= -bound
            prev_x, prev_u = X[:, k], U[:, k]
        w = ca.veccat(X, U, S)
        p = ca.veccat(x0, A, B, c, R, up)
        opts: dict = {"printLevel": "none"} if solver == "qpoases" else {}
        if solver == "osqp":
            opts = {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6}}
        self.solver = ca.qpsol(
            "lmpc", solver, {"x": w, "p": p, "f": f, "g": ca.veccat(*g)}, {**opts, "error_on_fail": False}
        )
        n = 3 * H  # the slack: one per state bound
        inf = np.inf
        self.lbx = np.concatenate([np.full(nx * H, -inf), np.tile(limits.n_min, H), np.zeros(n)])
        self.ubx = np.concatenate([np.full(nx * H, inf), np.tile(limits.n_max, H), np.full(n, inf)])
        lbg, ubg = [], []
        for _ in range(H):
            lbg += [np.zeros(nx), -limits.rate, np.full(3, -inf), -bound]
            ubg += [np.zeros(nx), limits.rate, bound, np.full(3, inf)]
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.reset()

    def reset(self) -> None:
        self.plan = np.zeros((self.H, self.nu))
        self.prev = np.zeros(self.nu)
        self.disturbance.reset()
        self._w0: np.ndarray | None = None

    def observe(self, t: float, state, applied: np.ndarray) -> None:
        self.predictor.observe(t, state, applied)

    @property
    def bias(self):  # np.ndarray | None
        """The disturbance added to every predicted step (None: offset-free off)."""
        return self.disturbance.bias if self.disturbance.active else None

    def linearise(self, x0: np.ndarray, plan: np.ndarray):
        """A [H, nx, nx], B [H, nx, N], c [H, nx] along the rollout of ``plan`` from x0 (the predictor's)."""
        return self.predictor.linearise(x0, plan, self.disturbance.bias)

    def act(self, state: np.ndarray, reference: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, ControlInfo]:
        t0 = time.perf_counter()
        x0 = np.asarray(state, dtype=float)
        self.disturbance.update(x0)
        ref = np.asarray(reference, dtype=float)[: self.H]
        plan = np.clip(self.plan, self.limits.n_min, self.limits.n_max)
        for _ in range(self.iterations):
            A, B, c = self.linearise(x0, plan)
            nx = self.nx
            # CasADi reshapes column-major: A[:, k] holds A_k flattened by columns
            p = np.concatenate(
                [
                    self.predictor.initial(x0),
                    A.transpose(0, 2, 1).reshape(self.H, nx * nx).T.ravel(order="F"),
                    B.transpose(0, 2, 1).reshape(self.H, nx * self.nu).T.ravel(order="F"),
                    c.T.ravel(order="F"),
                    ref.T.ravel(order="F"),
                    self.prev,
                ]
            )
            if not np.all(np.isfinite(p)):  # a model's rollout that diverged along the plan
                self._w0 = None
                raise SolverFailure("QP: non-finite linearisation")
            sol = self.solver(
                x0=self._w0 if self._w0 is not None else 0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg
            )
            stats = self.solver.stats()
            w = np.asarray(sol["x"]).ravel()
            if not stats.get("success", False) or not np.all(np.isfinite(w)):
                self._w0 = None  # a failed solve's iterate must not seed the next one
                raise SolverFailure(f"QP solver: {stats.get('return_status', 'failed')}")
            n = nx * self.H
            Xs = w[:n].reshape(self.H, nx)[:, :3]
            plan = w[n : n + self.nu * self.H].reshape(self.H, self.nu)
            self._w0 = w
        cmd = self.limits.clip(plan[0], self.prev)
        self.last_plan = plan  # the solved plan, before the shift (a sampling planner's guide reads it)
        self.prev = cmd
        self.disturbance.expect(Xs[0])
        self.plan = np.vstack([plan[1:], plan[-1:]])
        cost = float(sol["f"])
        return cmd, ControlInfo(
            predicted=np.vstack([x0, Xs]),
            uncertainty=self.uncertainty(x0, plan),
            cost=cost,
            solve_ms=1e3 * (time.perf_counter() - t0),
            status="ok",
            extra={"qp_status": stats.get("return_status", "")},
        )

    report_uncertainty = True  # False: the plan's spread is not computed (a guide's plan needs none)

    def uncertainty(self, x0: np.ndarray, plan: np.ndarray) -> np.ndarray:
        if self.predictor.copies == 1 or not self.report_uncertainty:
            return np.zeros(self.H)
        with torch.no_grad():
            traj = rollout(self.predictor, x0, torch.as_tensor(plan, dtype=torch.float32).unsqueeze(0))[:, 0]
        return traj[:, 1:].std(0, correction=0).mean(-1).double().numpy()


@CONTROLLERS.register("oracle-linear")
class OracleLinear(LinearMPC):
    """The linear MPC on the simulator's own model (its one-period map with the thruster lag as N
    more states, linearised along the plan under the scenario's conditions): the best the QP can do."""

    model = "truth"


@CONTROLLERS.register("nominal-linear")
class NominalLinear(LinearMPC):
    """The linear MPC on the calibrated nominal plant (nominal conditions, its own lag estimate)."""

    model = "nominal"
