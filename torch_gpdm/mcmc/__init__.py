"""Generic MCMC samplers over batched log-densities ``log_prob(x (C, d)) -> (C,)``.

Nothing here knows the GPDM (ARCHITECTURE.md, rule 3); :mod:`torch_gpdm.sampling` builds the GPDM's
targets on top of it.

* :mod:`~torch_gpdm.mcmc.integrator`: the leapfrog integrator and the Hamiltonian;
* :mod:`~torch_gpdm.mcmc.adaptation`: dual averaging, the acceptance band, mass-matrix windows;
* :mod:`~torch_gpdm.mcmc.hmc`: the hybrid Monte Carlo driver (batched chains, resumable);
* :mod:`~torch_gpdm.mcmc.ensemble`: emcee's ensemble sampler on the same interface;
* :mod:`~torch_gpdm.mcmc.diagnostics`: ESS, split R-hat, summaries.
"""

from .diagnostics import autocovariance, effective_sample_size, ess_against_exact, split_rhat, summarize
from .ensemble import EnsembleResult, EnsembleState, agreement, run_emcee
from .hmc import HMC, HMCResult, HMCState, SamplerWarning, Transition, run_hmc, run_transitions
from .integrator import LeapfrogResult, hamiltonian, kinetic_energy, leapfrog

__all__ = [
    "HMC",
    "EnsembleResult",
    "EnsembleState",
    "HMCResult",
    "HMCState",
    "LeapfrogResult",
    "SamplerWarning",
    "Transition",
    "agreement",
    "autocovariance",
    "effective_sample_size",
    "ess_against_exact",
    "hamiltonian",
    "kinetic_energy",
    "leapfrog",
    "run_emcee",
    "run_hmc",
    "run_transitions",
    "split_rhat",
    "summarize",
]
