"""Innovations coordinates for trajectory sampling (``torch_gpdm.sampling.reparam``) on the reference walk.

Known values: the Jacobian of ``x(eps)`` by autograd (its log-determinant against the
transform's own), the analytic result that the exact change of variables turns the joint GP
density into a standard normal (the log-density in ``eps`` differs from ``-|eps|^2 / 2`` by a
constant), the one-step predictive of the numpy reference ``reference_gpdm`` for one new step,
and emcee / the Laplace-whitened sampler on the untransformed target for a short trajectory.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.mcmc.ensemble import agreement, run_emcee
from torch_gpdm.sampling.reparam import InnovationWhitening
from torch_gpdm.sampling.trajectories import TrajectoryTarget, sample_trajectories

import reference_gpdm as ref

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")

MODEL_TYPES = [(0, 1, 5), (2, 0, 5), (1, 1, 5)]  # second order velocity, first order position, difference inputs


def model_of(walk, model_type=None) -> GPDM:
    a = walk
    return GPDM.from_wang(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"],
                          a["modelType"] if model_type is None else model_type)


def innovations(walk, steps, model_type=None, chains=3, seed=0):
    target = TrajectoryTarget(model_of(walk, model_type), steps)
    eps = torch.randn(chains, target.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    return target, InnovationWhitening(target), eps


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_innovations_round_trip(walk, model_type):
    target, whitening, eps = innovations(walk, 8, model_type)
    x = whitening.to_target(eps)
    torch.testing.assert_close(whitening.from_target(x), eps, atol=1e-8, rtol=0)
    # and the other way, from trajectories the sampler visits (around the mean prediction)
    x = target.flatten(target.mean_prediction) + 0.05 * eps
    torch.testing.assert_close(whitening.to_target(whitening.from_target(x)), x, atol=1e-8, rtol=0)


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_log_jacobian_is_the_log_determinant_of_the_autograd_jacobian(walk, model_type):
    _, whitening, eps = innovations(walk, 4, model_type, chains=2)
    _, log_jacobian = whitening.transform(eps)
    for c in range(2):
        jacobian = torch.autograd.functional.jacobian(lambda e: whitening.to_target(e.unsqueeze(0))[0], eps[c])
        sign, logabsdet = torch.linalg.slogdet(jacobian)
        assert sign > 0  # triangular with a positive diagonal
        assert abs(float(logabsdet - log_jacobian[c])) < 1e-8


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_target_in_innovations_is_a_standard_normal(walk, model_type):
    """The joint GP density factors in time order into Gaussians, so with the log-Jacobian the
    target in ``eps`` is ``-|eps|^2/2`` up to a constant, far from the mean prediction too; a
    wrong Jacobian or transform would leave an eps-dependent difference."""
    _, whitening, eps = innovations(walk, 30, model_type, chains=6)
    eps = torch.cat([eps, 2.5 * eps[:2]])
    difference = whitening(eps) + 0.5 * (eps * eps).sum(-1)
    assert float(difference.max() - difference.min()) < 1e-7
    gradient, = torch.autograd.grad(whitening(eps.requires_grad_()).sum(), eps)
    torch.testing.assert_close(gradient, -eps.detach(), atol=1e-6, rtol=0)


def test_one_new_step_is_the_reference_one_step_predictive(walk):
    """For T = 1, ``x_1 = mean + sd * eps`` with the reference's one-step predictive mean and sd."""
    X = walk["X"]
    mean, var = ref.one_step(X, walk["segments"], walk["modelType"], walk["thetad"], X[-1], X[-2])
    _, whitening, eps = innovations(walk, 1, chains=4)
    expected = torch.as_tensor(mean[0]) + math.sqrt(var[0]) * eps
    torch.testing.assert_close(whitening.to_target(eps), expected, atol=1e-8, rtol=1e-8)


