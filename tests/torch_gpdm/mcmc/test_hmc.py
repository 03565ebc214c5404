"""The HMC sampler on targets with known answers, its resumability and its bad-input handling.

Known values are analytic: the moments of Gaussians and their marginal CDFs (Kolmogorov-Smirnov
test with scipy.stats). Seeds are fixed; the long runs are marked ``slow``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy import stats

from torch_gpdm.mcmc.hmc import HMC, HMCState, SamplerWarning, run_hmc

MEAN_2D = torch.tensor([1.0, -2.0], dtype=torch.float64)
COV_2D = torch.tensor([[1.0, 0.9 * 0.5], [0.9 * 0.5, 0.25]], dtype=torch.float64)  # correlation 0.9


def gaussian(mean, cov):
    """Batched log-density ``x (C, d) -> (C,)`` of N(mean, cov), up to a constant."""
    factor = torch.linalg.cholesky(cov)

    def log_prob(x):
        white = torch.linalg.solve_triangular(factor, (x - mean).T, upper=False)
        return -0.5 * (white * white).sum(0)

    return log_prob


def seeded(seed=0):
    return torch.Generator().manual_seed(seed)


def ill_conditioned(dim=50):
    """Independent coordinates with standard deviations from 0.01 to 1 (condition number 1e4)."""
    sd = torch.logspace(-2, 0, dim, dtype=torch.float64)
    return sd, gaussian(torch.zeros(dim, dtype=torch.float64), torch.diag(sd * sd))


def ks_pvalues(samples, mean, sd, every=1):
    """K-S p-values of each coordinate's (thinned, pooled) draws against its true normal marginal."""
    flat = samples[:, ::every].reshape(-1, samples.shape[-1]).numpy()
    return [stats.kstest(flat[:, j], stats.norm(float(mean[j]), float(sd[j])).cdf).pvalue for j in range(flat.shape[1])]


# --------------------------------------------------------------- known targets
def test_correlated_2d_gaussian_moments_and_ks():
    initial = torch.randn(4, 2, dtype=torch.float64, generator=seeded(1))
    result = run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=500, warmup=200, n_steps=10,
                     generator=seeded(2))
    draws = result.samples.reshape(-1, 2)
    summary = result.summary()
    assert summary["ess_min"] > 500  # of 2000 draws
    assert summary["rhat_max"] < 1.02
    assert 0.6 < summary["acceptance"] < 0.97
    # mean within 4 Monte Carlo standard errors, covariance within sampling error
    mcse = torch.sqrt(torch.diagonal(COV_2D) / summary["ess_min"])
    assert ((draws.mean(0) - MEAN_2D).abs() < 4 * mcse).all()
    assert torch.allclose(torch.cov(draws.T), COV_2D, atol=0.12, rtol=0)
    assert min(ks_pvalues(result.samples, MEAN_2D, torch.diagonal(COV_2D).sqrt(), every=2)) > 1e-3


def test_ill_conditioned_50d_with_mass_adaptation_fast():
    sd, log_prob = ill_conditioned()
    initial = 0.1 * torch.randn(2, 50, dtype=torch.float64, generator=seeded(3))
    # With the mass matrix adapted every coordinate oscillates with period ~2 pi in units of
    # the step size times steps; ~5 steps of ~0.45 cover a quarter to half a period (no U-turn).
    result = run_hmc(log_prob, initial, samples=150, warmup=300, n_steps=5, adapt_mass=True,
                     generator=seeded(4))
    standardized = result.samples.reshape(-1, 50) / sd
    assert result.summary()["ess_min"] > 100
    assert standardized.mean(0).abs().max() < 0.4
    assert ((standardized.std(0) - 1).abs() < 0.3).all()
    # the adapted inverse mass matrix tracks the variances (within a factor 3 over 4 decades)
    ratio = result.state.inverse_mass / (sd * sd)
    assert (ratio > 1 / 3).all() and (ratio < 3).all()


