"""The hand-written backward pass of the vectorised stack against torch autograd."""

import numpy as np
import pytest
import torch

from dynamics.learned.nn import stack_from
from dynamics.learned.training import Trainer


def _autograd_check(stack, members, x, gy, gen_seed=0):
    gen = torch.Generator().manual_seed(gen_seed)
    theta = stack.init(gen, members).double()
    x = x.double()
    # manual
    params = stack.bind(theta, members)
    g = torch.zeros_like(theta)
    grads = stack.bind(g, members)
    y, caches = stack.forward(params, x, torch.Generator().manual_seed(7))
    stack.backward(params, caches, gy.double(), grads)
    # autograd, same random draws (same generator seed)
    t2 = theta.clone().requires_grad_(True)
    y2, _ = stack.forward(stack.bind(t2, members), x, torch.Generator().manual_seed(7))
    (y2 * gy.double()).sum().backward()
    return y, y2, g, t2.grad


@pytest.mark.parametrize("hidden", [(8,), (16, 16), (4, 8, 4)])
def test_dense_ensemble_gradient_matches_autograd(hidden):
    stack = stack_from(6, 3, hidden)
    E, N = 5, 11
    x = torch.randn(E, N, 6)
    gy = torch.randn(E, N, 3)
    y, y2, g, g2 = _autograd_check(stack, E, x, gy)
    torch.testing.assert_close(y, y2)
    torch.testing.assert_close(g, g2, rtol=1e-9, atol=1e-12)


def test_dropout_gradient_matches_autograd():
    stack = stack_from(6, 3, (16, 16), dropout=0.2)
    x, gy = torch.randn(1, 9, 6), torch.randn(1, 9, 3)
    y, y2, g, g2 = _autograd_check(stack, 1, x, gy)
    torch.testing.assert_close(y, y2)
    torch.testing.assert_close(g, g2, rtol=1e-9, atol=1e-12)


def test_flipout_gradient_and_kl_match_autograd():
    stack = stack_from(6, 3, (16,), flipout=True)
    x, gy = torch.randn(1, 9, 6), torch.randn(1, 9, 3)
    y, y2, g, g2 = _autograd_check(stack, 1, x, gy)
    torch.testing.assert_close(y, y2)
    torch.testing.assert_close(g, g2, rtol=1e-9, atol=1e-12)
    # the KL penalty's gradient
    theta = stack.init(torch.Generator().manual_seed(1), 1).double()
    g = torch.zeros_like(theta)
    kl = stack.penalty(stack.bind(theta, 1), stack.bind(g, 1), weight=0.5)
    t2 = theta.clone().requires_grad_(True)
    kl2 = stack.penalty(stack.bind(t2, 1), stack.bind(torch.zeros_like(theta), 1), weight=0.5)
    (0.5 * kl2.sum()).backward()
    torch.testing.assert_close(kl, kl2.detach())
    torch.testing.assert_close(g, t2.grad, rtol=1e-9, atol=1e-12)


def test_flipout_perturbation_is_zero_mean_and_decorrelated_per_example():
    """One eps per copy, but per-example random signs: two identical examples get uncorrelated noise."""
    stack = stack_from(2, 1, (4,), flipout=True)
    theta = stack.init(torch.Generator().manual_seed(0), 1)
    params = stack.bind(theta, 1)
    x = torch.ones(4000, 2, 2)  # 4000 copies of a mini-batch of two identical examples
    y, _ = stack.forward(params, x, torch.Generator().manual_seed(3))
    w1, b1 = params[0]
    mu, _, b = params[1]
    h = torch.relu(x @ w1 + b1)
    noise = (y - (h @ mu + b))[:, :, 0]  # the Flipout perturbation of each example
    assert float(noise.std()) > 0
    assert abs(float(noise.mean())) < 0.05 * float(noise.std())
    corr = np.corrcoef(noise[:, 0].numpy(), noise[:, 1].numpy())[0, 1]
    assert abs(corr) < 0.1


def test_member_layout_views_are_contiguous_blocks():
    stack = stack_from(6, 3, (32, 32))
    E = 4
    theta = torch.arange(E * stack.size, dtype=torch.float32)
    params = stack.bind(theta, E)
    w1 = params[0][0]
    assert w1.shape == (E, 6, 32) and w1.is_contiguous()
    member = stack.member_index(E)
    assert member.shape == (E * stack.size,)
    # every element of member 2's first weight matrix is tagged 2
    idx = w1[2].reshape(-1).long()
    assert bool((member[idx] == 2).all())


