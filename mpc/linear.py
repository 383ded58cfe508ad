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
from typing import ClassVar

import numpy as np
import torch

from .base import CONTROLLERS, ControlInfo, ControllerFacts, Limits, ModelKind, Weights
from .disturbance import OffsetFree
from .predictors import rollout

STATE_BOUND = np.array([0.6, 0.5, 1.2])  # |u|, |v| [m/s], |r| [rad/s]: softened


class SolverFailure(RuntimeError):
    """The QP solver did not return a solution."""


def jacobians(predictor, X: torch.Tensor, U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """F [H, 3], dF/dx [H, 3, 3], dF/du [H, 3, 3] of the predictor's mean at the rows (X [H, 3], U [H, 3])."""
    xu = torch.cat([X, U], -1).detach()

    def f(row):
        return predictor.accel_mean(row.unsqueeze(0))[0]

    J = torch.func.vmap(torch.func.jacrev(f))(xu)  # [H, 3, 6]
    with torch.no_grad():
        F = predictor.accel_mean(xu)
    return F, J[:, :, :3], J[:, :, 3:]


@CONTROLLERS.register("linear")
class LinearMPC(ControllerFacts):
    model: ClassVar[ModelKind | None] = "learned"
    planner = "linear"
    # the QP weighs u, v, r errors alike, as the score does (RMSE pools them; 3 seeds on survey:
    # oracle-linear 0.0038 against 0.0048 with 0.05 on r); and it wants a large rate weight (smooth
    # commands: 0.0098 against 0.0226 RMSE at 0.5 on survey)
    default_error_scale = (0.02, 0.02, 0.02)
    default_rate_weight = 50.0

    def __init__(
        self,
        predictor,
        limits: Limits,
        horizon: int = 20,
        weights: Weights = Weights(),
        seed: int = 0,
        solver: str = "osqp",
        iterations: int = 1,
        offset_free: float = 0.05,
    ) -> None:
        import casadi as ca

        self.predictor, self.limits, self.H = predictor, limits, int(horizon)
        self.weights, self.iterations = weights, int(iterations)
        self.dt = float(predictor.dt)
        self.disturbance = OffsetFree(offset_free, self.dt)
        self.scale = np.maximum(np.abs(limits.n_min), np.abs(limits.n_max))
        H = self.H
        X = ca.SX.sym("X", 3, H)
        U = ca.SX.sym("U", 3, H)
        S = ca.SX.sym("S", 3, H)
        x0 = ca.SX.sym("x0", 3)
        A = ca.SX.sym("A", 9, H)
        B = ca.SX.sym("B", 9, H)
        c = ca.SX.sym("c", 3, H)
        R = ca.SX.sym("ref", 3, H)
        up = ca.SX.sym("uprev", 3)
        q = ca.DM(weights.q)
        sc = ca.DM(self.scale)
        f: ca.SX = ca.SX(0)
        g = []
        prev_x, prev_u = x0, up
        for k in range(H):
            Ak = ca.reshape(A[:, k], 3, 3)
            Bk = ca.reshape(B[:, k], 3, 3)
            g.append(X[:, k] - (Ak @ prev_x + Bk @ U[:, k] + c[:, k]))
            e = X[:, k] - R[:, k]
            f += (
                ca.sumsqr(ca.sqrt(q) * e)
                + weights.r * ca.sumsqr(U[:, k] / sc)
                + weights.rd * ca.sumsqr((U[:, k] - prev_u) / sc)
            )
            f += 1e4 * ca.sumsqr(S[:, k]) + 1e2 * ca.sum1(S[:, k])
            g.append(U[:, k] - prev_u)  # rate
            g.append(X[:, k] - S[:, k])  # <= bound
            g.append(X[:, k] + S[:, k])  # >= -bound
            prev_x, prev_u = X[:, k], U[:, k]
        w = ca.veccat(X, U, S)
        p = ca.veccat(x0, A, B, c, R, up)
        opts: dict = {"printLevel": "none"} if solver == "qpoases" else {}
        if solver == "osqp":
            opts = {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6}}
        self.solver = ca.qpsol(
            "lmpc", solver, {"x": w, "p": p, "f": f, "g": ca.veccat(*g)}, {**opts, "error_on_fail": False}
        )
        n = 3 * H
        inf = np.inf
        self.lbx = np.concatenate([np.full(n, -inf), np.tile(limits.n_min, H), np.zeros(n)])
        self.ubx = np.concatenate([np.full(n, inf), np.tile(limits.n_max, H), np.full(n, inf)])
        lbg, ubg = [], []
        for _ in range(H):
            lbg += [np.zeros(3), -limits.rate, np.full(3, -inf), -STATE_BOUND]
            ubg += [np.zeros(3), limits.rate, STATE_BOUND, np.full(3, inf)]
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.reset()

    def reset(self) -> None:
        self.plan = np.zeros((self.H, 3))
        self.prev = np.zeros(3)
        self.disturbance.reset()
        self._w0: np.ndarray | None = None

    @property
    def bias(self):  # np.ndarray | None
        """The disturbance added to every predicted step (None: offset-free off)."""
        return self.disturbance.bias if self.disturbance.active else None

    def linearise(self, x0: np.ndarray, plan: np.ndarray):
        """A [H, 3, 3], B [H, 3, 3], c [H, 3] along the rollout of ``plan`` from x0."""
        U = torch.as_tensor(plan, dtype=torch.float32)
        with torch.no_grad():  # [H, 3] the states at which each step starts
            Xbar = rollout(self.predictor, x0, U.unsqueeze(0)).mean(0)[0, :-1]
        Ft, Jxt, Jut = jacobians(self.predictor, Xbar, U)
        F, Jx, Ju = Ft.double().numpy(), Jxt.double().numpy(), Jut.double().numpy()
        Xb, Ub = Xbar.double().numpy(), plan
        A = np.eye(3) + self.dt * Jx
        B = self.dt * Ju
        c = self.dt * (F - np.einsum("hij,hj->hi", Jx, Xb) - np.einsum("hij,hj->hi", Ju, Ub) + self.disturbance.bias)
        return A, B, c

    def act(self, state: np.ndarray, reference: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, ControlInfo]:
        t0 = time.perf_counter()
        x0 = np.asarray(state, dtype=float)
        self.disturbance.update(x0)
        ref = np.asarray(reference, dtype=float)[: self.H]
        plan = np.clip(self.plan, self.limits.n_min, self.limits.n_max)
        for _ in range(self.iterations):
            A, B, c = self.linearise(x0, plan)
            # CasADi reshapes column-major: A[:, k] holds A_k flattened by columns
            p = np.concatenate(
                [
                    x0,
                    A.transpose(0, 2, 1).reshape(self.H, 9).T.ravel(order="F"),
                    B.transpose(0, 2, 1).reshape(self.H, 9).T.ravel(order="F"),
                    c.T.ravel(order="F"),
                    ref.T.ravel(order="F"),
                    self.prev,
                ]
            )
            sol = self.solver(
                x0=self._w0 if self._w0 is not None else 0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg
            )
            stats = self.solver.stats()
            w = np.asarray(sol["x"]).ravel()
            if not stats.get("success", False) or not np.all(np.isfinite(w)):
                raise SolverFailure(f"QP solver: {stats.get('return_status', 'failed')}")
            n = 3 * self.H
            Xs = w[:n].reshape(self.H, 3)
            plan = w[n : 2 * n].reshape(self.H, 3)
            self._w0 = w
        cmd = self.limits.clip(plan[0], self.prev)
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

    def uncertainty(self, x0: np.ndarray, plan: np.ndarray) -> np.ndarray:
        if self.predictor.copies == 1:
            return np.zeros(self.H)
        with torch.no_grad():
            traj = rollout(self.predictor, x0, torch.as_tensor(plan, dtype=torch.float32).unsqueeze(0))[:, 0]
        return traj[:, 1:].std(0, correction=0).mean(-1).double().numpy()


@CONTROLLERS.register("oracle-linear")
class OracleLinear(LinearMPC):
    """The linear MPC on the simulator's own model: the best the QP planner can do."""

    model = "truth"
