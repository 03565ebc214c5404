"""Motion data loaders: CMU AMC joint angles, AEML bat marker CSVs, plain CSV and numpy arrays.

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

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

GAP_POLICIES = ("raise", "split", "interpolate")
CMU_FRAME_RATE = 120.0  # Hz; the CMU database records at 120 fps (the AMC file does not say)
_AXES = ("_X", "_Y", "_Z")
_MAX_LISTED = 8  # columns named in an error message before "... and N more"


# --------------------------------------------------------------------------------------------
# the data type
# --------------------------------------------------------------------------------------------
@dataclass
class MotionData:
    """Contiguous, NaN-free motion sequences that share named channels.

    Attributes:
        sequences: one ``(T_i, D)`` float64 array per contiguous sequence, all finite.
        channels: the ``D`` channel names.
        source: file path, or a tag such as ``"synthetic:bat"``.
        frame_rate: frames per second, ``None`` where unknown.
        frame_index: per sequence, ``(T_i,)`` int original frame number (0-based) of each row.
        meta: anything else (units, markers, phase labels, dropped runs, ...).
    """

    sequences: list[np.ndarray]
    channels: list[str]
    source: str
    frame_rate: float | None = None
    frame_index: list[np.ndarray] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.channels = [str(c) for c in self.channels]
        if not isinstance(self.sequences, (list, tuple)) or len(self.sequences) == 0:
            raise ValueError(f"{self.source}: MotionData needs at least one sequence")
        seqs = []
        for i, s in enumerate(self.sequences):
            s = np.asarray(s, dtype=np.float64)
            if s.ndim != 2 or s.shape[0] == 0 or s.shape[1] != len(self.channels):
                raise ValueError(
                    f"{self.source}: sequence {i} has shape {s.shape}, expected (T>0, "
                    f"{len(self.channels)}) to match the channels"
                )
            if not np.isfinite(s).all():
                raise ValueError(f"{self.source}: sequence {i} contains NaN or inf values")
            seqs.append(s)
        self.sequences = seqs
        if self.frame_index is None:
            starts = np.cumsum([0] + [len(s) for s in seqs[:-1]])
            self.frame_index = [np.arange(a, a + len(s)) for a, s in zip(starts, seqs)]
        if len(self.frame_index) != len(seqs):
            raise ValueError(
                f"{self.source}: {len(self.frame_index)} frame_index arrays for "
                f"{len(seqs)} sequences"
            )
        fidx = []
        for i, (f, s) in enumerate(zip(self.frame_index, seqs)):
            f = np.asarray(f, dtype=np.int64)
            if f.shape != (len(s),):
                raise ValueError(
                    f"{self.source}: frame_index[{i}] has shape {f.shape}, expected ({len(s)},)"
                )
            fidx.append(f)
        self.frame_index = fidx
        if self.frame_rate is not None:
            self.frame_rate = float(self.frame_rate)
            if not self.frame_rate > 0:
                raise ValueError(f"{self.source}: frame_rate must be > 0, got {self.frame_rate}")

    @property
    def n_frames(self) -> int:
        """Total number of frames over all sequences."""
        return int(sum(len(s) for s in self.sequences))

    @property
    def dim(self) -> int:
        """Number of channels ``D``."""
        return len(self.channels)

    @property
    def segments(self) -> list[int]:
        """0-based start row of each sequence in :meth:`stacked`."""
        return [int(a) for a in np.cumsum([0] + [len(s) for s in self.sequences[:-1]])]

    def stacked(self) -> np.ndarray:
        """All sequences stacked in order, ``(N, D)`` with ``N = n_frames``."""
        return np.concatenate(self.sequences, axis=0)

    @classmethod
    def from_array(
        cls,
        y,
        channels: list[str] | None = None,
        *,
        gaps: str = "raise",
        max_gap: int = 10,
        min_length: int = 20,
        source: str = "array",
        frame_rate: float | None = None,
        frame_index=None,
        meta: dict | None = None,
    ) -> MotionData:
        """Build from one ``(T, D)`` array with NaN/inf marking missing values.

        ``frame_index`` (``(T,)`` int, default ``0..T-1``) is the original frame number of each
        row; runs are contiguous in row order. ``min_length`` only applies when the data is split.
        """
        y = _as_2d(y, source)
        if channels is None:
            channels = [f"c{j}" for j in range(y.shape[1])]
        channels = [str(c) for c in channels]
        if len(channels) != y.shape[1]:
            raise ValueError(
                f"{source}: {len(channels)} channel names for an array of shape {y.shape}"
            )
        if frame_index is None:
            frame_index = np.arange(y.shape[0])
        frame_index = np.asarray(frame_index, dtype=np.int64)
        if frame_index.shape != (y.shape[0],):
            raise ValueError(
                f"{source}: frame_index has shape {frame_index.shape}, expected ({y.shape[0]},)"
            )
        y, runs, info = _apply_gaps(y, channels, gaps, max_gap, min_length, source)
        info["dropped_runs"] = [
            (int(frame_index[a]), int(frame_index[b - 1]) + 1) for a, b in info["dropped_runs"]
        ]
        meta = {**(meta or {}), **info}
        return cls(
            sequences=[y[a:b] for a, b in runs],
            channels=channels,
            source=source,
            frame_rate=frame_rate,
            frame_index=[frame_index[a:b] for a, b in runs],
            meta=meta,
        )


# --------------------------------------------------------------------------------------------
# gap policy
# --------------------------------------------------------------------------------------------
def _as_2d(y, source: str) -> np.ndarray:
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


def _apply_gaps(y, channels, gaps, max_gap, min_length, source):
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


# --------------------------------------------------------------------------------------------
# helpers shared by the file loaders
# --------------------------------------------------------------------------------------------
def _existing(path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"motion file not found: {p}")
    return p


def _frame_rows(frames, n: int, source: str) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------
def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _read_table(path: Path, delimiter: str | None) -> tuple[list[str] | None, np.ndarray]:
    """Header (or ``None``) and a ``(T, D)`` float array; empty fields become NaN.

    Blank lines are skipped (as ``numpy.genfromtxt`` does), so data rows are numbered
    consecutively after the header.
    """
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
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


def _is_marker_header(header: list[str] | None) -> bool:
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
    path = _existing(path)
    header, data = _read_table(path, delimiter)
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
    rows = _frame_rows(frames, data.shape[0], str(path))
    return MotionData.from_array(
        data[rows], names, gaps=gaps, max_gap=max_gap, min_length=min_length,
        source=str(path), frame_rate=frame_rate, frame_index=rows,
        meta={"n_file_frames": int(data.shape[0])},
    )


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
    path = _existing(path)
    header, data = _read_table(path, ",")
    if not _is_marker_header(header):
        raise ValueError(
            f"{path}: not a bat marker CSV; expected a header of <marker>_X,<marker>_Y,<marker>_Z "
            f"triplets (use load_csv for plain tables)"
        )
    available = [h[:-2] for h in header[::3]]
    if markers is None:
        markers = available
    if isinstance(markers, str):
        markers = [markers]
    markers = list(markers)
    unknown = [m for m in markers if m not in available]
    if unknown:
        raise ValueError(
            f"{path}: unknown marker(s) {unknown}; available markers: {', '.join(available)}"
        )
    if len(set(markers)) != len(markers):
        raise ValueError(f"{path}: markers listed more than once: {markers}")
    cols = [3 * available.index(m) + k for m in markers for k in range(3)]
    rows = _frame_rows(frames, data.shape[0], str(path))
    return MotionData.from_array(
        data[np.ix_(rows, cols)], [header[j] for j in cols], gaps=gaps, max_gap=max_gap,
        min_length=min_length, source=str(path), frame_rate=frame_rate, frame_index=rows,
        meta={"markers": markers, "n_file_frames": int(data.shape[0])},
    )


# --------------------------------------------------------------------------------------------
# numpy files
# --------------------------------------------------------------------------------------------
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
    path = _existing(path)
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
    rows = _frame_rows(frames, arr.shape[0], str(path))
    return MotionData.from_array(
        arr[rows], channels, gaps=gaps, max_gap=max_gap, min_length=min_length,
        source=str(path), frame_rate=frame_rate, frame_index=rows,
        meta={"key": key, "n_file_frames": int(arr.shape[0])},
    )


# --------------------------------------------------------------------------------------------
# CMU ASF / AMC
# --------------------------------------------------------------------------------------------
def read_asf_dofs(path) -> dict[str, list[str]]:
    """Degrees of freedom per bone from an ASF skeleton, in ``:bonedata`` order.

    Returns:
        ``{"root": ["tx", "ty", "tz", "rx", "ry", "rz"], "lfemur": ["rx", "ry", "rz"], ...}``;
        bones without a ``dof`` line (e.g. ``lhipjoint``) map to ``[]``.
    """
    path = _existing(path)
    text = path.read_text()
    root = re.search(r"^\s*:root\b(.*?)^\s*:", text, re.S | re.M)
    order = re.search(r"^\s*order\s+([^\n]+)", root.group(1), re.M) if root else None
    dofs = {"root": [t.lower() for t in order.group(1).split()] if order else []}
    bonedata = re.search(r"^\s*:bonedata\b(.*?)(^\s*:|\Z)", text, re.S | re.M)
    if bonedata is None:
        raise ValueError(f"{path}: no :bonedata section; is this an ASF skeleton?")
    for block in re.findall(r"^\s*begin\b(.*?)^\s*end\b", bonedata.group(1), re.S | re.M):
        name = re.search(r"^\s*name\s+(\S+)", block, re.M)
        if name is None:
            raise ValueError(f"{path}: a :bonedata block has no name")
        dof = re.search(r"^\s*dof\s+([^\n]+)", block, re.M)
        dofs[name.group(1)] = dof.group(1).split() if dof else []
    return dofs


def load_amc(path, asf=None, *, frame_rate: float = CMU_FRAME_RATE) -> MotionData:
    """Parse a CMU AMC motion file (joint angles per frame).

    Args:
        path: the ``.amc`` file (``:FULLY-SPECIFIED``, ``:DEGREES`` header, then ``<frame number>``
            lines each followed by ``<bone> <values...>`` lines).
        asf: optional ``.asf`` skeleton; its ``dof`` lines name the channels (``root_tx``,
            ``lfemur_rx``, ...). Without it channels are ``<bone>_0 .. <bone>_k``.
        frame_rate: Hz; CMU captures at 120.
    Returns:
        MotionData, channels in the bone order of the first frame. Frame numbers in the file are
        1-based; ``frame_index`` is 0-based. A jump in the numbering starts a new sequence.
    """
    path = _existing(path)
    numbers: list[int] = []
    frames: list[dict[str, list[float]]] = []
    units = "deg"
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            units = "rad" if line.upper().startswith(":RADIANS") else units
            continue
        parts = line.split()
        if len(parts) == 1 and parts[0].isdigit():
            numbers.append(int(parts[0]))
            frames.append({})
            continue
        if not frames:
            raise ValueError(f"{path}: line {lineno}: bone data before the first frame number")
        try:
            frames[-1][parts[0]] = [float(v) for v in parts[1:]]
        except ValueError:
            raise ValueError(f"{path}: line {lineno}: non-numeric value in {line!r}") from None
    if not frames:
        raise ValueError(f"{path}: no frames found; is this an AMC file?")

    bones = list(frames[0])
    widths = [len(frames[0][b]) for b in bones]
    rows = np.empty((len(frames), sum(widths)))
    for k, (num, fr) in enumerate(zip(numbers, frames)):
        if list(fr) != bones or [len(fr[b]) for b in bones] != widths:
            raise ValueError(
                f"{path}: frame {num} has bones/values {[(b, len(v)) for b, v in fr.items()]}, "
                f"unlike the first frame {list(zip(bones, widths))}"
            )
        rows[k] = [v for b in bones for v in fr[b]]
    channels = _amc_channels(bones, widths, read_asf_dofs(asf) if asf is not None else None, path)

    fidx = np.asarray(numbers, dtype=np.int64) - 1
    breaks = np.flatnonzero(np.diff(fidx) != 1) + 1
    if breaks.size:
        logger.warning("%s: frame numbering jumps at %d place(s); split into sequences",
                       path, breaks.size)
    bounds = [0, *breaks.tolist(), len(fidx)]
    return MotionData(
        sequences=[rows[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
        channels=channels,
        source=str(path),
        frame_rate=frame_rate,
        frame_index=[fidx[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
        meta={"bones": bones, "angle_units": units, "asf": None if asf is None else str(asf)},
    )


def _amc_channels(bones, widths, dofs, path) -> list[str]:
    if dofs is None:
        return [f"{b}_{k}" for b, w in zip(bones, widths) for k in range(w)]
    names = []
    for b, w in zip(bones, widths):
        if b not in dofs:
            raise ValueError(f"{path}: bone {b!r} is not in the ASF skeleton")
        if len(dofs[b]) != w:
            raise ValueError(
                f"{path}: bone {b!r} has {w} values per frame but the ASF gives dof {dofs[b]}"
            )
        names += [f"{b}_{d}" for d in dofs[b]]
    return names


# --------------------------------------------------------------------------------------------
# dispatch
# --------------------------------------------------------------------------------------------
_ARRAY_EXT = (".npy", ".npz")
_TABLE_EXT = (".csv", ".tsv", ".txt")


def load_motion(path, **kw) -> MotionData:
    """Load any supported motion file, chosen by extension.

    ``.amc`` -> :func:`load_amc`; ``.csv``/``.tsv``/``.txt`` -> :func:`load_bat_csv` when the header
    is ``<marker>_X/_Y/_Z`` triplets, else :func:`load_csv`; ``.npy``/``.npz`` ->
    :func:`load_array`. Keyword arguments go to the chosen loader.
    """
    p = _existing(path)
    ext = p.suffix.lower()
    if ext == ".amc":
        return load_amc(p, **kw)
    if ext in _ARRAY_EXT:
        return load_array(p, **kw)
    if ext in _TABLE_EXT:
        with p.open() as fh:
            first = fh.readline().strip()
        if _is_marker_header([t.strip() for t in first.split(",")]):
            return load_bat_csv(p, **kw)
        return load_csv(p, **kw)
    raise ValueError(
        f"{p}: unknown motion file extension {ext!r}; supported: "
        f"{', '.join(('.amc',) + _TABLE_EXT + _ARRAY_EXT)}"
    )
