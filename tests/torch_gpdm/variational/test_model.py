"""VGPDS: its collapsed bound against dense numpy Gaussians, a fit and a reconstruction on a
known curve, and its errors on bad input.

Known values: with zero latent variance the bound is Titsias' (2009) bound on the GP marginal
likelihood, ``log N(Y | 0, Q + I / beta) - beta D / 2 tr(K - Q)`` with ``Q = K_NM K_MM^-1 K_MN``,
computed here with numpy's ``slogdet`` and ``solve``; with the inducing inputs at the latents it is
the exact ``log N(Y | 0, K + I / beta)``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.errors import CheckpointError
from torch_gpdm.variational import VGPDS, reconstruct_missing
from torch_gpdm.variational.missing import VGPDSPredictor, _fit_latents
from torch_gpdm.variational.model import collapsed_bound
from torch_gpdm.variational.psi import InducingPairs, rbf_psi_statistics
from torch_gpdm.variational.temporal import mean_field_kl


def _kernel(a, b, lengthscales, variance):
    return variance * np.exp(-0.5 * (((a[:, None] - b[None]) / lengthscales) ** 2).sum(-1))


def _log_normal(Y, covariance):
    """sum over columns of log N(y_d | 0, covariance)."""
    n, d = Y.shape
    _, logdet = np.linalg.slogdet(covariance)
    return -0.5 * (d * (n * math.log(2 * math.pi) + logdet) + np.trace(Y.T @ np.linalg.solve(covariance, Y)))


@pytest.mark.parametrize("at_the_latents", [False, True])
def test_collapsed_bound_at_zero_variance_is_titsias_bound(at_the_latents):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(12, 2))
    Y = np.sin(X @ rng.normal(size=(2, 3))) + 0.1 * rng.normal(size=(12, 3))
    Z = X.copy() if at_the_latents else rng.normal(size=(5, 2))
    lengthscales, variance, precision = np.array([1.1, 0.7]), 1.4, 30.0
    Kmm = _kernel(Z, Z, lengthscales, variance) + 1e-10 * np.eye(len(Z))
    Knm = _kernel(X, Z, lengthscales, variance)
    Q = Knm @ np.linalg.solve(Kmm, Knm.T)
    expected = _log_normal(Y, Q + np.eye(12) / precision) - 0.5 * precision * 3 * np.trace(
        _kernel(X, X, lengthscales, variance) - Q)
    if at_the_latents:
        exact = _log_normal(Y, _kernel(X, X, lengthscales, variance) + np.eye(12) / precision)
        assert expected == pytest.approx(exact, rel=1e-6)

    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    psi1, psi2 = rbf_psi_statistics(t(X), t(np.zeros_like(X)), t(Z), t(lengthscales), t(variance),
                                    InducingPairs(len(Z)))
    value, _ = collapsed_bound(t(Y), t(12 * variance), psi1, psi2, torch.linalg.cholesky(t(Kmm)),
                               t(math.log(precision)))
    assert float(value) == pytest.approx(expected, rel=1e-7)


def _curve(frames: int, phase: float, rng) -> np.ndarray:
    """(frames, 6): a closed curve in 6-D, phase advancing 0.25 rad per frame, small noise."""
    angle = phase + 0.25 * np.arange(frames)
    columns = [np.sin(angle), np.cos(angle), np.sin(2 * angle), np.cos(2 * angle), np.sin(angle) * np.cos(2 * angle),
               np.cos(angle) + 0.5 * np.sin(2 * angle)]
    return np.stack(columns, 1) + 0.03 * rng.normal(size=(frames, 6))


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(4)
    model = VGPDS([_curve(60, 0.0, rng), _curve(45, 1.0, rng)], latent_dim=2, inducing=15, temporal_lengthscale=4.0)
    history = model.fit(120, fixed_noise_iterations=20)
    return model, history, rng


def test_fit_raises_the_bound_and_reconstructs_hidden_columns(fitted):
    model, history, rng = fitted
    assert history.bound[-1] > history.bound[0] + 100
    assert all(math.isfinite(b) for b in history.bound)
    test = _curve(40, 2.3, rng)
    observed = test.copy()
    hidden = [2, 4]
    observed[20:, hidden] = np.nan
    model.zero_grad(set_to_none=True)
    for temporal in (True, False):
        result = reconstruct_missing(model, observed, temporal=temporal, iterations=200)
        assert all(p.grad is None for p in model.parameters())  # inference leaves the model alone
        error = np.sqrt(np.mean((result.filled.numpy()[20:, hidden] - test[20:, hidden]) ** 2))
        spread = test[20:, hidden].std()
        assert error < 0.2 * spread, (temporal, error, spread)  # predicting the column mean gives ~1.0 spread
        np.testing.assert_array_equal(result.filled.numpy()[:20], test[:20])  # observed entries kept


def test_a_shifted_sequence_gets_its_shift_back(fitted):
    """A new sequence moved off the training curve by a known constant per channel: with the offset,
    its hidden entries come back closer, and the offset goes the shift's way. Only part of the way:
    the fully observed frames' latents take up some of the shift (here about half)."""
    model, _, rng = fitted
    shift = np.array([0.0, 0.0, 0.4, 0.0, -0.3, 0.0])
    moved = _curve(40, 2.3, rng) + shift
    observed = moved.copy()
    hidden = [2, 4]
    observed[20:, hidden] = np.nan
    plain = reconstruct_missing(model, observed, iterations=200)
    shifted = reconstruct_missing(model, observed, iterations=200, offset=True)
    share = shifted.offset.numpy()[hidden] / shift[hidden]
    assert np.all((share > 0.3) & (share < 1.2)), share
    error = np.sqrt(np.mean((shifted.filled.numpy()[20:, hidden] - moved[20:, hidden]) ** 2))
    before = np.sqrt(np.mean((plain.filled.numpy()[20:, hidden] - moved[20:, hidden]) ** 2))
    assert error < 0.7 * before, (error, before)
    np.testing.assert_array_equal(shifted.filled.numpy()[:20], moved[:20])


