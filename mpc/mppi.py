"""Sampling MPC in torch over the ensemble: MPPI (Williams et al. 2017) and CEM.

Each step samples K command sequences [K, H, N] (N thrusters) around the warm-started plan, keeps
them inside the thruster bounds and rate limits, rolls all of them through every member in one batched call per
horizon step ([E, K, 3] states; ``propagation="ts1"`` instead gives each sample one random member,
PETS' TS1), and scores them with

    cost = sum_k  mean_e ||x_e,k - r_k||^2_Q  +  beta * ||std_e x_e,k / s||^2  +  r ||u_k / n_max||^2
                  + rd ||(u_k - u_{k-1}) / n_max||^2.

MPPI averages the samples with weights softmax(-cost / lambda); CEM refits a Gaussian to the elites.
The averaged plan stays feasible: the box and rate constraints are convex.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import torch

from dynamics.settings import check_fields, ge, gt, opt, within

from .base import (
    CONTROLLERS,
    DEFAULT_ERROR_SCALE,
    ControlInfo,
    ControllerFacts,
    Horizon,
    Limits,
    ModelKind,
    Weights,
    error_scale_opt,
)
from .disturbance import OffsetFree
from .predictors import rollout

# samples at most: K x H x members x 3 floats of rollout (157 MB at 65,536 x 20 x 10)
MAX_SAMPLES = 65_536


@dataclass(frozen=True)
class SamplingSettings:
    """What every sampling planner takes (MPPI's table ``[mppi]``, CEM's ``[cem]``; their oracle and
    nominal rows use them too)."""

    horizon: Horizon = opt(20, "MPC horizon H (steps)")
    samples: int = opt(
        256, "MPPI/CEM samples K", check=within(2, MAX_SAMPLES, why="memory: K x horizon x members", integer=True)
    )
    beta: float = opt(1.0, "weight of the predicted uncertainty in the sampling MPC's cost", check=ge(0))
    # a small rate weight: the uncorrelated sampling noise would pay a large one on every sample
    rate_weight: float = opt(0.5, "weight of the command's rate of change in the cost", check=ge(0))
    # sampling loses with a heavy yaw weight (0.0437 against 0.0243 RMSE for the default track with
    # 0.02 on r), so it keeps a looser yaw-rate scale
    error_scale: tuple[float, float, float] = error_scale_opt(DEFAULT_ERROR_SCALE, "sampling: 0.02,0.02,0.05")
    sigma: float = opt(0.3, "sampling MPC: std of the sampling noise, per unit of each thruster's range", check=gt(0))
    propagation: str = opt("all", "sampling MPC: every member per sample, or one (TS1)", choices=("all", "ts1"))
    noise_beta: float = opt(
        0.0,
        "sampling MPC: colour of the sampling noise along the horizon, spectrum 1/f^beta (0: white; 2: smooth "
        "sequences, as iCEM)",
        check=ge(0),
    )
    qp_seed: bool = opt(
        True,
        "sampling MPC: sample around the linear MPC's plan on the same model (the shifted previous plan kept "
        "among the samples)",
    )
    offset_free: float = opt(
        0.05, "gain of the offset-free disturbance estimate (0: off)", check=within(0, 1), cli=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "error_scale", tuple(float(s) for s in self.error_scale))
        object.__setattr__(self, "propagation", self.propagation.lower())
        check_fields(self)

    def weights(self) -> Weights:
        return Weights.from_scales(self.error_scale, rd=self.rate_weight, beta=self.beta)


# each round draws K / iterations samples (at least 2): more rounds than 64 only cost time
_ROUNDS = within(1, 64, integer=True, why="rounds of the step's samples")


@dataclass(frozen=True)
class MPPISettings(SamplingSettings):
    temperature: float = opt(1.0, "MPPI: the softmax temperature lambda, in cost units", check=gt(0))
    iterations: int = opt(
        1, "sampling MPC: refinement rounds within the step's K samples (MPPI 1, CEM 4)", check=_ROUNDS
    )
    decay: float = opt(0.5, "MPPI: the sampling std's shrink per round", check=within(0, 1, lo_open=True), cli=False)


@dataclass(frozen=True)
class CEMSettings(SamplingSettings):
    iterations: int = opt(
        4, "sampling MPC: refinement rounds within the step's K samples (MPPI 1, CEM 4)", check=_ROUNDS
    )
    elite: float = opt(0.1, "CEM: the share of samples refitted to", check=within(0, 1, lo_open=True), cli=False)


class SamplingMPC(ControllerFacts):
    model: ClassVar[ModelKind | None] = "learned"

    def __init__(self, predictor, limits: Limits, settings=None, weights: Weights | None = None, seed: int = 0) -> None:
        """``settings`` (the class's ``Settings``; default: its defaults); ``weights`` (default: from the
        settings' error scales, rate weight and beta) override the cost. The spread in the beta term is
        divided by the error scales the tracking weights were made from. ``noise_beta``: the colour of
        the sampling noise along the horizon, power spectrum 1 / f^beta (iCEM, Pinneri et al. 2020): 0 is
        white noise (independent per step), 2 smooth (Brownian-like) sequences. ``qp_seed``: each step the
        linear MPC on the same model (its own weights) plans first; the samples are drawn around its
        plan, and the shifted previous plan stays one of them."""
        s = settings if settings is not None else self.Settings()  # type: ignore[misc]
        self.settings = s
        weights = s.weights() if weights is None else weights
        self.predictor, self.limits = predictor, limits
        self.H, self.K = int(s.horizon), int(s.samples)
        self.weights, self.propagation = weights, s.propagation
        f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        self.lo, self.hi, self.rate = f(limits.n_min), f(limits.n_max), f(limits.rate)
        self.N = len(limits.n_min)  # the thruster commands
        self.scale = torch.maximum(self.hi.abs(), self.lo.abs())
        self.sigma = float(s.sigma) * self.scale
        self.q = f(weights.q)
        self.err_scale = f(s.error_scale)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.seed = int(seed)
        self.noise_beta = float(s.noise_beta)
        if self.noise_beta > 0:  # the amplitude of each frequency of the horizon's noise
            f = torch.fft.rfftfreq(self.H)
            f[0] = f[1] if self.H > 1 else 1.0
            amp = f ** (-self.noise_beta / 2)
            self._amp = amp / torch.sqrt((amp**2).sum() * 2 / self.H)
        self.disturbance = OffsetFree(s.offset_free, predictor.dt, limits.accel, torch_state=True)
        self.guide = None
        if s.qp_seed:
            from .linear import LinearMPC, LinearSettings

            qp = LinearSettings(horizon=self.H, offset_free=0.0)
            self.guide = LinearMPC(predictor, limits, qp, weights=replace(qp.weights(), r=weights.r))
            self.guide.report_uncertainty = False
        self.reset()

    def reset(self) -> None:
        self.plan = torch.zeros(self.H, self.N)
        self.prev = torch.zeros(self.N)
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
        """Clip sequences U [K, H, N] into the bounds and, step by step, the rate limits."""
        U = torch.maximum(torch.minimum(U, self.hi), self.lo)
        prev = self.prev.expand(U.shape[0], self.N)
        cols = []
        for k in range(U.shape[1]):
            u = torch.minimum(torch.maximum(U[:, k], prev - self.rate), prev + self.rate)
            cols.append(u)
            prev = u
        return torch.stack(cols, 1)

    def cost(self, traj: torch.Tensor, U: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """traj [C, K, H + 1, 3], U [K, H, N], ref [H, 3] -> cost [K]."""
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
        d = torch.diff(torch.cat([self.prev.expand(U.shape[0], 1, self.N), U], 1), dim=1) / self.scale
        return total + self.weights.r * (un**2).sum((-1, -2)) + self.weights.rd * (d**2).sum((-1, -2))

    def simulate(self, x0, U: torch.Tensor) -> torch.Tensor:
        """[C, K, H + 1, 3] under the propagation mode."""
        E = self.predictor.copies
        if self.propagation == "ts1" and E > 1:
            K = U.shape[0]
            per = -(-K // E)
            Up = U[torch.arange(per * E) % K]  # padded by repeating samples
            member = torch.randperm(per * E, generator=self.gen)
            Ug = Up[member].reshape(E, per, self.H, self.N)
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
        """[K, H, N] zero-mean noise of unit variance per step: white, or coloured along the horizon."""
        N = self.N
        if self.noise_beta == 0:
            return torch.randn(K, self.H, N, generator=self.gen)
        nf = self.H // 2 + 1
        spec = torch.complex(torch.randn(K, N, nf, generator=self.gen), torch.randn(K, N, nf, generator=self.gen))
        x = torch.fft.irfft(spec * self._amp, n=self.H)  # [K, N, H]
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
    Settings = MPPISettings
    table = "mppi"

    def __init__(self, predictor, limits: Limits, settings: MPPISettings | None = None, **kw) -> None:
        super().__init__(predictor, limits, settings, **kw)
        s = self.settings
        self.lam = float(s.temperature)
        self.iterations, self.decay = int(s.iterations), float(s.decay)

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
    Settings = CEMSettings
    table = "cem"

    def __init__(self, predictor, limits: Limits, settings: CEMSettings | None = None, **kw) -> None:
        super().__init__(predictor, limits, settings, **kw)
        self.iterations, self.elite = int(self.settings.iterations), float(self.settings.elite)

    def act(self, state: np.ndarray, reference: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, ControlInfo]:
        t0 = time.perf_counter()
        with torch.inference_mode():
            ref = torch.as_tensor(np.asarray(reference, dtype=np.float32))
            self.disturbance.update(torch.as_tensor(np.asarray(state, dtype=np.float32)))
            centre, keep = self.centre(state, ref)
            mean, std = centre.clone(), self.sigma.expand(self.H, self.N).clone()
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
