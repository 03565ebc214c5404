"""The built-in bat skeleton, skeleton files (TOML / JSON), DH tables (CSV) and URDF export.

The bat follows the Brown lab's model: a floating base expressed with DH rows (3 translations,
then yaw, pitch and roll), the body split into two rigid bodies (thorax with sternum, lumbar and
shoulder points; pelvis with the hips) joined by one rotational DOF at the base of the tail, and
for each wing the humerus (shoulder, 3 DOF), radius (elbow, 1), hand (wrist, 1), metacarpals of
digits 3, 4, 5 (2 DOF each: spread in the hand plane and flexion out of it) and two phalanges per
digit (1 DOF each); legs (hip 3 DOF, knee 1) are optional. Lengths default to the medians of the
nine Cynopterus trials of the AEML data (cm) and are usually re-estimated from the recording
being fitted (:func:`kinematics.calibration.calibrate_lengths`).

Anatomical frame of the thorax: x cranial (forward), y to the left, z dorsal (up). The frames of
the shoulders put the singular direction of the 3-DOF ball joint along the body's lateral axis,
where a bat's humerus does not point in flight.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from torch_gpdm.files import atomic_write

from .dh import DHJoint, KinematicTree, Link, Segment
from .transforms import (
    dh_modified,
    dh_standard,
    make_transform,
    matrix_to_rpy,
    rpy_to_matrix,
)

__all__ = [
    "AEML_BAT_MARKERS",
    "BAT_LENGTHS",
    "BUILTIN_SKELETONS",
    "bat_skeleton",
    "bat_wing",
    "builtin_skeleton",
    "load_skeleton",
    "read_dh_csv",
    "save_skeleton",
    "skeleton_from_dict",
    "skeleton_to_dict",
    "to_urdf",
    "write_dh_csv",
]

_DEG = math.pi / 180.0

#: median segment lengths (cm) of the 9 Cynopterus trials (PROVENANCE.md of the AEML data);
#: the femur (hip-knee, not in that table) is the median of trials 02 and 04.
BAT_LENGTHS: dict[str, float] = {
    "humerus": 3.66, "radius": 6.30,
    "metacarpal3": 3.79, "phalanx3_1": 2.86, "phalanx3_2": 3.23,
    "metacarpal4": 3.55, "phalanx4_1": 2.21, "phalanx4_2": 2.37,
    "metacarpal5": 3.85, "phalanx5_1": 1.93, "phalanx5_2": 2.16,
    "femur": 1.90, "tibia": 2.92,
}
# thorax points (cm, thorax frame): medians of Cynopterus trials 02, 04, 05 in a frame built from
# the sternum, lumbar and vertical axes (a starting guess; calibration refines it)
_STERNUM = (0.0, 0.0, 0.0)
_LUMBAR = (-2.25, 0.0, 0.0)
_SHOULDER_R = (0.62, -1.06, -1.33)
_HIP_R_FROM_LUMBAR = (-2.25, -0.93, -0.30)
_DIGIT_SPREAD = {3: -20.0, 4: -55.0, 5: -95.0}  # degrees, in the hand plane, from the forearm line

#: marker names of the AEML bat recordings (``../shared/data/bat_brown_aeml_kinematics``) -> points
AEML_BAT_MARKERS: dict[str, str] = {"str": "sternum", "lmb": "lumbar"}
for _s in ("R", "L"):
    AEML_BAT_MARKERS.update({f"shd{_s}": f"shoulder_{_s}", f"elb{_s}": f"elbow_{_s}", f"wst{_s}": f"wrist_{_s}",
                             f"hip{_s}": f"hip_{_s}", f"knee{_s}": f"knee_{_s}", f"ank{_s}": f"ankle_{_s}"})
    for _k in (3, 4, 5):
        AEML_BAT_MARKERS.update({f"mcp{_k}{_s}": f"mcp{_k}_{_s}", f"ip{_k}{_s}": f"ip{_k}_{_s}",
                                 f"t{_k}{_s}": f"tip{_k}_{_s}"})


def _rpy(columns: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """URDF rpy of the rotation whose columns (x, y, z axes) are given."""
    rot = torch.tensor(columns, dtype=torch.float64).T
    return tuple(matrix_to_rpy(rot).tolist())


def _shoulder_frame(side: str):
    """Columns of the shoulder's base frame in thorax axes: z lateral (the ball joint's singular
    direction), x caudal (the humerus at zero pose), y = z x x."""
    if side == "R":
        return [(-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, -1.0, 0.0)]
    return [(-1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)]


def _length(lengths: Mapping[str, float], key: str, side: str) -> float:
    return float(lengths.get(f"{key}_{side}", lengths.get(key, BAT_LENGTHS[key])))


def _wing_links(side: str, parent: str, origin_xyz, origin_rpy, lengths) -> tuple[list[Link], list[Segment]]:
    s = side
    deg = _DEG
    hum, rad = _length(lengths, "humerus", s), _length(lengths, "radius", s)
    links = [
        Link(f"humerus_{s}", [
            DHJoint(f"shoulder_{s}_flap", "revolute", 0.0, 0.0, 0.0, -90 * deg),
            DHJoint(f"shoulder_{s}_abduction", "revolute", 90 * deg, 0.0, 0.0, 90 * deg, -85 * deg, 85 * deg),
            DHJoint(f"shoulder_{s}_rotation", "revolute", 180 * deg, hum, 0.0, 90 * deg),
        ], parent=parent, origin_xyz=origin_xyz, origin_rpy=origin_rpy, points={f"elbow_{s}": (0.0, 0.0, 0.0)}),
        Link(f"radius_{s}", [
            DHJoint(f"elbow_{s}_flexion", "revolute", 0.0, 0.0, rad, -90 * deg, -89 * deg, 89 * deg),
        ], parent=f"humerus_{s}", points={f"wrist_{s}": (0.0, 0.0, 0.0)}),
        Link(f"hand_{s}", [
            DHJoint(f"wrist_{s}_flexion", "revolute", 0.0, 0.0, 0.0, 90 * deg, -80 * deg, 80 * deg),
        ], parent=f"radius_{s}"),
    ]
    segments = [Segment(f"humerus_{s}", f"shoulder_{s}_rotation", "d", (f"shoulder_{s}", f"elbow_{s}")),
                Segment(f"radius_{s}", f"elbow_{s}_flexion", "a", (f"elbow_{s}", f"wrist_{s}"))]
    for k in (3, 4, 5):
        mc = _length(lengths, f"metacarpal{k}", s)
        p1, p2 = _length(lengths, f"phalanx{k}_1", s), _length(lengths, f"phalanx{k}_2", s)
        spread = _DIGIT_SPREAD[k] * deg
        links += [
            Link(f"metacarpal{k}_{s}", [
                DHJoint(f"cmc{k}_{s}_spread", "revolute", spread, 0.0, 0.0, -90 * deg,
                        spread - 120 * deg, spread + 120 * deg),
                DHJoint(f"cmc{k}_{s}_flexion", "revolute", 0.0, 0.0, mc, 0.0, -85 * deg, 85 * deg),
            ], parent=f"hand_{s}", points={f"mcp{k}_{s}": (0.0, 0.0, 0.0)}),
            Link(f"phalanx{k}_1_{s}", [
                DHJoint(f"mcp{k}_{s}_flexion", "revolute", 0.0, 0.0, p1, 0.0, -150 * deg, 150 * deg),
            ], parent=f"metacarpal{k}_{s}", points={f"ip{k}_{s}": (0.0, 0.0, 0.0)}),
            Link(f"phalanx{k}_2_{s}", [
                DHJoint(f"ip{k}_{s}_flexion", "revolute", 0.0, 0.0, p2, 0.0, -150 * deg, 150 * deg),
            ], parent=f"phalanx{k}_1_{s}", points={f"tip{k}_{s}": (0.0, 0.0, 0.0)}),
        ]
        segments += [
            Segment(f"metacarpal{k}_{s}", f"cmc{k}_{s}_flexion", "a", (f"wrist_{s}", f"mcp{k}_{s}")),
            Segment(f"phalanx{k}_1_{s}", f"mcp{k}_{s}_flexion", "a", (f"mcp{k}_{s}", f"ip{k}_{s}")),
            Segment(f"phalanx{k}_2_{s}", f"ip{k}_{s}_flexion", "a", (f"ip{k}_{s}", f"tip{k}_{s}")),
        ]
    return links, segments


def _translation_rows(prefix: str) -> list[DHJoint]:
    """Three prismatic DH rows moving along the base's x, y and z axes (in that order); with the
    link origin ``rpy = (0, 90 deg, 0)`` the last frame is rotated by :data:`_TRANSLATION_END`."""
    deg = _DEG
    return [
        DHJoint(f"{prefix}_x", "prismatic", 180 * deg, 0.0, 0.0, 90 * deg),
        DHJoint(f"{prefix}_y", "prismatic", -90 * deg, 0.0, 0.0, -90 * deg),
        DHJoint(f"{prefix}_z", "prismatic", 180 * deg, 0.0, 0.0, 0.0),
    ]


_TRANSLATION_ORIGIN_RPY = (0.0, 90 * _DEG, 0.0)


def _translation_end_rotation() -> torch.Tensor:
    rot = rpy_to_matrix(torch.tensor(_TRANSLATION_ORIGIN_RPY, dtype=torch.float64))
    for row in _translation_rows("t"):
        rot = rot @ dh_standard(torch.tensor(row.theta, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64),
                                torch.tensor(0.0, dtype=torch.float64),
                                torch.tensor(row.alpha, dtype=torch.float64))[:3, :3]
    return rot


def bat_skeleton(*, wings: Sequence[str] = ("R", "L"), legs: Sequence[str] = ("R", "L"), tail: bool = True,
                 lengths: Mapping[str, float] | None = None, dtype: torch.dtype = torch.float64) -> KinematicTree:
    """The whole bat: floating base (6 DOF as DH rows), thorax, optional pelvis behind one tail
    DOF, the given wings (17 DOF each) and legs (4 DOF each, on the pelvis; needs ``tail``).

    ``lengths`` overrides :data:`BAT_LENGTHS` entries, per side (``"humerus_R"``) or for both
    (``"humerus"``). Units: cm (the AEML Cynopterus data).
    """
    lengths = dict(lengths or {})
    deg = _DEG
    for side in tuple(wings) + tuple(legs):
        if side not in ("R", "L"):
            raise ValueError(f"bat_skeleton: sides are 'R' and 'L', got {side!r}")
    if legs and not tail:
        raise ValueError("bat_skeleton: legs hang from the pelvis, which needs tail=True")
    root = Link("root", _translation_rows("body") + [
        DHJoint("body_yaw", "revolute", 180 * deg, 0.0, 0.0, 90 * deg),
        DHJoint("body_pitch", "revolute", -90 * deg, 0.0, 0.0, 90 * deg, -85 * deg, 85 * deg),
        DHJoint("body_roll", "revolute", 180 * deg, 0.0, 0.0, -90 * deg),
    ], origin_rpy=_TRANSLATION_ORIGIN_RPY)
    thorax_points = {"sternum": _STERNUM, "lumbar": _LUMBAR}
    for side in wings:
        x, y, z = _SHOULDER_R
        thorax_points[f"shoulder_{side}"] = (x, y if side == "R" else -y, z)
    links = [root, Link("thorax", [DHJoint("thorax", "fixed", -90 * deg, 0.0, 0.0, -90 * deg)], parent="root",
                        points=thorax_points)]
    segments = []
    for side in wings:
        wing, segs = _wing_links(side, "thorax", thorax_points[f"shoulder_{side}"], _rpy(_shoulder_frame(side)),
                                 lengths)
        links += wing
        segments += segs
    if tail:
        hips = {}
        for side in legs:
            x, y, z = _HIP_R_FROM_LUMBAR
            hips[f"hip_{side}"] = (x, y if side == "R" else -y, z)
        links.append(Link("pelvis", [DHJoint("tail_pitch", "revolute", 0.0, 0.0, 0.0, 90 * deg, -60 * deg, 60 * deg)],
                          parent="thorax", origin_xyz=_LUMBAR, origin_rpy=(-90 * deg, 0.0, 0.0), points=hips))
    for side in legs:
        femur, tibia = _length(lengths, "femur", side), _length(lengths, "tibia", side)
        # the hip's singular direction is vertical; the femur points back at zero pose
        frame = [(-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0)]
        links += [
            Link(f"femur_{side}", [
                DHJoint(f"hip_{side}_flexion", "revolute", 0.0, 0.0, 0.0, -90 * deg),
                DHJoint(f"hip_{side}_abduction", "revolute", 90 * deg, 0.0, 0.0, 90 * deg, -85 * deg, 85 * deg),
                DHJoint(f"hip_{side}_rotation", "revolute", 0.0, femur, 0.0, 90 * deg),
            ], parent="pelvis", origin_xyz=hips[f"hip_{side}"], origin_rpy=_rpy(frame),
                points={f"knee_{side}": (0.0, 0.0, 0.0)}),
            Link(f"tibia_{side}", [
                DHJoint(f"knee_{side}_flexion", "revolute", 0.0, 0.0, tibia, 0.0, -175 * deg, 175 * deg),
            ], parent=f"femur_{side}", points={f"ankle_{side}": (0.0, 0.0, 0.0)}),
        ]
        segments += [Segment(f"femur_{side}", f"hip_{side}_rotation", "d", (f"hip_{side}", f"knee_{side}")),
                     Segment(f"tibia_{side}", f"knee_{side}_flexion", "a", (f"knee_{side}", f"ankle_{side}"))]
    name = "bat" if (tuple(wings), tuple(legs), tail) == (("R", "L"), ("R", "L"), True) else "bat-custom"
    return KinematicTree(links, name=name, segments=segments, length_unit="cm", dtype=dtype)


def bat_wing(side: str = "R", *, lengths: Mapping[str, float] | None = None, base_rpy=(0.0, 0.0, 0.0),
             dtype: torch.dtype = torch.float64) -> KinematicTree:
    """One wing from the shoulder to the digit tips, the shoulder free to translate (3 prismatic
    rows along the world axes); 20 joints. ``base_rpy`` turns the anatomical axes (x forward,
    y left, z up) relative to the world."""
    if side not in ("R", "L"):
        raise ValueError(f"bat_wing: side is 'R' or 'L', got {side!r}")
    base = Link(f"shoulder_base_{side}", _translation_rows(f"shoulder_{side}"), origin_rpy=_TRANSLATION_ORIGIN_RPY,
                points={f"shoulder_{side}": (0.0, 0.0, 0.0)})
    world_axes = rpy_to_matrix(torch.tensor(base_rpy, dtype=torch.float64))
    shoulder = world_axes @ torch.tensor(_shoulder_frame(side), dtype=torch.float64).T
    relative = _translation_end_rotation().T @ shoulder
    wing, segments = _wing_links(side, base.name, (0.0, 0.0, 0.0), tuple(matrix_to_rpy(relative).tolist()),
                                 dict(lengths or {}))
    return KinematicTree([base] + wing, name=f"bat-wing-{side}", segments=segments, length_unit="cm", dtype=dtype)


BUILTIN_SKELETONS = {
    "bat": lambda: bat_skeleton(),
    "bat-right": lambda: bat_skeleton(wings=("R",), legs=("R",)),
    "bat-wing-R": lambda: bat_wing("R"),
    "bat-wing-L": lambda: bat_wing("L"),
}


def builtin_skeleton(name: str) -> KinematicTree:
    """A built-in skeleton by name (``bat``, ``bat-right``, ``bat-wing-R``, ``bat-wing-L``)."""
    try:
        return BUILTIN_SKELETONS[name]()
    except KeyError:
        raise ValueError(f"no built-in skeleton named {name!r} (built-in: {', '.join(BUILTIN_SKELETONS)})") from None


# ------------------------------------------------------------------------------------------
# skeleton files
# ------------------------------------------------------------------------------------------
FORMAT = "kinematics-skeleton"
VERSION = 1
_TOP_KEYS = {"format", "version", "name", "length_unit", "angle_unit", "base", "links", "segments"}
_LINK_KEYS = {"name", "parent", "parent_frame", "origin_xyz", "origin_rpy", "joints", "points"}
_JOINT_KEYS = {"name", "type", "convention", "theta", "d", "a", "alpha", "lower", "upper"}
_SEGMENT_KEYS = {"name", "frame", "param", "between"}


def _angle_scale(unit: str, source: str) -> float:
    if unit in ("deg", "degree", "degrees"):
        return _DEG
    if unit in ("rad", "radian", "radians"):
        return 1.0
    raise ValueError(f"{source}: angle_unit must be 'deg' or 'rad', got {unit!r}")


def skeleton_to_dict(tree: KinematicTree, *, angle_unit: str = "deg") -> dict:
    """A plain dict (the file format) of ``tree`` with its current parameter values."""
    scale = 1.0 / _angle_scale(angle_unit, tree.name)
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


def skeleton_from_dict(data: Mapping, *, source: str = "skeleton", dtype: torch.dtype = torch.float64) -> KinematicTree:
    """Build a tree from the file format (see :func:`skeleton_to_dict`); ``ValueError`` naming
    unknown keys, missing names, missing parents and cycles."""
    _check_keys(data, _TOP_KEYS, source)
    if data.get("format", FORMAT) != FORMAT:
        raise ValueError(f"{source}: format is {data.get('format')!r}, expected {FORMAT!r}")
    if int(data.get("version", VERSION)) > VERSION:
        raise ValueError(f"{source}: file version {data['version']} is newer than this reader ({VERSION})")
    scale = _angle_scale(data.get("angle_unit", "deg"), source)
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
            joints.append(DHJoint(
                jentry["name"], kind, float(jentry.get("theta", 0.0)) * scale, float(jentry.get("d", 0.0)),
                float(jentry.get("a", 0.0)), float(jentry.get("alpha", 0.0)) * scale,
                float(jentry.get("lower", -math.inf)) * unit, float(jentry.get("upper", math.inf)) * unit,
                jentry.get("convention", "standard")))
        points = {}
        for pname, spec in dict(entry.get("points", {})).items():
            if isinstance(spec, Mapping):
                _check_keys(spec, {"offset", "frame"}, f"{where}: point {pname}")
            points[pname] = spec
        links.append(Link(entry["name"], joints, entry.get("parent"), entry.get("parent_frame"),
                          tuple(entry.get("origin_xyz", (0.0, 0.0, 0.0))),
                          tuple(float(v) * scale for v in entry.get("origin_rpy", (0.0, 0.0, 0.0))), points))
    segments = []
    for entry in data.get("segments", []):
        _check_keys(entry, _SEGMENT_KEYS, f"{source}: segment")
        segments.append(Segment(entry["name"], entry["frame"], entry["param"], tuple(entry["between"])))
    return KinematicTree(links, name=str(data.get("name", Path(source).stem)), segments=segments,
                         base=data.get("base"), length_unit=data.get("length_unit"), dtype=dtype)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string is a JSON string for our characters
    if isinstance(value, (int, float)):
        value = float(value)
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() and key.isascii() else json.dumps(key)


def _to_toml(data: dict) -> str:
    lines = [f"# {FORMAT} v{VERSION}: links with DH rows; angles in {data.get('angle_unit', 'deg')}"]
    for key, value in data.items():
        if key not in ("links", "segments"):
            lines.append(f"{key} = {_toml_value(value)}")
    for link in data["links"]:
        lines += ["", "[[links]]"]
        for key, value in link.items():
            if key not in ("joints", "points"):
                lines.append(f"{key} = {_toml_value(value)}")
        if "points" in link:
            lines += ["[links.points]"] + [f"{_toml_key(p)} = {_toml_value(v)}" for p, v in link["points"].items()]
        for joint in link["joints"]:
            lines += ["[[links.joints]]"] + [f"{k} = {_toml_value(v)}" for k, v in joint.items()]
    for seg in data.get("segments", []):
        lines += ["", "[[segments]]"] + [f"{k} = {_toml_value(v)}" for k, v in seg.items()]
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda stream: stream.write(text), binary=False)


def save_skeleton(tree: KinematicTree, path, *, angle_unit: str = "deg") -> Path:
    """Write ``tree`` as TOML (``.toml``) or JSON (``.json``), atomically."""
    path = Path(path)
    data = skeleton_to_dict(tree, angle_unit=angle_unit)
    if path.suffix.lower() == ".toml":
        return _write_text(path, _to_toml(data))
    if path.suffix.lower() == ".json":
        return _write_text(path, json.dumps(data, indent=2) + "\n")
    raise ValueError(f"{path}: skeleton files are .toml or .json")


def load_skeleton(path, *, dtype: torch.dtype = torch.float64) -> KinematicTree:
    """Read a skeleton from TOML, JSON or a DH-table CSV (see :func:`read_dh_csv`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"skeleton file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_dh_csv(path, dtype=dtype)
    text = path.read_text()
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from error
    elif suffix == ".toml":
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            try:
                import tomli as tomllib
            except ModuleNotFoundError:
                raise ValueError(f"{path}: reading TOML on Python < 3.11 needs the 'tomli' package "
                                 "(pip install tomli), or save the skeleton as JSON") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path}: not valid TOML: {error}") from error
    else:
        raise ValueError(f"{path}: skeleton files are .toml, .json or .csv (a DH table)")
    return skeleton_from_dict(data, source=str(path), dtype=dtype)


