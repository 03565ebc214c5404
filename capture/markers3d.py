"""From 2-D detections to named 3-D marker trajectories ``(T, M, 3)``.

Two routes:

* ``triangulate_labels``: hand-labelled correspondences (``labels``) are triangulated directly,
  marker by marker (``triangulate`` with outlier rejection);
* ``reconstruct_markers``: unlabelled detections (a ``detect.DetectionTable``) are matched across
  views frame by frame (``correspond.match_frame``), then linked over time (``tracks.link_tracks``)
  into tracks named ``marker01``, ``marker02``, ...; each track is triangulated again from the
  detections matched to it, after the session's sub-frame delays are applied to them.

Both return ``MarkerTrajectories`` (NaN where a marker is missing) and a JSON-ready report.
"""

from __future__ import annotations

import logging
from itertools import pairwise

import numpy as np

from .cameras import CameraRig
from .correspond import match_frame
from .files import MarkerTrajectories
from .labels import read_labels
from .tracks import link_tracks
from .triangulate import triangulate

log = logging.getLogger(__name__)

__all__ = ["reconstruct_markers", "trajectory_report", "triangulate_labels"]


def _progress(iterable, enabled: bool, total: int, what: str):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=what, unit="frame")


def trajectory_report(result: MarkerTrajectories, used=None) -> dict:
    """Per-marker coverage and reprojection error statistics of ``result``."""
    present = np.isfinite(result.points).all(axis=-1)  # (T, M)
    report = {"frames": int(result.n_frames), "markers": len(result.names), "cameras": list(result.cameras),
              "coverage": {n: float(present[:, m].mean()) if result.n_frames else 0.0
                           for m, n in enumerate(result.names)}}
    if result.errors is not None:
        e = result.errors[np.isfinite(result.errors)]
        report["reprojection_px"] = {"median": float(np.median(e)) if e.size else None,
                                     "p95": float(np.percentile(e, 95)) if e.size else None,
                                     "max": float(e.max()) if e.size else None, "observations": int(e.size)}
        per_camera = {}
        for c, cam in enumerate(result.cameras):
            ec = result.errors[..., c]
            ec = ec[np.isfinite(ec)]
            per_camera[cam] = {"observations": int(ec.size), "median_px": float(np.median(ec)) if ec.size else None}
        report["per_camera"] = per_camera
    return report


def _typical_step(points_per_frame) -> float:
    """A gate for ``link_tracks``: 1.5 x the 95th percentile of each point's distance to the nearest
    point of the next frame (that distance is the marker's own move while markers are farther apart
    than they move per frame); 1.0 if there is nothing to measure."""
    steps = []
    for a, b in pairwise(points_per_frame):
        if len(a) and len(b):
            steps.append(np.linalg.norm(a[:, None] - b[None], axis=-1).min(axis=1))
    steps = np.concatenate(steps) if steps else np.zeros(0)
    steps = steps[np.isfinite(steps)]
    return 1.5 * float(np.percentile(steps, 95)) if steps.size and np.percentile(steps, 95) > 0 else 1.0


def triangulate_labels(rig: CameraRig, labels, *, threshold: float | None = 10.0, min_views: int = 2,
                       frame_rate: float | None = None, subframes=None) -> tuple[MarkerTrajectories, dict]:
    """Triangulate a hand-labelled correspondence file (``labels.read_labels``) seen by ``rig``.

    Args:
        labels: the label CSV, or ``(names, frames, pixels (C, T, M, 2))`` as ``read_labels`` returns.
        threshold: reprojection error (px) above which a view is rejected (``triangulate``).
        subframes: optional ``{camera: fractional delay}``; each camera's labelled tracks are
            resampled by it (``session.shift_tracks``) before triangulation.
    """
    names, frames, pixels = read_labels(labels, rig.names) if not isinstance(labels, tuple) else labels
    pixels = np.asarray(pixels, dtype=np.float64)
    if subframes:
        from .session import shift_tracks

        pixels = pixels.copy()
        for c, cam in enumerate(rig.names):
            if subframes.get(cam):
                pixels[c] = shift_tracks(pixels[c], subframes[cam])
    result = triangulate(rig, pixels, threshold=threshold, min_views=min_views)
    errors = np.where(result.used, result.errors, np.nan)  # (C, T, M)
    out = MarkerTrajectories(names=list(names), points=result.points, frames=frames, frame_rate=frame_rate,
                             errors=np.moveaxis(errors, 0, -1), cameras=rig.names)
    report = trajectory_report(out)
    report["route"] = "labels"
    report["rejected_views"] = int((np.isfinite(pixels).all(-1) & ~result.used).sum())
    return out, report


