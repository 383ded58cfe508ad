"""Warm-started, vectorised mini-batch training of an :class:`~dynamics.learned.nn.MLPStack`.

Adam (PyTorch's formulation, betas 0.9/0.999, eps 1e-7) with its state kept across ``fit`` calls, MSE
loss, per-member shuffling, and per-member early stopping on the epoch's training loss with Keras's
semantics (min_delta 0, best weights not restored, so a fit runs at least ``patience + 1`` epochs).
A member that has stopped is frozen (no parameter or moment update) while the others go on. A
non-finite epoch loss or parameter rolls that member back to its state at the start of the epoch
and freezes it for the rest of the fit.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .nn import MLPStack

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FitReport:
    """What one ``fit`` did. epochs [E]: epochs each member trained; loss [E]: its last good epoch loss."""

    epochs: np.ndarray
    loss: np.ndarray
    rollbacks: int


class Trainer:
    """Flat parameters (E members) and Adam moments, trained together; state persists across fits."""

    beta1, beta2, eps = 0.9, 0.999, 1e-7  # Keras's Adam defaults

    def __init__(self, stack: MLPStack, members: int, gen: torch.Generator, lr: float) -> None:
        self.stack, self.gen, self.lr = stack, gen, float(lr)
        self.members = members
        self.theta = stack.init(gen, members)  # [E * P], parameter-major
        self.grad = torch.zeros_like(self.theta)
        self.m = torch.zeros_like(self.theta)
        self.v = torch.zeros_like(self.theta)
        self.steps = torch.zeros(members, dtype=torch.float64)  # Adam step count per member
        self.params = stack.bind(self.theta, members)  # layer views, valid as theta changes in place
        self._grads = stack.bind(self.grad, members)
        self._member = stack.member_index(members)
        self.rollbacks = 0  # over the trainer's life
        self._flat_lr: tuple | None = None
        self.anchor: torch.Tensor | None = None  # [E * P] weights the fits are pulled back toward
        self.anchor_rate: torch.Tensor | None = None  # [E * P] its decay per element

    def zero_output(self) -> None:
        """Zero the output layer's mean weights and bias: the network's mean output is then zero (in
        standardised units; flipout's passes still scatter around it) until it is trained, and an
        anchor set now pulls the weight matrices toward that."""
        for t, is_bias in zip(self.params[-1], self.stack.is_bias[-len(self.params[-1]) :]):
            if is_bias or t is self.params[-1][0]:
                t.zero_()

    def set_anchor(self, decay: float, bias_decay: float = 0.0) -> None:
        """Pull every later fit toward the present weights (L2-SP, decoupled like AdamW's weight
        decay): after each Adam step theta -= min(1, lr_t * decay) * (theta - anchor) for the
        weight matrices (lr_t the step's bias-corrected Adam rate, lr once the step count is large),
        ``bias_decay`` (default 0: free) for the bias vectors. Both 0 removes the anchor."""
        for name, d in (("decay", decay), ("bias decay", bias_decay)):
            if not (d >= 0 and math.isfinite(d)):
                raise ValueError(f"anchor {name} must be >= 0, got {d!r}")
        if decay == 0 and bias_decay == 0:
            self.anchor, self.anchor_rate = None, None
            return
        self.anchor = self.theta.clone()
        rates = [
            torch.full((self.members * n,), float(bias_decay if is_bias else decay))
            for is_bias, n in zip(self.stack.is_bias, self.stack.numel)
        ]
        self.anchor_rate = torch.cat(rates)  # [E * P]

    def _per_element(self, per_member: torch.Tensor) -> torch.Tensor:
        """Broadcast [..., E] per-member values to the flat parameter layout [..., E * P]."""
        lead = per_member.shape[:-1]
        e = self.members
        return torch.cat(
            [per_member.unsqueeze(-1).expand(*lead, e, n).reshape(*lead, e * n) for n in self.stack.numel], dim=-1
        )

    # Past this many steps both bias corrections equal 1 in float32 (beta2^t < 2^-24).
    saturated_steps = 17_000

    def _schedule(self, n_batches: int, active: torch.Tensor) -> torch.Tensor:
        """Adam step sizes lr * sqrt(1 - b2^t) / (1 - b1^t) of the coming epoch's batches, per element
        and zero for frozen members: [n_batches, E * P] (or [1, E * P] once every active member's
        bias correction is exactly 1 in float32; cached per set of active members)."""
        if bool((self.steps[active > 0] >= self.saturated_steps).all()):
            key = tuple(active.tolist())
            if self._flat_lr is None or self._flat_lr[0] != key:
                self._flat_lr = (key, self._per_element((self.lr * active).float()).unsqueeze(0))
            return self._flat_lr[1].expand(n_batches, -1)
        k = torch.arange(1, n_batches + 1, dtype=torch.float64).view(-1, 1)
        t = (self.steps + k * active).clamp_min(1.0)  # [n_batches, E]
        lr_t = self.lr * torch.sqrt(1 - self.beta2**t) / (1 - self.beta1**t) * active
        return self._per_element(lr_t.float())

    def _member_finite(self) -> list[bool]:
        """Whether every parameter of each member is finite: [E] (NaN/inf propagate into the sums)."""
        total = torch.zeros(self.members)
        for layer in self.params:
            for p in layer:
                total += p.sum(dim=tuple(range(1, p.ndim)))
        return torch.isfinite(total).tolist()

    def _roll_back(self, i: int, saved: tuple[torch.Tensor, ...], why) -> int:
        """Restore member i to the state at the start of the fit; returns 1 (one rollback)."""
        sel = self._member == i
        for buf, old in zip((self.theta, self.m, self.v), saved[:3]):
            buf[sel] = old[sel]
        self.steps[i] = saved[3][i]
        log.warning("member %d: non-finite training loss (%s); rolled back to the last good weights", i, why)
        return 1

    def fit(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        batch_size: int,
        max_epochs: int,
        patience: int,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        """Train on x [N, in], y [N, out] (standardised), or on per-member data x [E, N, in], y [E, N,
        out] (each member its own points: runs of a sweep trained as one tensor program);
        ``on_epoch(k)`` runs after epoch k.

        Denormal floats are flushed to zero during the fit (as TensorFlow does by default): Adam's
        first moment of a dead ReLU unit decays into the denormal range, where CPU arithmetic is ~20x
        slower. The process's setting is restored afterwards (torch's default, off), so nothing else
        in the process sees it."""
        torch.set_flush_denormal(True)
        try:
            return self._fit(x, y, batch_size, max_epochs, patience, on_epoch)
        finally:
            torch.set_flush_denormal(False)

    @torch.inference_mode()
    def _fit(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        batch_size: int,
        max_epochs: int,
        patience: int,
        on_epoch: Callable[[int], None] | None = None,
    ) -> FitReport:
        e, n = self.members, x.shape[-2]
        d_in, d_out = x.shape[-1], y.shape[-1]
        own = x.ndim == 3  # every member its own data, x [E, N, in] (runs of a sweep batched together)
        if own and (x.shape[0] != e or y.shape[:2] != x.shape[:2]):
            raise ValueError(f"per-member data must be [{e}, N, .], got x {tuple(x.shape)}, y {tuple(y.shape)}")
        stack, params, grads = self.stack, self.params, self._grads
        theta, m, v, grad = self.theta, self.m, self.v, self.grad
        bs = max(1, min(int(batch_size), n))
        full, rest = divmod(n, bs)
        n_batches = full + (rest > 0)
        kl_weight = 1.0 / n_batches
        active = torch.ones(e, dtype=torch.float64)
        running = [True] * e
        best = [math.inf] * e
        wait = [0] * e
        epochs = np.zeros(e, dtype=np.int64)
        last_loss = np.full(e, np.nan)
        rollbacks = 0
        # residuals of the epoch (for its loss), batch-major so that every batch is contiguous
        d_full, d_rest = torch.empty(full, e, bs, d_out), torch.empty(e, rest, d_out)
        d_views = list(d_full.unbind(0)) + ([d_rest] if rest else [])
        scales = [2.0 / (bs * d_out)] * full + ([2.0 / (rest * d_out)] if rest else [])
        weights = [bs / n] * full + ([rest / n] if rest else [])
        step = stack.residual_step(params, grads, self.gen)
        flipout = stack.spec.flipout
        eps = self.eps
        anchor, anchor_rate = self.anchor, self.anchor_rate
        saved = (theta.clone(), m.clone(), v.clone(), self.steps.clone())  # the last good state
        changed = True
        for epoch in range(max_epochs):
            if changed:  # moment rates, zero for frozen members
                a1 = self._per_element((1 - self.beta1) * active.float())
                a2 = self._per_element((1 - self.beta2) * active.float())
                changed = False
            lr_rows = self._schedule(n_batches, active).unbind(0)
            perm = torch.argsort(torch.rand(e, n, generator=self.gen), dim=1)  # each member its own order
            if own:
                xp = torch.gather(x, 1, perm.unsqueeze(-1).expand(-1, -1, d_in))
                yp = torch.gather(y, 1, perm.unsqueeze(-1).expand(-1, -1, d_out))
            else:
                xp, yp = x[perm], y[perm]  # [E, N, .]
            xs = list(xp[:, : full * bs].reshape(e, full, bs, d_in).transpose(0, 1).contiguous().unbind(0))
            ys = list(yp[:, : full * bs].reshape(e, full, bs, d_out).transpose(0, 1).contiguous().unbind(0))
            if rest:
                xs.append(xp[:, full * bs :].contiguous())
                ys.append(yp[:, full * bs :].contiguous())
            kl_sum = torch.zeros(e) if flipout else None
            for xb, yb, db, scale, lr_j, w_j in zip(xs, ys, d_views, scales, lr_rows, weights):
                step(xb, yb, db, scale)
                if kl_sum is not None:
                    kl_sum.add_(stack.penalty(params, grads, kl_weight), alpha=w_j)  # type: ignore[arg-type]
                m.lerp_(grad, a1)
                v.lerp_(grad.square_(), a2)
                theta.sub_(m * lr_j / v.sqrt().add_(eps))
                if anchor is not None:
                    # at most all the way back (a larger step would overshoot and diverge)
                    theta.sub_((theta - anchor).mul_((lr_j * anchor_rate).clamp_(max=1.0)))
            self.steps += n_batches * active
            loss = (d_full.square().sum(dim=(0, 2, 3)) + d_rest.square().sum(dim=(1, 2))) / (n * d_out)
            if kl_sum is not None:
                loss += kl_weight * kl_sum
            epoch_loss = loss.tolist()
            for i in range(e):
                if not running[i]:
                    continue
                epochs[i] += 1
                li = epoch_loss[i]
                if not math.isfinite(li):
                    rollbacks += self._roll_back(i, saved, li)
                    running[i] = False
                elif li < best[i]:
                    best[i], wait[i], last_loss[i] = li, 0, li
                else:
                    wait[i], last_loss[i] = wait[i] + 1, li
                    running[i] = wait[i] < patience
                if not running[i]:
                    active[i], changed = 0.0, True
            if on_epoch is not None:
                on_epoch(epoch)
            if not any(running):
                break
        for i, ok in enumerate(self._member_finite()):  # a last step may have overflowed
            if not ok:
                rollbacks += self._roll_back(i, saved, "non-finite weights")
        self.rollbacks += rollbacks
        return FitReport(epochs=epochs, loss=last_loss, rollbacks=rollbacks)