# ------------------------------------------------------------------------------------------
# DH tables as CSV
# ------------------------------------------------------------------------------------------
_CSV_COLUMNS = ["link", "parent", "name", "type", "convention", "theta", "d", "a", "alpha", "lower", "upper"]


def read_dh_csv(path, *, angle_unit: str = "deg", name: str | None = None,
                dtype: torch.dtype = torch.float64) -> KinematicTree:
    """A tree from a DH table: one row per DH row, columns ``name`` (required), ``type``,
    ``convention``, ``theta``, ``d``, ``a``, ``alpha``, ``lower``, ``upper`` (angles in
    ``angle_unit``; empty = default) and optionally ``link`` and ``parent`` (rows of one link
    are consecutive; without a ``link`` column the table is one serial chain)."""
    path = Path(path)
    scale = _angle_scale(angle_unit, str(path))
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        header = [h.strip() for h in (reader.fieldnames or [])]
        if "name" not in header:
            raise ValueError(f"{path}: a DH table needs a 'name' column (columns: {', '.join(header)})")
        unknown = [h for h in header if h not in _CSV_COLUMNS]
        if unknown:
            raise ValueError(f"{path}: unknown column(s) {', '.join(unknown)} (allowed: {', '.join(_CSV_COLUMNS)})")
        rows = [{k.strip(): (v or "").strip() for k, v in row.items() if k is not None} for row in reader]
    if not rows:
        raise ValueError(f"{path}: the DH table has no rows")
    chain_name = name or path.stem
    links: list[dict] = []
    for lineno, row in enumerate(rows, start=2):
        def number(key, default, unit=1.0, row=row, lineno=lineno):
            text = row.get(key, "")
            if text == "":
                return default
            try:
                return float(text) * unit
            except ValueError:
                raise ValueError(f"{path}:{lineno}: column {key!r} is not a number: {text!r}") from None
        kind = row.get("type") or "revolute"
        unit = scale if kind == "revolute" else 1.0
        joint = DHJoint(row["name"], kind, number("theta", 0.0, scale), number("d", 0.0), number("a", 0.0),
                        number("alpha", 0.0, scale), number("lower", -math.inf, unit), number("upper", math.inf, unit),
                        row.get("convention") or "standard")
        link = row.get("link") or chain_name
        if not links or links[-1]["name"] != link:
            if any(entry["name"] == link for entry in links):
                raise ValueError(f"{path}:{lineno}: rows of link {link!r} are not consecutive")
            links.append({"name": link, "parent": row.get("parent") or None, "joints": []})
        links[-1]["joints"].append(joint)
    built = [Link(entry["name"], entry["joints"], entry["parent"], points={f"{entry['name']}_tip": (0.0, 0.0, 0.0)})
             for entry in links]
    return KinematicTree(built, name=chain_name, dtype=dtype)


