"""The files ``capture`` owns, and the marker-trajectory type it hands downstream.

* Atomic output (:func:`atomic_write`, :func:`write_csv`, :func:`write_json`, :func:`write_toml`):
  every file is written to a temporary file beside its target and renamed into place only once
  complete, so a crash never leaves a half-written file.
* The one TOML policy of ``capture`` and ``kinematics``: read with ``tomllib`` (the ``tomli``
  package on Python 3.10, a declared dependency there), written by :func:`dump_toml`.
* :class:`MarkerTrajectories`: named 3-D marker trajectories ``(T, M, 3)``, the hand-off from
  capture to ``kinematics``, with its formats: CSV in the layout of the AEML bat data
  (``<marker>_X,<marker>_Y,<marker>_Z`` columns, one row per frame, ``NaN`` or an empty field
  where a marker is missing, no time column), NPZ, and C3D (the motion-capture labs' format, read
  and written with ``ezc3d``: labels, point rate, units and occlusions kept); :func:`read_markers`
  and :func:`write_markers` choose by the file's extension.

``capture`` sits upstream of the other packages and imports neither (ARCHITECTURE.md), so this
module is the part of it that ``kinematics`` reads.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the declared 'tomli' dependency
    import tomli as tomllib

__all__ = [
    "MarkerTrajectories",
    "atomic_write",
    "atomic_write_path",
    "dump_toml",
    "existing_file",
    "load_manifest_file",
    "load_toml",
    "parse_toml",
    "read_text",
    "remove_stale_temporaries",
    "text_stream",
    "read_markers",
    "read_markers_c3d",
    "read_markers_csv",
    "write_csv",
    "write_json",
    "write_markers",
    "write_markers_c3d",
    "write_markers_csv",
    "write_toml",
]


def existing_file(path) -> Path:
    """``path`` as a ``Path``, or ``FileNotFoundError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"file not found: {path}")
    return path


