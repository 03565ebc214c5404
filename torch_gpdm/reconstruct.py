"""Missing entries of a new sequence, filled by a trained GPDM: its latents fitted to what is
observed, under the learned dynamics (the GP-LVM literature's missing-data reconstruction).

Given a new sequence ``Y (T, D)`` with NaN where an entry is missing, the latents ``X (T, q)``
minimise

    sum_t sum_{d observed at t} [ (y_td - mu_d(x_t))^2 / v_d(x_t) + log v_d(x_t) ] / 2
    - sum_{t >= order} log p(x_t | x_{t-1}[, x_{t-2}])

(the observation GP's predictive density of the observed entries, ``mu``/``v`` as
:class:`~torch_gpdm.predict.ObservationMap` gives them, plus the GPDM's one-step dynamics
density), by L-BFGS from each frame's best training latent (the one whose reconstruction is
closest over that frame's observed entries). The missing entries are the observation map's mean at
the fitted latents. The model's own latents and hyperparameters stay fixed.

With ``offset=True`` the filled entries also get the sequence's own offset from the model
(:func:`sequence_offset`): a new sequence sits off the training manifold by a roughly constant
amount per channel (posture, marker placement), which its observed entries show.

With ``sequence_noise=True`` each channel's predictive variance also gets the sequence's own noise
``s_d^2`` (:func:`excess_noise`): the training noise says how far the *training* data sit from
the map, and a model whose noise precision is on its bound (1e6) would otherwise pay
``r^2 / 1e-6`` for a new flight's residual ``r`` near the manifold and far less where the predictive
variance is large, so the latents would run off the manifold (measured on a test flight 0.4 off
the training loop: latents 30-470 from where the clean flight puts them, against a spread of 1).
``s_d^2`` is estimated at the start latents and again after each of ``noise_refits`` fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .predict import ObservationMap

__all__ = ["Reconstruction", "checked_observations", "excess_noise", "fill_missing", "nearest_rows",
           "reconstruct_missing", "sequence_offset"]

#: entries of the (frames, training frames, channels) differences a nearest-frame search holds at once
SEARCH_BLOCK = 1 << 24


def nearest_rows(queries: torch.Tensor, references: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``(T,)`` index of the row of ``references (N, D)`` nearest each row of ``queries (T, D)`` in
    ``sum_d weight_d (q_d - r_d)^2`` (``weight (T, D)`` or ``(D,)``). A block of queries at a time:
    all ``T x N x D`` differences at once are 1 GB for 400 frames against 20,000 of 15 channels."""
    weight = weight.expand_as(queries)
    rows = max(1, SEARCH_BLOCK // max(1, references.numel()))
    return torch.cat([((queries[i:i + rows, None, :] - references[None]) ** 2 * weight[i:i + rows, None, :])
                      .sum(-1).argmin(1) for i in range(0, len(queries), rows)])


@dataclass
class Reconstruction:
    """``latents (T, q)``; ``mean``/``variance (T, D)`` the observation map there (data units);
    ``filled (T, D)`` the input with its missing entries replaced by ``mean + offset``; ``objective``
    the final value of the module docstring's objective; ``offset (D,)`` the sequence's offset
    (:func:`sequence_offset`; zeros unless asked for); ``noise (D,)`` the sequence's own noise
    variance the fit added (:func:`excess_noise`; zeros unless asked for)."""

    latents: torch.Tensor
    mean: torch.Tensor
    variance: torch.Tensor
    filled: torch.Tensor
    objective: float
    offset: torch.Tensor
    noise: torch.Tensor


def _start(model, observe: ObservationMap, observed: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """Each frame's training latent whose reconstruction is nearest over the frame's observed
    entries; a frame with none, linearly between its observed neighbours' (the dynamics pull it)."""
    training = model.X.detach()
    with torch.no_grad():
        shapes, _ = observe(training, with_variance=False)  # (N, D)
        start = training[nearest_rows(torch.nan_to_num(observed), shapes, seen.to(shapes.dtype))].clone()
        has = seen.any(1)
        if not bool(has.all()):
            frames = torch.arange(len(start), dtype=start.dtype, device=start.device)
            known = has.nonzero().flatten()
            for k in range(start.shape[1]):
                start[~has, k] = torch.as_tensor(np.interp(frames[~has].cpu().numpy(), frames[known].cpu().numpy(),
                                                           start[known, k].cpu().numpy()), dtype=start.dtype,
                                                 device=start.device)
    return start


def checked_observations(observed, data_dim: int, dtype, device, *, alone: str | None = None):
    """``observed (T, D)`` as a tensor and its ``seen`` mask (finite entries), or a ``ValueError``
    naming what is wrong: the shape, inf, no observed entry, or (when ``alone`` names the option
    under which frames are fitted on their own) a frame with nothing observed."""
    observed = torch.as_tensor(observed, dtype=dtype, device=device)
    if observed.ndim != 2 or observed.shape[1] != data_dim:
        raise ValueError(f"observed must be (T, D={data_dim}), got shape {tuple(observed.shape)}")
    if torch.isinf(observed).any():
        raise ValueError("observed holds inf; mark missing entries with NaN")
    seen = torch.isfinite(observed)
    if not bool(seen.any()):
        raise ValueError("observed has no entry to fit")
    if alone is not None and not bool(seen.any(1).all()):
        raise ValueError(f"a frame has no observed entry: with {alone} nothing places it")
    return observed, seen


def sequence_offset(observed: torch.Tensor, seen: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """A new sequence's offset ``b (D,)`` from a model's mean ``(T, D)``: each channel's residual
    ``r_td = y_td - mean_td`` averaged over its observed entries, shrunk towards zero.

    The model: ``y_td = mean_td + b_d + e_td`` with ``b_d ~ N(0, rho s_d^2)`` and ``e_td ~ N(0, s_d^2)``.
    ``b_d``'s posterior mean is ``rbar_d n_d rho / (n_d rho + 1)`` for the ``n_d`` observed entries of
    channel ``d``; ``s_d^2`` is their sample variance, and the offset-to-noise ratio ``rho`` is shared
    by the channels and estimated from all of them (empirical Bayes: ``E[rbar_d^2 / s_d^2] = rho + 1/n_d``).
    A channel seen once or never gets no offset (nothing to tell its offset from its noise).

    Args:
        observed: ``(T, D)``, any values where ``seen`` is False; ``seen (T, D)`` bool.
        mean: the model's reconstruction ``(T, D)`` at the fitted latents.
    """
    weight = seen.to(mean.dtype)
    count = weight.sum(0)  # (D,)
    residual = torch.where(seen, observed - mean, torch.zeros((), dtype=mean.dtype, device=mean.device))
    usable = count >= 2
    offset = torch.zeros_like(count)
    if not bool(usable.any()):
        return offset
    n = count[usable]
    average = residual[:, usable].sum(0) / n
    spread = (((residual[:, usable] - average) ** 2) * weight[:, usable]).sum(0) / (n - 1)
    spread = spread.clamp_min(torch.finfo(mean.dtype).tiny)
    ratio = ((average ** 2 / spread) - 1.0 / n).mean().clamp_min(0.0)
    offset[usable] = average * (n * ratio) / (n * ratio + 1.0)
    return offset


def excess_noise(observed: torch.Tensor, seen: torch.Tensor, mean: torch.Tensor,
                 variance: torch.Tensor) -> torch.Tensor:
    """A new sequence's own noise variance ``s^2 (D,)`` about a model's ``mean``/``variance (T, D)``
    (data units): per channel, the mean over its observed entries of ``r_td^2 - v_td``, not below 0.

    For ``y_td = mean_td + e_td`` with ``e_td ~ N(0, v_td + s_d^2)`` this is the moment estimate of
    ``s_d^2``; a sequence the model explains to within its own noise gets about zero. A channel
    never seen gets zero.
    """
    weight = seen.to(mean.dtype)
    zero = torch.zeros((), dtype=mean.dtype, device=mean.device)
    excess = torch.where(seen, (observed - mean) ** 2 - variance, zero)
    return (excess.sum(0) / weight.sum(0).clamp(min=1)).clamp(min=0)


def fill_missing(observed: torch.Tensor, seen: torch.Tensor, mean: torch.Tensor,
                 offset: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``observed (T, D)`` with its unseen entries replaced by the model's ``mean (T, D)``, plus the
    sequence's offset when ``offset`` (:func:`sequence_offset`; zeros otherwise): ``(filled, offset (D,))``."""
    shift = sequence_offset(observed, seen, mean) if offset else torch.zeros_like(mean[0])
    return torch.where(seen, observed, mean + shift), shift


def reconstruct_missing(model, observed, *, dynamics: bool = True, rounds: int = 20,
                        iterations: int = 50, start=None, offset: bool = False, sequence_noise: bool = False,
                        noise_refits: int = 1) -> Reconstruction:
    """Fill the missing (NaN) entries of ``observed (T, D)`` with ``model`` (module docstring).

    Args:
        model: a trained :class:`~torch_gpdm.GPDM` over the same ``D`` channels.
        observed: the new sequence, NaN where missing; a frame may be wholly missing when the
            dynamics tie it to its neighbours.
        dynamics: include the one-step dynamics density (``False``: each frame on its own).
        rounds, iterations: L-BFGS rounds and iterations per round.
        start: initial latents ``(T, q)``; default each frame's best training latent (module docstring).
        offset: add the sequence's offset (:func:`sequence_offset`) to the filled entries.
        sequence_noise: add the sequence's own noise (:func:`excess_noise`) to the predictive
            variance, estimated at the start and after each of ``noise_refits`` further fits.
    Raises:
        ValueError: wrong shape, no observed entry at all, a frame with nothing observed
            and ``dynamics=False``, or ``noise_refits`` not a whole number >= 0.
    """
    if isinstance(noise_refits, bool) or int(noise_refits) != noise_refits or noise_refits < 0:
        raise ValueError(f"noise_refits must be a whole number >= 0, got {noise_refits!r}")
    dtype, device = model.X.dtype, model.X.device
    observed, seen = checked_observations(observed, model.data_dim, dtype, device,
                                          alone=None if dynamics else "dynamics=False")
    observe = ObservationMap(model)
    prior = model.motion_prior()
    spec = model.spec
    weight = seen.to(dtype)
    target = torch.nan_to_num(observed)
    if start is None:
        latents = _start(model, observe, observed, seen)
    else:
        latents = torch.as_tensor(start, dtype=dtype, device=device).detach().clone()
        if latents.shape != (observed.shape[0], model.latent_dim) or not bool(torch.isfinite(latents).all()):
            raise ValueError(f"start must be finite latents (T, q) = {(observed.shape[0], model.latent_dim)}, "
                             f"got shape {tuple(latents.shape)}")
    latents = latents.requires_grad_(True)
    extra = torch.zeros(model.data_dim, dtype=dtype, device=device)  # (D,) the sequence's own noise

    def own_noise() -> torch.Tensor:
        with torch.no_grad():
            return excess_noise(target, seen, *observe(latents.detach()))

    def objective() -> torch.Tensor:
        mean, variance = observe.gp(latents, differentiable=True)
        mean = mean + observe.mean
        variance = variance.unsqueeze(-1) / observe.w_sq + extra
        value = 0.5 * (((target - mean) ** 2 / variance + torch.log(variance)) * weight).sum()
        if dynamics and latents.shape[0] > spec.order:
            before = latents[:-2] if spec.order == 2 else None
            previous = latents[spec.order - 1:-1]
            step_mean, step_variance = prior.gp(spec.make_inputs(previous, before), differentiable=True)
            step_mean = spec.next_state(previous, step_mean)
            residual = ((latents[spec.order:] - step_mean) ** 2).sum(-1)
            value = value + 0.5 * (residual / step_variance + model.latent_dim * torch.log(step_variance)).sum()
        return value

    def closure():
        optimizer.zero_grad()
        value = objective()
        value.backward()
        return value

    for _fit in range(1 + int(noise_refits) if sequence_noise else 1):
        if sequence_noise:
            extra = own_noise()
        optimizer = torch.optim.LBFGS([latents], max_iter=iterations, line_search_fn="strong_wolfe")
        for _ in range(rounds):
            previous_value = float(objective().detach())
            optimizer.step(closure)
            current = float(objective().detach())
            if not math.isfinite(current) or abs(previous_value - current) <= 1e-9 * (1 + abs(current)):
                break
    final = latents.detach()
    mean, variance = observe(final)
    filled, shift = fill_missing(observed, seen, mean, offset)
    return Reconstruction(final, mean, variance, filled, float(objective().detach()), shift, extra)
