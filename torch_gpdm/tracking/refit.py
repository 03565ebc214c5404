"""Tracking by refitting every frame: each frame's own best state, then the GPDM's step.

The filters (:mod:`.filters`) carry one Gaussian state from frame to frame and update it by
linearising the measurement model; on real flights their update stays far from the states that
fit a frame's markers (the latent-to-marker map bends too much for one linearisation, and the
map is many-to-one). Here every frame is fitted afresh, causally (from its own markers only):

1. Start: the training latent whose marker shape a rigid fit (Kabsch) places best on the frame's
   visible markers, at that rigid pose (a global search over the manifold's shapes).
2. Fit: base pose (6) and latent (q) by least squares on the visible markers (L-BFGS), batched
   over frames (they are independent).
3. Predict frame t from the fits of t-1 and t-2: the latent by the GPDM's one-step mean, the base
   pose at constant velocity (the rotation's own increment repeated).

Frames with fewer than 3 visible markers get no fit; a prediction needs the two frames before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .measurement import PosedMeasurement, fit_rigid, rotation_matrix

__all__ = ["FrameFits", "fit_frames", "predict_from_fits"]


@dataclass
class FrameFits:
    """Each frame's best state (NaN where a frame shows fewer than 3 markers).

    Attributes:
        rotations: ``(T, 3, 3)`` world rotation of the body.
        translations: ``(T, 3)`` base translation.
        latents: ``(T, q)`` latent state.
        markers: ``(T, M, 3)`` the fitted markers.
        fitted: ``(T,)`` which frames have a fit.
    """

    rotations: torch.Tensor
    translations: torch.Tensor
    latents: torch.Tensor
    markers: torch.Tensor
    fitted: torch.Tensor


def fit_frames(observations: torch.Tensor, measurement: PosedMeasurement, training_latents: torch.Tensor, *,
               rounds: int = 4, max_iter: int = 100) -> FrameFits:
    """Every frame's best state on its own markers (see the module docstring, steps 1-2).

    Args:
        observations: ``(T, M, 3)`` markers, NaN where missing.
        measurement: the body model (its ``reference_rotation`` is used as scratch and restored).
        training_latents: ``(K, q)`` the prior's training latents (the starts).
        rounds, max_iter: L-BFGS rounds and iterations per round.
    """
    dtype, device = training_latents.dtype, training_latents.device
    observations = torch.as_tensor(observations, dtype=dtype, device=device)
    frames_count, markers_count, _ = observations.shape
    seen = torch.isfinite(observations).all(-1)
    frames = (seen.sum(-1) >= 3).nonzero().flatten()
    q = training_latents.shape[-1]
    out = FrameFits(torch.full((frames_count, 3, 3), float("nan"), dtype=dtype, device=device),
                    torch.full((frames_count, 3), float("nan"), dtype=dtype, device=device),
                    torch.full((frames_count, q), float("nan"), dtype=dtype, device=device),
                    torch.full((frames_count, markers_count, 3), float("nan"), dtype=dtype, device=device),
                    torch.zeros(frames_count, dtype=torch.bool, device=device))
    if len(frames) == 0:
        return out
    with torch.no_grad():
        shapes = measurement.local(training_latents)  # (K, M, 3)
    rotations, translations, starts = [], [], []
    for t in frames.tolist():
        rotation, translation, rms = fit_rigid(shapes, observations[t], seen[t])
        best = int(torch.argmin(rms))
        rotations.append(rotation[best])
        translations.append(translation[best])
        starts.append(training_latents[best])
    saved = measurement.reference_rotation
    measurement.reference_rotation = torch.stack(rotations)  # (B, 3, 3): the rigid start, per frame
    pose = torch.cat([torch.stack(translations), torch.zeros(len(frames), 3, dtype=dtype, device=device)], 1)
    pose = pose.requires_grad_(True)
    latent = torch.stack(starts).clone().requires_grad_(True)
    target, weight = torch.nan_to_num(observations[frames]), seen[frames].to(dtype)
    optimizer = torch.optim.LBFGS([pose, latent], max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        # the frames are independent, so the summed loss is minimised frame by frame
        loss = (((measurement(pose, latent, differentiable=True) - target) ** 2).sum(-1) * weight).sum()
        loss.backward()
        return loss

    try:
        for _ in range(rounds):
            optimizer.step(closure)
        with torch.no_grad():
            out.markers[frames] = measurement(pose, latent, differentiable=True)
            out.rotations[frames] = measurement.reference_rotation @ rotation_matrix(pose[:, 3:])
    finally:
        measurement.reference_rotation = saved
    out.translations[frames] = pose.detach()[:, :3]
    out.latents[frames] = latent.detach()
    out.fitted[frames] = True
    return out


def predict_from_fits(fits: FrameFits, measurement: PosedMeasurement, prior) -> torch.Tensor:
    """Frame t's markers ``(T, M, 3)`` from the fits of t-1 and t-2 (step 3 of the module
    docstring; NaN where either has no fit, and for the first two frames).

    Args:
        fits: from :func:`fit_frames`.
        measurement: the body model.
        prior: the GPDM's :class:`~torch_gpdm.predict.MotionPrior` (``model.motion_prior()``).
    """
    count = fits.latents.shape[0]
    out = torch.full_like(fits.markers, float("nan"))
    if count < 3:
        return out
    both = fits.fitted[1:-1] & fits.fitted[:-2]
    rows = both.nonzero().flatten()  # frame t - 1 = rows + 1
    if len(rows) == 0:
        return out
    previous, before = fits.latents[rows + 1], fits.latents[rows]
    latent = prior.one_step(previous, before)[0] if prior.order == 2 else prior.one_step(previous)[0]
    r1, r2 = fits.rotations[rows + 1], fits.rotations[rows]
    rotation = r1 @ (r2.transpose(-1, -2) @ r1)  # the last frame's rotation increment, once more
    translation = 2 * fits.translations[rows + 1] - fits.translations[rows]
    saved = measurement.reference_rotation
    measurement.reference_rotation = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    try:
        with torch.no_grad():
            out[rows + 2] = measurement.local(latent) @ rotation.transpose(-1, -2) + translation[:, None, :]
    finally:
        measurement.reference_rotation = saved
    return out