def read_text(path) -> str:
    """A text file's contents; ``ValueError`` naming the file when it is not UTF-8 (a binary file,
    or another encoding), instead of the codec's bare message."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not UTF-8 text (byte {error.start}: {error.reason}); save it as UTF-8, or "
                         "check that it is the file you meant") from None


def text_stream(path) -> io.StringIO:
    """:func:`read_text` as a stream for ``csv.reader`` (line endings kept, as ``newline=""``)."""
    return io.StringIO(read_text(path), newline="")


# --------------------------------------------------------------------------- atomic output

def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # someone else's process, or a name that is not a pid we wrote
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove the temporary files that killed writes of ``path`` left beside it
    (``.<name>.<pid>.<random>.tmp[.ext]`` of a process that no longer runs); the ones removed."""
    path = Path(path)
    removed = []
    for candidate in path.parent.glob(f".{glob.escape(path.name)}.*.tmp*"):
        pid = candidate.name[len(path.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            candidate.unlink(missing_ok=True)
            removed.append(candidate)
    return removed


def _temporary_beside(path: Path, suffix: str = ".tmp") -> tuple[int, str]:
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    # the pid in the name lets a later write tell a dead writer's leftover from a live one's file
    return tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=suffix, dir=path.parent)


def atomic_write_path(path, write) -> Path:
    """Call ``write(temporary_path)`` (for writers that take a file name), then rename the result
    into ``path``."""
    path = Path(path)
    # keep the extension: some writers (ezc3d) append theirs to a name that lacks it
    handle, temporary = _temporary_beside(path, suffix=".tmp" + path.suffix)
    os.close(handle)
    try:
        write(temporary)
        with open(temporary, "rb+") as stream:
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_current_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def atomic_write(path, write, *, binary: bool = True) -> Path:
    """Call ``write(stream)`` on a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    handle, temporary = _temporary_beside(path)
    try:
        with os.fdopen(handle, "wb" if binary else "w", **({} if binary else {"newline": ""})) as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(temporary, 0o666 & ~_current_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def _write_json_text(path, payload) -> Path:
    text = json.dumps(payload, indent=2, sort_keys=False, default=float)
    return atomic_write(path, lambda stream: stream.write(text + "\n"), binary=False)


def write_csv(path, header: list[str], rows) -> Path:
    """A CSV with one header row, atomically; ``rows`` is any iterable of sequences."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return atomic_write(path, lambda stream: stream.write(buffer.getvalue()), binary=False)


def _plain(value):
    """numpy scalars and arrays, and paths -> plain Python values, for JSON and TOML."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()] if value.dtype == object else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def write_json(path, payload) -> Path:
    """Pretty JSON, atomically; numpy values and paths become plain values."""
    return _write_json_text(path, _plain(payload))


# --------------------------------------------------------------------------- TOML

def _toml_key(key: str) -> str:
    key = str(key)
    if key and all(c.isalnum() or c in "_-" for c in key):
        return key
    return json.dumps(key)


def _toml_value(value) -> str:
    if isinstance(value, (np.ndarray, np.generic, Path)):
        value = _plain(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _is_table_list(value) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, dict) for v in value)


def _dump_table(lines: list[str], prefix: str, table: dict) -> None:
    scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict) and not _is_table_list(v)}
    for key, value in scalars.items():
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in table.items():
        name = f"{prefix}.{_toml_key(key)}" if prefix else _toml_key(key)
        if isinstance(value, dict):
            lines.append("")
            lines.append(f"[{name}]")
            _dump_table(lines, name, value)
        elif _is_table_list(value):
            for item in value:
                lines.append("")
                lines.append(f"[[{name}]]")
                _dump_table(lines, name, item)


def dump_toml(data: dict, *, header: str | None = None) -> str:
    """TOML text of a nested dict of tables, arrays of tables and plain values (``None`` is skipped),
    after the comment line ``header`` if given."""
    lines: list[str] = []
    _dump_table(lines, "", data)
    text = "\n".join(lines).lstrip("\n") + "\n"
    return f"{header}\n{text}" if header else text


def write_toml(path, data: dict, *, header: str | None = None) -> Path:
    """``dump_toml(data, header=header)`` written atomically."""
    text = dump_toml(data, header=header)
    return atomic_write(path, lambda stream: stream.write(text), binary=False)


def parse_toml(text: str, source: str = "TOML") -> dict:
    """Parse TOML text; ``ValueError`` naming ``source`` when it is not valid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{source}: not valid TOML: {error}") from None


def load_toml(path) -> dict:
    """Parse a TOML file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return parse_toml(read_text(path), str(path))


def load_manifest_file(path) -> dict:
    """A ``.toml`` or ``.json`` file as a dict."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        if not path.is_file():
            raise FileNotFoundError(f"no such file: {path}")
        try:
            return json.loads(read_text(path))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from None
    return load_toml(path)


# --------------------------------------------------------------------------- marker trajectories

def _listing(names: Sequence[str], limit: int = 12) -> str:
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


@dataclass
class MarkerTrajectories:
    """Named 3-D marker trajectories.

    Attributes:
        names: the ``M`` marker names.
        points: ``(T, M, 3)`` float64 positions (metres from a calibration by default, the source
            file's units otherwise), NaN where a marker is missing.
        frames: ``(T,)`` frame numbers of the rows in the recording (0-based; default ``0..T-1``).
        frame_rate: frames per second, or ``None`` when unknown.
        errors: optional ``(T, M, C)`` reprojection errors in pixels (NaN where a camera was not used).
        cameras: the ``C`` camera names of ``errors``.
        source: where the data came from (for messages and reports).
        unit: the length unit of ``points`` (``"mm"``, ``"cm"``, ``"m"``) when the source says
            (a C3D file does; a CSV does not: ``None``).
    """

    names: list[str]
    points: np.ndarray
    frames: np.ndarray | None = None
    frame_rate: float | None = None
    errors: np.ndarray | None = None
    cameras: list[str] = field(default_factory=list)
    source: str = "markers"
    unit: str | None = None

    def __post_init__(self):
        self.names = [str(n) for n in self.names]
        self.points = np.asarray(self.points, dtype=np.float64)
        if self.points.ndim != 3 or self.points.shape[2] != 3:
            raise ValueError(f"{self.source}: marker points must be (T, M, 3), got shape {self.points.shape}")
        if len(self.names) != self.points.shape[1]:
            raise ValueError(f"{self.source}: {len(self.names)} names for {self.points.shape[1]} markers")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"{self.source}: marker names must be unique; they repeat: {_listing(self.names)}")
        if np.isinf(self.points).any():
            raise ValueError(f"{self.source}: marker points hold inf; mark missing values with NaN")
        if self.frames is None:
            self.frames = np.arange(self.points.shape[0])
        self.frames = np.asarray(self.frames, dtype=np.int64)
        if self.frames.shape != (self.points.shape[0],):
            raise ValueError(f"{self.source}: frames must be ({self.points.shape[0]},), got {self.frames.shape}")

    @property
    def n_frames(self) -> int:
        return self.points.shape[0]

    def marker(self, name: str) -> np.ndarray:
        """``(T, 3)`` trajectory of one marker."""
        if name not in self.names:
            raise ValueError(f"unknown marker {name!r}; markers: {', '.join(self.names)}")
        return self.points[:, self.names.index(name)]

    def _with(self, names, points, rows) -> MarkerTrajectories:
        errors = None if self.errors is None else self.errors[rows]
        if errors is not None and names is not self.names:
            errors = errors[:, [self.names.index(n) for n in names]]
        return MarkerTrajectories(list(names), points, self.frames[rows], self.frame_rate, errors,
                                  list(self.cameras), self.source, self.unit)

    def select(self, names: Sequence[str]) -> MarkerTrajectories:
        """Only the markers ``names`` (in that order); ``ValueError`` naming unknown ones."""
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise ValueError(f"{self.source}: unknown marker(s) {_listing(unknown)} "
                             f"(markers: {_listing(self.names)})")
        idx = [self.names.index(n) for n in names]
        return self._with(list(names), self.points[:, idx], slice(None))

    def rows(self, start: int | None = None, stop: int | None = None, step: int | None = None) -> MarkerTrajectories:
        """Rows ``start:stop:step`` (positions in this trajectory, not frame numbers)."""
        rows = slice(start, stop, step)
        return self._with(self.names, self.points[rows], rows)

    def save_csv(self, path) -> Path:
        return write_markers_csv(path, self.names, self.points)

    def save_c3d(self, path, *, frame_rate: float | None = None) -> Path:
        """C3D (:func:`write_markers_c3d`) at ``frame_rate`` (default :attr:`frame_rate`)."""
        return write_markers_c3d(path, self.names, self.points, frame_rate=frame_rate or self.frame_rate,
                                 unit=self.unit, first_frame=int(self.frames[0]) if self.n_frames else 0)

    def save_npz(self, path) -> Path:
        payload = {"names": np.array(self.names), "points": self.points, "frames": self.frames,
                   "frame_rate": np.array(np.nan if self.frame_rate is None else self.frame_rate),
                   "cameras": np.array(self.cameras, dtype=str)}
        if self.errors is not None:
            payload["errors"] = self.errors

        def write(stream):
            np.savez_compressed(stream, **payload)

        return atomic_write(path, write)

    @classmethod
    def load_npz(cls, path) -> MarkerTrajectories:
        path = existing_file(path)
        with np.load(path, allow_pickle=False) as data:
            rate = float(data["frame_rate"])
            return cls(names=[str(n) for n in data["names"]], points=data["points"], frames=data["frames"],
                       frame_rate=None if math.isnan(rate) else rate,
                       errors=data.get("errors", None),
                       cameras=[str(c) for c in data["cameras"]], source=str(path))

    @classmethod
    def load_csv(cls, path, frame_rate: float | None = None) -> MarkerTrajectories:
        return read_markers_csv(path, frame_rate=frame_rate)


