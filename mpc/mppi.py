"""Sampling MPC in torch over the ensemble: MPPI (Williams et al. 2017) and CEM.

Each step samples K command sequences [K, H, 3] around the warm-started plan, keeps them inside the
thruster bounds and rate limits, rolls all of them through every member in one batched call per
horizon step ([E, K, 3] states; ``propagation="ts1"`` instead gives each sample one random member,
PETS' TS1), and scores them with

    cost = sum_k  mean_e ||x_e,k - r_k||^2_Q  +  beta * ||std_e x_e,k / s||^2  +  r ||u_k / n_max||^2
                  + rd ||(u_k - u_{k-1}) / n_max||^2.

MPPI averages the samples with weights softmax(-cost / lambda); CEM refits a Gaussian to the elites.
The averaged plan stays feasible: the box and rate constraints are convex.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import numpy as np
import torch

from .base import CONTROLLERS, DEFAULT_ERROR_SCALE, ControlInfo, ControllerFacts, Limits, ModelKind, Weights
from .disturbance import OffsetFree
from .predictors import rollout


class SamplingMPC(ControllerFacts):
    model: ClassVar[ModelKind | None] = "learned"
    # sampling loses with a heavy yaw weight (0.0437 against 0.0243 RMSE for the default track with
    # 0.02 on r), so it keeps a looser yaw-rate scale; and a small rate weight, as its uncorrelated
    # sampling noise would pay a large one on every sample
    default_error_scale = DEFAULT_ERROR_SCALE
    default_rate_weight = 0.5

    @classmethod
    def default(cls, name: str):
        """The default of constructor argument ``name``, as this class (or the first base that takes
        it) declares it: the one place a planner's defaults are written, which ``auv track``'s options
        read."""
        import inspect

        for c in cls.__mro__:
            init = vars(c).get("__init__")
            p = inspect.signature(init).parameters.get(name) if init is not None else None
            if p is not None and p.default is not inspect.Parameter.empty:
                return p.default
        raise KeyError(f"{cls.__name__} takes no argument {name!r} with a default")

    def __init__(
        self,
        predictor,
        limits: Limits,
        horizon: int = 20,
        samples: int = 256,
        weights: Weights = Weights(),
        sigma: float = 0.3,
        propagation: str = "all",
        seed: int = 0,
        offset_free: float = 0.05,
        error_scale=DEFAULT_ERROR_SCALE,
        noise_beta: float = 0.0,
        qp_seed: bool = True,
    ) -> None:
        """``error_scale`` [3]: the u, v, r scales the predicted spread is divided by in the beta
        term (the scales the tracking weights q = 1 / scale^2 were made from). ``noise_beta``: the
        colour of the sampling noise along the horizon, power spectrum 1 / f^beta (iCEM, Pinneri et al.
        2020): 0 is white noise (independent per step), 2 smooth (Brownian-like) sequences.
        ``qp_seed``: each step the linear MPC on the same model (its own weights) plans first; the
        samples are drawn around its plan, and the shifted previous plan stays one of them."""
        if propagation not in ("all", "ts1"):
            raise ValueError(f"propagation must be 'all' or 'ts1', got {propagation!r}")
        if horizon < 1 or samples < 2:
            raise ValueError(f"need horizon >= 1 and samples >= 2 (got {horizon}, {samples})")
        self.predictor, self.limits = predictor, limits
        self.H, self.K = int(horizon), int(samples)
        self.weights, self.propagation = weights, propagation
        f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        self.lo, self.hi, self.rate = f(limits.n_min), f(limits.n_max), f(limits.rate)
        self.scale = torch.maximum(self.hi.abs(), self.lo.abs())
        self.sigma = float(sigma) * self.scale
        self.q = f(weights.q)
        self.err_scale = f(error_scale)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.seed = int(seed)
        if not (noise_beta >= 0 and math.isfinite(noise_beta)):
            raise ValueError(f"noise_beta must be >= 0, got {noise_beta}")
        self.noise_beta = float(noise_beta)
        if self.noise_beta > 0:  # the amplitude of each frequency of the horizon's noise
            f = torch.fft.rfftfreq(self.H)
            f[0] = f[1] if self.H > 1 else 1.0
            amp = f ** (-self.noise_beta / 2)
            self._amp = amp / torch.sqrt((amp**2).sum() * 2 / self.H)
        self.disturbance = OffsetFree(offset_free, predictor.dt, torch_state=True)
        self.guide = None
        if qp_seed:
            from .linear import LinearMPC

            w = Weights.from_scales(LinearMPC.default_error_scale, rd=LinearMPC.default_rate_weight, r=weights.r)
            self.guide = LinearMPC(predictor, limits, horizon=self.H, weights=w, offset_free=0.0)
            self.guide.report_uncertainty = False
        self.reset()

    def reset(self) -> None:
        self.plan = torch.zeros(self.H, 3)
        self.prev = torch.zeros(3)
        self.gen.manual_seed(self.seed)
        self.disturbance.reset()
        if self.guide is not None:
            self.guide.reset()

    def centre(self, state, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The mean to sample around, and an extra sequence to keep among the samples: the shifted
        previous plan alone, or (``qp_seed``) the linear MPC's plan with the shifted plan kept."""
        if self.guide is None:
            return self.plan, None
        g = self.guide
        g.prev = self.prev.double().numpy()
        g.disturbance.bias = self.disturbance.numpy()  # the same disturbance as this planner's
        try:
            g.act(np.asarray(state, dtype=float), ref.double().numpy(), 0.0)
        except Exception:  # noqa: BLE001 - a failed guide leaves the shifted plan as the centre
            return self.plan, None
        return torch.as_tensor(g.last_plan, dtype=torch.float32), self.plan

    def observe(self, t: float, state, applied: np.ndarray) -> None:
        self.predictor.observe(t, state, applied)

    @property
    def bias(self):  # torch.Tensor | None
        """The disturbance added to every predicted step (None: offset-free off)."""
        return self.disturbance.bias if self.disturbance.active else None

    # -- pieces ----------------------------------------------------------------------------------------
    def project(self, U: torch.Tensor) -> torch.Tensor:
        """Clip sequences U [K, H, 3] into the bounds and, step by step, the rate limits."""
        U = torch.maximum(torch.minimum(U, self.hi), self.lo)
        prev = self.prev.expand(U.shape[0], 3)
        cols = []
        for k in range(U.shape[1]):
            u = torch.minimum(torch.maximum(U[:, k], prev - self.rate), prev + self.rate)
            cols.append(u)
            prev = u
        return torch.stack(cols, 1)

    def cost(self, traj: torch.Tensor, U: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """traj [C, K, H + 1, 3], U [K, H, 3], ref [H, 3] -> cost [K]."""
        x = traj[:, :, 1:]
        if x.shape[0] == 1:
            total = (((x[0] - ref) ** 2) * self.q).sum((-1, -2))
        else:  # mean_e ||x_e - r||^2 = ||mean - r||^2 + sum of the variances over members
            native = traj.permute(0, 2, 3, 1)  # the fused rollout's memory layout [C, H + 1, 3, K]
            if native.is_contiguous():  # reduce over the members there: 10x faster than strided
                xn = native[:, 1:]
                mn = xn.mean(0)
                m = mn.permute(2, 0, 1)
                var = ((xn * xn).mean(0) - mn * mn).clamp_min_(0.0).permute(2, 0, 1)
            else:
                m = x.mean(0)
                var = ((x * x).mean(0) - m * m).clamp_min_(0.0)
            total = ((((m - ref) ** 2) + var) * self.q).sum((-1, -2))
            if self.weights.beta > 0:
                total = total + self.weights.beta * (var / self.err_scale**2).sum((-1, -2))
        un = U / self.scale
        d = torch.diff(torch.cat([self.prev.expand(U.shape[0], 1, 3), U], 1), dim=1) / self.scale
        return total + self.weights.r * (un**2).sum((-1, -2)) + self.weights.rd * (d**2).sum((-1, -2))

    def simulate(self, x0, U: torch.Tensor) -> torch.Tensor:
        """[C, K, H + 1, 3] under the propagation mode."""
        E = self.predictor.copies
        if self.propagation == "ts1" and E > 1:
            K = U.shape[0]
            per = -(-K // E)
            Up = U[torch.arange(per * E) % K]  # padded by repeating samples
            member = torch.randperm(per * E, generator=self.gen)
            Ug = Up[member].reshape(E, per, self.H, 3)
            x = torch.as_tensor(np.asarray(x0, dtype=np.float32)).reshape(1, 1, 3).expand(E, per, 3)
            out = [x]
            for k in range(self.H):
                x = self.predictor.step(x, Ug[:, :, k])
                out.append(x)
            traj = torch.stack(out, 2).reshape(E * per, self.H + 1, 3)
            inv = torch.empty_like(member)
            inv[member] = torch.arange(per * E)
            traj = traj[inv][:K]
            if self.bias is not None:
                traj = traj + self.predictor.dt * self.bias * torch.arange(self.H + 1).reshape(1, -1, 1)
            return traj.unsqueeze(0)
        return rollout(self.predictor, x0, U, bias=self.bias)

    def noise(self, K: int) -> torch.Tensor:
        """[K, H, 3] zero-mean noise of unit variance per step: white, or coloured along the horizon."""
        if self.noise_beta == 0:
            return torch.randn(K, self.H, 3, generator=self.gen)
        nf = self.H // 2 + 1
        spec = torch.complex(torch.randn(K, 3, nf, generator=self.gen), torch.randn(K, 3, nf, generator=self.gen))
        x = torch.fft.irfft(spec * self._amp, n=self.H)  # [K, 3, H]
        return (x / x.std()).transpose(1, 2)

    def sample(self, mean: torch.Tensor, std: torch.Tensor, K: int, keep: torch.Tensor | None = None) -> torch.Tensor:
        """K sequences around ``mean`` (noise of std ``std``), projected onto the limits; the first is
        ``mean`` itself, the second doing nothing, the third ``keep`` (if given)."""
        U = mean + self.noise(K) * std
        U[0] = mean  # the warm-started plan itself
        U[1] = 0.0  # and doing nothing
        if keep is not None and K > 2:
            U[2] = keep
        return self.project(U)

    def finish(
        self, state, ref: torch.Tensor, plan: torch.Tensor, t0: float, extra: dict
    ) -> tuple[np.ndarray, ControlInfo]:
        plan = self.project(plan.unsqueeze(0))[0]
        traj = rollout(self.predictor, state, plan.unsqueeze(0), bias=self.bias)[:, 0]  # [C, H + 1, 3]
        cost = float(self.cost(traj.unsqueeze(1), plan.unsqueeze(0), ref)[0])
        unc = traj[:, 1:].std(0, correction=0).mean(-1) if traj.shape[0] > 1 else torch.zeros(self.H)
        cmd = plan[0].clone()
        self.prev = cmd
        self.disturbance.expect(traj[:, 1].mean(0))
        self.plan = torch.cat([plan[1:], plan[-1:]], 0)
        info = ControlInfo(
            predicted=traj.mean(0).double().numpy(),
            uncertainty=unc.double().numpy(),
            cost=cost,
            solve_ms=1e3 * (time.perf_counter() - t0),
            status="ok",
            extra=extra,
        )
        return cmd.double().numpy(), info


@CONTROLLERS.register("mppi")
class MPPI(SamplingMPC):
    """Model predictive path integral control; ``temperature`` lambda in cost units. ``iterations`` > 1
    refines: each round draws K / iterations samples around the last round's weighted mean, with a
    std shrunk by ``decay`` per round."""

    planner = "mppi"

    def __init__(
        self, predictor, limits: Limits, temperature: float = 1.0, iterations: int = 1, decay: float = 0.5, **kw
    ) -> None:
        super().__init__(predictor, limits, **kw)
        if iterations < 1 or not 0 < decay <= 1:
            raise ValueError(f"need iterations >= 1 and decay in (0, 1] (got {iterations}, {decay})")
        self.lam = float(temperature)
        self.iterations, self.decay = int(iterations), float(decay)

    def act(self, state: np.ndarray, reference: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, ControlInfo]:
        t0 = time.perf_counter()
        with torch.inference_mode():
            ref = torch.as_tensor(np.asarray(reference, dtype=np.float32))
            self.disturbance.update(torch.as_tensor(np.asarray(state, dtype=np.float32)))
            plan, keep = self.centre(state, ref)
            std = self.sigma
            k = self.K if self.iterations == 1 else max(2, self.K // self.iterations)
            best = float("inf")
            for i in range(self.iterations):
                U = self.sample(plan, std, k, keep if i == 0 else None)
                c = self.cost(self.simulate(state, U), U, ref)
                w = torch.softmax(-(c - c.min()) / self.lam, 0)
                plan = (w[:, None, None] * U).sum(0)
                best = min(best, float(c.min()))
                std = std * self.decay
            ess = float(1.0 / (w**2).sum())
            return self.finish(state, ref, plan, t0, {"ess": ess, "best_cost": best})


@CONTROLLERS.register("cem")
class CEM(SamplingMPC):
    """Cross-entropy method: ``iterations`` rounds of K / iterations samples, refit to the best
    ``elite`` fraction, std floored at 5% of the initial sigma."""

    planner = "cem"

    def __init__(self, predictor, limits: Limits, iterations: int = 4, elite: float = 0.1, **kw) -> None:
        super().__init__(predictor, limits, **kw)
        self.iterations, self.elite = int(iterations), float(elite)

    def act(self, state: np.ndarray, reference: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, ControlInfo]:
        t0 = time.perf_counter()
        with torch.inference_mode():
            ref = torch.as_tensor(np.asarray(reference, dtype=np.float32))
            self.disturbance.update(torch.as_tensor(np.asarray(state, dtype=np.float32)))
            centre, keep = self.centre(state, ref)
            mean, std = centre.clone(), self.sigma.expand(self.H, 3).clone()
            k = max(2, self.K // self.iterations)
            n_elite = max(2, int(self.elite * k))
            best_c = float("inf")
            for i in range(self.iterations):
                U = self.sample(mean, std, k, keep if i == 0 else None)
                c = self.cost(self.simulate(state, U), U, ref)
                idx = torch.topk(-c, n_elite).indices
                el = U[idx]
                mean, std = el.mean(0), torch.maximum(el.std(0), 0.05 * self.sigma)
                if float(c[idx[0]]) < best_c:
                    best_c = float(c[idx[0]])
            return self.finish(state, ref, mean, t0, {"best_cost": best_c})


@CONTROLLERS.register("oracle")
class OracleMPPI(MPPI):
    """MPPI on the simulator's own model (its plant, thruster lag, sub-steps and the scenario's
    conditions): the best the sampling planner can do."""

    model = "truth"


@CONTROLLERS.register("nominal")
class NominalMPPI(MPPI):
    """MPPI on the calibrated nominal plant, never told of a fault, a current, a payload or another
    vehicle: what a practitioner without online learning would run."""

    model = "nominal"


@CONTROLLERS.register("oracle-cem")
class OracleCEM(CEM):
    """CEM on the simulator's own model."""

    model = "truth"


@CONTROLLERS.register("nominal-cem")
class NominalCEM(CEM):
    """CEM on the calibrated nominal plant."""

    model = "nominal"
