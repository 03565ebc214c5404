"""torch_gpdm: Gaussian Process Dynamical Models in PyTorch.

Trains on any ``(T, D)`` sequences; its core knows nothing of cameras or skeletons
(ARCHITECTURE.md). The building blocks (``kernels``, ``gram``, ``dynamics``, ``linalg``,
``constraints``, ``errors``, ``files``), the model (``model``, with ``fit``, ``predict`` and the
``checkpoint`` format), the latent scale the model leaves free (``gauge``), missing entries of new
sequences (``reconstruct``), VGPDS, the variational GP dynamical system (``variational``),
``datasets``, the generic samplers (``mcmc``), the GPDM's sampling (``sampling``), the motion prior
for tracking (``tracking``) and ``plotting``; ``app`` ties the packages together (skeleton and camera
measurement models, pipeline, command line).
"""

from .dynamics import resolve_balance
from .errors import CheckpointError, GPDMNumericalError, JitterWarning, NotPositiveDefiniteError
from .kernels import LinearKernel, LinearRBFKernel, RBFKernel
from .mcmc import HMC, run_hmc
from .model import GPDM
from .predict import MotionPrior, ObservationMap, mean_trajectory, project, simulate
from .reconstruct import Reconstruction, reconstruct_missing
from .sampling import TrajectoryTarget, sample_trajectories
from .training import FitHistory, FitResult, fit
from .validation import EarlyStopping, ReconstructionError, RolloutError
from .variational import VGPDS

__version__ = "0.1.0"

__all__ = [
    "GPDM",
    "HMC",
    "CheckpointError",
    "EarlyStopping",
    "FitHistory",
    "FitResult",
    "GPDMNumericalError",
    "JitterWarning",
    "LinearKernel",
    "LinearRBFKernel",
    "MotionPrior",
    "NotPositiveDefiniteError",
    "ObservationMap",
    "RBFKernel",
    "Reconstruction",
    "ReconstructionError",
    "RolloutError",
    "TrajectoryTarget",
    "VGPDS",
    "__version__",
    "fit",
    "mean_trajectory",
    "project",
    "reconstruct_missing",
    "resolve_balance",
    "run_hmc",
    "sample_trajectories",
    "simulate",
]
