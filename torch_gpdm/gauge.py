"""The latent scale a GPDM leaves free, and objectives compared at one scale.

Scaling the latents ``X -> s X`` (and a sparse model's inducing inputs with them) while each kernel's
parameters follow (:func:`scale_exponents`: ``gamma / s^2`` in both kernels; in the dynamics kernel,
whose outputs are latents too, also ``amp s^2`` and ``beta / s^2``) gives the same model: the same
observation predictions, and the same dynamics in coordinates scaled by ``s``. The objective is not
invariant. ``ln|K_X|`` gains ``2 Np ln s``, so the objective changes by

    lambda * (q Np ln s + (s^2 - 1) / 2 * sum_sequences (|x_s|^2 [+ |x_{s+1} - x_s|^2])) + e ln s

(``e``: the sum of the exponents, from the ``1/theta`` priors; ``docs/gpdm-objective.md``) and falls
by about ``q Np`` per e-fold of shrinking, without a change in the model, until a kernel parameter
reaches its box. Two fits' objective values therefore compare their models only at a common latent
scale: :func:`objective_at_rms`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from .constraints import LOG_LOWER, LOG_UPPER

if TYPE_CHECKING:  # annotations only
    from .kernels import Kernel
    from .model import GPDM

__all__ = ["latent_rms", "objective_at_rms", "rescale_latents_", "scale_exponents"]


def scale_exponents(kernel: Kernel, output_power: int) -> torch.Tensor:
    """``e (P,)`` in ``kernel.log_params``' order: under inputs scaled by ``s`` and targets by
    ``s**output_power``, the kernel matrix scales by ``s**(2 output_power)`` when each parameter
    ``theta_k`` becomes ``theta_k s**e_k`` (``output_power`` 0: the observation map, 1: the dynamics)."""
    by_name = {"lin": 2.0 * output_power - 2.0, "gamma": -2.0, "amp": 2.0 * output_power,
               "beta": -2.0 * output_power}
    unknown = [name for name in kernel.names if name not in by_name]
    if unknown:
        raise ValueError(f"no scaling rule for the kernel parameters {unknown} of {type(kernel).__name__}")
    return torch.tensor([by_name[name] for name in kernel.names], dtype=kernel.log_params.dtype,
                        device=kernel.log_params.device)


def latent_rms(model: GPDM) -> float:
    """Root mean square of the latent coordinates ``X (N, q)``, the scale :func:`rescale_latents_` moves."""
    return float(torch.sqrt((model.X.detach() ** 2).mean()))


def _scaled_tensors(model: GPDM):
    """The latent-space parameters that scale with ``X``: ``X`` and a sparse model's inducing inputs."""
    return [z for z in (model.X, model.Z_obs, model.Z_dyn) if z is not None]


@torch.no_grad()
def rescale_latents_(model: GPDM, factor: float) -> GPDM:
    """Make ``model`` the equivalent GPDM with latents ``factor * X``, in place; returns it.

    Raises:
        ValueError: ``factor`` is not a positive finite number, or a kernel parameter would leave
            the ``[1e-6, 1e6]`` box (where the clamp would change the model); the message names it.
    """
    if not hasattr(model, "dyn_kernel") or not isinstance(getattr(model, "X", None), torch.Tensor):
        raise TypeError(f"rescale_latents_ takes a GPDM, got {type(model).__name__}")
    factor = float(factor)
    if not (math.isfinite(factor) and factor > 0.0):
        raise ValueError(f"the scale factor must be finite and > 0, got {factor}")
    shift = math.log(factor)
    moved = []
    for kernel, power, what in ((model.obs_kernel, 0, "observation"), (model.dyn_kernel, 1, "dynamics")):
        log_params = kernel.log_params + shift * scale_exponents(kernel, power)
        outside = [name for name, value, old in zip(kernel.names, log_params.tolist(), kernel.log_params.tolist())
                   if value != old and not LOG_LOWER <= value <= LOG_UPPER]
        if outside:
            raise ValueError(f"scaling the latents by {factor:g} takes the {what} kernel's {outside} out of "
                             "[1e-6, 1e6], where the clamp changes the model; choose a factor nearer 1")
        moved.append((kernel, log_params))
    for kernel, log_params in moved:
        kernel.log_params.copy_(log_params)
    for tensor in _scaled_tensors(model):
        tensor.mul_(factor)
    return model


@torch.no_grad()
def objective_at_rms(model: GPDM, rms: float, balance=1.0) -> float:
    """The objective of the model equivalent to ``model`` whose latents have root mean square ``rms``
    (:func:`rescale_latents_`); ``model`` is left exactly as it was."""
    moved = [*_scaled_tensors(model), model.obs_kernel.log_params, model.dyn_kernel.log_params]
    saved = [p.detach().clone() for p in moved]
    try:
        rescale_latents_(model, rms / latent_rms(model))
        return float(model.neg_log_posterior(balance))
    finally:
        for p, value in zip(moved, saved):
            p.copy_(value)
