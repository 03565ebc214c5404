"""Automatic correspondence: unlabeled detections -> markers, with the tracker's predictions.

Each predicted observation (mean and covariance, :class:`~.tracking_state.TrackResult`) gates the
detections (squared Mahalanobis distance at most the gate); the one-to-one assignment minimising
the summed distance over gated pairs is the Hungarian solution (``scipy.optimize``). What stays
ambiguous is reported: markers whose gate holds more than one detection, and detections inside
more than one gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

__all__ = ["Assignment", "assign_detections"]

#: cost of a pair outside the gate: never chosen over any gated pair set
_OUTSIDE = 1e12


@dataclass
class Assignment:
    """Detections paired with predicted observations.

    Attributes:
        detection_of: ``(K,)`` index of the detection given to each observation, ``-1``: none.
        distance: ``(K,)`` squared Mahalanobis distance of that pair (NaN where none).
        unassigned: detections given to no observation (clutter, or markers not predicted).
        ambiguous_markers: observations whose gate held more than one detection.
        ambiguous_detections: detections inside more than one gate.
    """

    detection_of: np.ndarray
    distance: np.ndarray
    unassigned: list[int]
    ambiguous_markers: list[int]
    ambiguous_detections: list[int]


def assign_detections(mean: torch.Tensor, cov: torch.Tensor, detections, gate: float) -> Assignment:
    """Assign ``detections (N, d)`` to predicted observations ``mean (K, d)``, ``cov (K, d, d)``."""
    detections = torch.as_tensor(detections, dtype=mean.dtype, device=mean.device)
    if detections.ndim != 2 or detections.shape[-1] != mean.shape[-1]:
        raise ValueError(f"detections must have shape (N, {mean.shape[-1]}), got {tuple(detections.shape)}")
    if not torch.isfinite(detections).all():
        raise ValueError("detections hold NaN or inf: pass only the detections that exist")
    k = mean.shape[0]
    if detections.shape[0] == 0:
        return Assignment(np.full(k, -1), np.full(k, np.nan), [], [], [])
    diff = detections[:, None, :] - mean[None]  # (N, K, d)
    factor = torch.linalg.cholesky(cov)
    solved = torch.linalg.solve_triangular(factor.expand(diff.shape[0], -1, -1, -1), diff[..., None], upper=False)
    distance = (solved.squeeze(-1) ** 2).sum(-1).T.cpu().numpy()  # (K, N)
    inside = distance <= gate
    rows, cols = linear_sum_assignment(np.where(inside, distance, _OUTSIDE))
    detection_of = np.full(k, -1)
    paired = np.full(k, np.nan)
    for r, c in zip(rows, cols):
        if inside[r, c]:
            detection_of[r] = c
            paired[r] = distance[r, c]
    used = set(detection_of[detection_of >= 0].tolist())
    return Assignment(
        detection_of=detection_of, distance=paired,
        unassigned=[n for n in range(detections.shape[0]) if n not in used],
        ambiguous_markers=np.nonzero(inside.sum(1) > 1)[0].tolist(),
        ambiguous_detections=np.nonzero(inside.sum(0) > 1)[0].tolist(),
    )
