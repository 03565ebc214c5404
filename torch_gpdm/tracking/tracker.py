"""Tracking with a GPDM motion prior over any measurement model.

State: the base pose (6 DOF, constant velocity) and the GPDM's latent state (with its
predecessor for second-order models), propagated with the model's one-step motion prior.
Measurement: a :class:`~torch_gpdm.tracking.measurement.PosedMeasurement` passed in (from state to
the expected observations, differentiable; its noise in :class:`TrackerSettings`). Filters:
unscented Kalman (optionally with an iterated extended-Kalman update, Jacobians by autograd) and
particle (:mod:`.filters`), both tolerant of missing observations (NaN) and of frames with none
(coasted on the prior, flagged in ``result.coasted`` and warned about). Each frame's result
carries the markers predicted for it from the frames before, with covariance and a gate
(``result.in_gate``), and ``result.next_markers`` for the frame after the last;
``result.assign(detections)`` labels unlabeled detections with them (gating + Hungarian
assignment, :mod:`.assignment`), reporting what stayed ambiguous; ``unlabeled=True`` tracks
unlabeled 3-D points outright, labelling every frame so before its update (the first frame from
the prior's poses, :mod:`.labelling`).
"""

from __future__ import annotations

from .filters import IteratedTracker, ParticleTracker, UnscentedTracker
from .measurement import PosedMeasurement
from .state import TrackerSettings, TrackResult

__all__ = ["METHODS", "track"]

METHODS = ("ukf", "iekf", "particle")


def track(observations, model, measurement: PosedMeasurement, *, method: str = "ukf",
          settings: TrackerSettings | None = None, start=None, particles: int = 2000, seed: int = 0,
          progress: bool = False, unlabeled: bool = False) -> TrackResult:
    """Track ``observations (T, N, d)`` of ``measurement`` with ``model`` (a GPDM) as the motion prior.

    Args:
        observations: ``(T, measurement.n_observations, measurement.coordinate_dim)``, NaN where
            an observation is missing (for camera measurements, 2-D detections ``(T, C * M, 2)``).
        model: the trained GPDM whose latent space the state moves in.
        measurement: the measurement model (see :mod:`torch_gpdm.tracking.measurement`).
        method: ``"ukf"`` (unscented Kalman), ``"iekf"`` (unscented prediction, iterated
            extended-Kalman update with autograd Jacobians) or ``"particle"``.
        settings: noise levels and gate (:class:`TrackerSettings`).
        start: the first frame's 3-D points ``(M, 3)`` where the observations are not 3-D.
        particles, seed: for the particle filter.
        unlabeled: ``observations`` are unlabeled 3-D points ``(T, N, 3)`` (any order, clutter
            allowed, NaN rows as padding): each frame is labelled by the tracker's prediction
            (gating + Hungarian), the first by the prior's poses; ``result.labelled(points)``
            puts them in marker order.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "ukf":
        tracker = UnscentedTracker(measurement, model, settings)
    elif method == "iekf":
        tracker = IteratedTracker(measurement, model, settings)
    else:
        tracker = ParticleTracker(measurement, model, settings, particles=particles, seed=seed)
    return tracker.track(observations, start=start, progress=progress, unlabeled=unlabeled)
