"""The tracker's measurement model: GPDM latent state + base pose -> 3-D marker positions.

A latent state ``x (..., q)`` goes through the GPDM's observation map (its mean, in joint units)
to the joint angles it models; the skeleton's other joints (e.g. the wing's shoulder
translation rows) stay at fixed values; the DH forward kinematics gives the marker points in the
skeleton's frame; the base pose puts them in the world:

    markers = R_ref expm([r]_x) p(q(x)) + t,   pose = (t (3), r (3))

``R_ref`` is a fixed reference rotation (set when tracking starts, from the first frame), so the
rotation vector ``r`` the filters estimate stays small and additive updates of it are safe.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..model import GPDM
from ..predict import ObservationMap

__all__ = ["MarkerMeasurement", "fit_rigid", "rotation_matrix", "weighted_rigid"]


def _listing(names: Sequence[str], limit: int = 8) -> str:
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def rotation_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (axis * angle)."""
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*rotvec.shape[:-1], 3, 3)
    return torch.linalg.matrix_exp(skew)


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


class MarkerMeasurement:
    """Marker positions ``(..., M, 3)`` from base poses ``(..., 6)`` and latent states ``(..., q)``.

    Args:
        model: the trained GPDM; its data columns are joint values of ``tree``.
        tree: the skeleton (a :class:`kinematics.KinematicTree`).
        points: the ``M`` skeleton points that the markers sit on, in measurement order.
        joint_names: the tree joints of the GPDM's ``D`` columns; default ``model.channels``
            (what a checkpoint stores).
        fixed_angles: ``(J,)`` values of the joints the GPDM does not model (default: zero,
            clipped into the limits); put the skeleton's own base translation at zero so that the
            base pose alone places the body.
    """

    def __init__(self, model: GPDM, tree, points: Sequence[str], *, joint_names: Sequence[str] | None = None,
                 fixed_angles=None):
        names = list(joint_names) if joint_names is not None else list(model.channels or [])
        if not names:
            raise ValueError("the GPDM's columns have no joint names: train it with channels=<tree joint names> "
                             "(a checkpoint keeps them) or pass joint_names=")
        if len(names) != model.data_dim:
            raise ValueError(f"{len(names)} joint names for a GPDM of D={model.data_dim} columns")
        unknown = [n for n in names if n not in tree.joint_names]
        if unknown:
            raise ValueError(f"the GPDM's joint names do not match skeleton {tree.name!r}: it has no joint(s) "
                             f"{_listing(unknown)} (its joints: {_listing(tree.joint_names)}); was the checkpoint "
                             f"trained on another skeleton?")
        if len(set(names)) != len(names):
            raise ValueError(f"the GPDM's joint names repeat: {_listing(names)}")
        self.points = [str(p) for p in points]
        if not self.points:
            raise ValueError("no marker points given")
        for p in self.points:
            tree.point_index(p)  # ValueError naming an unknown point
        self.tree = tree
        self.model_dtype, self.device = model.X.dtype, model.X.device
        self.joint_names = names
        self.columns = torch.tensor([tree.joint_index(n) for n in names], device=self.device)
        base = tree.zero(dtype=self.model_dtype) if fixed_angles is None else torch.as_tensor(
            fixed_angles, dtype=self.model_dtype, device=self.device)
        if base.shape != (tree.n_joints,):
            raise ValueError(f"fixed_angles must have shape ({tree.n_joints},), got {tuple(base.shape)}")
        self.fixed_angles = base.to(self.device)
        self.observe = ObservationMap(model)
        self.latent_dim = model.latent_dim
        self.reference_rotation = torch.eye(3, dtype=self.model_dtype, device=self.device)

    #: each observation is a 3-D marker position
    coordinate_dim = 3

    @property
    def n_markers(self) -> int:
        return len(self.points)

    @property
    def n_observations(self) -> int:
        return len(self.points)

    def world(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        """World marker positions ``(..., M, 3)`` (the same as calling the measurement)."""
        return self(poses, latents, differentiable=differentiable)

    def angles(self, latents: torch.Tensor) -> torch.Tensor:
        """All joint values ``(..., J)`` at ``latents (..., q)`` (the GPDM's mean map)."""
        mean, _ = self.observe(latents, with_variance=False)
        q = self.fixed_angles.expand(*mean.shape[:-1], -1).clone()
        q[..., self.columns] = mean
        return q

    def differentiable_angles(self, latents: torch.Tensor) -> torch.Tensor:
        """:meth:`angles` through operations autograd can follow (for Jacobians)."""
        gp = self.observe.gp
        flat = latents.reshape(-1, latents.shape[-1])
        mean = gp.kernel.cross(flat, gp.inputs) @ gp.alpha + self.observe.mean
        q = self.fixed_angles.expand(flat.shape[0], -1).clone()
        q[:, self.columns] = mean
        return q.reshape(*latents.shape[:-1], -1)

    def local(self, latents: torch.Tensor) -> torch.Tensor:
        """Marker points ``(..., M, 3)`` in the skeleton's frame (no base pose)."""
        return self.tree.point_positions(self.angles(latents), self.points)

    def __call__(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        """World marker positions ``(..., M, 3)`` for ``poses (..., 6)`` and ``latents (..., q)``;
        ``differentiable``: through operations autograd can follow."""
        rotation = self.reference_rotation @ rotation_matrix(poses[..., 3:])
        if differentiable:
            local = self.tree.point_positions(self.differentiable_angles(latents), self.points)
        else:
            local = self.local(latents)
        return local @ rotation.transpose(-1, -2) + poses[..., None, :3]
