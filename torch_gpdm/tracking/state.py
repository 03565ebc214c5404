"""What the trackers share: settings, the state vector, its dynamics, the start and the result.

State vector ``s (..., n)``, ``n = 12 + order * q``::

    [ t (3) | r (3) | dt/dframe (3) | dr/dframe (3) | x_t (q) | x_{t-1} (q, second order only) ]

The base pose (translation ``t``, rotation vector ``r`` about the reference rotation) follows a
constant-velocity model driven by white acceleration noise; the latent state follows the GPDM's
one-step motion prior ``x_t ~ N(mu(x_{t-1}, x_{t-2}), var I)``, and ``x_{t-1}`` is copied
into the "before" slot without noise. Time is counted in frames.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch
from scipy.stats import chi2

from .measurement import PosedMeasurement, fit_rigid

__all__ = ["StateLayout", "TrackResult", "TrackerSettings", "check_markers", "initial_state"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackerSettings:
    """Noise levels (data units, radians, per frame) and the gate.

    Attributes:
        marker_noise: standard deviation of each marker coordinate's measurement error.
        base_acceleration: std of the base translation's change of velocity per frame.
        rotation_acceleration: std of the base rotation's change of angular velocity per frame.
        latent_noise_scale: multiplies the GPDM's one-step variance (1: the model as trained).
        gate_probability: a marker outside this probability ellipsoid of its prediction is
            treated as an outlier (not used), and the gate for the next frame's detections;
            ``1.0``: no gate (every marker is used; ``in_gate`` accepts everything).
        initial_velocity: std of the base velocity at the first frame (data units / frame).
        initial_latent: std of the latent state at the first frame, as a fraction of the
            spread of the training latents.
        initial_position: std of the base position at the first frame (data units; default
            three times ``marker_noise``; set it when tracking in images, where the marker noise
            is in pixels).
        velocity_labels: unlabeled tracking only: also label each marker seen in the two frames
            before by its own constant velocity, check those labels against the prior's shapes
            at the predicted pose, and keep them where the prior's best shape explains them at
            least as well as the tracker's own labels (:class:`~.assignment.FrameLabels`);
            points of markers with a velocity prediction are then not gated again by the
            filter. For a prior trained on other flights, whose predictions miss by more than a
            marker's own motion: far fewer wrong labels, at times fewer labels.

    ``marker_noise`` is in the observations' unit: data units for 3-D markers, pixels for
    detections in cameras.
    """

    marker_noise: float = 0.1
    base_acceleration: float = 0.2
    rotation_acceleration: float = 0.02
    latent_noise_scale: float = 1.0
    gate_probability: float = 0.999
    initial_velocity: float = 1.0
    initial_latent: float = 0.05
    initial_position: float | None = None
    velocity_labels: bool = False

    def __post_init__(self):
        for name in ("marker_noise", "base_acceleration", "rotation_acceleration", "latent_noise_scale",
                     "initial_velocity", "initial_latent"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TrackerSettings.{name} must be a positive number, got {value!r}")
        if self.initial_position is not None and not (math.isfinite(self.initial_position)
                                                      and self.initial_position > 0):
            raise ValueError(f"TrackerSettings.initial_position must be a positive number, got "
                             f"{self.initial_position!r}")
        if not 0.0 < self.gate_probability <= 1.0:
            raise ValueError(f"gate_probability must be in (0, 1], got {self.gate_probability!r}")

    @property
    def gate(self) -> float:
        """Squared Mahalanobis distance of the gate for one 3-D marker."""
        return self.gate_for(3)

    def gate_for(self, dim: int) -> float:
        """Squared Mahalanobis distance of the gate for one ``dim``-dimensional observation."""
        return math.inf if self.gate_probability == 1.0 else float(chi2.ppf(self.gate_probability, dim))


@dataclass(frozen=True)
class StateLayout:
    """Where each part of the state vector lives."""

    latent_dim: int
    order: int

    @property
    def size(self) -> int:
        return 12 + self.order * self.latent_dim

    pose = slice(0, 6)
    velocity = slice(6, 12)

    @property
    def latent(self) -> slice:
        return slice(12, 12 + self.latent_dim)

    @property
    def before(self) -> slice | None:
        return slice(12 + self.latent_dim, 12 + 2 * self.latent_dim) if self.order == 2 else None

    def base_noise(self, settings: TrackerSettings, like: torch.Tensor) -> torch.Tensor:
        """Process covariance ``(12, 12)`` of the base: discrete white acceleration per axis."""
        q = like.new_zeros(12, 12)
        for axis, sigma in [(i, settings.base_acceleration) for i in range(3)] + \
                           [(i, settings.rotation_acceleration) for i in range(3, 6)]:
            block = like.new_tensor([[0.25, 0.5], [0.5, 1.0]]) * sigma**2
            idx = torch.tensor([axis, axis + 6])
            q[idx[:, None], idx[None, :]] = block
        return q


def propagate(layout: StateLayout, prior, states: torch.Tensor):
    """The noise-free part of one step for ``states (..., n)``: constant velocity for the base,
    the motion prior's mean for the latent state. Returns the new states ``(..., n)`` and the
    prior's one-step variance ``(...)``."""
    new = states.clone()
    new[..., layout.pose] = states[..., layout.pose] + states[..., layout.velocity]
    previous = states[..., layout.latent]
    before = states[..., layout.before] if layout.order == 2 else None
    mean, variance = prior.one_step(previous, before)
    new[..., layout.latent] = mean
    if layout.order == 2:
        new[..., layout.before] = previous
    return new, variance


