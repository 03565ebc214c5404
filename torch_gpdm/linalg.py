"""Cholesky factorisation that adds jitter with a warning, or fails with advice, never NaN."""

from __future__ import annotations

import warnings

import torch

from .errors import JitterWarning, NotPositiveDefiniteError

_MAX_JITTER_TRIES = 6


def safe_cholesky(matrix: torch.Tensor, *, what: str = "kernel matrix") -> torch.Tensor:
    """Lower Cholesky factor of a symmetric ``(N, N)`` matrix, adding jitter if needed.

    Jitter starts at ``1e-10 * mean(diag)`` and grows a hundredfold per try; each use warns with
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
