"""The sparse GPDM (Titsias' collapsed bound) against independent dense numpy formulas and the exact model.

Known values: the bound is computed here from its definition with dense numpy matrices
(``Q = K_NM K_MM^-1 K_MN``, ``slogdet``, ``solve``; Titsias 2009, eq. 9), the predictive from
Titsias' eq. 6 with ``numpy.linalg.inv`` of the small ``(M, M)`` system; the exact model is the
limit that the bound reaches when the inducing inputs are the training inputs.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.errors import JitterWarning
from torch_gpdm.kernels import LinearKernel, LinearRBFKernel, RBFKernel
from torch_gpdm.predict import MotionPrior, ObservationMap, conditioned_gp
from torch_gpdm.sparse import (
    SparseConditionedGP,
    collapsed_data_term,
    column_quadratic_forms,
    initial_inducing,
)
from torch_gpdm.training import fit

KERNELS = {"rbf": (RBFKernel, [2.0, 1.3, 50.0]), "linear+rbf": (LinearRBFKernel, [0.4, 1.5, 0.7, 80.0]),
           "linear": (LinearKernel, [0.8, 40.0])}


def _dense_kernel(name, params, a, b):
    sq = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    if name == "rbf":
        gamma, amp, _ = params
        return amp * np.exp(-0.5 * gamma * sq)
    if name == "linear":
        return params[0] * a @ b.T
    lin, gamma, amp, _ = params
    return lin * a @ b.T + amp * np.exp(-0.5 * gamma * sq)


def _dense_bound_term(name, params, inputs, targets, inducing, jitter):
    """0.5 C logdet(Q + s2 I) + 0.5 tr(B'(Q + s2 I)^-1 B) + C/(2 s2) tr(K - Q), all dense."""
    s2 = 1.0 / params[-1]
    kmm = _dense_kernel(name, params, inducing, inducing)
    kmm = kmm + jitter * np.mean(np.diag(kmm)) * np.eye(len(inducing))
    kmn = _dense_kernel(name, params, inducing, inputs)
    q = kmn.T @ np.linalg.solve(kmm, kmn)
    cov = q + s2 * np.eye(len(inputs))
    c = targets.shape[1]
    logdet = np.linalg.slogdet(cov)[1]
    quad = np.trace(targets.T @ np.linalg.solve(cov, targets))
    trace = np.trace(_dense_kernel(name, params, inputs, inputs) - q)
    return 0.5 * c * logdet + 0.5 * quad + 0.5 * c * trace / s2


def _problem(seed=0, n=40, m=9, d=3, c=4):
    rng = np.random.default_rng(seed)
    inputs = rng.normal(size=(n, d))
    targets = np.sin(inputs @ rng.normal(size=(d, c))) + 0.05 * rng.normal(size=(n, c))
    inducing = inputs[rng.choice(n, m, replace=False)] + 0.1 * rng.normal(size=(m, d))
    return inputs, targets, inducing


@pytest.mark.parametrize("name", sorted(KERNELS))
def test_collapsed_bound_matches_dense_formula(name):
    cls, params = KERNELS[name]
    inputs, targets, inducing = _problem()
    kernel = cls(params)
    value = collapsed_data_term(kernel, torch.tensor(inputs), torch.tensor(targets), torch.tensor(inducing))
    expected = _dense_bound_term(name, params, inputs, targets, inducing, 1e-8)
    assert float(value.detach()) == pytest.approx(expected, rel=1e-9, abs=1e-8)
    quads = column_quadratic_forms(kernel, torch.tensor(inputs), torch.tensor(targets), torch.tensor(inducing))
    s2 = 1.0 / params[-1]
    kmm = _dense_kernel(name, params, inducing, inducing)
    kmm = kmm + 1e-8 * np.mean(np.diag(kmm)) * np.eye(len(inducing))
    kmn = _dense_kernel(name, params, inducing, inputs)
    cov = kmn.T @ np.linalg.solve(kmm, kmn) + s2 * np.eye(len(inputs))
    np.testing.assert_allclose(quads.numpy(), np.einsum("nc,nc->c", targets, np.linalg.solve(cov, targets)),
                               rtol=1e-8)


@pytest.mark.parametrize("name", ["rbf", "linear+rbf"])
def test_bound_is_below_the_exact_likelihood_and_reaches_it_at_the_inputs(name):
    cls, params = KERNELS[name]
    inputs, targets, inducing = (torch.tensor(a) for a in _problem(seed=1))
    kernel = cls(params)
    exact = float(kernel.data_term(inputs, targets))
    assert float(collapsed_data_term(kernel, inputs, targets, inducing)) > exact  # -bound >= -log p
    at_inputs = float(collapsed_data_term(kernel, inputs, targets, inputs))
    # equal but for the inducing jitter (1e-8 of K_MM's mean diagonal), whose trace term is ~C N jitter / (2 s2)
    jitter_effect = targets.shape[1] * len(inputs) * 1e-8 * float(kernel.diag(inputs).mean()) * float(1 / kernel.noise)
    assert abs(at_inputs - exact) < jitter_effect


def test_bound_gradients_match_finite_differences():
    inputs, targets, inducing = _problem(n=12, m=4, d=2, c=2)
    inputs = torch.tensor(inputs, requires_grad=True)
    inducing = torch.tensor(inducing, requires_grad=True)
    log_params = torch.tensor(np.log([0.4, 1.5, 0.7, 80.0]), requires_grad=True)

    outputs = torch.tensor(targets, requires_grad=True)  # the dynamics GP's targets are latents too

    def value(x, z, lp, b):
        kernel = LinearRBFKernel([1.0, 1.0, 1.0, 1.0])
        del kernel.log_params
        kernel.log_params = lp  # a plain tensor: gradcheck differentiates through it
        return collapsed_data_term(kernel, x, b, z)

    assert torch.autograd.gradcheck(value, (inputs, inducing, log_params, outputs), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("name", ["rbf", "linear+rbf"])
def test_sparse_predictive_matches_titsias_eq6(name):
    cls, params = KERNELS[name]
    inputs, targets, inducing = _problem(seed=2)
    query = np.random.default_rng(3).normal(size=(7, 3))
    gp = SparseConditionedGP(cls(params), torch.tensor(inputs), torch.tensor(targets), torch.tensor(inducing), what="K")
    mean, variance = gp(torch.tensor(query))
    s2 = 1.0 / params[-1]
    kmm = _dense_kernel(name, params, inducing, inducing)
    kmm = kmm + 1e-8 * np.mean(np.diag(kmm)) * np.eye(len(inducing))
    kmn = _dense_kernel(name, params, inducing, inputs)
    ksm = _dense_kernel(name, params, query, inducing)
    sigma = np.linalg.inv(kmm + kmn @ kmn.T / s2)
    expected_mean = ksm @ sigma @ kmn @ targets / s2
    kss = np.diag(_dense_kernel(name, params, query, query))
    expected_var = kss - np.einsum("sm,ms->s", ksm, (np.linalg.inv(kmm) - sigma) @ ksm.T) + s2
    np.testing.assert_allclose(mean.numpy(), expected_mean, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(variance.numpy(), expected_var, rtol=1e-7, atol=1e-9)
    # differentiable queries give the same numbers
    again, _ = gp(torch.tensor(query, requires_grad=True), differentiable=True)
    assert again.requires_grad
    np.testing.assert_allclose(again.detach().numpy(), mean.numpy(), rtol=1e-12)


def test_sparse_predictive_reaches_exact_at_the_inputs():
    inputs, targets, _ = (torch.tensor(a) for a in _problem(seed=4))
    kernel = LinearRBFKernel(KERNELS["linear+rbf"][1])
    query = torch.randn(9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    exact = conditioned_gp(kernel, inputs, targets, what="K")(query)
    sparse = conditioned_gp(kernel, inputs, targets, inputs, what="K")(query)
    torch.testing.assert_close(sparse[0], exact[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sparse[1], exact[1], rtol=1e-5, atol=1e-6)


def _flight(n=160, seed=0):
    t = np.arange(n) / 12.0
    rng = np.random.default_rng(seed)
    basis = np.stack([np.sin(t), np.cos(t), np.sin(2 * t + 0.3)], 1)
    return basis @ rng.normal(size=(3, 8)) + 0.02 * rng.normal(size=(n, 8))


def test_model_objective_converges_to_exact_as_inducing_points_grow():
    data = _flight()
    exact = GPDM(data, 2)
    target = float(exact.neg_log_posterior().detach())
    gaps = []
    for count in (4, 16, 64):
        sparse = GPDM(data, 2, inducing=count)
        gaps.append(float(sparse.neg_log_posterior().detach()) - target)
    assert all(g > 0 for g in gaps), gaps  # a bound: never below the exact objective
    assert gaps[0] > gaps[1] > gaps[2], gaps
    full = GPDM(data, 2, inducing=exact.n_frames - 1)
    with torch.no_grad():  # the inducing inputs at every training input: the bound is the exact objective
        full.Z_obs = torch.nn.Parameter(full.X.clone())
        full.Z_dyn = torch.nn.Parameter(full.dynamics_pairs()[0].clone())
    assert float(full.neg_log_posterior().detach()) == pytest.approx(target, rel=1e-7)


def test_closed_form_weights_maximise_the_sparse_objective():
    model = GPDM(_flight(), 2, inducing=20)
    model.update_w()
    model.neg_log_posterior().backward()
    assert float(model.log_w.grad.abs().max()) < 1e-6


def test_sparse_fit_reconstructs_its_data_like_the_exact_fit():
    train = _flight(200, seed=5)
    exact = GPDM(train, 2)
    sparse = GPDM(train, 2, inducing=40)
    history_exact = fit(exact, rounds=15).history
    history_sparse = fit(sparse, rounds=15).history
    assert history_sparse.final_objective < history_sparse.objective[0]
    assert history_exact.final_objective < history_exact.objective[0]
    for model in (exact, sparse):
        mean, variance = model.project(model.X.detach())
        assert torch.isfinite(variance).all()
    rms_exact = float(((exact.project(exact.X.detach())[0] - torch.tensor(train)) ** 2).mean().sqrt())
    rms_sparse = float(((sparse.project(sparse.X.detach())[0] - torch.tensor(train)) ** 2).mean().sqrt())
    assert rms_sparse < 2.0 * rms_exact + 0.02  # both near the noise level 0.02
    # the motion prior, the mean rollout and stochastic simulation all run on the sparse model
    prior = sparse.motion_prior()
    step_mean, step_var = prior.one_step(sparse.X[-1], sparse.X[-2])
    assert step_mean.shape == (2,) and float(step_var) > 0
    assert sparse.mean_trajectory(30).shape == (30, 2)
    assert sparse.simulate(10, samples=3, generator=torch.Generator().manual_seed(0)).shape == (3, 10, 2)


def test_sparse_checkpoint_round_trip(tmp_path):
    model = GPDM(_flight(), 2, inducing=12, inducing_init="subset")
    fit(model, rounds=3)
    path = model.save(tmp_path / "sparse.pt")
    again = GPDM.load(path)
    assert again.inducing == 12 and again.Z_dyn.shape == model.Z_dyn.shape
    for name, value in model.state_dict().items():
        assert torch.equal(value, again.state_dict()[name]), name
    assert float(again.neg_log_posterior().detach()) == float(model.neg_log_posterior().detach())
    query = model.X.detach()[:5] + 0.1
    torch.testing.assert_close(ObservationMap(again)(query)[0], ObservationMap(model)(query)[0], rtol=0, atol=0)
    step = MotionPrior(again).one_step(query, query)
    torch.testing.assert_close(step[0], MotionPrior(model).one_step(query, query)[0], rtol=0, atol=0)
    fixed = GPDM(_flight(), 2, inducing=12, learn_inducing=False)
    assert GPDM.load(fixed.save(tmp_path / "fixed.pt")).Z_obs.requires_grad is False


def test_fixed_inducing_points_stay_put():
    model = GPDM(_flight(), 2, inducing=10, learn_inducing=False)
    before = model.Z_obs.detach().clone()
    fit(model, rounds=2)
    assert torch.equal(model.Z_obs.detach(), before)
    learned = GPDM(_flight(), 2, inducing=10)
    start = learned.Z_obs.detach().clone()
    fit(learned, rounds=2)
    assert not torch.equal(learned.Z_obs.detach(), start)


def test_bad_inducing_counts():
    data = _flight(60)
    with pytest.warns(UserWarning, match="exact GPDM"):
        model = GPDM(data, 2, inducing=60)
    assert model.inducing is None and model.Z_obs is None
    for bad in (0, -3, 2.5, True, math.nan, "8"):
        with pytest.raises(ValueError, match="inducing"):
            GPDM(data, 2, inducing=bad)
    with pytest.raises(ValueError, match="inducing_init"):
        GPDM(data, 2, inducing=8, inducing_init="random")


def test_collapsed_inducing_points_get_jitter_not_nan():
    model = GPDM(_flight(), 2, inducing=8)
    with torch.no_grad():
        model.Z_obs.copy_(model.Z_obs[:1].expand_as(model.Z_obs))  # every inducing input on one point
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = model.neg_log_posterior()
        model.project(model.X.detach()[:3])  # a predictor checks its inducing inputs once
    assert torch.isfinite(value)
    assert any(issubclass(w.category, JitterWarning) and "inducing" in str(w.message) for w in caught)


def test_kmeans_initialisation_finds_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    points = torch.tensor(np.concatenate([c + 0.1 * rng.normal(size=(50, 2)) for c in centres]))
    found = initial_inducing(points, 3).numpy()
    distance = np.abs(found[:, None, :] - centres[None]).sum(-1).min(0)
    assert distance.max() < 0.1
    assert torch.equal(initial_inducing(points, 3), initial_inducing(points, 3))  # deterministic
    subset = initial_inducing(points, 5, method="subset")
    assert all(any(torch.equal(row, p) for p in points) for row in subset)


def _sparse_at_inputs(model: GPDM) -> GPDM:
    """A sparse copy of ``model`` whose inducing inputs are its training inputs (the exact limit)."""
    sparse = GPDM(model.Y.numpy(), model.latent_dim, X=model.X.detach(), center=False, inducing=model.n_frames - 1,
                  theta=model.obs_kernel.params.detach(), thetad=model.dyn_kernel.params.detach(), w=model.w.detach())
    with torch.no_grad():
        sparse.Z_obs = torch.nn.Parameter(sparse.X.clone())
        sparse.Z_dyn = torch.nn.Parameter(sparse.dynamics_pairs()[0].clone())
    return sparse


def test_trajectory_density_of_the_sparse_model_reaches_the_exact_one():
    from torch_gpdm.sampling import TrajectoryTarget

    exact = GPDM(_flight(120), 2)
    fit(exact, rounds=5)
    sparse = _sparse_at_inputs(exact)
    paths = exact.simulate(6, samples=3, generator=torch.Generator().manual_seed(1))
    exact_values = TrajectoryTarget(exact, 6).log_prob(paths)
    sparse_values = TrajectoryTarget(sparse, 6).log_prob(paths)
    # the same density up to its constant (the training pairs' term, exact or bound)
    torch.testing.assert_close(sparse_values - sparse_values[0], exact_values - exact_values[0], rtol=1e-4, atol=1e-4)


def test_innovations_round_trip_and_sampling_on_a_sparse_model():
    from torch_gpdm.sampling import TrajectoryTarget, sample_trajectories
    from torch_gpdm.sampling.reparam import InnovationWhitening

    model = GPDM(_flight(200), 2, inducing=24)
    fit(model, rounds=8)
    target = TrajectoryTarget(model, 8)
    whitening = InnovationWhitening(target)
    eps = torch.randn(4, target.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    flat, log_jacobian = whitening.transform(eps)
    torch.testing.assert_close(whitening.from_target(flat), eps, rtol=1e-6, atol=1e-6)
    # the density in eps is a standard normal's (the transform is the sparse GP's own ancestral sampler)
    standard = -0.5 * (eps * eps).sum(-1)
    value = whitening(eps)
    torch.testing.assert_close(value - value[0], standard - standard[0], rtol=1e-6, atol=1e-6)
    drawn = sample_trajectories(model, 8, samples=4, chains=2, warmup=5, n_steps=4, precondition="innovations",
                                generator=torch.Generator().manual_seed(3))
    assert drawn.latents.shape == (8, 8, 2) and torch.isfinite(drawn.obs_mean).all()
