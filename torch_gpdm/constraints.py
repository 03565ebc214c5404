"""Positive hyperparameters stored in log space, clamped where kernels are built.

The original GPDM code optimises ``ln theta`` and clamps every hyperparameter to
``[1e-6, 1e6]`` when it builds a kernel (its ``thetaConstrain``); the ``1/theta``
priors use the unclamped log values.  We do the same so that objective values match.
"""

from __future__ import annotations

import math

import torch

LOWER = 1e-6
UPPER = 1e6
LOG_LOWER = math.log(LOWER)
LOG_UPPER = math.log(UPPER)


def positive(log_value: torch.Tensor) -> torch.Tensor:
    """``exp(log_value)`` clamped to ``[1e-6, 1e6]`` (the kernel-side view of a hyperparameter)."""
    return torch.exp(log_value).clamp(LOWER, UPPER)


def to_log(value, *, name: str, dtype=torch.float64, device=None) -> torch.Tensor:
    """Log of strictly positive, finite hyperparameters; ``ValueError`` naming ``name`` otherwise."""
    tensor = torch.as_tensor(value, dtype=dtype, device=device).reshape(-1)
    if not torch.isfinite(tensor).all() or (tensor <= 0).any():
        raise ValueError(f"{name} must be finite and > 0, got {tensor.tolist()}")
    return torch.log(tensor)
