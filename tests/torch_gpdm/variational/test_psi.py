"""The RBF psi statistics against Monte Carlo averages of the kernel itself, and their
zero-variance limit against the kernel matrices (both computed here with numpy, from the kernel's
definition, not from the closed forms under test)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpdm.variational.psi import InducingPairs, rbf_psi_statistics


def _kernel(x, z, lengthscales, variance):
    """numpy ARD RBF, ``x (..., q)`` against ``z (M, q)`` -> ``(..., M)``."""
    return variance * np.exp(-0.5 * (((x[..., None, :] - z) / lengthscales) ** 2).sum(-1))


@pytest.fixture
def problem():
    rng = np.random.default_rng(3)
    means = rng.normal(size=(3, 2))
    variances = rng.uniform(0.05, 0.6, size=(3, 2))
    inducing = rng.normal(size=(4, 2))
    return means, variances, inducing, np.array([0.8, 1.7]), 1.9


def _torch(*arrays):
    return [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]


def test_psi_statistics_are_the_kernel_averaged_over_the_inputs(problem):
    means, variances, inducing, lengthscales, variance = problem
    rng = np.random.default_rng(7)
    draws = means + np.sqrt(variances) * rng.normal(size=(200_000, *means.shape))  # (S, n, q)
    k = _kernel(draws, inducing, lengthscales, variance)  # (S, n, M)
    outer = k[..., :, None] * k[..., None, :]  # (S, n, M, M)
    psi1, psi2 = rbf_psi_statistics(*_torch(means, variances, inducing, lengthscales, variance),
                                    InducingPairs(4), per_frame=True)
    standard_error1 = k.std(0) / np.sqrt(len(k))
    standard_error2 = outer.std(0) / np.sqrt(len(k))
    assert np.all(np.abs(psi1.numpy() - k.mean(0)) < 5 * standard_error1 + 1e-12)
    assert np.all(np.abs(psi2.numpy() - outer.mean(0)) < 5 * standard_error2 + 1e-12)
    _, summed = rbf_psi_statistics(*_torch(means, variances, inducing, lengthscales, variance), InducingPairs(4))
    np.testing.assert_allclose(summed.numpy(), psi2.numpy().sum(0), rtol=1e-13)
    # a wrong closed form is far outside the Monte Carlo error: the check can fail
    assert np.abs(_kernel(means, inducing, lengthscales, variance) - k.mean(0)).max() > 20 * standard_error1.max()


def test_psi_statistics_at_zero_variance_are_the_kernel_matrices(problem):
    means, _, inducing, lengthscales, variance = problem
    psi1, psi2 = rbf_psi_statistics(*_torch(means, np.zeros_like(means), inducing, lengthscales, variance),
                                    InducingPairs(4))
    cross = _kernel(means, inducing, lengthscales, variance)
    np.testing.assert_allclose(psi1.numpy(), cross, rtol=1e-12)
    np.testing.assert_allclose(psi2.numpy(), cross.T @ cross, rtol=1e-11)
