"""Link lengths from a marker recording: median distances between the markers of each segment.

A :class:`~kinematics.dh.Segment` names a DH constant (``a`` or ``d`` of one row) and the two
points whose distance it is. Its length is the median, over the frames where both markers are
seen, of their distance: robust to the skin sliding over the joints and to single bad frames.
Segments whose markers are not both in the recording keep the skeleton's value scaled by the
median ratio measured/default of the segments that were measured (another individual or
species has a different size, but similar proportions).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from capture.files import MarkerTrajectories

from .dh import KinematicTree

__all__ = ["SegmentLength", "calibrate_lengths", "segment_lengths"]

log = logging.getLogger(__name__)

#: fewer frames with both markers than this and a segment counts as not measured
MIN_FRAMES = 10


@dataclass(frozen=True)
class SegmentLength:
    """One segment's calibration: the length used, how it was found and the spread seen."""

    name: str
    length: float
    measured: bool
    frames: int  # frames with both markers
    std: float  # standard deviation of the measured distance (NaN if not measured)
    default: float


def segment_lengths(tree: KinematicTree, markers: MarkerTrajectories,
                    points: Mapping[str, str]) -> dict[str, SegmentLength]:
    """Median length of every segment of ``tree`` (see the module docstring).

    Args:
        tree: a skeleton with segments (the built-in bat has one per bone).
        markers: the recording.
        points: point name -> marker name (the inverse of what :func:`resolve_markers` pairs).
    """
    measured, results = {}, {}
    for seg in tree.segments:
        default = tree.get_parameter(seg.param, tree.frame_index(seg.frame))
        names = [points.get(p) for p in seg.between]
        if None in names or any(n not in markers.names for n in names):
            continue
        pa = markers.points[:, markers.names.index(names[0])]
        pb = markers.points[:, markers.names.index(names[1])]
        dist = np.linalg.norm(pa - pb, axis=1)
        dist = dist[np.isfinite(dist)]
        if dist.size >= MIN_FRAMES:
            measured[seg.name] = (float(np.median(dist)), dist.size, float(dist.std()), default)
    ratios = [m[0] / m[3] for m in measured.values() if m[3] > 0]
    scale = float(np.median(ratios)) if ratios else 1.0
    for seg in tree.segments:
        default = tree.get_parameter(seg.param, tree.frame_index(seg.frame))
        if seg.name in measured:
            length, frames, std, _ = measured[seg.name]
            results[seg.name] = SegmentLength(seg.name, length, True, frames, std, default)
        else:
            results[seg.name] = SegmentLength(seg.name, default * scale, False, 0, float("nan"), default)
    return results


def calibrate_lengths(tree: KinematicTree, markers: MarkerTrajectories, points: Mapping[str, str],
                      *, segments: Sequence[str] | None = None) -> tuple[KinematicTree, dict[str, SegmentLength]]:
    """A copy of ``tree`` with its segment lengths set from ``markers`` (the given segments, or
    all), and the per-segment calibration record.

    Every other length of the tree (link origins, point offsets, the ``a`` and ``d`` of rows
    that are not segments) is scaled by the median ratio measured/default too, so a skeleton
    given in cm fits a recording in mm or m, or a smaller species."""
    lengths = segment_lengths(tree, markers, points)
    calibrated = tree.copy()
    ratios = [s.length / s.default for s in lengths.values() if s.measured and s.default > 0]
    scale = float(np.median(ratios)) if ratios else 1.0
    if scale != 1.0:
        segment_rows = {(seg.param, calibrated.frame_index(seg.frame)) for seg in tree.segments}
        with torch.no_grad():
            calibrated.origin_xyz.mul_(scale)
            calibrated.offsets.mul_(scale)
            for kind in ("a", "d"):
                values = getattr(calibrated, kind)
                for f in range(calibrated.n_frames):
                    if (kind, f) not in segment_rows:
                        values[f] *= scale
    chosen = list(lengths) if segments is None else list(segments)
    for name in chosen:
        if name not in lengths:
            raise ValueError(f"{tree.name}: no segment named {name!r} (segments: {', '.join(lengths)})")
        seg = next(s for s in tree.segments if s.name == name)
        calibrated.set_parameter(seg.param, calibrated.frame_index(seg.frame), lengths[name].length)
    unmeasured = [n for n in chosen if not lengths[n].measured]
    if unmeasured:
        log.info("%s: segments without both markers keep scaled default lengths: %s", tree.name, ", ".join(unmeasured))
    return calibrated, lengths


def wing_constants(tree: KinematicTree) -> list[tuple[str, int]]:
    """The DH constants a whole-trial calibration of the built-in bat frees: every segment
    length, and the twists (``alpha``) of the elbow, wrist and digit rows, which set the
    pronation of the forearm and hand and tilt each digit's flexion plane."""
    params = [(seg.param, tree.frame_index(seg.frame)) for seg in tree.segments]
    for name in tree.frame_names:
        if any(key in name for key in ("elbow_", "wrist_", "cmc", "mcp")) and name.endswith(("_flexion", "_spread")):
            params.append(("alpha", tree.frame_index(name)))
    return params