def _number(value: float) -> str:
    return "NaN" if math.isnan(value) else f"{float(value):.12g}"  # 12 significant digits


def write_markers_csv(path, names: list[str], points) -> Path:
    """Write ``(T, M, 3)`` points as ``<marker>_X,<marker>_Y,<marker>_Z`` columns (NaN as ``NaN``)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[1:] != (len(names), 3):
        raise ValueError(f"points must be (T, {len(names)}, 3) for {len(names)} names, got {points.shape}")
    header = [f"{name}_{axis}" for name in names for axis in "XYZ"]
    rows = ([_number(v) for v in row] for row in points.reshape(points.shape[0], -1))
    return write_csv(path, header, rows)


def _is_marker_header(header: list[str]) -> bool:
    """True for headers made of ``<marker>_X, <marker>_Y, <marker>_Z`` triplets."""
    if not header or len(header) % 3:
        return False
    for i in range(0, len(header), 3):
        stem = header[i][:-2]
        if not stem or header[i:i + 3] != [stem + axis for axis in ("_X", "_Y", "_Z")]:
            return False
    return True


def read_markers_csv(path, *, frame_rate: float | None = None) -> MarkerTrajectories:
    """A marker CSV written by :func:`write_markers_csv` or AEML's (empty fields and ``NaN`` are
    missing markers; blank lines are skipped); ``ValueError`` naming the line that is not numbers."""
    path = existing_file(path)
    with text_stream(path) as stream:
        reader = csv.reader(stream)
        header = [h.strip() for h in next(reader, None) or []]
        if not _is_marker_header(header):
            raise ValueError(f"{path}: not a marker CSV; expected a header of "
                             f"<marker>_X,<marker>_Y,<marker>_Z triplets")
        rows = []
        for row in reader:
            if not any(v.strip() for v in row):
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}: line {reader.line_num} has {len(row)} fields, expected {len(header)}")
            try:
                rows.append([float(v) if v.strip() else math.nan for v in row])
            except ValueError:
                raise ValueError(f"{path}: line {reader.line_num} has a non-numeric field") from None
    names = [h[:-2] for h in header[::3]]
    points = np.array(rows, dtype=np.float64).reshape(len(rows), len(names), 3)
    return MarkerTrajectories(names, points, frame_rate=frame_rate, source=str(path))


# --------------------------------------------------------------------------- C3D

#: C3D point units and their length in metres (the units C3D files state in ``POINT:UNITS``)
C3D_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def _c3d_labels(point: dict, count: int) -> list[str]:
    """The ``count`` point labels: ``LABELS`` continued by ``LABELS2``, ``LABELS3``, ... (C3D keeps
    255 a parameter); a blank label becomes ``point<k>``, a repeated one gets ``#2``, ``#3``, ..."""
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{k}" for k in range(2, 100)]:
        if key not in point:
            break
        labels += [str(v).strip() for v in point[key]["value"]]
    labels = (labels + [""] * count)[:count]
    out, seen = [], {}
    for k, label in enumerate(labels):
        label = label or f"point{k + 1}"
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label}#{seen[label]}")
    return out


