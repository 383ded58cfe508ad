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

from . import fused
from .nn import MLPStack

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FitReport:
    """What one ``fit`` did. epochs [E]: epochs each member trained; loss [E]: its last good epoch loss."""

    epochs: np.ndarray
    loss: np.ndarray
    rollbacks: int


def _adam_step(theta, m, v, grad, a1, a2, lr_j, eps, anchor, anchor_rate) -> None:
    """One Adam update of the flat parameters in place (``grad`` is squared in place), then the pull
    toward the anchor: at most all the way back (a larger step would overshoot and diverge)."""
    m.lerp_(grad, a1)
    v.lerp_(grad.square_(), a2)
    theta.sub_(m * lr_j / v.sqrt().add_(eps))
    if anchor is not None:
        theta.sub_((theta - anchor).mul_((lr_j * anchor_rate).clamp_(max=1.0)))


def _batches(a: torch.Tensor, full: int, bs: int) -> list[torch.Tensor]:
    """An epoch's shuffled data a [E, N, .] cut into contiguous mini-batches [E, bs, .] (the last
    one [E, N mod bs, .] when bs does not divide N)."""
    e, _, d = a.shape
    out = list(a[:, : full * bs].reshape(e, full, bs, d).transpose(0, 1).contiguous().unbind(0))
    if a.shape[1] > full * bs:
        out.append(a[:, full * bs :].contiguous())
    return out


def _epoch_loss(d_full: torch.Tensor, d_rest: torch.Tensor, count: int) -> torch.Tensor:
    """Each member's mean squared residual over the epoch, [E], from the residuals of its full
    batches d_full [batches, E, bs, out] and of the last one d_rest [E, rest, out]. Each member's
    residuals are summed as one contiguous row, so its loss does not depend on how many members are
    trained beside it (a batched sweep gives the per-run numbers to the last bit)."""
    e = d_rest.shape[0]
    full = d_full.square().transpose(0, 1).reshape(e, -1).sum(dim=1)
    return (full + d_rest.square().reshape(e, -1).sum(dim=1)) / count


def _early_stop(i: int, loss: float, best: list, wait: list, epochs, last_loss, patience: int) -> str:
    """Keras's early stopping for member i after an epoch of loss ``loss``: "go on", "stop" (no
    improvement for ``patience`` epochs) or "diverged" (non-finite loss: roll back and freeze)."""
    epochs[i] += 1
    if not math.isfinite(loss):
        return "diverged"
    if loss < best[i]:
        best[i], wait[i], last_loss[i] = loss, 0, loss
        return "go on"
    wait[i], last_loss[i] = wait[i] + 1, loss
    return "go on" if wait[i] < patience else "stop"


def _lr_rows(lr: float, steps: torch.Tensor, active: torch.Tensor, n_batches: int, flat: torch.Tensor) -> torch.Tensor:
    """Adam step sizes lr * sqrt(1 - b2^t) / (1 - b1^t) per member of the coming epoch's batches,
    [n_batches, E] float32, zero for frozen members; members where ``flat`` (their trainer's active
    members have all saturated the bias corrections) get lr itself."""
    k = torch.arange(1, n_batches + 1, dtype=torch.float64).view(-1, 1)
    t = (steps + k * active).clamp_min(1.0)
    lr_t = lr * torch.sqrt(1 - Trainer.beta2**t) / (1 - Trainer.beta1**t) * active
    return torch.where(flat, lr * active, lr_t).float()