def refine_constants(tree: KinematicTree, angles: torch.Tensor, markers: torch.Tensor, points: Sequence[str],
                     params: Sequence[tuple[str, int]], *, offsets: bool = True, rounds: int = 10,
                     length_scale: float | None = None, angle_scale: float = 0.5,
                     noise: float = 0.1) -> tuple[torch.Tensor, list[float]]:
    """Calibrate DH constants (and the marker offsets) jointly with the joint angles of a whole
    trial, in place: bundle adjustment.

    Each round is one Levenberg-Marquardt step on the constants and on every frame's joint
    angles at once; the angles are eliminated frame by frame (a batched Schur complement), so a
    step costs one ``(J, J)`` solve per frame and one ``(K, K)`` solve. A Gaussian prior keeps
    each constant near its starting value (``length_scale`` in data units for lengths and
    offsets, default a fifth of the median segment length; ``angle_scale`` radians for
    angles), weighted as ``(noise * length_scale)**2`` per frame, so a constant the markers do
    not determine stays put.

    Args:
        tree: the skeleton; its constants are changed.
        angles: ``(T, J)`` fitted joint values (NaN rows are not used).
        markers: ``(T, M, 3)`` with NaN for missing markers.
        points: ``M`` point names, one per marker.
        params: ``(kind, index)`` constants (see :meth:`KinematicTree.parameter_jacobian`).
        offsets: also calibrate the offsets of the marker points.
    Returns:
        The refitted ``(T, J)`` angles and the trial cost (sum of squared residuals) per round.
    """
    pidx = torch.tensor([tree.point_index(p) for p in points], dtype=torch.long, device=angles.device)
    params = list(params)
    if offsets:
        params += [(f"offset_{axis}", int(i)) for i in pidx.tolist() for axis in "xyz"]
    dtype = angles.dtype
    if length_scale is None:
        segs = [abs(tree.get_parameter(seg.param, tree.frame_index(seg.frame))) for seg in tree.segments]
        length_scale = 0.2 * float(np.median(segs)) if segs else 1.0
    scales = torch.tensor([angle_scale if kind in ("alpha", "theta") else length_scale for kind, _ in params],
                          dtype=dtype, device=angles.device)
    start = _values(tree, params, angles)
    ok = torch.isfinite(angles).all(-1)
    q, y = angles[ok], markers[ok]
    visible = torch.isfinite(y).all(-1)
    weight = visible.to(dtype).unsqueeze(-1)
    y0 = torch.where(visible.unsqueeze(-1), y, torch.zeros_like(y))
    prior_weight = (noise * length_scale) ** 2 * q.shape[0] / scales**2
    eye = torch.eye(tree.n_joints, dtype=dtype, device=angles.device)
    lower, upper = tree.lower.to(angles), tree.upper.to(angles)

    def total_cost(q, p):
        x = tree.point_positions(q, pidx)
        return float((((x - y0) * weight) ** 2).sum() + (prior_weight * (p - start) ** 2).sum())

    p = start.clone()
    cost, lam, history = total_cost(q, p), 1e-3, []
    for _ in range(rounds):
        x, jq = tree.point_jacobian(q, pidx)  # (N, P, 3), (N, P, 3, J)
        _, jp = tree.parameter_jacobian(q, params, points=pidx)  # (N, P, 3, K)
        r = ((x - y0) * weight).flatten(1, 2).unsqueeze(-1)  # (N, 3P, 1)
        a = (jq * weight.unsqueeze(-1)).flatten(1, 2)
        b = (jp * weight.unsqueeze(-1)).flatten(1, 2)
        # joints on a limit that the gradient pushes out of the box are held (an active set)
        push = (a.transpose(1, 2) @ r).squeeze(-1)
        held = ((q <= lower) & (push > 0)) | ((q >= upper) & (push < 0))
        a = a * (~held).to(dtype).unsqueeze(1)
        hqq = a.transpose(1, 2) @ a
        hqp = a.transpose(1, 2) @ b
        hpp = (b.transpose(1, 2) @ b).sum(0) + torch.diag(prior_weight)
        gq = a.transpose(1, 2) @ r
        gp = (b.transpose(1, 2) @ r).sum(0).squeeze(-1) + prior_weight * (p - start)
        floor = 1e-6 * hqq.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-12)
        for _attempt in range(8):
            dq_sys = hqq + lam * torch.diag_embed(hqq.diagonal(dim1=-2, dim2=-1)) + floor.view(-1, 1, 1) * eye
            factor = torch.linalg.cholesky(dq_sys)
            solved = torch.cholesky_solve(torch.cat([hqp, gq], dim=-1), factor)  # (N, J, K + 1)
            x_p, y_q = solved[..., :-1], solved[..., -1:]
            schur = hpp + lam * torch.diag(hpp.diagonal()) - (hqp.transpose(1, 2) @ x_p).sum(0)
            rhs = gp - (hqp.transpose(1, 2) @ y_q).sum(0).squeeze(-1)
            dp = -torch.cholesky_solve(rhs.unsqueeze(-1), torch.linalg.cholesky(schur)).squeeze(-1)
            dq = -(y_q + x_p @ dp.view(1, -1, 1)).squeeze(-1)
            trial_q, trial_p = tree.clamp(q + dq), p + dp
            _set_values(tree, params, trial_p)
            trial = total_cost(trial_q, trial_p)
            if trial < cost:
                q, p, cost, lam = trial_q, trial_p, trial, max(lam * 0.3, 1e-9)
                break
            _set_values(tree, params, p)
            lam *= 10.0
        history.append(cost)
        log.info("%s: calibration round cost %.4g", tree.name, cost)
    refitted = angles.clone()
    refitted[ok] = q
    return refitted, history


def _values(tree: KinematicTree, params, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor([tree.get_parameter(kind, i) for kind, i in params], dtype=like.dtype, device=like.device)


def _set_values(tree: KinematicTree, params, values: torch.Tensor) -> None:
    for (kind, i), value in zip(params, values.tolist()):
        tree.set_parameter(kind, i, value)
