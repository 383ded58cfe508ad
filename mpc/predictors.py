"""What a planner rolls out: the learned model (every member, or one per sample) or a plant model.

A predictor maps states x [C, K, 3] and commands u [K, N] to next states [C, K, 3], C copies of
each of K samples: the ensemble's members (or dropout / flipout passes), or 1 for a plant. Rolled
out over a horizon in torch, float32, one batched model call per step. For the linear MPC a
predictor also linearises its one-period map along a plan (``linearise``), with ``nx`` states.

The plant models (``PlantPredictor``) are what the oracle and nominal rows plan on:

- ``truth=True`` (an oracle): the simulator's own plant (its parameters, its thruster lag and RK4
  sub-steps) under the scenario's conditions at each step of the horizon (faults, current, payload),
  from the true thruster speeds and heading, which the loop hands over before each plan (``observe``);
- ``truth=False`` (the nominal-model MPC): the calibrated nominal plant under nominal conditions,
  never told of a fault, a current, a payload or another vehicle; the thruster speeds it starts from
  are its own estimate, the commands it applied run through its own lag model.
"""

from __future__ import annotations

import numpy as np
import torch

from dynamics.learned.models import DenseParams
from dynamics.plant import fast
from dynamics.plant.equations import NOMINAL, Conditions, Plant


