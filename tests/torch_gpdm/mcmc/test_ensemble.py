"""The emcee-backed ensemble sampler on the same known targets as HMC, and the HMC-emcee
agreement check (which must also be able to say "they disagree").

Known values: analytic Gaussian moments and marginal CDFs (scipy.stats.kstest).
"""

from __future__ import annotations

import math

import pytest
import torch
from test_hmc import COV_2D, MEAN_2D, gaussian, ill_conditioned, ks_pvalues, seeded

from torch_gpdm.mcmc.ensemble import EnsembleState, agreement, run_emcee
from torch_gpdm.mcmc.hmc import run_hmc


def ball(walkers, dim, centre=0.0, scale=0.1, seed=0):
    return centre + scale * torch.randn(walkers, dim, dtype=torch.float64, generator=seeded(seed))


def independent_every(result) -> int:
    """Draws apart that are nearly independent (twice emcee's autocorrelation time): the K-S test
    assumes independent draws, and an ensemble's successive draws are far from it."""
    return math.ceil(2 * float(result.autocorr_time().max()))


def test_emcee_correlated_2d_gaussian_moments_and_ks():
    result = run_emcee(gaussian(MEAN_2D, COV_2D), ball(16, 2, MEAN_2D), steps=1500, burn=300, generator=seeded(1))
    assert result.samples.shape == (16, 1500, 2)
    summary = result.summary()
    assert 0.3 < summary["acceptance"] < 0.9  # the stretch move on a Gaussian: ~0.5-0.7
    assert summary["ess_min"] > 400 and summary["emcee_ess_min"] > 400
    draws = result.samples.reshape(-1, 2)
    mcse = torch.sqrt(torch.diagonal(COV_2D) / summary["ess_min"])
    assert ((draws.mean(0) - MEAN_2D).abs() < 4 * mcse).all()
    assert torch.allclose(torch.cov(draws.T), COV_2D, atol=0.1, rtol=0)
    every = independent_every(result)
    assert min(ks_pvalues(result.samples, MEAN_2D, torch.diagonal(COV_2D).sqrt(), every=every)) > 1e-3


def test_emcee_ill_conditioned_gaussian_fast():
    """Affine invariance: the 1e4 condition number costs emcee nothing (10 of the 50 dims here)."""
    sd, log_prob = ill_conditioned(10)
    result = run_emcee(log_prob, ball(40, 10, scale=0.01, seed=2), steps=1500, burn=1000, generator=seeded(3))
    standardized = result.samples.reshape(-1, 10) / sd
    assert standardized.mean(0).abs().max() < 0.35
    assert ((standardized.std(0) - 1).abs() < 0.25).all()


@pytest.mark.slow
def test_emcee_ill_conditioned_50d_ks_slow():
    sd, log_prob = ill_conditioned(50)
    initial = 0.5 * sd * torch.randn(100, 50, dtype=torch.float64, generator=seeded(4))
    result = run_emcee(log_prob, initial, steps=400, burn=1000, thin=10, generator=seeded(5))
    pvalues = ks_pvalues(result.samples, torch.zeros(50), sd, every=independent_every(result))
    assert min(pvalues) > 1e-3 / 50
    standardized = result.samples.reshape(-1, 50) / sd
    assert ((standardized.var(0) - 1).abs() < 0.25).all()


def test_hmc_and_emcee_agree_on_the_same_target_and_the_check_can_fail():
    log_prob = gaussian(MEAN_2D, COV_2D)
    hmc = run_hmc(log_prob, ball(4, 2, MEAN_2D, seed=6), samples=800, warmup=200, generator=seeded(7))
    ens = run_emcee(log_prob, ball(16, 2, MEAN_2D, seed=8), steps=1500, burn=300, generator=seeded(9))
    check = agreement(hmc.samples, ens.samples)
    assert check["z_max"] < 4 and abs(math.log(check["sd_ratio_worst"])) < 0.15
    # a target shifted by half a standard deviation in x0 must be told apart
    shifted = gaussian(MEAN_2D + torch.tensor([0.5, 0.0], dtype=torch.float64), COV_2D)
    other = run_emcee(shifted, ball(16, 2, MEAN_2D, seed=10), steps=1500, burn=300, generator=seeded(11))
    assert agreement(hmc.samples, other.samples)["z_max"] > 6
    wider = gaussian(MEAN_2D, 2.0 * COV_2D)
    other = run_emcee(wider, ball(16, 2, MEAN_2D, seed=12), steps=1500, burn=300, generator=seeded(13))
    assert agreement(hmc.samples, other.samples)["sd_ratio_worst"] < 0.8


def test_resumed_emcee_run_equals_uninterrupted_run(tmp_path):
    log_prob = gaussian(MEAN_2D, COV_2D)
    initial = ball(8, 2, MEAN_2D, seed=14)
    whole = run_emcee(log_prob, initial, steps=60, burn=20, generator=seeded(15))
    first = run_emcee(log_prob, initial, steps=25, burn=20, generator=seeded(15))
    path = tmp_path / "ensemble.pt"
    torch.save(first.state.state_dict(), path)
    state = EnsembleState.from_state_dict(torch.load(path, weights_only=True))
    second = run_emcee(log_prob, state=state, steps=35)
    assert torch.equal(torch.cat([first.samples, second.samples], dim=1), whole.samples)


def test_nan_and_inf_are_rejections_never_errors():
    def half_plane(x):
        value = -0.5 * (x * x).sum(-1)
        value = torch.where(x[:, 0] > 0.5, torch.full_like(value, math.nan), value)
        return torch.where(x[:, 0] > 1.5, torch.full_like(value, math.inf), value)

    result = run_emcee(half_plane, ball(8, 2, -0.5, seed=16), steps=300, burn=50, generator=seeded(17))
    assert (result.samples[..., 0] <= 0.5).all() and torch.isfinite(result.log_prob).all()
    assert result.rejected_nonfinite > 0


def test_bad_input_is_named():
    log_prob = gaussian(MEAN_2D, COV_2D)
    with pytest.raises(ValueError, match="at least 2 d"):
        run_emcee(log_prob, ball(3, 2), steps=1)
    with pytest.raises(ValueError, match="NaN"):
        run_emcee(log_prob, torch.full((4, 2), math.nan, dtype=torch.float64), steps=1)
    with pytest.raises(ValueError, match="not finite at the initial"):
        run_emcee(lambda x: torch.full(x.shape[:1], -math.inf, dtype=x.dtype), ball(4, 2), steps=1)
    with pytest.raises(ValueError, match="\\(W,\\)"):
        run_emcee(lambda x: x.sum(), ball(4, 2), steps=1)
    with pytest.raises(ValueError, match="different dimensions"):
        agreement(torch.zeros(2, 10, 2), torch.zeros(2, 10, 3))
