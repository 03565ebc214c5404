"""Motion data: loaders for CMU AMC joint angles, AEML bat marker CSVs, plain CSV and numpy arrays,
C3D marker files, and the built-in synthetic bat flight (:func:`synthetic_bat_flight`).

Every loader returns a :class:`MotionData`: a list of NaN-free sequences ``(T_i, D)`` that share
``D`` named channels, with the original (0-based) frame number of every row. Missing values
(NaN, empty CSV fields, ``inf``) are handled at the boundary by one gap policy:

* ``gaps="raise"``: any missing value in the selected columns is a ``ValueError`` that names the
  columns and how many frames are affected;
* ``gaps="split"``: cut into runs of complete frames, dropping runs shorter than ``min_length``;
* ``gaps="interpolate"``: fill interior missing runs of at most ``max_gap`` frames (per column)
  linearly, then split at what is left, as ``"split"`` does.

Only numpy is needed here; nothing is converted to torch.
"""

from __future__ import annotations

from .amc import CMU_FRAME_RATE, load_amc, read_asf_dofs
from .c3d import load_c3d
from .cmu35 import load_cmu35
from .gaps import GAP_POLICIES
from .motion import MotionData
from .paths import existing_file
from .synthetic import synthetic_bat_flight
from .tables import has_marker_header, is_marker_header, load_array, load_bat_csv, load_csv, read_table

__all__ = [
    "CMU_FRAME_RATE",
    "GAP_POLICIES",
    "MotionData",
    "existing_file",
    "has_marker_header",
    "is_marker_header",
    "load_amc",
    "load_array",
    "load_bat_csv",
    "load_c3d",
    "load_cmu35",
    "load_csv",
    "load_motion",
    "read_asf_dofs",
    "read_table",
    "synthetic_bat_flight",
]

_ARRAY_EXT = (".npy", ".npz")
_TABLE_EXT = (".csv", ".tsv", ".txt")


def load_motion(path, **kw) -> MotionData:
    """Load any supported motion file, chosen by extension.

    ``.amc`` -> :func:`load_amc`; ``.c3d`` -> :func:`load_c3d`; ``.csv``/``.tsv``/``.txt`` ->
    :func:`load_bat_csv` when the header is ``<marker>_X/_Y/_Z`` triplets, else :func:`load_csv`;
    ``.npy``/``.npz`` -> :func:`load_array`. Keyword arguments go to the chosen loader.
    """
    p = existing_file(path)
    ext = p.suffix.lower()
    if ext == ".amc":
        return load_amc(p, **kw)
    if ext == ".c3d":
        return load_c3d(p, **kw)
    if ext in _ARRAY_EXT:
        return load_array(p, **kw)
    if ext in _TABLE_EXT:
        if has_marker_header(p):
            return load_bat_csv(p, **kw)
        return load_csv(p, **kw)
    raise ValueError(
        f"{p}: unknown motion file extension {ext!r}; supported: "
        f"{', '.join(('.amc', '.c3d') + _TABLE_EXT + _ARRAY_EXT)}"
    )