def jacobians(predictor, X: torch.Tensor, U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """F [H, 3], dF/dx [H, 3, 3], dF/du [H, 3, N] of the predictor's mean at the rows (X [H, 3], U [H, N])."""
    xu = torch.cat([X, U], -1).detach()

    def f(row):
        return predictor.accel_mean(row.unsqueeze(0))[0]

    J = torch.func.vmap(torch.func.jacrev(f))(xu)  # [H, 3, 3 + N]
    with torch.no_grad():
        F = predictor.accel_mean(xu)
    return F, J[:, :, :3], J[:, :, 3:]


def dense_jacobians(params: DenseParams, X: torch.Tensor, U: torch.Tensor):
    """F [R, 3], dF/dx [R, 3, 3], dF/du [R, 3, N] of a dense ReLU ensemble's mean (and, for a
    physics-informed model, the nominal plant's) at rows (X [R, 3], U [R, N]), written out:
    J = diag(y_std) W_L^T D_{L-1} ... D_1 W_1^T diag(1 / x_std) per member, D_l the ReLU masks of the
    forward pass, averaged over the members: a few batched products instead of autograd's graph
    (tests/test_mpc.py checks it against autograd)."""
    xm, xs, ym, ys = (
        torch.as_tensor(a, dtype=torch.float32) for a in (params.x_mean, params.x_std, params.y_mean, params.y_std)
    )
    slope = None
    if params.commands is not None:  # the commands through the thrusters' healths, and d(speed)/d(command)
        Ur = U.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            Ue = params.commands.speeds(Ur)
            if Ue is not Ur:
                slope = torch.autograd.grad(Ue.sum(), Ur)[0]  # [R, N]: each speed depends on its command only
        U = Ue.detach()
    with torch.no_grad():
        xu = torch.cat([X, U], -1)
        E = params.layers[0][0].shape[0]
        h = ((xu - xm) / xs).unsqueeze(0).expand(E, -1, -1)  # [E, R, 3 + N]
        masks = []
        for W, b in params.layers[:-1]:
            h = torch.baddbmm(b, h, W).relu_()
            masks.append((h > 0).to(h.dtype))
        WL, bL = params.layers[-1]
        y = torch.baddbmm(bL, h, WL) * ys + ym  # [E, R, 3]
        # J^T, per member and row: [E, R, 3 + N, 3] = diag(1/xs) W1 D1 W2 ... D W_L diag(ys)
        J = (params.layers[0][0] / xs[:, None]).unsqueeze(1)  # [E, 1, 3 + N, h1]
        for (W, _), m in zip(params.layers[1:], masks):
            J = (J * m.unsqueeze(2)) @ W.unsqueeze(1)  # [E, R, 3 + N, h_next]
        J = (J * ys).mean(0).transpose(1, 2)  # [R, 3, 3 + N]
        F = y.mean(0)
        if params.nominal is not None:
            Fn, Jn = _nominal_jacobians(params.nominal, xu)
            F, J = F + Fn, J + Jn
    Ju = J[:, :, 3:] if slope is None else J[:, :, 3:] * slope[:, None, :]
    return F, J[:, :, :3], Ju


def _nominal_eps(n_thrusters: int) -> np.ndarray:
    """Central-difference steps of the nominal plant's Jacobian: velocities, then thruster speeds."""
    return np.array([1e-6] * 3 + [1e-4] * n_thrusters)


def _nominal_jacobians(plant: Plant, xu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """F_nominal [R, 3] and its Jacobian [R, 3, D] (D = 3 + N) by central differences in float64."""
    z = xu.double().numpy()
    R, D = z.shape
    eps = _nominal_eps(D - 3)
    pts = np.concatenate(
        [z[:, None, :] + np.diag(eps)[None], z[:, None, :] - np.diag(eps)[None], z[:, None, :]], 1
    ).reshape(-1, D)  # [R * (2D + 1), D]
    f = plant.accel_batch(pts[:, :3], pts[:, 3:]).reshape(R, 2 * D + 1, 3)
    J = ((f[:, :D] - f[:, D : 2 * D]) / (2 * eps)[None, :, None]).transpose(0, 2, 1)  # [R, 3, D]
    return torch.as_tensor(f[:, 2 * D], dtype=torch.float32), torch.as_tensor(J, dtype=torch.float32)


class LearnedPredictor:
    """nu_{k+1} = nu_k + dt * F(nu_k, n_k) with F the online-learned model, each copy on its own
    trajectory (``copies`` = E for the ensemble)."""

    nx = 3  # the linear MPC's state: (u, v, r)

    def __init__(self, model, dt: float) -> None:
        self.model = model
        self.dt = float(dt)

    @property
    def copies(self) -> int:
        return self.model.copies

    @property
    def ready(self) -> bool:
        return bool(self.model.fitted)

    def observe(self, t: float, state, applied: np.ndarray) -> None:
        """The loop's hook before each plan: a learned model knows nothing the measurements do not say."""

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x [C, K, 3], u [K, N] or [C, K, N] -> [C, K, 3]."""
        if u.dim() == 2:
            u = u.unsqueeze(0).expand(x.shape[0], -1, -1)
        return x + self.dt * self.model.torch_forward(torch.cat([x, u], -1))

    def accel_mean(self, xu: torch.Tensor) -> torch.Tensor:
        """The mean over copies of F at rows xu [R, 3 + N] -> [R, 3] (differentiable: the linear MPC)."""
        c = self.copies
        return self.model.torch_forward(xu.unsqueeze(0).expand(c, -1, -1)).mean(0)

    def initial(self, x0: np.ndarray) -> np.ndarray:
        return np.asarray(x0, dtype=float)

    def linearise(self, x0: np.ndarray, plan: np.ndarray, bias: np.ndarray):
        """A [H, 3, 3], B [H, 3, N], c [H, 3] of the ensemble mean's Euler step along the rollout of
        ``plan`` [H, N] from x0: A_k = I + dt dF/dx, B_k = dt dF/du, c_k = dt (F - F_x x - F_u u + bias)
        (the Jacobians of all H points from one batched torch call)."""
        U = torch.as_tensor(plan, dtype=torch.float32)
        with torch.no_grad():  # [H, 3] the states at which each step starts
            Xbar = rollout(self, x0, U.unsqueeze(0)).mean(0)[0, :-1]
        params = self.model.dense_params()
        if params is not None:
            Ft, Jxt, Jut = dense_jacobians(params, Xbar, U)
        else:
            Ft, Jxt, Jut = jacobians(self, Xbar, U)
        F, Jx, Ju = Ft.double().numpy(), Jxt.double().numpy(), Jut.double().numpy()
        Xb, Ub = Xbar.double().numpy(), plan
        A = np.eye(3) + self.dt * Jx
        B = self.dt * Ju
        c = self.dt * (F - np.einsum("hij,hj->hi", Jx, Xb) - np.einsum("hij,hj->hi", Ju, Ub) + bias)
        return A, B, c


def _plant_eps(n_thrusters: int) -> np.ndarray:
    """Central-difference steps of the plant's linearisation: velocities, thruster speeds, commands."""
    return np.array([1e-6] * 3 + [1e-4] * (2 * n_thrusters))


class PlantPredictor:
    """A plant as the planner's model: the simulator's truth (an oracle) or the nominal plant (see the
    module docstring). ``scenario`` gives the conditions over the horizon (None: nominal)."""

    copies = 1
    ready = True

    def __init__(self, plant: Plant, scenario=None, truth: bool = False) -> None:
        self.plant, self.scenario, self.truth = plant, scenario, bool(truth)
        self.dt = plant.dt
        self.t = 0.0
        self.N = plant.params.n_thrusters
        # the linear MPC's state: (u, v, r) and the N actual thruster speeds (the lag carries them over)
        self.nx = 3 + self.N
        self.n = np.zeros(self.N)  # the thruster speeds at the start of the coming period
        self.psi = 0.0  # the heading (a current's direction in the body frame depends on it)

    def observe(self, t: float, state, applied: np.ndarray) -> None:
        """Before each plan: the oracle reads the true thruster speeds and heading; the nominal model
        runs the command applied over the last period through its own lag model."""
        if self.truth:
            self.n, self.psi = np.asarray(state.n[0], dtype=float).copy(), float(state.pose[0, 2])
        elif t > 0:
            h = self.dt / self.plant.substeps
            n = self.n[None]
            for _ in range(self.plant.substeps):
                n = self.plant.thruster_update(n, np.asarray(applied, dtype=float)[None], h)
            self.n = n[0]
        self.t = float(t)

    def conditions(self, H: int) -> list[Conditions]:
        """The conditions of the H coming periods (what the model assumes about them)."""
        if self.scenario is None:
            return [NOMINAL] * H
        return [self.scenario.conditions(self.t + k * self.dt, self.N) for k in range(H)]

    def initial(self, x0: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(x0, dtype=float), self.n])

    # below this many sequences the rollout runs in numpy (float64): a few samples cost per-operation
    # overhead only, which numpy's is a fraction of torch's (the plan's own rollout, K = 1)
    NUMPY_BELOW = 64
    # the compiled periods (dynamics/plant/fast.py) where they can be built (looked up at the first
    # plan): several times the numpy or torch path on the sampling planner's sequences (bench/bench_mpc.py)
    _native: bool | None = None

    @property
    def native(self) -> bool:
        if self._native is None:
            PlantPredictor._native = fast.available()
        return bool(self._native)

    @native.setter
    def native(self, on: bool) -> None:
        self._native = on

    def rollout(self, x0, U: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """States [1, K, H + 1, 3] from x0 [3] under command sequences U [K, H, N] (torch, U's dtype)."""
        K, H, _ = U.shape
        if self.native:
            x = x0.double().numpy() if isinstance(x0, torch.Tensor) else np.asarray(x0, dtype=float)
            drift = None if bias is None else self.dt * np.asarray(bias, dtype=float).reshape(3)
            conds = self.conditions(H)
            traj = fast.periods(self.plant, x.reshape(3), self.n, self.psi, U.double().numpy(), conds, drift)[0]
            return torch.as_tensor(traj, dtype=U.dtype).unsqueeze(0)
        if K < self.NUMPY_BELOW:
            return torch.as_tensor(self.rollout_numpy(x0, U.double().numpy(), bias), dtype=U.dtype)
        f = lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=U.dtype)  # noqa: E731
        nu = (x0.to(U.dtype) if isinstance(x0, torch.Tensor) else f(x0)).reshape(1, 3).expand(K, 3)
        n = f(self.n).reshape(1, self.N).expand(K, self.N)
        psi = torch.full((K,), self.psi, dtype=U.dtype)
        out = [nu]
        for k, cond in enumerate(self.conditions(H)):
            nu, n, psi = self.plant.period(nu, n, psi, U[:, k], cond)
            if bias is not None:
                nu = nu + self.dt * bias
            out.append(nu)
        return torch.stack(out, 1).unsqueeze(0)

    def rollout_numpy(self, x0, U: np.ndarray, bias=None) -> np.ndarray:
        """The same rollout in numpy float64: [1, K, H + 1, 3]."""
        K, H, _ = U.shape
        x = x0.double().numpy() if isinstance(x0, torch.Tensor) else np.asarray(x0, dtype=float)
        nu = np.broadcast_to(x.reshape(1, 3), (K, 3))
        n = np.broadcast_to(self.n.reshape(1, self.N), (K, self.N))
        psi = np.full(K, self.psi)
        drift = None if bias is None else self.dt * np.asarray(bias, dtype=float).reshape(3)
        out = [nu]
        for k, cond in enumerate(self.conditions(H)):
            nu, n, psi = self.plant.period(nu, n, psi, U[:, k], cond)
            if drift is not None:
                nu = nu + drift
            out.append(nu)
        return np.stack(out, 1)[None]

    def linearise(self, x0: np.ndarray, plan: np.ndarray, bias: np.ndarray):
        """z_{k+1} = A_k z_k + B_k u_k + c_k with z = (nu, n) [3 + N]: the one-period map (RK4 sub-steps,
        lag, the conditions of that period) by central differences along the rollout of ``plan`` from
        (x0, n, psi), in float64: A [H, 3 + N, 3 + N], B [H, 3 + N, N], c [H, 3 + N]."""
        plan = np.asarray(plan, dtype=float)
        H = len(plan)
        N, nz = self.N, self.nx
        conds = self.conditions(H)
        Z = np.zeros((H + 1, nz))
        psi = np.zeros(H + 1)
        Z[0], psi[0] = self.initial(x0), self.psi
        drift = self.dt * np.asarray(bias, dtype=float)
        period = self._period
        for k in range(H):
            nu, n, p = period(Z[k, None, :3], Z[k, None, 3:], psi[k : k + 1], plan[k : k + 1], conds[k])
            Z[k + 1, :3], Z[k + 1, 3:], psi[k + 1] = nu[0] + drift, n[0], p[0]
        # one batch per distinct condition: +-eps along each of the D = 3 + 2N inputs at every step's point
        eps = _plant_eps(N)
        D = len(eps)
        A, B, c = np.zeros((H, nz, nz)), np.zeros((H, nz, N)), np.zeros((H, nz))
        delta = np.concatenate([np.diag(eps), -np.diag(eps)])  # [2D, D]
        groups: dict[int, list[int]] = {}
        for k, cond in enumerate(conds):
            first = next((j for j in groups if _same(conds[j], cond)), k)
            groups.setdefault(first, []).append(k)
        for ks in groups.values():
            base = np.concatenate([Z[ks], plan[ks]], 1)  # [m, D]
            pts = (base[:, None, :] + delta[None]).reshape(-1, D)  # [m * 2D, D]
            nu, n, _ = period(pts[:, :3], pts[:, 3:nz], np.repeat(psi[ks], 2 * D), pts[:, nz:], conds[ks[0]])
            out = np.concatenate([nu, n], 1).reshape(len(ks), 2 * D, nz)
            J = (out[:, :D] - out[:, D:]) / (2 * eps)[None, :, None]  # [m, D, 3 + N]: d out / d input
            for i, k in enumerate(ks):
                A[k], B[k] = J[i, :nz].T, J[i, nz:].T
                c[k] = Z[k + 1] - A[k] @ Z[k] - B[k] @ plan[k]
        return A, B, c

    def _period(self, nu, n, psi, cmd, cond: Conditions):
        """One period of a batch of states (``Plant.period``), compiled where it can be."""
        if not self.native:
            return self.plant.period(nu, n, psi, cmd, cond)
        out, n1, p1 = fast.periods(self.plant, nu, n, psi, np.asarray(cmd, dtype=float)[:, None], [cond])
        return out[:, 1], n1, p1


def _same(a: Conditions, b: Conditions) -> bool:
    return a is b or all(
        np.array_equal(getattr(a, f), getattr(b, f)) for f in ("efficiency", "stuck", "dM", "current", "tau_extra")
    )


def fused_rollout(
    params: DenseParams, dt: float, x0, U: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """The learned predictor's rollout [E, K, H + 1, 3] for a dense ensemble (``params`` from the
    model's ``dense_params()``), computed in a features-by-samples layout (activations [E, features,
    K]: the small output layer becomes a short-and-wide matmul, the concatenation of state and command
    a cheap copy), with the input standardisation folded into the first layer and the output scaling,
    dt and ``bias`` into the last. Equal to the generic rollout to float32 rounding (tests/test_mpc.py)."""
    xm, xs, ym, ys = (
        torch.as_tensor(a, dtype=torch.float32) for a in (params.x_mean, params.x_std, params.y_mean, params.y_std)
    )
    (W1, b1), *mid, (WL, bL) = params.layers
    W1t = (W1 / xs[:, None]).transpose(1, 2).contiguous()  # [E, h, 3 + N]
    b1t = (b1 - ((xm / xs) @ W1).unsqueeze(1)).transpose(1, 2).contiguous()  # [E, h, 1]
    midt = [(W.transpose(1, 2).contiguous(), b.transpose(1, 2).contiguous()) for W, b in mid]
    WLt = (WL * (ys * dt)).transpose(1, 2).contiguous()  # [E, 3, h]
    bLt = ((bL * ys + ym + (0.0 if bias is None else bias)) * dt).transpose(1, 2).contiguous()  # [E, 3, 1]
    E = W1.shape[0]
    if params.commands is not None:  # the commands through the thrusters' healths
        U = params.commands.speeds(U)
    K, H, N = U.shape
    Ut = U.permute(1, 2, 0).unsqueeze(1).expand(H, E, N, K)  # [H, E, N, K]
    x = torch.as_tensor(np.asarray(x0, dtype=np.float32)).reshape(1, 3, 1).expand(E, 3, K)
    nominal = params.nominal
    if nominal is not None:  # physics-informed: + dt * F_nominal(x, u), in the same layout
        from dynamics.plant.equations import NOMINAL

        Q, D1, D2, _, _ = nominal.folded(NOMINAL, U)
        WqT = (torch.cat([Q, D1, D2], 0) * dt).T.contiguous()  # [3, 15]
        # the thrust part depends on the commands only: every step's at once, F_nominal(0, u)
        Tn = nominal.accel_batch(torch.zeros(K * H, 3, dtype=U.dtype), U.reshape(K * H, N)) * dt
        Tn = Tn.reshape(K, H, 3).permute(1, 2, 0).contiguous()  # [H, 3, K]
    out = torch.empty(E, H + 1, 3, K)
    out[:, 0] = x
    for k in range(H):
        h = torch.baddbmm(b1t, W1t, torch.cat([x, Ut[k]], 1)).relu_()
        for W, b in midt:
            h = torch.baddbmm(b, W, h).relu_()
        if nominal is not None:
            feats = torch.cat([(x.unsqueeze(2) * x.unsqueeze(1)).reshape(E, 9, K), x, x.abs() * x], 1)
            x = torch.baddbmm(x + bLt + Tn[k], WLt, h) + torch.matmul(WqT, feats)
        else:
            x = torch.baddbmm(x + bLt, WLt, h)
        out[:, k + 1] = x
    return out.permute(0, 3, 1, 2)


def rollout(
    predictor,
    x0: np.ndarray | torch.Tensor,
    U: torch.Tensor,
    copies: int | None = None,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """States [C, K, H + 1, 3] from x0 [3] under command sequences U [K, H, N]; ``bias`` [3] is an
    acceleration added at every step (the offset-free MPC's disturbance estimate)."""
    if isinstance(predictor, PlantPredictor):
        return predictor.rollout(x0, U, bias)
    C = predictor.copies if copies is None else copies
    if isinstance(predictor, LearnedPredictor) and copies is None:
        params = predictor.model.dense_params()
        if params is not None:
            return fused_rollout(params, predictor.dt, x0, U, bias)
    K, H, _ = U.shape
    x = (
        torch.as_tensor(np.asarray(x0, dtype=np.float32) if not isinstance(x0, torch.Tensor) else x0, dtype=U.dtype)
        .reshape(1, 1, 3)
        .expand(C, K, 3)
    )
    out = [x]
    for k in range(H):
        x = predictor.step(x, U[:, k])
        if bias is not None:
            x = x + predictor.dt * bias
        out.append(x)
    return torch.stack(out, 2)
