"""Cholesky factorisation with jitter, and the Gaussian-process data term with a cheap gradient.

Every kernel matrix is factored once per objective evaluation; nothing here forms an
explicit inverse except ``cholesky_inverse`` inside the backward pass, which is the
standard O(N^3) way to get ``d logdet / dK``.
"""

from __future__ import annotations

import warnings

import torch

from .errors import JitterWarning, NotPositiveDefiniteError

_MAX_JITTER_TRIES = 6


def safe_cholesky(matrix: torch.Tensor, *, what: str = "kernel matrix") -> torch.Tensor:
    """Lower Cholesky factor of a symmetric ``(N, N)`` matrix, adding jitter if needed.

    Jitter starts at ``1e-10 * mean(diag)`` and grows tenfold; each use warns with
    :class:`JitterWarning`. If the matrix still cannot be factored (or holds NaN/inf),
    :class:`NotPositiveDefiniteError` is raised with advice rather than returning NaN.
    """
    factor, info = torch.linalg.cholesky_ex(matrix)
    # NaN/inf in the matrix shows up as a failed factorisation or a non-finite diagonal.
    if int(info) == 0 and torch.isfinite(factor.diagonal()).all():
        return factor
    if not torch.isfinite(matrix).all():
        raise NotPositiveDefiniteError(
            f"{what} contains NaN or inf: the latent positions or hyperparameters have diverged. "
            "Try a smaller latent dimension, standardising the data, or the balanced objective "
            "(balance='auto'); check the data for huge or constant columns."
        )
    scale = matrix.diagonal().abs().mean().clamp_min(torch.finfo(matrix.dtype).tiny)
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    jitter = 1e-10 * scale
    for _ in range(_MAX_JITTER_TRIES):
        factor, info = torch.linalg.cholesky_ex(matrix + jitter * eye)
        if int(info) == 0:
            warnings.warn(
                f"{what} was not positive definite; added jitter {float(jitter):.3g} to its diagonal",
                JitterWarning,
                stacklevel=3,
            )
            return factor
        jitter = jitter * 100.0
    raise NotPositiveDefiniteError(
        f"{what} ({matrix.shape[-1]}x{matrix.shape[-1]}) is not positive definite even with "
        f"jitter {float(jitter):.3g}. Duplicate frames or a collapsed latent space usually cause "
        "this: remove repeated frames, use fewer latent dimensions, or raise the noise prior."
    )


class _GaussianDataTerm(torch.autograd.Function):
    """``0.5 * C * logdet(K) + 0.5 * trace(B' K^-1 B)`` for K (N, N), B (N, C).

    The factor ``L`` of ``K`` comes in precomputed (it may carry jitter). The gradient
    ``dK = 0.5 * (C K^-1 - A A')`` with ``A = K^-1 B`` costs one ``cholesky_inverse``,
    about half of what autograd through ``cholesky`` and two triangular solves costs.
    """

    @staticmethod
    def forward(ctx, kernel, targets, factor):  # noqa: D401 - autograd signature
        alpha = torch.cholesky_solve(targets, factor)
        logdet = 2.0 * torch.log(factor.diagonal()).sum()
        value = 0.5 * targets.shape[-1] * logdet + 0.5 * (targets * alpha).sum()
        ctx.save_for_backward(factor, alpha)
        ctx.n_columns = targets.shape[-1]
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        factor, alpha = ctx.saved_tensors
        grad_kernel = grad_targets = None
        if ctx.needs_input_grad[0]:
            inverse = torch.cholesky_inverse(factor)
            grad_kernel = 0.5 * grad_output * (ctx.n_columns * inverse - alpha @ alpha.T)
        if ctx.needs_input_grad[1]:
            grad_targets = grad_output * alpha
        return grad_kernel, grad_targets, None


def gaussian_data_term(kernel: torch.Tensor, targets: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Negative log-density of ``C`` independent columns ``targets (N, C) ~ N(0, kernel)``, less
    the ``(N C / 2) ln 2 pi`` constant. ``factor`` is ``safe_cholesky(kernel.detach())``."""
    return _GaussianDataTerm.apply(kernel, targets, factor)
