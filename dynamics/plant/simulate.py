"""Open-loop simulation of the plant under a scenario, its thruster input signals, and its log file.

The log has the Dagon CSV's columns (so ``auv replay --data log.csv`` learns from it) plus a time
column and the truth: ``t, u, v, r, th1, ..., thN, udot, vdot, rdot, u_true, v_true, r_true,
udot_true, vdot_true, rdot_true``, one th column per thruster of the vehicle. As in the real log,
(u, v, r) are the measured velocities (sensor noise and outliers; no gaps, a log row always has a
value) and the accelerations are their central differences; th1..thN are the actual thruster speeds
(``record="speeds"``, the default, as the Dagon log records them) or the commands the thrusters were
given, before their lag and rate limit (``record="commands"``, what a vehicle's own log of its commands
holds). The log opens with its preamble (``dynamics.data.read_metadata``): ``thrusters: speeds`` or
``thrusters: commands``, and ``t0``, the clock at the log's t = 0 (seconds since the epoch; 0 unless
a start time is given).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..data import DataError, load_csv, thruster_columns
from ..registry import Registry
from .equations import Plant, PlantState
from .scenarios import Scenario
from .sensors import Sensors, SensorSpec

INPUTS: Registry = Registry("input signal")
RECORDS = ("speeds", "commands")  # what a simulated log's th columns hold (dynamics.data.THRUSTER_KINDS)


@dataclass(frozen=True)
class InputSignal:
    """cmd [T, N] thruster commands at times t [T]."""

    cmd: np.ndarray
    name: str


def _limits(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    return plant.n_min, plant.n_max


@INPUTS.register("sinusoid")
def sinusoid(t: np.ndarray, plant: Plant, rng: np.random.Generator) -> InputSignal:
    """Per thruster, a large sinusoid (period 20-60 s) plus a smaller one (7-15 s), random phases,
    driven slightly past the limits and saturated: like the real log, whose thrusters sit near
    their limits (median |n| about 10) with periods of 20-56 s."""
    lo, hi = _limits(plant)
    cmd = np.zeros((len(t), len(lo)))
    for j in range(len(lo)):
        p1, p2 = rng.uniform(20, 60), rng.uniform(7, 15)
        x = np.sin(2 * np.pi * t / p1 + rng.uniform(0, 2 * np.pi)) + 0.3 * np.sin(
            2 * np.pi * t / p2 + rng.uniform(0, 2 * np.pi)
        )
        x = 1.1 * x / 1.3
        cmd[:, j] = np.clip(np.where(x >= 0, x * hi[j], -x * lo[j]), lo[j], hi[j])
    return InputSignal(cmd, "sinusoid")


@INPUTS.register("chirp")
def chirp(t: np.ndarray, plant: Plant, rng: np.random.Generator) -> InputSignal:
    """A linear frequency sweep 0.005 -> 0.4 Hz on each thruster, phases shifted between thrusters."""
    lo, hi = _limits(plant)
    T = max(float(t[-1]), 1e-9)
    f0, f1 = 0.005, 0.4
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / T * t**2)
    cmd = np.zeros((len(t), len(lo)))
    for j in range(len(lo)):
        x = np.sin(phase + rng.uniform(0, 2 * np.pi))
        cmd[:, j] = np.where(x >= 0, x * hi[j], -x * lo[j]) * 0.8
    return InputSignal(cmd, "chirp")


@INPUTS.register("steps")
def steps(t: np.ndarray, plant: Plant, rng: np.random.Generator) -> InputSignal:
    """Piecewise-constant random levels held for 4-20 s, independently per thruster."""
    lo, hi = _limits(plant)
    cmd = np.zeros((len(t), len(lo)))
    for j in range(len(lo)):
        k = 0
        while k < len(t):
            hold = max(1, int(rng.uniform(4, 20) / max(t[1] - t[0], 1e-9))) if len(t) > 1 else 1
            cmd[k : k + hold, j] = rng.uniform(lo[j], hi[j]) * 0.8
            k += hold
    return InputSignal(cmd, "steps")


@INPUTS.register("pilot")
def pilot(t: np.ndarray, plant: Plant, rng: np.random.Generator) -> InputSignal:
    """What a pilot does, for any thruster layout: per axis a force or moment held for 5-20 s at a random
    share of what the thrusters can give on that axis (surge up to 50%, sway 40%, yaw 10%), eased in over
    about 2 s, allocated to the thrusters through the pseudo-inverse of B and the inverse thrust maps, plus
    each thruster's own dither, then saturated. Gentler than ``sinusoid`` on a vehicle whose thrusters
    all turn it (a vectored layout spins at several rad/s under independent sinusoids)."""
    lo, hi = _limits(plant)
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    B = plant.params.B
    g_hi = np.array([th.k_fwd_lin * h + th.k_fwd_quad * h * h for th, h in zip(plant.params.thrusters, hi)])
    reach = np.abs(B) @ g_hi  # the most force each axis gets with every thruster at its limit
    share = np.array([0.5, 0.4, 0.1])
    tau = np.zeros((len(t), 3))
    for a in range(3):
        j = 0
        while j < len(t):
            hold = max(1, int(rng.uniform(5, 20) / dt))
            tau[j : j + hold, a] = rng.uniform(-1, 1) * share[a] * reach[a]
            j += hold
    alpha = dt / (2.0 + dt)  # first-order easing, time constant 2 s
    for j in range(1, len(t)):
        tau[j] = tau[j - 1] + alpha * (tau[j] - tau[j - 1])
    cmd = plant.thrust_inverse(tau @ plant.allocation().T)
    # each thruster's own dither (15% of its range, held 2-6 s): commands allocated through B^+ alone lie in
    # a 3-dimensional subspace, and with more than three thrusters a calibration could not tell them apart
    for j in range(len(lo)):
        k = 0
        while k < len(t):
            hold = max(1, int(rng.uniform(2, 6) / dt))
            cmd[k : k + hold, j] += rng.uniform(-0.15, 0.15) * (hi[j] - lo[j])
            k += hold
    return InputSignal(np.clip(cmd, lo, hi), "pilot")


def from_file(path: str | Path, t: np.ndarray, n_thrusters: int = 3) -> InputSignal:
    """Commands from a CSV with columns th1..thN (and optionally t), resampled onto t."""
    names = thruster_columns(n_thrusters)
    cols = load_csv(path, names)
    cmd = np.stack([cols[c] for c in names], 1)
    try:
        tt = load_csv(path, ("t",))["t"]
    except DataError:
        tt = (t[1] - t[0] if len(t) > 1 else 1.0) * np.arange(len(cmd))
    out = np.stack([np.interp(t, tt, cmd[:, j]) for j in range(n_thrusters)], 1)
    return InputSignal(out, str(path))


def make_inputs(spec: str, t: np.ndarray, plant: Plant, seed: int) -> InputSignal:
    if spec.lower() in INPUTS.names():
        return INPUTS.create(spec.lower(), t, plant, np.random.default_rng([seed, 1]))
    return from_file(spec, t, plant.params.n_thrusters)


@dataclass
class SimLog:
    """t [T]; nu, meas, accel, pose [T, 3] (true velocities, measurements with NaN gaps, true
    accelerations, (x, y, psi)); n, cmd [T, N] (actual thruster speeds, commands)."""

    t: np.ndarray
    nu: np.ndarray
    meas: np.ndarray
    n: np.ndarray
    cmd: np.ndarray
    accel: np.ndarray
    pose: np.ndarray

    def write_csv(
        self, path: str | Path, sensors: SensorSpec, seed: int, record: str = "speeds", t0: float = 0.0
    ) -> dict[str, np.ndarray]:
        """The Dagon-format log: measured velocities at every row (noise, no gaps), central differences;
        the th columns the thrusters' speeds or their commands (``record``: one of RECORDS), the preamble
        saying which and the clock ``t0`` at t = 0. Returns the columns written."""
        if record not in RECORDS:
            raise ValueError(f"record must be one of {', '.join(RECORDS)}, got {record!r}")
        from dynamics.io import atomic_write_csv

        # the same sensor model as the loop's, at every row: a log row always has a value
        every_row = Sensors(
            replace(sensors, dvl_rate=0.0, gyro_rate=0.0, dvl_dropouts=()),
            dt=float(self.t[1] - self.t[0]) if len(self.t) > 1 else 1.0,
            seed=seed + 2**20,
        )
        z = np.stack([every_row.measure(nu, k) for k, nu in enumerate(self.nu)])
        acc = np.gradient(z, self.t, axis=0) if len(self.t) > 1 else np.zeros_like(z)
        cols = {"t": self.t}
        for j, c in enumerate("uvr"):
            cols[c] = z[:, j]
        th = self.n if record == "speeds" else self.cmd
        for j, name in enumerate(thruster_columns(self.n.shape[1])):
            cols[name] = th[:, j]
        for j, c in enumerate("uvr"):
            cols[f"{c}dot"] = acc[:, j]
        for j, c in enumerate("uvr"):
            cols[f"{c}_true"] = self.nu[:, j]
        for j, c in enumerate("uvr"):
            cols[f"{c}dot_true"] = self.accel[:, j]
        atomic_write_csv(path, cols, metadata={"thrusters": record, "t0": repr(float(t0))})
        return cols


def simulate(
    plant: Plant,
    scenario: Scenario,
    cmd: np.ndarray | Callable[[float, np.ndarray], np.ndarray],
    duration: float,
    seed: int = 0,
    nu0=(0.0, 0.0, 0.0),
) -> SimLog:
    """Run the plant for ``duration`` seconds at its control period under ``scenario``.

    ``cmd`` is an array [T, N] of commands (T = steps + 1, the last unused) or a function
    (t, measurement) -> command [N]. Process noise and sensors draw from generators seeded by ``seed``.
    """
    N = plant.params.n_thrusters
    scenario.validate(duration, N)
    dt = plant.dt
    T = int(round(duration / dt)) + 1
    t = dt * np.arange(T)
    rng = np.random.default_rng([seed, 0])
    sensors = Sensors(scenario.sensors, dt, seed=seed)
    state = PlantState.at(nu0, n_thrusters=N)
    log = SimLog(
        t, np.zeros((T, 3)), np.zeros((T, 3)), np.zeros((T, N)), np.zeros((T, N)), np.zeros((T, 3)), np.zeros((T, 3))
    )
    for k in range(T):
        cond = scenario.conditions(t[k], N)
        log.nu[k], log.n[k], log.pose[k] = state.nu[0], state.n[0], state.pose[0]
        log.accel[k] = plant.accel(state.nu, state.n, cond, state.pose[:, 2])[0]
        log.meas[k] = sensors.measure(state.nu[0], k)
        c = cmd[k] if isinstance(cmd, np.ndarray) else cmd(t[k], log.meas[k])
        log.cmd[k] = np.clip(c, plant.n_min, plant.n_max)
        if k + 1 < T:
            state = plant.step(state, log.cmd[k][None], cond)
            if np.any(scenario.process_std > 0):
                state.nu = state.nu + dt * scenario.process_std * rng.standard_normal(3)
    return log
