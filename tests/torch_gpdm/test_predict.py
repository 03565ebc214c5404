"""Prediction (TPAMI section 5.1) against an independent numpy computation.

Known values: ``reference_gpdm`` computes ``mu(u) = V' K_X^-1 k(u)``, ``var = k(u,u) + 1/beta - k' K^-1 k``,
the observation map and Gaussian log-densities with ``numpy.linalg.solve``, from the "Prediction"
section of ``docs/gpdm-objective.md``; the cycle is generated here with a known period.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.predict import MotionPrior
from torch_gpdm.training import fit

import reference_gpdm as ref

# (input code, output code) of the original modelType: second order stacked/difference inputs,
# first order; velocity and position outputs
DYNAMICS = [(0, 1), (0, 0), (1, 1), (2, 0), (2, 1)]
KERNELS = [1, 2, 5]
CASES = [(d, k) for d in DYNAMICS for k in KERNELS]
IDS = [f"in{d[0]}out{d[1]}k{k}" for d, k in CASES]


def problem(dynamics, kernel, seed=0, N=36, D=6):
    """Two sequences of a noisy cycle with hand-set (unfitted) hyperparameters: the predictive
    formulas hold at any parameters."""
    rng = np.random.default_rng(seed)
    t = np.arange(N)
    X = np.stack([np.cos(2 * np.pi * t / 12), np.sin(2 * np.pi * t / 12), 0.3 * np.cos(4 * np.pi * t / 12)], 1)
    X = X + 0.05 * rng.standard_normal(X.shape)
    Y = np.tanh(X @ rng.standard_normal((3, D))) + 0.05 * rng.standard_normal((N, D))
    lin, gamma, amp, beta = 0.5, 0.8, 0.7, 40.0
    thetad = {1: [gamma, amp, beta], 2: [lin, beta], 5: [lin, gamma, amp, beta]}[kernel]
    return {
        "Y": Y - Y.mean(0),
        "X": X,
        "theta": np.array([1.3, 1.0, 200.0]),
        "thetad": np.array(thetad, dtype=np.float64),
        "w": np.exp(0.5 * rng.standard_normal(D)),
        "segments": np.array([1.0, 20.0]),
        "model_type": (dynamics[0], dynamics[1], kernel),
    }


def model_of(a, mean=None) -> GPDM:
    return GPDM.from_wang(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"], a["model_type"], mean=mean)


def order_of(a) -> int:
    return 1 if a["model_type"][0] == 2 else 2


def queries(a, shape, seed=1):
    rng = np.random.default_rng(seed)
    prev = a["X"][rng.integers(0, len(a["X"]), size=shape)] + 0.2 * rng.standard_normal((*shape, 3))
    before = prev - 0.3 * rng.standard_normal((*shape, 3))
    return prev, before


# ---------------------------------------------------------------- one-step prediction
@pytest.mark.parametrize("dynamics, kernel", CASES, ids=IDS)
def test_one_step_matches_numpy(dynamics, kernel):
    a = problem(dynamics, kernel)
    prior = model_of(a).motion_prior()
    assert prior.order == order_of(a)
    prev, before = queries(a, (7,))
    b = before if prior.order == 2 else None
    mean, var = prior.one_step(torch.tensor(prev), None if b is None else torch.tensor(b))
    expected_mean, expected_var = ref.one_step(a["X"], a["segments"], a["model_type"], a["thetad"], prev, b)
    assert mean.shape == (7, 3) and var.shape == (7,)
    np.testing.assert_allclose(mean.numpy(), expected_mean, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(var.numpy(), expected_var, rtol=1e-9, atol=1e-12)
    assert (var.numpy() >= 1.0 / a["thetad"][-1] * (1 - 1e-12)).all()  # never below the noise
    # numpy inputs are accepted too, and without variance the mean is unchanged
    mean_only, none = prior.one_step(prev, b, with_variance=False)
    assert none is None and torch.equal(mean_only, mean)


@pytest.mark.parametrize("dynamics", [(0, 1), (2, 0)], ids=["order2", "order1"])
def test_one_step_batched_equals_per_particle(dynamics):
    a = problem(dynamics, 5)
    prior = model_of(a).motion_prior()
    for shape in [(5,), (3, 4)]:
        prev, before = (torch.tensor(v) for v in queries(a, shape, seed=len(shape)))
        b = before if prior.order == 2 else None
        mean, var = prior.one_step(prev, b)
        assert mean.shape == (*shape, 3) and var.shape == shape
        for idx in np.ndindex(*shape):
            m1, v1 = prior.one_step(prev[idx][None], None if b is None else b[idx][None])
            torch.testing.assert_close(mean[idx], m1[0], rtol=1e-12, atol=1e-13)
            torch.testing.assert_close(var[idx], v1[0], rtol=1e-12, atol=1e-13)


def test_second_order_needs_both_states():
    prior = model_of(problem((0, 1), 5)).motion_prior()
    with pytest.raises(ValueError, match="second-order"):
        prior.one_step(torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="q=3"):
        prior.one_step(torch.zeros(2, 2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        prior.one_step(torch.full((2, 3), float("nan"), dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64))


# ------------------------------------------------------------ trajectories and sampling
@pytest.mark.parametrize("dynamics, kernel", [((0, 1), 5), ((0, 0), 1), ((1, 1), 5), ((2, 0), 5), ((2, 1), 2)])
def test_mean_trajectory_matches_numpy_rollout(dynamics, kernel):
    a = problem(dynamics, kernel)
    model = model_of(a)
    order = order_of(a)
    steps = 15
    got = model.mean_trajectory(steps)
    assert got.shape == (steps, 3)
    expected = ref.mean_trajectory(a["X"], a["segments"], a["model_type"], a["thetad"], steps, a["X"][-order:])
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-8, atol=1e-10)
    start = a["X"][5 : 5 + order] + 0.1
    got = model.mean_trajectory(steps, start=torch.tensor(start))
    expected = ref.mean_trajectory(a["X"], a["segments"], a["model_type"], a["thetad"], steps, start)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-8, atol=1e-10)


def test_simulate_reproducible_and_seeded():
    model = model_of(problem((0, 1), 5))
    draw = lambda seed, n=4: model.simulate(10, samples=n, generator=torch.Generator().manual_seed(seed))
    first, again, other = draw(7), draw(7), draw(8)
    assert first.shape == (4, 10, 3) and first.dtype == torch.float64
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)
    assert not torch.allclose(first[0], first[1])  # samples differ from each other
    assert torch.isfinite(first).all()
    mean = model.simulate(10, samples=None)
    assert torch.equal(mean, model.mean_trajectory(10))
    assert mean.shape == (10, 3)


@pytest.mark.parametrize("dynamics", [(0, 1), (2, 0)], ids=["order2", "order1"])
def test_simulated_first_step_has_predictive_moments(dynamics):
    """First simulated step from a fixed start ~ N(mean, var I) of the numpy predictive."""
    a = problem(dynamics, 5)
    model = model_of(a)
    order = order_of(a)
    start = a["X"][-order:]
    n = 4000
    draws = model.simulate(1, samples=n, generator=torch.Generator().manual_seed(0))[:, 0].numpy()
    before = start[-2] if order == 2 else None
    mean, var = ref.one_step(a["X"], a["segments"], a["model_type"], a["thetad"], start[-1], before)
    z = (draws.mean(0) - mean[0]) / np.sqrt(var[0] / n)
    assert np.abs(z).max() < 4.5, z
    sample_var = ((draws - mean[0]) ** 2).mean()  # 3n squared standard normals times var
    assert abs(sample_var / var[0] - 1) < 5 * np.sqrt(2 / (3 * n))


@pytest.fixture(scope="module")
def cycle_model():
    sequences, latents, _ = ref.circle_cycle(2, period=20, lengths=(80, 60), noise=0.02)
    model = GPDM(sequences, 3)
    fit(model, rounds=20, iterations=10)
    return model


def test_mean_trajectory_continues_the_cycle(cycle_model):
    X = cycle_model.X.detach().numpy()
    low, high = X.min(0), X.max(0)
    margin = 0.25 * (high - low)
    future = cycle_model.mean_trajectory(60).numpy()  # three periods
    assert ((future >= low - margin) & (future <= high + margin)).all()
    # it keeps moving around the cycle rather than collapsing to a fixed point
    last_period = future[-20:]
    assert (last_period.std(0) > 0.5 * X.std(0)).all()
    # a periodic continuation: each predicted state is close to the training state one period
    # (20 frames) earlier in the same sequence, and the step sizes repeat
    scale = X.std(0).mean()
    distance = np.linalg.norm(future[:20] - X[-20:], axis=1)
    assert distance.max() < 0.2 * scale, distance
    np.testing.assert_allclose(future[20:40], future[:20], atol=0.2 * scale)


# ---------------------------------------------------------------- observation space
@pytest.mark.parametrize("dynamics", [(0, 1), (2, 0)], ids=["order2", "order1"])
def test_project_matches_numpy(dynamics):
    a = problem(dynamics, 5)
    column_mean = np.linspace(-3.0, 5.0, a["Y"].shape[1])
    model = model_of(a, mean=column_mean)
    latents = queries(a, (4,))[0]
    mean, var = model.project(torch.tensor(latents))
    expected_mean, expected_var = ref.obs_predict(a["Y"], a["X"], a["theta"], a["w"], column_mean, latents)
    assert mean.shape == (4, 6) and var.shape == (4, 6)
    np.testing.assert_allclose(mean.numpy(), expected_mean, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(var.numpy(), expected_var, rtol=1e-9, atol=1e-14)
    # per dimension the variance scales as 1/w_d^2
    scaled = var.numpy() * a["w"] ** 2
    np.testing.assert_allclose(scaled, np.repeat(scaled[:, :1], 6, axis=1), rtol=1e-12)
    # batched shapes
    batched, bvar = model.project(torch.tensor(latents).reshape(2, 2, 3))
    torch.testing.assert_close(batched.reshape(4, 6), mean)
    assert bvar.shape == (2, 2, 6)
    only_mean, none = model.project(torch.tensor(latents), with_variance=False)
    assert none is None and torch.allclose(only_mean, mean)


def test_project_returns_data_units():
    """A centred model with small noise reproduces the raw (un-centred) Y on its training frames."""
    _, latents, clean = ref.circle_cycle(6, lengths=(40, 30), D=8, offset=50.0)
    raw = np.concatenate(clean)
    X = np.concatenate(latents)
    model = GPDM(clean, 2, X=X, theta=[2.0, 1.0, 1e5])
    np.testing.assert_allclose(model.mean.numpy(), raw.mean(0), rtol=1e-12)
    mean, var = model.project(model.X)
    np.testing.assert_allclose(mean.numpy(), raw, atol=2e-3 * raw.std(0).min())  # raw ~ 50 +- 0.5
    assert (var.numpy() > 0).all() and (var.numpy() < 1e-4).all()
    # the mean is not zero-centred: the offset came back
    assert abs(mean.numpy().mean() - raw.mean()) < 1e-3 * abs(raw.mean())


# ----------------------------------------------------------------------- log-density
@pytest.mark.parametrize("dynamics, kernel", [((0, 1), 5), ((1, 0), 1), ((2, 1), 5), ((2, 0), 2)])
def test_log_prob_matches_numpy(dynamics, kernel):
    a = problem(dynamics, kernel)
    prior = model_of(a).motion_prior()
    rng = np.random.default_rng(3)
    trajectories = a["X"][None, 10:22] + 0.05 * rng.standard_normal((3, 12, 3))
    got = prior.log_prob(torch.tensor(trajectories))
    assert got.shape == (3,)
    for i in range(3):
        expected = ref.trajectory_log_prob(a["X"], a["segments"], a["model_type"], a["thetad"], trajectories[i])
        assert float(got[i]) == pytest.approx(expected, rel=1e-9)
    single = prior.log_prob(torch.tensor(trajectories[0]))
    assert single.shape == () and float(single) == pytest.approx(float(got[0]), rel=1e-12)
    with pytest.raises(ValueError, match="more than"):
        prior.log_prob(torch.tensor(trajectories[0, : prior.order]))


def test_motion_prior_is_a_snapshot():
    """The predictor factors the training kernel once; later changes to the model do not leak in."""
    a = problem((0, 1), 5)
    model = model_of(a)
    prior = MotionPrior(model)
    prev, before = (torch.tensor(v) for v in queries(a, (3,)))
    m0, _ = prior.one_step(prev, before)
    with torch.no_grad():
        model.X.add_(0.5)
    m1, _ = prior.one_step(prev, before)
    assert torch.equal(m0, m1)