def read_markers_c3d(path) -> MarkerTrajectories:
    """A C3D file's 3-D points as :class:`MarkerTrajectories`, in the file's units (``unit``),
    at its point rate, frames numbered from its first frame; an occluded point (a negative
    residual, which ``ezc3d`` reads as NaN) is missing. ``ValueError`` for a file that is not C3D."""
    import ezc3d

    path = existing_file(path)
    try:
        content = ezc3d.c3d(str(path))
    except (RuntimeError, OSError, ValueError, IndexError) as error:  # ezc3d's errors on a bad file
        raise ValueError(f"{path}: not a readable C3D file ({error})") from None
    point = content["parameters"]["POINT"]
    data = np.asarray(content["data"]["points"], dtype=np.float64)  # (4, M, T), homogeneous
    points = np.ascontiguousarray(data[:3].transpose(2, 1, 0))  # (T, M, 3)
    residuals = content["data"]["meta_points"]["residuals"]
    if residuals.size:
        points[np.asarray(residuals[0]).T < 0] = np.nan
    points[~np.isfinite(points).all(-1)] = np.nan
    rate = float(np.ravel(point["RATE"]["value"])[0]) if "RATE" in point else math.nan
    unit = str(np.ravel(point["UNITS"]["value"])[0]).strip() if "UNITS" in point else ""
    first = int(content["header"]["points"]["first_frame"])
    return MarkerTrajectories(_c3d_labels(point, points.shape[1]), points,
                              frames=first + np.arange(points.shape[0]),
                              frame_rate=rate if math.isfinite(rate) and rate > 0 else None, source=str(path),
                              unit=unit or None)