@pytest.mark.slow
def test_ill_conditioned_50d_ks_slow():
    sd, log_prob = ill_conditioned()
    initial = 0.1 * torch.randn(4, 50, dtype=torch.float64, generator=seeded(5))
    result = run_hmc(log_prob, initial, samples=1000, warmup=600, n_steps=5, adapt_mass=True,
                     generator=seeded(6))
    summary = result.summary()
    assert summary["rhat_max"] < 1.02 and summary["ess_min"] > 1000
    pvalues = ks_pvalues(result.samples, torch.zeros(50), sd, every=2)
    # 50 tests: all above a Bonferroni-corrected level
    assert min(pvalues) > 1e-3 / 50  # 50 tests: Bonferroni-corrected level 1e-3
    standardized = result.samples.reshape(-1, 50) / sd
    assert standardized.mean(0).abs().max() < 0.15
    assert ((standardized.var(0) - 1).abs() < 0.15).all()


@pytest.mark.slow
def test_correlated_2d_gaussian_ks_slow_band_rule():
    """The original GPDM code's acceptance band rule also samples correctly."""
    initial = torch.randn(4, 2, dtype=torch.float64, generator=seeded(7))
    result = run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=4000, warmup=300, n_steps=10,
                     adapt_step_size="band", generator=seeded(8))
    summary = result.summary()
    assert 0.55 < summary["acceptance"] < 0.95
    assert min(ks_pvalues(result.samples, MEAN_2D, torch.diagonal(COV_2D).sqrt(), every=4)) > 1e-3
    assert torch.allclose(torch.cov(result.samples.reshape(-1, 2).T), COV_2D, atol=0.04, rtol=0)


def test_dual_averaging_reaches_its_target_acceptance():
    # In 50 dimensions the acceptance falls smoothly with the step size (in 2 it is a cliff).
    # Dual averaging (Hoffman & Gelman 2014, Alg. 5) drives h_bar, the warm-up's averaged error
    # target - acceptance, to zero. Sampling then uses the averaged log step size, whose acceptance
    # can sit below the target where the acceptance is convex in the log step: at 0.6 here,
    # 0.47-0.57 over seeds 9-14 (0.52 mean, with 300 or 1000 warm-up transitions); at 0.9, 0.90.
    sd, log_prob = ill_conditioned()
    initial = sd * torch.randn(4, 50, dtype=torch.float64, generator=seeded(9))
    acceptances = []
    for target in (0.6, 0.9):
        result = run_hmc(log_prob, initial, samples=200, warmup=300, n_steps=5, target_accept=target,
                         inverse_mass=sd * sd, generator=seeded(10))
        assert result.state.dual.h_bar.abs().max() < 0.02  # every chain's warm-up met the target
        acceptances.append(result.summary()["acceptance"])
    assert acceptances[0] < acceptances[1]
    assert acceptances[0] == pytest.approx(0.6, abs=0.15)
    assert acceptances[1] == pytest.approx(0.9, abs=0.03)


# In 2-D the acceptance stays near 1 up to the leapfrog's stability limit, so the band rule
# (grow above 0.9) hovers at that cliff and some proposals there diverge: expected, and warned.
@pytest.mark.filterwarnings("ignore::torch_gpdm.mcmc.hmc.SamplerWarning")
def test_band_rule_keeps_acceptance_inside_the_band():
    initial = torch.randn(4, 2, dtype=torch.float64, generator=seeded(11))
    result = run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=300, warmup=300, n_steps=10,
                     adapt_step_size="band", accept_band=(0.6, 0.9), generator=seeded(12))
    assert 0.55 < result.summary()["acceptance"] < 0.95


def gaussian_gradient(mean, cov):
    """``x (C, d) -> (C, d)``: the gradient of N(mean, cov)'s log-density."""
    precision = torch.linalg.inv(cov)
    return lambda x: -(x - mean) @ precision


