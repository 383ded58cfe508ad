"""Baseline controllers on the calibrated plant's nominal model: per-axis PI(D) and LQR.

PID computes a generalised force (X, Y, N) and allocates it to the N thrusters through the
pseudo-inverse of B (B^-1 for Dagon's three; for more, the least-norm thrusts: the smallest sum of
squared thrusts that gives the force exactly) and the inverse thrust maps; the command is then
clipped to each thruster's limits, with no redistribution of what a saturated thruster cannot give
(a plain pseudo-inverse allocation, not a bounded least squares). LQR works on the thruster
commands directly (B [3, N]). Both share the plant's thruster limits with every other controller.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dynamics.plant.equations import Plant
from dynamics.settings import check_fields, ge, gt, opt

from .base import CONTROLLERS, ControlInfo, ControllerFacts, Limits, Weights, speed_envelope

# LQR's operating point by default: surge at this share of the vehicle's steady surge envelope (Dagon:
# 0.149 m/s of 0.596; it was Dagon's 0.15 m/s for every vehicle: 0.2% on its survey RMSE)
CRUISE_SHARE = 0.25


@dataclass(frozen=True)
class PIDSettings:
    """PID's gains (table ``[pid]``)."""

    # 1 rad/s: the lowest mean RMSE of a sweep on the benchmark's tune split (docs/benchmark.md)
    pid_omega: float = opt(1.0, "PID: natural frequency of the critically damped PI loops [rad/s]", check=gt(0))
    pid_kd: float = opt(0.0, "PID: derivative gain, per unit of inertia", check=ge(0))

    def __post_init__(self) -> None:
        check_fields(self)


def allocate(plant: Plant, tau: np.ndarray) -> np.ndarray:
    """Thruster speeds [N] producing the force tau [3] (unsaturated): the least-norm thrusts B^+ tau
    (B^-1 tau for three thrusters) through the inverse thrust maps."""
    g = plant.allocation() @ np.asarray(tau, dtype=float)
    return plant.thrust_inverse(g)


@CONTROLLERS.register("pid")
class PID(ControllerFacts):
    """tau_a = kp_a e_a + ki_a int e_a - kd_a d(nu_a)/dt per axis, gains from the plant's inertia m_a
    and linear damping d_a for a critically damped PI loop of natural frequency ``omega`` [rad/s]:
    kp = 2 omega m - d, ki = omega^2 m. The integrator stops while the command saturates."""

    planner = "pid"
    Settings = PIDSettings
    table = "pid"

    def __init__(self, plant: Plant, limits: Limits, settings: PIDSettings | None = None) -> None:
        s = settings or PIDSettings()
        omega, kd = s.pid_omega, s.pid_kd
        self.plant, self.limits, self.dt = plant, limits, plant.dt
        m = np.diag(plant.params.M)
        d = plant.params.d_lin
        self.kp = np.maximum(2 * omega * m - d, 0.1 * m)
        self.ki = omega**2 * m
        self.kd = kd * m
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(3)
        self.prev_state: np.ndarray | None = None
        self.prev_cmd = np.zeros(self.plant.params.n_thrusters)

    def act(self, state, reference, t: float = 0.0):
        t0 = time.perf_counter()
        x = np.asarray(state, dtype=float)
        r = np.asarray(reference, dtype=float)[0]
        e = r - x
        deriv = np.zeros(3) if self.prev_state is None else (x - self.prev_state) / self.dt
        tau = self.kp * e + self.ki * (self.integral + e * self.dt) - self.kd * deriv
        raw = allocate(self.plant, tau)
        cmd = self.limits.clip(raw, self.prev_cmd)
        if np.allclose(cmd, raw):  # anti-windup: integrate only while unsaturated
            self.integral += e * self.dt
        self.prev_state, self.prev_cmd = x, cmd
        return cmd, ControlInfo(
            predicted=None, uncertainty=np.zeros(1), cost=float(e @ e), solve_ms=1e3 * (time.perf_counter() - t0)
        )


def linearise(plant: Plant, nu: np.ndarray, n: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time A = d nu_dot / d nu [3, 3], B = d nu_dot / d n [3, N] by central differences."""
    N = len(n)
    A, B = np.zeros((3, 3)), np.zeros((3, N))
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        A[:, j] = (plant.accel(nu + d, n) - plant.accel(nu - d, n)) / (2 * eps)
    for j in range(N):
        d = np.zeros(N)
        d[j] = eps
        B[:, j] = (plant.accel(nu, n + d) - plant.accel(nu, n - d)) / (2 * eps)
    return A, B


@CONTROLLERS.register("lqr")
class LQR(ControllerFacts):
    """python-control ``dlqr`` on the plant linearised at ``operating_point`` (u, v, r) and its steady
    command, discretised (zero-order hold) at the control period; u = n_ss(ref) - K (x - ref) with
    n_ss the plant's steady command for the set point. Q, R from the MPC weights. ``operating_point``
    (default: surge at ``CRUISE_SHARE`` of the vehicle's steady surge envelope, ``limits.speeds``)."""

    planner = "lqr"

    def __init__(self, plant: Plant, limits: Limits, weights: Weights = Weights(), operating_point=None) -> None:
        import control

        self.plant, self.limits = plant, limits
        if operating_point is None:
            speeds = speed_envelope(plant) if limits.speeds is None else limits.speeds
            operating_point = (CRUISE_SHARE * float(speeds[0]), 0.0, 0.0)
        op = np.asarray(operating_point, dtype=float)
        self.operating_point = op
        n_op = plant.steady_command(op)
        A, B = linearise(plant, op, n_op)
        sys = control.ss(A, B, np.eye(3), np.zeros((3, B.shape[1])))
        sysd = control.c2d(sys, plant.dt, method="zoh")
        scale = np.maximum(np.abs(limits.n_min), np.abs(limits.n_max))
        Q = np.diag(weights.q)
        R = np.diag(weights.r / scale**2) + np.diag(weights.rd / scale**2)
        K, _, _ = control.dlqr(sysd.A, sysd.B, Q, R)
        self.K = np.asarray(K)
        self.Ad, self.Bd = np.asarray(sysd.A), np.asarray(sysd.B)
        self.reset()

    def reset(self) -> None:
        self.prev_cmd = np.zeros(self.plant.params.n_thrusters)

    def act(self, state, reference, t: float = 0.0):
        t0 = time.perf_counter()
        r = np.asarray(reference, dtype=float)[0]
        x = np.asarray(state, dtype=float)
        raw = self.plant.steady_command(r) - self.K @ (x - r)
        cmd = self.limits.clip(raw, self.prev_cmd)
        self.prev_cmd = cmd
        e = r - x
        return cmd, ControlInfo(uncertainty=np.zeros(1), cost=float(e @ e), solve_ms=1e3 * (time.perf_counter() - t0))
