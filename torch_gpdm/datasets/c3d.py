"""C3D marker files (the motion-capture labs' binary format), read with ``ezc3d``.

The points become ``<label>_X, <label>_Y, <label>_Z`` channels in the file's units (``meta["unit"]``,
e.g. ``"mm"``) at its point rate; an occluded point (a negative C3D residual, read as NaN) is a
missing value for the gap policy (see :mod:`torch_gpdm.datasets`). ``capture.files`` reads the same
files as marker trajectories; this loader is the core's own (the core imports no ``capture``).
"""

from __future__ import annotations

import numpy as np

from .motion import MotionData
from .paths import existing_file
from .tables import marker_motion


def _labels(point: dict, count: int) -> list[str]:
    """``LABELS`` continued by ``LABELS2``, ...; blanks named ``point<k>``, repeats ``#2``, ``#3``."""
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{k}" for k in range(2, 100)]:
        if key not in point:
            break
        labels += [str(v).strip() for v in point[key]["value"]]
    out, seen = [], {}
    for k, label in enumerate((labels + [""] * count)[:count]):
        label = label or f"point{k + 1}"
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label}#{seen[label]}")
    return out


def load_c3d(path, markers: list[str] | None = None, frames=None, gaps: str = "raise", max_gap: int = 10,
             min_length: int = 20, *, frame_rate: float | None = None) -> MotionData:
    """Load a C3D file's 3-D points.

    Args:
        path: the ``.c3d`` file.
        markers: point labels to keep (in that order); default all.
        frames, gaps, max_gap, min_length: see :func:`torch_gpdm.datasets.load_bat_csv`.
        frame_rate: Hz; default the file's point rate.
    Returns:
        MotionData with ``3 * len(markers)`` channels, ``meta["markers"]``, ``meta["unit"]``
        (the file's ``POINT:UNITS``) and ``meta["first_frame"]``.
    Raises:
        ValueError: not a readable C3D file, unknown markers, or missing values under ``gaps="raise"``.
    """
    import ezc3d

    path = existing_file(path)
    try:
        content = ezc3d.c3d(str(path))
    except (RuntimeError, OSError, ValueError, IndexError) as error:  # ezc3d's errors on a bad file
        raise ValueError(f"{path}: not a readable C3D file ({error})") from None
    point = content["parameters"]["POINT"]
    data = np.asarray(content["data"]["points"], dtype=np.float64)[:3]  # (3, M, T)
    residuals = content["data"]["meta_points"]["residuals"]
    if residuals.size:
        data[:, np.asarray(residuals[0]) < 0] = np.nan
    table = data.transpose(2, 1, 0)  # (T, M, 3)
    table[~np.isfinite(table).all(-1)] = np.nan
    rate = float(np.ravel(point["RATE"]["value"])[0]) if "RATE" in point else 0.0
    unit = str(np.ravel(point["UNITS"]["value"])[0]).strip() if "UNITS" in point else ""
    return marker_motion(_labels(point, table.shape[1]), table.reshape(table.shape[0], -1), str(path),
                         markers=markers, frames=frames, gaps=gaps, max_gap=max_gap, min_length=min_length,
                         frame_rate=frame_rate or (rate if rate > 0 else None),
                         meta={"unit": unit or None, "first_frame": int(content["header"]["points"]["first_frame"])})
