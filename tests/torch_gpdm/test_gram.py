"""The hand-written Gram and GP data-term gradients against plain autograd of the formulas."""

from __future__ import annotations

import pytest
import torch

from torch_gpdm.gram import gp_data_term, gram_matrix

PARTS = {"linear+rbf": ("lin", "gamma", "amp"), "rbf": ("gamma", "amp"), "linear": ("lin",)}


def _explicit_gram(inputs, lin=None, gamma=None, amp=None, noise=None):
    """The kernel written elementwise, for autograd to differentiate."""
    diff = inputs.unsqueeze(1) - inputs.unsqueeze(0)
    gram = noise * torch.eye(inputs.shape[0], dtype=inputs.dtype)
    if lin is not None:
        gram = gram + lin * inputs @ inputs.T
    if amp is not None:
        gram = gram + amp * torch.exp(-0.5 * gamma * (diff * diff).sum(-1))
    return gram


def _problem(kind, seed=0, n=12, d=3):
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randn(n, d, dtype=torch.float64, generator=generator, requires_grad=True)
    values = {"lin": 0.7, "gamma": 0.9, "amp": 1.3}
    params = {name: torch.tensor(values[name], dtype=torch.float64, requires_grad=True) for name in PARTS[kind]}
    noise = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    targets = torch.randn(n, 4, dtype=torch.float64, generator=generator, requires_grad=True)
    return inputs, params, noise, targets


@pytest.mark.parametrize("kind", sorted(PARTS))
def test_gram_matrix_value_and_gradient_with_asymmetric_use(kind):
    inputs, params, noise, _ = _problem(kind)
    weights = torch.randn(12, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(1))  # not symmetric
    fast = gram_matrix(inputs, noise=noise, **params)
    slow = _explicit_gram(inputs, noise=noise, **params)
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
    leaves = [inputs, noise, *params.values()]
    fast_grads = torch.autograd.grad((fast * weights).sum(), leaves)
    slow_grads = torch.autograd.grad((slow * weights).sum(), leaves)
    for a, b in zip(fast_grads, slow_grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kind", sorted(PARTS))
def test_data_term_matches_slogdet_and_solve(kind):
    inputs, params, noise, targets = _problem(kind, seed=2)
    fast = gp_data_term(inputs, targets, noise=noise, **params)
    gram = _explicit_gram(inputs, noise=noise, **params)
    slow = 0.5 * targets.shape[1] * torch.linalg.slogdet(gram)[1] + 0.5 * (targets * torch.linalg.solve(gram, targets)).sum()
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
    leaves = [inputs, noise, targets, *params.values()]
    for a, b in zip(torch.autograd.grad(fast, leaves), torch.autograd.grad(slow, leaves)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", sorted(PARTS))
def test_gradcheck(kind):
    inputs, params, noise, targets = _problem(kind, seed=3, n=7, d=2)
    names = list(params)

    def term(x, nz, y, *values):
        return gp_data_term(x, y, noise=nz, **dict(zip(names, values)))

    assert torch.autograd.gradcheck(term, (inputs, noise, targets, *params.values()))
    assert torch.autograd.gradcheck(
        lambda x, nz, *values: gram_matrix(x, noise=nz, **dict(zip(names, values))), (inputs, noise, *params.values())
    )


def test_missing_parts_are_refused():
    x = torch.zeros(3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="linear part, an RBF part"):
        gram_matrix(x, noise=torch.tensor(1.0))
    with pytest.raises(ValueError, match="gamma and amp"):
        gram_matrix(x, amp=torch.tensor(1.0), noise=torch.tensor(1.0))
