"""Labelling a frame of unlabeled 3-D points with the motion prior's poses, before any track exists.

The tracker labels each frame's points with its own prediction (:mod:`.assignment`); the
first frame has none. Here the body's marker points (the measurement's ``local``) at the prior's
training latents are the candidate shapes; each is started from a spread of orientations (the 60
icosahedral and 24 octahedral rotations, no two more than about 45 degrees from some start) at the
points' centroid and pulled in by robust ICP: nearest-point pairs, a weighted rigid fit (Kabsch), and a pair
weight ``1 / (1 + (d / s)^2)^2`` whose scale ``s`` shrinks from the shape's size to the
``truncation`` distance, so clutter and missing markers lose their pull. The best placements
are then scored with one-to-one (Hungarian) pairs and a truncated squared distance; the winner's
pairs within ``truncation`` label the points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from .measurement import weighted_rigid

log = logging.getLogger(__name__)

__all__ = ["Located", "labels_cost", "locate_markers", "one_to_one_pairs", "relabel_near", "start_rotations"]


@dataclass
class Located:
    """The first frame's labels.

    Attributes:
        markers: ``(M, 3)`` the points labelled as each marker (NaN: none within ``truncation``).
        point_of: ``(M,)`` index into the given points for each marker, ``-1``: none.
        rms: rms distance of the labelled pairs after the rigid fit (data units).
        cost: the winning truncated cost; ``runner_up``: the best cost with other labels
            (``inf`` if every good placement agrees): close values mean an ambiguous start.
        truncation: the distance beyond which a point is not a marker's.
    """

    markers: torch.Tensor
    point_of: np.ndarray
    rms: float
    cost: float
    runner_up: float
    truncation: float

    @property
    def n_labelled(self) -> int:
        return int((self.point_of >= 0).sum())


def start_rotations(dtype=torch.float64, device=None) -> torch.Tensor:
    """``(84, 3, 3)``: the icosahedral (60) and octahedral (24) rotation groups."""
    matrices = np.concatenate([Rotation.create_group("I").as_matrix(), Rotation.create_group("O").as_matrix()])
    return torch.as_tensor(matrices, dtype=dtype, device=device)


def one_to_one_pairs(moved: np.ndarray, points: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """A point of ``points (N, 3)`` for each of ``moved (M, 3)`` while ICP pulls a shape in:
    its Hungarian partner under the cost ``min(d^2, cap^2)`` (one-to-one, so neighbours cannot
    crowd onto one point and lock in a wrong shift; the cap lets clutter and missing markers go
    unpaired), else its nearest point. Returns the rows ``(M,)`` and their distances ``(M,)``."""
    d2 = ((moved[:, None, :] - points[None]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(np.minimum(d2, cap**2))
    nearest = d2.argmin(-1)
    nearest[rows] = cols
    return nearest, np.sqrt(d2[np.arange(d2.shape[0]), nearest])


def _one_to_one(moved: np.ndarray, points: np.ndarray, truncation: float):
    """Hungarian pairs of ``moved (M, 3)`` with ``points (N, 3)``: ``point_of (M,)`` (-1 beyond
    ``truncation``) and the truncated cost ``sum min(d^2, truncation^2)`` over the markers."""
    d2 = ((moved[:, None, :] - points[None]) ** 2).sum(-1)
    capped = np.minimum(d2, truncation**2)
    rows, cols = linear_sum_assignment(capped)
    point_of = np.full(moved.shape[0], -1)
    inside = d2[rows, cols] < truncation**2
    point_of[rows[inside]] = cols[inside]
    cost = float(capped[rows, cols].sum() + truncation**2 * (moved.shape[0] - len(rows)))
    return point_of, cost


def locate_markers(shapes: torch.Tensor, points: torch.Tensor, *, truncation: float | None = None,
                   iterations: int = 20, refine: int = 12) -> Located:
    """Label ``points (N, 3)`` (finite, unlabeled, possibly with clutter and missing markers)
    with the candidate marker shapes ``shapes (K, M, 3)`` (the body's own frame).

    Args:
        truncation: distance beyond which a point is not a marker's; default a third of the
            median distance between a marker and its nearest neighbour in the first shape
            (the scale below which labels are unambiguous).
        iterations: ICP iterations per start; ``refine``: placements scored one-to-one.
    Raises:
        ValueError: fewer than 3 points, non-finite points, or a bad shape.
    """
    points = torch.as_tensor(points, dtype=shapes.dtype, device=shapes.device)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    if not torch.isfinite(points).all():
        raise ValueError("points hold NaN or inf: pass only the points that exist")
    if points.shape[0] < 3:
        raise ValueError(f"{points.shape[0]} point(s) in the first frame; labelling it needs at least 3 "
                         "(start at a later frame)")
    if shapes.ndim != 3 or shapes.shape[-1] != 3:
        raise ValueError(f"shapes must have shape (K, M, 3), got {tuple(shapes.shape)}")
    if truncation is None:
        gaps = torch.cdist(shapes[0], shapes[0]) + torch.diag(torch.full((shapes.shape[1],), float("inf"),
                                                                          dtype=shapes.dtype, device=shapes.device))
        truncation = float(gaps.min(-1).values.median()) / 3
    if not truncation > 0:
        raise ValueError(f"truncation must be positive, got {truncation!r}")
    rotations = start_rotations(shapes.dtype, shapes.device)
    k, g = shapes.shape[0], rotations.shape[0]
    source = shapes.repeat_interleave(g, 0)  # (K*G, M, 3)
    rotation = rotations.repeat(k, 1, 1)
    centroid = points.mean(0)
    translation = centroid - (rotation @ source.mean(1)[..., None]).squeeze(-1)
    size = float((shapes[0] - shapes[0].mean(0)).norm(dim=-1).max())
    scales = np.geomspace(max(size, truncation), truncation, iterations)
    for scale in scales:
        moved = source @ rotation.transpose(1, 2) + translation[:, None]
        distance, nearest = torch.cdist(moved, points.expand(moved.shape[0], -1, -1)).min(-1)  # (B, M)
        weight = 1.0 / (1.0 + (distance / scale) ** 2) ** 2
        rotation, translation = weighted_rigid(source, points[nearest], weight)
    moved = source @ rotation.transpose(1, 2) + translation[:, None]
    distance = torch.cdist(moved, points.expand(moved.shape[0], -1, -1)).min(-1).values
    rough = torch.minimum(distance**2, torch.tensor(truncation**2, dtype=distance.dtype)).sum(-1)
    best = torch.argsort(rough)[:refine].tolist()
    points_np = points.cpu().numpy()
    scored = []
    for b in best:
        point_of, _ = _one_to_one(moved[b].cpu().numpy(), points_np, truncation)
        use = torch.as_tensor(point_of >= 0, device=shapes.device)
        if int(use.sum()) >= 3:  # refit on the one-to-one pairs, then score them again
            target = points[torch.as_tensor(np.maximum(point_of, 0), device=shapes.device)]
            r, t = weighted_rigid(source[b:b + 1], target[None], use[None].to(shapes.dtype))
            placed = (source[b] @ r[0].T + t[0]).cpu().numpy()
        else:
            placed = moved[b].cpu().numpy()
        point_of, cost = _one_to_one(placed, points_np, truncation)
        scored.append((cost, point_of, placed))
    scored.sort(key=lambda item: item[0])
    cost, point_of, placed = scored[0]
    others = [c for c, labels, _ in scored[1:] if not np.array_equal(labels, point_of)]
    markers = torch.full(shapes.shape[1:], float("nan"), dtype=shapes.dtype, device=shapes.device)
    labelled = point_of >= 0
    markers[torch.as_tensor(labelled, device=shapes.device)] = points[torch.as_tensor(point_of[labelled],
                                                                                       device=shapes.device)]
    residual = placed[labelled] - points_np[point_of[labelled]]
    rms = float(np.sqrt((residual**2).sum(-1).mean())) if labelled.any() else float("nan")
    located = Located(markers, point_of, rms, cost, min(others, default=float("inf")), truncation)
    log.info("first frame: %d of %d markers labelled from %d points (rms %.3g, cost %.3g, runner-up %.3g)",
             located.n_labelled, shapes.shape[1], points.shape[0], rms, cost, located.runner_up)
    return located


def labels_cost(shapes: torch.Tensor, points: torch.Tensor, point_of: np.ndarray, truncation: float) -> torch.Tensor:
    """The truncated cost ``sum min(d^2, truncation^2)`` of labels ``point_of (M,)`` (-1: none,
    costing ``truncation^2``) for each of ``shapes (K, M, 3)`` rigidly fitted onto its labelled
    points of ``points (N, 3)``: how well each shape explains a labelling, whatever made it.
    Returns ``(K,)``."""
    labelled = torch.as_tensor(point_of >= 0, device=shapes.device)
    if int(labelled.sum()) < 3:
        return torch.full(shapes.shape[:1], truncation**2 * shapes.shape[1], dtype=shapes.dtype,
                          device=shapes.device)
    target = points[torch.as_tensor(np.maximum(point_of, 0), device=shapes.device)].expand_as(shapes)
    weight = labelled.to(shapes.dtype).expand(shapes.shape[:2])
    rotation, translation = weighted_rigid(shapes, target, weight)
    d2 = ((shapes @ rotation.transpose(1, 2) + translation[:, None] - target) ** 2).sum(-1)
    return torch.where(labelled, d2.clamp_max(truncation**2), torch.full_like(d2, truncation**2)).sum(-1)


def relabel_near(shapes: torch.Tensor, anchor: torch.Tensor, points: torch.Tensor, truncation: float,
                 iterations: int = 8) -> tuple[np.ndarray, float]:
    """Label ``points (N, 3)`` with the candidate shapes ``shapes (K, M, 3)`` placed where
    ``anchor (M, 3)`` (the predicted markers, in the same marker order) says the body is.

    Each shape starts at the rigid fit of its markers onto the anchor's, so the prediction's
    pose (which wing is which, where the head points) carries over and only the shape is
    chosen afresh; a robust one-to-one ICP (scale shrinking from three truncations to one)
    pulls it onto the points. Unlike :func:`locate_markers`, no orientation is tried that the
    prediction rules out: a mirror-symmetric body cannot swap sides. Returns the best shape's
    ``point_of (M,)`` (-1: none within ``truncation``) and its truncated cost
    (:func:`labels_cost`)."""
    k = shapes.shape[0]
    ones = torch.ones(shapes.shape[:2], dtype=shapes.dtype, device=shapes.device)
    rotation, translation = weighted_rigid(shapes, anchor.expand_as(shapes), ones)
    points_np = points.cpu().numpy()
    for scale in np.geomspace(3 * truncation, truncation, iterations):
        moved = (shapes @ rotation.transpose(1, 2) + translation[:, None]).cpu().numpy()
        pairs = [one_to_one_pairs(moved[b], points_np, 3 * scale) for b in range(k)]
        nearest = np.stack([rows for rows, _ in pairs])
        distance = np.stack([d for _, d in pairs])
        weight = torch.as_tensor(1.0 / (1.0 + (distance / scale) ** 2) ** 2, dtype=shapes.dtype,
                                 device=shapes.device)
        target = points[torch.as_tensor(nearest, device=shapes.device)]
        rotation, translation = weighted_rigid(shapes, target, weight)
    moved = (shapes @ rotation.transpose(1, 2) + translation[:, None]).cpu().numpy()
    best_cost, best_labels = float("inf"), np.full(shapes.shape[1], -1)
    for b in range(k):
        point_of, _ = _one_to_one(moved[b], points_np, truncation)
        cost = float(labels_cost(shapes[b:b + 1], points, point_of, truncation)[0])
        if cost < best_cost:
            best_cost, best_labels = cost, point_of
    return best_labels, best_cost
