"""torch_gpdm: Gaussian Process Dynamical Models in PyTorch.

Trains on any ``(T, D)`` sequences; knows nothing of cameras or skeletons.
"""

from .errors import (
    CheckpointError,
    GPDMNumericalError,
    JitterWarning,
    NotPositiveDefiniteError,
)
from .hmc import HMC, run_hmc  # noqa: F401 - public API
from .kernels import LinearKernel, LinearRBFKernel, RBFKernel
from .model import GPDM, resolve_balance
from .sampling import TrajectoryTarget, sample_trajectories  # noqa: F401 - public API

__all__ = [
    "GPDM",
    "CheckpointError",
    "GPDMNumericalError",
    "JitterWarning",
    "LinearKernel",
    "LinearRBFKernel",
    "NotPositiveDefiniteError",
    "RBFKernel",
    "resolve_balance",
]
__version__ = "0.1.0"
