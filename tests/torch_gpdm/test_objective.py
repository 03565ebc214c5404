"""The GPDM objective against independent values.

Known values: the published reference value of the original MATLAB code (PROVENANCE.md of
wang_gpdm_reference) and ``reference_gpdm``, a plain-numpy implementation written from
``docs/gpdm-objective.md`` (itself checked against the published value first).
Gradients: ``torch.autograd.gradcheck`` and central differences of the numpy reference.
"""

from __future__ import annotations

import math
import warnings
import weakref
from unittest import mock

import numpy as np
import pytest
import torch
from torch.func import functional_call

from torch_gpdm import GPDM, JitterWarning, NotPositiveDefiniteError
from torch_gpdm.objective import EvaluationCache, objective_and_gradients, supports_hand_gradients

import reference_gpdm as ref

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")

PUBLISHED = -3549.9764075214  # PROVENANCE.md, original code run in GNU Octave

# (input code, output code) of the original modelType, and the dynamics kernel codes
DYNAMICS = [(0, 1), (0, 0), (1, 1), (1, 0), (2, 0), (2, 1)]
KERNELS = [1, 2, 5]


def thetad_for(kernel: int, lin_rbf: np.ndarray) -> np.ndarray:
    """Dynamics hyperparameters for ``kernel`` taken from a linear+RBF ``[lin, gamma, amp, beta]``."""
    lin, gamma, amp, beta = np.asarray(lin_rbf, dtype=np.float64).ravel()
    return {1: np.array([gamma, amp, beta]), 2: np.array([lin, beta]), 5: np.array([lin, gamma, amp, beta])}[kernel]


