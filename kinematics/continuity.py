"""Joint-angle trajectories that are continuous in time.

A frame-by-frame fit can land on a different branch of the same pose (a 3-DOF joint reaches each
orientation twice, a joint no marker pins takes any value) or on another turn of an angle; the
markers cannot tell, a motion model can. Three passes make a fitted trajectory continuous
without making it fit worse:

1. :func:`keep_on_branch`: where a frame's angles jump from its neighbour's, refit it from that
   neighbour's solution, scanning forward and then back; the refit is kept when it explains the
   markers as well (so a jump the markers demand stays).
2. :func:`hold_unobserved`: a joint that no visible marker moves in a frame (a digit whose markers
   are occluded) is interpolated in time between the frames that see it; the markers do not
   change, as nothing seen depends on it.
3. :func:`unwrap_angles`: every revolute joint without limits is kept within half a turn of its
   previous fitted value (adding whole turns, which change no point).
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["frame_observed", "hold_unobserved", "joint_marker_mask", "keep_on_branch", "unlimited_revolute",
           "unwrap_angles"]


def joint_marker_mask(tree, pidx: torch.Tensor) -> torch.Tensor:
    """``(P, J)`` bool: whether joint ``j`` moves the point of marker ``p`` (``pidx (P,)``)."""
    frames = tree.frame_joint >= 0
    joint_frame = torch.nonzero(frames).flatten()[torch.argsort(tree.frame_joint[frames])]
    return tree.frame_ancestor[tree.point_frame[pidx]][:, joint_frame]


def frame_observed(tree, visible: torch.Tensor, pidx: torch.Tensor) -> torch.Tensor:
    """``(T, J)`` bool: joints that some marker visible in the frame (``visible (T, P)``) moves."""
    mask = joint_marker_mask(tree, pidx).to(torch.float64)
    return (visible.to(torch.float64) @ mask) > 0


def unlimited_revolute(tree) -> torch.Tensor:
    """``(J,)`` bool: revolute joints without limits (their values are only defined up to whole turns)."""
    revolute = torch.tensor([bool(tree.is_revolute[tree.frame_index(j)]) for j in tree.joint_names],
                            device=tree.lower.device)
    return revolute & ~torch.isfinite(tree.lower) & ~torch.isfinite(tree.upper)


def unwrap_angles(tree, angles: torch.Tensor) -> torch.Tensor:
    """``angles (T, J)`` with each unlimited revolute joint moved by whole turns so that it stays
    within half a turn of its previous fitted frame (NaN rows are passed over)."""
    free = unlimited_revolute(tree)
    ok = torch.isfinite(angles).all(-1)
    if not bool(free.any()) or int(ok.sum()) < 2:
        return angles
    out = angles.clone()
    rows = torch.nonzero(ok).flatten()
    values = out[rows][:, free]
    step = torch.diff(values, dim=0)
    turns = torch.round(step / (2 * math.pi))
    values = values - 2 * math.pi * torch.cat([torch.zeros_like(values[:1]), torch.cumsum(turns, 0)])
    # the trajectory's own turn: its median within (-pi, pi]
    centre = torch.round(values.median(dim=0).values / (2 * math.pi))
    sub = out[rows]
    sub[:, free] = values - 2 * math.pi * centre
    out[rows] = sub
    return out


def hold_unobserved(angles: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``angles (T, J)`` with every joint interpolated linearly in time over the fitted frames where
    ``observed (T, J)`` is False, between the nearest frames where it is True (held at the ends);
    a joint never observed keeps its values."""
    ok = torch.isfinite(angles).all(-1)
    out = angles.clone()
    rows = torch.nonzero(ok).flatten().cpu().numpy()
    if rows.size == 0:
        return out
    values = out[rows].detach().cpu().numpy().copy()
    seen = observed[rows].cpu().numpy()
    for j in range(values.shape[1]):
        known = np.flatnonzero(seen[:, j])
        if 0 < known.size < rows.size:
            values[:, j] = np.interp(rows, rows[known], values[known, j])
    out[rows] = torch.as_tensor(values, dtype=out.dtype, device=out.device)
    return out


def _jumps(step: torch.Tensor, typical: torch.Tensor, both: torch.Tensor, factor: float,
           minimum: float) -> torch.Tensor:
    """Whether a frame-to-frame step ``(J,)`` is a jump: some joint seen in both frames moves by more
    than ``factor`` times its typical step and by more than ``minimum``."""
    big = (step.abs() > factor * typical) & (step.abs() > minimum) & both
    return bool(big.any())


def keep_on_branch(tree, angles: torch.Tensor, markers: torch.Tensor, visible: torch.Tensor, pidx: torch.Tensor,
                   solve, *, factor: float = 8.0, minimum: float = 0.25, tolerance: float = 0.02,
                   floor: float = 0.0) -> tuple[torch.Tensor, int]:
    """Refit, from the neighbour's solution, every frame whose angles jump from it, in a forward
    scan and then a backward one (which carries the branch of the frames after a jump back over
    frames the first scan could not move); keep a refit whose RMS residual is within ``tolerance`` (relative) plus ``floor``
    (data units: the trial's noise) of the frame's own.

    Args:
        angles: ``(T, J)`` fitted angles (NaN rows: not fitted).
        markers, visible: ``(T, P, 3)`` and ``(T, P)``; ``pidx (P,)`` the markers' points.
        solve: ``solve(q0 (N, J), targets (N, P, 3), visible (N, P)) -> (q (N, J), cost (N,))``.
        factor, minimum: a joint's step is a jump when above ``factor`` times its median step and
            above ``minimum`` (radians or length units).
    Returns:
        the angles and the number of frames refitted onto the neighbour's branch.
    """
    ok = torch.isfinite(angles).all(-1)
    rows = torch.nonzero(ok).flatten().tolist()
    if len(rows) < 3:
        return angles, 0
    out = unwrap_angles(tree, angles)
    observed = frame_observed(tree, visible, pidx)
    idx = torch.tensor(rows, device=angles.device)
    typical = torch.diff(out[idx], dim=0).abs().median(dim=0).values.clamp_min(1e-6)
    n_seen = visible.sum(-1).to(angles.dtype).clamp_min(1)

    def cost_of(q, t):
        x = tree.point_positions(q.unsqueeze(0), pidx)[0]
        sq = ((x - markers[t]) ** 2).sum(-1)
        return torch.where(visible[t], sq, torch.zeros_like(sq)).sum()

    moved = 0
    for order in (rows, rows[::-1]):
        for before, t in zip(order[:-1], order[1:]):
            both = observed[t] & observed[before]
            if not _jumps(out[t] - out[before], typical, both, factor, minimum):
                continue
            q, cost = solve(out[before].unsqueeze(0), markers[t].unsqueeze(0), visible[t].unsqueeze(0))
            own = cost_of(out[t], t)
            allowed = (torch.sqrt(own / n_seen[t]) * (1 + tolerance) + floor) ** 2 * n_seen[t]
            closer = (q[0] - out[before]).abs()[both].sum() < (out[t] - out[before]).abs()[both].sum()
            if float(cost[0]) <= float(allowed) and bool(closer):
                out[t] = q[0]
                moved += 1
        out = unwrap_angles(tree, out)
    return out, moved
