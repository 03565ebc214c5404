"""Marker trajectories and the map from marker names to skeleton points.

A :class:`MarkerTrajectory` is the plain data type the fitting stage takes: marker names and
positions ``(T, M, 3)`` with NaN for a marker not seen in a frame. Marker CSVs are read with the
table reader of :mod:`torch_gpdm.datasets` (the AEML format ``<marker>_X,_Y,_Z``), keeping the
gaps, because the fit ignores missing markers frame by frame instead of dropping frames.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from torch_gpdm.datasets import existing_file, is_marker_header, read_table

from .dh import KinematicTree, _listing
from .skeletons import AEML_BAT_MARKERS

__all__ = ["MarkerTrajectory", "load_marker_map", "read_marker_csv", "resolve_markers"]


@dataclass
class MarkerTrajectory:
    """Named 3-D markers over time.

    Attributes:
        names: ``M`` marker names.
        positions: ``(T, M, 3)`` float64, NaN where a marker is missing.
        frame_index: ``(T,)`` 0-based frame numbers in the source file.
        source: where the data came from (for messages and reports).
    """

    names: list[str]
    positions: np.ndarray
    frame_index: np.ndarray = field(default=None)
    source: str = "markers"

    def __post_init__(self) -> None:
        self.names = [str(n) for n in self.names]
        self.positions = np.asarray(self.positions, dtype=np.float64)
        if self.positions.ndim != 3 or self.positions.shape[2] != 3:
            raise ValueError(f"{self.source}: marker positions must be (T, M, 3), got shape {self.positions.shape}")
        if self.positions.shape[1] != len(self.names):
            raise ValueError(f"{self.source}: {len(self.names)} marker names for {self.positions.shape[1]} markers")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"{self.source}: marker names repeat: {_listing(self.names)}")
        if np.isinf(self.positions).any():
            raise ValueError(f"{self.source}: marker positions hold inf; mark missing values with NaN")
        if self.frame_index is None:
            self.frame_index = np.arange(self.positions.shape[0])
        self.frame_index = np.asarray(self.frame_index, dtype=np.int64)
        if self.frame_index.shape != (self.positions.shape[0],):
            raise ValueError(f"{self.source}: frame_index must be ({self.positions.shape[0]},), "
                             f"got {self.frame_index.shape}")

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    def select(self, names: Sequence[str]) -> MarkerTrajectory:
        """Only the markers ``names`` (in that order); ``ValueError`` naming unknown ones."""
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise ValueError(f"{self.source}: unknown marker(s) {_listing(unknown)} "
                             f"(markers: {_listing(self.names)})")
        idx = [self.names.index(n) for n in names]
        return MarkerTrajectory(list(names), self.positions[:, idx], self.frame_index, self.source)

    def frames(self, start: int | None = None, stop: int | None = None) -> MarkerTrajectory:
        """Rows ``start:stop`` (positions in this trajectory, not file frame numbers)."""
        rows = slice(start, stop)
        return MarkerTrajectory(self.names, self.positions[rows], self.frame_index[rows], self.source)


def read_marker_csv(path) -> MarkerTrajectory:
    """An AEML-style marker CSV (``<marker>_X,<marker>_Y,<marker>_Z`` columns, NaN gaps)."""
    path = existing_file(path)
    header, data = read_table(path, ",")
    if not is_marker_header(header):
        raise ValueError(f"{path}: not a marker CSV; expected a header of <marker>_X,<marker>_Y,<marker>_Z triplets")
    names = [h[:-2] for h in header[::3]]
    return MarkerTrajectory(names, data.reshape(data.shape[0], len(names), 3), source=str(path))


def load_marker_map(path) -> dict[str, str]:
    """A marker -> point map from JSON (``{"shdR": "shoulder_R", ...}``) or TOML (``shdR =
    "shoulder_R"``, or the same under a ``[markers]`` table)."""
    path = existing_file(path)
    text = path.read_text()
    if path.suffix.lower() == ".toml":
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            raise ValueError(f"{path}: reading TOML needs Python >= 3.11; give the marker map as JSON") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path}: not valid TOML: {error}") from error
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from error
    if isinstance(data, Mapping) and set(data) == {"markers"}:
        data = data["markers"]
    if not isinstance(data, Mapping) or not all(isinstance(v, str) for v in data.values()):
        raise ValueError(f"{path}: a marker map is a table of marker name -> point name strings")
    return {str(k): v for k, v in data.items()}


def resolve_markers(tree: KinematicTree, available: Sequence[str], *, markers: Sequence[str] | None = None,
                    mapping: Mapping[str, str] | None = None) -> tuple[list[str], list[str]]:
    """Which markers drive which points: ``(marker names, point names)``, paired.

    Args:
        tree: the skeleton.
        available: the markers the recording has.
        markers: the markers to use; default every available marker whose mapped point the
            tree has (a left-wing marker is silently unused by a right-wing skeleton).
        mapping: marker -> point name; default :data:`AEML_BAT_MARKERS`, and a marker named
            like a point of the tree maps to it.
    Raises:
        ValueError naming markers that are not in the recording, have no mapping or map to a
        point the tree lacks, or when no marker maps to the tree at all.
    """
    mapping = dict(AEML_BAT_MARKERS if mapping is None else mapping)
    points = set(tree.point_names)

    def point_of(name: str) -> str | None:
        if name in mapping:
            return mapping[name]
        return name if name in points else None

    if markers is not None:
        markers = list(markers)
        missing = [m for m in markers if m not in available]
        if missing:
            raise ValueError(f"unknown marker(s) {_listing(missing)}: not in the recording "
                             f"(markers: {_listing(available)})")
        unmapped = [m for m in markers if point_of(m) is None]
        if unmapped:
            raise ValueError(f"marker(s) {_listing(unmapped)} have no skeleton point; give a marker map "
                             f"(points of {tree.name}: {_listing(tree.point_names)})")
        foreign = [f"{m} -> {point_of(m)}" for m in markers if point_of(m) not in points]
        if foreign:
            raise ValueError(f"marker(s) map to points {tree.name} does not have: {_listing(foreign)} "
                             f"(points: {_listing(tree.point_names)})")
    else:
        markers = [m for m in available if point_of(m) in points]
        if not markers:
            raise ValueError(f"none of the recording's markers ({_listing(available)}) maps to a point of "
                             f"{tree.name} ({_listing(tree.point_names)}); give a marker map")
    used = [point_of(m) for m in markers]
    repeated = sorted({p for p in used if used.count(p) > 1})
    if repeated:
        raise ValueError(f"several markers map to the same point(s): {_listing(repeated)}")
    return markers, used


def as_tensor(trajectory: MarkerTrajectory, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """``(T, M, 3)`` tensor of the positions (NaN kept)."""
    return torch.as_tensor(trajectory.positions, dtype=dtype, device=device)
