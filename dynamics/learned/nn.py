"""A vectorised stack of E small MLPs with a hand-written backward pass.

Parameters of all E members live in one flat tensor, laid out parameter by parameter: every layer
sees contiguous views W [E, in, out] and b [E, 1, out] of it (the mbrl-lib ensemble layer). Activations
carry a leading "copy" axis C: C = E when training an ensemble; C = S stochastic passes of a single
network (E = 1, weights broadcast) for MC dropout and Flipout prediction.

Why no autograd: these nets are tiny (6-32-32-3), so a training step is dominated by per-kernel
overhead, and the explicit backward needs fewer kernels than autograd's graph. This is the torch
engine (the reference, and the engine of dropout and flipout); tests/test_nn.py checks every
gradient against autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

_relu_backward = torch.ops.aten.threshold_backward


def _glorot(gen: torch.Generator, e: int, n_in: int, n_out: int) -> torch.Tensor:
    lim = math.sqrt(6.0 / (n_in + n_out))
    return (torch.rand(e, n_in, n_out, generator=gen) * 2 - 1) * lim


class Dense:
    """y = x W + b, optionally ReLU. Params per member: W [in, out], b [1, out]."""

    biases = (1,)  # which of ``shapes`` are bias vectors

    def __init__(self, n_in: int, n_out: int, relu: bool) -> None:
        self.n_in, self.n_out, self.relu = n_in, n_out, relu
        self.shapes = ((n_in, n_out), (1, n_out))

    def init(self, gen: torch.Generator, e: int) -> list[torch.Tensor]:
        return [_glorot(gen, e, self.n_in, self.n_out), torch.zeros(e, 1, self.n_out)]

    def forward(self, p, x, gen):
        w, b = p
        c = x.shape[0]
        if w.shape[0] != c:  # one network, C stochastic copies
            w, b = w.expand(c, -1, -1), b.expand(c, -1, -1)
        z = torch.baddbmm(b, x, w)
        if self.relu:
            z.relu_()
        return z, (x, z)

    def backward(self, p, cache, gy, gp, need_gx: bool):
        x, z = cache
        if self.relu:
            gy = _relu_backward(gy, z, 0)
        torch.bmm(x.transpose(1, 2), gy, out=gp[0])
        torch.sum(gy, dim=1, keepdim=True, out=gp[1])
        return torch.bmm(gy, p[0].transpose(1, 2)) if need_gx else None


class Dropout:
    """Inverted dropout at rate ``rate``, active in training and in MC prediction. No params."""

    shapes = ()
    biases = ()

    def __init__(self, rate: float) -> None:
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"dropout rate must be in [0, 1), got {rate}")
        self.rate = rate

    def init(self, gen, e):
        return []

    def forward(self, p, x, gen):
        keep = (torch.rand(x.shape, generator=gen) >= self.rate).to(x.dtype).mul_(1.0 / (1.0 - self.rate))
        return x * keep, keep

    def backward(self, p, keep, gy, gp, need_gx: bool):
        return gy * keep


class Flipout:
    """Variational dense layer with Flipout sign flips (Wen et al. 2018), linear output.

    Posterior per weight N(mu, softplus(rho)^2), deterministic bias, prior N(0, 1).
    Params per member: W_mu [in, out], W_rho [in, out], b [1, out]. Each copy c draws one weight
    perturbation eps [in, out]; per-example random signs s_in [N, in], s_out [N, out] decorrelate
    the examples of a mini-batch:  y = x W_mu + b + ((x * s_in) (sigma * eps)) * s_out.
    """

    biases = (2,)

    def __init__(self, n_in: int, n_out: int) -> None:
        self.n_in, self.n_out = n_in, n_out
        self.shapes = ((n_in, n_out), (n_in, n_out), (1, n_out))

    def init(self, gen, e):
        # TFP's default_mean_field_normal_fn: loc ~ N(0, 0.1), untransformed scale ~ N(-3, 0.1).
        mu = torch.randn(e, self.n_in, self.n_out, generator=gen) * 0.1
        rho = torch.randn(e, self.n_in, self.n_out, generator=gen) * 0.1 - 3.0
        return [mu, rho, torch.zeros(e, 1, self.n_out)]

    def forward(self, p, x, gen):
        mu, rho, b = p
        c, n, _ = x.shape
        dw = F.softplus(rho) * (eps := torch.randn(c, self.n_in, self.n_out, generator=gen))  # [C, in, out]
        s_in = torch.randint(0, 2, (c, n, self.n_in), generator=gen).to(x.dtype).mul_(2).sub_(1)
        s_out = torch.randint(0, 2, (c, n, self.n_out), generator=gen).to(x.dtype).mul_(2).sub_(1)
        if mu.shape[0] != c:
            mu, b = mu.expand(c, -1, -1), b.expand(c, -1, -1)
        xs = x * s_in
        y = torch.baddbmm(b, x, mu) + torch.bmm(xs, dw) * s_out
        return y, (x, xs, s_in, s_out, eps, dw)

    def backward(self, p, cache, gy, gp, need_gx: bool):
        x, xs, s_in, s_out, eps, dw = cache
        mu, rho, _ = p
        gq = gy * s_out
        torch.bmm(x.transpose(1, 2), gy, out=gp[0])
        torch.mul(torch.bmm(xs.transpose(1, 2), gq) * eps, torch.sigmoid(rho), out=gp[1])
        torch.sum(gy, dim=1, keepdim=True, out=gp[2])
        if not need_gx:
            return None
        return torch.bmm(gy, mu.transpose(1, 2)) + torch.bmm(gq, dw.transpose(1, 2)) * s_in

    def kl(self, p, gp, weight: float) -> torch.Tensor:
        """KL(q || N(0, 1)) summed over the weights, per member [E]; adds weight * dKL to gp."""
        mu, rho, _ = p
        sigma = F.softplus(rho)
        kl = (-torch.log(sigma) + 0.5 * (sigma**2 + mu**2) - 0.5).sum(dim=(1, 2))
        with torch.no_grad():  # gradient bookkeeping, never itself differentiated
            gp[0].add_(mu, alpha=weight)
            gp[1].add_((sigma - 1.0 / sigma) * torch.sigmoid(rho), alpha=weight)
        return kl


@dataclass(frozen=True)
class StackSpec:
    """Architecture of one member: n_in -> hidden... -> n_out."""

    n_in: int
    n_out: int
    hidden: tuple[int, ...]
    dropout: float = 0.0
    flipout: bool = False


Params = list[tuple[torch.Tensor, ...]]  # per layer, views [E, *shape] of a flat buffer


class MLPStack:
    """E MLPs of one architecture, evaluated and differentiated together.

    ``forward(params, x [C, N, in]) -> y [C, N, out]`` with C == E (or E == 1, broadcast);
    ``backward(params, caches, gy [E, N, out], grads)`` writes the gradient into ``grads``.
    """

    def __init__(self, spec: StackSpec) -> None:
        if spec.n_in < 1 or spec.n_out < 1 or any(h < 1 for h in spec.hidden):
            raise ValueError(f"layer sizes must be positive, got {spec}")
        self.spec = spec
        sizes = (spec.n_in, *spec.hidden)
        layers: list = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers.append(Dense(a, b, relu=True))
            if spec.dropout > 0:
                layers.append(Dropout(spec.dropout))
        layers.append(Flipout(sizes[-1], spec.n_out) if spec.flipout else Dense(sizes[-1], spec.n_out, relu=False))
        self.layers = layers
        self.shapes = [s for layer in layers for s in layer.shapes]
        self.is_bias = [j in layer.biases for layer in layers for j in range(len(layer.shapes))]
        self.numel = [math.prod(s) for s in self.shapes]
        self.size = sum(self.numel)  # parameters per member
        self.dense = all(isinstance(layer, Dense) for layer in layers)  # plain dense ReLU layers only

    def init(self, gen: torch.Generator, members: int) -> torch.Tensor:
        """Fresh parameters, flat [members * size] (Glorot-uniform weights, zero biases)."""
        return torch.cat([t.reshape(-1) for layer in self.layers for t in layer.init(gen, members)])

    def bind(self, flat: torch.Tensor, members: int) -> Params:
        """Per-layer contiguous views [E, *shape] of a flat buffer; valid while it is updated in place."""
        out, o = [], 0
        for layer in self.layers:
            views = []
            for s in layer.shapes:
                n = members * math.prod(s)
                views.append(flat[o : o + n].view(members, *s))
                o += n
            out.append(tuple(views))
        return out

    def member_index(self, members: int) -> torch.Tensor:
        """[members * size] the member each element of the flat buffer belongs to."""
        return torch.cat([torch.arange(members).repeat_interleave(n) for n in self.numel])

    def forward(self, params: Params, x: torch.Tensor, gen: torch.Generator):
        """x [C, N, in] -> (y [C, N, out], caches for backward)."""
        caches = []
        for layer, p in zip(self.layers, params):
            x, cache = layer.forward(p, x, gen)
            caches.append(cache)
        return x, caches

    def backward(self, params: Params, caches, gy: torch.Tensor, grads: Params) -> None:
        """Write the gradient of sum(y * gy) with respect to the parameters into ``grads`` (C == E)."""
        for i in range(len(self.layers) - 1, -1, -1):
            gy = self.layers[i].backward(params[i], caches[i], gy, grads[i], i > 0)

    def penalty(self, params: Params, grads: Params, weight: float) -> torch.Tensor | None:
        """KL [E] of the variational layer (None when there is none); adds weight * dKL to grads."""
        last = self.layers[-1]
        if not isinstance(last, Flipout):
            return None
        return last.kl(params[-1], grads[-1], weight)


def stack_from(n_in: int, n_out: int, hidden: Sequence[int], dropout: float = 0.0, flipout: bool = False) -> MLPStack:
    return MLPStack(StackSpec(n_in, n_out, tuple(int(h) for h in hidden), float(dropout), bool(flipout)))
