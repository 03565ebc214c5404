"""Unlabelled points labelled frame by frame with a body-frame predictor
(:class:`~torch_gpdm.tracking.body_frame.BodyFramePredictor`).

Each frame ``t``, in three steps:

1. **Torso first.** With the torso labelled in the two frames before, the predictor's one-step
   prediction (from the labelled history) gives the torso's three markers; the frame's points are
   assigned to them one-to-one (Hungarian), each pair within ``gate``, and the triple is kept only
   if its side lengths match the torso's shape (within ``gate``, summed over the three sides): the
   torso is rigid, and a wrong torso label would move the body frame and every limb with it.
2. **Limbs in the seen frame.** The limbs' predicted body-frame coordinates are placed with the
   body frame the labelled torso shows at ``t`` (not the predicted one: the frame's own motion
   error drops out), then assigned one-to-one to the remaining points within ``gate``.
3. **Start and recovery.** Where the torso was not labelled in both frames before (the first
   frames, or after it was lost), the frame is labelled by a shape search instead: every triple
   of points whose side lengths match the torso's shape sets a candidate body frame, the other
   points in it are matched (Hungarian, distances capped at ``gate``) to each template limb shape
   (e.g. the training frames' body-frame coordinates), and the best-matching triple and template
   give the labels, pairs within ``gate``. A triple is trusted only if at least half of the
   other points (and at least two) match limbs of its template: three points that merely happen
   to have the torso's side lengths (the torso partly hidden) leave the frame unlabelled.

A pair beyond the gate is left unlabelled: the labeller would rather leave a marker out than
name the wrong one, and the next frame's prediction still has the marker's model value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .body_frame import BodyFramePredictor, body_frames

__all__ = ["BodyFrameLabels", "label_body_frame"]

#: torso triples kept for the start search (the best-matching side lengths first)
_CANDIDATES = 12


@dataclass
class BodyFrameLabels:
    """Labels of ``points (T, K, 3)`` as the ``M`` markers of a body-frame predictor's layout.

    Attributes:
        marker_of_point: ``(T, K)`` the marker each point was labelled as, -1: none.
        point_of_marker: ``(T, M)`` the point labelled as each marker, -1: none.
        searched: ``(T,)`` frames labelled by the shape search (start and recovery).
    """

    marker_of_point: np.ndarray
    point_of_marker: np.ndarray
    searched: np.ndarray

    def labelled(self, points) -> np.ndarray:
        """``(T, M, 3)`` the points in marker order (NaN where a marker got no point)."""
        points = np.asarray(points, dtype=np.float64)
        out = np.full(self.point_of_marker.shape + (3,), np.nan)
        frames, markers = np.nonzero(self.point_of_marker >= 0)
        out[frames, markers] = points[frames, self.point_of_marker[frames, markers]]
        return out


def label_body_frame(points, predictor: BodyFramePredictor, *, torso_shape, templates, gate: float,
                     history: int | None = None) -> BodyFrameLabels:
    """Label ``points (T, K, 3)`` (NaN rows: no point) as the predictor's markers (module docstring).

    Args:
        points: each frame's unlabelled points, any order.
        predictor: the body-frame predictor; its markers are ``M = max(torso + limbs) + 1``.
        torso_shape: ``(3, 3)`` the torso markers in their own body frame (the torso's shape).
        templates: ``(S, L, 3)`` limb shapes in the body frame (limbs in the predictor's order) for
            the start search; NaN entries are skipped.
        gate: the largest point-to-prediction distance labelled (data units).
        history: labelled frames handed to the predictor (default: its ``window``, at least 2).

    Raises:
        ValueError: ``points`` not ``(T, K, 3)``, a non-positive gate, templates of the wrong shape.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (T, K, 3), got shape {points.shape}")
    if not gate > 0:
        raise ValueError(f"gate must be a positive distance, got {gate!r}")
    torso, limbs = predictor.torso, predictor.limbs
    templates = np.asarray(templates, dtype=np.float64)
    if templates.ndim != 3 or templates.shape[1:] != (len(limbs), 3):
        raise ValueError(f"templates must be (S, {len(limbs)}, 3) limb shapes, got shape {templates.shape}")
    sides = _sides(np.asarray(torso_shape, dtype=np.float64))
    history = max(2, int(history if history is not None else getattr(predictor, "window", 2)))
    frames, count = points.shape[:2]
    markers = max(torso + limbs) + 1
    placed = np.full((frames, markers, 3), np.nan)
    point_of = np.full((frames, markers), -1)
    searched = np.zeros(frames, dtype=bool)
    for t in range(frames):
        seen = np.flatnonzero(np.isfinite(points[t]).all(-1))
        if seen.size < 3:
            continue
        if t >= 2 and (point_of[t - 2:t][:, torso] >= 0).all():
            labels = _predicted_labels(points[t], seen, placed[max(0, t - history):t], predictor, sides, gate)
        else:
            labels = None
        if labels is None:
            labels = _searched_labels(points[t], seen, torso, limbs, sides, templates, gate)
            searched[t] = True
        for marker, point in labels.items():
            point_of[t, marker] = point
            placed[t, marker] = points[t, point]
    marker_of = np.full((frames, count), -1)
    rows, columns = np.nonzero(point_of >= 0)
    marker_of[rows, point_of[rows, columns]] = columns
    return BodyFrameLabels(marker_of, point_of, searched)


def _sides(torso: np.ndarray) -> np.ndarray:
    """``(..., 3)`` side lengths 0-1, 0-2, 1-2 of torso triples ``(..., 3, 3)``."""
    return np.stack([np.linalg.norm(torso[..., a, :] - torso[..., b, :], axis=-1) for a, b in ((0, 1), (0, 2), (1, 2))],
                    -1)


def _assign(predicted: np.ndarray, candidates: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """One-to-one pairs ``(row of predicted, row of candidates)`` within ``gate`` (Hungarian on
    distances capped at the gate, so a far pair never displaces a near one)."""
    have = np.flatnonzero(np.isfinite(predicted).all(-1))
    if have.size == 0 or candidates.shape[0] == 0:
        return []
    cost = np.linalg.norm(predicted[have][:, None] - candidates[None], axis=-1)
    rows, cols = linear_sum_assignment(np.minimum(cost, gate))
    return [(int(have[r]), int(c)) for r, c in zip(rows, cols) if cost[r, c] < gate]


def _predicted_labels(frame: np.ndarray, seen: np.ndarray, placed: np.ndarray, predictor, sides, gate):
    """Steps 1-2 of the module docstring: ``{marker: point}``, or None when the torso does not
    match."""
    torso, limbs = predictor.torso, predictor.limbs
    window = np.concatenate([placed, np.full_like(placed[:1], np.nan)])
    predicted = predictor.predict(torch.as_tensor(window), frames=[len(window) - 1])[-1].numpy()
    if not np.isfinite(predicted[torso]).all():
        return None
    pairs = _assign(predicted[torso], frame[seen], gate)
    if len(pairs) < 3:
        return None
    torso_points = [int(seen[c]) for _, c in sorted(pairs)]
    if np.abs(_sides(frame[torso_points]) - sides).sum() > gate:
        return None
    labels = dict(zip(torso, torso_points))
    # the limbs' predicted body-frame coordinates, placed in the frame the labelled torso shows
    predicted_rotation, predicted_origin = (x.numpy() for x in body_frames(torch.as_tensor(predicted[torso])))
    rotation, origin = (x.numpy() for x in body_frames(torch.as_tensor(frame[torso_points])))
    if not (np.isfinite(predicted_rotation).all() and np.isfinite(rotation).all()):
        return None
    local = (predicted[limbs] - predicted_origin) @ predicted_rotation
    rest = np.array([p for p in seen if p not in torso_points], dtype=int)
    for row, column in _assign(local @ rotation.T + origin, frame[rest], gate):
        labels[limbs[row]] = int(rest[column])
    return labels


def _searched_labels(frame: np.ndarray, seen: np.ndarray, torso, limbs, sides, templates, gate) -> dict[int, int]:
    """Step 3 of the module docstring: ``{marker: point}`` (empty when no triple matches)."""
    visible = frame[seen]
    distance = np.linalg.norm(visible[:, None] - visible[None], axis=-1)
    k = np.arange(len(seen))
    i, j, m = np.meshgrid(k, k, k, indexing="ij")
    distinct = (i != j) & (i != m) & (j != m)
    mismatch = (np.abs(distance[i, j] - sides[0]) + np.abs(distance[i, m] - sides[1])
                + np.abs(distance[j, m] - sides[2]))
    mismatch = np.where(distinct, mismatch, np.inf)
    order = np.argsort(mismatch, axis=None)[:_CANDIDATES]
    best, labels = np.inf, {}
    for flat in order:
        if not mismatch.flat[flat] <= gate:
            break
        triple = [int(x[np.unravel_index(flat, mismatch.shape)]) for x in (i, j, m)]
        rotation, origin = (x.numpy() for x in body_frames(torch.as_tensor(visible[triple])))
        if not np.isfinite(rotation).all():
            continue
        rest = np.array([p for p in range(len(seen)) if p not in triple], dtype=int)
        local = (visible[rest] - origin) @ rotation
        cost, pairs = _best_template(local, templates, gate)
        cost += mismatch.flat[flat]
        if len(pairs) >= max(2, min(len(limbs), len(rest)) / 2) and cost < best:
            best = cost
            labels = {marker: int(seen[p]) for marker, p in zip(torso, triple)}
            labels.update({limbs[row]: int(seen[rest[column]]) for row, column in pairs})
    return labels


def _best_template(local: np.ndarray, templates: np.ndarray, gate: float) -> tuple[float, list[tuple[int, int]]]:
    """The template limb shape that the body-frame points ``local (P, 3)`` match best: its capped
    assignment cost (an unmatched limb costs the gate) and pairs ``(limb, point)`` within the gate."""
    if local.shape[0] == 0:
        return gate * templates.shape[1], []
    cost = np.linalg.norm(templates[:, :, None] - local[None, None], axis=-1)  # (S, L, P)
    cost = np.where(np.isfinite(cost), np.minimum(cost, gate), gate)
    # the templates nearest by a cheap bound (each limb's nearest point), then the exact assignment
    bound = cost.min(2).sum(1)
    best, pairs = np.inf, []
    for s in np.argsort(bound)[:16]:
        rows, cols = linear_sum_assignment(cost[s])
        total = cost[s][rows, cols].sum() + gate * (templates.shape[1] - len(rows))
        if total < best:
            best, pairs = total, [(int(r), int(c)) for r, c in zip(rows, cols) if cost[s][r, c] < gate]
    return float(best), pairs
