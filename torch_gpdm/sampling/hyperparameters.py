"""Posterior samples of a trained GPDM's hyperparameters (and, optionally, its latents) given the
data, with HMC or emcee: the objective of ``docs/gpdm-objective.md`` as a log-density of the
log-hyperparameters, the weights ``w`` held at their trained values.
"""

from __future__ import annotations

import math

import torch
from torch.func import functional_call

from torch_gpdm.mcmc.hmc import run_hmc

from ..constraints import LOG_LOWER, LOG_UPPER
from .trajectories import require_dynamics


class HyperparameterTarget:
    """Log posterior of a trained GPDM as a function of its log-hyperparameters (and, with
    ``latents=True``, its latent positions), the weights ``w`` fixed at their trained values.

    Coordinates, in order: the dynamics kernel's log parameters, the observation kernel's free
    log parameters (``gamma``, ``beta``; ``amp`` stays fixed at 1), then ``X`` flattened.
    ``names`` labels them. Evaluates ``x (C, k)`` chain by chain (the objective is an
    ``N x N`` factorisation each); log values outside ``[ln 1e-6, ln 1e6]`` get ``-inf``.
    """

    def __init__(self, model, *, balance=1.0, latents: bool = False):
        require_dynamics(model, "hyperparameter sampling")
        self.model, self.balance, self.with_latents = model, balance, bool(latents)
        obs = model.obs_kernel
        self.obs_free = [i for i, n in enumerate(obs.names) if n not in obs.fixed]
        self.names = [f"thetad.{n}" for n in model.dyn_kernel.names]
        self.names += [f"theta.{obs.names[i]}" for i in self.obs_free]
        self.n_hyper = len(self.names)
        if self.with_latents:
            self.names += [f"X[{t},{j}]" for t in range(model.n_frames) for j in range(model.latent_dim)]
        self.obs_log_params = obs.log_params.detach().clone()
        self.fixed = {"log_w": model.log_w.detach().clone(), "X": model.X.detach().clone()}

    @property
    def dim(self) -> int:
        return len(self.names)

    def initial(self) -> torch.Tensor:
        """The trained model's values ``(k,)``."""
        parts = [self.model.dyn_kernel.log_params.detach(), self.obs_log_params[self.obs_free]]
        if self.with_latents:
            parts.append(self.model.X.detach().reshape(-1))
        return torch.cat(parts).clone()

    def _params(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        n_dyn = self.model.dyn_kernel.log_params.numel()
        obs = self.obs_log_params.clone()
        obs[self.obs_free] = z[n_dyn:self.n_hyper]
        params = {"dyn_kernel.log_params": z[:n_dyn], "obs_kernel.log_params": obs, **self.fixed}
        if self.with_latents:
            params["X"] = z[self.n_hyper:].reshape(self.fixed["X"].shape)
        return params

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"hyperparameter target takes (C, k) = (C, {self.dim}), got {tuple(x.shape)}")
        values = []
        for z in x:
            hyper = z[: self.n_hyper]
            if ((hyper < LOG_LOWER) | (hyper > LOG_UPPER)).any():
                values.append(z.sum() * 0.0 - math.inf)
                continue
            objective = functional_call(self.model, self._params(z), args=(self.balance,))
            values.append(-objective)
        return torch.stack(values)

    def constrained(self, draws: torch.Tensor) -> dict[str, torch.Tensor]:
        """Positive hyperparameter values by name from draws ``(..., k)``."""
        return {name: torch.exp(draws[..., i]) for i, name in enumerate(self.names[: self.n_hyper])}


def sample_hyperparameters(
    model,
    samples: int = 200,
    *,
    method: str = "hmc",
    balance=1.0,
    latents: bool = False,
    chains: int | None = None,
    warmup: int = 200,
    generator: torch.Generator | None = None,
    progress: bool = False,
    **options,
):
    """Posterior samples of a trained model's hyperparameters (and latents) given the data.

    ``method="hmc"`` runs :func:`~torch_gpdm.mcmc.hmc.run_hmc` (``chains`` default 4, ``options`` go
    to :class:`~torch_gpdm.mcmc.hmc.HMC`, default ``n_steps=10, adapt_mass=True``); ``"emcee"`` runs
    :func:`~torch_gpdm.mcmc.ensemble.run_emcee` (``chains`` = walkers, default ``2 k + 2``; ``warmup``
    is its burn-in). Chains start near the trained values. Returns ``(target, result)``:
    :class:`HyperparameterTarget` (``names``, ``constrained(draws)``) and the sampler's result,
    whose ``samples`` are ``(C, n, k)`` log values.
    """
    target = HyperparameterTarget(model, balance=balance, latents=latents)
    centre = target.initial()
    # HMC draws its momenta on the chains' device, with this generator: they must agree (a GPU model).
    generator = generator if generator is not None else torch.Generator(device=centre.device).manual_seed(0)

    def near_centre(count: int) -> torch.Tensor:  # (count, k) starts, drawn where the generator lives
        noise = torch.randn(count, target.dim, dtype=centre.dtype, generator=generator, device=generator.device)
        return centre + 1e-3 * noise.to(centre.device)

    if method == "hmc":
        chains = 4 if chains is None else chains
        initial = near_centre(chains)
        options = {"n_steps": 10, "adapt_mass": True, **options}
        return target, run_hmc(target, initial, samples=samples, warmup=warmup, generator=generator,
                               progress=progress, **options)
    if method == "emcee":
        from torch_gpdm.mcmc.ensemble import run_emcee

        walkers = 2 * target.dim + 2 if chains is None else chains
        initial = near_centre(walkers)
        return target, run_emcee(target, initial, steps=samples, burn=warmup, generator=generator,
                                 progress=progress, **options)
    raise ValueError(f"method must be 'hmc' or 'emcee', got {method!r}")
