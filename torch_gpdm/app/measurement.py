"""The skeleton and camera measurement models for :mod:`torch_gpdm.tracking`.

* :class:`SkeletonMeasurement`: GPDM latent state + base pose -> 3-D markers on a DH skeleton
  (the GPDM's observation map to joint values, then :mod:`kinematics`' forward kinematics);
* :class:`CameraMeasurement`: those markers seen as 2-D detections in calibrated cameras, through
  OpenCV's pinhole + 5-coefficient distortion model (:func:`capture.distortion.distort`, the one
  formula capture uses too) written so that autograd can differentiate it (observation
  ``c * M + m`` is marker ``m`` in camera ``c``; a camera with no detections in a frame, NaN rows,
  contributes nothing to that frame's update);
* :func:`load_prior` and :func:`track_markers`: a checkpoint as the prior of a skeleton, and
  tracking on it.

A checkpoint trained on one trial serves as the prior on another: the loaded model (its
``channels`` name the skeleton joints it models) is all it takes::

    model = load_prior("wing.pt", tree)
    result = track_markers(markers, model, tree, points)    # markers (T, M, 3), NaN = missing
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

from capture.distortion import distort

from ..model import GPDM
from ..predict import ObservationMap
from ..tracking import METHODS, PosedMeasurement, TrackerSettings, TrackResult, track

__all__ = ["CameraMeasurement", "SkeletonMeasurement", "check_prior", "load_prior", "project_points", "track_markers"]


def _listing(names: Sequence[str], limit: int = 8) -> str:
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


class SkeletonMeasurement(PosedMeasurement):
    """Marker positions ``(..., M, 3)`` on a DH skeleton from base poses ``(..., 6)`` and latent
    states ``(..., q)``: the GPDM's observation map (its mean, in joint units) gives the joints it
    models, the skeleton's other joints (e.g. the wing's shoulder translation rows) stay at fixed
    values, and the DH forward kinematics gives the marker points in the skeleton's frame.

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
        super().__init__(len(self.points), model.latent_dim, dtype=model.X.dtype, device=model.X.device)
        self.tree = tree
        self.joint_names = names
        self.columns = torch.tensor([tree.joint_index(n) for n in names], device=self.device)
        base = tree.zero(dtype=self.model_dtype) if fixed_angles is None else torch.as_tensor(
            fixed_angles, dtype=self.model_dtype, device=self.device)
        if base.shape != (tree.n_joints,):
            raise ValueError(f"fixed_angles must have shape ({tree.n_joints},), got {tuple(base.shape)}")
        self.fixed_angles = base.to(self.device)
        self.observe = ObservationMap(model)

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

    def differentiable_local(self, latents: torch.Tensor) -> torch.Tensor:
        """:meth:`local` through operations autograd can follow."""
        return self.tree.point_positions(self.differentiable_angles(latents), self.points)


def project_points(points: torch.Tensor, matrix: torch.Tensor, distortions: torch.Tensor, rotation: torch.Tensor,
                   translation: torch.Tensor) -> torch.Tensor:
    """Pixel positions ``(..., N, 2)`` of world points ``(..., N, 3)`` in a camera with intrinsics
    ``matrix (3, 3)``, distortions ``(5,)`` and world -> camera ``rotation (3, 3)``,
    ``translation (3,)``. Points behind the camera come out NaN."""
    cam = points @ rotation.T + translation
    depth = cam[..., 2]
    x, y = cam[..., 0] / depth, cam[..., 1] / depth
    xd, yd = distort(x, y, *distortions.unbind(-1))
    u = matrix[0, 0] * xd + matrix[0, 1] * yd + matrix[0, 2]
    v = matrix[1, 1] * yd + matrix[1, 2]
    pixels = torch.stack([u, v], dim=-1)
    return torch.where((depth > 0)[..., None], pixels, torch.full_like(pixels, float("nan")))


