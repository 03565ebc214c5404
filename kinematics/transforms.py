"""Batched rigid transforms (SE(3)) as homogeneous ``(..., 4, 4)`` tensors.

Every function broadcasts over leading batch dimensions and keeps the dtype and device of its
input, so forward kinematics built from them is differentiable by autograd. Angles are radians.
The roll-pitch-yaw convention is URDF's: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` with
``rpy = (roll, pitch, yaw)``.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "dh_modified",
    "dh_standard",
    "inverse",
    "make_transform",
    "matrix_to_rpy",
    "rot_x",
    "rot_y",
    "rot_z",
    "rpy_to_matrix",
    "transform_points",
    "translation",
]


def _stack_rows(rows, like: torch.Tensor) -> torch.Tensor:
    """``[[m00, m01, ...], ...]`` of broadcastable tensors or floats -> ``(..., n, n)``."""
    flat = [torch.as_tensor(v, dtype=like.dtype, device=like.device) for row in rows for v in row]
    flat = torch.broadcast_tensors(*flat)
    n = len(rows)
    return torch.stack(flat, dim=-1).reshape(*flat[0].shape, n, n)


def dh_standard(theta: torch.Tensor, d: torch.Tensor, a: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Standard (distal) DH transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``.

    Args: four broadcastable tensors ``(...)``. Returns ``(..., 4, 4)``.
    """
    ct, st, ca, sa = torch.cos(theta), torch.sin(theta), torch.cos(alpha), torch.sin(alpha)
    zero, one = torch.zeros_like(ct), torch.ones_like(ct)
    return _stack_rows(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [zero, sa + zero, ca + zero, d + zero],
            [zero, zero, zero, one],
        ],
        ct,
    )


def dh_modified(theta: torch.Tensor, d: torch.Tensor, a: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Modified (proximal, Craig) DH transform ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``.

    ``a`` and ``alpha`` are the previous link's length and twist. Returns ``(..., 4, 4)``.
    """
    ct, st, ca, sa = torch.cos(theta), torch.sin(theta), torch.cos(alpha), torch.sin(alpha)
    zero, one = torch.zeros_like(ct), torch.ones_like(ct)
    return _stack_rows(
        [
            [ct, -st, zero, a + zero],
            [st * ca, ct * ca, -sa + zero, -d * sa],
            [st * sa, ct * sa, ca + zero, d * ca],
            [zero, zero, zero, one],
        ],
        ct,
    )


def rot_x(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about x by ``angle (...)`` -> ``(..., 3, 3)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return _stack_rows([[one, zero, zero], [zero, c, -s], [zero, s, c]], c)


def rot_y(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about y by ``angle (...)`` -> ``(..., 3, 3)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return _stack_rows([[c, zero, s], [zero, one, zero], [-s, zero, c]], c)


def rot_z(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about z by ``angle (...)`` -> ``(..., 3, 3)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return _stack_rows([[c, -s, zero], [s, c, zero], [zero, zero, one]], c)


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """URDF roll-pitch-yaw ``(..., 3)`` -> rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` ``(..., 3, 3)``."""
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def matrix_to_rpy(rotation: torch.Tensor) -> torch.Tensor:
    """Rotation ``(..., 3, 3)`` (or a transform ``(..., 4, 4)``) -> URDF ``rpy (..., 3)``.

    The inverse of :func:`rpy_to_matrix` for pitch in ``(-pi/2, pi/2)``; at pitch ``+-pi/2``
    roll is set to 0 and yaw absorbs the remaining rotation.
    """
    r = rotation[..., :3, :3]
    cos_pitch = torch.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2)
    pitch = torch.atan2(-r[..., 2, 0], cos_pitch)
    eps = 1e-9 if r.dtype == torch.float64 else 1e-6
    regular = cos_pitch > eps
    roll = torch.where(regular, torch.atan2(r[..., 2, 1], r[..., 2, 2]), torch.zeros_like(pitch))
    yaw = torch.where(
        regular,
        torch.atan2(r[..., 1, 0], r[..., 0, 0]),
        torch.atan2(-r[..., 0, 1], r[..., 1, 1]),
    )
    return torch.stack([roll, pitch, yaw], dim=-1)


def _broadcast_shapes(a: tuple[int, ...], b: tuple[int, ...]) -> tuple[int, ...]:
    """Numpy broadcasting of two shapes, in plain Python: ``torch.broadcast_shapes`` imports
    sympy on first use, which costs seconds of start-up."""
    n = max(len(a), len(b))
    a, b = (1,) * (n - len(a)) + a, (1,) * (n - len(b)) + b
    out = []
    for x, y in zip(a, b):
        if x != y and 1 not in (x, y):
            raise ValueError(f"shapes {a} and {b} do not broadcast")
        out.append(max(x, y) if 1 in (x, y) else x)
    return tuple(out)


def make_transform(rotation: torch.Tensor | None = None, trans: torch.Tensor | None = None) -> torch.Tensor:
    """Homogeneous ``(..., 4, 4)`` from a rotation ``(..., 3, 3)`` and/or a translation ``(..., 3)``."""
    if rotation is None and trans is None:
        raise ValueError("make_transform needs a rotation, a translation or both")
    like = rotation if rotation is not None else trans
    if rotation is None:
        rotation = torch.eye(3, dtype=like.dtype, device=like.device).expand(*trans.shape[:-1], 3, 3)
    if trans is None:
        trans = torch.zeros(rotation.shape[:-2] + (3,), dtype=like.dtype, device=like.device)
    batch = _broadcast_shapes(tuple(rotation.shape[:-2]), tuple(trans.shape[:-1]))
    top = torch.cat([rotation.expand(*batch, 3, 3), trans.expand(*batch, 3).unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=like.dtype, device=like.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def translation(xyz: torch.Tensor) -> torch.Tensor:
    """Pure translation ``(..., 3)`` -> ``(..., 4, 4)``."""
    return make_transform(trans=xyz)


def inverse(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``(..., 4, 4)`` (``R^T, -R^T t``), no general matrix inverse."""
    rt = transform[..., :3, :3].transpose(-1, -2)
    t = -(rt @ transform[..., :3, 3:4]).squeeze(-1)
    return make_transform(rt, t)


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``(..., 4, 4)`` to points ``(..., N, 3)`` -> ``(..., N, 3)``."""
    r = transform[..., :3, :3]
    t = transform[..., :3, 3]
    return points @ r.transpose(-1, -2) + t.unsqueeze(-2)


def angle_scale(unit: str, source: str) -> float:
    """Radians per ``unit`` (``"deg"`` or ``"rad"``); ``ValueError`` naming ``source`` otherwise."""
    if unit in ("deg", "degree", "degrees"):
        return math.pi / 180.0
    if unit in ("rad", "radian", "radians"):
        return 1.0
    raise ValueError(f"{source}: angle_unit must be 'deg' or 'rad', got {unit!r}")