class Trainer:
    """Flat parameters (E members) and Adam moments, trained together; state persists across fits."""

    beta1, beta2, eps = 0.9, 0.999, 1e-7  # Keras's Adam defaults

    def __init__(self, stack: MLPStack, members: int, gen: torch.Generator, lr: float, engine: str = "torch") -> None:
        fused.check(engine)
        self.stack, self.gen, self.lr = stack, gen, float(lr)
        self.engine = engine  # "fused": one C call per epoch (dynamics/learned/fused.py), dense stacks only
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

    def _fused_epochs(self, x: torch.Tensor, y: torch.Tensor, bs: int) -> fused.Epochs:
        """The fused epoch bound to this trainer's buffers and to the points x [(E,) N, in], y
        (contiguous float32 copies, kept alive by the binding), with its anchor if it has one."""
        anchor = None if self.anchor is None else self.anchor.float().contiguous()
        rate = None if self.anchor_rate is None else self.anchor_rate.float().contiguous()
        dims = [x.shape[-1], *self.stack.spec.hidden, y.shape[-1]]
        xc, yc = x.float().contiguous(), y.float().contiguous()
        betas = (self.beta1, self.beta2)
        return fused.Epochs(
            dims, self.members, self.theta, self.m, self.v, xc, yc, bs, self.steps, self.lr, betas, self.eps,
            anchor=anchor, anchor_rate=rate,
        )  # fmt: skip

    def _per_element(self, per_member: torch.Tensor) -> torch.Tensor:
        """Broadcast [..., E] per-member values to the flat parameter layout [..., E * P]."""
        lead = per_member.shape[:-1]
        e = self.members
        return torch.cat(
            [per_member.unsqueeze(-1).expand(*lead, e, n).reshape(*lead, e * n) for n in self.stack.numel], dim=-1
        )

    # Past this many steps both bias corrections equal 1 in float32 (beta2^t < 2^-24).
    saturated_steps = 17_000

    def _saturated(self, active: torch.Tensor) -> bool:
        return bool((self.steps[active > 0] >= self.saturated_steps).all())

    def _schedule(self, n_batches: int, active: torch.Tensor) -> torch.Tensor:
        """Adam step sizes lr * sqrt(1 - b2^t) / (1 - b1^t) of the coming epoch's batches, per element
        and zero for frozen members: [n_batches, E * P] (or [1, E * P] once every active member's
        bias correction is exactly 1 in float32; cached per set of active members)."""
        if self._saturated(active):
            key = tuple(active.tolist())
            if self._flat_lr is None or self._flat_lr[0] != key:
                self._flat_lr = (key, self._per_element((self.lr * active).float()).unsqueeze(0))
            return self._flat_lr[1].expand(n_batches, -1)
        return self._per_element(_lr_rows(self.lr, self.steps, active, n_batches, torch.tensor(False)))

    def _member_finite(self) -> list[bool]:
        """Whether every parameter of each member is finite: [E]. One numpy pass over the flat buffer
        (7x faster than torch's isfinite here); the members of the bad elements only when there are any."""
        bad = ~np.isfinite(self.theta.numpy())
        ok = [True] * self.members
        if bad.any():
            for i in np.unique(self._member.numpy()[bad]).tolist():
                ok[i] = False
        return ok

    def _fused_fit(self, x: torch.Tensor, y: torch.Tensor, bs: int, max_epochs: int, patience: int) -> FitReport:
        """:meth:`_fit` without an epoch hook on the fused engine: the whole loop in one C call
        (``fused.fit``: the same draws, steps, early stopping and rollbacks, bit for bit), without
        the torch path's buffers."""
        e, theta = self.members, self.theta
        saved = (theta.clone(), self.m.clone(), self.v.clone(), self.steps.clone())  # the last good state
        run = self._fused_epochs(x, y, bs)
        epochs, last_loss, diverged, losses = fused.fit(run, self.gen, max_epochs, patience, np.ones(e, dtype=bool))
        rollbacks = 0
        for j in np.flatnonzero(diverged).tolist():
            rollbacks += self._roll_back(j, saved, float(losses[j]))
        for i, ok in enumerate(self._member_finite()):  # a last step may have overflowed
            if not ok:
                rollbacks += self._roll_back(i, saved, "non-finite weights")
        self.rollbacks += rollbacks
        return FitReport(epochs=epochs, loss=last_loss, rollbacks=rollbacks)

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
        use_fused = self.engine == "fused" and stack.dense
        if use_fused and on_epoch is None:
            return self._fused_fit(x, y, bs, max_epochs, patience)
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
        run = self._fused_epochs(x, y, bs) if use_fused else None
        for epoch in range(max_epochs):
            if run is not None:  # the epoch, its shuffle and its loss in one call (the same draws as below)
                keys = torch.rand(e, n, generator=self.gen)
                epoch_loss = run(keys, active).tolist()
                self.steps += n_batches * active
            else:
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
                xs, ys = _batches(xp, full, bs), _batches(yp, full, bs)
                kl_sum = torch.zeros(e) if flipout else None
                for xb, yb, db, scale, lr_j, w_j in zip(xs, ys, d_views, scales, lr_rows, weights):
                    step(xb, yb, db, scale)
                    if kl_sum is not None:
                        kl_sum.add_(stack.penalty(params, grads, kl_weight), alpha=w_j)  # type: ignore[arg-type]
                    _adam_step(theta, m, v, grad, a1, a2, lr_j, eps, anchor, anchor_rate)
                self.steps += n_batches * active
                loss = _epoch_loss(d_full, d_rest, n * d_out)
                if kl_sum is not None:
                    loss += kl_weight * kl_sum
                epoch_loss = loss.tolist()
            for i in range(e):
                if not running[i]:
                    continue
                verdict = _early_stop(i, epoch_loss[i], best, wait, epochs, last_loss, patience)
                if verdict == "diverged":
                    rollbacks += self._roll_back(i, saved, epoch_loss[i])
                running[i] = verdict == "go on"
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


