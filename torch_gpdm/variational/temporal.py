"""The latents' variational posterior under a temporal GP prior (VGPDS; Damianou, Titsias &
Lawrence, NeurIPS 2011, section 3).

Each latent dimension ``q`` of each sequence is a GP over time, ``x_q ~ N(0, K_t)``, with
``K_t = rbf(t; lengthscale) + jitter I`` over the sequence's frame indices (unit variance: the scale
is the observation kernel's). VGPDS's motion-capture kernel also has learned bias and white terms;
on CMU-35 they lowered the trained bound (-81.3k against -77.8k) and raised both errors, so they are
left out. The
posterior ``q(x_q) = N(mu_q, S_q)`` is reparametrised as VGPDS does, ``mu_q = K_t mubar_q`` and
``S_q = (K_t^-1 + diag(lambda_q))^-1``: 2 N q free numbers, and ``S_q`` is a valid covariance for
every ``lambda > 0``. With ``B_q = I + Lam^1/2 K_t Lam^1/2`` (no inverse of ``K_t`` anywhere):

    diag(S_q) = diag(K_t) - colsum((L_B^-1 Lam^1/2 K_t)^2),
    KL(q || p) = 0.5 sum_q [tr(B_q^-1) + mubar_q' K_t mubar_q - n + log det B_q].

Sequences are padded to the longest one and batched: a padded frame has ``lambda = 0`` and
``mubar = 0`` and a unit diagonal, so it adds exactly ``n_pad`` to ``tr(B^-1)``, which is taken off.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["TEMPORAL_JITTER", "SequenceLayout", "mean_field_kl", "temporal_kernel", "temporal_posterior",
           "whitened_mean_field_kl"]


class SequenceLayout:
    """Where each of ``lengths`` sequences' frames sit in the stacked ``(N, ...)`` arrays, padded
    to ``(S, n_max)``: ``index`` the stacked row of each slot, ``mask`` whether the slot is a frame."""

    def __init__(self, lengths: Sequence[int], device=None):
        lengths = [int(n) for n in lengths]
        if not lengths or min(lengths) < 1:
            raise ValueError(f"sequence lengths must be positive, got {lengths}")
        self.lengths = lengths
        self.longest = max(lengths)
        self.index = torch.zeros(len(lengths), self.longest, dtype=torch.long, device=device)
        self.mask = torch.zeros(len(lengths), self.longest, dtype=torch.bool, device=device)
        start = 0
        for row, n in enumerate(lengths):
            self.index[row, :n] = torch.arange(start, start + n, device=device)
            self.mask[row, :n] = True
            start += n
        self.frames = start
        self._slots = self.mask.flatten().nonzero().flatten()  # padded slot of each stacked frame

    def unpad(self, padded: torch.Tensor) -> torch.Tensor:
        """``(S, n_max, ...)`` -> ``(N, ...)`` in the stacked order."""
        return padded.reshape(-1, *padded.shape[2:])[self._slots]


#: the temporal prior's jitter (relative to its unit variance)
TEMPORAL_JITTER = 1e-6


def temporal_kernel(steps: int, lengthscale: torch.Tensor, jitter: float = TEMPORAL_JITTER) -> torch.Tensor:
    """``K_t (steps, steps)`` over frame indices ``0..steps-1`` (module docstring); lengthscale in frames."""
    frames = torch.arange(steps, dtype=lengthscale.dtype, device=lengthscale.device)
    squared = (frames[:, None] - frames[None]) ** 2
    eye = torch.eye(steps, dtype=lengthscale.dtype, device=lengthscale.device)
    return torch.exp(-0.5 * squared / lengthscale ** 2) + jitter * eye


def temporal_posterior(mubar: torch.Tensor, log_lambda: torch.Tensor, layout: SequenceLayout,
                       kernel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Means and variances ``(N, q)`` of ``q(X)`` and ``KL(q(X) || p(X))`` (module docstring).

    Args:
        mubar, log_lambda: ``(N, q)`` the free parameters, stacked over the sequences.
        layout: where the sequences' frames are.
        kernel: ``K_t (n_max, n_max)`` from :func:`temporal_kernel` for ``layout.longest`` steps.
    """
    longest = layout.longest
    real = layout.mask.to(kernel.dtype)  # (S, n)
    # each sequence's prior covariance: K_t on its frames, the identity on its padding
    prior = kernel[None] * real[:, :, None] * real[:, None, :] + torch.diag_embed(1.0 - real)  # (S, n, n)
    centre = mubar[layout.index] * real[..., None]  # (S, n, q)
    means = prior @ centre
    root = (torch.exp(0.5 * log_lambda[layout.index]) * real[..., None]).transpose(1, 2)  # Lam^1/2, (S, q, n)
    scaled = root[..., :, None] * prior[:, None]  # Lam^1/2 K_t, (S, q, n, n)
    inner = torch.eye(longest, dtype=kernel.dtype, device=kernel.device) + scaled * root[..., None, :]
    factor = torch.linalg.cholesky(inner)  # L_B, (S, q, n, n)
    solved = torch.linalg.solve_triangular(factor, scaled, upper=False)
    variances = torch.diagonal(prior, dim1=1, dim2=2)[:, None] - (solved ** 2).sum(-2)  # (S, q, n)
    trace = torch.diagonal(torch.cholesky_inverse(factor), dim1=-2, dim2=-1).sum() - (1.0 - real).sum() * mubar.shape[1]
    log_det = 2.0 * torch.log(torch.diagonal(factor, dim1=-2, dim2=-1)).sum()
    kl = 0.5 * (trace + (centre * means).sum() - layout.frames * mubar.shape[1] + log_det)
    return layout.unpad(means), layout.unpad(variances.transpose(1, 2)), kl


def mean_field_kl(means: torch.Tensor, log_variances: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """``KL(N(means, diag(exp(log_variances))) || N(0, K_t))`` summed over the ``q`` columns of
    ``(T, q)``, with ``factor`` the lower Cholesky factor of ``K_t (T, T)``: the mean-field family, in
    which a new sequence's latents are inferred (:mod:`.missing`)."""
    return _mean_field_kl((means * torch.cholesky_solve(means, factor)).sum(), log_variances, factor)


def whitened_mean_field_kl(whitened: torch.Tensor, log_variances: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """:func:`mean_field_kl` at ``means = factor @ whitened`` (both ``(T, q)``): the same value, with the
    quadratic term ``||whitened||^2`` instead of a solve against the near-singular ``K_t``."""
    return _mean_field_kl((whitened ** 2).sum(), log_variances, factor)


def _mean_field_kl(quadratic: torch.Tensor, log_variances: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """The mean-field KL given its quadratic term ``mu' K_t^-1 mu`` (summed over the columns)."""
    frames, dims = log_variances.shape
    inverse_diagonal = torch.diagonal(torch.cholesky_inverse(factor))  # diag(K_t^-1)
    log_det = 2.0 * torch.log(torch.diagonal(factor)).sum()
    return 0.5 * ((inverse_diagonal[:, None] * torch.exp(log_variances)).sum() + quadratic - frames * dims
                  + dims * log_det - log_variances.sum())
