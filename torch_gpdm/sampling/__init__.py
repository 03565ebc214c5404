"""Sampling a trained GPDM's uncertainty with the generic samplers of :mod:`torch_gpdm.mcmc`.

* :mod:`~torch_gpdm.sampling.trajectories`: new latent trajectories (the paper's Fig. 2), by HMC
  or exactly by ancestral sampling;
* :mod:`~torch_gpdm.sampling.reparam`: innovation whitening, the coordinates HMC mixes in;
* :mod:`~torch_gpdm.sampling.hyperparameters`: the kernel hyperparameters' posterior;
* :mod:`~torch_gpdm.sampling.compare`: latent dimensions compared by held-out one-step error.
"""

from .compare import compare_latent_dims, infer_latents, one_step_error
from .hyperparameters import HyperparameterTarget, sample_hyperparameters
from .reparam import InnovationWhitening
from .trajectories import (
    LaplaceWhitening,
    TrajectorySamples,
    TrajectoryTarget,
    exact_trajectories,
    require_dynamics,
    sample_trajectories,
)

__all__ = [
    "HyperparameterTarget",
    "InnovationWhitening",
    "LaplaceWhitening",
    "TrajectorySamples",
    "TrajectoryTarget",
    "compare_latent_dims",
    "exact_trajectories",
    "infer_latents",
    "one_step_error",
    "require_dynamics",
    "sample_hyperparameters",
    "sample_trajectories",
]
