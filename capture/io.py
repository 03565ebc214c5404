"""Files: a small TOML writer, manifests, and named 3-D marker trajectories (CSV / NPZ).

Atomic output (``atomic_write``, ``write_csv``, ``write_json``) comes from :mod:`capture.files`,
re-exported here so that every file ``capture`` writes is renamed into place only once complete.

The marker CSV has the layout of the AEML bat data (``<marker>_X,<marker>_Y,<marker>_Z`` columns,
one row per frame, ``NaN`` where a marker is missing, no time column), so ``kinematics`` and
``torch_gpdm.datasets.load_bat_csv`` read it directly.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .files import atomic_write, write_csv
from .files import write_json as _write_json

__all__ = [
    "MarkerTrajectories",
    "atomic_write",
    "dump_toml",
    "load_manifest_file",
    "load_toml",
    "read_markers_csv",
    "write_csv",
    "write_json",
    "write_markers_csv",
    "write_toml",
]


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
    """Pretty JSON, atomically (:func:`capture.files.write_json`); numpy values become plain numbers."""
    return _write_json(path, _plain(payload))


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


def dump_toml(data: dict) -> str:
    """TOML text of a nested dict of tables, arrays of tables and plain values (``None`` is skipped)."""
    lines: list[str] = []
    _dump_table(lines, "", data)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_toml(path, data: dict) -> Path:
    """``dump_toml(data)`` written atomically."""
    text = dump_toml(data)
    return atomic_write(path, lambda stream: stream.write(text), binary=False)


def load_toml(path) -> dict:
    """Parse a TOML file (``tomllib`` on Python >= 3.11, else the ``tomli`` package)."""
    path = Path(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise ModuleNotFoundError(f"reading {path} needs Python >= 3.11 or the 'tomli' package; "
                                      "or write the manifest as JSON") from None
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with open(path, "rb") as stream:
            return tomllib.load(stream)
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None


def load_manifest_file(path) -> dict:
    """A ``.toml`` or ``.json`` file as a dict."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        if not path.is_file():
            raise FileNotFoundError(f"no such file: {path}")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from None
    return load_toml(path)


# --------------------------------------------------------------------------- marker trajectories

@dataclass
class MarkerTrajectories:
    """Named 3-D marker trajectories.

    Attributes:
        names: the ``M`` marker names.
        points: ``(T, M, 3)`` positions in the calibration's units (metres by default), NaN where
            a marker was not reconstructed.
        frames: ``(T,)`` session frame indices of the rows.
        frame_rate: frames per second, or ``None`` when unknown.
        errors: optional ``(T, M, C)`` reprojection errors in pixels (NaN where a camera was not used).
        cameras: the ``C`` camera names of ``errors``.
    """

    names: list[str]
    points: np.ndarray
    frames: np.ndarray | None = None
    frame_rate: float | None = None
    errors: np.ndarray | None = None
    cameras: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float64)
        if self.points.ndim != 3 or self.points.shape[2] != 3:
            raise ValueError(f"points must be (T, M, 3), got shape {self.points.shape}")
        if len(self.names) != self.points.shape[1]:
            raise ValueError(f"{len(self.names)} names for {self.points.shape[1]} markers")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"marker names must be unique: {self.names}")
        if self.frames is None:
            self.frames = np.arange(self.points.shape[0])
        self.frames = np.asarray(self.frames, dtype=np.int64)
        if self.frames.shape != (self.points.shape[0],):
            raise ValueError(f"frames must be ({self.points.shape[0]},), got {self.frames.shape}")

    @property
    def n_frames(self) -> int:
        return self.points.shape[0]

    def marker(self, name: str) -> np.ndarray:
        """``(T, 3)`` trajectory of one marker."""
        if name not in self.names:
            raise ValueError(f"unknown marker {name!r}; markers: {', '.join(self.names)}")
        return self.points[:, self.names.index(name)]

    def save_csv(self, path) -> Path:
        return write_markers_csv(path, self.names, self.points)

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
        with np.load(path, allow_pickle=False) as data:
            rate = float(data["frame_rate"])
            return cls(names=[str(n) for n in data["names"]], points=data["points"], frames=data["frames"],
                       frame_rate=None if math.isnan(rate) else rate,
                       errors=data.get("errors", None),
                       cameras=[str(c) for c in data["cameras"]])

    @classmethod
    def load_csv(cls, path, frame_rate: float | None = None) -> MarkerTrajectories:
        names, points = read_markers_csv(path)
        return cls(names=names, points=points, frame_rate=frame_rate)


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


def read_markers_csv(path) -> tuple[list[str], np.ndarray]:
    """Names and ``(T, M, 3)`` points of a marker CSV written by ``write_markers_csv`` (or AEML's)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    with open(path, newline="") as stream:
        reader = csv.reader(stream)
        header = next(reader, None)
        if not header or len(header) % 3 or any(
                not h.endswith(f"_{a}") for h, a in zip(header, "XYZ" * (len(header) // 3))):
            raise ValueError(f"{path}: expected a header of <marker>_X,<marker>_Y,<marker>_Z columns")
        rows = [[float(v) if v.strip() else math.nan for v in row] for row in reader if row]
    names = [h[:-2] for h in header[::3]]
    points = np.array(rows, dtype=np.float64).reshape(len(rows), len(names), 3)
    return names, points
