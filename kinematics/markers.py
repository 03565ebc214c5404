"""The map from marker names to skeleton points.

The markers themselves come as :class:`capture.files.MarkerTrajectories` (names and positions
``(T, M, 3)``, NaN for a marker not seen in a frame; read from the AEML CSV layout by
:func:`capture.files.read_markers_csv`), gaps kept, because the fit ignores missing markers frame
by frame instead of dropping frames.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence

import torch

from capture.files import MarkerTrajectories, existing_file, parse_toml, read_text

from .dh import KinematicTree, listing
from .skeletons import AEML_BAT_MARKERS

__all__ = ["as_tensor", "load_marker_map", "resolve_markers"]


def load_marker_map(path) -> dict[str, str]:
    """A marker -> point map from JSON (``{"shdR": "shoulder_R", ...}``) or TOML (``shdR =
    "shoulder_R"``, or the same under a ``[markers]`` table)."""
    path = existing_file(path)
    text = read_text(path)
    if path.suffix.lower() == ".toml":
        data = parse_toml(text, str(path))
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
    mapping_given = None if mapping is None else dict(mapping)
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
            raise ValueError(f"unknown marker(s) {listing(missing)}: not in the recording "
                             f"(markers: {listing(available)})")
        unmapped = [m for m in markers if point_of(m) is None]
        if unmapped:
            raise ValueError(f"marker(s) {listing(unmapped)} have no skeleton point; give a marker map "
                             f"(points of {tree.name}: {listing(tree.point_names)})")
        foreign = [f"{m} -> {point_of(m)}" for m in markers if point_of(m) not in points]
        if foreign:
            raise ValueError(f"marker(s) map to points {tree.name} does not have: {listing(foreign)} "
                             f"(points: {listing(tree.point_names)})")
    else:
        markers = [m for m in available if point_of(m) in points]
        if not markers:
            raise ValueError(f"none of the recording's markers ({listing(available)}) maps to a point of "
                             f"{tree.name} ({listing(tree.point_names)}); give a marker map")
    if mapping_given:
        absent = [m for m in mapping_given if m not in available]
        foreign = [f"{m} -> {p}" for m, p in mapping_given.items() if p not in points]
        if foreign:
            raise ValueError(f"the marker map sends marker(s) to points {tree.name} does not have: {listing(foreign)} "
                             f"(points: {listing(tree.point_names)})")
        if absent:
            warnings.warn(f"the marker map names marker(s) the recording does not have: {listing(absent)} "
                          f"(markers: {listing(available)}); only {len(markers)} marker(s) are used", UserWarning,
                          stacklevel=2)
        if absent and len(markers) < 3:
            raise ValueError(f"only {len(markers)} marker(s) ({listing(markers)}) map to {tree.name} through the "
                             "marker map; a pose needs at least 3 (does the map name this recording's markers?)")
    used = [point_of(m) for m in markers]
    repeated = sorted({p for p in used if used.count(p) > 1})
    if repeated:
        raise ValueError(f"several markers map to the same point(s): {listing(repeated)}")
    return markers, used


def as_tensor(trajectory: MarkerTrajectories, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """``(T, M, 3)`` tensor of the positions (NaN kept)."""
    return torch.as_tensor(trajectory.points, dtype=dtype, device=device)
