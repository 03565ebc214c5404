"""The latent scale's equivalence family (torch_gpdm.gauge) against the objective's definition.

Known values: the objective of ``reference_gpdm`` (plain numpy from ``docs/gpdm-objective.md``) at
parameters scaled by hand from the kernel formulas there, and the shift those formulas give in
closed form (``ln|s^2 K_X| = ln|K_X| + 2 Np ln s``, the first frames' Gaussian priors, the
``1/theta`` priors). Equivalence: the observation map's predictions, which no objective enters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.gauge import latent_rms, objective_at_rms, rescale_latents_

import reference_gpdm as ref

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")

# d ln theta / d ln s, from the kernel formulas: the observation kernel's inputs scale by s and its
# targets not; the dynamics kernel's inputs and targets both do, so its matrix must scale by s^2.
OBS_EXPONENTS = np.array([-2.0, 0.0, 0.0])  # [gamma, amp, beta]
DYN_EXPONENTS = {1: np.array([-2.0, 2.0, -2.0]),  # RBF [gamma, amp, beta]
                 2: np.array([0.0, -2.0]),  # linear [lin, beta]
                 5: np.array([0.0, -2.0, 2.0, -2.0])}  # linear + RBF [lin, gamma, amp, beta]
THETAD = {1: [0.85, 0.017, 4.8e3], 2: [0.17, 4.8e3], 5: [0.17, 0.85, 0.017, 4.8e3]}


def _arrays(walk, model_type, kernel):
    segments = np.array([1, 71])  # two sequences, so that every first-frame prior counts twice
    return dict(Y=walk["Y"], X=walk["X"], theta=walk["theta"].ravel(), thetad=np.array(THETAD[kernel]),
                w=walk["w"].ravel(), segments=segments, model_type=(*model_type, kernel))


def _model(a) -> GPDM:
    return GPDM.from_wang(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"], a["model_type"])


def _scaled(a, s, kernel):
    return {**a, "X": s * a["X"], "theta": a["theta"] * s ** OBS_EXPONENTS,
            "thetad": a["thetad"] * s ** DYN_EXPONENTS[kernel]}


def _closed_form_shift(a, s, balance, kernel) -> float:
    """The objective's change under the family, from the objective's terms."""
    X, starts = a["X"], [int(v) - 1 for v in a["segments"]]
    q, order = X.shape[1], 1 if a["model_type"][0] == 2 else 2
    pairs = len(X) - order * len(starts)
    first = sum(float(X[i] @ X[i]) for i in starts)
    if order == 2:
        first += sum(float((X[i + 1] - X[i]) @ (X[i + 1] - X[i])) for i in starts)
    priors = (OBS_EXPONENTS.sum() + DYN_EXPONENTS[kernel].sum()) * math.log(s)
    return balance * (q * pairs * math.log(s) + 0.5 * (s * s - 1.0) * first) + priors


@pytest.mark.parametrize("kernel", [1, 2, 5])
@pytest.mark.parametrize("model_type", [(0, 1), (2, 0), (1, 0)])
@pytest.mark.parametrize("balance", [1.0, 50.0 / 3.0])
def test_the_objective_moves_along_the_family_as_its_terms_say(walk, model_type, kernel, balance):
    a = _arrays(walk, model_type, kernel)
    before = ref.neg_log_posterior(**a, balance=balance)
    for s in (0.5, 1.7):
        model = rescale_latents_(_model(a), s)
        expected = ref.neg_log_posterior(**_scaled(a, s, kernel), balance=balance)
        assert float(model.neg_log_posterior(balance).detach()) == pytest.approx(expected, rel=1e-10, abs=1e-8)
        assert expected - before == pytest.approx(_closed_form_shift(a, s, balance, kernel), rel=1e-8, abs=1e-7)


def test_the_rescaled_model_predicts_the_same_observations(walk):
    a = _arrays(walk, (0, 1), 5)
    model = _model(a)
    latents = model.X.detach()[::7] + 0.05
    mean, variance = model.project(latents)
    rescale_latents_(model, 0.3)
    mean_after, variance_after = model.project(0.3 * latents)
    torch.testing.assert_close(mean_after, mean, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(variance_after, variance, rtol=1e-9, atol=1e-12)
    assert latent_rms(model) == pytest.approx(0.3 * float(np.sqrt((a["X"] ** 2).mean())), rel=1e-12)


def test_the_rescaled_model_has_the_same_dynamics_in_scaled_coordinates(walk):
    model = _model(_arrays(walk, (0, 1), 5))
    path = model.mean_trajectory(20)
    torch.testing.assert_close(rescale_latents_(model, 2.5).mean_trajectory(20), 2.5 * path, rtol=1e-8, atol=1e-10)


def test_a_sparse_bound_shifts_like_the_exact_objective(walk):
    """The collapsed bound's log-determinant scales like the exact one's, its trace term not at all."""
    a = _arrays(walk, (0, 1), 5)
    torch.manual_seed(0)
    sparse = GPDM([a["Y"][:70], a["Y"][70:]], 3, X=a["X"], theta=a["theta"], thetad=a["thetad"], w=a["w"],
                  center=False, inducing=40)
    before = float(sparse.neg_log_posterior().detach())
    after = float(rescale_latents_(sparse, 0.6).neg_log_posterior().detach())
    assert after - before == pytest.approx(_closed_form_shift(a, 0.6, 1.0, 5), rel=1e-8)


def test_objective_at_rms_leaves_the_model_as_it_was(walk):
    a = _arrays(walk, (0, 1), 5)
    model = _model(a)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    value = objective_at_rms(model, 0.5)
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    factor = 0.5 / latent_rms(model)
    assert value == pytest.approx(ref.neg_log_posterior(**_scaled(a, factor, 5)), rel=1e-10)


@pytest.mark.parametrize("factor", [0.0, -1.0, math.nan, math.inf])
def test_a_factor_that_is_not_positive_and_finite_is_refused(walk, factor):
    with pytest.raises(ValueError, match="finite and > 0"):
        rescale_latents_(_model(_arrays(walk, (0, 1), 5)), factor)


def test_a_factor_that_pushes_a_parameter_out_of_its_box_is_refused_and_changes_nothing(walk):
    model = _model(_arrays(walk, (0, 1), 5))  # dynamics beta 4.8e3: s^-2 leaves [1e-6, 1e6] below s = 0.07
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match=r"dynamics kernel's \['beta'\]"):
        rescale_latents_(model, 0.01)
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


def test_a_model_without_the_gpdm_s_kernels_is_refused():
    with pytest.raises(TypeError, match="takes a GPDM"):
        rescale_latents_(torch.nn.Linear(2, 2), 2.0)
