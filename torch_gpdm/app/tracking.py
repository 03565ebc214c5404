"""Tracking 3-D markers with a GPDM motion prior (issue 6).

State: the base body pose (6 DOF, constant velocity) and the GPDM's latent state (with its
predecessor for second-order models), propagated with the model's one-step motion prior.
Measurement: the markers predicted through the GPDM's latent -> joint map and the skeleton's
DH forward kinematics (:mod:`.tracking_measure`). Filters: unscented Kalman (optionally with
an iterated extended-Kalman update, Jacobians by autograd) and particle
(:mod:`.tracking_filters`), both tolerant of missing markers (NaN) and of frames with none
(coasted on the prior, flagged in ``result.coasted`` and warned about). Each frame's result
carries the markers predicted for it from the frames before, with covariance and a gate
(``result.in_gate``), and ``result.next_markers`` for the frame after the last;
``result.assign(detections)`` labels unlabeled detections with them (gating + Hungarian
assignment, :mod:`.tracking_assign`), reporting what stayed ambiguous; ``unlabeled=True`` tracks
unlabeled 3-D points outright, labelling every frame so before its update (the first frame from
the prior's poses, :mod:`.tracking_locate`).

A checkpoint trained on one trial serves as the prior on another: the loaded model (its
``channels`` name the skeleton joints it models) is all it takes::

    model = load_prior("wing.pt", tree)
    result = track(markers, model, tree, points)           # markers (T, M, 3), NaN = missing
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..model import GPDM
from .tracking_assign import Assignment, assign_detections
from .tracking_cameras import CameraMeasurement, project_points
from .tracking_filters import IteratedTracker, ParticleTracker, UnscentedTracker
from .tracking_measure import MarkerMeasurement
from .tracking_state import TrackerSettings, TrackResult

__all__ = ["METHODS", "Assignment", "CameraMeasurement", "IteratedTracker", "MarkerMeasurement", "ParticleTracker", "TrackResult", "TrackerSettings",
           "UnscentedTracker", "assign_detections", "load_prior", "project_points", "track"]

METHODS = ("ukf", "iekf", "particle")


def load_prior(path, tree, *, map_location=None) -> GPDM:
    """A GPDM checkpoint as a motion prior for ``tree``: ``ValueError`` if its joint names
    (``channels``) are missing or are not joints of ``tree``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no GPDM checkpoint at {path}")
    model = GPDM.load(path, map_location=map_location)
    if not model.channels:
        raise ValueError(f"{path}: the checkpoint names no joints (train the GPDM with channels=<joint names>)")
    unknown = [n for n in model.channels if n not in tree.joint_names]
    if unknown:
        raise ValueError(f"{path}: the checkpoint's joint names do not match skeleton {tree.name!r}: "
                         f"{len(unknown)} unknown ({', '.join(unknown[:6])}{', ...' if len(unknown) > 6 else ''}); "
                         f"skeleton joints: {', '.join(tree.joint_names[:6])}, ...")
    return model


def track(markers, model: GPDM, tree, points: Sequence[str], *, method: str = "ukf",
          settings: TrackerSettings | None = None, joint_names: Sequence[str] | None = None, fixed_angles=None,
          cameras=None, start=None, particles: int = 2000, seed: int = 0, progress: bool = False,
          unlabeled: bool = False) -> TrackResult:
    """Track ``markers (T, M, 3)`` on the skeleton points ``points`` (``M``) with ``model`` as prior;
    with ``cameras`` (``C`` calibrated cameras), ``markers`` are 2-D detections ``(T, C * M, 2)``
    (marker ``m`` in camera ``c`` at ``c * M + m``; NaN: not detected) and ``start`` the first
    frame's 3-D markers ``(M, 3)`` (e.g. triangulated).

    Args:
        method: ``"ukf"`` (unscented Kalman), ``"iekf"`` (unscented prediction, iterated
            extended-Kalman update with autograd Jacobians) or ``"particle"``.
        settings: noise levels and gate (:class:`TrackerSettings`).
        joint_names, fixed_angles: see :class:`MarkerMeasurement`.
        particles, seed: for the particle filter.
        unlabeled: ``markers`` are unlabeled 3-D points ``(T, N, 3)`` (any order, clutter
            allowed, NaN rows as padding): each frame is labelled by the tracker's prediction
            (gating + Hungarian), the first by the prior's poses; ``result.labelled(markers)``
            puts them in marker order.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    measurement = MarkerMeasurement(model, tree, points, joint_names=joint_names, fixed_angles=fixed_angles)
    if cameras is not None:
        measurement = CameraMeasurement(measurement, cameras)
    if method == "ukf":
        tracker = UnscentedTracker(measurement, model, settings)
    elif method == "iekf":
        tracker = IteratedTracker(measurement, model, settings)
    else:
        tracker = ParticleTracker(measurement, model, settings, particles=particles, seed=seed)
    return tracker.track(markers, start=start, progress=progress, unlabeled=unlabeled)
