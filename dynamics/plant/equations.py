"""The 3-DOF horizontal-plane plant of a vehicle (Dagon's by default) in Fossen's form, vectorised over a
batch of states, for any number N of thrusters (the vehicle file's [[thruster]] tables).

    M nu_r_dot + C(nu_r) nu_r + D(nu_r) nu_r = e * B g(n) + L(nu_r) nu_r + tau_bias,
    nu_r = nu - nu_c,   nu_dot = nu_r_dot + (r v_c, -r u_c, 0)

with nu = (u, v, r) over the ground, nu_c the water current in the body frame, e the per-thruster
efficiency (faults). The same functions take numpy arrays or torch tensors of shape [..., 3] (thruster
speeds [..., N]), so
the oracle MPC rolls out thousands of states through exactly this code. Integration is RK4 with
``params.substeps`` steps per control period; the thruster speeds follow their commands with a
first-order lag, a rate limit and saturation, held constant inside each RK4 sub-step.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .params import PlantParams


def _xp(x):
    return torch if isinstance(x, torch.Tensor) else np


@dataclass
class PlantState:
    """nu [K, 3] velocities, n [K, N] actual thruster speeds, pose [K, 3] = (x, y, psi), t [s], for a batch
    of K states of a vehicle with N thrusters."""

    nu: np.ndarray
    n: np.ndarray
    pose: np.ndarray
    t: float = 0.0

    @classmethod
    def zeros(cls, batch: int = 1, n_thrusters: int = 3) -> PlantState:
        """At rest; ``n_thrusters`` the vehicle's N (``plant.params.n_thrusters``; 3: Dagon's)."""
        return cls(np.zeros((batch, 3)), np.zeros((batch, n_thrusters)), np.zeros((batch, 3)), 0.0)

    @classmethod
    def at(cls, nu, n=None, n_thrusters: int = 3) -> PlantState:
        """At velocities nu [3] or [K, 3]; speeds n [N] or [K, N] (None: zero, N = ``n_thrusters``)."""
        nu = np.atleast_2d(np.asarray(nu, dtype=float))
        n = np.zeros((len(nu), n_thrusters)) if n is None else np.atleast_2d(np.asarray(n, dtype=float))
        return cls(nu.copy(), n.copy(), np.zeros_like(nu), 0.0)

    def copy(self) -> PlantState:
        return PlantState(self.nu.copy(), self.n.copy(), self.pose.copy(), self.t)


@dataclass(frozen=True)
class Conditions:
    """What the environment and the faults impose at one instant.

    efficiency [N]: thrust multiplier per thruster (1 healthy, 0 failed); stuck [N] bool: the speed
    is held at zero; dM [3, 3] added to M (payload); current (Vx, Vy) in the world frame [m/s];
    tau_extra [3] extra force (N, N, N m). The defaults hold for any N: efficiency and stuck are
    scalars (every thruster healthy), broadcast against the N thrusters.
    """

    efficiency: np.ndarray = field(default_factory=lambda: np.array(1.0))
    stuck: np.ndarray = field(default_factory=lambda: np.array(False))
    dM: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    current: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tau_extra: np.ndarray = field(default_factory=lambda: np.zeros(3))


NOMINAL = Conditions()


class Plant:
    """The plant of one parameter set (a vehicle file); see the module docstring for the equations."""

    def __init__(self, params: PlantParams) -> None:
        self.params = params
        self.dt = float(params.dt)
        self.substeps = int(params.substeps)
        k = np.array([[t.k_fwd_lin, t.k_fwd_quad, t.k_rev_lin, t.k_rev_quad] for t in params.thrusters])
        self._np = {
            "M": params.M,
            "Minv": np.linalg.inv(params.M),
            "d_lin": params.d_lin,
            "d_quad": params.d_quad,
            "lift": params.lift,
            "B": params.B,
            "k": k,
            "dz": params.thruster_array("dead_zone"),  # [N] the dead bands (0: none)
            "bias": params.tau_bias,
        }
        self._dead = bool(np.any(self._np["dz"] > 0))
        self._torch: dict = {}
        self._mass_cache: dict = {}
        self._scalar_cache: dict = {}
        self.n_min = params.n_min
        self.n_max = params.n_max
        self.tau_lag = params.thruster_array("tau")
        self.rate_limit = params.thruster_array("rate_limit")

    # -- constants in the caller's array type ---------------------------------------------------
    def _c(self, like):
        if not isinstance(like, torch.Tensor):
            return self._np
        key = (like.dtype, like.device)
        if key not in self._torch:
            self._torch[key] = {
                k: torch.as_tensor(v, dtype=like.dtype, device=like.device) for k, v in self._np.items()
            }
        return self._torch[key]

    # -- forces -----------------------------------------------------------------------------------
    def gains(self, n):
        """g(n) [..., N]: each thruster's thrust (N) at speeds n [..., N], the asymmetric quadratic of its
        curve, past its dead band where it has one (taken at sign(n) max(|n| - d, 0); numpy or torch)."""
        xp, c = _xp(n), self._c(n)
        k = c["k"]
        if self._dead:
            n = xp.sign(n) * xp.clip(xp.abs(n) - c["dz"], 0.0, None)
        na = xp.abs(n)
        return xp.where(n >= 0, k[:, 0] * n + k[:, 1] * n * na, k[:, 2] * n + k[:, 3] * n * na)

    def speeds_for(self, n, h):
        """Speeds [..., N] at which each thruster gives h [N] (>= 0) times its thrust at speeds n [..., N]:
        a thruster's effectiveness as a change of its speed (numpy or torch, differentiable; h = 1 gives n,
        h = 0 a speed of no thrust). Per direction |g| = m (a + b m) past the dead band, m = |n| - d, so
        m' = m 2 h (a + b m) / (a + sqrt(a^2 + 4 b h m (a + b m)))."""
        xp, c = _xp(n), self._c(n)
        k, dz = c["k"], c["dz"]
        h = torch.as_tensor(h, dtype=n.dtype) if xp is torch else np.asarray(h, dtype=float)
        fwd = n >= 0
        a = xp.where(fwd, k[:, 0], k[:, 2])
        b = xp.where(fwd, k[:, 1], k[:, 3])
        m = xp.clip(xp.abs(n) - dz, 1e-6, None)  # (the ratio's limit at m = 0: h where a > 0, sqrt(h) where not)
        tm = a + b * m
        ratio = 2 * h * tm / (a + xp.sqrt(a * a + 4 * b * h * m * tm) + 1e-30)
        beyond = n - xp.sign(n) * xp.clip(xp.abs(n), None, dz)  # the signed speed past the band (n where none)
        return n - beyond * (1 - ratio)

    def thrust_map(self) -> np.ndarray:
        """G [N, 3]: the accelerations per unit thrust of each thruster, B^T M^-T (nominal conditions)."""
        return self._np["B"].T @ self._np["Minv"].T

    def with_thrust_map(self, G: np.ndarray) -> Plant:
        """This plant with the accelerations per unit thrust G [N, 3] (B replaced by M G^T; masses,
        damping, lift, bias and the thrusters' curves, limits and lags kept). The folded matrices and
        constants already computed are carried over with the new B. Its ``params`` stay this plant's
        (their B is not the new one's): use the plant's own methods."""
        p = copy.copy(self)
        B = self._np["M"] @ G.T
        p._np = {k: v for k, v in self._np.items() if k != "Bpinv"} | {"B": B}  # allocation()'s cache dropped
        p._scalar_cache, p._mass_cache, p._torch = {}, {}, {}
        for key, val in self._torch.items():
            if key[0] == "fold":  # (Q, D1, D2, M^-T, B^T) in the key's array type
                BT = B.T if key[2] == "np" else torch.as_tensor(B.T, dtype=key[2])
                p._torch[key] = (*val[:4], BT)
            elif isinstance(key[0], torch.dtype):  # the constants as tensors of (dtype, device)
                kept = {k: v for k, v in val.items() if k != "Bpinv"}
                p._torch[key] = kept | {"B": torch.as_tensor(B, dtype=key[0], device=key[1])}
            else:  # the thrusters' limits and lags
                p._torch[key] = val
        return p

    def thrust(self, n, efficiency=None):
        """tau [..., 3] (N, N, N m) from thruster speeds n [..., N]; ``efficiency`` [N] scales each."""
        xp, c = _xp(n), self._c(n)
        g = self.gains(n)
        if efficiency is not None:
            g = g * (efficiency if xp is np else torch.as_tensor(efficiency, dtype=n.dtype, device=n.device))
        return g @ c["B"].T

    def forces(self, nu, M=None):
        """-C(nu) nu - D(nu) nu + L(nu) nu [..., 3] for relative velocities nu [..., 3]."""
        xp, c = _xp(nu), self._c(nu)
        M = c["M"] if M is None else M
        u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
        a = nu @ M.T
        a1, a2 = a[..., 0], a[..., 1]
        s = nu @ c["lift"].T
        s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
        coriolis = xp.stack([-a2 * r, a1 * r, a2 * u - a1 * v], -1)
        lift = xp.stack([s1 * v + s2 * r, -s1 * u + s3 * r, -s2 * u - s3 * v], -1)
        damping = (c["d_lin"] + c["d_quad"] * xp.abs(nu)) * nu
        return lift - coriolis - damping

    def accel(self, nu, n, cond: Conditions | None = None, psi=None):
        """nu_dot [..., 3] at velocities nu [..., 3] and actual thruster speeds n [..., N].

        ``cond`` adds faults, payload and current (the current needs the heading ``psi`` [...]).
        """
        xp, c = _xp(nu), self._c(nu)
        if cond is None or cond is NOMINAL:
            rhs = self.thrust(n) + self.forces(nu) + c["bias"]
            return rhs @ c["Minv"].T
        conv = (
            (lambda a: a)
            if xp is np
            else (lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=nu.dtype, device=nu.device))
        )
        M, Minv = self._mass(cond.dM, conv, c)
        nu_c = None
        if np.any(cond.current != 0):
            psi = xp.zeros_like(nu[..., 0]) if psi is None else psi
            Vx, Vy = float(cond.current[0]), float(cond.current[1])
            cp, sp = xp.cos(psi), xp.sin(psi)
            uc, vc = Vx * cp + Vy * sp, -Vx * sp + Vy * cp
            nu_c = xp.stack([uc, vc, xp.zeros_like(uc)], -1)
            nu = nu - nu_c
        rhs = self.thrust(n, cond.efficiency) + self.forces(nu, M) + c["bias"]
        if np.any(cond.tau_extra != 0):
            rhs = rhs + conv(cond.tau_extra)
        out = rhs @ Minv.T
        if nu_c is not None:
            r = nu[..., 2]
            out = out + xp.stack([r * nu_c[..., 1], -r * nu_c[..., 0], xp.zeros_like(r)], -1)
        return out

    # -- one state in plain Python floats (the closed loop's hot path; same equations) ------------
    def _scalars(self, cond: Conditions | None):
        key = None if cond is None else (cond.efficiency.tobytes(), cond.dM.tobytes(), cond.tau_extra.tobytes())
        cache = self._scalar_cache
        if key not in cache:
            c = self._np
            M = c["M"] if cond is None else c["M"] + cond.dM
            Minv = c["Minv"] if cond is None or not np.any(cond.dM) else np.linalg.inv(M)
            N = c["B"].shape[1]
            eff = np.ones(N) if cond is None else np.broadcast_to(cond.efficiency, (N,))
            Bk = [(tuple(c["B"][:, j] * eff[j]), (*c["k"][j].tolist(), float(c["dz"][j]))) for j in range(N)]
            bias = c["bias"] + (0.0 if cond is None else cond.tau_extra)
            cache[key] = (
                M.tolist(),
                Minv.tolist(),
                c["d_lin"].tolist(),
                c["d_quad"].tolist(),
                c["lift"].tolist(),
                Bk,
                bias.tolist(),
            )
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return cache[key]

    def accel_one(self, nu, n, cond: Conditions | None = None, psi: float = 0.0) -> tuple[float, float, float]:
        """nu_dot of a single state: nu 3 floats, n N floats; the same model as :meth:`accel`."""
        M, Minv, dl, dq, lift, Bk, bias = self._scalars(cond)
        u, v, r = float(nu[0]), float(nu[1]), float(nu[2])
        uc = vc = 0.0
        if cond is not None and (cond.current[0] != 0.0 or cond.current[1] != 0.0):
            cp, sp = math.cos(psi), math.sin(psi)
            Vx, Vy = float(cond.current[0]), float(cond.current[1])
            uc, vc = Vx * cp + Vy * sp, -Vx * sp + Vy * cp
            u, v = u - uc, v - vc
        a1 = M[0][0] * u + M[0][1] * v + M[0][2] * r
        a2 = M[1][0] * u + M[1][1] * v + M[1][2] * r
        s1 = lift[0][0] * u + lift[0][1] * v + lift[0][2] * r
        s2 = lift[1][0] * u + lift[1][1] * v + lift[1][2] * r
        s3 = lift[2][0] * u + lift[2][1] * v + lift[2][2] * r
        f0 = s1 * v + s2 * r + a2 * r - (dl[0] + dq[0] * abs(u)) * u + bias[0]
        f1 = -s1 * u + s3 * r - a1 * r - (dl[1] + dq[1] * abs(v)) * v + bias[1]
        f2 = -s2 * u - s3 * v - (a2 * u - a1 * v) - (dl[2] + dq[2] * abs(r)) * r + bias[2]
        for j, ((b0, b1, b2), (kf1, kf2, kr1, kr2, dz)) in enumerate(Bk):
            x = float(n[j])
            if dz:  # past the dead band
                x = x - dz if x > dz else (x + dz if x < -dz else 0.0)
            g = (kf1 * x + kf2 * x * abs(x)) if x >= 0 else (kr1 * x + kr2 * x * abs(x))
            f0 += b0 * g
            f1 += b1 * g
            f2 += b2 * g
        out0 = Minv[0][0] * f0 + Minv[0][1] * f1 + Minv[0][2] * f2
        out1 = Minv[1][0] * f0 + Minv[1][1] * f1 + Minv[1][2] * f2
        out2 = Minv[2][0] * f0 + Minv[2][1] * f1 + Minv[2][2] * f2
        if uc or vc:
            out0 += r * vc
            out1 -= r * uc
        return out0, out1, out2

    def _step_one(self, state: PlantState, cmd: np.ndarray, cond: Conditions, dt: float, m: int) -> PlantState:
        h = dt / m
        c = None if cond is NOMINAL else cond
        nu = state.nu[0].tolist()
        x, y, psi = state.pose[0].tolist()
        n = state.n
        f = self.accel_one
        for _ in range(m):
            n = self.thruster_update(n, cmd, h, cond)
            nl = n[0].tolist()

            def d(s, nl=nl):  # (u, v, r, x, y, psi) -> derivative
                a = f(s[:3], nl, c, s[5])
                cp, sp = math.cos(s[5]), math.sin(s[5])
                return (a[0], a[1], a[2], s[0] * cp - s[1] * sp, s[0] * sp + s[1] * cp, s[2])

            s0 = (*nu, x, y, psi)
            k1 = d(s0)
            k2 = d([a + 0.5 * h * b for a, b in zip(s0, k1)])
            k3 = d([a + 0.5 * h * b for a, b in zip(s0, k2)])
            k4 = d([a + h * b for a, b in zip(s0, k3)])
            s1 = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4)]
            nu, (x, y, psi) = s1[:3], s1[3:]
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        return PlantState(np.array([nu]), n, np.array([[x, y, psi]]), state.t + dt)

    def _mass(self, dM: np.ndarray, conv, c):
        """(M + dM, its inverse), cached per payload."""
        if not np.any(dM):
            return c["M"], c["Minv"]
        key = dM.tobytes()
        if key not in self._mass_cache:
            M = self.params.M + dM
            self._mass_cache[key] = (M, np.linalg.inv(M))
        M, Minv = self._mass_cache[key]
        return conv(M), conv(Minv)

    def thrust_inverse(self, g):
        """Thruster speeds n [..., N] whose maps give per-thruster thrust g [..., N] (no saturation; a
        thrust other than zero lies past the dead band, zero at zero speed)."""
        k, dz = self._np["k"], self._np["dz"]
        g = np.asarray(g, dtype=float)

        def solve(g, lin, quad):  # quad n^2 + lin n = |g|, n >= 0
            with np.errstate(divide="ignore", invalid="ignore"):
                root = np.where(
                    quad > 0,
                    (-lin + np.sqrt(lin**2 + 4 * quad * np.abs(g))) / (2 * np.where(quad > 0, quad, 1)),
                    np.abs(g) / np.where(lin > 0, lin, np.inf),
                )
            return root

        pos = solve(g, k[:, 0], k[:, 1])
        neg = solve(g, k[:, 2], k[:, 3])
        return np.where(g > 0, pos + dz, np.where(g < 0, -(neg + dz), 0.0))

    def steady_command(self, nu):
        """Thruster speeds n [..., N] that hold the velocities nu [..., 3] (nu_dot = 0, nominal): the
        least-norm thrusts g = B^+ tau through the pseudo-inverse of B (B^-1 for three thrusters that
        span the axes; for more, the smallest sum of squared thrusts), then the inverse thrust maps."""
        tau = -(self.forces(np.asarray(nu, dtype=float)) + self._np["bias"])
        g = tau @ self.allocation().T
        return self.thrust_inverse(g)

    def allocation(self) -> np.ndarray:
        """[N, 3] the pseudo-inverse of B: per-thruster thrusts g = B^+ tau for a force tau [3]."""
        if "Bpinv" not in self._np:
            B = self._np["B"]
            self._np["Bpinv"] = np.linalg.inv(B) if B.shape == (3, 3) else np.linalg.pinv(B)
        return self._np["Bpinv"]

    def reachable(self, nu, margin: float = 1.0):
        """[...] bool: the steady command for nu is within ``margin`` times the thruster limits."""
        n = self.steady_command(nu)
        return np.all((n <= margin * self.n_max) & (n >= margin * self.n_min), axis=-1)

    def kinetic_energy(self, nu):
        """0.5 nu^T M nu [...]."""
        c = self._c(nu)
        return 0.5 * ((nu @ c["M"].T) * nu).sum(-1)

    # -- thrusters ----------------------------------------------------------------------------------
    def thruster_update(self, n, cmd, h: float, cond: Conditions = NOMINAL):
        """Actual speeds [K, N] after h seconds: lag toward the saturated command, rate limit, stuck
        (numpy, or torch tensors: the oracle's rollouts)."""
        if isinstance(n, torch.Tensor):
            return self._thruster_update_torch(n, cmd, h, cond)
        target = np.clip(cmd, self.n_min, self.n_max)
        with np.errstate(divide="ignore", over="ignore"):
            alpha = np.where(self.tau_lag > 0, -np.expm1(-h / np.where(self.tau_lag > 0, self.tau_lag, 1.0)), 1.0)
        step = alpha * (target - n)
        lim = self.rate_limit * h
        step = np.clip(step, -lim, lim)
        out = np.clip(n + step, self.n_min, self.n_max)
        return np.where(cond.stuck, 0.0, out)

    def _lag_alpha(self, h: float) -> np.ndarray:
        """[N] the share of the gap to the command that the lag closes in h seconds."""
        with np.errstate(divide="ignore", over="ignore"):
            return np.where(self.tau_lag > 0, -np.expm1(-h / np.where(self.tau_lag > 0, self.tau_lag, 1.0)), 1.0)

    def _thruster_update_torch(self, n, cmd, h: float, cond: Conditions):
        key = ("thr", float(h), n.dtype, n.device)
        if key not in self._torch:
            f = lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=n.dtype, device=n.device)  # noqa: E731
            self._torch[key] = (f(self.n_min), f(self.n_max), f(self._lag_alpha(h)), f(self.rate_limit * h))
        lo, hi, alpha, lim = self._torch[key]
        target = torch.maximum(torch.minimum(cmd, hi), lo)
        step = alpha * (target - n)
        if torch.isfinite(lim).any():
            step = torch.maximum(torch.minimum(step, lim), -lim)
        out = torch.maximum(torch.minimum(n + step, hi), lo)
        if np.any(cond.stuck):
            out = torch.where(torch.as_tensor(cond.stuck, device=n.device), torch.zeros_like(out), out)
        return out

    def folded(self, cond: Conditions, like):
        """The equations of ``accel`` folded for fast batched evaluation under ``cond``:
        nu_dot = T + (nu (x) nu) Q + nu D1 + (|nu| nu) D2, with T = (g(n) B^T + bias + tau_extra) M^-T.
        Coriolis and lift are bilinear in nu (Q [9, 3] from polarisation of ``forces``), damping is
        linear plus quadratic. In the caller's array type; cached per mass (payload) and type."""
        xp = _xp(like)
        key = ("fold", cond.dM.tobytes(), like.dtype if xp is torch else "np")
        if key not in self._torch:
            Mfull = self.params.M + cond.dM
            Minv = np.linalg.inv(Mfull)
            zero = {**self._np, "d_lin": np.zeros(3), "d_quad": np.zeros(3)}
            saved, self._np = self._np, zero
            try:
                f = lambda x: self.forces(np.asarray(x, dtype=float)[None], Mfull)[0]  # noqa: E731
                Q = np.zeros((3, 3, 3))
                eye = np.eye(3)
                for a in range(3):
                    for b in range(3):
                        Q[a, b] = 0.5 * (f(eye[a] + eye[b]) - f(eye[a]) - f(eye[b])) if a != b else f(eye[a])
            finally:
                self._np = saved
            mats: tuple = (
                Q.reshape(9, 3) @ Minv.T,
                -np.diag(self._np["d_lin"]) @ Minv.T,
                -np.diag(self._np["d_quad"]) @ Minv.T,
                Minv.T,
                self._np["B"].T,
            )
            if xp is torch:
                mats = tuple(torch.as_tensor(m, dtype=like.dtype) for m in mats)
            self._torch[key] = mats
        return self._torch[key]

    def accel_batch(self, nu, n):
        """nu_dot [K, 3] under nominal conditions for batches nu [K, 3], n [K, N] (numpy or torch): the
        equations of :meth:`accel` in their folded form (:meth:`folded`), a few batched operations."""
        xp = _xp(nu)
        Q, D1, D2, MinvT, BT = self.folded(NOMINAL, nu)
        c = self._c(nu)
        feats = xp.concatenate([(nu[:, :, None] * nu[:, None, :]).reshape(-1, 9), nu, xp.abs(nu) * nu], 1)
        g = self.gains(n)
        return feats @ xp.concatenate([Q, D1, D2], 0) + (g @ BT + c["bias"]) @ MinvT

    def _lag_speeds(self, n, cmd, h: float, m: int, cond: Conditions):
        """The actual speeds after each of the m sub-steps of a period [m, K, N]. Without a rate limit
        the lag toward the (saturated) command is linear: n_j = target + (1 - alpha)^j (n_0 - target),
        computed at once; otherwise ``thruster_update`` step by step."""
        xp = _xp(n)
        if np.all(np.isinf(self.rate_limit)):
            key = ("lagpow", float(h), m, n.dtype if xp is torch else "np")
            if key not in self._torch:
                powers = (1.0 - self._lag_alpha(h))[None, :] ** np.arange(1, m + 1)[:, None]  # [m, N]
                lo, hi = self.n_min, self.n_max
                self._torch[key] = tuple(
                    a if xp is np else torch.as_tensor(a, dtype=n.dtype) for a in (powers[:, None, :], lo, hi)
                )
            powers, lo, hi = self._torch[key]
            target = xp.minimum(xp.maximum(cmd, lo), hi)
            out = target[None] + powers * (n - target)[None]
        else:
            steps = []
            for _ in range(m):
                n = self.thruster_update(n, cmd, h, cond)
                steps.append(n)
            out = xp.stack(steps, 0)
        if np.any(cond.stuck):
            stuck = cond.stuck if xp is np else torch.as_tensor(cond.stuck)
            out = xp.where(stuck, 0.0 * out, out)
        return out

    def period(self, nu, n, psi, cmd, cond: Conditions = NOMINAL):
        """One control period (``substeps`` RK4 steps, the thruster lag inside) for a batch: velocities
        nu [K, 3], actual speeds n [K, N], headings psi [K] (a current depends on them), commands cmd
        [K, N] -> (nu, n, psi) after the period. numpy (float64) or torch: the planners' plant model.
        The same equations as :meth:`step`, folded (:meth:`folded`; tests/test_plant.py checks them
        equal), with the thrust of all sub-steps in one batch, so that a period is a few dozen
        batched operations."""
        xp = _xp(nu)
        Q, D1, D2, MinvT, BT = self.folded(cond, nu)
        current = bool(np.any(cond.current != 0))
        Vx, Vy = float(cond.current[0]), float(cond.current[1])
        m = self.substeps
        h = self.dt / m
        K = nu.shape[0]
        # the thrust of every sub-step at once: n_j [m, K, N] -> T_j = (g(n_j) e B^T + bias) M^-T
        ns = self._lag_speeds(n, cmd, h, m, cond)
        g = self.gains(ns)
        if not np.all(cond.efficiency == 1):
            g = g * (cond.efficiency if xp is np else torch.as_tensor(cond.efficiency, dtype=nu.dtype))
        extra = self._np["bias"] + cond.tau_extra
        tau = g @ BT
        if np.any(extra):
            tau = tau + (extra if xp is np else torch.as_tensor(extra, dtype=nu.dtype))
        Ts = tau @ MinvT  # [m, K, 3]
        W = xp.concatenate([Q, D1, D2], 0)  # [15, 3]: one product for the bilinear, linear and |nu| nu terms

        def f(x, T, p):
            if current:
                cp, sp = xp.cos(p), xp.sin(p)
                uc, vc = Vx * cp + Vy * sp, -Vx * sp + Vy * cp
                xr = x - xp.stack([uc, vc, xp.zeros_like(uc)], -1)
            else:
                xr = x
            feats = xp.concatenate([(xr[:, :, None] * xr[:, None, :]).reshape(K, 9), xr, xp.abs(xr) * xr], 1)
            out = T + feats @ W
            if current:
                r = xr[:, 2]
                out = out + xp.stack([r * vc, -r * uc, xp.zeros_like(r)], -1)
            return out

        if xp is torch:  # x + a y in one operation, without a scalar tensor made for a
            axpy = lambda x, a, y: torch.add(x, y, alpha=a)  # noqa: E731
        else:
            axpy = lambda x, a, y: x + a * y  # noqa: E731
        for j in range(m):
            T = Ts[j]
            k1 = f(nu, T, psi)
            s2 = axpy(nu, 0.5 * h, k1)
            k2 = f(s2, T, axpy(psi, 0.5 * h, nu[:, 2]))
            s3 = axpy(nu, 0.5 * h, k2)
            k3 = f(s3, T, axpy(psi, 0.5 * h, s2[:, 2]))
            s4 = axpy(nu, h, k3)
            k4 = f(s4, T, axpy(psi, h, s3[:, 2]))
            r_sum = axpy(axpy(axpy(nu[:, 2], 2.0, s2[:, 2]), 2.0, s3[:, 2]), 1.0, s4[:, 2])
            psi = axpy(psi, h / 6, r_sum)
            nu = axpy(nu, h / 6, axpy(axpy(axpy(k1, 2.0, k2), 2.0, k3), 1.0, k4))
        return nu, ns[-1], psi

    # -- integration ------------------------------------------------------------------------------
    def _deriv(self, nu, pose, n, cond):
        psi = pose[..., 2]
        nd = self.accel(nu, n, cond, psi)
        xp = _xp(nu)
        u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
        cp, sp = xp.cos(psi), xp.sin(psi)
        pd = xp.stack([u * cp - v * sp, u * sp + v * cp, r], -1)
        return nd, pd

    def rk4(self, nu, n, h: float, cond: Conditions | None = None, pose=None):
        """One RK4 step of length h for velocities nu [..., 3] with speeds n held.

        Returns (nu, pose); with ``pose`` None only the velocities are integrated (pose None back) and
        a current is seen at heading 0.
        """
        if pose is None:
            f = lambda x: self.accel(x, n, cond)  # noqa: E731
            k1 = f(nu)
            k2 = f(nu + 0.5 * h * k1)
            k3 = f(nu + 0.5 * h * k2)
            k4 = f(nu + h * k3)
            return nu + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None
        k1, p1 = self._deriv(nu, pose, n, cond)
        k2, p2 = self._deriv(nu + 0.5 * h * k1, pose + 0.5 * h * p1, n, cond)
        k3, p3 = self._deriv(nu + 0.5 * h * k2, pose + 0.5 * h * p2, n, cond)
        k4, p4 = self._deriv(nu + h * k3, pose + h * p3, n, cond)
        return nu + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), pose + h / 6 * (p1 + 2 * p2 + 2 * p3 + p4)

    def step(
        self, state: PlantState, cmd, cond: Conditions = NOMINAL, dt: float | None = None, substeps: int | None = None
    ) -> PlantState:
        """Advance a batch of states [K, ...] by one control period with thruster commands cmd [K, N]."""
        dt = self.dt if dt is None else dt
        m = self.substeps if substeps is None else substeps
        h = dt / m
        cmd = np.broadcast_to(np.asarray(cmd, dtype=float), state.n.shape)
        if state.nu.shape[0] == 1 and not isinstance(state.nu, torch.Tensor):
            return self._step_one(state, cmd, cond, dt, m)
        nu, n, pose = state.nu, state.n, state.pose
        for _ in range(m):
            n = self.thruster_update(n, cmd, h, cond)
            nu, pose = self.rk4(nu, n, h, cond, pose)
        pose = pose.copy()
        pose[..., 2] = np.mod(pose[..., 2] + np.pi, 2 * np.pi) - np.pi
        return PlantState(nu, n, pose, state.t + dt)

    def rollout(self, nu, n_seq, dt: float | None = None, substeps: int | None = None):
        """Velocities [H + 1, ..., 3] from nu [..., 3] under thruster speeds n_seq [H, ..., N] (no lag,
        nominal conditions): the oracle's model, numpy or torch."""
        dt = self.dt if dt is None else dt
        m = self.substeps if substeps is None else substeps
        h = dt / m
        xp = _xp(nu)
        out = [nu]
        for k in range(n_seq.shape[0]):
            for _ in range(m):
                nu, _ = self.rk4(nu, n_seq[k], h)
            out.append(nu)
        return xp.stack(out, 0)
