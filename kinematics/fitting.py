"""Joint angles from 3-D markers: batched, projected Levenberg-Marquardt on the point Jacobian.

Each frame is its own least-squares problem ``min_q sum_m |x_m(q) - y_m|^2`` over the markers seen
in that frame (NaN markers get zero weight). The solver is Levenberg-Marquardt with the analytic
point Jacobian of :class:`~kinematics.dh.KinematicTree`, batched over frames (one Cholesky solve
of a ``(J, J)`` system per frame and iteration, no Python loop over frames), projected onto the
joint limits after every step, and with a small absolute damping so that joints no marker sees
stay where they started instead of drifting.

The trial is swept in blocks of consecutive frames: every frame of a block starts from the last
solution of the block before it (warm start; ``block=1`` starts each frame from the previous
one). The first frame, the first frame after a long gap, and a block whose residual jumps
start from the best of several batched random restarts; afterwards, all frames whose residual
is still far above the trial's median are refitted from random starts and from their
neighbours' solutions in one batch. A random start never moves a joint that no marker of the frame
sees: it keeps the warm value. Frames with fewer than ``min_markers`` markers are reported and
skipped (their joint angles are NaN), never fitted to garbage.

Then (``continuous=True``, the default) the trajectory is made continuous in time
(:mod:`kinematics.continuity`): a frame whose angles jump from its neighbour's is refitted from
the neighbour's solution and kept on that branch when the markers allow it, joints a frame does
not see are interpolated between the frames that see them, and unlimited revolute joints are
unwrapped. An optional final pass refines all frames together with a temporal smoothness term
``w |q_t - (q_{t-1} + q_{t+1}) / 2|^2`` (neighbours held at their current values, Jacobi style).
Fit at the recording's full rate where it is high, and subsample afterwards: the warm starts and
the continuity passes rely on neighbouring frames being close.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from capture.files import write_csv

from .continuity import (
    frame_observed,
    hold_unobserved,
    joint_marker_mask,
    keep_on_branch,
    unlimited_revolute,
    unwrap_angles,
)
from .determination import determine_joints
from .dh import KinematicTree, listing

__all__ = ["JointFit", "fit_joint_angles", "solve_frames"]

log = logging.getLogger(__name__)

#: pull of a frame's solution towards its warm start, relative to the frame's mean curvature
#: (see ``solve_frames``' ``anchor``): negligible for a joint the markers pin down
ANCHOR_WEIGHT = 1e-4


@dataclass
class JointFit:
    """A fitted joint-angle trajectory and how well it explains the markers.

    Attributes:
        joint_names: ``J`` joint names (the columns of ``angles``).
        angles: ``(T, J)`` joint values (radians / length unit), NaN rows for skipped frames.
        marker_names, point_names: the ``M`` markers used and the skeleton points they drive.
        residuals: ``(T, M)`` distance from each marker to its point (data units), NaN where
            the marker is missing or the frame was skipped.
        frame_index: ``(T,)`` frame numbers in the source recording.
        skipped: positions (0-based rows) of the frames skipped for too few markers.
        unobserved_joints: joints that move no marker that was used (their values are only
            the damped starting values).
        seconds: wall-clock time of the fit.
        length_unit: the data's unit (for the report).
        determination: ``{joint: JointDetermination}``, how well the markers determine each
            joint (:mod:`kinematics.determination`).
    """

    joint_names: list[str]
    angles: torch.Tensor
    marker_names: list[str]
    point_names: list[str]
    residuals: torch.Tensor
    frame_index: np.ndarray
    skipped: list[int] = field(default_factory=list)
    unobserved_joints: list[str] = field(default_factory=list)
    seconds: float = 0.0
    length_unit: str | None = None
    determination: dict = field(default_factory=dict)

    @property
    def determined_joints(self) -> list[str]:
        """The joints the markers determine (all of them when no determination was made)."""
        if not self.determination:
            return [j for j in self.joint_names if j not in self.unobserved_joints]
        return [j for j in self.joint_names if self.determination[j].determined]

    @property
    def poorly_determined_joints(self) -> list[str]:
        """Joints some marker moves that the markers still do not determine (see
        :mod:`kinematics.determination`)."""
        return [j for j, d in self.determination.items() if not d.determined and j not in self.unobserved_joints]

    @property
    def fitted(self) -> torch.Tensor:
        """``(T,)`` bool: frames that were fitted."""
        return torch.isfinite(self.angles).all(dim=-1)

    def summary(self) -> dict:
        """The report: frames, markers used, median / 95th percentile residuals overall and per
        marker (data units), skipped frames and seconds."""
        res = self.residuals.detach().cpu().numpy()
        seen = res[np.isfinite(res)]
        per_marker = {}
        for m, name in enumerate(self.marker_names):
            col = res[:, m][np.isfinite(res[:, m])]
            per_marker[name] = {"frames": int(col.size),
                                "median": float(np.median(col)) if col.size else None,
                                "p95": float(np.percentile(col, 95)) if col.size else None}
        return {
            "frames": int(self.angles.shape[0]),
            "frames_fitted": int(self.fitted.sum()),
            "frames_skipped": [int(self.frame_index[i]) for i in self.skipped],
            "markers_used": list(self.marker_names),
            "points": list(self.point_names),
            "observations": int(seen.size),
            "median_residual": float(np.median(seen)) if seen.size else None,
            "p95_residual": float(np.percentile(seen, 95)) if seen.size else None,
            "max_residual": float(seen.max()) if seen.size else None,
            "units": self.length_unit,
            "per_marker": per_marker,
            "unobserved_joints": list(self.unobserved_joints),
            "poorly_determined_joints": self.poorly_determined_joints,
            "joints": {name: d.as_dict() for name, d in self.determination.items()},
            "seconds": float(self.seconds),
        }

    def write_csv(self, path, *, degrees: bool = False, revolute: Sequence[bool] | None = None):
        """Write ``frame, <joint>...`` rows atomically (empty cells for skipped frames).

        ``degrees`` converts the columns flagged in ``revolute`` (default: all) to degrees."""
        angles = self.angles.detach().cpu().numpy().astype(np.float64)
        if degrees:
            flags = np.ones(len(self.joint_names), bool) if revolute is None else np.asarray(revolute, bool)
            angles = np.where(flags, np.degrees(angles), angles)
        rows = ([int(f)] + ["" if not math.isfinite(v) else repr(float(v)) for v in row]
                for f, row in zip(self.frame_index, angles))
        return write_csv(path, ["frame"] + list(self.joint_names), rows)

    def write_residuals_csv(self, path):
        """Write ``frame, <marker>...`` rows of marker residuals (data units) atomically; empty
        cells where a marker was missing or the frame skipped."""
        res = self.residuals.detach().cpu().numpy().astype(np.float64)
        rows = ([int(f)] + ["" if not math.isfinite(v) else repr(float(v)) for v in row]
                for f, row in zip(self.frame_index, res))
        return write_csv(path, ["frame"] + list(self.marker_names), rows)

    def sequences(self, min_length: int = 2) -> list[torch.Tensor]:
        """The fitted frames as NaN-free runs ``(T_i, J)``: ready for ``torch_gpdm.GPDM``."""
        ok = self.fitted.cpu().numpy()
        runs, start = [], None
        for t, good in enumerate(np.append(ok, False)):
            if good and start is None:
                start = t
            elif not good and start is not None:
                if t - start >= min_length:
                    runs.append(self.angles[start:t].detach())
                start = None
        return runs


def _cost(tree, q, targets, weight, pidx, prior, prior_weight):
    """Per-frame cost ``(N,)``: weighted squared marker error plus the prior term (``prior_weight``
    a float or ``(N, J)`` weights)."""
    x = tree.point_positions(q, pidx)
    cost = ((x - targets) ** 2 * weight).sum(dim=(-1, -2))
    if prior is not None:
        cost = cost + (prior_weight * (q - prior) ** 2).sum(-1)
    return cost


def solve_frames(tree: KinematicTree, q0: torch.Tensor, targets: torch.Tensor, visible: torch.Tensor,
                 pidx: torch.Tensor, *, iterations: int = 30, tolerance: float = 1e-10,
                 prior: torch.Tensor | None = None, prior_weight: float = 0.0, damping: float = 1e-6,
                 anchor: torch.Tensor | None = None, anchor_weight: float = 0.0):
    """Levenberg-Marquardt for ``N`` independent frames at once.

    Args:
        tree: the skeleton.
        q0: ``(N, J)`` starting joint values.
        targets: ``(N, P, 3)`` marker positions (values where ``visible`` is False are ignored).
        visible: ``(N, P)`` bool.
        pidx: ``(P,)`` indices of the tree points the markers drive.
        iterations: at most this many iterations.
        tolerance: stop when no frame improves its cost by more than this fraction.
        prior, prior_weight: optional ``(N, J)`` values that ``q`` is pulled to with weight
            ``prior_weight`` (the smoothness pass).
        damping: absolute damping relative to the mean curvature (keeps unobserved joints put).
        anchor, anchor_weight: optional ``(N, J)`` values (a neighbouring frame's solution) that
            ``q`` is pulled to with ``anchor_weight`` times each frame's mean curvature at ``q0``:
            a determined joint barely feels it, while a combination of joints the markers leave
            free (the wrist against the digits' spreads) stays at the neighbour's values instead
            of wandering. After the anchored solve a few free iterations follow, so the anchor
            only chooses the basin. Not used together with ``prior``.
    Returns:
        ``q (N, J)`` and the final cost ``(N,)``.
    """
    weight = visible.to(q0.dtype).unsqueeze(-1)
    targets = torch.where(visible.unsqueeze(-1), targets, torch.zeros_like(targets))
    q = tree.clamp(q0)
    cost = _cost(tree, q, targets, weight, pidx, prior, prior_weight)
    lam = torch.full_like(cost, 1e-3)
    # a frame fitted to rounding error is done, whatever its relative gain (tips seen alone)
    exact = 1e-20 * ((targets * weight) ** 2).sum(dim=(-1, -2)).clamp_min(1e-300)
    lower, upper = tree.lower.to(q), tree.upper.to(q)
    anchored = anchor is not None and anchor_weight > 0
    if anchored:
        if prior is not None:
            raise ValueError("solve_frames takes a prior or an anchor, not both")
        _, jac = tree.point_jacobian(q, pidx)
        jw = (jac * weight.unsqueeze(-1)).flatten(1, 2)
        curvature = (jw ** 2).sum(1).mean(-1, keepdim=True)  # (N, 1): mean diagonal of J^T J
        prior, prior_weight = anchor, anchor_weight * curvature
        cost = _cost(tree, q, targets, weight, pidx, prior, prior_weight)
    pw = torch.as_tensor(prior_weight, dtype=q.dtype, device=q.device).expand_as(q)
    for _ in range(iterations):
        x, jac = tree.point_jacobian(q, pidx)  # (N, P, 3), (N, P, 3, J)
        residual = (x - targets) * weight
        jw = (jac * weight.unsqueeze(-1)).flatten(1, 2)  # (N, 3P, J)
        hessian = jw.transpose(1, 2) @ jw
        gradient = (jw.transpose(1, 2) @ residual.flatten(1, 2).unsqueeze(-1)).squeeze(-1)
        if prior is not None:
            hessian = hessian + torch.diag_embed(pw)
            gradient = gradient + pw * (q - prior)
        # active set: a joint on a limit whose descent direction leaves the box is held there
        held = ((q <= lower) & (gradient > 0)) | ((q >= upper) & (gradient < 0))
        if bool(held.any()):
            keep = (~held).to(q.dtype)
            hessian = hessian * keep.unsqueeze(-1) * keep.unsqueeze(-2) + torch.diag_embed(held.to(q.dtype))
            gradient = gradient * keep
        diag = hessian.diagonal(dim1=-2, dim2=-1)
        floor = damping * diag.mean(-1, keepdim=True).clamp_min(1e-12)
        system = hessian + torch.diag_embed(lam.unsqueeze(-1) * diag + floor)
        factor, info = torch.linalg.cholesky_ex(system)
        step = -torch.cholesky_solve(gradient.unsqueeze(-1), factor).squeeze(-1)
        step = torch.where((info == 0).unsqueeze(-1), step, torch.zeros_like(step))
        trial = tree.clamp(q + step)
        trial_cost = _cost(tree, trial, targets, weight, pidx, prior, prior_weight)
        better = trial_cost < cost
        gain = torch.where(better, (cost - trial_cost) / cost.clamp_min(1e-300), torch.zeros_like(cost))
        q = torch.where(better.unsqueeze(-1), trial, q)
        cost = torch.where(better, trial_cost, cost)
        lam = torch.where(better, lam * 0.3, lam * 10.0).clamp(1e-9, 1e9)
        # a frame is done when its accepted step gains little, or steps keep failing under heavy damping
        done = (better & (gain < tolerance)) | (~better & (lam > 1e4)) | (cost <= exact)
        if bool(done.all()):
            break
    if anchored:
        # the anchor chose the basin; a few free iterations remove its pull on what the markers pin
        # down (a direction they leave free has no gradient, and stays where the anchor put it)
        return solve_frames(tree, q, targets, visible, pidx, iterations=iterations, tolerance=tolerance,
                            damping=damping)
    return q, cost


def _random_starts(tree: KinematicTree, count: int, generator: torch.Generator, like: torch.Tensor) -> torch.Tensor:
    """``(count, J)`` uniform in the joint limits (``[-pi, pi]`` where unlimited, 0 for an
    unlimited prismatic joint: the solver finds translations in one step)."""
    lower, upper = tree.lower.to(like), tree.upper.to(like)
    prismatic = torch.tensor([tree.is_prismatic[tree.frame_index(j)] for j in tree.joint_names],
                             device=like.device)
    lo = torch.where(torch.isfinite(lower), lower, torch.full_like(lower, -math.pi))
    hi = torch.where(torch.isfinite(upper), upper, torch.full_like(upper, math.pi))
    u = torch.rand(count, tree.n_joints, generator=generator, dtype=like.dtype).to(like.device)
    starts = lo + (hi - lo) * u
    free = prismatic & ~(torch.isfinite(lower) & torch.isfinite(upper))
    return torch.where(free, torch.zeros_like(starts), starts)


def _observed_joints(tree: KinematicTree, pidx: torch.Tensor) -> torch.Tensor:
    """``(J,)`` bool: joints that move at least one of the points ``pidx``."""
    return joint_marker_mask(tree, pidx).any(dim=0)


def _keep_unseen(tree: KinematicTree, starts: torch.Tensor, guess: torch.Tensor | None, seen: torch.Tensor,
                 pidx: torch.Tensor) -> torch.Tensor:
    """``starts (N, J)`` with the joints that no marker seen in the frame (``seen (P,)``) moves set to
    ``guess (J,)`` (or to the skeleton's zero pose): a random value there would be kept, unchecked."""
    unseen = ~frame_observed(tree, seen.reshape(1, -1), pidx)[0]
    fallback = tree.zero(dtype=starts.dtype) if guess is None else guess.reshape(-1)
    return torch.where(unseen, fallback, starts)


def fit_joint_angles(tree: KinematicTree, markers: torch.Tensor, points: Sequence[str], *,
                     marker_names: Sequence[str] | None = None, frame_index=None, min_markers: int | None = None,
                     block: int = 8, iterations: int = 12, restarts: int = 24, restart_gap: int = 10,
                     restart_factor: float = 2.5, smoothness: float = 0.0, polish_iterations: int = 10,
                     initial: torch.Tensor | None = None, start: torch.Tensor | None = None, repair: bool = True,
                     continuous: bool = True, seed: int = 0, progress: bool = False) -> JointFit:
    """Fit joint values to a marker trajectory (see the module docstring).

    Args:
        tree: the skeleton (its dtype and device are used).
        markers: ``(T, M, 3)`` marker positions, NaN where missing.
        points: ``M`` tree point names, one per marker.
        marker_names: names for the report (default the point names).
        frame_index: ``(T,)`` source frame numbers (default ``0..T-1``).
        min_markers: frames with fewer visible markers are skipped (default 3; joints that no
            visible marker moves keep their warm-started values).
        block: frames fitted together, warm started from the block before.
        iterations: LM iterations per block.
        restarts: random starts for the first frame, after a gap of ``restart_gap`` frames, and
            for a block whose worst RMS residual exceeds ``restart_factor`` times the median
            of the frames before it.
        smoothness: weight of the temporal smoothness pass (0: no such pass).
        polish_iterations: iterations of that pass.
        initial: ``(J,)`` starting values for the first frame (added to the random starts).
        start: ``(T, J)`` starting values for every frame (e.g. a fit with other constants):
            all frames are then solved at once, without the sweep; NaN rows start from their
            nearest fitted neighbour.
        repair: after the sweep, refit from random starts the frames whose RMS residual exceeds
            ``restart_factor`` times the median (all such frames in one batch).
        continuous: make the trajectory continuous in time (see the module docstring).
        seed: seed of the random starts.
        progress: show a progress bar.
    Raises:
        ValueError on a wrong shape, unknown points, or when no frame has enough markers.
    """
    started = time.perf_counter()
    dtype, device = tree.theta.dtype, tree.theta.device
    markers = torch.as_tensor(markers, dtype=dtype, device=device)
    if markers.ndim != 3 or markers.shape[-1] != 3:
        raise ValueError(f"markers must be (T, M, 3), got shape {tuple(markers.shape)}")
    T, M = markers.shape[:2]
    points = list(points)
    if len(points) != M:
        raise ValueError(f"{M} markers but {len(points)} point names")
    unknown = [p for p in points if p not in tree.point_names]
    if unknown:
        raise ValueError(f"{tree.name}: unknown point(s) {listing(unknown)} (points: {listing(tree.point_names)})")
    if torch.isinf(markers).any():
        raise ValueError("markers hold inf; mark missing values with NaN")
    if block < 1 or iterations < 1:
        raise ValueError(f"block and iterations must be >= 1, got {block} and {iterations}")
    marker_names = list(marker_names) if marker_names is not None else list(points)
    frame_index = np.arange(T) if frame_index is None else np.asarray(frame_index)
    pidx = torch.tensor([tree.point_index(p) for p in points], dtype=torch.long, device=device)
    observed = _observed_joints(tree, pidx)
    if min_markers is None:
        min_markers = min(3, M)
    visible = torch.isfinite(markers).all(dim=-1)
    enough = visible.sum(dim=1) >= min_markers
    skipped = torch.nonzero(~enough).flatten().tolist()
    if not bool(enough.any()):
        raise ValueError(f"no frame has at least {min_markers} visible markers (of {M}); nothing to fit")
    if skipped:
        log.warning("%d of %d frames have fewer than %d visible markers and are skipped", len(skipped), T, min_markers)

    generator = torch.Generator().manual_seed(seed)
    angles = torch.full((T, tree.n_joints), float("nan"), dtype=dtype, device=device)
    fitted = torch.nonzero(enough).flatten().tolist()

    if start is None:
        first = None if initial is None else torch.as_tensor(initial, dtype=dtype, device=device)
        angles = _sweep(tree, markers, visible, pidx, fitted, first, block=block, iterations=iterations,
                        restarts=restarts, restart_gap=restart_gap, restart_factor=restart_factor,
                        generator=generator, progress=progress)
    else:
        start = torch.as_tensor(start, dtype=dtype, device=device)
        if start.shape != (T, tree.n_joints):
            raise ValueError(f"start must be ({T}, {tree.n_joints}), got {tuple(start.shape)}")
        idx = torch.tensor(fitted, dtype=torch.long, device=device)
        begin = _fill_from_neighbours(start)[idx]
        angles[idx], _ = solve_frames(tree, begin, markers[idx], visible[idx], pidx, iterations=iterations)
    if repair:
        angles = _repair(tree, angles, markers, visible, pidx, restart_factor, restarts // 2, 2 * iterations,
                         generator)

    if continuous:
        def solve(q0, targets, seen):
            q, _ = solve_frames(tree, q0, targets, seen, pidx, iterations=iterations, anchor=q0,
                                anchor_weight=ANCHOR_WEIGHT)
            return q, _data_cost(tree, q, targets, seen, pidx)

        # a refit that explains the markers within the trial's typical residual keeps the branch
        noise = float(torch.nanmedian(_frame_rms(tree, angles, markers, visible, pidx)))
        angles, moved = keep_on_branch(tree, angles, markers, visible, pidx, solve, floor=noise)
        angles = hold_unobserved(angles, frame_observed(tree, visible, pidx))
        if moved:
            log.info("%s: %d frames refitted onto their neighbour's branch", tree.name, moved)

    if smoothness > 0 and polish_iterations > 0:
        angles = _smooth_pass(tree, angles, markers, visible, pidx, smoothness, polish_iterations)
    if continuous:
        angles = unwrap_angles(tree, angles)

    fitted_mask = torch.isfinite(angles).all(-1)
    residuals = torch.full((T, M), float("nan"), dtype=dtype, device=device)
    if bool(fitted_mask.any()):
        x = tree.point_positions(angles[fitted_mask], pidx)
        dist = torch.linalg.vector_norm(x - markers[fitted_mask], dim=-1)
        residuals[fitted_mask] = torch.where(visible[fitted_mask], dist, torch.full_like(dist, float("nan")))
    unobserved = [j for j, seen in zip(tree.joint_names, observed.tolist()) if not seen]
    determination = determine_joints(tree, angles, markers, points, marker_names, residuals) \
        if bool(fitted_mask.any()) else {}
    return JointFit(list(tree.joint_names), angles, marker_names, points, residuals, frame_index, skipped,
                    unobserved, time.perf_counter() - started, tree.length_unit, determination)


def _angular_distance(tree, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(..., )`` summed absolute joint differences, whole turns taken out of unlimited revolute joints."""
    diff = a - b
    free = unlimited_revolute(tree).to(a.device)
    wrapped = torch.remainder(diff + math.pi, 2 * math.pi) - math.pi
    return torch.where(free, wrapped, diff).abs().sum(-1)


def _nearest_good(tree, q, cost, n_seen, guess, tolerance) -> torch.Tensor:
    """Index of the candidate nearest to ``guess (J,)`` among those ``q (K, J)`` whose RMS residual
    (``cost (K,)`` over ``n_seen`` markers) is within ``tolerance`` (data units) of the best: where the
    markers cannot tell two branches apart, the neighbour's branch wins."""
    rms = torch.sqrt(cost / max(float(n_seen), 1.0))
    good = rms <= rms.min() * 1.05 + tolerance
    if guess is None:
        return torch.argmin(cost)
    distance = torch.where(good, _angular_distance(tree, q, guess.reshape(1, -1)), torch.full_like(cost, math.inf))
    return torch.argmin(distance)


def _best_of_restarts(tree, q_guess, target, seen, pidx, restarts, iterations, generator, tolerance) -> torch.Tensor:
    """``(J,)``: of ``restarts`` random starts, the zero pose and ``q_guess`` for one frame, the solution
    nearest ``q_guess`` among those that fit within ``tolerance`` of the best."""
    starts = [_random_starts(tree, restarts, generator, target), tree.zero(1, dtype=target.dtype)]
    if q_guess is not None:
        starts.append(q_guess.reshape(1, -1))
    starts = _keep_unseen(tree, torch.cat(starts), q_guess, seen, pidx)
    n = starts.shape[0]
    q, cost = solve_frames(tree, starts, target.expand(n, -1, 3), seen.expand(n, -1), pidx, iterations=iterations)
    return q[_nearest_good(tree, q, cost, seen.sum(), q_guess, tolerance)]


def _sweep(tree, markers, visible, pidx, fitted, first, *, block, iterations, restarts, restart_gap,
           restart_factor, generator, progress) -> torch.Tensor:
    """``(T, J)`` angles of the frames ``fitted`` (NaN elsewhere), in warm-started blocks of
    consecutive frames (see the module docstring)."""
    T = markers.shape[0]
    angles = torch.full((T, tree.n_joints), float("nan"), dtype=markers.dtype, device=markers.device)
    blocks, current = [], []
    for t in fitted:  # consecutive fitted frames, at most `block` to a block
        if current and (t != current[-1] + 1 or len(current) == block):
            blocks.append(current)
            current = []
        current.append(t)
    blocks.append(current)

    floor = _residual_floor(markers, visible)

    def restart(t: int, guess):
        return _best_of_restarts(tree, guess, markers[t], visible[t], pidx, restarts, 3 * iterations, generator,
                                 floor)

    bar = tqdm(total=len(fitted), desc=f"fit {tree.name}", unit="frame", disable=not progress)
    recent: list[float] = []  # per-frame RMS residuals of the last fitted frames
    last, last_t, restarted = first, None, 0
    for rows in blocks:
        if last is None or last_t is None or rows[0] - last_t > restart_gap:
            last = restart(rows[0], last)
            restarted += 1
        idx = torch.tensor(rows, dtype=torch.long, device=markers.device)
        n_seen = visible[idx].sum(-1).to(markers.dtype)
        warm = last.expand(len(rows), -1)
        q, _ = solve_frames(tree, warm, markers[idx], visible[idx], pidx, iterations=iterations, anchor=warm,
                            anchor_weight=ANCHOR_WEIGHT)
        cost = _data_cost(tree, q, markers[idx], visible[idx], pidx)
        rms = torch.sqrt(cost / n_seen)
        typical = float(np.median(recent)) if len(recent) >= block else None
        if typical is not None and float(rms.max()) > max(restart_factor * typical, floor):
            # the warm start has fallen into a worse basin (the wing folds fast): start afresh
            fresh_start = restart(rows[0], last).expand(len(rows), -1)
            fresh, _ = solve_frames(tree, fresh_start, markers[idx], visible[idx], pidx, iterations=iterations,
                                    anchor=fresh_start, anchor_weight=ANCHOR_WEIGHT)
            fresh_cost = _data_cost(tree, fresh, markers[idx], visible[idx], pidx)
            better = fresh_cost < cost
            q = torch.where(better.unsqueeze(-1), fresh, q)
            rms = torch.where(better, torch.sqrt(fresh_cost / n_seen), rms)
            restarted += 1
        angles[idx] = q
        last, last_t = q[-1], rows[-1]
        recent = (recent + rms.tolist())[-64:]
        bar.update(len(rows))
    bar.close()
    log.info("%s: %d blocks, %d restarts", tree.name, len(blocks), restarted)
    return angles


def _data_cost(tree, q, markers, visible, pidx) -> torch.Tensor:
    """``(N,)`` squared marker error of ``q (N, J)`` over the visible markers."""
    sq = ((tree.point_positions(q, pidx) - markers) ** 2).sum(-1)
    return torch.where(visible, sq, torch.zeros_like(sq)).sum(-1)


def _fill_from_neighbours(angles: torch.Tensor) -> torch.Tensor:
    """NaN rows of ``(T, J)`` replaced by the nearest finite row before them (else after)."""
    ok = torch.isfinite(angles).all(-1).tolist()
    if not any(ok):
        return torch.zeros_like(angles)
    out = angles.clone()
    last = next(t for t, good in enumerate(ok) if good)
    for t, good in enumerate(ok):
        if good:
            last = t
        else:
            out[t] = angles[last]
    return out


def _residual_floor(markers: torch.Tensor, visible: torch.Tensor) -> float:
    """RMS residuals below this never trigger a restart: 0.5% of the markers' typical spread
    about their centroid (so the rule does not depend on the data's unit)."""
    w = visible.to(markers.dtype).unsqueeze(-1)
    y = torch.where(visible.unsqueeze(-1), markers, torch.zeros_like(markers))
    centroid = (y * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1)
    spread = torch.sqrt((((y - centroid) * w) ** 2).sum((1, 2)) / visible.sum(1).clamp_min(1))
    spread = spread[visible.sum(1) >= 2]
    return 0.005 * float(spread.median()) if len(spread) else 0.0


def _frame_rms(tree, angles, markers, visible, pidx) -> torch.Tensor:
    """``(T,)`` RMS marker residual of every frame (NaN for frames not fitted)."""
    x = tree.point_positions(_fill_from_neighbours(angles), pidx)
    sq = ((x - markers) ** 2).sum(-1)
    sq = torch.where(visible, sq, torch.zeros_like(sq))
    rms = torch.sqrt(sq.sum(-1) / visible.sum(-1).clamp_min(1))
    return torch.where(torch.isfinite(angles).all(-1), rms, torch.full_like(rms, float("nan")))


def _repair(tree, angles, markers, visible, pidx, factor, restarts, iterations, generator):
    """Refit, from random starts and from their neighbours' solutions at once, the frames whose
    RMS residual exceeds ``factor`` times the median: warm starts can fall into a worse basin
    when the wing folds fast."""
    rms = _frame_rms(tree, angles, markers, visible, pidx)
    typical = torch.nanmedian(rms)
    threshold = max(float(factor * typical), _residual_floor(markers, visible))
    bad = torch.nonzero(rms > threshold).flatten()
    if len(bad) == 0:
        return angles
    filled = _fill_from_neighbours(angles)
    T = angles.shape[0]
    candidates = [filled[bad], filled[(bad - 1).clamp(min=0)], filled[(bad + 1).clamp(max=T - 1)],
                  tree.zero(len(bad), dtype=angles.dtype)]
    unseen = ~frame_observed(tree, visible[bad], pidx)
    candidates += [torch.where(unseen, filled[bad], _random_starts(tree, len(bad), generator, angles))
                   for _ in range(restarts)]
    k = len(candidates)
    starts = torch.stack(candidates, dim=1).reshape(len(bad) * k, -1)
    target = markers[bad].repeat_interleave(k, dim=0)
    seen = visible[bad].repeat_interleave(k, dim=0)
    q, cost = solve_frames(tree, starts, target, seen, pidx, iterations=iterations)
    cost = cost.reshape(len(bad), k)
    q = q.reshape(len(bad), k, -1)
    # of the candidates that fit about as well as the best, the one nearest the frame before
    candidate_rms = torch.sqrt(cost / visible[bad].sum(-1, keepdim=True).clamp_min(1))
    good = candidate_rms <= candidate_rms.min(dim=1, keepdim=True).values * 1.05 + _residual_floor(markers, visible)
    distance = _angular_distance(tree, q, filled[(bad - 1).clamp(min=0)].unsqueeze(1))
    best = torch.argmin(torch.where(good, distance, torch.full_like(distance, math.inf)), dim=1)
    q = q[torch.arange(len(bad)), best]
    old = rms[bad] ** 2 * visible[bad].sum(-1)
    better = cost[torch.arange(len(bad)), best] < old
    angles = angles.clone()
    angles[bad[better]] = q[better]
    log.info("repaired %d of %d frames with RMS residual over %.3g", int(better.sum()), len(bad), threshold)
    return angles


def _smooth_pass(tree, angles, markers, visible, pidx, weight, iterations):
    """Refine all fitted frames together, each pulled to the mean of its fitted neighbours."""
    ok = torch.isfinite(angles).all(-1)
    idx = torch.nonzero(ok).flatten()
    q = angles[idx]
    prev_ok = torch.zeros_like(ok)
    prev_ok[1:] = ok[:-1]
    next_ok = torch.zeros_like(ok)
    next_ok[:-1] = ok[1:]
    both = (prev_ok & next_ok)[idx]
    for _ in range(max(1, iterations // 2)):
        full = angles.clone()
        full[idx] = q
        neighbours = 0.5 * (full.roll(1, 0) + full.roll(-1, 0))[idx]
        prior = torch.where(both.unsqueeze(-1), neighbours, q)
        q, _ = solve_frames(tree, q, markers[idx], visible[idx], pidx, iterations=2, prior=prior,
                            prior_weight=weight)
    angles = angles.clone()
    angles[idx] = q
    return angles