def write_dh_csv(tree: KinematicTree, path, *, angle_unit: str = "deg") -> Path:
    """Write the DH rows of ``tree`` as a CSV table (see :func:`read_dh_csv`). Link origins,
    points and segments do not fit a DH table: a tree with origins is a ``ValueError``."""
    scale = 1.0 / _angle_scale(angle_unit, str(path))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(_CSV_COLUMNS)
    for link in tree.links():
        if link.has_origin:
            raise ValueError(f"{tree.name}: link {link.name!r} has an origin transform, which a DH table cannot "
                             "hold; save the skeleton as TOML or JSON")
        if link.parent_frame is not None:
            raise ValueError(f"{tree.name}: link {link.name!r} hangs from a middle frame; save it as TOML or JSON")
        for j in link.joints:
            unit = scale if j.type == "revolute" else 1.0
            lim = [repr(v * unit) if math.isfinite(v) and j.type != "fixed" else "" for v in (j.lower, j.upper)]
            writer.writerow([link.name, link.parent or "", j.name, j.type, j.convention, repr(j.theta * scale),
                             repr(j.d), repr(j.a), repr(j.alpha * scale)] + lim)
    return _write_text(Path(path), buffer.getvalue())


# ------------------------------------------------------------------------------------------
# URDF
# ------------------------------------------------------------------------------------------
def _row_split(row: DHJoint):
    """``(A, C)`` with ``T_row(q) = A @ M(q) @ C`` and ``M`` the motion about / along z."""
    f64 = {"dtype": torch.float64}
    t, d, a, al = (torch.tensor(v, **f64) for v in (row.theta, row.d, row.a, row.alpha))
    zero = torch.tensor(0.0, **f64)
    if row.type == "fixed":
        full = dh_standard(t, d, a, al) if row.convention == "standard" else dh_modified(t, d, a, al)
        return full, torch.eye(4, **f64)
    if row.convention == "standard":
        if row.type == "revolute":
            return dh_standard(t, zero, zero, zero), dh_standard(zero, d, a, al)
        return dh_standard(t, d, zero, zero), dh_standard(zero, zero, a, al)
    if row.type == "revolute":
        return dh_modified(t, zero, a, al), dh_standard(zero, d, zero, zero)
    return dh_modified(t, d, a, al), torch.eye(4, **f64)


