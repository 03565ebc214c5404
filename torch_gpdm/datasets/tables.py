"""Tables: AEML bat marker CSVs (``<marker>_X/_Y/_Z``), plain CSV, and NPY/NPZ arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .motion import MotionData
from .paths import existing_file, frame_rows, read_text

_AXES = ("_X", "_Y", "_Z")


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def read_table(path: Path, delimiter: str | None) -> tuple[list[str] | None, np.ndarray]:
    """Header (or ``None``) and a ``(T, D)`` float array; empty fields become NaN.

    Blank lines are skipped (as ``numpy.genfromtxt`` does), so data rows are numbered
    consecutively after the header.
    """
    lines = [ln for ln in read_text(path).splitlines() if ln.strip()]
    if not lines:
        raise ValueError(f"{path}: file is empty")
    if delimiter is None:
        delimiter = next((d for d in (",", "\t", ";") if d in lines[0]), None)

    def split(line: str) -> list[str]:
        return [t.strip() for t in (line.split(delimiter) if delimiter else line.split())]

    first = split(lines[0])
    header = first if any(t and not _is_number(t) for t in first) else None
    body = lines[1:] if header is not None else lines
    width = len(first)
    rows = []
    for k, line in enumerate(body):
        toks = split(line)
        if len(toks) != width:
            lineno = k + 1 + (header is not None)
            raise ValueError(f"{path}: line {lineno} has {len(toks)} fields, expected {width}")
        try:
            rows.append([float(t) if t else np.nan for t in toks])
        except ValueError:
            lineno = k + 1 + (header is not None)
            raise ValueError(f"{path}: line {lineno} has a non-numeric field") from None
    data = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    return header, data


def is_marker_header(header: list[str] | None) -> bool:
    """True for headers made of ``<marker>_X, <marker>_Y, <marker>_Z`` triplets."""
    if not header or len(header) % 3:
        return False
    for i in range(0, len(header), 3):
        trip = header[i:i + 3]
        stem = trip[0][:-2]
        if not stem or any(h != stem + ax for h, ax in zip(trip, _AXES)):
            return False
    return True


def load_csv(
    path,
    columns: list | None = None,
    gaps: str = "raise",
    max_gap: int = 10,
    min_length: int = 20,
    *,
    frames=None,
    delimiter: str | None = None,
    frame_rate: float | None = None,
) -> MotionData:
    """Load a plain numeric CSV (one row per frame) with an optional header row.

    Args:
        path: the file. A first row with any non-numeric field is taken as the header.
        columns: names (needs a header) or 0-based indices of the columns to keep; default all.
        gaps, max_gap, min_length: the gap policy (see the module docstring).
        frames: ``slice`` or ``(start, stop)`` of 0-based data rows to keep.
        delimiter: field separator; default: ``,``, tab or ``;`` if the first line has one,
            else whitespace.
        frame_rate: Hz, if known.
    Returns:
        MotionData whose channels are the header names (or ``c0, c1, ...``).
    """
    path = existing_file(path)
    header, data = read_table(path, delimiter)
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no data rows, shape {data.shape}")
    names = header if header is not None else [f"c{j}" for j in range(data.shape[1])]
    if columns is not None:
        idx = []
        for c in columns:
            if isinstance(c, (int, np.integer)) and not isinstance(c, bool):
                if not -len(names) <= c < len(names):
                    raise ValueError(
                        f"{path}: column index {c} out of range for {len(names)} columns"
                    )
                idx.append(int(c) % len(names))
            elif header is None:
                raise ValueError(f"{path}: has no header row; select columns by index, not {c!r}")
            elif c not in names:
                raise ValueError(f"{path}: unknown column {c!r}; available: {', '.join(names)}")
            else:
                idx.append(names.index(c))
        data, names = data[:, idx], [names[j] for j in idx]
    rows = frame_rows(frames, data.shape[0], str(path))
    return MotionData.from_array(
        data[rows], names, gaps=gaps, max_gap=max_gap, min_length=min_length,
        source=str(path), frame_rate=frame_rate, frame_index=rows,
        meta={"n_file_frames": int(data.shape[0])},
    )


def has_marker_header(path) -> bool:
    """Whether a table's first line is ``<marker>_X, <marker>_Y, <marker>_Z`` triplets."""
    first = read_text(path).partition("\n")[0].strip()
    return is_marker_header([t.strip() for t in first.split(",")])


