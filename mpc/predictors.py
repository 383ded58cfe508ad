"""What a planner rolls out: the learned model (every member, or one per sample) or the true plant.

A predictor maps states x [C, K, 3] and commands u [K, 3] to next states [C, K, 3], C copies of
each of K samples: the ensemble's members (or dropout / flipout passes), or 1 for the plant. Rolled
out over a horizon in torch, float32, one batched model call per step.
"""

from __future__ import annotations

import numpy as np
import torch

from dynamics.learned.models import DenseParams
from dynamics.plant.equations import Plant


class LearnedPredictor:
    """nu_{k+1} = nu_k + dt * F(nu_k, n_k) with F the online-learned model, each copy on its own
    trajectory (``copies`` = E for the ensemble)."""

    def __init__(self, model, dt: float) -> None:
        self.model = model
        self.dt = float(dt)

    @property
    def copies(self) -> int:
        return self.model.copies

    @property
    def ready(self) -> bool:
        return bool(self.model.fitted)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x [C, K, 3], u [K, 3] or [C, K, 3] -> [C, K, 3]."""
        if u.dim() == 2:
            u = u.unsqueeze(0).expand(x.shape[0], -1, -1)
        return x + self.dt * self.model.torch_forward(torch.cat([x, u], -1))

    def accel_mean(self, xu: torch.Tensor) -> torch.Tensor:
        """The mean over copies of F at rows xu [N, 6] -> [N, 3] (differentiable: the linear MPC)."""
        c = self.copies
        return self.model.torch_forward(xu.unsqueeze(0).expand(c, -1, -1)).mean(0)


class PlantPredictor:
    """The true plant's nominal dynamics (one RK4 step per control period): the oracle's model."""

    copies = 1
    ready = True

    def __init__(self, plant: Plant, substeps: int = 1) -> None:
        self.plant = plant
        self.dt = plant.dt
        self.substeps = substeps

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if u.dim() == 2:
            u = u.unsqueeze(0).expand(x.shape[0], -1, -1)
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            x, _ = self.plant.rk4(x, u, h)
        return x

    def accel_mean(self, xu: torch.Tensor) -> torch.Tensor:
        return self.plant.accel(xu[:, :3], xu[:, 3:])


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
    W1t = (W1 / xs[:, None]).transpose(1, 2).contiguous()  # [E, h, 6]
    b1t = (b1 - ((xm / xs) @ W1).unsqueeze(1)).transpose(1, 2).contiguous()  # [E, h, 1]
    midt = [(W.transpose(1, 2).contiguous(), b.transpose(1, 2).contiguous()) for W, b in mid]
    WLt = (WL * (ys * dt)).transpose(1, 2).contiguous()  # [E, 3, h]
    bLt = ((bL * ys + ym + (0.0 if bias is None else bias)) * dt).transpose(1, 2).contiguous()  # [E, 3, 1]
    E = W1.shape[0]
    K, H, _ = U.shape
    Ut = U.permute(1, 2, 0).unsqueeze(1).expand(H, E, 3, K)  # [H, E, 3, K]
    x = torch.as_tensor(np.asarray(x0, dtype=np.float32)).reshape(1, 3, 1).expand(E, 3, K)
    out = torch.empty(E, H + 1, 3, K)
    out[:, 0] = x
    for k in range(H):
        h = torch.baddbmm(b1t, W1t, torch.cat([x, Ut[k]], 1)).relu_()
        for W, b in midt:
            h = torch.baddbmm(b, W, h).relu_()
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
    """States [C, K, H + 1, 3] from x0 [3] under command sequences U [K, H, 3]; ``bias`` [3] is an
    acceleration added at every step (the offset-free MPC's disturbance estimate)."""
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
