"""Comparing GPDMs of different latent dimension, as the paper does for q = 2, 3, 4: the fitted
objective, the held-out one-step prediction error and the spread of HMC trajectory samples.

Held-out one-step error: held-out frames ``Y* (T, D)`` get latent positions by inverting the
observation GP (the latent whose predicted pose is closest, in the model's weighted metric, to
each frame; started at the latent of the nearest training frame), then each frame ``t >= order``
is predicted from the inferred ``x_{t-1}[, x_{t-2}]`` by the dynamics' mean and projected back;
the error is the RMSE of that projection against ``Y*`` in the data's units.
"""

from __future__ import annotations

import logging
import math

import torch

from ..model import GPDM

log = logging.getLogger(__name__)


def infer_latents(model: GPDM, frames, *, iterations: int = 50) -> torch.Tensor:
    """Latent positions ``(T, q)`` whose projected means best match ``frames (T, D)`` (data units).

    Minimises ``sum_d w_d^2 (y_d - mu_d(x))^2`` per frame with L-BFGS, starting from the latent
    of the training frame nearest in that metric.
    """
    frames = torch.as_tensor(frames, dtype=model.X.dtype, device=model.X.device)
    if frames.ndim != 2 or frames.shape[1] != model.data_dim:
        raise ValueError(f"frames must be (T, D) with D={model.data_dim}, got shape {tuple(frames.shape)}")
    if not torch.isfinite(frames).all():
        raise ValueError("frames contain NaN or inf: fill or drop the gaps first")
    from ..predict import ObservationMap
    from ..reconstruct import nearest_rows

    with torch.no_grad():
        weight = model.w.detach() ** 2
        centered = frames - model.mean
        training = model.Y.detach()
        latents = model.X.detach()[nearest_rows(centered, training, weight)].clone()
        obs = ObservationMap(model)
    latents.requires_grad_(True)
    optimiser = torch.optim.LBFGS([latents], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        cross = obs.gp.kernel.cross(latents, obs.gp.inputs)
        loss = (((cross @ obs.gp.alpha - centered) ** 2) * weight).sum()
        loss.backward()
        return loss

    optimiser.step(closure)
    return latents.detach()


def one_step_error(model: GPDM, frames) -> float:
    """RMSE (data units) of one-step predictions of held-out ``frames (T, D)``, ``T > order``."""
    frames = torch.as_tensor(frames, dtype=model.X.dtype, device=model.X.device)
    order = model.spec.order
    if frames.ndim != 2 or frames.shape[0] <= order:
        raise ValueError(f"held-out frames must be (T, D) with T > {order}, got shape {tuple(frames.shape)}")
    latents = infer_latents(model, frames)
    prior = model.motion_prior()
    before = latents[: -2] if order == 2 else None
    predicted, _ = prior.one_step(latents[order - 1: -1], before)
    mean, _ = model.project(predicted, with_variance=False)
    return float(torch.sqrt(((mean - frames[order:]) ** 2).mean()))


def compare_latent_dims(train, heldout, dims=(2, 3, 4), *, fit_options: dict | None = None, steps: int = 50,
                        samples: int = 10, chains: int = 2, warmup: int = 50, n_steps: int = 50, seed: int = 0,
                        model_options: dict | None = None) -> list[dict]:
    """Fit one GPDM per latent dimension and compare them.

    Args:
        train: training sequences (anything :class:`~torch_gpdm.GPDM` takes).
        heldout: held-out frames ``(T, D)`` of the same kind (e.g. the end of a trial).
        dims: latent dimensions to fit.
        fit_options: passed to :func:`torch_gpdm.training.fit` (e.g. ``rounds``, ``balance``).
        steps, samples, chains, warmup, n_steps: trajectory sampling after each fit
            (see :func:`~torch_gpdm.sampling.sample_trajectories`).
        seed: seeds the samplers.
        model_options: passed to :class:`~torch_gpdm.GPDM` (e.g. ``order``, ``kernel``).

    Returns:
        One dict per dimension: ``latent_dim``, ``objective``, ``heldout_one_step_rmse``,
        ``latent_spread``, ``observation_spread``, ``acceptance``, ``ess_min``, ``rhat_max``,
        ``seconds`` (sampling); and ``model`` and ``samples`` for figures.
    """
    from ..training import fit
    from .trajectories import sample_trajectories

    rows = []
    for q in dims:
        model = GPDM(train, int(q), **(model_options or {}))
        model, history = fit(model, **(fit_options or {}))
        error = one_step_error(model, heldout)
        generator = torch.Generator(device=model.X.device).manual_seed(seed)
        drawn = sample_trajectories(model, steps, samples, chains=chains, warmup=warmup, n_steps=n_steps,
                                    generator=generator)
        report = drawn.summary()
        rows.append({"latent_dim": int(q), "objective": history.final_objective, "heldout_one_step_rmse": error,
                     "latent_spread": report["latent_spread"], "observation_spread": report["observation_spread"],
                     "acceptance": report["acceptance"], "ess_min": report["ess_min"],
                     "rhat_max": report["rhat_max"], "seconds": report["seconds"], "model": model,
                     "samples": drawn})
        log.info("q=%d: objective %.3f, held-out one-step RMSE %.4g", q, history.final_objective, error)
    if not rows:
        raise ValueError("dims is empty: give at least one latent dimension")
    if any(not math.isfinite(row["heldout_one_step_rmse"]) for row in rows):
        log.warning("a held-out error is not finite: a fit has probably diverged")
    return rows
