"""Gap policies: what a loader does with NaN/inf (missing) values, in one place.

``"raise"``, ``"split"`` into runs of complete frames, or ``"interpolate"`` short gaps linearly
and then split.
"""

from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)

GAP_POLICIES = ("raise", "split", "interpolate")
_MAX_LISTED = 8  # columns named in an error message before "... and N more"


def as_2d(y, source: str) -> np.ndarray:
    try:
        y = np.array(y, dtype=np.float64)  # copy: callers' arrays are never modified
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: data is not numeric ({exc})") from None
    if y.ndim != 2 or y.shape[0] == 0 or y.shape[1] == 0:
        raise ValueError(f"{source}: expected a non-empty 2-D array (T, D), got shape {y.shape}")
    y[~np.isfinite(y)] = np.nan  # inf is a missing value too
    return y


def _true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the runs where the 1-D bool ``mask`` is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _interpolate(y: np.ndarray, max_gap: int) -> tuple[np.ndarray, int]:
    """Fill interior NaN runs of at most ``max_gap`` rows, per column, linearly. In place."""
    n_filled = 0
    for j in range(y.shape[1]):
        col = y[:, j]
        for a, b in _true_runs(np.isnan(col)):
            if a == 0 or b == len(col) or b - a > max_gap:
                continue  # leading/trailing gaps are never extrapolated; long gaps stay
            t = np.arange(a, b)
            col[a:b] = col[a - 1] + (col[b] - col[a - 1]) * (t - (a - 1)) / (b - (a - 1))
            n_filled += b - a
    return y, n_filled


def _describe_missing(y: np.ndarray, channels: list[str]) -> str:
    per_col = np.isnan(y).sum(axis=0)
    bad = [f"{channels[j]} ({per_col[j]})" for j in np.flatnonzero(per_col)]
    more = f" ... and {len(bad) - _MAX_LISTED} more" if len(bad) > _MAX_LISTED else ""
    return ", ".join(bad[:_MAX_LISTED]) + more


def apply_gaps(y, channels, gaps, max_gap, min_length, source):
    """Return ``(y_filled, [(start, stop), ...] of the runs kept, info)``."""
    if gaps not in GAP_POLICIES:
        raise ValueError(f"gaps must be one of {GAP_POLICIES}, got {gaps!r}")
    if int(max_gap) != max_gap or max_gap < 0:
        raise ValueError(f"max_gap must be an int >= 0, got {max_gap!r}")
    if int(min_length) != min_length or min_length < 1:
        raise ValueError(f"min_length must be an int >= 1, got {min_length!r}")
    missing = np.isnan(y).any(axis=1)
    info = {"gaps": gaps, "n_missing_frames": int(missing.sum()), "n_interpolated": 0,
            "dropped_runs": []}
    if gaps == "raise":
        if missing.any():
            raise ValueError(
                f"{source}: {int(missing.sum())} of {len(y)} frames have missing (NaN/inf) "
                f"values in {int(np.isnan(y).any(axis=0).sum())} column(s): "
                f"{_describe_missing(y, channels)}. Pass gaps='split' to keep the complete runs, "
                f"or gaps='interpolate' (max_gap={max_gap}) to fill short gaps first."
            )
        return y, [(0, len(y))], info
    if gaps == "interpolate":
        y, info["n_interpolated"] = _interpolate(y, int(max_gap))
    runs = _true_runs(~np.isnan(y).any(axis=1))
    kept = [(a, b) for a, b in runs if b - a >= min_length]
    info["dropped_runs"] = [(a, b) for a, b in runs if b - a < min_length]
    if info["dropped_runs"]:
        logger.info(
            "%s: dropped %d complete run(s) shorter than min_length=%d (%d frames)",
            source, len(info["dropped_runs"]), min_length,
            sum(b - a for a, b in info["dropped_runs"]),
        )
    if not kept:
        longest = max((b - a for a, b in runs), default=0)
        raise ValueError(
            f"{source}: no run of complete frames is at least min_length={min_length} long "
            f"(longest: {longest} frames) with gaps={gaps!r}; missing values in: "
            f"{_describe_missing(y, channels)}. Lower min_length, choose fewer columns"
            + (", or use gaps='interpolate'" if gaps == "split" else ", or raise max_gap")
        )
    return y, kept, info
