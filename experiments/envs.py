"""A gymnasium environment for velocity tracking with a vehicle's plant (Dagon's by default):
``auv/DagonTrack-v0`` (``vehicle=`` any shipped vehicle's name or a vehicle file).

Needs the optional extra ``gymnasium`` (``pip install -e ".[gym]"``). Use it with
``gymnasium.make("experiments.envs:auv/DagonTrack-v0")`` (the module part imports and registers it).

- observation [6] float32 in [-5, 5]: the measured (u, v, r) (the last valid value held through
  sensor gaps) and the reference (u, v, r) at the current time;
- action [N] in [-1, 1], one per thruster of the vehicle: thruster commands, a >= 0 scaled to
  a * n_max, a < 0 to -a * n_min;
- reward: -(sum of squared tracking errors weighted by 1 / (0.1, 0.1, 0.3)^2) - 0.01 |a|^2;
- truncated after ``duration`` seconds; never terminated.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dynamics.plant import scenarios
from dynamics.plant.equations import Plant, PlantState
from dynamics.plant.params import PlantParams
from dynamics.plant.sensors import Sensors, for_vehicle
from mpc.base import speed_envelope
from mpc.references import make_reference

ENV_ID = "auv/DagonTrack-v0"
ERROR_SCALE = np.array([0.1, 0.1, 0.3])
OBS_LIMIT = 5.0  # |m/s|, |rad/s|: far beyond what the thrusters reach


class DagonTrackEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: str = "nominal",
        reference: str = "random-smooth",
        duration: float = 300.0,
        params: str | None = None,
        render_mode=None,
        vehicle: str | None = None,
        reference_speeds: str = "as-written",
    ) -> None:
        if reference_speeds not in ("as-written", "vehicle"):
            raise ValueError(f"reference_speeds: expected as-written or vehicle, got {reference_speeds!r}")
        self.plant = Plant(PlantParams.load(params, vehicle=vehicle))
        self.N = self.plant.params.n_thrusters
        self.scenario = scenarios.load(scenario)
        self.scenario = replace(self.scenario, sensors=for_vehicle(self.scenario.sensors, self.plant.params))
        self.scenario.validate(duration, self.N)
        self.reference_name = reference
        self.duration = float(duration)
        self.dt = self.plant.dt
        # the built-in references as written (m/s), or sized for the vehicle (auv track's --reference-speeds)
        self.speeds = speed_envelope(self.plant) if reference_speeds == "vehicle" else None
        self.max_steps = int(round(duration / self.dt))
        big = np.full(6, OBS_LIMIT, dtype=np.float32)
        self.observation_space = spaces.Box(-big, big, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.N,), dtype=np.float32)
        self.render_mode = render_mode
        self._k = 0
        self._last = np.zeros(3)

    def command(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        return np.where(a >= 0, a * self.plant.n_max, -a * self.plant.n_min)

    def _obs(self) -> np.ndarray:
        z = self.sensors.measure(self.state.nu[0], self._k)
        self._last = np.where(np.isnan(z), self._last, z)
        ref = self.ref(self._k * self.dt)[0]
        return np.clip(np.concatenate([self._last, ref]), -OBS_LIMIT, OBS_LIMIT).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        s = int(self.np_random.integers(2**31))
        self.ref = make_reference(self.reference_name, self.duration, seed=s % 1000, dt=self.dt, speeds=self.speeds)
        self.sensors = Sensors(self.scenario.sensors, self.dt, seed=s)
        self._noise = np.random.default_rng(s + 1)
        self.state = PlantState.zeros(1, self.N)
        self._k = 0
        self._last = np.zeros(3)
        return self._obs(), {"t": 0.0}

    def step(self, action):
        cmd = self.command(action)
        cond = self.scenario.conditions(self._k * self.dt, self.N)
        self.state = self.plant.step(self.state, cmd[None], cond)
        if np.any(self.scenario.process_std > 0):
            self.state.nu = self.state.nu + self.dt * self.scenario.process_std * self._noise.standard_normal(3)
        self._k += 1
        obs = self._obs()
        err = (self.state.nu[0] - obs[3:]) / ERROR_SCALE
        reward = float(-(err @ err) - 0.01 * float(np.square(np.clip(action, -1, 1)).sum()))
        truncated = self._k >= self.max_steps
        return obs, reward, False, truncated, {"t": self._k * self.dt, "nu": self.state.nu[0].copy(), "command": cmd}


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="experiments.envs:DagonTrackEnv", max_episode_steps=None)


register()
