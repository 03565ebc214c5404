"""Denavit-Hartenberg joints, links and kinematic trees.

A :class:`KinematicTree` is built from named :class:`Link` objects. Each link is a short DH chain
(one or more :class:`DHJoint` rows, each row one named frame) hanging from a frame of its parent
link, optionally through a fixed ``origin`` transform; named points hang from the link's frames
with body-frame offsets. Forward kinematics computes every frame of the tree in one pass over the
tree's depth levels, batched over any leading dimensions of the joint vector, with no Python loop
over the batch. All DH constants, origins and point offsets are ``nn.Parameter`` s (frozen by
default; ``tree.requires_grad_(True)`` to differentiate through them).

Row conventions (per row):

* ``"standard"`` (distal): ``T = Rz(theta) Tz(d) Tx(a) Rx(alpha)``, the joint axis is the z-axis of
  the frame *before* the row;
* ``"modified"`` (proximal, Craig): ``T = Rx(alpha) Tx(a) Rz(theta) Tz(d)``, the joint axis is the
  z-axis of the row's own frame.

A revolute row adds its joint value to ``theta``, a prismatic row to ``d``; a fixed row has no
joint. Joint values are radians (revolute) or the length unit of the tree (prismatic).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from .transforms import make_transform, rpy_to_matrix

__all__ = ["CONVENTIONS", "JOINT_TYPES", "DHJoint", "KinematicTree", "Link", "Segment", "dh_chain"]

JOINT_TYPES = ("revolute", "prismatic", "fixed")
CONVENTIONS = ("standard", "modified")
#: calibratable constants of a row (``theta`` of a moving revolute row duplicates its joint value)
ROW_PARAMETERS = ("theta", "d", "a", "alpha")
_MAX_LISTED = 12


def listing(names: Sequence[str]) -> str:
    names = list(names)
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f", ... ({len(names)} in all)" if len(names) > _MAX_LISTED else "")


def _finite(value, what: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{what} must be a number, got {value!r}") from error
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value}")
    return value


@dataclass
class DHJoint:
    """One DH row: a named frame, moved by at most one joint.

    Attributes:
        name: unique name of the row's frame (and of its joint, if it moves).
        type: ``"revolute"``, ``"prismatic"`` or ``"fixed"``.
        theta, d, a, alpha: DH constants (radians / length unit); the joint value is added to
            ``theta`` (revolute) or ``d`` (prismatic).
        lower, upper: joint limits (``-inf``/``inf`` for none); ignored for fixed rows.
        convention: ``"standard"`` or ``"modified"``.
    """

    name: str
    type: str = "revolute"
    theta: float = 0.0
    d: float = 0.0
    a: float = 0.0
    alpha: float = 0.0
    lower: float = -math.inf
    upper: float = math.inf
    convention: str = "standard"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a DH joint needs a non-empty name, got {self.name!r}")
        if self.type not in JOINT_TYPES:
            raise ValueError(f"joint {self.name!r}: type must be one of {JOINT_TYPES}, got {self.type!r}")
        if self.convention not in CONVENTIONS:
            raise ValueError(
                f"joint {self.name!r}: convention must be one of {CONVENTIONS}, got {self.convention!r}"
            )
        for key in ROW_PARAMETERS:
            setattr(self, key, _finite(getattr(self, key), f"joint {self.name!r}: {key}"))
        self.lower, self.upper = float(self.lower), float(self.upper)
        if math.isnan(self.lower) or math.isnan(self.upper) or self.lower > self.upper:
            raise ValueError(f"joint {self.name!r}: limits must satisfy lower <= upper, got "
                             f"[{self.lower}, {self.upper}]")

    @property
    def moves(self) -> bool:
        return self.type != "fixed"


@dataclass
class Link:
    """A named rigid body: a short DH chain hanging from a frame of its parent link.

    Attributes:
        name: unique link name.
        joints: the link's DH rows, base to tip (at least one; a link given none gets one fixed
            row named after the link).
        parent: parent link name, ``None`` for a root (attached to the tree's base).
        parent_frame: the parent's frame (row name) this link hangs from; default its last row.
        origin_xyz, origin_rpy: fixed transform from that frame to the link's first row (URDF
            ``xyz`` and ``rpy``, radians).
        points: ``{point name: (x, y, z)}`` offsets in the link's last frame, or
            ``{point name: {"offset": (x, y, z), "frame": row name}}`` for another of its frames.
    """

    name: str
    joints: list[DHJoint] = field(default_factory=list)
    parent: str | None = None
    parent_frame: str | None = None
    origin_xyz: Sequence[float] = (0.0, 0.0, 0.0)
    origin_rpy: Sequence[float] = (0.0, 0.0, 0.0)
    points: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a link needs a non-empty name, got {self.name!r}")
        self.joints = list(self.joints) or [DHJoint(self.name, "fixed")]
        for joint in self.joints:
            if not isinstance(joint, DHJoint):
                raise TypeError(f"link {self.name!r}: joints must be DHJoint, got {type(joint).__name__}")
        if self.parent == "":
            self.parent = None
        self.origin_xyz = tuple(_finite(v, f"link {self.name!r}: origin_xyz") for v in self.origin_xyz)
        self.origin_rpy = tuple(_finite(v, f"link {self.name!r}: origin_rpy") for v in self.origin_rpy)
        if len(self.origin_xyz) != 3 or len(self.origin_rpy) != 3:
            raise ValueError(f"link {self.name!r}: origin_xyz and origin_rpy need 3 values each")
        rows = [j.name for j in self.joints]
        points = {}
        for pname, spec in dict(self.points).items():
            if isinstance(spec, Mapping):
                offset, frame = spec.get("offset", (0.0, 0.0, 0.0)), spec.get("frame", rows[-1])
            else:
                offset, frame = spec, rows[-1]
            offset = tuple(_finite(v, f"link {self.name!r}: point {pname!r}") for v in offset)
            if len(offset) != 3:
                raise ValueError(f"link {self.name!r}: point {pname!r} needs a 3-vector offset")
            if frame not in rows:
                raise ValueError(f"link {self.name!r}: point {pname!r} names frame {frame!r}, which is "
                                 f"not one of the link's rows ({listing(rows)})")
            points[str(pname)] = {"offset": offset, "frame": frame}
        self.points = points

    @property
    def has_origin(self) -> bool:
        return any(v != 0.0 for v in self.origin_xyz + self.origin_rpy)


@dataclass(frozen=True)
class Segment:
    """A link length measurable from markers: the row constant ``frame.param`` (``"a"`` or
    ``"d"``) is the distance between the points ``between``."""

    name: str
    frame: str
    param: str
    between: tuple[str, str]

    def __post_init__(self) -> None:
        if self.param not in ("a", "d"):
            raise ValueError(f"segment {self.name!r}: param must be 'a' or 'd', got {self.param!r}")
        if len(self.between) != 2:
            raise ValueError(f"segment {self.name!r}: between needs two point names")
        object.__setattr__(self, "between", tuple(self.between))


def _topological(links: list[Link]) -> list[Link]:
    """Links ordered parents first; ``ValueError`` naming a missing parent or a cycle."""
    by_name = {}
    for link in links:
        if link.name in by_name:
            raise ValueError(f"two links are named {link.name!r}")
        by_name[link.name] = link
    for link in links:
        if link.parent is not None and link.parent not in by_name:
            raise ValueError(f"link {link.name!r} names parent {link.parent!r}, which is not a link "
                             f"(links: {listing(by_name)})")
    order, state = [], {}  # state: 1 visiting, 2 done
    for start in links:
        path = []
        node = start
        while node is not None and state.get(node.name) != 2:
            if state.get(node.name) == 1:
                cycle = path[path.index(node.name):] + [node.name]
                raise ValueError("the skeleton has a cycle: " + " -> ".join(reversed(cycle)))
            state[node.name] = 1
            path.append(node.name)
            node = by_name[node.parent] if node.parent is not None else None
        for name in reversed(path):
            state[name] = 2
            order.append(by_name[name])
    return order


class KinematicTree(nn.Module):
    """A tree of DH links with named frames, joints and points.

    Args:
        links: the :class:`Link` s, in any order; joints are numbered in this order.
        name: a label used in error messages and files.
        segments: :class:`Segment` s, the link lengths that markers can measure.
        base: fixed ``(4, 4)`` world pose of the roots (identity by default).
        length_unit: informative label (``"cm"``, ``"m"``, ...).
        dtype, device: of the parameters (forward kinematics runs in the dtype of ``q``).

    Shapes: joint vectors ``q (..., J)``; frames ``(..., F, 4, 4)`` in :attr:`frame_names` order
    (parents before children); points ``(..., P, 3)`` in :attr:`point_names` order.
    """

    def __init__(
        self,
        links: Iterable[Link],
        *,
        name: str = "tree",
        segments: Iterable[Segment] = (),
        base=None,
        length_unit: str | None = None,
        dtype: torch.dtype = torch.float64,
        device=None,
    ) -> None:
        super().__init__()
        links = list(links)
        if not links:
            raise ValueError(f"{name}: a kinematic tree needs at least one link")
        for link in links:
            if not isinstance(link, Link):
                raise TypeError(f"{name}: links must be Link objects, got {type(link).__name__}")
        self.name = str(name)
        self.length_unit = length_unit
        self._links = links
        ordered = _topological(links)

        # frames, parents first (depth-sorted), and joints in declaration order
        rows, link_of_row, first_rows = {}, {}, set()
        for link in links:
            for j, row in enumerate(link.joints):
                if row.name in rows:
                    raise ValueError(f"{name}: two frames are named {row.name!r}")
                rows[row.name] = row
                link_of_row[row.name] = link.name
                if j == 0:
                    first_rows.add(row.name)
        by_link = {link.name: link for link in links}
        parent_of, depth = {}, {}
        for link in ordered:
            if link.parent is None:
                anchor = None
            else:
                plink = by_link[link.parent]
                anchor = link.parent_frame or plink.joints[-1].name
                if anchor not in [r.name for r in plink.joints]:
                    raise ValueError(f"link {link.name!r} hangs from frame {anchor!r}, which is not a frame "
                                     f"of its parent link {plink.name!r}")
            for row in link.joints:
                parent_of[row.name] = anchor
                depth[row.name] = 0 if anchor is None else depth[anchor] + 1
                anchor = row.name
        declared = list(rows)
        frame_names = sorted(declared, key=lambda f: (depth[f], declared.index(f)))
        index = {f: i for i, f in enumerate(frame_names)}
        self.frame_names: list[str] = frame_names
        self.joint_names: list[str] = [r for r in declared if rows[r].moves]
        jindex = {jn: i for i, jn in enumerate(self.joint_names)}
        F = len(frame_names)
        self._frame_link = [link_of_row[f] for f in frame_names]

        # points
        point_names, point_frame, offsets = [], [], []
        for link in links:
            for pname, spec in link.points.items():
                if pname in point_names:
                    raise ValueError(f"{name}: two points are named {pname!r}")
                point_names.append(pname)
                point_frame.append(index[spec["frame"]])
                offsets.append(spec["offset"])
        self.point_names: list[str] = point_names

        f64 = {"dtype": dtype, "device": device}
        frow = [rows[f] for f in frame_names]
        self.theta = nn.Parameter(torch.tensor([r.theta for r in frow], **f64), requires_grad=False)
        self.d = nn.Parameter(torch.tensor([r.d for r in frow], **f64), requires_grad=False)
        self.a = nn.Parameter(torch.tensor([r.a for r in frow], **f64), requires_grad=False)
        self.alpha = nn.Parameter(torch.tensor([r.alpha for r in frow], **f64), requires_grad=False)
        xyz = [by_link[link_of_row[f]].origin_xyz if f in first_rows else (0.0,) * 3 for f in frame_names]
        rpy = [by_link[link_of_row[f]].origin_rpy if f in first_rows else (0.0,) * 3 for f in frame_names]
        self.origin_xyz = nn.Parameter(torch.tensor(xyz, **f64).reshape(F, 3), requires_grad=False)
        self.origin_rpy = nn.Parameter(torch.tensor(rpy, **f64).reshape(F, 3), requires_grad=False)
        self.offsets = nn.Parameter(torch.tensor(offsets, **f64).reshape(-1, 3), requires_grad=False)

        long = {"dtype": torch.long, "device": device}
        parents = [index[parent_of[f]] if parent_of[f] is not None else -1 for f in frame_names]
        self.register_buffer("frame_parent", torch.tensor(parents, **long), persistent=False)
        self.register_buffer("frame_joint", torch.tensor(
            [jindex[f] if rows[f].moves else -1 for f in frame_names], **long), persistent=False)
        self.register_buffer("point_frame", torch.tensor(point_frame, **long), persistent=False)
        self.register_buffer("is_revolute", torch.tensor([r.type == "revolute" for r in frow], device=device),
                             persistent=False)
        self.register_buffer("is_prismatic", torch.tensor([r.type == "prismatic" for r in frow], device=device),
                             persistent=False)
        self.register_buffer("is_modified", torch.tensor([r.convention == "modified" for r in frow], device=device),
                             persistent=False)
        lower = [rows[jn].lower for jn in self.joint_names]
        upper = [rows[jn].upper for jn in self.joint_names]
        self.register_buffer("lower", torch.tensor(lower, **f64), persistent=False)
        self.register_buffer("upper", torch.tensor(upper, **f64), persistent=False)
        if base is None:
            base = torch.eye(4, **f64)
        base = torch.as_tensor(base, **f64)
        if base.shape != (4, 4):
            raise ValueError(f"{name}: base must be a (4, 4) transform, got shape {tuple(base.shape)}")
        self.register_buffer("base", base.clone(), persistent=False)

        # static structure (python-side, for the level loop and the Jacobians)
        self._has_base = not torch.equal(base, torch.eye(4, **f64))
        self._origin_frames = [index[f] for f in frame_names if f in first_rows and by_link[link_of_row[f]].has_origin]
        self._levels = []
        start, previous = 0, 0
        while start < F:
            stop = start
            while stop < F and depth[frame_names[stop]] == depth[frame_names[start]]:
                stop += 1
            # parents of a level all sit in the level before it: index them relative to its start
            pidx = [p - previous for p in parents[start:stop]] if parents[start] >= 0 else None
            if pidx is None:
                spec = None
            elif len(set(pidx)) == 1:
                spec = slice(pidx[0], pidx[0] + 1)  # one shared parent: broadcast
            elif pidx == list(range(pidx[0], pidx[0] + len(pidx))):
                spec = slice(pidx[0], pidx[0] + len(pidx))
            else:
                spec = torch.tensor(pidx, **long)
            self._levels.append((start, stop, spec))
            previous, start = start, stop
        # ancestor[f, g]: frame g is f or an ancestor of f
        anc = torch.zeros(F, F, dtype=torch.bool)
        for f in range(F):
            g = f
            while g >= 0:
                anc[f, g] = True
                g = parents[g]
        self.register_buffer("frame_ancestor", anc.to(device), persistent=False)
        self.segments: list[Segment] = []
        for seg in segments:
            self.add_segment(seg)
        self._rows = rows

    # ------------------------------------------------------------------------------------
    # names and checks
    # ------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_frames(self) -> int:
        return len(self.frame_names)

    @property
    def link_names(self) -> list[str]:
        return [link.name for link in self._links]

    def joint_index(self, name: str) -> int:
        """Position of joint ``name`` in the joint vector; ``ValueError`` naming it if absent."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ValueError(f"{self.name}: no joint named {name!r} (joints: {listing(self.joint_names)})") from None

    def frame_index(self, name: str) -> int:
        try:
            return self.frame_names.index(name)
        except ValueError:
            raise ValueError(f"{self.name}: no frame named {name!r} (frames: {listing(self.frame_names)})") from None

    def point_index(self, name: str) -> int:
        try:
            return self.point_names.index(name)
        except ValueError:
            raise ValueError(f"{self.name}: no point named {name!r} (points: {listing(self.point_names)})") from None

    def joint_vector(self, values: Mapping[str, object], *, default: float | None = None) -> torch.Tensor:
        """``{joint name: value or (...) tensor}`` -> ``q (..., J)``; every joint must be given
        unless ``default`` is set; unknown names are a ``ValueError`` naming them."""
        unknown = [k for k in values if k not in self.joint_names]
        if unknown:
            raise ValueError(f"{self.name}: unknown joint(s) {listing(unknown)} (joints: {listing(self.joint_names)})")
        missing = [jn for jn in self.joint_names if jn not in values]
        if missing and default is None:
            raise ValueError(f"{self.name}: no value for joint(s) {listing(missing)}")
        cols = [torch.as_tensor(values.get(jn, default), dtype=self.theta.dtype) for jn in self.joint_names]
        cols = torch.broadcast_tensors(*cols)
        return torch.stack(cols, dim=-1)

    def check_joints(self, q) -> torch.Tensor:
        """``q`` as a floating tensor ``(..., J)``; ``ValueError`` on the wrong length."""
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(q, dtype=self.theta.dtype, device=self.theta.device)
        if not q.is_floating_point():
            q = q.to(self.theta.dtype)
        if q.ndim == 0 or q.shape[-1] != self.n_joints:
            got = "a scalar" if q.ndim == 0 else f"{q.shape[-1]} values (shape {tuple(q.shape)})"
            raise ValueError(f"{self.name}: a joint vector needs {self.n_joints} values "
                             f"({listing(self.joint_names)}), got {got}")
        return q

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """``q (..., J)`` clipped to the joint limits."""
        return torch.maximum(torch.minimum(q, self.upper.to(q)), self.lower.to(q))

    def zero(self, *batch: int, dtype=None) -> torch.Tensor:
        """The zero configuration ``(*batch, J)`` clipped into the limits."""
        dtype = dtype or self.theta.dtype
        return self.clamp(torch.zeros(*batch, self.n_joints, dtype=dtype, device=self.theta.device))

    def add_segment(self, segment: Segment) -> None:
        self.frame_index(segment.frame)
        for p in segment.between:
            self.point_index(p)
        self.segments.append(segment)

    # ------------------------------------------------------------------------------------
    # forward kinematics
    # ------------------------------------------------------------------------------------
    def _cast(self, like: torch.Tensor):
        kw = {"dtype": like.dtype, "device": like.device}
        return [p.to(**kw) for p in (self.theta, self.d, self.a, self.alpha)]

    def _origin(self, like: torch.Tensor, frames: list[int]) -> torch.Tensor:
        """Link origin transforms ``(len(frames), 4, 4)``; cached while the origins are constant
        (no gradient wanted and the tensors unchanged), since fitting calls this thousands of times."""
        differentiable = torch.is_grad_enabled() and (self.origin_xyz.requires_grad or self.origin_rpy.requires_grad)
        key = (like.dtype, like.device, tuple(frames), self.origin_xyz._version, self.origin_rpy._version,
               id(self.origin_xyz), id(self.origin_rpy))
        cache = self.__dict__.setdefault("_origin_cache", {})
        if not differentiable and key in cache:
            return cache[key]
        kw = {"dtype": like.dtype, "device": like.device}
        idx = torch.tensor(frames, dtype=torch.long, device=like.device)
        xyz, rpy = self.origin_xyz.to(**kw)[idx], self.origin_rpy.to(**kw)[idx]
        transform = make_transform(rpy_to_matrix(rpy), xyz)
        if not differentiable:
            if len(cache) > 16:
                cache.clear()
            cache[key] = transform
        return transform

    def _local(self, qt: torch.Tensor) -> torch.Tensor:
        """Local row transforms ``(F, N, 4, 4)`` from joint values ``qt (J, N)``."""
        theta, d, a, alpha = self._cast(qt)
        F, N = self.n_frames, qt.shape[1]
        if self.n_joints:
            jidx = self.frame_joint.clamp(min=0)
            qf = qt[jidx] * (self.frame_joint >= 0).unsqueeze(1).to(qt.dtype)
            theta = theta.unsqueeze(1) + qf * self.is_revolute.unsqueeze(1).to(qt.dtype)
            d = d.unsqueeze(1) + qf * self.is_prismatic.unsqueeze(1).to(qt.dtype)
        else:
            theta, d = theta.unsqueeze(1).expand(F, N), d.unsqueeze(1).expand(F, N)
        a, alpha = a.unsqueeze(1), alpha.unsqueeze(1)
        ct, st = torch.cos(theta), torch.sin(theta)
        ca, sa = torch.cos(alpha), torch.sin(alpha)
        zero = torch.zeros_like(ct)
        one = torch.ones_like(ct)
        if bool(self.is_modified.any()):
            mod = self.is_modified.unsqueeze(1)
            r01 = torch.where(mod, -st, -st * ca)
            r02 = torch.where(mod, zero, st * sa)
            r03 = torch.where(mod, a + zero, a * ct)
            r10 = torch.where(mod, st * ca, st)
            r12 = torch.where(mod, -sa + zero, -ct * sa)
            r13 = torch.where(mod, -d * sa, a * st)
            r20 = torch.where(mod, st * sa, zero)
            r21 = torch.where(mod, ct * sa, sa + zero)
            r23 = torch.where(mod, d * ca, d)
            entries = [ct, r01, r02, r03, r10, ct * ca, r12, r13, r20, r21, ca + zero, r23]
        else:
            entries = [ct, -st * ca, st * sa, a * ct, st, ct * ca, -ct * sa, a * st,
                       zero, sa + zero, ca + zero, d]
        local = torch.stack(entries + [zero, zero, zero, one], dim=-1).reshape(F, N, 4, 4)
        if self._origin_frames:
            idx = torch.tensor(self._origin_frames, dtype=torch.long, device=qt.device)
            moved = self._origin(qt, self._origin_frames).unsqueeze(1) @ local[idx]
            local = local.index_copy(0, idx, moved)
        return local

    def _world(self, q: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
        """World transforms ``(F, N, 4, 4)`` (frames first) and the batch shape of ``q``."""
        q = self.check_joints(q)
        batch = q.shape[:-1]
        qt = q.reshape(-1, self.n_joints).transpose(0, 1)
        local = self._local(qt)
        base = self.base.to(local) if self._has_base else None
        # one batched matmul per depth level; no in-place writes, so autograd can run through it
        levels = []
        for start, stop, spec in self._levels:
            if spec is None:
                levels.append(local[start:stop] if base is None else base @ local[start:stop])
            else:
                levels.append(levels[-1][spec] @ local[start:stop])
        world = levels[0] if len(levels) == 1 else torch.cat(levels, dim=0)
        return world, batch

    @staticmethod
    def _batch_last(x: torch.Tensor, batch) -> torch.Tensor:
        """``(K, N, ...)`` -> ``(*batch, K, ...)`` (a view when possible)."""
        x = x.movedim(0, 1)
        return x.reshape(*batch, *x.shape[1:])

    def forward_kinematics(self, q, frames: Sequence[str] | None = None) -> torch.Tensor:
        """World transforms of all frames (or the named ones) ``(..., F, 4, 4)`` for ``q (..., J)``."""
        world, batch = self._world(q)
        if frames is not None:
            idx = torch.tensor([self.frame_index(f) for f in frames], dtype=torch.long, device=world.device)
            world = world[idx]
        return self._batch_last(world, batch)

    def _points_from_world(self, world: torch.Tensor, pidx: torch.Tensor) -> torch.Tensor:
        """Point positions ``(P, N, 3)`` from world frames ``(F, N, 4, 4)``."""
        wf = world[self.point_frame[pidx]]
        off = self.offsets.to(world)[pidx]
        return (wf[..., :3, :3] @ off[:, None, :, None]).squeeze(-1) + wf[..., :3, 3]

    def _point_index(self, points) -> torch.Tensor:
        if points is None:
            return torch.arange(len(self.point_names), device=self.theta.device)
        if isinstance(points, torch.Tensor):
            return points.to(device=self.theta.device, dtype=torch.long)
        return torch.tensor([self.point_index(p) if isinstance(p, str) else int(p) for p in points],
                            dtype=torch.long, device=self.theta.device)

    def point_positions(self, q, points: Sequence[str] | None = None) -> torch.Tensor:
        """Positions ``(..., P, 3)`` of all points (or the named ones) for ``q (..., J)``."""
        world, batch = self._world(q)
        return self._batch_last(self._points_from_world(world, self._point_index(points)), batch)

    def forward(self, q) -> torch.Tensor:
        return self.point_positions(q)

    # ------------------------------------------------------------------------------------
    # Jacobians
    # ------------------------------------------------------------------------------------
    def _axis_frames(self, world: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """For each row in ``frames``: the frame whose z-axis (through its origin) is the row's
        joint axis: the frame before the row (standard) or the row's own frame (modified)."""
        frames_list = frames.tolist()
        parent = self.frame_parent[frames]
        modified = self.is_modified[frames]
        eye = self.base.to(world).expand(1, world.shape[1], 4, 4)
        padded = torch.cat([world, eye], dim=0)  # index -1 -> base
        src = torch.where(modified, frames, torch.where(parent >= 0, parent, torch.full_like(parent, -1)))
        axes = padded[src]
        need = [i for i, f in enumerate(frames_list) if f in self._origin_frames and not bool(self.is_modified[f])]
        if need:
            sel = torch.tensor(need, dtype=torch.long, device=world.device)
            origins = self._origin(world, [frames_list[i] for i in need]).unsqueeze(1)
            axes = axes.index_copy(0, sel, axes[sel] @ origins)
        return axes

    def _point_jacobian_world(self, world, pidx, jidx):
        """Points ``x (P, N, 3)`` and ``dx/dq (P, N, 3, Jsel)`` for joint indices ``jidx``."""
        x = self._points_from_world(world, pidx)
        jframes = (self.frame_joint.unsqueeze(0) == jidx.unsqueeze(1)).to(torch.long).argmax(dim=1)
        axes = self._axis_frames(world, jframes)  # (Jsel, N, 4, 4)
        z, o = axes[..., :3, 2], axes[..., :3, 3]
        rel = x.unsqueeze(1) - o.unsqueeze(0)  # (P, Jsel, N, 3)
        rev = torch.linalg.cross(z.unsqueeze(0).expand_as(rel), rel, dim=-1)
        is_rev = self.is_revolute[jframes].view(1, -1, 1, 1)
        cols = torch.where(is_rev, rev, z.unsqueeze(0).expand_as(rel))
        mask = self.frame_ancestor[self.point_frame[pidx]][:, jframes]  # (P, Jsel)
        cols = cols * mask.view(*mask.shape, 1, 1).to(cols.dtype)
        return x, cols.permute(0, 2, 3, 1)

    def point_jacobian(self, q, points: Sequence[str] | None = None, joints: Sequence[str] | None = None):
        """Point positions ``(..., P, 3)`` and their Jacobian ``(..., P, 3, J)`` with respect to
        the joints (all, or the named ones), analytically: ``z x (x - o)`` for revolute and ``z``
        for prismatic joints whose frame is an ancestor of the point."""
        world, batch = self._world(q)
        pidx = self._point_index(points)
        if joints is None:
            jidx = torch.arange(self.n_joints, device=world.device)
        else:
            jidx = torch.tensor([self.joint_index(j) for j in joints], dtype=torch.long, device=world.device)
        x, jac = self._point_jacobian_world(world, pidx, jidx)
        return self._batch_last(x, batch), self._batch_last(jac, batch)

    def frame_jacobian(self, q, frame: str) -> torch.Tensor:
        """Geometric Jacobian ``(..., 6, J)`` of a frame's origin: rows ``[v; omega]`` in world
        coordinates (as roboticstoolbox's ``jacob0``)."""
        world, batch = self._world(q)
        f = self.frame_index(frame)
        jidx = torch.arange(self.n_joints, device=world.device)
        jframes = (self.frame_joint.unsqueeze(0) == jidx.unsqueeze(1)).to(torch.long).argmax(dim=1)
        axes = self._axis_frames(world, jframes)
        z, o = axes[..., :3, 2], axes[..., :3, 3]
        x = world[f, :, :3, 3]
        is_rev = self.is_revolute[jframes].view(-1, 1, 1)
        lin = torch.where(is_rev, torch.linalg.cross(z, x.unsqueeze(0) - o, dim=-1), z)
        ang = torch.where(is_rev, z, torch.zeros_like(z))
        mask = self.frame_ancestor[f][jframes].view(-1, 1, 1).to(z.dtype)
        jac = torch.cat([lin, ang], dim=-1) * mask  # (J, N, 6)
        return jac.permute(1, 2, 0).reshape(*batch, 6, self.n_joints)

    # ------------------------------------------------------------------------------------
    # calibration parameters: Jacobians with respect to DH constants and point offsets
    # ------------------------------------------------------------------------------------
    def parameter_jacobian(self, q, params: Sequence[tuple[str, int]], points=None):
        """Point positions ``(..., P, 3)`` and their Jacobian ``(..., P, 3, K)`` with respect to
        the constants ``params``: ``(kind, index)`` with kind ``"theta"``, ``"d"``, ``"a"``,
        ``"alpha"`` (index a frame), ``"origin_x|y|z"`` (index a link's first frame) or
        ``"offset_x|y|z"`` (index a point)."""
        world, batch = self._world(q)
        pidx = self._point_index(points)
        x = self._points_from_world(world, pidx)
        P, N = x.shape[:2]
        cols = []
        pframe = self.point_frame[pidx]
        eye = self.base.to(world).expand(1, N, 4, 4)
        padded = torch.cat([world, eye], dim=0)
        for kind, i in params:
            if kind.startswith("offset_"):
                k = "xyz".index(kind[-1])
                col = torch.zeros_like(x)
                hit = (pidx == i).nonzero().flatten()
                if len(hit):
                    col[hit] = world[self.point_frame[i], :, :3, k].unsqueeze(0).expand(len(hit), N, 3)
                cols.append(col)
                continue
            f = int(i)
            desc = self.frame_ancestor[pframe, f].view(P, 1, 1).to(x.dtype)
            modified = bool(self.is_modified[f])
            if kind.startswith("origin_"):
                k = "xyz".index(kind[-1])
                parent = padded[int(self.frame_parent[f])]
                col = parent[:, :3, k].unsqueeze(0).expand(P, N, 3)
            elif kind in ("theta", "d"):
                axis = self._axis_frames(world, torch.tensor([f], device=world.device))[0]
                z, o = axis[:, :3, 2], axis[:, :3, 3]
                col = torch.linalg.cross(z.expand_as(x), x - o, dim=-1) if kind == "theta" else z.expand_as(x)
            elif kind in ("a", "alpha"):
                if modified:  # the frame before the row, with its origin
                    parent = padded[int(self.frame_parent[f])]
                    ref = parent if f not in self._origin_frames else parent @ self._origin(world, [f])[0]
                else:
                    ref = world[f]
                xa, o = ref[:, :3, 0], ref[:, :3, 3]
                col = xa.expand_as(x) if kind == "a" else torch.linalg.cross(xa.expand_as(x), x - o, dim=-1)
            else:
                raise ValueError(f"{self.name}: unknown parameter kind {kind!r}")
            cols.append(col * desc)
        jac = torch.stack(cols, dim=-1) if cols else x.new_zeros(P, N, 3, 0)
        return self._batch_last(x, batch), self._batch_last(jac, batch)

    def get_parameter(self, kind: str, index: int) -> float:
        return float(self._parameter_tensor(kind)[self._parameter_slot(kind, index)])

    def set_parameter(self, kind: str, index: int, value: float) -> None:
        with torch.no_grad():
            self._parameter_tensor(kind)[self._parameter_slot(kind, index)] = float(value)

    def _parameter_tensor(self, kind: str) -> torch.Tensor:
        if kind in ROW_PARAMETERS:
            return getattr(self, kind)
        if kind.startswith("origin_") and kind[-1] in "xyz" and len(kind) == 8:
            return self.origin_xyz
        if kind.startswith("offset_") and kind[-1] in "xyz" and len(kind) == 8:
            return self.offsets
        raise ValueError(f"{self.name}: unknown parameter kind {kind!r}")

    def _parameter_slot(self, kind: str, index: int):
        if kind in ROW_PARAMETERS:
            return index
        if kind.startswith("origin_") and index not in self._origin_frames:
            raise ValueError(f"{self.name}: frame {self.frame_names[index]!r} has no link origin to set")
        return (index, "xyz".index(kind[-1]))

    # ------------------------------------------------------------------------------------
    # rebuilding
    # ------------------------------------------------------------------------------------
    def links(self) -> list[Link]:
        """The tree's links with the *current* parameter values (what a file stores)."""
        out = []
        values = {k: getattr(self, k).detach().cpu().tolist() for k in ROW_PARAMETERS}
        xyz = self.origin_xyz.detach().cpu().tolist()
        rpy = self.origin_rpy.detach().cpu().tolist()
        offsets = self.offsets.detach().cpu().tolist()
        for link in self._links:
            joints = []
            for row in link.joints:
                f = self.frame_names.index(row.name)
                joints.append(DHJoint(row.name, row.type, values["theta"][f], values["d"][f], values["a"][f],
                                      values["alpha"][f], row.lower, row.upper, row.convention))
            first = self.frame_names.index(link.joints[0].name)
            points = {}
            for pname, spec in link.points.items():
                points[pname] = {"offset": tuple(offsets[self.point_names.index(pname)]), "frame": spec["frame"]}
            out.append(Link(link.name, joints, link.parent, link.parent_frame, tuple(xyz[first]),
                            tuple(rpy[first]), points))
        return out

    def copy(self) -> KinematicTree:
        """An independent tree with the current parameter values."""
        return KinematicTree(self.links(), name=self.name, segments=self.segments, base=self.base.cpu(),
                             length_unit=self.length_unit, dtype=self.theta.dtype, device=self.theta.device)

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, links={len(self._links)}, frames={self.n_frames}, "
                f"joints={self.n_joints}, points={len(self.point_names)}")


def dh_chain(joints: Iterable[DHJoint], *, name: str = "chain", base=None, tool=None, **kwargs) -> KinematicTree:
    """A serial DH chain as a one-link tree; ``tool`` (a ``(4, 4)`` transform) adds a fixed
    ``"tool"`` frame after the last row, and a ``"tool"`` point at its origin."""
    links = [Link(name, list(joints), points={"tip": (0.0, 0.0, 0.0)})]
    if tool is not None:
        from .transforms import matrix_to_rpy

        tool = torch.as_tensor(tool, dtype=torch.float64)
        links.append(Link("tool", [DHJoint("tool", "fixed")], parent=name,
                          origin_xyz=tuple(tool[:3, 3].tolist()), origin_rpy=tuple(matrix_to_rpy(tool).tolist()),
                          points={"tool": (0.0, 0.0, 0.0)}))
    return KinematicTree(links, name=name, base=base, **kwargs)
