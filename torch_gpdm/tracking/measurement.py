"""The tracker's measurement models: base pose + latent state -> expected observations.

The filters track a body whose shape follows the GPDM's latent state ``x (..., q)`` and which a base
pose places in the world. A :class:`PosedMeasurement` gives ``M`` points of that body in its own
frame, ``local(x) (..., M, 3)``; the base pose puts them in the world:

    points = R_ref expm([r]_x) local(x) + t,   pose = (t (3), r (3))

``R_ref`` is a fixed reference rotation (set when tracking starts, from the first frame), so the
rotation vector ``r`` the filters estimate stays small and additive updates of it are safe. What
``local`` is (a skeleton's forward kinematics, a deformable template, ...) and how the world points
are observed (directly in 3-D, or through cameras) is the caller's: see
:mod:`torch_gpdm.app.measurement` for the skeleton and camera models.
"""

from __future__ import annotations

import torch

__all__ = ["PosedMeasurement", "fit_rigid", "rotation_matrix", "rotation_vector", "weighted_rigid"]


def rotation_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (axis * angle)."""
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*rotvec.shape[:-1], 3, 3)
    return torch.linalg.matrix_exp(skew)


def rotation_vector(rotation: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``(..., 3)`` (axis * angle) of rotation matrices ``(..., 3, 3)``, the
    inverse of :func:`rotation_matrix` for angles below pi (the axis of a half turn is ill-defined;
    frame-to-frame rotations stay far from it)."""
    skew = torch.stack([rotation[..., 2, 1] - rotation[..., 1, 2], rotation[..., 0, 2] - rotation[..., 2, 0],
                        rotation[..., 1, 0] - rotation[..., 0, 1]], dim=-1) / 2  # sin(angle) * axis
    cosine = ((rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.atan2(skew.norm(dim=-1), cosine)
    # angle / sin(angle), by its series near zero (the exact ratio is 0/0 there)
    small = angle < 1e-4
    ratio = torch.where(small, 1 + angle**2 / 6, angle / torch.where(small, torch.ones_like(angle), torch.sin(angle)))
    return skew * ratio[..., None]


def weighted_rigid(source: torch.Tensor, target: torch.Tensor, weight: torch.Tensor):
    """Weighted least-squares rotations ``(B, 3, 3)`` and translations ``(B, 3)`` taking
    ``source (B, M, 3)`` onto ``target (B, M, 3)`` (no reflections)."""
    w = weight / weight.sum(-1, keepdim=True).clamp_min(1e-300)
    src_mean = (w[..., None] * source).sum(1, keepdim=True)
    dst_mean = (w[..., None] * target).sum(1, keepdim=True)
    cross = ((source - src_mean) * w[..., None]).transpose(1, 2) @ (target - dst_mean)
    u, _, vh = torch.linalg.svd(cross)
    fix = torch.ones(source.shape[0], 3, dtype=source.dtype, device=source.device)
    fix[:, 2] = torch.sign(torch.linalg.det(vh.transpose(1, 2) @ u.transpose(1, 2)))
    rotation = vh.transpose(1, 2) @ torch.diag_embed(fix) @ u.transpose(1, 2)
    translation = dst_mean[:, 0] - (rotation @ src_mean.transpose(1, 2)).squeeze(-1)
    return rotation, translation


def fit_rigid(source: torch.Tensor, target: torch.Tensor, visible: torch.Tensor):
    """Least-squares rotation and translation taking ``source (K, M, 3)`` onto ``target (M, 3)``
    (Kabsch, over the ``visible (M,)`` markers only, batched over K candidate shapes).

    Returns ``rotation (K, 3, 3)``, ``translation (K, 3)`` and the rms residual ``(K,)``.
    """
    src, dst = source[:, visible], target[visible]
    rotation, translation = weighted_rigid(src, dst.expand_as(src), torch.ones_like(src[..., 0]))
    moved = src @ rotation.transpose(1, 2) + translation[:, None, :]
    rms = ((moved - dst) ** 2).sum(-1).mean(-1).sqrt()
    return rotation, translation, rms


class PosedMeasurement:
    """Points ``(..., M, 3)`` of a posed body from base poses ``(..., 6)`` and latent states ``(..., q)``.

    The measurement model the filters of :mod:`torch_gpdm.tracking` take. A subclass gives the
    body's shape; this class places it in the world and keeps the reference rotation.

    Subclasses define:
        ``local(latents) -> (..., M, 3)``: the points in the body's frame;
        ``differentiable_local(latents) -> (..., M, 3)``: the same through operations autograd can
        follow (for the iterated update's Jacobians); default: :meth:`local`;
        ``angles(latents) -> (..., J)``: the body configuration the latent stands for, reported per
        frame as ``TrackResult.angles`` (for a skeleton: every joint value).

    Args:
        n_markers: ``M``, the points observed.
        latent_dim: ``q`` of the GPDM.
        dtype, device: of the states (the GPDM's).
    """

    #: each observation is a 3-D point
    coordinate_dim = 3

    def __init__(self, n_markers: int, latent_dim: int, *, dtype: torch.dtype, device: torch.device):
        if n_markers < 1:
            raise ValueError("no marker points given")
        self._n_markers = int(n_markers)
        self.latent_dim = int(latent_dim)
        self.model_dtype, self.device = dtype, device
        self.reference_rotation = torch.eye(3, dtype=dtype, device=device)

    @property
    def n_markers(self) -> int:
        return self._n_markers

    @property
    def n_observations(self) -> int:
        return self._n_markers

    def local(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def differentiable_local(self, latents: torch.Tensor) -> torch.Tensor:
        return self.local(latents)

    def angles(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def world(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        """World points ``(..., M, 3)`` (the same as calling the measurement)."""
        return self(poses, latents, differentiable=differentiable)

    def __call__(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        """World points ``(..., M, 3)`` for ``poses (..., 6)`` and ``latents (..., q)``;
        ``differentiable``: through operations autograd can follow."""
        rotation = self.reference_rotation @ rotation_matrix(poses[..., 3:])
        local = self.differentiable_local(latents) if differentiable else self.local(latents)
        return local @ rotation.transpose(-1, -2) + poses[..., None, :3]
