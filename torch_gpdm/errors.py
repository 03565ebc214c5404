"""Typed errors and warnings of torch_gpdm, each carrying advice for the user."""

from __future__ import annotations


class GPDMNumericalError(ArithmeticError):
    """A numerical failure (non-finite objective, diverged fit) that the user can act on."""


class NotPositiveDefiniteError(GPDMNumericalError):
    """A kernel matrix could not be factored even after adding jitter."""


class CheckpointError(ValueError):
    """A checkpoint file is missing fields, corrupt, or from an unknown format version."""


class JitterWarning(RuntimeWarning):
    """Jitter had to be added to a kernel diagonal before it could be factored."""