# -- many trainers as one program (the runs of a sweep) --------------------------------------------------
class _Chunk:
    """Working copies of some members' parameters, moments, step counts and anchors, gathered from
    the shared storage into a flat layout of their own (small enough to stay in the CPU's cache)."""

    def __init__(self, home: _Home, rows: torch.Tensor) -> None:
        self.home, self.rows, self.size = home, rows, len(rows)
        stack, size = home.stack, self.size
        names = ("theta", "m", "v", "grad", "num") + (("anchor", "anchor_rate") if home.anchored else ())
        # each buffer starts 64 bytes aligned, as a Trainer's own: MKL's batched products write into
        # the gradient's views, and on some CPUs their bits depend on where the output starts
        n = size * stack.size
        flats = torch.empty(len(names), -(-n // 16) * 16)[:, :n].unbind(0)
        self.flat = dict(zip(names, flats))
        self.bound = {b: stack.bind(f, size) for b, f in self.flat.items()}  # once per buffer
        self.flat["grad"].zero_()
        for b in ("theta", "m", "v", "anchor", "anchor_rate"):
            if b in self.flat:
                home.gather(b, rows, self.bound[b])
        self.theta, self.m, self.v = self.flat["theta"], self.flat["m"], self.flat["v"]
        self.grad, self.num = self.flat["grad"], self.flat["num"]  # num: the Adam step's numerator m * lr
        self.params, self.grads = self.bound["theta"], self.bound["grad"]
        rows_of = lambda b: [t.view(size, -1) for layer in self.bound[b] for t in layer]  # noqa: E731
        self.m_rows, self.num_rows, self.theta_rows = rows_of("m"), rows_of("num"), rows_of("theta")
        self.anchor_rows = rows_of("anchor") if home.anchored else None
        self.rate_rows = rows_of("anchor_rate") if home.anchored else None

    def adam_step(self, lr: torch.Tensor, eps: float) -> None:
        """:func:`_adam_step` for members that all train, step sizes per member lr [size]: the same
        float32 operations element by element (the rates as scalars, lr not spread over every
        parameter first)."""
        self.m.lerp_(self.grad, 1 - Trainer.beta1)
        self.v.lerp_(self.grad.square_(), 1 - Trainer.beta2)
        col = lr.view(-1, 1)
        if bool((lr == lr[0]).all()):  # one step size (bias corrections saturated): one kernel
            torch.mul(self.m, float(lr[0]), out=self.num)
        else:
            for m_r, n_r in zip(self.m_rows, self.num_rows):
                torch.mul(m_r, col, out=n_r)
        denom = torch.sqrt(self.v, out=self.grad).add_(eps)  # the gradient is spent: its buffer is reused
        self.theta.addcdiv_(self.num, denom, value=-1.0)  # theta - num / denom, bit for bit
        if self.anchor_rows is not None and self.rate_rows is not None:
            for t_r, a_r, r_r in zip(self.theta_rows, self.anchor_rows, self.rate_rows):
                t_r.sub_((t_r - a_r).mul_((col * r_r).clamp_(max=1.0)))

    def put_back(self) -> None:
        for b in ("theta", "m", "v"):
            self.home.scatter(b, self.rows, self.bound[b])


class _Home:
    """Storage for every member of every trainer, parameter-major like a Trainer of K * E members
    (trainer k's member j is row k * E + j)."""

    def __init__(self, trainers: list[Trainer]) -> None:
        self.stack, self.e = trainers[0].stack, trainers[0].members
        total = len(trainers) * self.e
        self.anchored = trainers[0].anchor is not None
        names = ("theta", "m", "v") + (("anchor", "anchor_rate") if self.anchored else ())
        self.flat = {b: torch.zeros(total * self.stack.size) for b in names}
        self.views = {b: [t for layer in self.stack.bind(f, total) for t in layer] for b, f in self.flat.items()}
        self.steps = torch.zeros(total, dtype=torch.float64)
        self._bound: dict[tuple[int, str], tuple[torch.Tensor, list[torch.Tensor]]] = {}

    def _own(self, t: Trainer, b: str) -> list[torch.Tensor]:
        """Trainer t's buffer b as per-parameter views [E, ...] (bound once per buffer tensor)."""
        buf = getattr(t, b)
        key = (id(t), b)
        hit = self._bound.get(key)
        if hit is None or hit[0] is not buf:
            hit = (buf, [x for layer in self.stack.bind(buf, self.e) for x in layer])
            self._bound[key] = hit
        return hit[1]

    def load(self, k: int, t: Trainer) -> None:
        """Copy trainer k's state into its rows."""
        rows = slice(k * self.e, (k + 1) * self.e)
        for b, views in self.views.items():
            for home, own in zip(views, self._own(t, b)):
                home[rows].copy_(own)
        self.steps[rows] = t.steps

    def store(self, k: int, t: Trainer, keep: list[bool]) -> None:
        """Copy trainer k's rows back into it, for the members where ``keep`` (the others keep the
        trainer's own state: that of the start of the fit)."""
        sel = torch.tensor([j for j in range(self.e) if keep[j]], dtype=torch.long)
        rows = sel + k * self.e
        for b in ("theta", "m", "v"):
            for home, mine in zip(self.views[b], self._own(t, b)):
                mine.index_copy_(0, sel, home.index_select(0, rows))
        t.steps[sel] = self.steps[rows]

    def finite(self, k: int) -> list[bool]:
        total = torch.zeros(self.e)
        for home in self.views["theta"]:
            total += home[k * self.e : (k + 1) * self.e].sum(dim=tuple(range(1, home.ndim)))
        return torch.isfinite(total).tolist()

    def gather(self, b: str, rows: torch.Tensor, into) -> None:
        """Copy the members ``rows`` of buffer b into the bound views ``into`` (a chunk's layout)."""
        for home, w in zip(self.views[b], (x for layer in into for x in layer)):
            torch.index_select(home, 0, rows, out=w)

    def scatter(self, b: str, rows: torch.Tensor, bound) -> None:
        for home, w in zip(self.views[b], (x for layer in bound for x in layer)):
            home.index_copy_(0, rows, w)


@dataclass
class _Fit:
    """The bookkeeping of one trainer's fit in progress (as the locals of Trainer._fit)."""

    e: int
    epoch: int = 0
    on_epoch: Callable[[int], None] | None = None
    saved: tuple[torch.Tensor, ...] | None = None  # the trainer's state at the start (kept when it is peeked)

    def __post_init__(self) -> None:
        self.running = [True] * self.e
        self.best = [math.inf] * self.e
        self.wait = [0] * self.e
        self.epochs = np.zeros(self.e, dtype=np.int64)
        self.last_loss = np.full(self.e, np.nan)
        self.diverged: list[tuple[int, float]] = []


class SharedFits:
    """Fits of many trainers (runs of a sweep) advanced together, one epoch at a time.

    :meth:`start` begins a fit of trainer k on its own data; :meth:`epoch` trains every member of
    every fit in progress for one epoch as one tensor program and returns the fits that ended. Each
    trainer ends as its own ``Trainer.fit`` would have left it: the same shuffles from its own
    generator, early stopping, rollbacks and Adam steps, so the same numbers (tests/test_lockstep.py).
    One difference, in a failure case only: when a member has been rolled back while others of its
    trainer go on, Trainer.fit keeps computing it frozen, and a non-finite gradient there can make its
    weights NaN until the final check rolls it back a second time (two rollbacks counted, NaN weights
    seen by ``on_epoch`` meanwhile); here it has left the batch (one rollback). The final weights
    are the same.
    Fits need not start together: a run whose fit ended can go on to its next point and start
    another while the others train, so the batch stays full instead of waiting for the slowest
    member (what the per-run path's frozen members cost). Members that have stopped are left out.
    The members of an epoch are trained in chunks of at most ``chunk`` (measured:
    bench/bench_batched_training.py; beyond it the working set spills out of the cache).

    The trainers must share an architecture of plain dense layers, the ensemble size, the learning
    rate, the engine and the anchoring (all or none); every fit has the same batch size, patience, epoch cap and
    number of points."""

    def __init__(
        self,
        trainers: list[Trainer],
        n: int,
        batch_size: int,
        max_epochs: int,
        patience: int,
        chunk: int = 40,
    ) -> None:
        ref = trainers[0]
        for t in trainers:
            same = t.stack.spec == ref.stack.spec and t.members == ref.members and t.lr == ref.lr
            same = same and t.engine == ref.engine
            if not same or (t.anchor is None) != (ref.anchor is None):
                raise ValueError(
                    "shared fits: the trainers must share the architecture, ensemble size, lr, engine, anchoring"
                )
        if not ref.stack.dense:
            raise ValueError("shared fits: only plain dense stacks (the ensemble) can be batched")
        if int(max_epochs) < 1:
            raise ValueError(f"shared fits: max_epochs must be >= 1, got {max_epochs}")
        self.trainers, self.e, self.n = trainers, ref.members, int(n)
        self.bs = max(1, min(int(batch_size), self.n))
        self.full, self.rest = divmod(self.n, self.bs)
        self.n_batches = self.full + (self.rest > 0)
        self.max_epochs, self.patience, self.chunk = int(max_epochs), int(patience), max(1, int(chunk))
        self.home = _Home(trainers)
        K = len(trainers)
        self.X: torch.Tensor | None = None
        self.Y: torch.Tensor | None = None
        self.perms = torch.zeros(K, self.e, self.n, dtype=torch.long)
        self.fits: dict[int, _Fit] = {}
        self._keys: torch.Tensor | None = None  # the fused engine's shuffle draws [K * E, n]
        self._run: fused.Epochs | None = None  # the fused epoch, bound to the shared buffers

    @property
    def busy(self) -> bool:
        return bool(self.fits)

    def start(self, k: int, x: torch.Tensor, y: torch.Tensor, on_epoch: Callable[[int], None] | None = None) -> None:
        """Begin a fit of trainer k on x [n, in], y [n, out] (standardised). ``on_epoch(j)`` runs after
        its epoch j with the trainer holding the weights of that moment (as Trainer.fit's)."""
        if k in self.fits:
            raise ValueError(f"trainer {k} is already fitting")
        if x.ndim != 2 or x.shape[0] != self.n or y.shape[0] != self.n:
            raise ValueError(f"shared fits: every fit needs [{self.n}, .] data, got {tuple(x.shape)}")
        if self.X is None or self.Y is None:
            self.X = torch.zeros(len(self.trainers), self.n, x.shape[1])
            self.Y = torch.zeros(len(self.trainers), self.n, y.shape[1])
        self.X[k], self.Y[k] = x, y
        t = self.trainers[k]
        if (t.anchor is not None) != self.home.anchored:
            raise ValueError(f"trainer {k}: its anchoring changed since the shared fits were built")
        self.home.load(k, t)
        saved = (t.theta.clone(), t.m.clone(), t.v.clone(), t.steps.clone()) if on_epoch is not None else None
        self.fits[k] = _Fit(self.e, on_epoch=on_epoch, saved=saved)

    def epoch(self) -> list[tuple[int, FitReport]]:
        """One epoch of every fit in progress; the (trainer, report) of the fits that ended."""
        torch.set_flush_denormal(True)
        try:
            return self._epoch()
        finally:
            torch.set_flush_denormal(False)

    @torch.inference_mode()
    def _epoch(self) -> list[tuple[int, FitReport]]:
        if self.trainers[0].engine == "fused":
            return self._fused_epoch()
        e, n, home = self.e, self.n, self.home
        assert self.X is not None and self.Y is not None
        order = sorted(self.fits)
        # each trainer draws its shuffles as its own fit would (one sort for all of them)
        draws = torch.stack([torch.rand(e, n, generator=self.trainers[k].gen) for k in order])
        self.perms[order] = torch.argsort(draws, dim=2)
        members = [(k, j) for k in order for j in range(e) if self.fits[k].running[j]]
        owner = torch.tensor([k for k, _ in members], dtype=torch.long)
        rows = torch.tensor([k * e + j for k, j in members], dtype=torch.long)
        steps = home.steps[rows]
        # a trainer's step sizes are flat once all its training members have saturated (Trainer._schedule)
        unsat = torch.zeros(len(self.trainers), dtype=torch.bool)
        unsat[owner[steps < Trainer.saturated_steps]] = True
        ones = torch.ones(len(rows), dtype=torch.float64)
        lr_all = _lr_rows(self.trainers[0].lr, steps, ones, self.n_batches, ~unsat[owner])
        perm = self.perms[owner, torch.tensor([j for _, j in members], dtype=torch.long)]
        losses = []
        for c0 in range(0, len(rows), self.chunk):
            sl = slice(c0, c0 + self.chunk)
            losses.append(self._train_chunk(rows[sl], owner[sl], perm[sl], lr_all[:, sl]))
        home.steps[rows] = steps + self.n_batches
        return self._end_epoch(order, members, torch.cat(losses).tolist())

    def _end_epoch(self, order: list[int], members: list[tuple[int, int]], losses: list[float]):
        """Early stopping of each member (k, j) that trained, on its epoch loss; then the fits that ended."""
        for (k, j), li in zip(members, losses):
            f = self.fits[k]
            verdict = _early_stop(j, li, f.best, f.wait, f.epochs, f.last_loss, self.patience)
            if verdict == "diverged":
                f.diverged.append((j, li))
            f.running[j] = verdict == "go on"
        ended = []
        for k in order:
            f = self.fits[k]
            if f.on_epoch is not None:
                self._peek(k, f)
                f.on_epoch(f.epoch)
            f.epoch += 1
            if f.epoch >= self.max_epochs or not any(f.running):
                ended.append((k, self._finish(k, self.fits.pop(k))))
        return ended

    def _fused_epoch(self) -> list[tuple[int, FitReport]]:
        """The fused engine's epoch: every training member of every fit in one call, in place in the
        shared storage (its layout is the C epoch's), each trainer drawing its shuffle as its own fit."""
        e, home = self.e, self.home
        assert self.X is not None and self.Y is not None
        order = sorted(self.fits)
        if self._keys is None:
            self._keys = torch.zeros(len(self.trainers) * e, self.n)
        active = torch.zeros(len(self.trainers) * e, dtype=torch.bool)
        for k in order:
            self._keys[k * e : (k + 1) * e] = torch.rand(e, self.n, generator=self.trainers[k].gen)
            active[k * e : (k + 1) * e] = torch.tensor(self.fits[k].running)
        if self._run is None:  # the shared buffers stay where they are: bound once
            t0 = self.trainers[0]
            dims = [t0.stack.spec.n_in, *t0.stack.spec.hidden, t0.stack.spec.n_out]
            theta, m, v = home.flat["theta"], home.flat["m"], home.flat["v"]
            betas = (Trainer.beta1, Trainer.beta2)
            pull = (home.flat["anchor"], home.flat["anchor_rate"]) if home.anchored else (None, None)
            self._run = fused.Epochs(
                dims, len(active), theta, m, v, self.X, self.Y, self.bs, home.steps, t0.lr, betas, t0.eps, group=e,
                anchor=pull[0], anchor_rate=pull[1],
            )  # fmt: skip
        loss = self._run(self._keys, active).tolist()
        home.steps[active] += self.n_batches
        members = [(k, j) for k in order for j in range(e) if self.fits[k].running[j]]
        return self._end_epoch(order, members, [loss[k * e + j] for k, j in members])

    def _train_chunk(self, rows, owner, perm, lr_rows) -> torch.Tensor:
        assert self.X is not None and self.Y is not None
        c = _Chunk(self.home, rows)
        full, bs, rest, d_out = self.full, self.bs, self.rest, self.Y.shape[-1]
        d_full, d_rest = torch.empty(full, c.size, bs, d_out), torch.empty(c.size, rest, d_out)
        d_views = list(d_full.unbind(0)) + ([d_rest] if rest else [])
        scales = [2.0 / (bs * d_out)] * full + ([2.0 / (rest * d_out)] if rest else [])
        step = c.home.stack.residual_step(c.params, c.grads, self.trainers[0].gen)
        own = owner.view(-1, 1)
        eps = self.trainers[0].eps
        xb_all, yb_all = _batches(self.X[own, perm], full, bs), _batches(self.Y[own, perm], full, bs)
        for xb, yb, db, scale, lr_j in zip(xb_all, yb_all, d_views, scales, lr_rows.unbind(0)):
            step(xb, yb, db, scale)
            c.adam_step(lr_j, eps)
        c.put_back()
        return _epoch_loss(d_full, d_rest, self.n * d_out)

    def _peek(self, k: int, f: _Fit) -> None:
        """Trainer k takes the weights of its fit so far (a diverged member its state at the start)."""
        diverged = {j for j, _ in f.diverged}
        self.home.store(k, self.trainers[k], [j not in diverged for j in range(self.e)])
        self._restore(k, f, diverged)

    def _restore(self, k: int, f: _Fit, members) -> None:
        if f.saved is None:
            return  # the trainer still holds its state of the start of the fit
        t = self.trainers[k]
        for j in members:
            sel = t._member == j
            for buf, old in zip((t.theta, t.m, t.v), f.saved[:3]):
                buf[sel] = old[sel]
            t.steps[j] = f.saved[3][j]

    def _finish(self, k: int, f: _Fit) -> FitReport:
        """Write trainer k's members back (not those that diverged: they keep the state of the start
        of the fit, as Trainer._roll_back restores it); a member whose weights are not finite after
        its last step is rolled back too."""
        t = self.trainers[k]
        keep = [True] * self.e
        for j, why in f.diverged:
            keep[j] = False
            log.warning("member %d: non-finite training loss (%s); rolled back to the last good weights", j, why)
        for j, ok in enumerate(self.home.finite(k)):
            if keep[j] and not ok:
                keep[j] = False
                log.warning("member %d: non-finite training loss (non-finite weights); rolled back", j)
        self.home.store(k, t, keep)
        self._restore(k, f, [j for j in range(self.e) if not keep[j]])
        rollbacks = keep.count(False)
        t.rollbacks += rollbacks
        return FitReport(epochs=f.epochs, loss=f.last_loss, rollbacks=rollbacks)


def fit_many(
    trainers: list[Trainer],
    xs: list[torch.Tensor],
    ys: list[torch.Tensor],
    batch_size: int,
    max_epochs: int,
    patience: int,
    chunk: int = 40,
) -> list[FitReport]:
    """``trainers[k].fit(xs[k], ys[k], ...)`` for every k as one tensor program (:class:`SharedFits`),
    each on its own data xs[k] [N, in], ys[k] [N, out] of one N: the same numbers, in less time."""
    if not trainers:
        return []
    if len(xs) != len(trainers) or len(ys) != len(trainers):
        raise ValueError("fit_many: one x and one y per trainer")
    fits = SharedFits(trainers, xs[0].shape[0], batch_size, max_epochs, patience, chunk)
    for k, (x, y) in enumerate(zip(xs, ys)):
        fits.start(k, x, y)
    reports: dict[int, FitReport] = {}
    while fits.busy:
        reports.update(fits.epoch())
    return [reports[k] for k in range(len(trainers))]
