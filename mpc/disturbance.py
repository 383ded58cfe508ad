"""The offset-free MPC's disturbance estimate, one piece for both planners.

After each step the acceleration the model missed, (x_measured - x_expected) / dt, is low-pass
filtered (gain ``gain``; 0 turns it off) and clipped to +-``limit`` per axis (the planners pass the
vehicle's largest thrust acceleration, ``Limits.accel``: a disturbance beyond what full thrust could
counter is a bad estimate, not one to plan for); the planners add the result to every predicted
step, so a constant model error (a current, a fault, a bias of the fit) does not leave a constant
tracking offset. Works on numpy arrays (the linear MPC, float64) and torch tensors
(the sampling MPC, float32) alike, in the caller's precision.
"""

from __future__ import annotations

import numpy as np
import torch


class OffsetFree:
    def __init__(self, gain: float, dt: float, limit=None, torch_state: bool = False) -> None:
        """``limit``: |bias| at most per axis [m/s^2, m/s^2, rad/s^2] (a number or [3]; None: no clip).
        It was Dagon's 0.2 for every vehicle: 2x its surge thrust, 0.4x its yaw."""
        if not 0.0 <= gain <= 1.0:
            raise ValueError(f"offset-free gain must be in [0, 1], got {gain}")
        self.gain, self.dt, self.torch_state = float(gain), float(dt), torch_state
        lim = np.broadcast_to(np.asarray(np.inf if limit is None else limit, dtype=float), (3,)).copy()
        if np.any(~(lim > 0)):
            raise ValueError(f"offset-free limit must be > 0, got {limit}")
        self.limit = torch.as_tensor(lim, dtype=torch.float32) if torch_state else lim
        self.reset()

    @property
    def active(self) -> bool:
        return self.gain > 0

    def reset(self) -> None:
        self.bias = torch.zeros(3) if self.torch_state else np.zeros(3)
        self.expected = None  # the state the last plan predicted for now

    def update(self, state) -> None:
        """Fold in the miss of the last prediction, with ``state`` [3] the state now (same type as bias)."""
        if self.gain > 0 and self.expected is not None:
            miss = (state - self.expected) / self.dt
            bias = (1 - self.gain) * self.bias + self.gain * miss
            self.bias = (
                torch.minimum(torch.maximum(bias, -self.limit), self.limit)
                if self.torch_state
                else np.clip(bias, -self.limit, self.limit)
            )

    def expect(self, next_state) -> None:
        """The state [3] the chosen plan predicts for the next step."""
        self.expected = next_state

    def numpy(self) -> np.ndarray:
        """The bias as float64 [3] (what the filter's process model adds)."""
        b = self.bias
        return b.double().numpy().copy() if isinstance(b, torch.Tensor) else np.asarray(b, dtype=float).copy()
