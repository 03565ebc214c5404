"""torch_gpdm: Gaussian Process Dynamical Models in PyTorch.

Trains on any ``(T, D)`` sequences; knows nothing of cameras or skeletons.
"""

from .errors import CheckpointError, GPDMNumericalError, JitterWarning, NotPositiveDefiniteError
from .kernels import LinearKernel, LinearRBFKernel, RBFKernel
from .model import GPDM, resolve_balance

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