def load_bat_csv(
    path,
    markers: list[str] | None = None,
    frames=None,
    gaps: str = "raise",
    max_gap: int = 10,
    min_length: int = 20,
    *,
    frame_rate: float | None = None,
) -> MotionData:
    """Load an AEML (Brown) bat marker CSV: columns ``<marker>_X,_Y,_Z``, NaN gaps, no time.

    Args:
        path: the CSV file.
        markers: marker names such as ``["shdR", "elbR", "wstR"]``; default all markers.
            Each selects its ``_X, _Y, _Z`` columns, in the order given.
        frames: ``slice`` or ``(start, stop)`` of 0-based frames to keep.
        gaps, max_gap, min_length: the gap policy (see the module docstring).
        frame_rate: Hz; the files do not say (about 1000 fps is inferred), so default ``None``.
    Returns:
        MotionData with ``3 * len(markers)`` channels and ``meta["markers"]``. Units are those
        of the file (cm, m or mm depending on the lab).
    """
    path = existing_file(path)
    header, data = read_table(path, ",")
    if not is_marker_header(header):
        raise ValueError(
            f"{path}: not a bat marker CSV; expected a header of <marker>_X,<marker>_Y,<marker>_Z "
            f"triplets (use load_csv for plain tables)"
        )
    return marker_motion([h[:-2] for h in header[::3]], data, str(path), markers=markers, frames=frames, gaps=gaps,
                         max_gap=max_gap, min_length=min_length, frame_rate=frame_rate)


def marker_motion(available: list[str], data: np.ndarray, source: str, *, markers=None, frames=None,
                  gaps: str = "raise", max_gap: int = 10, min_length: int = 20, frame_rate: float | None = None,
                  meta: dict | None = None) -> MotionData:
    """:class:`MotionData` of the ``markers`` (default all) of a marker table ``data (T, 3 M)``
    (``<marker>_X, _Y, _Z`` columns of the ``available (M,)`` markers), ``frames`` of it, by the gap policy."""
    if markers is None:
        markers = available
    if isinstance(markers, str):
        markers = [markers]
    markers = list(markers)
    unknown = [m for m in markers if m not in available]
    if unknown:
        raise ValueError(
            f"{source}: unknown marker(s) {unknown}; available markers: {', '.join(available)}"
        )
    if len(set(markers)) != len(markers):
        raise ValueError(f"{source}: markers listed more than once: {markers}")
    cols = [3 * available.index(m) + k for m in markers for k in range(3)]
    rows = frame_rows(frames, data.shape[0], source)
    return MotionData.from_array(
        data[np.ix_(rows, cols)], [f"{m}{axis}" for m in markers for axis in _AXES], gaps=gaps, max_gap=max_gap,
        min_length=min_length, source=source, frame_rate=frame_rate, frame_index=rows,
        meta={"markers": markers, "n_file_frames": int(data.shape[0]), **(meta or {})},
    )


def load_array(
    path,
    key: str | None = None,
    gaps: str = "raise",
    max_gap: int = 10,
    min_length: int = 20,
    *,
    frames=None,
    channels: list[str] | None = None,
    frame_rate: float | None = None,
) -> MotionData:
    """Load a ``(T, D)`` array from ``.npy`` or ``.npz`` (never unpickles objects).

    For ``.npz``, ``key`` picks the array; default the only array in the file, else ``"Y"``.
    """
    path = existing_file(path)
    try:
        loaded = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise ValueError(f"{path}: cannot read as a numeric numpy file ({exc})") from None
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            keys = list(loaded.files)
            if key is None:
                if len(keys) == 1:
                    key = keys[0]
                elif "Y" in keys:
                    key = "Y"
                else:
                    raise ValueError(f"{path}: holds {keys}; pass key= to choose one")
            if key not in keys:
                raise ValueError(f"{path}: no array {key!r}; available: {keys}")
            arr = loaded[key]
    else:
        if key is not None:
            raise ValueError(f"{path}: key= only applies to .npz files")
        arr = loaded
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{path}: expected a non-empty 2-D array (T, D), got shape {arr.shape}")
    rows = frame_rows(frames, arr.shape[0], str(path))
    return MotionData.from_array(
        arr[rows], channels, gaps=gaps, max_gap=max_gap, min_length=min_length,
        source=str(path), frame_rate=frame_rate, frame_index=rows,
        meta={"key": key, "n_file_frames": int(arr.shape[0])},
    )