def test_innovations_sampler_agrees_with_emcee_and_laplace_on_a_short_trajectory(walk):
    """Three new steps (9 dims): HMC in innovations, HMC whitened at the mode and emcee, all on
    the same trajectory density, agree in means and sds."""
    model = model_of(walk)
    runs = {p: sample_trajectories(model, 3, samples=150, chains=4, warmup=60, n_steps=3 if p else 8,
                                   precondition=p, generator=torch.Generator().manual_seed(6))
            for p in ("innovations", "laplace")}
    summary = runs["innovations"].summary()
    assert summary["rhat_max"] < 1.05 and summary["acceptance"] > 0.6
    target = TrajectoryTarget(model, 3)
    centre = target.flatten(target.mean_prediction)
    initial = centre + 0.01 * torch.randn(20, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    ens = run_emcee(target, initial, steps=1500, burn=500, generator=torch.Generator().manual_seed(8))
    innov = runs["innovations"].chains.reshape(4, 150, 9)
    for other in (ens.samples, runs["laplace"].chains.reshape(4, 150, 9)):
        check = agreement(innov, other)
        assert check["z_max"] < 4.5 and abs(math.log(check["sd_ratio_worst"])) < 0.3


def test_failed_factorisation_gives_minus_inf_not_nan(walk):
    _, whitening, eps = innovations(walk, 5, chains=2)
    value = whitening(torch.cat([eps, torch.full_like(eps[:1], 1e200)]))
    assert torch.isfinite(value[:2]).all() and value[2] == -math.inf


def test_guided_and_autograd_samplers_agree_with_exact_draws(walk):
    """15 new steps (45 dims). Exact i.i.d. draws: ``eps ~ N(0, I)`` pushed through the
    transform. HMC whose leapfrog follows ``-eps`` (the Metropolis test on the honest density)
    and HMC differentiating the honest density agree with them in means and sds."""
    model = model_of(walk)
    target = TrajectoryTarget(model, 15)
    whitening = InnovationWhitening(target)
    eps = torch.randn(4 * 200, target.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    exact = whitening.to_target(eps).reshape(4, 200, target.dim)
    for gradient in ("analytic", "autograd"):
        run = sample_trajectories(model, 15, samples=150, chains=4, warmup=40, n_steps=5, precondition="innovations",
                                  leapfrog_gradient=gradient, generator=torch.Generator().manual_seed(10))
        summary = run.summary()
        assert summary["rhat_max"] < 1.05 and summary["acceptance"] > 0.6, gradient
        check = agreement(run.chains.reshape(4, 150, target.dim), exact)
        assert check["z_max"] < 4.5 and abs(math.log(check["sd_ratio_worst"])) < 0.3, (gradient, check)


def test_analytic_leapfrog_gradient_needs_innovations(walk):
    with pytest.raises(ValueError, match="needs precondition='innovations'"):
        sample_trajectories(model_of(walk), 3, samples=1, precondition="laplace", leapfrog_gradient="analytic")
    with pytest.raises(ValueError, match="leapfrog_gradient must be one of"):
        sample_trajectories(model_of(walk), 3, samples=1, leapfrog_gradient="numeric")


def test_exact_draws_have_the_reference_one_step_predictive(walk):
    """For T = 1 the exact draws are N(reference mean, reference variance): K-S on each coordinate."""
    from scipy import stats

    from torch_gpdm.sampling.trajectories import exact_trajectories

    X = walk["X"]
    mean, var = ref.one_step(X, walk["segments"], walk["modelType"], walk["thetad"], X[-1], X[-2])
    draws = exact_trajectories(TrajectoryTarget(model_of(walk), 1), 2000, generator=torch.Generator().manual_seed(11))
    assert draws.shape == (2000, 1, 3)
    for j in range(3):
        assert stats.kstest(draws[:, 0, j].numpy(), stats.norm(mean[0][j], math.sqrt(var[0])).cdf).pvalue > 1e-3
    with pytest.raises(ValueError, match="count"):
        exact_trajectories(TrajectoryTarget(model_of(walk), 1), 0)
