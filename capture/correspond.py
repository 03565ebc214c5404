"""Marker correspondence across views: automatic matching of one frame's detections.

``match_frame`` takes every camera's unlabelled 2-D detections of one synchronized frame and finds
the 3-D points that explain them:

1. every pair of detections in two cameras that lies within ``epipolar_px`` of the other's epipolar
   line is a candidate; it is triangulated (it must lie in front of both cameras);
2. the candidate is projected into the other cameras and picks up, in each, the nearest detection
   within ``reprojection_px``; it is triangulated again from all its views, and views that still
   reproject worse than ``reprojection_px`` are dropped (worst first);
3. candidates are accepted greedily, most views first, then smallest error; a detection already
   taken is not used again, so a blob that holds two touching markers (a merged blob) serves the
   first point and the second point is triangulated from its remaining views, if it has two. With
   the detector's ``merged`` flags, a flagged blob (its centroid lies between the markers) is left
   out of any point that has ``min_views`` other views, and so stays free for one that needs it;
4. if detections that some candidate explains are left over, the greedy pass is rerun with each
   leading candidate forced first, and the selection explaining the most detections (then with the
   smallest total error) wins.

A point is *ambiguous* when a rejected candidate with as many views, sharing one of its
detections, fits almost as well (within ``ambiguity_ratio`` of its error): typically two markers on
one epipolar line seen by only two cameras. Ambiguous points are kept and flagged.

Hand labels (``labels.read_labels``) bypass all this; ``tracks.link_tracks`` names the matched points
over time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cameras import CameraRig
from .distortion import distort
from .triangulate import triangulate_normalized

__all__ = ["FrameMatches", "epipolar_distances", "match_frame"]


@dataclass
class FrameMatches:
    """Points found in one frame.

    Attributes:
        points: ``(P, 3)`` world points.
        views: ``(C, P)`` index of the detection each camera contributed, ``-1`` if none.
        errors: ``(C, P)`` reprojection error (px) of the contributed detections, NaN elsewhere.
        ambiguous: ``(P,)`` whether a competing match fitted almost as well.
        unmatched: ``{camera index: detection indices}`` used by no point.
    """

    points: np.ndarray
    views: np.ndarray
    errors: np.ndarray
    ambiguous: np.ndarray
    unmatched: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


def _skew(v) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def epipolar_distances(rig: CameraRig, a: int, b: int, norm_a, norm_b) -> np.ndarray:
    """``(n_a, n_b)`` symmetric epipolar distance in pixels between undistorted normalised
    coordinates ``norm_a`` ``(n_a, 2)`` of camera ``a`` and ``norm_b`` ``(n_b, 2)`` of camera ``b``
    (each direction's point-to-line distance scaled by that camera's focal length, then averaged)."""
    ca, cb = rig[a], rig[b]
    R = cb.rotation @ ca.rotation.T
    t = cb.translation - R @ ca.translation
    E = _skew(t) @ R  # x_b^T E x_a = 0
    ha = np.hstack([norm_a, np.ones((len(norm_a), 1))])
    hb = np.hstack([norm_b, np.ones((len(norm_b), 1))])
    lines_b = ha @ E.T  # (n_a, 3): epipolar lines in b
    lines_a = hb @ E  # (n_b, 3): epipolar lines in a
    algebraic = hb @ E @ ha.T  # (n_b, n_a)
    d_b = np.abs(algebraic.T) / np.linalg.norm(lines_b[:, :2], axis=1, keepdims=True)
    d_a = np.abs(algebraic.T) / np.linalg.norm(lines_a[:, :2], axis=1)[None, :]
    focal_a = 0.5 * (ca.matrix[0, 0] + ca.matrix[1, 1])
    focal_b = 0.5 * (cb.matrix[0, 0] + cb.matrix[1, 1])
    return 0.5 * (d_a * focal_a + d_b * focal_b)


class _Solver:
    """Triangulation and reprojection of candidate view sets of one frame."""

    def __init__(self, rig: CameraRig, pixels: list[np.ndarray]):
        self.rig = rig
        self.pixels = pixels
        self.normalized = [cam.normalize(p) if len(p) else p.reshape(0, 2) for cam, p in zip(rig, pixels)]
        self.extrinsics = np.stack([cam.extrinsic for cam in rig])
        self.matrices = np.stack([cam.matrix for cam in rig])
        self.distortions = np.stack([cam.distortions for cam in rig])

    def project_all(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(C, N, 2)`` pixels of points ``(N, 3)`` (or ``(C, 2)`` of one ``(3,)``) in every camera
        (the OpenCV model, vectorised over cameras and points) and ``(C, N)`` depths."""
        X = np.asarray(X, dtype=np.float64)
        single = X.ndim == 1
        X = X.reshape(-1, 3)
        cam = np.einsum("cij,nj->cni", self.extrinsics[:, :, :3], X) + self.extrinsics[:, None, :, 3]
        z = cam[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            x, y = cam[..., 0] / z, cam[..., 1] / z
        k1, k2, p1, p2, k3 = (d[:, None] for d in self.distortions.T)
        xd, yd = distort(x, y, k1, k2, p1, p2, k3)
        K = self.matrices[:, None]
        u = K[..., 0, 0] * xd + K[..., 0, 1] * yd + K[..., 0, 2]
        v = K[..., 1, 1] * yd + K[..., 1, 2]
        out = np.stack([u, v], axis=-1)
        return (out[:, 0], z[:, 0]) if single else (out, z)

    def seeds(self, a: int, b: int, ii, jj, reprojection_px: float, min_views: int):
        """Candidates grown from detection pairs ``(ii[n] in camera a, jj[n] in camera b)`` at once:
        triangulate, pick up each other camera's nearest detection within ``reprojection_px``, then
        drop the worst view while one exceeds it. Returns ``(C, N)`` chosen detections (-1: none),
        ``(C, N)`` errors, ``(N, 3)`` points and ``(N,)`` validity."""
        C, N = len(self.rig), len(ii)
        choice = np.full((C, N), -1, dtype=np.int64)
        choice[a], choice[b] = ii, jj
        X = triangulate_normalized(np.stack([self.normalized[a][ii], self.normalized[b][jj]]), self.extrinsics[[a, b]])
        projected, depth = self.project_all(X)
        ok = np.isfinite(X).all(axis=1) & (depth[a] > 0) & (depth[b] > 0)
        for c in range(C):
            if c in (a, b) or not len(self.pixels[c]):
                continue
            d = np.linalg.norm(projected[c][:, None] - self.pixels[c][None], axis=-1)  # (N, n_c)
            k = np.argmin(d, axis=1)
            near = (d[np.arange(N), k] < reprojection_px) & (depth[c] > 0)
            choice[c, near] = k[near]
        for _ in range(C):
            used = choice >= 0
            norm = np.full((C, N, 2), np.nan)
            pix = np.full((C, N, 2), np.nan)
            for c in range(C):
                if used[c].any():
                    norm[c, used[c]] = self.normalized[c][choice[c, used[c]]]
                    pix[c, used[c]] = self.pixels[c][choice[c, used[c]]]
            X = triangulate_normalized(norm, self.extrinsics)
            projected, depth = self.project_all(X)
            errors = np.where(used, np.linalg.norm(projected - pix, axis=-1), np.nan)
            worst = np.where(used, errors, -np.inf)
            drop = (worst.max(axis=0) > reprojection_px) & (used.sum(axis=0) > min_views)
            if not drop.any():
                break
            choice[worst.argmax(axis=0)[drop], np.flatnonzero(drop)] = -1
        used = choice >= 0
        ok &= np.isfinite(X).all(axis=1) & (np.where(used, errors, -np.inf).max(axis=0) <= reprojection_px)
        ok &= np.where(used, depth > 0, True).all(axis=0)
        return choice, errors, X, ok

    def solve(self, views: dict[int, int]) -> tuple[np.ndarray, dict[int, float], np.ndarray, np.ndarray]:
        """The point seen in ``views`` ``{camera: detection}``, its errors per view, and its
        projection ``(C, 2)`` and depth ``(C,)`` in every camera."""
        cams = sorted(views)
        norm = np.stack([self.normalized[c][views[c]] for c in cams])[:, None, :]
        X = triangulate_normalized(norm, self.extrinsics[cams])[0]
        projected, depth = self.project_all(X)
        errors = {c: float(np.linalg.norm(projected[c] - self.pixels[c][views[c]])) for c in cams}
        return X, errors, projected, depth


def _as_pixels(detections, n_cameras: int) -> list[np.ndarray]:
    if len(detections) != n_cameras:
        raise ValueError(f"need detections for all {n_cameras} cameras, got {len(detections)}")
    out = []
    for c, points in enumerate(detections):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2) if len(points) else np.zeros((0, 2))
        if not np.isfinite(points).all():
            raise ValueError(f"camera {c}: detections must be finite (drop missing points, do not pass NaN)")
        out.append(points)
    return out


