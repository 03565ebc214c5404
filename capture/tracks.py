"""Linking unlabelled 3-D points of successive frames into marker tracks.

Frame by frame, each live track predicts its next position (constant velocity once it has two
points, else its last position) and the points are assigned to the predictions by minimum total
distance (``scipy.optimize.linear_sum_assignment``), no pair farther apart than ``max_step``. A
point left over starts a new track; a track unseen for more than ``max_gap`` frames ends. Tracks
shorter than ``min_length`` frames are dropped.
"""

from __future__ import annotations

import numpy as np

__all__ = ["link_tracks"]


def link_tracks(points_per_frame, *, max_step: float, max_gap: int = 2, min_length: int = 2) -> np.ndarray:
    """Link per-frame points into tracks.

    Args:
        points_per_frame: ``T`` arrays ``(P_t, 3)`` (``P_t`` may be 0).
        max_step: largest distance between a track's prediction and the point it takes
            (the calibration's units).
        max_gap: frames a track may go unseen before it ends.
        min_length: fewest frames a kept track has.
    Returns:
        ``(T, K, 3)`` tracks, NaN where a track has no point, ordered by their first frame.
    """
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0, got {max_step}")
    from scipy.optimize import linear_sum_assignment

    frames = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points_per_frame]
    T = len(frames)
    tracks: list[dict] = []  # {"first": t0, "points": {t: (3,)}, "last": t}
    live: list[int] = []
    for t, points in enumerate(frames):
        points = points[np.isfinite(points).all(axis=1)]
        live = [k for k in live if t - tracks[k]["last"] <= max_gap + 1]
        taken = np.zeros(len(points), dtype=bool)
        if live and len(points):
            predictions = np.stack([_predict(tracks[k], t) for k in live])
            cost = np.linalg.norm(predictions[:, None] - points[None], axis=-1)
            # a track of one point has no velocity yet: its prediction is cruder, so its gate is wider
            gate = np.array([max_step * (2.0 if len(tracks[k]["points"]) == 1 else 1.0) for k in live])[:, None]
            rows, cols = linear_sum_assignment(np.where(cost <= gate, cost, 1e12))
            for r, c in zip(rows, cols):
                if cost[r, c] <= gate[r, 0]:
                    track = tracks[live[r]]
                    track["points"][t] = points[c]
                    track["last"] = t
                    taken[c] = True
        for c in np.flatnonzero(~taken):
            tracks.append({"first": t, "last": t, "points": {t: points[c]}})
            live.append(len(tracks) - 1)
    kept = [tr for tr in tracks if len(tr["points"]) >= min_length]
    out = np.full((T, len(kept), 3), np.nan)
    for k, track in enumerate(kept):
        for t, point in track["points"].items():
            out[t, k] = point
    return out


def _predict(track: dict, t: int) -> np.ndarray:
    times = sorted(track["points"])
    last = track["points"][times[-1]]
    if len(times) < 2:
        return last
    before = track["points"][times[-2]]
    velocity = (last - before) / (times[-1] - times[-2])
    return last + velocity * (t - times[-1])
