"""ESS and split R-hat against analytic values and emcee's autocorrelation time.

AR(1) chains ``x_t = phi x_{t-1} + e_t`` have integrated autocorrelation time
``tau = (1 + phi) / (1 - phi)``, so ``ESS = chains * draws / tau``; chains drawn around different
means have an R-hat fixed by the between- and within-chain variances.
"""

from __future__ import annotations

import math

import emcee
import numpy as np
import pytest
import torch

from torch_gpdm.mcmc.diagnostics import effective_sample_size, split_rhat, summarize


def ar1(phi, chains=4, draws=4000, dims=2, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((chains, draws, dims)) * math.sqrt(1 - phi * phi)
    x = np.empty_like(noise)
    x[:, 0] = rng.standard_normal((chains, dims))
    for t in range(1, draws):
        x[:, t] = phi * x[:, t - 1] + noise[:, t]
    return torch.from_numpy(x)


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.9])
def test_ess_of_ar1_chains_matches_the_analytic_value(phi):
    draws = ar1(phi)
    expected = 4 * 4000 * (1 - phi) / (1 + phi)
    ess = effective_sample_size(draws)
    assert ess.shape == (2,)
    assert torch.allclose(ess, torch.full_like(ess, expected), rtol=0.15)


def test_ess_agrees_with_emcee_autocorrelation_time():
    draws = ar1(0.8, chains=8, draws=3000, dims=3, seed=1)
    tau = emcee.autocorr.integrated_time(draws.numpy().transpose(1, 0, 2), quiet=True)
    ours = 8 * 3000 / effective_sample_size(draws).numpy()
    assert np.allclose(ours, tau, rtol=0.15)


def test_antithetic_chains_are_capped():
    draws = ar1(-0.9, chains=4, draws=2000)  # negatively correlated: ESS above the draw count
    ess = effective_sample_size(draws)
    total = 4 * 2000
    assert (ess > total).all() and (ess <= total * math.log10(total) + 1e-9).all()


def test_rhat_is_one_for_agreeing_chains_and_analytic_for_shifted_ones():
    draws = ar1(0.0, chains=4, draws=4000, dims=1, seed=2)
    assert float(split_rhat(draws)) == pytest.approx(1.0, abs=0.005)
    shifted = draws.clone()
    shifted[3] += 3.0
    # halves' means 0 (six of them) and 3 (two): unbiased variance 13.5 / 7 of the halves' means
    assert float(split_rhat(shifted)) == pytest.approx(math.sqrt(1 + 13.5 / 7), rel=0.03)


def test_split_rhat_sees_a_trend_inside_one_chain():
    trend = torch.linspace(0, 4, 2000, dtype=torch.float64).reshape(1, -1, 1)
    draws = trend + ar1(0.0, chains=1, draws=2000, dims=1, seed=3)
    assert float(split_rhat(draws)) > 1.3


def test_event_shape_is_kept_and_frozen_dimensions_are_reported():
    draws = ar1(0.3, chains=2, draws=200, dims=6).reshape(2, 200, 2, 3)
    assert effective_sample_size(draws).shape == (2, 3)
    assert split_rhat(draws).shape == (2, 3)
    frozen = draws.clone()
    frozen[..., 0, 0] = 1.0
    report = summarize(frozen, accept_prob=torch.full((2, 200), 0.8), divergences=torch.zeros(2, 200), seconds=2.0)
    assert report["frozen_dims"] == 1 and math.isfinite(report["ess_min"]) and report["acceptance"] == pytest.approx(0.8)
    assert report["ess_per_second"] == pytest.approx(report["ess_min"] / 2.0)


@pytest.mark.parametrize("bad, match", [(torch.zeros(5), "chains, draws"), (torch.zeros(2, 3), "at least 4"),
                                        (torch.full((2, 10), math.nan), "NaN")])
def test_bad_draws_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        effective_sample_size(bad)


@pytest.mark.parametrize("phi", [0.0, 0.8])
def test_ess_against_exact_draws_matches_the_analytic_value(phi):
    """Many coordinates average out the chi-square noise of a single squared error."""
    from torch_gpdm.mcmc.diagnostics import ess_against_exact

    draws = ar1(phi, chains=4, draws=500, dims=400, seed=4)
    exact = torch.from_numpy(np.random.default_rng(5).standard_normal((20000, 400)))
    expected = 4 * 500 * (1 - phi) / (1 + phi)
    expected_squares = 4 * 500 * (1 - phi**2) / (1 + phi**2)  # x^2 of a Gaussian AR(1) has lag-1 correlation phi^2
    scores = ess_against_exact(draws, exact)
    assert 0.8 < scores["mean"] / expected < 1.25, scores
    assert 0.8 < scores["second_moment"] / expected_squares < 1.25, scores


def test_ess_against_exact_draws_scores_a_run_stuck_near_its_start_low():
    """Chains that never left a small ball around the true mean: the mean looks good, the second
    moment gives them away (Stan's ESS of such a run counts its starting points)."""
    from torch_gpdm.mcmc.diagnostics import ess_against_exact

    rng = np.random.default_rng(6)
    stuck = torch.from_numpy(0.05 * rng.standard_normal((50, 1, 100)) + 0.001 * rng.standard_normal((50, 40, 100)))
    exact = torch.from_numpy(rng.standard_normal((5000, 100)))
    scores = ess_against_exact(stuck, exact)
    assert scores["mean"] > 50 and scores["ess"] < 5.0, scores
    with pytest.raises(ValueError, match="event size"):
        ess_against_exact(stuck, exact[:, :10])
