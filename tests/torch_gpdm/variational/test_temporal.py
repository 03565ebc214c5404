"""The temporal-prior posterior q(X) against dense numpy: ``S = inv(inv(K) + diag(lambda))``,
``mu = K mubar`` and the Gaussian KL from its textbook formula (``slogdet``, ``inv``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpdm.variational.temporal import (
    SequenceLayout,
    mean_field_kl,
    temporal_kernel,
    temporal_posterior,
    whitened_mean_field_kl,
)


def _numpy_kernel(n, lengthscale, jitter):
    t = np.arange(n, dtype=float)
    return np.exp(-0.5 * (t[:, None] - t[None]) ** 2 / lengthscale ** 2) + jitter * np.eye(n)


def test_posterior_and_kl_match_the_dense_formulas():
    rng = np.random.default_rng(0)
    lengths, q = [3, 6, 1], 2
    mubar = rng.normal(size=(sum(lengths), q))
    log_lambda = rng.normal(size=(sum(lengths), q))
    lengthscale, jitter = 2.3, 0.05
    layout = SequenceLayout(lengths)
    kernel = temporal_kernel(max(lengths), torch.tensor(lengthscale, dtype=torch.float64), jitter)
    means, variances, kl = temporal_posterior(torch.as_tensor(mubar), torch.as_tensor(log_lambda), layout, kernel)

    expected_means, expected_variances, expected_kl, start = [], [], 0.0, 0
    for n in lengths:
        K = _numpy_kernel(n, lengthscale, jitter)
        rows = slice(start, start + n)
        for d in range(q):
            S = np.linalg.inv(np.linalg.inv(K) + np.diag(np.exp(log_lambda[rows, d])))
            mu = K @ mubar[rows, d]
            expected_kl += 0.5 * (np.trace(np.linalg.solve(K, S)) + mu @ np.linalg.solve(K, mu) - n
                                  + np.linalg.slogdet(K)[1] - np.linalg.slogdet(S)[1])
            expected_means.append((rows, d, mu))
            expected_variances.append((rows, d, np.diag(S)))
        start += n
    for rows, d, mu in expected_means:
        np.testing.assert_allclose(means[rows, d].numpy(), mu, rtol=1e-10, atol=1e-12)
    for rows, d, var in expected_variances:
        np.testing.assert_allclose(variances[rows, d].numpy(), var, rtol=1e-9)
    assert float(kl) == pytest.approx(expected_kl, rel=1e-10)


def test_mean_field_kl_matches_the_dense_formula():
    rng = np.random.default_rng(2)
    means, log_variances = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    K = _numpy_kernel(7, 1.7, 1e-2)
    expected = sum(0.5 * (np.trace(np.linalg.solve(K, np.diag(np.exp(log_variances[:, d])))) - 7
                          + means[:, d] @ np.linalg.solve(K, means[:, d]) + np.linalg.slogdet(K)[1]
                          - log_variances[:, d].sum()) for d in range(3))
    factor = torch.linalg.cholesky(torch.as_tensor(K))
    assert float(mean_field_kl(torch.as_tensor(means), torch.as_tensor(log_variances), factor)) == pytest.approx(
        expected, rel=1e-11)


def test_whitened_mean_field_kl_matches_the_dense_formula_at_the_unwhitened_means():
    rng = np.random.default_rng(3)
    whitened, log_variances = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    K = _numpy_kernel(7, 1.7, 1e-2)
    means = np.linalg.cholesky(K) @ whitened
    expected = sum(0.5 * (np.trace(np.linalg.solve(K, np.diag(np.exp(log_variances[:, d])))) - 7
                          + means[:, d] @ np.linalg.solve(K, means[:, d]) + np.linalg.slogdet(K)[1]
                          - log_variances[:, d].sum()) for d in range(3))
    factor = torch.linalg.cholesky(torch.as_tensor(K))
    value = whitened_mean_field_kl(torch.as_tensor(whitened), torch.as_tensor(log_variances), factor)
    assert float(value) == pytest.approx(expected, rel=1e-11)


def test_layout_rejects_empty_sequences():
    with pytest.raises(ValueError, match="positive"):
        SequenceLayout([3, 0])