def test_a_guide_gradient_steers_the_leapfrog_but_the_target_decides():
    """The leapfrog follows the gradient of a Gaussian 1.44x wider than the target; the
    Metropolis test evaluates the true density (without autograd), so the draws have the
    target's covariance and marginals. Had the guide entered the test, their covariance would be
    1.44x the target's. (A guide's mismatch caps the trajectory length that keeps acceptance up,
    hence the lower target acceptance here.)"""
    calls = []

    def target(x):
        calls.append(x.requires_grad)
        return gaussian(MEAN_2D, COV_2D)(x)

    guide = gaussian_gradient(MEAN_2D, 1.44 * COV_2D)
    initial = torch.randn(4, 2, dtype=torch.float64, generator=seeded(21))
    result = run_hmc(target, initial, samples=600, warmup=200, n_steps=8, target_accept=0.6, gradient=guide,
                     generator=seeded(22))
    summary = result.summary()
    assert not any(calls)  # the target's gradient was never taken
    assert len(calls) < 1.2 * (800 + 60)  # about one evaluation per transition (plus the step-size search)
    assert summary["rhat_max"] < 1.05 and summary["acceptance"] > 0.2
    draws = result.samples.reshape(-1, 2)
    mcse = torch.sqrt(torch.diagonal(COV_2D) / summary["ess_min"])
    assert ((draws.mean(0) - MEAN_2D).abs() < 4 * mcse).all()
    torch.testing.assert_close(torch.cov(draws.T), COV_2D, rtol=0.1, atol=0.0)
    assert min(ks_pvalues(result.samples, MEAN_2D, torch.diagonal(COV_2D).sqrt(), every=2)) > 1e-3


def test_the_exact_gradient_as_guide_matches_autograd_acceptance():
    """With the target's own gradient as the guide, the guided kernel makes the same moves as the
    autograd one: identical draws for the same seed (up to round-off)."""
    initial = torch.randn(3, 2, dtype=torch.float64, generator=seeded(23))
    plain = run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=30, warmup=20, generator=seeded(24))
    guided = run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=30, warmup=20, generator=seeded(24),
                     gradient=gaussian_gradient(MEAN_2D, COV_2D))
    torch.testing.assert_close(guided.samples, plain.samples, atol=1e-8, rtol=0)


# --------------------------------------------------------------- reproducibility
def test_same_seed_same_draws_and_chains_are_independent():
    log_prob = gaussian(MEAN_2D, COV_2D)
    initial = torch.zeros(3, 2, dtype=torch.float64)
    a = run_hmc(log_prob, initial, samples=20, warmup=20, generator=seeded(13))
    b = run_hmc(log_prob, initial, samples=20, warmup=20, generator=seeded(13))
    assert torch.equal(a.samples, b.samples)
    assert not torch.equal(a.samples[0], a.samples[1])


@pytest.mark.filterwarnings("ignore::torch_gpdm.mcmc.hmc.SamplerWarning")  # warm-up far too short on purpose
@pytest.mark.parametrize("options", [{}, {"adapt_mass": True}, {"adapt_step_size": "band"},
                                     {"gradient": gaussian_gradient(MEAN_2D, COV_2D)}])
def test_resumed_run_equals_uninterrupted_run(tmp_path, options):
    log_prob = gaussian(MEAN_2D, COV_2D)
    initial = torch.randn(2, 2, dtype=torch.float64, generator=seeded(14))
    whole = run_hmc(log_prob, initial, samples=40, warmup=30, generator=seeded(15), **options)
    # interrupted inside warm-up, saved to disk, resumed with a fresh generator
    first = run_hmc(log_prob, initial, samples=0, warmup=30, generator=seeded(15), **options)
    path = tmp_path / "state.pt"
    torch.save(first.state.state_dict(), path)
    state = HMCState.from_state_dict(torch.load(path, weights_only=True))
    second = run_hmc(log_prob, state=state, samples=25, **options)
    third = run_hmc(log_prob, state=second.state, samples=15, **options)
    assert torch.equal(torch.cat([second.samples, third.samples], dim=1), whole.samples)
    assert torch.equal(third.state.step_size, whole.state.step_size)


# --------------------------------------------------------------- bad input
def test_nan_and_inf_log_density_is_rejected_and_counted_never_propagated():
    def half_plane(x):  # N(0, I) on x0 < 0.5, NaN or +inf beyond (both invalid)
        value = -0.5 * (x * x).sum(-1)
        value = torch.where(x[:, 0] > 0.5, torch.full_like(value, math.nan), value)
        return torch.where(x[:, 0] > 1.5, torch.full_like(value, math.inf), value)

    initial = torch.full((4, 2), -0.5, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SamplerWarning)
        result = run_hmc(half_plane, initial, samples=300, warmup=100, n_steps=10, step_size=0.3,
                         adapt_step_size=None, generator=seeded(16))
    assert torch.isfinite(result.samples).all() and torch.isfinite(result.log_prob).all()
    assert (result.samples[..., 0] <= 0.5).all()
    assert int(result.diverged.sum()) > 0
    assert result.summary()["divergences"] == int(result.diverged.sum())
    # the draws follow the truncated normal: P(x0 < -1 | x0 < 0.5)
    expected = stats.norm.cdf(-1) / stats.norm.cdf(0.5)
    assert float((result.samples[..., 0] < -1).double().mean()) == pytest.approx(expected, abs=0.08)


