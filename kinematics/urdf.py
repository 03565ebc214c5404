"""URDF export of a kinematic tree (each DH row split into a fixed transform, the joint's motion
and the rest, as URDF has no DH rows)."""

from __future__ import annotations

import math

import torch

from .dh import DHJoint, KinematicTree
from .transforms import dh_modified, dh_standard, make_transform, matrix_to_rpy, rpy_to_matrix

__all__ = ["to_urdf"]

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

