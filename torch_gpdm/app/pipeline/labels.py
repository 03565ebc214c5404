"""Naming a capture session's unnamed 3-D tracks with a GPDM motion prior (``pipeline --prior``).

A session's tracks (``marker01`` ...) carry no marker names, and track linking swaps identities
where markers cross. With a prior (a GPDM checkpoint whose ``channels`` are joints of the
skeleton, e.g. the ``model.pt`` of an earlier pipeline run), every frame's points are pooled,
unnamed, and tracked with ``track_markers(..., unlabeled=True)``: the first frame is labelled from the
prior's poses, every later one by the tracker's prediction (gating + Hungarian assignment). The
labelled points, named after the skeleton's markers (AEML names for the bat), replace the tracks.
A body-frame prior (``torch-gpdm body-prior``) labels them as its own markers instead, with
:func:`torch_gpdm.app.body_tracking.label_points_body_frame` (as ``torch-gpdm track --unlabeled``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger("torch_gpdm.pipeline")

__all__ = ["label_tracks_with_prior"]


def label_tracks_with_prior(points: np.ndarray, prior_path, tree, *, marker_noise: float = 0.3,
                            progress: bool = False) -> tuple[list[str], np.ndarray, dict]:
    """Name unnamed tracks: ``points (T, K, 3)`` (skeleton units, NaN: not seen) ->
    ``(marker names (M,), positions (T, M, 3), summary)``.

    The markers are :func:`torch_gpdm.app.marker_tracking.skeleton_markers`; the labelling is
    :func:`torch_gpdm.app.marker_tracking.label_points`, as ``torch-gpdm track --unlabeled`` does.

    Raises:
        FileNotFoundError, ValueError: the prior is missing, names no joints or names joints the
            skeleton lacks (:func:`torch_gpdm.app.measurement.check_prior`); the first frame with points shows
            fewer than 3.
    """
    from torch_gpdm.model import GPDM

    from ..body_prior import body_frame_metadata
    from ..marker_tracking import label_points, skeleton_markers
    from ..measurement import check_prior

    if not Path(prior_path).is_file():
        raise FileNotFoundError(f"no GPDM checkpoint at {prior_path}")
    checkpoint = GPDM.load(prior_path)
    if body_frame_metadata(checkpoint) is not None:
        return _label_with_body_frame(points, checkpoint, prior_path)
    model = check_prior(checkpoint, tree, prior_path)
    skeleton_points, names = skeleton_markers(tree)
    points = torch.as_tensor(np.asarray(points, dtype=np.float64), dtype=model.X.dtype)
    seen = torch.isfinite(points).all(-1).sum(-1)
    try:
        result, labelled, first = label_points(points, model, tree, skeleton_points, marker_noise=marker_noise,
                                               progress=progress)
    except ValueError as error:
        raise ValueError(f"session: {error}") from error
    labelled = torch.as_tensor(labelled)
    given = torch.isfinite(labelled).all(-1)
    start = result.extras["start"]
    summary = {"prior": str(prior_path), "first_frame": first, "start_labelled": start.n_labelled,
               "start_rms": start.rms, "labelled_fraction": float(given.float().mean()),
               "points_labelled": float(given.sum() / max(int(seen.sum()), 1)),
               "ambiguous_frames": int((result.extras["ambiguous_markers"] > 0).sum()),
               "coasted_frames": int(result.coasted.sum()), "relocated_frames": int(result.extras["relocated"].sum())}
    log.info("labelled %.0f%% of the markers' frames from %d unnamed tracks with prior %s (%d frames coasted)",
             100 * summary["labelled_fraction"], points.shape[1], prior_path, summary["coasted_frames"])
    return names, labelled.numpy(), summary


def _label_with_body_frame(points: np.ndarray, checkpoint, prior_path) -> tuple[list[str], np.ndarray, dict]:
    """:func:`label_tracks_with_prior` with a body-frame prior (``checkpoint``, read from
    ``prior_path``): its markers, labelled by :func:`torch_gpdm.app.body_tracking.label_points_body_frame`."""
    from ..body_prior import load_body_frame_prior
    from ..body_tracking import label_points_body_frame

    prior, layout, entry = load_body_frame_prior(checkpoint)
    points = np.asarray(points, dtype=np.float64)
    try:
        labels, labelled, gate = label_points_body_frame(points, prior, entry)
    except ValueError as error:
        raise ValueError(f"session: {error}") from error
    seen = np.isfinite(points).all(-1)
    given = np.isfinite(labelled).all(-1)
    summary = {"prior": str(prior_path), "prior_kind": "body_frame", "gate": round(gate, 4),
               "labelled_fraction": float(given.mean()),
               "points_labelled": float(given.sum() / max(int(seen.sum()), 1)),
               "searched_frames": int(labels.searched.sum())}
    log.info("labelled %.0f%% of the markers' frames from %d unnamed tracks with body-frame prior %s",
             100 * summary["labelled_fraction"], points.shape[1], prior_path)
    return layout, labelled, summary
