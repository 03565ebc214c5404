"""Resolving input files and frame selections, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def existing_file(path) -> Path:
    """``path`` as a ``Path``, or ``FileNotFoundError`` naming it."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"motion file not found: {p}")
    return p


def read_text(path) -> str:
    """A text file's contents; ``ValueError`` naming the file when it is not UTF-8."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not UTF-8 text (byte {error.start}: {error.reason}); save it as UTF-8, or "
                         "check that it is the file you meant") from None


def frame_rows(frames, n: int, source: str) -> np.ndarray:
    """0-based row numbers selected by ``frames`` (``None``, ``slice`` or ``(start, stop)``)."""
    if frames is None:
        return np.arange(n)
    if isinstance(frames, tuple) and len(frames) == 2:
        frames = slice(*frames)
    if not isinstance(frames, slice):
        raise ValueError(f"frames must be a slice or a (start, stop) tuple, got {frames!r}")
    if frames.step is not None and frames.step <= 0:
        raise ValueError(f"frames must have a positive step, got {frames!r}")
    rows = np.arange(n)[frames]
    if rows.size == 0:
        raise ValueError(f"{source}: frames={frames!r} selects no frames of the {n} in the file")
    return rows