def model_of(arrays: dict, **overrides) -> GPDM:
    a = {**arrays, **overrides}
    return GPDM.from_wang(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"], a["model_type"])


def ref_terms(a: dict, balance=1.0) -> dict:
    return ref.log_posterior_terms(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"], a["model_type"], balance)


# ------------------------------------------------------------------ the published value
def test_reference_implementation_reproduces_published_value(walk):
    value = ref.neg_log_posterior(
        walk["Y"], walk["X"], walk["theta"], walk["thetad"], walk["w"], walk["segments"], walk["modelType"]
    )
    assert value == pytest.approx(PUBLISHED, rel=1e-6)


def test_package_reproduces_published_value(walk):
    d = walk
    m = GPDM.from_wang(d["Y"], d["X"], d["theta"], d["thetad"], d["w"], d["segments"], d["modelType"])
    value = float(m.neg_log_posterior().detach())
    assert value == pytest.approx(PUBLISHED, rel=1e-6)
    assert m.wang_model_type == (0, 1, 5)
    assert m.X.dtype == torch.float64


# ------------------------------------------------------- package == numpy reference
def _perturbed(walk, dynamics, kernel, seed):
    rng = np.random.default_rng(seed)
    jiggle = lambda v: np.asarray(v, dtype=np.float64).ravel() * np.exp(0.3 * rng.standard_normal(np.size(v)))
    theta = jiggle(walk["theta"])
    theta[1] = 1.0  # amplitude fixed as in the original; it is still free to differ in the value test below
    return {
        "Y": walk["Y"],
        "X": walk["X"] + 0.05 * rng.standard_normal(walk["X"].shape),
        "theta": theta,
        "thetad": jiggle(thetad_for(kernel, walk["thetad"])),
        "w": jiggle(walk["w"]),
        "segments": np.array([1.0]),
        "model_type": (dynamics[0], dynamics[1], kernel),
    }


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("dynamics", DYNAMICS, ids=lambda d: f"in{d[0]}out{d[1]}")
def test_objective_matches_numpy_reference(walk, dynamics, kernel):
    seed = 100 * dynamics[0] + 10 * dynamics[1] + kernel
    base = _perturbed(walk, dynamics, kernel, seed)
    D, q = walk["Y"].shape[1], walk["X"].shape[1]
    for segments in ([1], [1, 61], [1, 40, 90]):
        arrays = {**base, "segments": np.array(segments, dtype=np.float64).reshape(1, -1)}
        model = model_of(arrays)
        assert model.segments == [s - 1 for s in segments]
        for balance in (1.0, "auto", 2.5):
            terms = model.log_posterior_terms(balance)
            expected = ref_terms(arrays, balance)
            for key in ("L_Y", "L_dyn", "thetad_prior", "objective"):
                got = float(terms[key].detach())
                assert got == pytest.approx(expected[key], rel=1e-9, abs=1e-9), (segments, balance, key)
        # 'auto' is D/q
        auto = float(model.neg_log_posterior("auto").detach())
        assert auto == pytest.approx(float(model.neg_log_posterior(D / q).detach()), rel=1e-14)


def test_objective_with_free_amplitude_matches_reference(walk):
    """amp != 1 enters both the kernel and the prior."""
    arrays = _perturbed(walk, (0, 1), 5, 7)
    arrays["theta"] = np.array([0.7, 1.9, 900.0])
    got = float(model_of(arrays).neg_log_posterior().detach())
    assert got == pytest.approx(ref.neg_log_posterior(**arrays), rel=1e-9)


@pytest.mark.parametrize(
    "where, index, value",
    [("theta", 2, 1e7), ("theta", 0, 3e-8), ("thetad", 3, 1e7), ("thetad", 0, 1e-7)],
    ids=["obs-beta-1e7", "obs-gamma-3e-8", "dyn-beta-1e7", "dyn-lin-1e-7"],
)
def test_hyperparameter_beyond_clamp(walk, where, index, value):
    arrays = _perturbed(walk, (0, 1), 5, 11)
    arrays[where] = arrays[where].copy()
    arrays[where][index] = value
    model = model_of(arrays)
    got = float(model.neg_log_posterior().detach())
    expected = ref.neg_log_posterior(**arrays)
    assert got == pytest.approx(expected, rel=1e-9)
    # the kernel saw the clamped value; only the 1/theta prior differs from the clamped model
    clamped = {**arrays, where: ref.clamp(arrays[where])}
    shift = math.log(value) - math.log(ref.clamp([value])[0])
    assert ref.neg_log_posterior(**clamped) == pytest.approx(expected - shift, rel=1e-12)
    # boxed priors (used while fitting) are the priors of the clamped values
    boxed = float(model.neg_log_posterior(boxed_priors=True).detach())
    assert boxed == pytest.approx(ref.neg_log_posterior(**clamped), rel=1e-9)


def test_boxed_priors_equal_inside_box(walk):
    arrays = _perturbed(walk, (2, 0), 1, 3)
    model = model_of(arrays)
    assert float(model.neg_log_posterior(boxed_priors=True).detach()) == float(model.neg_log_posterior().detach())


# --------------------------------------------------------------- round trip of arrays
@pytest.mark.parametrize("segments", [[1], [1, 61], [1, 40, 90]])
def test_to_wang_round_trip(walk, segments):
    d = walk
    seg = np.array(segments, dtype=np.float64).reshape(1, -1)
    m = GPDM.from_wang(d["Y"], d["X"], d["theta"], d["thetad"], d["w"], seg, d["modelType"])
    arrays = m.to_wang()
    assert arrays["theta"].shape == (1, 3)
    assert arrays["thetad"].shape == (1, 4)
    assert arrays["w"].shape == (50, 1)
    assert arrays["segments"].shape == (1, len(segments))
    assert arrays["X"].shape == (130, 3) and arrays["Y"].shape == (130, 50)
    assert tuple(arrays["model_type"]) == (0, 1, 5)
    np.testing.assert_array_equal(arrays["Y"], d["Y"])
    np.testing.assert_array_equal(arrays["X"], d["X"])
    np.testing.assert_array_equal(arrays["segments"], seg)
    # stored as logs: exp(log(v)) may differ from v in the last bit
    np.testing.assert_allclose(arrays["theta"], d["theta"], rtol=1e-15, atol=0)
    np.testing.assert_allclose(arrays["thetad"], d["thetad"], rtol=1e-15, atol=0)
    np.testing.assert_allclose(arrays["w"], d["w"], rtol=1e-15, atol=0)
    again = GPDM.from_wang(**arrays)
    assert float(again.neg_log_posterior().detach()) == float(m.neg_log_posterior().detach())
    assert again.segments == m.segments and again.wang_model_type == m.wang_model_type


@pytest.mark.parametrize("code", [(0, 1, 5), (0, 0, 1), (1, 1, 2), (2, 0, 5), (2, 1, 1)])
def test_wang_model_type_round_trip(walk, code):
    arrays = _perturbed(walk, code[:2], code[2], 5)
    m = model_of(arrays)
    assert m.wang_model_type == code
    order = 1 if code[0] == 2 else 2
    assert m.spec.order == order
    assert m.spec.output == ("velocity" if code[1] == 1 else "position")
    assert m.spec.inputs == ("difference" if code[0] == 1 else "stacked")


# -------------------------------------------------------------------------- gradients
def small_problem(dynamics, kernel, seed=0, N=30, D=5, q=2):
    """A small two-sequence model: noisy circle latents, a smooth nonlinear map to D dims."""
    rng = np.random.default_rng(seed)
    t = np.arange(N)
    X = np.stack([np.cos(2 * np.pi * t / 11), np.sin(2 * np.pi * t / 11)], 1)[:, :q]
    X = X + 0.1 * rng.standard_normal((N, q))
    Y = np.tanh(X @ rng.standard_normal((q, D))) + 0.05 * rng.standard_normal((N, D))
    Y = Y - Y.mean(0)
    return {
        "Y": Y,
        "X": X,
        "theta": np.array([0.8, 1.0, 30.0]),
        "thetad": thetad_for(kernel, np.array([0.6, 0.9, 0.4, 20.0])),
        "w": np.exp(0.2 * rng.standard_normal(D)),
        "segments": np.array([1.0, 17.0]),
        "model_type": (dynamics[0], dynamics[1], kernel),
    }


PARAM_NAMES = ("X", "obs_kernel.log_params", "dyn_kernel.log_params", "log_w")
GRAD_CASES = [(d, k) for d in [(0, 1), (0, 0), (1, 1), (2, 0), (2, 1)] for k in KERNELS]


@pytest.mark.parametrize("dynamics, kernel", GRAD_CASES, ids=[f"in{d[0]}out{d[1]}k{k}" for d, k in GRAD_CASES])
def test_gradcheck(dynamics, kernel):
    model = model_of(small_problem(dynamics, kernel))
    params = dict(model.named_parameters())
    inputs = tuple(params[n].detach().clone().requires_grad_(True) for n in PARAM_NAMES)

    def objective(*tensors):
        return functional_call(model, dict(zip(PARAM_NAMES, tensors)), args=(2.5,))

    assert torch.autograd.gradcheck(objective, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("dynamics, kernel", GRAD_CASES, ids=[f"in{d[0]}out{d[1]}k{k}" for d, k in GRAD_CASES])
def test_gradient_matches_finite_differences_of_reference(dynamics, kernel):
    """The model's own .grad (after backward) against central differences of the numpy reference,
    with the observation amplitude's gradient masked to zero."""
    arrays = small_problem(dynamics, kernel, seed=1)
    model = model_of(arrays)
    balance = 2.5
    model.neg_log_posterior(balance).backward()

    def f(X, lt, ltd, lw):
        return ref.neg_log_posterior(arrays["Y"], X, np.exp(lt), np.exp(ltd), np.exp(lw), arrays["segments"], arrays["model_type"], balance)

    point = [arrays["X"].copy(), np.log(arrays["theta"]), np.log(arrays["thetad"]), np.log(arrays["w"])]
    h = 1e-5
    for which, name in enumerate(PARAM_NAMES):
        numeric = np.zeros_like(point[which])
        for idx in np.ndindex(point[which].shape):
            up = [p.copy() for p in point]
            down = [p.copy() for p in point]
            up[which][idx] += h
            down[which][idx] -= h
            numeric[idx] = (f(*up) - f(*down)) / (2 * h)
        grad = dict(model.named_parameters())[name].grad.detach().numpy()
        if name == "obs_kernel.log_params":
            assert grad[1] == 0.0  # amplitude fixed
            assert abs(numeric[1]) > 1e-3  # ... although the objective does depend on it
            numeric[1] = 0.0
        scale = np.abs(numeric).max()
        np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6 * (1 + scale), err_msg=name)


def test_amplitude_gradient_masked_and_stays_fixed_under_optimiser():
    model = model_of(small_problem((0, 1), 5))
    optimiser = torch.optim.SGD(model.parameters(), lr=1e-3)
    for _ in range(3):
        optimiser.zero_grad()
        model.neg_log_posterior().backward()
        g = model.obs_kernel.log_params.grad
        assert g[1] == 0.0 and g[0] != 0.0 and g[2] != 0.0
        optimiser.step()
    assert float(model.obs_kernel.log_params[1].detach()) == 0.0  # ln 1
    assert model.dyn_kernel.log_params.grad.ne(0).all()


# --------------------------------------------------------------------------- weights w
@pytest.mark.parametrize("segments", [[1], [1, 61]])
def test_update_w_is_closed_form_and_maximiser(walk, segments):
    arrays = _perturbed(walk, (0, 1), 5, 21)
    arrays["segments"] = np.array(segments, dtype=np.float64)
    model = model_of(arrays)
    before = float(model.neg_log_posterior().detach())
    w = model.update_w().detach().numpy()
    expected = ref.closed_form_w(arrays["Y"], arrays["X"], arrays["theta"])
    np.testing.assert_allclose(w, expected, rtol=1e-10)
    np.testing.assert_allclose(model.w.detach().numpy(), expected, rtol=1e-10)
    at_optimum = ref.neg_log_posterior(**{**arrays, "w": expected})
    assert float(model.neg_log_posterior().detach()) == pytest.approx(at_optimum, rel=1e-9)
    assert at_optimum < before
    # every single weight moved up or down makes the objective worse
    for d in range(len(expected)):
        for factor in (1.01, 0.99):
            moved = expected.copy()
            moved[d] *= factor
            assert ref.neg_log_posterior(**{**arrays, "w": moved}) > at_optimum
    # stationary in log w
    model.zero_grad()
    model.neg_log_posterior().backward()
    assert model.log_w.grad.abs().max() < 1e-6


# ----------------------------------------------------------------------- dtype, device
def test_float32_tensor_stays_float32(walk):
    Y = torch.tensor(walk["Y"], dtype=torch.float32)
    model = GPDM(Y, 3, center=False)
    for p in model.parameters():
        assert p.dtype == torch.float32
    assert model.Y.dtype == torch.float32 and model.mean.dtype == torch.float32
    value = model.neg_log_posterior()
    assert value.dtype == torch.float32 and torch.isfinite(value)
    double = GPDM(walk["Y"], 3, center=False)
    assert double.X.dtype == torch.float64
    assert float(value.detach()) == pytest.approx(float(double.neg_log_posterior().detach()), rel=1e-4)


def test_numpy_input_is_float64(walk):
    for Y in (walk["Y"], walk["Y"].astype(np.float32), [walk["Y"][:60], walk["Y"][60:]]):
        model = GPDM(Y, 2)
        assert all(p.dtype == torch.float64 for p in model.parameters())
        assert model.neg_log_posterior().dtype == torch.float64
    float_list = [torch.tensor(walk["Y"][:60], dtype=torch.float32), torch.tensor(walk["Y"][60:], dtype=torch.float32)]
    assert GPDM(float_list, 2).X.dtype == torch.float32


# ------------------------------------------------ hand-written gradients (the fit's closure)
@pytest.mark.parametrize("dynamics, kernel", GRAD_CASES, ids=[f"in{d[0]}out{d[1]}k{k}" for d, k in GRAD_CASES])
def test_hand_gradients_match_finite_differences_of_reference(dynamics, kernel):
    """objective_and_gradients (no autograd) against the numpy reference: its value, and central
    differences of it for every parameter, w included; the fixed amplitude gets zero."""
    arrays = small_problem(dynamics, kernel, seed=2)
    model = model_of(arrays)
    balance = 2.5
    value, grads = objective_and_gradients(model, balance, weights_gradient=True)
    expected = ref.neg_log_posterior(arrays["Y"], arrays["X"], arrays["theta"], arrays["thetad"], arrays["w"],
                                     arrays["segments"], arrays["model_type"], balance)
    assert float(value) == pytest.approx(expected, rel=1e-12)

    def f(X, lt, ltd, lw):
        return ref.neg_log_posterior(arrays["Y"], X, np.exp(lt), np.exp(ltd), np.exp(lw), arrays["segments"],
                                     arrays["model_type"], balance)

    point = [arrays["X"].copy(), np.log(arrays["theta"]), np.log(arrays["thetad"]), np.log(arrays["w"])]
    h = 1e-5
    for which, name in enumerate(PARAM_NAMES):
        numeric = np.zeros_like(point[which])
        for idx in np.ndindex(point[which].shape):
            up, down = [p.copy() for p in point], [p.copy() for p in point]
            up[which][idx] += h
            down[which][idx] -= h
            numeric[idx] = (f(*up) - f(*down)) / (2 * h)
        grad = grads[name].numpy()
        if name == "obs_kernel.log_params":
            assert grad[1] == 0.0  # the amplitude is fixed
            numeric[1] = 0.0
        np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6 * (1 + np.abs(numeric).max()), err_msg=name)


@pytest.mark.parametrize("boxed", [False, True])
def test_hand_gradients_match_autograd_beyond_the_clamp(walk, boxed):
    """A hyperparameter beyond [1e-6, 1e6] on each kernel: the clamp passes no gradient, the boxed
    prior is flat there; the hand-written value and gradients equal autograd's to round-off."""
    arrays = _perturbed(walk, (0, 1), 5, seed=7)
    arrays["theta"][0], arrays["thetad"][2] = 3e6, 2e-7  # obs gamma above, dynamics amp below
    arrays["segments"] = np.array([[1.0, 61.0]])
    model = model_of(arrays)
    value = model.neg_log_posterior(1.0, boxed_priors=boxed)
    value.backward()
    hand_value, grads = objective_and_gradients(model, 1.0, boxed_priors=boxed, weights_gradient=True)
    assert float(hand_value) == pytest.approx(float(value.detach()), rel=1e-13)
    for name, param in model.named_parameters():
        torch.testing.assert_close(grads[name], param.grad, rtol=1e-9, atol=1e-9 * float(param.grad.abs().max()))
    assert grads["obs_kernel.log_params"][0] == (0.0 if boxed else 1.0)  # only the prior's slope, if not boxed


def _walk_model(walk) -> GPDM:
    d = walk
    return GPDM.from_wang(d["Y"], d["X"], d["theta"], d["thetad"], d["w"], d["segments"], d["modelType"])


def test_hand_objective_reproduces_published_value(walk):
    model = _walk_model(walk)
    value, _ = objective_and_gradients(model)
    assert float(value) == pytest.approx(PUBLISHED, rel=1e-6)
    assert float(value) == pytest.approx(float(model.neg_log_posterior().detach()), rel=1e-13)


def test_hand_gradients_cover_only_the_plain_exact_model(walk):
    model = _walk_model(walk)
    assert supports_hand_gradients(model)
    model.neg_log_posterior = lambda *args, **kwargs: torch.tensor(0.0)  # a test's or user's replacement
    assert not supports_hand_gradients(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the reference Y has constant columns
        sparse = GPDM(walk["Y"], 3, center=False, inducing=40)
    assert not supports_hand_gradients(sparse)
    with pytest.raises(ValueError, match="exact GPDMs on one process"):
        objective_and_gradients(sparse)


def test_cached_evaluation_is_the_fresh_one(walk):
    """An EvaluationCache reuses the observation kernel's factors and the dynamics term where the
    latents and the kernel parameters are unchanged (a fit's evaluation after setting w): the
    numbers are bit for bit those of a fresh evaluation, the value is the numpy reference's, and
    only the kernels that changed are factored and inverted again."""
    model = _walk_model(walk)
    cache = EvaluationCache()
    inverse = torch.cholesky_inverse

    def check(expected_inversions):
        # Where the observation kernel is built again (its inversion comes first), the cached one is
        # released before: the cache adds nothing to an evaluation's peak memory.
        previous = weakref.ref(cache.obs.inverse) if cache.obs is not None else (lambda: None)
        old_one_held = []

        def invert(factor):
            old_one_held.append(previous() is not None)
            return inverse(factor)

        with mock.patch.object(torch, "cholesky_inverse", side_effect=invert):
            value, grads = objective_and_gradients(model, 1.0, boxed_priors=True, cache=cache)
        assert len(old_one_held) == expected_inversions
        if expected_inversions == 2:
            assert not old_one_held[0]
        fresh_value, fresh_grads = objective_and_gradients(model, 1.0, boxed_priors=True)
        assert float(value) == float(fresh_value)
        for name, grad in fresh_grads.items():
            assert torch.equal(grads[name], grad), name
        arrays = model.to_wang()
        expected = ref.neg_log_posterior(arrays["Y"], arrays["X"], arrays["theta"][0], arrays["thetad"][0],
                                         arrays["w"][:, 0], arrays["segments"], arrays["model_type"])
        # numpy (OpenBLAS) against torch (MKL): another summation order; 1.7e-12 apart on an AVX-512 machine
        assert float(value) == pytest.approx(expected, rel=1e-10)

    check(2)  # nothing cached yet
    with torch.no_grad():
        model.log_w.add_(0.05)
    check(0)  # only w changed: both kernels reused
    with torch.no_grad():
        model.dyn_kernel.log_params[0] += 0.1
    check(1)  # the dynamics kernel again, the observation kernel reused
    with torch.no_grad():
        model.X[5, 1] += 1e-3
    check(2)  # new latents: both again


def test_hand_objective_jitters_a_singular_kernel_and_names_nan():
    """Four copies of each frame and near-zero noise in float32: both kernels need jitter, with a
    JitterWarning naming each, and the value is autograd's; NaN latents raise, naming NaN."""
    rng = np.random.default_rng(0)
    X = np.repeat(rng.standard_normal((10, 2)), 4, axis=0)
    Y = np.tanh(X @ rng.standard_normal((2, 6)))
    model = GPDM(torch.tensor(Y, dtype=torch.float32), 2, X=torch.tensor(X, dtype=torch.float32),
                 theta=[1.0, 30.0, 1e6], thetad=[0.9, 1.0, 30.0, 1e6])
    with pytest.warns(JitterWarning) as caught:
        value, _ = objective_and_gradients(model)
    messages = " ".join(str(w.message) for w in caught)
    assert "observation kernel K_Y" in messages and "dynamics kernel K_X" in messages
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", JitterWarning)
        expected = float(model.neg_log_posterior().detach())
    assert math.isfinite(float(value)) and float(value) == pytest.approx(expected, rel=1e-5)
    with torch.no_grad():
        model.X[3, 0] = float("nan")
    with pytest.raises(NotPositiveDefiniteError, match="NaN"):
        objective_and_gradients(model)