def test_trainer_adam_matches_torch_adam_on_one_member():
    """One full-batch epoch of our Adam equals torch.optim.Adam with the Keras epsilon convention."""
    stack = stack_from(3, 2, (5,))
    gen = torch.Generator().manual_seed(0)
    tr = Trainer(stack, 1, gen, lr=1e-2)
    theta0 = tr.theta.clone()
    x, y = torch.randn(8, 3), torch.randn(8, 2)
    tr.fit(x, y, batch_size=8, max_epochs=3, patience=100)
    # reference: autograd + explicit Keras-style Adam on the same data (order irrelevant: full batch)
    t = theta0.clone().double().requires_grad_(True)
    m = torch.zeros_like(t)
    v = torch.zeros_like(t)
    for k in range(1, 4):
        out, _ = stack.forward(stack.bind(t, 1), x.double().unsqueeze(0), gen)
        loss = ((out - y.double()) ** 2).mean()
        (g,) = torch.autograd.grad(loss, t)
        with torch.no_grad():
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            lr_t = 1e-2 * (1 - 0.999**k) ** 0.5 / (1 - 0.9**k)
            t -= lr_t * m / (v.sqrt() + 1e-7)
    torch.testing.assert_close(tr.theta.double(), t.detach(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("hidden", [(8,), (16, 16), (4, 8, 4)])
def test_unrolled_dense_step_equals_the_layer_path(hidden):
    """The ensemble's fast training step gives the same residual and gradient as forward/backward."""
    stack = stack_from(6, 3, hidden)
    E, N = 4, 13
    theta = stack.init(torch.Generator().manual_seed(0), E).double()
    x, y = torch.randn(E, N, 6).double(), torch.randn(E, N, 3).double()
    params = stack.bind(theta, E)
    g_fast, g_ref = torch.zeros_like(theta), torch.zeros_like(theta)
    d = torch.empty(E, N, 3).double()
    stack.residual_step(params, stack.bind(g_fast, E), torch.Generator())(x, y, d, 0.5)
    out, caches = stack.forward(params, x, torch.Generator())
    stack.backward(params, caches, (out - y) * 0.5, stack.bind(g_ref, E))
    torch.testing.assert_close(d, out - y)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-12, atol=1e-14)


def test_trainer_with_every_member_its_own_data():
    """Per-member data x [E, N, in]: the same data for all is the shared-data fit bit for bit, and with
    different data each member trains as it would alone (full batch: the order does not matter)."""
    stack = stack_from(3, 2, (8,))
    x, y = torch.randn(12, 3), torch.randn(12, 2)
    a = Trainer(stack, 4, torch.Generator().manual_seed(1), lr=1e-2)
    b = Trainer(stack, 4, torch.Generator().manual_seed(1), lr=1e-2)
    a.fit(x, y, batch_size=5, max_epochs=4, patience=100)
    b.fit(x.expand(4, -1, -1).contiguous(), y.expand(4, -1, -1).contiguous(), batch_size=5, max_epochs=4, patience=100)
    assert torch.equal(a.theta, b.theta)
    xs, ys = torch.randn(4, 12, 3), torch.randn(4, 12, 2)
    batch = Trainer(stack, 4, torch.Generator().manual_seed(2), lr=1e-2)
    init = [[t.clone() for t in layer] for layer in batch.params]
    rep = batch.fit(xs, ys, batch_size=12, max_epochs=6, patience=100)
    assert rep.epochs.tolist() == [6] * 4
    for i in range(4):
        alone = Trainer(stack, 1, torch.Generator().manual_seed(3), lr=1e-2)
        for layer, layer0 in zip(alone.params, init):
            for t, t0 in zip(layer, layer0):
                t.copy_(t0[i : i + 1])
        alone.fit(xs[i], ys[i], batch_size=12, max_epochs=6, patience=100)
        for layer, layer_b in zip(alone.params, batch.params):
            for t, tb in zip(layer, layer_b):
                torch.testing.assert_close(t[0], tb[i], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="per-member data"):
        batch.fit(torch.randn(3, 12, 3), torch.randn(3, 12, 2), batch_size=4, max_epochs=1, patience=1)
