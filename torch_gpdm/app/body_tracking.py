"""A marker file labelled and gap-filled with a body-frame prior (``torch-gpdm track`` with a
checkpoint from ``torch-gpdm body-prior``; the pipeline's ``--prior`` labels a session's tracks
with the same :func:`label_points_body_frame`).

The prior's markers are its ``layout``: three torso markers, then the limbs it models
(:func:`torch_gpdm.app.body_prior.load_body_frame_prior`).

Labelled input: the input's own values stay. The gaps are filled in two steps: the torso
markers' gaps by PCA of the torso markers in the trial itself (Gløersen & Federolf 2016,
:func:`capture.gapfill.pca_fill`; frames that see two of the three), so that more frames have a
body frame; then the limbs' gaps by the prior (:meth:`~torch_gpdm.tracking.BodyFramePrior.fill`:
each frame's latent from what it shows, the trial's own offset from the model interpolated
across the gap). Markers the prior does not model are filled by PCA of all the trial's markers
where that is possible (2 or more frames see every marker), else left with their gaps.
Unlabelled input (every frame's points pooled, the names ignored): the points are labelled as the
prior's markers (:func:`torch_gpdm.tracking.label_body_frame`: torso first, the limbs in the frame
it shows, a shape search to start and recover), then gap-filled as above; points it labels as
no marker are left out, and counted in the report.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import torch

from torch_gpdm.tracking import label_body_frame

from .body_prior import load_body_frame_prior, marker_spacing
from .marker_tracking import FILLED, FLAGS, MISSING, OBSERVED, RELABELLED, TrackedMarkers

log = logging.getLogger("torch_gpdm.track")

__all__ = ["GATE_SPACINGS", "fill_gaps_body_frame", "label_points_body_frame", "limb_templates", "track_body_frame"]

#: the labeller's default gate, in median spacings between neighbouring points (the smaller of the
#: points being labelled and the training markers): a point farther than half that from a marker's
#: prediction could as well be its neighbour, or a marker the prior does not model
GATE_SPACINGS = 0.5
#: limb templates kept for the labeller's start search (evenly spaced training frames)
_TEMPLATES = 300


def limb_templates(model, limbs: int) -> np.ndarray:
    """``(S, L, 3)`` a body-frame GPDM's training frames' limb coordinates (evenly spaced frames):
    the labeller's start-search shapes."""
    data = (model.Y + model.mean).detach().cpu().numpy()[:, :3 * limbs].reshape(-1, limbs, 3)
    return data[::max(1, len(data) // _TEMPLATES)]


def label_points_body_frame(points, prior, entry: dict, *, gate: float | None = None, templates=None):
    """Label unlabelled ``points (T, K, 3)`` (NaN: none) as the prior's layout markers:
    ``(labels, labelled (T, M, 3), gate)`` (:class:`torch_gpdm.tracking.BodyFrameLabels`), with
    ``gate`` (default :data:`GATE_SPACINGS` times the median nearest-neighbour spacing of the points,
    or of the training markers where that is smaller).
    ``prior``: any body-frame predictor; ``templates``: its start-search shapes (default
    :func:`limb_templates` of ``prior.model``, the GPDM's training frames).

    Raises:
        ValueError: ``points`` not ``(T, K, 3)``, a non-positive gate, no frame shows 3 or more points.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (T, K, 3), got shape {points.shape}")
    if not (np.isfinite(points).all(-1).sum(-1) >= 3).any():
        raise ValueError("no frame shows 3 or more points: nothing to label")
    if gate is None:
        gate = GATE_SPACINGS * min(float(entry["spacing"]), marker_spacing(points))
    if templates is None:
        templates = limb_templates(prior.model, len(prior.limbs))
    labels = label_body_frame(points, prior, torso_shape=np.asarray(entry["torso_shape"]), templates=templates,
                              gate=gate)
    return labels, labels.labelled(points), gate


def fill_gaps_body_frame(positions: np.ndarray, prior) -> tuple[np.ndarray, np.ndarray]:
    """The layout markers' gaps filled (module docstring): ``(filled (T, M, 3), by_pca (T, M))``,
    ``by_pca`` marking the torso values PCA filled (the rest of the new values are the prior's)."""
    from capture.gapfill import pca_fill

    positions = np.asarray(positions, dtype=np.float64)
    out = positions.copy()
    seen = np.isfinite(positions).all(-1)
    by_pca = np.zeros(seen.shape, dtype=bool)
    torso = prior.torso
    # the torso's own PCA (its three markers move almost rigidly): with the limbs in it, their
    # larger motion blurs the fill, and a torso marker off by a millimetre turns a wingtip in the
    # body frame by far more
    rows = seen[:, torso].sum(1) >= 2
    if (~seen[:, torso]).any() and rows.any():
        try:
            pca = pca_fill(positions[rows][:, torso])
        except ValueError as error:  # too few complete frames: the torso keeps its gaps
            log.warning("torso gaps not filled: %s", error)
        else:
            hole = ~seen[rows][:, torso]
            block = out[rows]
            block[:, torso] = np.where(hole[..., None], pca, block[:, torso])
            out[rows] = block
            by_pca[np.ix_(rows, torso)] = hole
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the model's jitter notes, per frame
        out = prior.fill(torch.as_tensor(out), filled_frames=torch.as_tensor(by_pca.any(1))).cpu().numpy()
    return out, by_pca


def _fill_unmodelled(positions: np.ndarray, columns: list[int]) -> np.ndarray:
    """``positions (T, M, 3)`` with the gaps of markers not in ``columns`` filled by PCA of the
    whole trial, where it can be (else a copy)."""
    from capture.gapfill import pca_fill

    others = [m for m in range(positions.shape[1]) if m not in columns]
    if not others or np.isfinite(positions[:, others]).all():
        return positions.copy()
    try:
        filled = pca_fill(positions)
    except ValueError as error:
        log.warning("gaps of the markers the prior does not model left as they are: %s", error)
        return positions.copy()
    out = positions.copy()
    out[:, others] = filled[:, others]
    return out


def track_body_frame(markers, source, *, unlabeled: bool = False, gate: float | None = None,
                     window: int = 5) -> TrackedMarkers:
    """Label and gap-fill :class:`capture.files.MarkerTrajectories` ``markers`` (the prior's
    length unit) with the body-frame prior at ``source`` (checkpoint path or loaded model; module
    docstring).

    Raises:
        FileNotFoundError, ValueError: see :func:`load_body_frame_prior`; labelled input without
            the prior's torso markers; no frame shows 3 or more points.
    """
    prior, layout, entry = load_body_frame_prior(source, window=window)
    positions = np.asarray(markers.points, dtype=np.float64)
    summary = {"prior_kind": "body_frame", "prior_markers": layout, "prior_step": entry.get("step")}
    if unlabeled:
        labels, labelled, gate = label_points_body_frame(positions, prior, entry, gate=gate)
        filled, by_pca = fill_gaps_body_frame(labelled, prior)
        column = {name: k for k, name in enumerate(markers.names)}
        own = np.array([column.get(name, -2) for name in layout])
        given = labels.point_of_marker >= 0
        flags = np.where(given, np.where(labels.point_of_marker == own[None], OBSERVED, RELABELLED),
                         np.where(np.isfinite(filled).all(-1), FILLED, MISSING))
        names, out = list(layout), filled
        visible = np.isfinite(positions).all(-1)
        summary.update(mode="unlabeled", gate=round(gate, 4), searched_frames=int(labels.searched.sum()),
                       points_unlabelled=int((visible & (labels.marker_of_point < 0)).sum()),
                       points=int(visible.sum()), torso_filled_by_pca=int(by_pca.sum()))
    else:
        missing = [name for name in layout[:3] if name not in markers.names]
        if missing:
            raise ValueError(f"{markers.source}: the prior's body frame needs the torso marker(s) "
                             f"{', '.join(missing)}, which the file lacks (it has {', '.join(markers.names[:8])}...)")
        columns = {name: markers.names.index(name) for name in layout if name in markers.names}
        ours = np.full((positions.shape[0], len(layout), 3), np.nan)
        for k, name in enumerate(layout):
            if name in columns:
                ours[:, k] = positions[:, columns[name]]
        filled, by_pca = fill_gaps_body_frame(ours, prior)
        out = _fill_unmodelled(positions, list(columns.values()))
        for k, name in enumerate(layout):
            if name in columns:
                out[:, columns[name]] = filled[:, k]
        names = list(markers.names)
        flags = np.where(np.isfinite(positions).all(-1), OBSERVED, np.where(np.isfinite(out).all(-1), FILLED, MISSING))
        summary.update(mode="labelled", modelled_markers=list(columns), torso_filled_by_pca=int(by_pca.sum()),
                       unmodelled_filled_by_pca=int(((flags == FILLED).sum(0)[[m for m in range(len(names))
                                                                              if m not in columns.values()]]).sum()))
    counts = {name: int((flags == code).sum()) for code, name in enumerate(FLAGS)}
    summary.update(frames=int(positions.shape[0]), markers=len(names), values=counts)
    log.info("tracked %d frames with a body-frame prior: %s", positions.shape[0],
             ", ".join(f"{v} {k}" for k, v in counts.items()))
    return TrackedMarkers(names, out, flags, summary)