def test_the_temporal_fit_converges_where_the_plain_means_crawl(fitted):
    """The sequence's fit under the temporal prior, in the means themselves (the objective the dense
    formula of ``test_temporal`` checks), crawls: a solve against the near-singular ``K_t``. Whitened,
    the default fit gets lower than the plain means do with 1.5x its iterations (here 740 against 822, and
    876 with the same 2000 iterations)."""
    model, _, _ = fitted
    test = _curve(120, 2.3, np.random.default_rng(11))
    observed = test.copy()
    observed[60:, [2, 4]] = np.nan
    whitened = reconstruct_missing(model, observed)
    values = torch.as_tensor(observed)
    seen = torch.isfinite(values)
    centred = torch.where(seen, values - model.mean, torch.zeros((), dtype=values.dtype))
    factor = torch.linalg.cholesky(model.temporal_prior(len(test)).detach())
    per_frame = reconstruct_missing(model, observed, temporal=False)
    _, _, plain = _fit_latents(VGPDSPredictor(model), centred, seen, per_frame.means, torch.log(per_frame.variances),
                               lambda means, log_variances: mean_field_kl(means, log_variances, factor), 3000)
    assert whitened.objective < plain, (whitened.objective, plain)


def test_checkpoint_round_trip_is_exact(fitted, tmp_path):
    model, _, rng = fitted
    path = model.save(tmp_path / "vgpds.pt", metadata={"note": "curve"})
    loaded = VGPDS.load(path)
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    with torch.no_grad():
        assert float(loaded.bound()) == float(model.bound())
    assert loaded.metadata == {"note": "curve"}
    observed = _curve(20, 0.5, rng)
    observed[10:, 3] = np.nan
    np.testing.assert_array_equal(reconstruct_missing(loaded, observed, iterations=50).filled.numpy(),
                                  reconstruct_missing(model, observed, iterations=50).filled.numpy())
    gpdm = GPDM(_curve(30, 0.0, rng), latent_dim=2)
    with pytest.raises(CheckpointError, match="torch-gpdm/vgpds.*format tag 'torch-gpdm/gpdm'"):
        VGPDS.load(gpdm.save(tmp_path / "gpdm.pt"))
    with pytest.raises(CheckpointError, match="torch-gpdm/gpdm.*format tag 'torch-gpdm/vgpds'"):
        GPDM.load(path)


def test_bad_input_is_named():
    rng = np.random.default_rng(0)
    data = _curve(30, 0.0, rng)
    with pytest.raises(ValueError, match="NaN"):
        VGPDS(np.where(np.arange(6) == 2, np.nan, data), latent_dim=2, inducing=5)
    with pytest.raises(ValueError, match="latent_dim"):
        VGPDS(data, latent_dim=6, inducing=5)
    with pytest.raises(ValueError, match="inducing"):
        VGPDS(data, latent_dim=2, inducing=0)
    with pytest.warns(UserWarning, match="inducing inputs for 30 frames"):
        model = VGPDS(data, latent_dim=2, inducing=40)
    assert model.inducing_inputs.shape == (30, 2)
    with pytest.raises(ValueError, match=r"\(T, D=6\)"):
        reconstruct_missing(model, data[:, :5])
    with pytest.raises(ValueError, match="inf"):
        reconstruct_missing(model, np.where(np.arange(6) == 1, np.inf, data))
    with pytest.raises(ValueError, match="no entry"):
        reconstruct_missing(model, np.full_like(data, np.nan))
    gap = data.copy()
    gap[3] = np.nan
    with pytest.raises(ValueError, match="nothing places it"):
        reconstruct_missing(model, gap, temporal=False)
    with pytest.raises(ValueError, match="iterations"):
        model.fit(-1)