_MAX_RESTARTS = 24


def _greedy(ranked, solver: _Solver, min_views: int, reprojection_px: float, merged=None):
    """Accept candidates in order; a detection already taken is not used again. A detection flagged
    merged (its centroid lies between touching markers) is left out of a point that has
    ``min_views`` other views, and then stays free for a point that needs it."""
    taken: set[tuple[int, int]] = set()
    accepted = []
    for views, X, errors in ranked:
        free = {c: k for c, k in views.items() if (c, k) not in taken}
        if merged is not None:
            clean = {c: k for c, k in free.items() if not merged[c][k]}
            if min_views <= len(clean) < len(free):
                free = clean
        if len(free) < min_views:
            continue
        if len(free) < len(views):
            X, errors, _, _ = solver.solve(free)
            if max(errors.values()) > reprojection_px:
                continue
        accepted.append((free, X, errors, views))
        taken.update(free.items())
    return accepted, taken


def _total_error(accepted) -> float:
    return float(sum(sum(errors.values()) for _, _, errors, _ in accepted))


def match_frame(rig: CameraRig, detections, *, merged=None, epipolar_px: float = 3.0, reprojection_px: float = 3.0,
                min_views: int = 2, ambiguity_ratio: float = 1.5) -> FrameMatches:
    """Match one frame's detections across the cameras of ``rig``.

    Args:
        rig: the ``C`` calibrated cameras.
        detections: ``C`` arrays ``(n_c, 2)`` of distorted pixels (``n_c`` may be 0), in rig order.
        merged: optional ``C`` arrays ``(n_c,)``: the detector's flag for blobs that hold (or were
            split from) touching markers; such a detection may serve two points and is left out
            of a point that has ``min_views`` other views.
        epipolar_px: largest symmetric epipolar distance of a candidate pair (px).
        reprojection_px: largest reprojection error of a view a point keeps (px).
        min_views: fewest views a point needs (>= 2).
        ambiguity_ratio: a rival with as many views and an error below this times the point's
            (plus half a pixel) makes the point ambiguous.
    Returns:
        ``FrameMatches`` (see the module docstring).
    """
    if min_views < 2:
        raise ValueError(f"min_views must be >= 2, got {min_views}")
    if not (epipolar_px > 0 and reprojection_px > 0):
        raise ValueError(f"epipolar_px and reprojection_px must be > 0, got {epipolar_px}, {reprojection_px}")
    C = len(rig)
    pixels = _as_pixels(detections, C)
    solver = _Solver(rig, pixels)
    candidates: dict[frozenset, tuple[dict, np.ndarray, dict]] = {}
    covered: set[tuple[tuple[int, int], tuple[int, int]]] = set()  # seed pairs a candidate already holds
    for a in range(C):
        for b in range(a + 1, C):
            if not len(pixels[a]) or not len(pixels[b]):
                continue
            close = np.argwhere(epipolar_distances(rig, a, b, solver.normalized[a], solver.normalized[b]) < epipolar_px)
            close = [(int(i), int(j)) for i, j in close if ((a, int(i)), (b, int(j))) not in covered]
            if not close:
                continue
            ii, jj = (np.array(v, dtype=np.int64) for v in zip(*close))
            choice, errors, X, ok = solver.seeds(a, b, ii, jj, reprojection_px, min_views)
            for n in np.flatnonzero(ok):
                views = {c: int(choice[c, n]) for c in np.flatnonzero(choice[:, n] >= 0)}
                key = frozenset(views.items())
                if key not in candidates:
                    candidates[key] = (views, X[n], {c: float(errors[c, n]) for c in views})
                    items = sorted(views.items())
                    covered.update((p, q) for m, p in enumerate(items) for q in items[m + 1:])
    ranked = sorted(candidates.values(), key=lambda v: (-len(v[0]), float(np.mean(list(v[2].values())))))
    if merged is not None:
        merged = [np.asarray(m, dtype=bool).reshape(-1) for m in merged]
        if [len(m) for m in merged] != [len(p) for p in pixels]:
            raise ValueError(f"merged flags {[len(m) for m in merged]} do not match the detections "
                             f"{[len(p) for p in pixels]}")
    accepted, taken = _greedy(ranked, solver, min_views, reprojection_px, merged)
    explainable = set().union(*(v[0].items() for v in ranked)) if ranked else set()
    if merged is not None:
        explainable = {(c, k) for c, k in explainable if not merged[c][k]}
    if explainable - taken:
        # Some detections that a candidate explains were left over: an early wrong pick (two merged
        # views and two opposite cameras fit a wrong pairing too) can block two right ones. Try
        # each leading candidate first and keep the choice that explains the most detections.
        best = (len(taken), -_total_error(accepted))
        for first in ranked[1:_MAX_RESTARTS]:
            trial, trial_taken = _greedy([first] + [v for v in ranked if v is not first], solver, min_views,
                                         reprojection_px, merged)
            score = (len(trial_taken), -_total_error(trial))
            if score > best:
                best, accepted, taken = score, trial, trial_taken
    P = len(accepted)
    points = np.full((P, 3), np.nan)
    view_index = np.full((C, P), -1, dtype=np.int64)
    view_errors = np.full((C, P), np.nan)
    ambiguous = np.zeros(P, dtype=bool)
    chosen = {id(original) for *_, original in accepted}
    for p, (free, X, errors, original) in enumerate(accepted):
        points[p] = X
        for c, k in free.items():
            view_index[c, p] = k
            view_errors[c, p] = errors[c]
        own = float(np.mean(list(errors.values())))
        mine = set(original.items())
        for views, _, rival_errors in ranked:
            if id(views) in chosen or len(views) < len(original) or not (mine & set(views.items())):
                continue
            if set(views.items()) <= mine:
                continue
            if float(np.mean(list(rival_errors.values()))) < ambiguity_ratio * own + 0.5:
                ambiguous[p] = True
                break
    unmatched = {c: sorted(set(range(len(pixels[c]))) - {k for (cc, k) in taken if cc == c}) for c in range(C)}
    return FrameMatches(points, view_index, view_errors, ambiguous, unmatched)
