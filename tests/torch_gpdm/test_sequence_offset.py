"""``sequence_offset``: a sequence's per-channel offset from a model's mean, shrunk by empirical Bayes.

The residuals are drawn here with known offsets, so the truth is independent of the estimator:
    r_td = b_d + e_td,  b_d ~ N(0, rho s^2),  e_td ~ N(0, s^2)."""

from __future__ import annotations

import numpy as np
import torch

from torch_gpdm.reconstruct import sequence_offset


def _draw(frames, channels, rho, seed, scale=None):
    rng = np.random.default_rng(seed)
    scale = np.ones(channels) if scale is None else scale
    offsets = np.sqrt(rho) * scale * rng.standard_normal(channels)
    residuals = offsets + scale * rng.standard_normal((frames, channels))
    return torch.as_tensor(residuals), torch.as_tensor(offsets)


def _estimate(residuals, seen=None):
    seen = torch.ones_like(residuals, dtype=torch.bool) if seen is None else seen
    return sequence_offset(residuals, seen, torch.zeros_like(residuals))


def test_it_beats_the_plain_average_on_average():
    """The shrunk estimate's squared error is below the per-channel average's (James-Stein: the
    posterior mean is the better estimator whenever the prior holds), on each of ten draws pooled."""
    shrunk = plain = 0.0
    for seed in range(10):
        residuals, offsets = _draw(frames=8, channels=40, rho=0.1, seed=seed)
        shrunk += float(((_estimate(residuals) - offsets) ** 2).sum())
        plain += float(((residuals.mean(0) - offsets) ** 2).sum())
    # the expected ratio is rho / (rho + 1/n) = 0.44 here
    assert shrunk < 0.7 * plain


def test_large_offsets_come_back_nearly_unshrunk():
    residuals, offsets = _draw(frames=200, channels=30, rho=1.0, seed=3, scale=np.linspace(0.5, 2.0, 30))
    estimate = _estimate(residuals)
    standard_error = np.linspace(0.5, 2.0, 30) / np.sqrt(200)
    assert np.all(np.abs(estimate.numpy() - offsets.numpy()) < 4 * standard_error)
    assert float(estimate.abs().sum()) > 0.95 * float(residuals.mean(0).abs().sum())


def test_no_offset_shrinks_to_almost_nothing():
    residuals, _ = _draw(frames=50, channels=40, rho=0.0, seed=5)
    assert float(_estimate(residuals).abs().mean()) < 0.3 * float(residuals.mean(0).abs().mean())


def test_a_channel_seen_once_or_never_gets_no_offset():
    residuals, _ = _draw(frames=30, channels=4, rho=1.0, seed=7)
    seen = torch.ones_like(residuals, dtype=torch.bool)
    seen[:, 1] = False
    seen[1:, 2] = False
    estimate = _estimate(residuals, seen)
    assert estimate[1] == 0 and estimate[2] == 0
    assert estimate[0] != 0 and estimate[3] != 0
    assert torch.count_nonzero(_estimate(residuals, torch.zeros_like(seen))) == 0