def test_exceptions_from_a_failed_factorisation_become_rejections():
    def fragile(x):
        if (x[:, 0] > 1.0).any():
            raise torch.linalg.LinAlgError("not positive definite")
        return -0.5 * (x * x).sum(-1)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SamplerWarning)
        result = run_hmc(fragile, torch.zeros(2, 2, dtype=torch.float64), samples=100, warmup=50,
                         generator=seeded(17))
    assert (result.samples[..., 0] <= 1.0).all()


def test_collapsing_step_size_warns_with_advice():
    def spike(x):  # a density that is NaN almost everywhere: every move diverges
        value = -0.5 * (x * x).sum(-1)
        return torch.where((x.abs() > 1e-9).any(-1), torch.full_like(value, math.nan), value)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_hmc(spike, torch.zeros(1, 2, dtype=torch.float64), samples=5, warmup=60, step_size=0.1,
                generator=seeded(18))
    messages = [str(w.message) for w in caught if issubclass(w.category, SamplerWarning)]
    assert any("step size collapsed" in m and "standardise" in m for m in messages)
    assert any("diverged after warm-up" in m for m in messages)


@pytest.mark.parametrize(
    "initial, match",
    [
        (torch.zeros(2), "shape \\(C, d\\)"),
        (torch.full((2, 2), math.nan, dtype=torch.float64), "NaN"),
        (torch.zeros(2, 2, dtype=torch.long), "floating-point"),
    ],
)
def test_bad_initial_positions_are_named(initial, match):
    with pytest.raises((ValueError, TypeError), match=match):
        run_hmc(gaussian(MEAN_2D, COV_2D), initial, samples=1, warmup=0)


def test_log_density_of_the_wrong_shape_or_without_gradient_is_named():
    x0 = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="\\(C,\\)"):
        run_hmc(lambda x: (x * x).sum(), x0, samples=1, warmup=0)
    with pytest.raises(ValueError, match="autograd"):
        run_hmc(lambda x: torch.zeros(x.shape[0], dtype=x.dtype), x0, samples=1, warmup=0)
    with pytest.raises(ValueError, match="not finite at the initial"):
        run_hmc(lambda x: -(x * x).sum(-1) / x[:, 0], x0, samples=1, warmup=0)
    with pytest.raises(ValueError, match="gradient must map positions"):
        run_hmc(gaussian(MEAN_2D, COV_2D), x0, samples=1, warmup=0, gradient=lambda x: x.sum(-1))
    with pytest.raises(TypeError, match="gradient must be callable"):
        HMC(gaussian(MEAN_2D, COV_2D), gradient=torch.zeros(2))


def test_bad_options_are_named():
    log_prob = gaussian(MEAN_2D, COV_2D)
    for options, match in [({"n_steps": 0}, "n_steps"), ({"step_size": -1.0}, "step_size"),
                           ({"adapt_step_size": "magic"}, "adapt_step_size"), ({"accept_band": (0.9, 0.6)}, "accept_band"),
                           ({"target_accept": 1.5}, "target_accept")]:
        with pytest.raises(ValueError, match=match):
            HMC(log_prob, **options)
    with pytest.raises(ValueError, match="inverse_mass"):
        run_hmc(log_prob, torch.zeros(2, 2, dtype=torch.float64), samples=1, warmup=0, inverse_mass=[1.0, -1.0])


def test_float32_and_device_follow_the_input():
    initial = torch.zeros(2, 2, dtype=torch.float32)
    result = run_hmc(gaussian(MEAN_2D.float(), COV_2D.float()), initial, samples=5, warmup=5, generator=seeded(19))
    assert result.samples.dtype == torch.float32 and result.samples.device == initial.device
    assert np.isfinite(result.summary()["ess_min"])