def check_markers(markers, n_markers: int, *, dtype, device, dim: int = 3) -> torch.Tensor:
    """``(T, K, dim)`` observations (3-D markers, or 2-D detections per camera and marker) as a
    tensor; NaN marks a missing one."""
    markers = torch.as_tensor(markers, dtype=dtype, device=device)
    if markers.ndim != 3 or markers.shape[1:] != (n_markers, dim):
        what = "markers" if dim == 3 else "detections (cameras x markers)"
        raise ValueError(f"{what} must have shape (T, {'M' if dim == 3 else 'C*M'}={n_markers}, {dim}), "
                         f"got {tuple(markers.shape)}")
    if markers.shape[0] == 0:
        raise ValueError("markers hold no frames")
    if torch.isinf(markers).any():
        raise ValueError("markers hold inf; mark missing values with NaN")
    return markers


def visible_markers(frame: torch.Tensor) -> torch.Tensor:
    """``(M,)`` bool: markers of ``frame (M, 3)`` with all three coordinates."""
    return torch.isfinite(frame).all(-1)


def initial_state(measurement: PosedMeasurement, model, first: torch.Tensor, settings: TrackerSettings):
    """Mean ``(n,)`` and covariance ``(n, n)`` of the state at the first frame ``first (M, 3)``.

    Every training latent (with its predecessor, for second order) is a candidate; each is
    placed on the visible markers by the best rigid motion, and the best fit starts the track.
    That motion's rotation becomes the measurement's reference rotation (so ``r`` starts at 0).
    """
    seen = visible_markers(first)
    if int(seen.sum()) < 3:
        raise ValueError(f"the first frame shows {int(seen.sum())} marker(s); starting a track needs at least 3 "
                         f"(start at a later frame)")
    layout = StateLayout(model.latent_dim, model.spec.order)
    latents = model.X.detach()
    order = layout.order
    rows = torch.arange(order - 1, latents.shape[0], device=latents.device)
    shapes = measurement.local(latents[rows])  # (K, M, 3)
    rotation, translation, rms = fit_rigid(shapes, first, seen)
    best = int(torch.argmin(rms))
    log.info("track start: training latent %d fits the first frame with rms %.3g", int(rows[best]), float(rms[best]))
    measurement.reference_rotation = rotation[best]
    mean = first.new_zeros(layout.size)
    mean[:3] = translation[best]
    mean[layout.latent] = latents[rows[best]]
    if order == 2:
        mean[layout.before] = latents[rows[best] - 1]
    spread = latents.std(0) * settings.initial_latent
    var = first.new_zeros(layout.size)
    var[:3] = (settings.initial_position or 3 * settings.marker_noise) ** 2
    var[3:6] = 0.05**2
    var[6:9] = settings.initial_velocity**2
    var[9:12] = (10 * settings.rotation_acceleration) ** 2
    var[layout.latent] = spread**2
    if order == 2:
        var[layout.before] = spread**2
    return mean, torch.diag(var)