class CameraMeasurement:
    """Pixel positions ``(..., C * M, 2)`` of the markers of ``markers`` in ``cameras``.

    Args:
        markers: the 3-D measurement model (e.g. :class:`SkeletonMeasurement`).
        cameras: calibrated cameras (``capture.cameras.Camera``: ``matrix``, ``distortions``,
            ``rotation``, ``translation``, ``name``), in the order of the detections.
    """

    coordinate_dim = 2

    def __init__(self, markers: SkeletonMeasurement, cameras: Sequence):
        cameras = list(cameras)
        if not cameras:
            raise ValueError("tracking in images needs at least one calibrated camera")
        self.markers = markers
        self.names = []
        params = []
        dtype, device = markers.model_dtype, markers.device
        for i, camera in enumerate(cameras):
            name = getattr(camera, "name", f"camera {i}")
            missing = [a for a in ("matrix", "distortions", "rotation", "translation")
                       if getattr(camera, a, None) is None]
            if missing:
                raise ValueError(f"camera {name!r} has no calibration ({', '.join(missing)} missing)")
            param = tuple(torch.as_tensor(getattr(camera, a), dtype=dtype, device=device).reshape(shape)
                          for a, shape in (("matrix", (3, 3)), ("distortions", (-1,)), ("rotation", (3, 3)),
                                           ("translation", (3,))))
            if param[1].numel() != 5:
                raise ValueError(f"camera {name!r}: 5 distortion coefficients (k1 k2 p1 p2 k3) expected, "
                                 f"got {param[1].numel()}")
            self.names.append(str(name))
            params.append(param)
        self.cameras = params

    @property
    def n_markers(self) -> int:
        return self.markers.n_markers

    @property
    def n_observations(self) -> int:
        return len(self.cameras) * self.markers.n_markers

    # the 3-D model's parts the filters use
    @property
    def reference_rotation(self) -> torch.Tensor:
        return self.markers.reference_rotation

    @reference_rotation.setter
    def reference_rotation(self, value: torch.Tensor) -> None:
        self.markers.reference_rotation = value

    def local(self, latents):
        return self.markers.local(latents)

    def angles(self, latents):
        return self.markers.angles(latents)

    def world(self, poses, latents, *, differentiable: bool = False) -> torch.Tensor:
        return self.markers(poses, latents, differentiable=differentiable)

    def __call__(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        world = self.markers(poses, latents, differentiable=differentiable)  # (..., M, 3)
        return torch.cat([project_points(world, *camera) for camera in self.cameras], dim=-2)


def load_prior(path, tree, *, map_location=None) -> GPDM:
    """A GPDM checkpoint as a motion prior for ``tree``: ``ValueError`` if its joint names
    (``channels``) are missing or are not joints of ``tree``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no GPDM checkpoint at {path}")
    return check_prior(GPDM.load(path, map_location=map_location), tree, path)


def check_prior(model: GPDM, tree, path) -> GPDM:
    """:func:`load_prior`'s checks on a loaded checkpoint ``model`` (read from ``path``, named in
    the messages): the model itself, or ``ValueError``."""
    if not model.channels:
        raise ValueError(f"{path}: the checkpoint names no joints (train the GPDM with channels=<joint names>)")
    unknown = [n for n in model.channels if n not in tree.joint_names]
    if unknown:
        raise ValueError(f"{path}: the checkpoint's joint names do not match skeleton {tree.name!r}: "
                         f"{len(unknown)} unknown ({', '.join(unknown[:6])}{', ...' if len(unknown) > 6 else ''}); "
                         f"skeleton joints: {', '.join(tree.joint_names[:6])}, ...")
    relative = list(model.metadata.get("beat_relative") or [])
    if relative:
        warnings.warn(f"{path}: {_listing(relative)} are modelled about the training flight's one-wingbeat running "
                      "mean (the pipeline's paper channels), so as a prior they pose the body about that flight's "
                      "mean course; train with joints='observed' for a prior of absolute body angles", stacklevel=2)
    return model


def track_markers(markers, model: GPDM, tree, points: Sequence[str], *, method: str = "ukf",
                  settings: TrackerSettings | None = None, joint_names: Sequence[str] | None = None, fixed_angles=None,
                  cameras=None, start=None, particles: int = 2000, seed: int = 0, progress: bool = False,
                  unlabeled: bool = False) -> TrackResult:
    """Track ``markers (T, M, 3)`` on the skeleton points ``points`` (``M``) of ``tree`` with ``model``
    as prior (:func:`torch_gpdm.tracking.track` with a :class:`SkeletonMeasurement`);
    with ``cameras`` (``C`` calibrated cameras), ``markers`` are 2-D detections ``(T, C * M, 2)``
    (marker ``m`` in camera ``c`` at ``c * M + m``; NaN: not detected) and ``start`` the first
    frame's 3-D markers ``(M, 3)`` (e.g. triangulated).

    Args:
        joint_names, fixed_angles: see :class:`SkeletonMeasurement`.
        method, settings, start, particles, seed, progress, unlabeled: see
            :func:`torch_gpdm.tracking.track` (``result.labelled(markers)`` puts unlabeled points
            in marker order).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    measurement = SkeletonMeasurement(model, tree, points, joint_names=joint_names, fixed_angles=fixed_angles)
    if cameras is not None:
        measurement = CameraMeasurement(measurement, cameras)
    return track(markers, model, measurement, method=method, settings=settings, start=start, particles=particles,
                 seed=seed, progress=progress, unlabeled=unlabeled)
