"""N-view triangulation: linear DLT on undistorted coordinates, NaN-aware, with outlier rejection.

Observations are pixels ``(C, ..., 2)`` for the ``C`` cameras of a ``CameraRig``, NaN where a camera
did not see the point. A point seen by fewer than ``min_views`` cameras is NaN. With ``threshold``
set, a point whose worst reprojection error exceeds it loses the camera whose removal helps most
(leave-one-out), again and again while more than ``min_views`` remain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import CameraRig

__all__ = ["Triangulation", "reprojection_errors", "triangulate", "triangulate_normalized"]


def triangulate_normalized(normalized, extrinsics, weights=None) -> np.ndarray:
    """Linear (DLT) triangulation.

    Args:
        normalized: ``(C, N, 2)`` undistorted normalised coordinates, NaN where missing.
        extrinsics: ``(C, 3, 4)`` ``[R | t]`` of each camera.
        weights: optional ``(C, N)`` weights (0 drops a view).
    Returns:
        ``(N, 3)`` points; NaN where fewer than two views are available.
    """
    normalized = np.asarray(normalized, dtype=np.float64)
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    _C, N = normalized.shape[:2]
    valid = np.isfinite(normalized).all(axis=-1)
    w = valid.astype(np.float64) if weights is None else np.where(valid, weights, 0.0)
    uv = np.where(valid[..., None], normalized, 0.0)
    # rows: u * P3 - P1 and v * P3 - P2, for every camera: (N, 2C, 4)
    rows_u = uv[..., 0:1] * extrinsics[:, None, 2, :] - extrinsics[:, None, 0, :]
    rows_v = uv[..., 1:2] * extrinsics[:, None, 2, :] - extrinsics[:, None, 1, :]
    A = np.concatenate([rows_u * w[..., None], rows_v * w[..., None]], axis=0).transpose(1, 0, 2)
    out = np.full((N, 3), np.nan)
    enough = (w > 0).sum(axis=0) >= 2
    if enough.any():
        _, _, vt = np.linalg.svd(A[enough])
        X = vt[:, -1, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[enough] = X[:, :3] / X[:, 3:4]
    return out


def reprojection_errors(rig: CameraRig, points, pixels) -> np.ndarray:
    """``(C, ...)`` pixel distances between ``rig.project(points)`` ``(..., 3)`` and ``pixels`` ``(C, ..., 2)``."""
    projected = rig.project(points)
    return np.linalg.norm(projected - np.asarray(pixels, dtype=np.float64), axis=-1)


@dataclass
class Triangulation:
    """Result of ``triangulate``.

    Attributes:
        points: ``(..., 3)`` world points, NaN where not triangulated.
        errors: ``(C, ...)`` reprojection error (px) of each camera's observation, NaN where the
            camera had none; also computed for rejected views.
        used: ``(C, ...)`` whether each view took part.
    """

    points: np.ndarray
    errors: np.ndarray
    used: np.ndarray

    @property
    def n_views(self) -> np.ndarray:
        return self.used.sum(axis=0)

    @property
    def mean_error(self) -> np.ndarray:
        """``(...)`` mean reprojection error over the views used (NaN if none)."""
        e = np.where(self.used, self.errors, np.nan)
        with np.errstate(invalid="ignore"):
            out = np.nansum(e, axis=0) / self.used.sum(axis=0)
        return np.where(self.used.any(axis=0), out, np.nan)

    def used_errors(self) -> np.ndarray:
        """Flat array of the reprojection errors of all views used."""
        return self.errors[self.used]


def triangulate(rig: CameraRig, pixels, *, threshold: float | None = None, min_views: int = 2) -> Triangulation:
    """Triangulate pixels ``(C, ..., 2)`` (distorted, NaN where missing) seen by ``rig``.

    Args:
        rig: the ``C`` calibrated cameras, in the order of ``pixels``.
        pixels: ``(C, ..., 2)`` observations.
        threshold: reprojection error (px) above which the worst view is rejected; ``None`` keeps all.
        min_views: fewest views a point needs (>= 2).
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim < 2 or pixels.shape[0] != len(rig) or pixels.shape[-1] != 2:
        raise ValueError(f"pixels must be (C={len(rig)}, ..., 2), got shape {pixels.shape}")
    if min_views < 2:
        raise ValueError(f"min_views must be >= 2, got {min_views}")
    if threshold is not None and not threshold > 0:
        raise ValueError(f"threshold must be > 0 px, got {threshold}")
    shape = pixels.shape[1:-1]
    C = len(rig)
    flat = pixels.reshape(C, -1, 2)

    normalized = np.stack([cam.normalize(flat[c]) for c, cam in enumerate(rig)])
    extrinsics = np.stack([cam.extrinsic for cam in rig])
    used = np.isfinite(flat).all(axis=-1)
    used &= used.sum(axis=0) >= min_views

    def solve(mask, idx):
        X = triangulate_normalized(normalized[:, idx], extrinsics, mask.astype(float))
        X[mask.sum(axis=0) < min_views] = np.nan
        return X

    points = solve(used, slice(None))
    errors = reprojection_errors(rig, points, flat)
    if threshold is not None:
        for _ in range(C):
            worst = np.where(used, errors, -np.inf).max(axis=0)
            bad = np.flatnonzero((worst > threshold) & (used.sum(axis=0) > min_views))
            if bad.size == 0:
                break
            best_err = np.full(bad.size, np.inf)
            best_cam = np.full(bad.size, -1)
            for c in range(C):
                trial = used[:, bad].copy()
                can = trial[c].copy()  # a copy: the row is cleared next
                if not can.any():
                    continue
                trial[c] = False
                X = solve(trial, bad)
                e = reprojection_errors(rig, X, flat[:, bad])
                score = np.where(trial, e, -np.inf).max(axis=0)
                better = can & (score < best_err)
                best_err[better], best_cam[better] = score[better], c
            chosen = best_cam >= 0
            used[best_cam[chosen], bad[chosen]] = False
            points[bad] = solve(used[:, bad], bad)
            errors[:, bad] = reprojection_errors(rig, points[bad], flat[:, bad])
        # a point that still fails with only min_views left is dropped
        worst = np.where(used, errors, -np.inf).max(axis=0)
        failed = worst > threshold
        used[:, failed] = False
        points[failed] = np.nan
    errors = np.where(np.isfinite(flat).all(axis=-1), errors, np.nan)
    return Triangulation(points=points.reshape(shape + (3,)), errors=errors.reshape((C,) + shape),
                         used=used.reshape((C,) + shape))
