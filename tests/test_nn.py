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


@pytest.mark.parametrize("engine", ["torch", "c"])
def test_trainer_adam_matches_torch_adam_on_one_member(engine):
    """Full-batch epochs of our Adam (either engine) equal autograd with Keras-style Adam."""
    from dynamics.learned import engine as c_engine

    if engine == "c" and c_engine.resolve("auto", quiet=True) != "c":
        pytest.skip("no C compiler")
    stack = stack_from(3, 2, (5,))
    gen = torch.Generator().manual_seed(0)
    tr = Trainer(stack, 1, gen, lr=1e-2, engine=engine)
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
