"""Automatic correspondence: unlabeled detections -> markers, with the tracker's predictions.

Each predicted observation (mean and covariance, :class:`~.state.TrackResult`) gates the
detections (squared Mahalanobis distance at most the gate); the one-to-one assignment minimising
the summed distance over gated pairs is the Hungarian solution (``scipy.optimize``). What stays
ambiguous is reported: markers whose gate holds more than one detection, and detections inside
more than one gate. :class:`FrameLabels` keeps those labels frame by frame while a tracker runs
on unlabeled points (``track(..., unlabeled=True)``). With ``velocity_labels``, a marker
labelled in the two frames before is also predicted by its own constant velocity (on flights the
prior has not seen, the closer prediction); the prior's shapes at the predicted pose undo a swap
that velocity alone would keep, and decide between those labels and the tracker's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .labelling import labels_cost, locate_markers, one_to_one_pairs, relabel_near
from .measurement import weighted_rigid

__all__ = ["Assignment", "FrameLabels", "assign_detections"]

#: cost of a pair outside the gate: never chosen over any gated pair set
_OUTSIDE = 1e12
#: median of the chi-square distribution with 3 degrees of freedom: |r|^2 / this = per-axis variance
_CHI2_3_MEDIAN = 2.366


@dataclass
class Assignment:
    """Detections paired with predicted observations.

    Attributes:
        detection_of: ``(K,)`` index of the detection given to each observation, ``-1``: none.
        distance: ``(K,)`` squared Mahalanobis distance of that pair (NaN where none).
        unassigned: detections given to no observation (clutter, or markers not predicted).
        ambiguous_markers: observations whose gate held more than one detection.
        ambiguous_detections: detections inside more than one gate.
    """

    detection_of: np.ndarray
    distance: np.ndarray
    unassigned: list[int]
    ambiguous_markers: list[int]
    ambiguous_detections: list[int]

    @classmethod
    def of_labels(cls, detection_of: np.ndarray) -> Assignment:
        """Labels ``detection_of (K,)`` found by the prior's shapes rather than by gates (no
        distances, nothing reported ambiguous)."""
        return cls(detection_of, np.where(detection_of >= 0, 0.0, np.nan), [], [], [])


def assign_detections(mean: torch.Tensor, cov: torch.Tensor, detections, gate: float) -> Assignment:
    """Assign ``detections (N, d)`` to predicted observations ``mean (K, d)``, ``cov (K, d, d)``."""
    detections = torch.as_tensor(detections, dtype=mean.dtype, device=mean.device)
    if detections.ndim != 2 or detections.shape[-1] != mean.shape[-1]:
        raise ValueError(f"detections must have shape (N, {mean.shape[-1]}), got {tuple(detections.shape)}")
    if not torch.isfinite(detections).all():
        raise ValueError("detections hold NaN or inf: pass only the detections that exist")
    k = mean.shape[0]
    if detections.shape[0] == 0:
        return Assignment(np.full(k, -1), np.full(k, np.nan), [], [], [])
    diff = detections[:, None, :] - mean[None]  # (N, K, d)
    factor = torch.linalg.cholesky(cov)
    solved = torch.linalg.solve_triangular(factor.expand(diff.shape[0], -1, -1, -1), diff[..., None], upper=False)
    distance = (solved.squeeze(-1) ** 2).sum(-1).T.cpu().numpy()  # (K, N)
    inside = distance <= gate
    rows, cols = linear_sum_assignment(np.where(inside, distance, _OUTSIDE))
    detection_of = np.full(k, -1)
    paired = np.full(k, np.nan)
    for r, c in zip(rows, cols):
        if inside[r, c]:
            detection_of[r] = c
            paired[r] = distance[r, c]
    used = set(detection_of[detection_of >= 0].tolist())
    return Assignment(
        detection_of=detection_of, distance=paired,
        unassigned=[n for n in range(detections.shape[0]) if n not in used],
        ambiguous_markers=np.nonzero(inside.sum(1) > 1)[0].tolist(),
        ambiguous_detections=np.nonzero(inside.sum(0) > 1)[0].tolist(),
    )


def _aligned_assignment(mean: torch.Tensor, cov: torch.Tensor, points: torch.Tensor, gate: float,
                        noise: float = 0.0, iterations: int = 8) -> tuple[Assignment, np.ndarray]:
    """:func:`assign_detections` after moving the predictions rigidly onto the points.

    The predictions of one body share its pose error (an unknown velocity shifts them all),
    which per-marker gates cannot see: a shift of the marker spacing swaps neighbours, and a
    gate wide enough for the shift takes in clutter. So the predictions are first aligned to the
    points (robust ICP on one-to-one pairs, the pair weight's scale shrinking from three predicted
    standard deviations to a third of the markers' typical spacing), and the aligned predictions are
    gated and assigned with the predicted covariances less the part all markers share (the
    alignment took it out), down to a floor ``s^2`` (``s``: the residual spread after the
    alignment, at least the measurement ``noise``). Fewer than 3 markers or points: the plain
    assignment. Also returns ``close (K,)``: the pairs that the floor alone, ``s^2 I``, gates in
    (the ones the alignment explains by itself).
    """
    if mean.shape[0] < 3 or points.shape[0] < 3:
        found = assign_detections(mean, cov, points, gate)
        return found, found.detection_of >= 0
    spread = float(torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1).div(3).sqrt().median())
    spacing = torch.cdist(mean, mean) + torch.diag(torch.full_like(mean[:, 0], float("inf")))
    finest = min(spread, float(spacing.min(-1).values.median()) / 3)
    moved = mean
    for scale in np.geomspace(3 * spread, finest, iterations):
        rows, _ = one_to_one_pairs(moved.cpu().numpy(), points.cpu().numpy(), 3 * scale)
        nearest = torch.as_tensor(rows, device=mean.device)
        distance = (moved - points[nearest]).norm(dim=-1)
        weight = 1.0 / (1.0 + (distance / scale) ** 2) ** 2
        rotation, translation = weighted_rigid(mean[None], points[nearest][None], weight[None])
        moved = mean @ rotation[0].T + translation[0]
    distance = torch.cdist(moved, points).min(-1).values
    weight = 1.0 / (1.0 + (distance / finest) ** 2) ** 2
    residual = float(((weight * distance**2).sum() / (3 * weight.sum())).sqrt())
    floor = min(spread, max(residual, noise, 1e-3 * finest)) ** 2
    # the alignment took out the part of the predicted covariance every marker shares (at most
    # the smallest eigenvalue over the markers); what each marker has beyond it stays
    shared = max(float(torch.linalg.eigvalsh(cov)[:, 0].min()) - floor, 0.0)
    eye = torch.eye(3, dtype=mean.dtype, device=mean.device)
    found = assign_detections(moved, cov - shared * eye, points, gate)
    have = found.detection_of >= 0
    close = np.zeros(mean.shape[0], dtype=bool)
    pair = points[torch.as_tensor(found.detection_of[have], device=mean.device)] - moved[torch.as_tensor(have)]
    close[have] = ((pair**2).sum(-1) / floor <= gate).cpu().numpy()
    return found, close


class FrameLabels:
    """Labels of unlabeled 3-D points, frame by frame, as a tracker assigns them.

    ``point_of (T, M)``: the row of frame ``t``'s points labelled as marker ``m`` (``-1``:
    none); per frame, how many markers' gates held more than one point (in the last pass) and
    how many points went to no marker; ``by_velocity (T, M)``: the markers predicted by their
    own velocity; ``relocated``, ``relabelled (T,)``: frames labelled afresh from the prior's
    poses (the track was lost), or whose velocity labels the prior's shapes replaced.
    """

    def __init__(self, n_frames: int, n_markers: int, noise: float = 0.0, velocity: bool = False):
        self.noise = noise
        self.velocity = velocity
        self.point_of = np.full((n_frames, n_markers), -1)
        self.ambiguous = np.zeros(n_frames, dtype=int)
        self.unassigned = np.zeros(n_frames, dtype=int)
        self.start = None
        self.shapes = None  # the prior's marker shapes (K, M, 3), once the first frame was located
        self.relocated = np.zeros(n_frames, dtype=bool)
        self.relabelled = np.zeros(n_frames, dtype=bool)
        self.recent: dict[int, torch.Tensor] = {}  # the last frames' labelled points (M, 3)
        self.velocity_var: float | None = None  # per-coordinate variance of the velocity prediction
        self.by_velocity = np.zeros((n_frames, n_markers), dtype=bool)

    def locate(self, measurement, model, points: torch.Tensor) -> torch.Tensor:
        """The first frame's markers ``(M, 3)`` from its points ``(N, 3)``, placed on the prior's
        training poses (:func:`~.labelling.locate_markers`)."""
        finite = torch.isfinite(points).all(-1)
        latents = model.X.detach()
        picks = torch.linspace(0, latents.shape[0] - 1, min(48, latents.shape[0]), device=latents.device).round().long()
        self.shapes = measurement.local(latents[picks])
        self.start = locate_markers(self.shapes, points[finite])
        return self.start.markers

    def assign(self, t: int, points: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor, gate: float,
               among: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame ``t``'s points ``(N, 3)`` (NaN rows: none) labelled by the predicted markers
        ``mean (M, 3)``, ``cov (M, 3, 3)``.

        ``among (M,)`` bool: the markers to label now (default all); the others keep the labels
        an earlier call gave them this frame, and their points are not offered again.
        Returns ``labelled (M, 3)`` (NaN: no point) and ``sure (M,)``: the markers labelled now
        whose gate held only their point, a point in no other gate, and (first pass) close
        enough that the alignment alone explains it.
        """
        m = mean.shape[0]
        among = torch.ones(m, dtype=torch.bool) if among is None else torch.as_tensor(among).cpu()
        self.point_of[t, among.numpy()] = -1
        taken = set(self.point_of[t][self.point_of[t] >= 0].tolist())
        finite = torch.isfinite(points).all(-1).cpu().numpy()
        rows = np.array([r for r in np.nonzero(finite)[0] if r not in taken], dtype=int)
        markers = np.nonzero(among.numpy())[0]
        sure = torch.zeros(m, dtype=torch.bool)
        if rows.size and markers.size:
            index = torch.as_tensor(markers, device=mean.device)
            offered = points[torch.as_tensor(rows, device=mean.device)]
            by_velocity = 0
            prior_mean, prior_cov = mean, cov
            if not taken and self.velocity:
                mean, cov = self._with_velocity(t, mean, cov)
                by_velocity = int(self.by_velocity[t].sum())
            if by_velocity >= 3:
                found, close = self._label_by_velocity(t, mean, cov, prior_mean, prior_cov, index, offered, gate)
            # a first pass aligns the predictions (their shared pose error); a later one starts
            # from a state the clear labels refined, and a few markers would align onto clutter
            elif taken:
                found = assign_detections(mean[index], cov[index], offered, gate)
                close = found.detection_of >= 0
            else:
                found, close = _aligned_assignment(mean[index], cov[index], offered, gate, self.noise)
                have = found.detection_of >= 0
                if self.shapes is not None and have.sum() >= 3 and close.sum() < have.sum() / 2:
                    # the prediction explains too few pairs (the second frame, whose velocity
                    # is unknown, or a track gone astray): label the frame afresh
                    located = locate_markers(self.shapes, offered)
                    found = Assignment.of_labels(located.point_of)
                    close = located.point_of >= 0
                    self.relocated[t] = True
            have = found.detection_of >= 0
            self.point_of[t, markers[have]] = rows[found.detection_of[have]]
            clear = have & close
            clear[found.ambiguous_markers] = False
            clear &= ~np.isin(found.detection_of, found.ambiguous_detections)
            sure[torch.as_tensor(markers[clear])] = True
            self.ambiguous[t] = len(found.ambiguous_markers)
            self.unassigned[t] = len(found.unassigned)
        else:
            self.unassigned[t] = rows.size
        self.recent[t] = self.labelled(t, points)
        self.recent.pop(t - 4, None)
        return self.recent[t], sure.to(mean.device)

    def _with_velocity(self, t: int, mean: torch.Tensor, cov: torch.Tensor):
        """The predictions ``mean (M, 3)``, ``cov (M, 3, 3)`` with each marker labelled in the
        two frames before predicted by its own constant velocity, ``2 y_{t-1} - y_{t-2}``.

        A marker's own recent points carry what the prior's pose misses (a wingbeat on another
        flight than the prior's); the velocity prediction's spread is the robust spread of its
        residuals on the frame before (floored at the measurement noise)."""
        one, two, three = (self.recent.get(t - lag) for lag in (1, 2, 3))
        if one is None or two is None:
            return mean, cov
        if three is not None:
            residual = one - (2 * two - three)
            finite = torch.isfinite(residual).all(-1)
            if int(finite.sum()) >= 3:
                # median of |r|^2 over markers / median of chi2(3): the per-coordinate variance
                var = float((residual[finite] ** 2).sum(-1).median()) / _CHI2_3_MEDIAN
                var = max(var, self.noise**2)
                self.velocity_var = var if self.velocity_var is None else 0.7 * self.velocity_var + 0.3 * var
        if self.velocity_var is None:
            return mean, cov
        have = torch.isfinite(one).all(-1) & torch.isfinite(two).all(-1)
        if not bool(have.any()):
            return mean, cov
        self.by_velocity[t] = have.cpu().numpy()
        mean, cov = mean.clone(), cov.clone()
        eye = torch.eye(3, dtype=mean.dtype, device=mean.device)
        mean[have] = 2 * one[have] - two[have]
        cov[have] = self.velocity_var * eye
        return mean, cov

    def _label_by_velocity(self, t: int, mean: torch.Tensor, cov: torch.Tensor, prior_mean: torch.Tensor,
                           prior_cov: torch.Tensor, index: torch.Tensor, points: torch.Tensor, gate: float):
        """Label ``points (N, 3)`` for the markers ``index`` by the predictions ``mean``, ``cov``
        (velocity where :meth:`_with_velocity` had one; no alignment, as those share no pose
        error), checked against the prior's shapes (:meth:`_check_with_shapes`); and by the
        tracker's own prediction ``prior_mean``, ``prior_cov`` (aligned, as without velocity).
        The labelling the prior's best shape explains better wins: velocity labels can go
        wrong where the prior's are right (a flight the prior models well, a frame after a
        gap). Returns the assignment and its clear pairs."""
        found = assign_detections(mean[index], cov[index], points, gate)
        close = found.detection_of >= 0
        if self.shapes is None or close.sum() < 3:
            return found, close
        found, self.relabelled[t] = self._check_with_shapes(found, mean[index], points)
        other, other_close = _aligned_assignment(prior_mean[index], prior_cov[index], points, gate, self.noise)
        truncation = self.start.truncation
        if float(labels_cost(self.shapes, points, other.detection_of, truncation).min()) < \
                float(labels_cost(self.shapes, points, found.detection_of, truncation).min()):
            self.relabelled[t] = False
            return other, other_close
        return found, found.detection_of >= 0

    def _check_with_shapes(self, found: Assignment, mean: torch.Tensor, points: torch.Tensor) -> tuple[Assignment, bool]:
        """Check labels ``found`` of ``points (N, 3)`` against the prior's shapes placed at the
        pose of the prediction ``mean (M, 3)`` (:func:`~.labelling.relabel_near`).

        A marker's own velocity keeps a swap once made; the prior's shapes do not. If the best
        shape explains its own labels clearly better than any shape explains ``found`` (a
        truncated cost, :func:`~.labelling.labels_cost`, at least a quarter lower and by
        more than one marker's truncation: on flights the prior has not seen, its shapes fit
        a correct labelling only so well), its labels replace them. Otherwise they only fill
        in the markers ``found`` left out (one back from a gap has no velocity) with points no
        marker took. Returns the labels and whether they were replaced."""
        truncation = self.start.truncation
        have = torch.as_tensor(found.detection_of >= 0, device=mean.device)
        index = torch.as_tensor(np.maximum(found.detection_of, 0), device=mean.device)
        rotation, translation = weighted_rigid(mean[None], points[index][None], have[None].to(mean.dtype))
        point_of, cost = relabel_near(self.shapes, mean @ rotation[0].T + translation[0], points, truncation)
        current = float(labels_cost(self.shapes, points, found.detection_of, truncation).min())
        if cost < 0.75 * current - truncation**2:
            return Assignment.of_labels(point_of), True
        detection_of = found.detection_of.copy()
        free = (detection_of < 0) & (point_of >= 0) & ~np.isin(point_of, detection_of)
        detection_of[free] = point_of[free]
        used = set(detection_of[detection_of >= 0].tolist())
        return Assignment(detection_of, np.where(free, 0.0, found.distance),
                          [n for n in found.unassigned if n not in used], found.ambiguous_markers,
                          found.ambiguous_detections), False

    def labelled(self, t: int, points: torch.Tensor) -> torch.Tensor:
        """Frame ``t``'s points in marker order ``(M, 3)`` by the labels given so far."""
        out = torch.full((self.point_of.shape[1], 3), float("nan"), dtype=points.dtype, device=points.device)
        given = self.point_of[t] >= 0
        out[torch.as_tensor(given, device=points.device)] = points[torch.as_tensor(self.point_of[t][given],
                                                                                    device=points.device)]
        return out

    def extras(self) -> dict:
        out = {"point_of": self.point_of, "ambiguous_markers": self.ambiguous, "unassigned_points": self.unassigned,
               "relocated": self.relocated, "by_velocity": self.by_velocity,
               "relabelled": self.relabelled}
        if self.start is not None:
            out["start"] = self.start
        return out
