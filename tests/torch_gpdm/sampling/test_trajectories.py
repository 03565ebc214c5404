"""Trajectory sampling (TPAMI section 5.1) on the GPDM of the reference walk.

Known values: the dynamics log-density of ``[X; X*]`` from ``reference_gpdm`` (plain numpy,
written from docs/gpdm-objective.md); for one new step the exact Gaussian conditional of the
reference's one-step prediction (its mean and variance, then a K-S test); the reference data's
own range and the observation GP's predictive band for "near the manifold".
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy import stats

from torch_gpdm import GPDM
from torch_gpdm.mcmc.hmc import HMCState
from torch_gpdm.sampling.trajectories import TrajectoryTarget, require_dynamics, sample_trajectories

import reference_gpdm as ref

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")



def model_of(walk, model_type=None) -> GPDM:
    a = walk
    model_type = a["modelType"] if model_type is None else model_type
    return GPDM.from_wang(a["Y"], a["X"], a["theta"], thetad_for(walk, model_type), a["w"], a["segments"],
                          model_type)


def thetad_for(walk, model_type):
    """The reference's linear+RBF ``[lin, gamma, amp, beta]``, cut down to the model's kernel."""
    lin, gamma, amp, beta = np.asarray(walk["thetad"], dtype=np.float64).ravel()
    kernel = int(np.asarray(model_type).ravel()[2])
    return {1: np.array([gamma, amp, beta]), 2: np.array([lin, beta]), 5: np.array([lin, gamma, amp, beta])}[kernel]


def reference_log_prob(walk, model_type, start, new):
    """L_dyn of the training latents plus a second sequence ``[start; new]``, by the numpy reference."""
    joint = np.concatenate([walk["X"], start, new])
    dummy = np.zeros((len(joint), 2))  # L_dyn does not depend on Y
    terms = ref.log_posterior_terms(dummy, joint, walk["theta"], thetad_for(walk, model_type), np.ones(2),
                                    [1, len(walk["X"]) + 1], model_type)
    return terms["L_dyn"]


@pytest.mark.parametrize("model_type", [(0, 1, 5), (2, 0, 5), (2, 1, 1), (1, 1, 5)])
def test_target_is_the_dynamics_density_of_the_joint_latents(walk, model_type):
    model = model_of(walk, model_type)
    order = 1 if model_type[0] == 2 else 2
    target = TrajectoryTarget(model, 7)
    generator = torch.Generator().manual_seed(0)
    new = target.mean_prediction + 0.05 * torch.randn(3, 7, 3, dtype=torch.float64, generator=generator)
    values = target.log_prob(new)
    start = walk["X"][-order:]
    expected = [reference_log_prob(walk, model_type, start, n.numpy()) for n in new]
    np.testing.assert_allclose(values.numpy(), expected, rtol=1e-10)
    # another start: any (order, q) states
    target = TrajectoryTarget(model, 7, start=walk["X"][10:10 + order])
    expected = reference_log_prob(walk, model_type, walk["X"][10:10 + order], new[0].numpy())
    assert float(target.log_prob(new[0])) == pytest.approx(expected, rel=1e-10)


def test_target_gradient_matches_finite_differences(walk):
    target = TrajectoryTarget(model_of(walk), 4)
    x = target.flatten(target.mean_prediction).unsqueeze(0) + 0.01
    assert torch.autograd.gradcheck(target, (x.requires_grad_(),), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("precondition", ["laplace", None])
def test_one_new_step_has_the_exact_gaussian_conditional(walk, precondition):
    """For T = 1 the new state only enters as a dynamics output: its density is the one-step
    predictive Gaussian N(mean, var I) of the training dynamics, known from the reference."""
    model = model_of(walk)
    X = walk["X"]
    mean, var = ref.one_step(X, walk["segments"], walk["modelType"], walk["thetad"], X[-1], X[-2])
    mean, sd = mean[0], math.sqrt(var[0])
    result = sample_trajectories(model, 1, samples=250, chains=4, warmup=100, n_steps=4,
                                 precondition=precondition, generator=torch.Generator().manual_seed(1))
    draws = result.latents[:, 0].numpy()  # (1000, 3)
    summary = result.summary()
    assert summary["ess_min"] > 300 and summary["rhat_max"] < 1.02
    assert np.abs(draws.mean(0) - mean).max() < 4 * sd / math.sqrt(summary["ess_min"])
    np.testing.assert_allclose(draws.std(0), sd, rtol=0.1)
    for j in range(3):
        assert stats.kstest(draws[::2, j], stats.norm(mean[j], sd).cdf).pvalue > 1e-3


def near_manifold(walk, latents, obs_var):
    """For sampled latents ``(S, T, q)`` and their projections' variance ``(S, T, D)``, the
    fractions of frames (a) whose observation predictive variance stays below three quarters of
    the far-from-data prior variance ``(amp + 1/beta) / w^2`` in every channel (the model's band
    around the data, not its "no idea" limit), and (b) that lie within one length scale
    ``1/sqrt(gamma)`` of the observation kernel from some training latent."""
    theta = np.asarray(walk["theta"]).ravel()
    w = np.asarray(walk["w"]).ravel()
    prior_var = (theta[1] + 1.0 / theta[2]) / w**2
    confident = (obs_var < 0.75 * prior_var).all(-1).mean()
    flat = latents.reshape(-1, latents.shape[-1])
    nearest = np.sqrt(((flat[:, None, :] - walk["X"][None]) ** 2).sum(-1)).min(1)
    close = (nearest < 1.0 / math.sqrt(theta[0])).mean()
    return confident, close


@pytest.mark.parametrize("precondition", ["laplace", None])
def test_trajectory_samples_stay_near_the_manifold(walk, precondition):
    """Over 10 steps (a sixth of a gait cycle) the samples stay where the model is confident.

    Further out they need not: the dynamics density alone lets a trajectory drift, and the
    whitened sampler, which mixes, finds samples 20 steps out with a predictive variance of up
    to 0.8 of the far-from-data prior (the original's sampler barely leaves the mean prediction);
    over these 10 steps it reaches about 0.55."""
    model = model_of(walk)
    result = sample_trajectories(model, 10, samples=20, chains=2, warmup=40, n_steps=15, precondition=precondition,
                                 generator=torch.Generator().manual_seed(2))
    assert result.chains.shape == (2, 20, 10, 3) and result.obs_mean.shape == (40, 10, 50)
    assert torch.isfinite(result.latents).all() and torch.isfinite(result.obs_var).all()
    confident, close = near_manifold(walk, result.latents.numpy(), result.obs_var.numpy())
    assert confident == 1.0 and close > 0.9
    assert result.summary()["latent_spread"] > 0.01  # the samples do move off the mean prediction
    # the check can fail: latents scattered at random over the latent box are off the manifold
    scattered = torch.randn(30, 20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 2.0
    confident, close = near_manifold(walk, scattered.numpy(), model.project(scattered)[1].numpy())
    assert confident < 0.9 and close < 0.5  # far from passing either criterion


@pytest.mark.slow
def test_whitened_and_plain_hmc_agree_with_emcee_on_a_short_trajectory_slow(walk):
    """Three new steps (9 dims): HMC in whitened and in plain coordinates, and emcee, agree."""
    from torch_gpdm.mcmc.ensemble import agreement, run_emcee

    model = model_of(walk)
    runs = [sample_trajectories(model, 3, samples=300, chains=4, warmup=200, n_steps=8, precondition=p,
                                generator=torch.Generator().manual_seed(6)) for p in ("laplace", None)]
    target = TrajectoryTarget(model, 3)
    centre = target.flatten(target.mean_prediction)
    initial = centre + 0.01 * torch.randn(20, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    ens = run_emcee(target, initial, steps=2000, burn=600, generator=torch.Generator().manual_seed(8))
    draws = [r.chains.reshape(4, 300, 9) for r in runs]
    for hmc in draws:
        check = agreement(hmc, ens.samples)
        assert check["z_max"] < 4.5 and abs(math.log(check["sd_ratio_worst"])) < 0.25


def test_resumed_trajectory_sampling_equals_uninterrupted(walk, tmp_path):
    model = model_of(walk)
    options = {"chains": 2, "warmup": 6, "n_steps": 5}
    whole = sample_trajectories(model, 5, samples=8, generator=torch.Generator().manual_seed(5), **options)
    first = sample_trajectories(model, 5, samples=3, generator=torch.Generator().manual_seed(5), **options)
    torch.save(first.result.state.state_dict(), tmp_path / "state.pt")
    state = HMCState.from_state_dict(torch.load(tmp_path / "state.pt", weights_only=True))
    second = sample_trajectories(model, 5, samples=5, state=state, **options)
    # the chains (HMC's coordinates) are bit for bit the same; mapped back to latents by a
    # matrix product of another batch size, equal to round-off
    both = torch.cat([first.result.samples, second.result.samples], dim=1)
    assert torch.equal(both, whole.result.samples)
    assert torch.allclose(torch.cat([first.chains, second.chains], dim=1), whole.chains, atol=1e-12, rtol=0)


def test_a_model_without_dynamics_is_named(walk):
    class GPLVM(torch.nn.Module):
        X = torch.zeros(5, 2)

    with pytest.raises(TypeError, match="needs a GPDM with learned dynamics"):
        sample_trajectories(GPLVM(), 5)
    with pytest.raises(TypeError, match="needs a GPDM"):
        require_dynamics(object())


@pytest.mark.parametrize("options, match", [({"steps": 0}, "steps"), ({"steps": 5, "chains": 0}, "chains"),
                                            ({"steps": 5, "start": np.zeros((2, 4))}, "start"),
                                            ({"steps": 5, "start": np.full((2, 3), np.nan)}, "NaN")])
def test_bad_trajectory_options_are_named(walk, options, match):
    with pytest.raises(ValueError, match=match):
        sample_trajectories(model_of(walk), samples=1, warmup=0, **options)


def test_wrong_state_for_this_target_is_named(walk):
    model = model_of(walk)
    first = sample_trajectories(model, 4, samples=1, chains=2, warmup=0, n_steps=2)
    with pytest.raises(ValueError, match="state holds chains"):
        sample_trajectories(model, 6, samples=1, chains=2, warmup=0, state=first.result.state)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a good resume raises nothing
        sample_trajectories(model, 4, samples=1, chains=2, warmup=0, n_steps=2, state=first.result.state)


# ------------------------------------------------------------ hyperparameters
def test_hyperparameter_target_is_the_reference_log_posterior(walk):
    from torch_gpdm.sampling.hyperparameters import HyperparameterTarget

    model = model_of(walk)
    target = HyperparameterTarget(model)
    assert target.names == ["thetad.lin", "thetad.gamma", "thetad.amp", "thetad.beta", "theta.gamma", "theta.beta"]
    z = target.initial() + torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=torch.float64)
    value = float(target(z.unsqueeze(0))[0])
    thetad = np.exp(z[:4].numpy())
    theta = np.array([math.exp(z[4]), 1.0, math.exp(z[5])])
    expected = -ref.neg_log_posterior(walk["Y"], walk["X"], theta, thetad, walk["w"], walk["segments"],
                                      walk["modelType"])
    assert value == pytest.approx(expected, rel=1e-9)
    outside = target.initial().clone()
    outside[0] = math.log(1e7)  # beyond the original's [1e-6, 1e6] box
    assert float(target(outside.unsqueeze(0))[0]) == -math.inf


def test_hyperparameter_and_latent_target_moves_the_latents_too(walk):
    from torch_gpdm.sampling.hyperparameters import HyperparameterTarget

    target = HyperparameterTarget(model_of(walk), latents=True)
    assert target.dim == 6 + 130 * 3 and target.names[6] == "X[0,0]"
    z = target.initial().clone()
    z[6:] += 0.01
    expected = -ref.neg_log_posterior(walk["Y"], walk["X"] + 0.01, walk["theta"], walk["thetad"], walk["w"],
                                      walk["segments"], walk["modelType"])
    assert float(target(z.unsqueeze(0))[0]) == pytest.approx(expected, rel=1e-9)


def test_hyperparameter_samples_hmc_short_run(walk):
    from torch_gpdm.sampling.hyperparameters import sample_hyperparameters

    target, result = sample_hyperparameters(model_of(walk), samples=10, warmup=20, chains=2,
                                            generator=torch.Generator().manual_seed(9))
    assert result.samples.shape == (2, 10, 6) and torch.isfinite(result.samples).all()
    values = target.constrained(result.samples)
    assert set(values) == set(target.names) and (values["thetad.beta"] > 0).all()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::torch_gpdm.mcmc.hmc.SamplerWarning")  # some runs diverge in the tails: warned
def test_hyperparameter_posterior_hmc_agrees_with_emcee_slow(walk):
    from torch_gpdm.mcmc.ensemble import agreement
    from torch_gpdm.sampling.hyperparameters import sample_hyperparameters

    model = model_of(walk)
    _, hmc = sample_hyperparameters(model, samples=150, warmup=120, chains=2, generator=torch.Generator().manual_seed(10))
    _, ens = sample_hyperparameters(model, samples=700, warmup=300, method="emcee",
                                    generator=torch.Generator().manual_seed(11))
    check = agreement(hmc.samples, ens.samples)
    assert check["z_max"] < 4.5 and abs(math.log(check["sd_ratio_worst"])) < 0.3