@dataclass
class TrackResult:
    """A tracked sequence of ``T`` frames with ``M`` markers.

    Attributes:
        method: ``"ukf"`` or ``"particle"``.
        states: ``(T, n)`` filtered state means (layout: :class:`StateLayout`).
        covariances: ``(T, n, n)`` their covariances.
        latents: ``(T, q)`` filtered latent states; ``poses (T, 6)``: base translation and
            rotation vector (about ``reference_rotation (3, 3)``).
        angles: ``(T, J)`` the measurement's ``angles`` at the filtered latent states (for a
            skeleton: every joint value).
        markers: ``(T, M, 3)`` marker positions at the filtered state.
        predicted: ``(T, K, d)`` each frame's observations (3-D markers, ``K = M``, ``d = 3``; or
            pixels in every camera, ``K = C * M``, ``d = 2``) predicted from the frames before it
            (row 0: from the start state); ``predicted_cov (T, K, d, d)`` their covariance (with
            the measurement noise): the gate ``r^T C^-1 r <= gate``.
        next_markers, next_cov: the same for the frame after the last, ``(K, d)``, ``(K, d, d)``.
        coasted: ``(T,)`` bool, frames with no usable marker (the prior alone carried the track).
        rejected: ``(T, K)`` bool, observations seen but outside the gate (not used).
        extras: after ``unlabeled=True``: ``point_of (T, M)`` (each marker's point row, -1:
            none), ``ambiguous_markers (T,)`` and ``unassigned_points (T,)`` counts,
            ``by_velocity (T, M)``, ``relocated (T,)`` and ``relabelled (T,)`` (see
            :class:`~.assignment.FrameLabels`), and ``start`` (the first frame's
            :class:`~.labelling.Located`, unless given). With ``velocity_labels`` the
            points of markers with a velocity prediction were gated when labelled and are not
            gated again (never ``rejected``).
    """

    method: str
    states: torch.Tensor
    covariances: torch.Tensor
    latents: torch.Tensor
    poses: torch.Tensor
    reference_rotation: torch.Tensor
    angles: torch.Tensor
    markers: torch.Tensor
    predicted: torch.Tensor
    predicted_cov: torch.Tensor
    next_markers: torch.Tensor
    next_cov: torch.Tensor
    coasted: torch.Tensor
    rejected: torch.Tensor
    gate: float
    extras: dict = field(default_factory=dict)

    def in_gate(self, detections: torch.Tensor, frame: int | None = None) -> torch.Tensor:
        """``(N, K)`` bool: which of ``detections (N, d)`` fall in each observation's gate for
        ``frame`` (default: the frame after the last)."""
        detections = torch.as_tensor(detections, dtype=self.predicted.dtype, device=self.predicted.device)
        dim = self.predicted.shape[-1]
        if detections.ndim != 2 or detections.shape[-1] != dim:
            raise ValueError(f"detections must have shape (N, {dim}), got {tuple(detections.shape)}")
        mean, cov = (self.next_markers, self.next_cov) if frame is None else (self.predicted[frame],
                                                                              self.predicted_cov[frame])
        diff = detections[:, None, :] - mean[None]  # (K, M, 3)
        factor = torch.linalg.cholesky(cov)  # (M, 3, 3)
        solved = torch.linalg.solve_triangular(factor.expand(diff.shape[0], -1, -1, -1), diff[..., None],
                                               upper=False)
        return (solved.squeeze(-1) ** 2).sum(-1) <= self.gate

    def labelled(self, points) -> torch.Tensor:
        """``(T, M, 3)``: the unlabeled ``points (T, N, 3)`` this result tracked, put in marker
        order by the labels the tracker gave them (NaN: no point for that marker); needs a
        result of ``track(..., unlabeled=True)``."""
        if "point_of" not in self.extras:
            raise ValueError("this result holds no labels: track the points with unlabeled=True")
        points = torch.as_tensor(points, dtype=self.markers.dtype, device=self.markers.device)
        point_of = torch.as_tensor(self.extras["point_of"], device=points.device)
        if points.ndim != 3 or points.shape[0] != point_of.shape[0] or points.shape[-1] != 3:
            raise ValueError(f"points must be the tracked (T={point_of.shape[0]}, N, 3) points, got "
                             f"{tuple(points.shape)}")
        frames = torch.arange(points.shape[0], device=points.device)[:, None]
        out = points[frames, point_of.clamp_min(0)]
        out[point_of < 0] = float("nan")
        return out

    def assign(self, detections, frame: int | None = None):
        """Unlabeled ``detections (N, d)`` -> observations by gating + Hungarian assignment on the
        predictions for ``frame`` (default: the frame after the last); see
        :func:`~.assignment.assign_detections`."""
        from .assignment import assign_detections

        mean, cov = (self.next_markers, self.next_cov) if frame is None else (self.predicted[frame],
                                                                              self.predicted_cov[frame])
        return assign_detections(mean, cov, detections, self.gate)
