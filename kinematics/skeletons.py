"""The built-in bat skeleton.

Its files: :mod:`kinematics.skeleton_file` (TOML / JSON), :mod:`kinematics.dh_table` (CSV) and
:mod:`kinematics.urdf` (URDF export).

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

import math
from collections.abc import Mapping, Sequence

import torch

from .dh import DHJoint, KinematicTree, Link, Segment
from .transforms import dh_standard, matrix_to_rpy, rpy_to_matrix

__all__ = [
    "AEML_BAT_MARKERS",
    "BAT_LENGTHS",
    "BUILTIN_SKELETONS",
    "bat_skeleton",
    "bat_wing",
    "bat_joint_groups",
    "builtin_skeleton",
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


#: the links at the root of each part of the bat (:func:`bat_joint_groups`)
_PART_ROOTS = {"wing_R": "humerus_R", "wing_L": "humerus_L", "tail": "pelvis", "leg_R": "femur_R",
               "leg_L": "femur_L"}


def bat_joint_groups(tree: KinematicTree) -> dict[str, list[str]]:
    """The joints of a bat skeleton by part: ``body_translation`` and ``body_rotation`` (the root
    link's prismatic and revolute rows), ``wing_R`` / ``wing_L`` (everything from the humerus out),
    ``leg_R`` / ``leg_L`` (from the femur) and ``tail`` (the pelvis' own joints); parts the tree
    lacks are left out, so a skeleton without the bat's link names gives the body groups only."""
    links = {link.name: link for link in tree.links()}
    children: dict[str | None, list[str]] = {}
    for link in links.values():
        children.setdefault(link.parent, []).append(link.name)

    def subtree(name: str, stop: set[str]) -> list[str]:
        out, stack = [], [name]
        while stack:
            current = stack.pop()
            out.extend(j.name for j in links[current].joints if j.type != "fixed")
            stack.extend(c for c in children.get(current, []) if c not in stop)
        return out

    roots = children.get(None, [])
    groups: dict[str, list[str]] = {}
    if roots:
        base = links[roots[0]].joints
        groups["body_translation"] = [j.name for j in base if j.type == "prismatic"]
        groups["body_rotation"] = [j.name for j in base if j.type == "revolute"]
    part_links = set(_PART_ROOTS.values())
    for part, root in _PART_ROOTS.items():
        if root in links:
            # the tail stops at the legs that hang from the pelvis
            joints = subtree(root, part_links - {root})
            if joints:
                groups[part] = [j for j in tree.joint_names if j in set(joints)]
    return groups


del _s, _k