def write_markers_c3d(path, names: list[str], points, *, frame_rate: float | None, unit: str | None = None,
                      first_frame: int = 0) -> Path:
    """Write ``(T, M, 3)`` points as a C3D file (atomically) at ``frame_rate`` (Hz), with
    ``POINT:UNITS`` ``unit`` where known; a NaN point is written as occluded (residual -1).

    Raises:
        ValueError: bad shape, or no frame rate (C3D must state one).
    """
    import ezc3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[1:] != (len(names), 3):
        raise ValueError(f"points must be (T, {len(names)}, 3) for {len(names)} names, got {points.shape}")
    if frame_rate is None or not (math.isfinite(frame_rate) and frame_rate > 0):
        raise ValueError(f"{path}: a C3D file needs the frame rate; the markers' is unknown (give one)")
    content = ezc3d.c3d()
    content["parameters"]["POINT"]["RATE"]["value"] = [float(frame_rate)]
    content["parameters"]["POINT"]["LABELS"]["value"] = tuple(str(n) for n in names)
    if unit:
        content.add_parameter("POINT", "UNITS", str(unit))
    occluded = ~np.isfinite(points).all(-1).T  # (M, T)
    data = np.ones((4, points.shape[1], points.shape[0]))
    data[:3] = points.transpose(2, 1, 0)
    data[:3, occluded] = np.nan
    content["data"]["points"] = data
    # the standard's occlusion mark, a residual of -1 (ezc3d then writes the point as 0, 0, 0)
    content["data"]["meta_points"] = {"residuals": np.where(occluded, -1.0, 0.0)[None],
                                      "camera_masks": np.zeros((7,) + occluded.shape, dtype=bool)}
    content["header"]["points"]["first_frame"] = int(first_frame)
    return atomic_write_path(path, lambda temporary: content.write(temporary))


def read_markers(path, *, frame_rate: float | None = None) -> MarkerTrajectories:
    """A marker file by its extension: ``.c3d`` (:func:`read_markers_c3d`; its own rate unless
    ``frame_rate`` is given), ``.npz`` (:meth:`MarkerTrajectories.load_npz`), else CSV."""
    suffix = Path(path).suffix.lower()
    if suffix == ".c3d":
        markers = read_markers_c3d(path)
        if frame_rate is not None:
            markers.frame_rate = float(frame_rate)
        return markers
    if suffix == ".npz":
        return MarkerTrajectories.load_npz(path)
    return read_markers_csv(path, frame_rate=frame_rate)


def write_markers(path, markers: MarkerTrajectories) -> Path:
    """``markers`` to ``path`` in the format of its extension: ``.c3d``, ``.npz``, else CSV."""
    suffix = Path(path).suffix.lower()
    if suffix == ".c3d":
        return markers.save_c3d(path)
    if suffix == ".npz":
        return markers.save_npz(path)
    return markers.save_csv(path)