def _origin_xml(transform: torch.Tensor) -> str:
    xyz = " ".join(repr(float(v)) for v in transform[:3, 3])
    rpy = " ".join(repr(float(v)) for v in matrix_to_rpy(transform))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def to_urdf(tree: KinematicTree, *, include_points: bool = True) -> str:
    """The tree as URDF text. URDF link ``<row>`` is the row's frame *before* its constant
    ``Tz(d) Tx(a) Rx(alpha)`` part (a URDF joint is constant-then-motion); points, if included,
    are links ``point_<name>`` on fixed joints. Unlimited revolute joints become continuous."""
    f64 = {"dtype": torch.float64}
    lines = [f'<robot name="{tree.name}">', '  <link name="world"/>']
    rows = {j.name: j for link in tree.links() for j in link.joints}
    split = {name: _row_split(row) for name, row in rows.items()}
    links = {link.name: link for link in tree.links()}
    link_of = {j.name: link for link in tree.links() for j in link.joints}
    for fname in tree.frame_names:
        row, link = rows[fname], link_of[fname]
        a_const, _ = split[fname]
        idx = [j.name for j in link.joints].index(fname)
        if idx > 0:
            parent_urdf = link.joints[idx - 1].name
            pre = split[parent_urdf][1]
        else:
            origin = make_transform(rpy_to_matrix(torch.tensor(link.origin_rpy, **f64)),
                                    torch.tensor(link.origin_xyz, **f64))
            if link.parent is None:
                parent_urdf, pre = "world", tree.base.cpu().to(torch.float64) @ origin
            else:
                parent_urdf = link.parent_frame or links[link.parent].joints[-1].name
                pre = split[parent_urdf][1] @ origin
        kind = row.type
        limit = ""
        if kind == "revolute" and not (math.isfinite(row.lower) and math.isfinite(row.upper)):
            kind = "continuous"
        elif kind in ("revolute", "prismatic"):
            lo = row.lower if math.isfinite(row.lower) else -1e9
            hi = row.upper if math.isfinite(row.upper) else 1e9
            limit = f'<limit lower="{lo!r}" upper="{hi!r}" effort="0" velocity="0"/>'
        axis = '<axis xyz="0 0 1"/>' if kind != "fixed" else ""
        lines.append(f'  <link name="{fname}"/>')
        lines.append(f'  <joint name="{fname}" type="{kind}"><parent link="{parent_urdf}"/><child link="{fname}"/>'
                     f'{_origin_xml(pre @ a_const)}{axis}{limit}</joint>')
    if include_points:
        for link in tree.links():
            for pname, spec in link.points.items():
                offset = make_transform(trans=torch.tensor(spec["offset"], **f64))
                lines.append(f'  <link name="point_{pname}"/>')
                lines.append(f'  <joint name="point_{pname}" type="fixed"><parent link="{spec["frame"]}"/>'
                             f'<child link="point_{pname}"/>{_origin_xml(split[spec["frame"]][1] @ offset)}</joint>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


del _s, _k
