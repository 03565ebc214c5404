"""Hand-labelled correspondences: a CSV naming which 2-D point in each view is which marker.

The paper labels its correspondences by hand; this is the file for that. One row per marker, camera
and frame::

    frame,camera,marker,x,y
    0,cam01,wstR,612.25,301.50
    0,cam02,wstR,455.00,290.75

``frame`` is the session frame, ``camera`` a camera name, ``marker`` any name (it becomes the
``<marker>_X`` column of the output), ``x, y`` distorted pixels (OpenCV convention). A marker not
labelled in a camera and frame is missing there. ``write_labels`` writes the same layout.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .files import text_stream, write_csv

__all__ = ["LABEL_COLUMNS", "read_labels", "write_labels"]

LABEL_COLUMNS = ("frame", "camera", "marker", "x", "y")


def read_labels(path, cameras: list[str]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Marker names (in order of first appearance), ``(T,)`` frames and ``(C, T, M, 2)`` pixels.

    Args:
        path: the label CSV.
        cameras: the ``C`` camera names, in the order of the rig.
    Returns:
        ``(names, frames, pixels)`` with NaN where a marker is not labelled; ``frames`` are the
        labelled session frames, sorted.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such label file: {path}")
    entries = []
    with text_stream(path) as stream:
        reader = csv.DictReader(stream)
        missing = [c for c in LABEL_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: a label file needs columns {', '.join(LABEL_COLUMNS)}; missing {missing}")
        for line, row in enumerate(reader, start=2):
            try:
                frame, x, y = int(row["frame"]), float(row["x"]), float(row["y"])
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{line}: frame must be an integer and x, y numbers, got {row}") from None
            if row["camera"] not in cameras:
                raise ValueError(f"{path}:{line}: unknown camera {row['camera']!r}; cameras: {', '.join(cameras)}")
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            entries.append((frame, row["camera"], row["marker"], x, y))
    if not entries:
        raise ValueError(f"{path}: no labelled points")
    names = list(dict.fromkeys(e[2] for e in entries))
    frames = np.array(sorted({e[0] for e in entries}), dtype=np.int64)
    row_of = {f: k for k, f in enumerate(frames)}
    pixels = np.full((len(cameras), len(frames), len(names), 2), np.nan)
    camera_of = {c: k for k, c in enumerate(cameras)}
    marker_of = {n: k for k, n in enumerate(names)}
    for frame, camera, marker, x, y in entries:
        pixels[camera_of[camera], row_of[frame], marker_of[marker]] = (x, y)
    return names, frames, pixels


def write_labels(path, cameras: list[str], names: list[str], frames, pixels) -> Path:
    """Write ``(C, T, M, 2)`` labelled pixels (NaN: not labelled) as a label CSV."""
    pixels = np.asarray(pixels, dtype=np.float64)
    frames = np.asarray(frames)
    if pixels.shape != (len(cameras), len(frames), len(names), 2):
        raise ValueError(f"pixels must be (C={len(cameras)}, T={len(frames)}, M={len(names)}, 2), got {pixels.shape}")
    rows = [(int(frames[t]), cam, name, f"{pixels[c, t, m, 0]:.4f}", f"{pixels[c, t, m, 1]:.4f}")
            for t in range(len(frames)) for c, cam in enumerate(cameras) for m, name in enumerate(names)
            if np.isfinite(pixels[c, t, m]).all()]
    return write_csv(path, list(LABEL_COLUMNS), rows)