def reconstruct_markers(rig: CameraRig, detections, *, frames=None, epipolar_px: float = 3.0,
                        reprojection_px: float = 3.0, min_views: int = 2, max_step: float | None = None,
                        max_gap: int = 2, min_length: int = 3, names: list[str] | None = None,
                        frame_rate: float | None = None, subframes=None,
                        progress: bool = False) -> tuple[MarkerTrajectories, dict]:
    """Match unlabelled detections across views, link them over time, name the tracks, and
    triangulate each track from the detections matched to it.

    Args:
        rig: the calibrated cameras; every one must appear in ``detections`` (possibly empty).
        detections: a ``detect.DetectionTable`` (its ``points(frame, camera)`` are used).
        frames: the session frames to reconstruct (default: every frame in the table), in order.
        epipolar_px, reprojection_px, min_views: passed to ``match_frame``.
        max_step: largest frame-to-frame move of a marker (calibration units); default: 1.5 x the
            95th percentile of the points' nearest-neighbour distances to the next frame.
        max_gap, min_length: passed to ``link_tracks``.
        names: names for the tracks in order of appearance (default ``marker01`` ...).
        subframes: optional ``{camera: fractional delay}`` (the session's ``subframe``); once the
            tracks are known, each camera's 2-D track is resampled by it (``session.shift_tracks``)
            before the final triangulation.
    """
    missing = [n for n in rig.names if n not in detections.cameras]
    if missing:
        raise ValueError(f"the detection table has no camera(s) {missing}; it has {detections.cameras}")
    frames = list(detections.frames if frames is None else frames)
    matches, observed = [], []
    n_ambiguous = 0
    for frame in _progress(frames, progress, len(frames), "matching"):
        observed.append([detections.points(frame, cam) for cam in rig.names])
        found = match_frame(rig, observed[-1],
                            merged=[detections.merged(frame, cam) for cam in rig.names], epipolar_px=epipolar_px,
                            reprojection_px=reprojection_px, min_views=min_views)
        n_ambiguous += int(found.ambiguous.sum())
        matches.append(found)
    everything = np.concatenate([m.points for m in matches]) if matches else np.zeros((0, 3))
    if max_step is None:
        max_step = _typical_step([m.points for m in matches])
    tracks = link_tracks([m.points for m in matches], max_step=max_step, max_gap=max_gap, min_length=min_length)
    T, K = tracks.shape[:2]
    if names is None:
        names = [f"marker{k + 1:02d}" for k in range(K)]
    elif len(names) < K:
        raise ValueError(f"{K} tracks found but only {len(names)} names given")
    names = list(names[:K])
    C = len(rig)
    pixels = np.full((C, T, K, 2), np.nan)  # each track's matched detections
    ambiguous = np.zeros((T, K), dtype=bool)
    for t, found in enumerate(matches):
        for k in np.flatnonzero(np.isfinite(tracks[t]).all(axis=1)):
            p = int(np.argmin(np.linalg.norm(found.points - tracks[t, k], axis=1)))
            for c in np.flatnonzero(found.views[:, p] >= 0):
                pixels[c, t, k] = observed[t][c][found.views[c, p]]
            ambiguous[t, k] = found.ambiguous[p]
    if subframes:
        from .session import shift_tracks

        for c, cam in enumerate(rig.names):
            if subframes.get(cam):
                pixels[c] = shift_tracks(pixels[c], subframes[cam])
    result = triangulate(rig, pixels, threshold=reprojection_px, min_views=min_views)
    errors = np.moveaxis(np.where(result.used, result.errors, np.nan), 0, -1)  # (T, K, C)
    out = MarkerTrajectories(names=names, points=result.points, frames=np.asarray(frames, dtype=np.int64),
                             frame_rate=frame_rate, errors=errors, cameras=rig.names)
    report = trajectory_report(out)
    unmatched = {cam: int(sum(len(m.unmatched.get(c, [])) for m in matches)) for c, cam in enumerate(rig.names)}
    report.update(route="automatic", points_matched=len(everything), ambiguous_points=n_ambiguous,
                  ambiguous_in_tracks=int(ambiguous.sum()), unmatched_detections=unmatched, max_step=max_step,
                  ambiguous_frames=[int(frames[t]) for t in np.flatnonzero(ambiguous.any(axis=1))][:100])
    if n_ambiguous:
        log.warning("%d matched points were ambiguous (a rival match fitted almost as well); "
                    "see the report's ambiguous_frames, or label them by hand", n_ambiguous)
    return out, report
