"""Naming a capture session's unnamed 3-D tracks with a GPDM motion prior (``pipeline --prior``).

A session's tracks (``marker01`` ...) carry no marker names, and track linking swaps identities
where markers cross. With a prior (a GPDM checkpoint whose ``channels`` are joints of the
skeleton, e.g. the ``model.pt`` of an earlier pipeline run), every frame's points are pooled,
unnamed, and tracked with ``track_markers(..., unlabeled=True)``: the first frame is labelled from the
prior's poses, every later one by the tracker's prediction (gating + Hungarian assignment). The
labelled points, named after the skeleton's markers (AEML names for the bat), replace the tracks.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import torch

log = logging.getLogger("torch_gpdm.pipeline")

__all__ = ["label_tracks_with_prior"]


def label_tracks_with_prior(points: np.ndarray, prior_path, tree, *, marker_noise: float = 0.3,
                            progress: bool = False) -> tuple[list[str], np.ndarray, dict]:
    """Name unnamed tracks: ``points (T, K, 3)`` (skeleton units, NaN: not seen) ->
    ``(marker names (M,), positions (T, M, 3), summary)``.

    The markers are the skeleton's points that have an AEML marker name
    (:data:`kinematics.skeletons.AEML_BAT_MARKERS`) or, for another skeleton, all its points
    (named after them).

    Raises:
        FileNotFoundError, ValueError: the prior is missing, names no joints or names joints the
            skeleton lacks (:func:`torch_gpdm.app.measurement.load_prior`); the first frame with points shows
            fewer than 3.
    """
    from kinematics.skeletons import AEML_BAT_MARKERS
    from torch_gpdm.tracking import TrackerSettings

    from ..measurement import load_prior, track_markers

    model = load_prior(prior_path, tree)
    marker_of = {point: marker for marker, point in AEML_BAT_MARKERS.items()}
    skeleton_points = [p for p in tree.point_names if p in marker_of] or list(tree.point_names)
    names = [marker_of.get(p, p) for p in skeleton_points]
    points = torch.as_tensor(np.asarray(points, dtype=np.float64), dtype=model.X.dtype)
    seen = torch.isfinite(points).all(-1).sum(-1)
    first = int(torch.nonzero(seen >= 3).flatten()[0]) if bool((seen >= 3).any()) else None
    if first is None:
        raise ValueError("no frame of the session shows 3 or more points: nothing to label")
    # the prior comes from other flights: each marker's own velocity labels it better
    settings = TrackerSettings(marker_noise=marker_noise, base_acceleration=marker_noise,
                               rotation_acceleration=0.02, velocity_labels=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        result = track_markers(points[first:], model, tree, skeleton_points, method="iekf", settings=settings,
                               unlabeled=True, progress=progress)
    coasted_note = [str(w.message) for w in caught if "coasted" in str(w.message)]
    labelled = torch.full((points.shape[0], len(names), 3), float("nan"), dtype=points.dtype)
    labelled[first:] = result.labelled(points[first:])
    given = torch.isfinite(labelled).all(-1)
    start = result.extras["start"]
    summary = {"prior": str(prior_path), "first_frame": first, "start_labelled": start.n_labelled,
               "start_rms": start.rms, "labelled_fraction": float(given.float().mean()),
               "points_labelled": float(given.sum() / max(int(seen.sum()), 1)),
               "ambiguous_frames": int((result.extras["ambiguous_markers"] > 0).sum()),
               "coasted_frames": int(result.coasted.sum()), "relocated_frames": int(result.extras["relocated"].sum())}
    log.info("labelled %.0f%% of the markers' frames from %d unnamed tracks with prior %s (%d frames coasted)",
             100 * summary["labelled_fraction"], points.shape[1], prior_path, summary["coasted_frames"])
    if coasted_note:
        log.warning("labelling: %s", coasted_note[0])
    return names, labelled.numpy(), summary
