"""Missing entries of a new sequence under a trained :class:`~.model.VGPDS` (VGPDS's test-time
inference, Damianou et al. 2011, section 3.3).

The new frames' latents get their own mean-field Gaussian ``q(X*) = N(mu, diag(S))``: first each frame
under ``N(0, I)``, then, from there, the whole sequence under the temporal prior ``N(0, K_t)`` (one
new sequence). Each maximises the bound on the observed entries given the trained posterior over
the inducing outputs, ``q(u) = N(m, Sigma)`` (fixed):

    sum_{t, d observed} E_q[log N(y_td | k(x_t)' K_MM^-1 u_d, 1/beta)] - KL(q(X*) || p(X*)),
    E_q[...] = -beta/2 [(y_td - psi1_t . a_d)^2 + psi0_t - tr((K_MM^-1 - (K_MM + beta Psi2)^-1) Psi2_t)
                        + a_d' Psi2_t a_d - (psi1_t . a_d)^2] + const,

``a_d = K_MM^-1 m_d = beta (K_MM + beta Psi2)^-1 Psi1' y_d``. A missing entry is the predictive
mean ``psi1(q(x_t)) . a_d`` (plus the data mean), and with ``offset=True`` the sequence's offset from
it (:func:`torch_gpdm.reconstruct.sequence_offset`).

Why mean-field and why from the per-frame fit (CMU-35, q = 6, M = 100): VGPDS's own family for a new
sequence (``mubar``/``lambda`` of :mod:`.temporal`, started from each frame's nearest training latent)
gave leg 13.9 / body 34.6; started from the per-frame fit, 8.4 / 14.4; the mean-field family from the
per-frame fit 7.2 / 11.2 (per frame alone: 7.9 / 12.8). ``K_t`` is near singular over a long
sequence, and ``mubar = K_t^-1 mu`` makes that family's optimisation ill-conditioned; the mean-field
family keeps ``mu`` itself as the free parameter. Under the temporal prior that fit is still ill-conditioned
in ``mu`` (the KL's ``mu' K_t^-1 mu``), so it runs in whitened coordinates ``mu = L z``, ``K_t = L L'``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from ..lbfgs import LBFGS, GuardedClosure
from ..reconstruct import checked_observations, fill_missing
from .psi import rbf_psi_statistics
from .temporal import whitened_mean_field_kl

__all__ = ["VGPDSPredictor", "VGPDSReconstruction", "reconstruct_missing"]

log = logging.getLogger(__name__)


class VGPDSPredictor:
    """The trained model's fixed ``q(u)``: ``weights a (M, D)`` and ``correction (M, M)`` =
    ``K_MM^-1 - (K_MM + beta Psi2)^-1`` (module docstring), computed once, with the kernel's
    parameters detached (inference never touches the model's gradients)."""

    def __init__(self, model):
        with torch.no_grad():
            _, parts = model.bound_terms()
            factor, inner_factor = parts["factor"], parts["inner_factor"]
            self.precision = parts["precision"]
            self.weights = self.precision * torch.linalg.solve_triangular(
                factor.T, torch.linalg.solve_triangular(inner_factor.T, parts["projected"], upper=True), upper=True)
            # formed once (M x M) for the per-frame traces tr(correction Psi2_t)
            self.correction = torch.cholesky_inverse(factor) - torch.cholesky_inverse(factor @ inner_factor)
            self.inducing = model.inducing_inputs.detach()
            self.lengthscales = torch.exp(model.log_lengthscales.detach())
            self.variance = torch.exp(model.log_variance.detach())
        self.pairs, self.data_mean = model.pairs, model.mean

    def _psi(self, means, variances, per_frame: bool = False):
        return rbf_psi_statistics(means, variances, self.inducing, self.lengthscales, self.variance, self.pairs,
                                  per_frame=per_frame)

    def mean(self, means: torch.Tensor, variances: torch.Tensor) -> torch.Tensor:
        """Predictive mean ``(T, D)`` (data units) at latents ``N(means, variances)`` ``(T, q)``."""
        psi1, _ = self._psi(means, variances)
        return psi1 @ self.weights + self.data_mean

    def expected_misfit(self, means, variances, centred, seen) -> torch.Tensor:
        """``-sum E_q[log N(...)]`` over the ``seen (T, D)`` entries of ``centred (T, D)``, without
        its constant (module docstring), differentiable in ``means``/``variances``."""
        psi1, psi2 = self._psi(means, variances, per_frame=True)
        fitted = psi1 @ self.weights  # (T, D)
        leftover = self.variance - torch.einsum("mk,tmk->t", self.correction, psi2)
        spread = torch.einsum("tmk,md,kd->td", psi2, self.weights, self.weights) - fitted ** 2
        weight = seen.to(centred.dtype)
        return 0.5 * self.precision * (((centred - fitted) ** 2 + leftover[:, None] + spread) * weight).sum()


@dataclass
class VGPDSReconstruction:
    """``means``/``variances (T, q)`` of the new frames' ``q(X*)``; ``mean (T, D)`` the predictive
    mean; ``filled (T, D)`` the input with its missing entries replaced by ``mean + offset``;
    ``objective`` the final negative bound (without constants); ``offset (D,)`` the sequence's
    offset (zeros unless asked for)."""

    means: torch.Tensor
    variances: torch.Tensor
    mean: torch.Tensor
    filled: torch.Tensor
    objective: float
    offset: torch.Tensor


def _fit_latents(predictor, centred, seen, free, log_variances, divergence, iterations, to_means=None):
    """Minimise ``expected_misfit + divergence(free, log_variances)`` over both ``(T, q)``, the latent
    means being ``to_means(free)`` (default ``free`` itself)."""
    free = free.detach().clone().requires_grad_(True)
    log_variances = log_variances.detach().clone().requires_grad_(True)
    to_means = to_means or (lambda values: values)

    def objective():
        return predictor.expected_misfit(to_means(free), torch.exp(log_variances), centred, seen) + divergence(
            free, log_variances)

    optimiser = LBFGS([free, log_variances], max_iter=iterations, history_size=20, tolerance_grad=1e-10,
                      tolerance_change=1e-13)
    optimiser.step(GuardedClosure(objective, [free, log_variances]))
    if optimiser.iterations >= iterations:
        log.warning("the new sequence's latent fit used all its %d iterations and may not have converged; "
                    "pass more iterations", iterations)
    return free.detach(), log_variances.detach(), optimiser.value


def _standard_normal_kl(means, log_variances):
    return 0.5 * (torch.exp(log_variances) + means ** 2 - 1.0 - log_variances).sum()


def reconstruct_missing(model, observed, *, temporal: bool = True, iterations: int = 2000,
                        start=None, offset: bool = False) -> VGPDSReconstruction:
    """Fill the NaN entries of ``observed (T, D)`` (one new sequence) with ``model`` (module docstring).

    Args:
        temporal: after the per-frame fit, fit the sequence under the temporal prior (``False``: stop
            after the per-frame fit, which needs every frame to have an observed entry).
        iterations: the most L-BFGS iterations of each fit (on CMU-35 the temporal fit converges in
            about 1700).
        start: initial latent means ``(T, q)``; default each frame's training frame nearest over
            its observed entries (VGPDS's initialisation).
        offset: add the sequence's offset from the model
            (:func:`torch_gpdm.reconstruct.sequence_offset`) to the filled entries.
    """
    dtype, device = model.Y.dtype, model.Y.device
    observed, seen = checked_observations(observed, model.data_dim, dtype, device,
                                          alone=None if temporal else "temporal=False")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    frames = observed.shape[0]
    predictor = VGPDSPredictor(model)
    centred = torch.where(seen, observed - model.mean, torch.zeros((), dtype=dtype, device=device))
    with torch.no_grad():
        train_means, train_variances, _ = model.latent_posterior()
        if start is None:
            distance = ((centred[:, None] - model.Y[None]) ** 2 * seen[:, None]).sum(-1)  # (T, N)
            nearest = distance.argmin(1)
            start, start_variances = train_means[nearest], train_variances[nearest]
        else:
            start = torch.as_tensor(start, dtype=dtype, device=device)
            if start.shape != (frames, model.latent_dim) or not bool(torch.isfinite(start).all()):
                raise ValueError(f"start must be finite latent means (T, q) = {(frames, model.latent_dim)}, "
                                 f"got shape {tuple(start.shape)}")
            start_variances = train_variances.median(0).values.expand_as(start)
    means, log_variances, value = _fit_latents(predictor, centred, seen, start, torch.log(start_variances),
                                               _standard_normal_kl, iterations)
    if temporal:
        # Whitened, means = L z with K_t = L L': the prior term is ||z||^2, where in the means
        # themselves it solves against the near-singular K_t and L-BFGS crawls (500 iterations left
        # CMU-35's body objective at 9360 against 7314 after 3000).
        factor = torch.linalg.cholesky(model.temporal_prior(frames).detach())
        whitened = torch.linalg.solve_triangular(factor, means, upper=False)
        whitened, log_variances, value = _fit_latents(
            predictor, centred, seen, whitened, log_variances,
            lambda z, v: whitened_mean_field_kl(z, v, factor), iterations, to_means=lambda z: factor @ z)
        means = factor @ whitened
    variances = torch.exp(log_variances)
    with torch.no_grad():
        mean = predictor.mean(means, variances)
    filled, shift = fill_missing(observed, seen, mean, offset)
    return VGPDSReconstruction(means, variances, mean, filled, value, shift)
