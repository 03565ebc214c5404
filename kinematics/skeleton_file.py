"""The skeleton file: a kinematic tree with its current parameter values, as TOML or JSON.

One table per link (its DH rows, its origin, the points it carries) and the segments whose
lengths calibration estimates; angles in degrees by default. Written atomically, read back
bit for bit (:func:`save_skeleton`, :func:`load_skeleton`); :func:`load_skeleton` also reads a
DH-table CSV (:mod:`kinematics.dh_table`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import torch

from capture.files import parse_toml, read_text, write_json, write_toml

from .dh import DHJoint, KinematicTree, Link, Segment
from .dh_table import read_dh_csv
from .skeletons import BUILTIN_SKELETONS, builtin_skeleton
from .transforms import angle_scale

__all__ = ["FORMAT", "VERSION", "load_skeleton", "resolve_skeleton", "save_skeleton", "skeleton_from_dict",
           "skeleton_to_dict"]

FORMAT = "kinematics-skeleton"
VERSION = 1
_TOP_KEYS = {"format", "version", "name", "length_unit", "angle_unit", "base", "links", "segments"}
_LINK_KEYS = {"name", "parent", "parent_frame", "origin_xyz", "origin_rpy", "joints", "points"}
_JOINT_KEYS = {"name", "type", "convention", "theta", "d", "a", "alpha", "lower", "upper"}
_SEGMENT_KEYS = {"name", "frame", "param", "between"}


def skeleton_to_dict(tree: KinematicTree, *, angle_unit: str = "deg") -> dict:
    """A plain dict (the file format) of ``tree`` with its current parameter values."""
    scale = 1.0 / angle_scale(angle_unit, tree.name)
    links = []
    for link in tree.links():
        joints = []
        for j in link.joints:
            entry = {"name": j.name, "type": j.type}
            if j.convention != "standard":
                entry["convention"] = j.convention
            entry.update(theta=j.theta * scale, d=j.d, a=j.a, alpha=j.alpha * scale)
            if j.type != "fixed":
                unit = scale if j.type == "revolute" else 1.0
                if math.isfinite(j.lower):
                    entry["lower"] = j.lower * unit
                if math.isfinite(j.upper):
                    entry["upper"] = j.upper * unit
            joints.append(entry)
        entry = {"name": link.name}
        if link.parent is not None:
            entry["parent"] = link.parent
        if link.parent_frame is not None:
            entry["parent_frame"] = link.parent_frame
        if link.has_origin:
            entry["origin_xyz"] = list(link.origin_xyz)
            entry["origin_rpy"] = [v * scale for v in link.origin_rpy]
        entry["joints"] = joints
        if link.points:
            entry["points"] = {p: {"offset": list(spec["offset"]), "frame": spec["frame"]}
                               for p, spec in link.points.items()}
        links.append(entry)
    out = {"format": FORMAT, "version": VERSION, "name": tree.name}
    if tree.length_unit:
        out["length_unit"] = tree.length_unit
    out["angle_unit"] = angle_unit
    if tree._has_base:
        out["base"] = tree.base.cpu().tolist()
    out["links"] = links
    if tree.segments:
        out["segments"] = [{"name": s.name, "frame": s.frame, "param": s.param, "between": list(s.between)}
                           for s in tree.segments]
    return out


def _check_keys(entry: Mapping, allowed: set, where: str) -> None:
    if not isinstance(entry, Mapping):
        raise TypeError(f"{where}: expected a table, got {type(entry).__name__}")
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} (allowed: {', '.join(sorted(allowed))})")


def _number(value, where: str) -> float:
    """A number from the file (``inf`` allowed for limits); ``ValueError`` naming the key."""
    if isinstance(value, bool):
        raise ValueError(f"{where} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a number, got {value!r}") from None
    if math.isnan(number):
        raise ValueError(f"{where} is NaN")
    return number


def _triple(value, where: str) -> tuple[float, float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
        raise ValueError(f"{where} must be three numbers, got {value!r}")
    return tuple(_number(v, where) for v in value)


def skeleton_from_dict(data: Mapping, *, source: str = "skeleton", dtype: torch.dtype = torch.float64) -> KinematicTree:
    """Build a tree from the file format (see :func:`skeleton_to_dict`); ``ValueError`` naming
    unknown keys, missing names, missing parents and cycles."""
    _check_keys(data, _TOP_KEYS, source)
    if data.get("format", FORMAT) != FORMAT:
        raise ValueError(f"{source}: format is {data.get('format')!r}, expected {FORMAT!r}")
    if int(data.get("version", VERSION)) > VERSION:
        raise ValueError(f"{source}: file version {data['version']} is newer than this reader ({VERSION})")
    scale = angle_scale(data.get("angle_unit", "deg"), source)
    if "links" not in data or not data["links"]:
        raise ValueError(f"{source}: no links")
    links = []
    for i, entry in enumerate(data["links"]):
        where = f"{source}: link {entry.get('name', i) if isinstance(entry, Mapping) else i}"
        _check_keys(entry, _LINK_KEYS, where)
        if "name" not in entry:
            raise ValueError(f"{where}: missing 'name'")
        joints = []
        for j, jentry in enumerate(entry.get("joints", [])):
            jwhere = f"{where}: joint {jentry.get('name', j) if isinstance(jentry, Mapping) else j}"
            _check_keys(jentry, _JOINT_KEYS, jwhere)
            if "name" not in jentry:
                raise ValueError(f"{jwhere}: missing 'name'")
            kind = jentry.get("type", "revolute")
            unit = scale if kind == "revolute" else 1.0

            def number(key: str, default: float, jwhere=jwhere, jentry=jentry) -> float:
                return _number(jentry.get(key, default), f"{jwhere}: {key}")

            joints.append(DHJoint(
                jentry["name"], kind, number("theta", 0.0) * scale, number("d", 0.0), number("a", 0.0),
                number("alpha", 0.0) * scale, number("lower", -math.inf) * unit, number("upper", math.inf) * unit,
                jentry.get("convention", "standard")))
        points = {}
        for pname, spec in dict(entry.get("points", {})).items():
            if isinstance(spec, Mapping):
                _check_keys(spec, {"offset", "frame"}, f"{where}: point {pname}")
            points[pname] = spec
        links.append(Link(entry["name"], joints, entry.get("parent"), entry.get("parent_frame"),
                          _triple(entry.get("origin_xyz", (0.0, 0.0, 0.0)), f"{where}: origin_xyz"),
                          tuple(v * scale for v in _triple(entry.get("origin_rpy", (0.0, 0.0, 0.0)),
                                                          f"{where}: origin_rpy")), points))
    segments = []
    for entry in data.get("segments", []):
        _check_keys(entry, _SEGMENT_KEYS, f"{source}: segment")
        segments.append(Segment(entry["name"], entry["frame"], entry["param"], tuple(entry["between"])))
    return KinematicTree(links, name=str(data.get("name", Path(source).stem)), segments=segments,
                         base=data.get("base"), length_unit=data.get("length_unit"), dtype=dtype)


def save_skeleton(tree: KinematicTree, path, *, angle_unit: str = "deg") -> Path:
    """Write ``tree`` as TOML (``.toml``) or JSON (``.json``), atomically."""
    path = Path(path)
    data = skeleton_to_dict(tree, angle_unit=angle_unit)
    if path.suffix.lower() == ".toml":
        header = f"# {FORMAT} v{VERSION}: links with DH rows; angles in {data.get('angle_unit', 'deg')}"
        return write_toml(path, data, header=header)
    if path.suffix.lower() == ".json":
        return write_json(path, data)
    raise ValueError(f"{path}: skeleton files are .toml or .json")


def load_skeleton(path, *, dtype: torch.dtype = torch.float64) -> KinematicTree:
    """Read a skeleton from TOML, JSON or a DH-table CSV (see :func:`read_dh_csv`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"skeleton file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_dh_csv(path, dtype=dtype)
    text = read_text(path)
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from error
    elif suffix == ".toml":
        data = parse_toml(text, str(path))
    else:
        raise ValueError(f"{path}: skeleton files are .toml, .json or .csv (a DH table)")
    return skeleton_from_dict(data, source=str(path), dtype=dtype)


def resolve_skeleton(spec: str, *, dtype: torch.dtype = torch.float64) -> KinematicTree:
    """A built-in skeleton by name (:data:`~kinematics.skeletons.BUILTIN_SKELETONS`) or a skeleton file
    (``.toml``, ``.json`` or a DH-table ``.csv``); ``ValueError`` naming what ``spec`` is not."""
    if spec in BUILTIN_SKELETONS:
        return builtin_skeleton(spec)
    path = Path(spec)
    if not path.suffix:
        raise ValueError(f"--skeleton {spec!r} is neither a built-in skeleton ({', '.join(BUILTIN_SKELETONS)}) "
                         "nor a .toml/.json/.csv file")
    try:
        return load_skeleton(path, dtype=dtype)
    except TypeError as error:  # a malformed table in the file
        raise ValueError(f"{path}: {error}") from error
