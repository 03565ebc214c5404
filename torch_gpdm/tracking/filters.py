"""Filters over base pose + GPDM latent state: unscented Kalman (plain, or with an iterated
extended-Kalman update whose Jacobians come from autograd) and particle.

Both run the same loop per frame: predict the state with the motion prior, predict the markers
(mean and covariance: the gate), drop markers that are missing (NaN) or outside the gate, and
update with the rest; a frame with no usable marker is coasted (prediction only), logged and
flagged. The unscented filter pushes ``2n + 1`` sigma points (scaled set, ``alpha = 1``,
``beta = 2``, ``kappa = 0``: non-negative mean weights) through the GPDM's dynamics and the
kinematics; the particle filter samples the dynamics and reweights by the marker likelihood,
applied progressively (in powers that keep the effective sample size at half the particles,
resampling and regularising in between), resampling (systematic) when the effective sample
size falls below half.
"""

from __future__ import annotations

import logging
import math
import warnings

import torch
from tqdm.auto import tqdm

from .assignment import FrameLabels
from .measurement import PosedMeasurement
from .state import StateLayout, TrackerSettings, TrackResult, check_markers, initial_state, propagate, visible_markers

__all__ = ["IteratedTracker", "ParticleTracker", "UnscentedTracker"]

log = logging.getLogger(__name__)


def _cholesky(matrix: torch.Tensor, what: str) -> torch.Tensor:
    """Lower factor of a covariance, with growing jitter for round-off; clear error otherwise."""
    matrix = 0.5 * (matrix + matrix.transpose(-1, -2))
    factor, info = torch.linalg.cholesky_ex(matrix)
    scale = matrix.diagonal(dim1=-2, dim2=-1).abs().mean().clamp_min(1e-300)
    jitter = 1e-12
    while int(info.max()) != 0 and jitter < 1e-2:
        eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
        factor, info = torch.linalg.cholesky_ex(matrix + jitter * scale * eye)
        jitter *= 100
    if int(info.max()) != 0 or not torch.isfinite(factor).all():
        raise FloatingPointError(f"the {what} is not positive definite (NaN or a collapsed filter); "
                                 f"try larger noise settings")
    return factor


class _Tracker:
    """The loop both filters share; subclasses implement ``_start``, ``_predict`` and ``_update``."""

    method = "tracker"

    def __init__(self, measurement: PosedMeasurement, model, settings: TrackerSettings | None = None):
        self.measurement = measurement
        self.model = model
        self.prior = model.motion_prior()
        self.settings = settings or TrackerSettings()
        self.layout = StateLayout(model.latent_dim, model.spec.order)
        self.dtype, self.device = model.X.dtype, model.X.device

    def _noise(self, variance: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Process covariance ``(n, n)`` given the prior's one-step variance (a scalar)."""
        n = self.layout.size
        q = like.new_zeros(n, n)
        q[:12, :12] = self.layout.base_noise(self.settings, like)
        idx = torch.arange(self.layout.latent.start, self.layout.latent.stop)
        q[idx, idx] = variance * self.settings.latent_noise_scale
        return q

    def track(self, markers, *, start=None, progress: bool = False, unlabeled: bool = False) -> TrackResult:
        """Track ``markers (T, K, d)`` (NaN: missing) from its first frame.

        ``start``: ``(M, 3)`` 3-D markers of the first frame that place the start state (e.g.
        triangulated); default ``markers[0]``, which needs 3-D observations.
        ``unlabeled``: ``markers`` are unlabeled 3-D points ``(T, N, 3)`` (NaN rows: padding),
        each frame's labelled by gating + Hungarian assignment to its predicted markers before
        the update; the first frame (unless ``start`` is given) by
        :func:`~.labelling.locate_markers` on the prior's poses. The labels land in
        ``result.extras`` (:meth:`TrackResult.labelled`)."""
        dim = self.measurement.coordinate_dim
        if unlabeled and self.settings.gate_probability == 1.0:
            raise ValueError("unlabeled tracking needs a gate to tell a marker's point from the others: set "
                             "TrackerSettings(gate_probability=...) below 1 (e.g. the default 0.999)")
        if unlabeled and dim != 3:
            raise ValueError("unlabeled tracking takes 3-D points (T, N, 3); detections in images are labelled "
                             "per camera with result.assign")
        markers = torch.as_tensor(markers, dtype=self.dtype, device=self.device)
        expected = markers.shape[1] if unlabeled and markers.ndim == 3 else self.measurement.n_observations
        markers = check_markers(markers, expected, dtype=self.dtype, device=self.device, dim=dim)
        gate = self.settings.gate_for(dim)
        labels = None
        if unlabeled:
            labels = FrameLabels(markers.shape[0], self.measurement.n_markers, self.settings.marker_noise,
                                 velocity=self.settings.velocity_labels)
            if start is None:
                start = labels.locate(self.measurement, self.model, markers[0])
        if start is None:
            if dim != 3:
                raise ValueError("tracking detections in images needs start=: the first frame's 3-D markers (M, 3), "
                                 "e.g. triangulated")
            start = markers[0]
        start = torch.as_tensor(start, dtype=self.dtype, device=self.device)
        if start.shape != (self.measurement.n_markers, 3):
            raise ValueError(f"start must be the first frame's 3-D markers (M, 3), got shape {tuple(start.shape)}")
        mean, cov = initial_state(self.measurement, self.model, start, self.settings)
        self._start(mean, cov)
        frames, n_markers = markers.shape[0], self.measurement.n_observations
        out = {k: [] for k in ("states", "covariances", "predicted", "predicted_cov", "markers")}
        coasted = torch.zeros(frames, dtype=torch.bool)
        rejected = torch.zeros(frames, n_markers, dtype=torch.bool)
        for t in tqdm(range(frames), desc=f"tracking ({self.method})", disable=not progress, leave=False):
            if t > 0:
                self._predict()
            z_mean, z_cov = self._predict_markers()
            if labels is None:
                frame = markers[t]
            else:
                frame, sure = labels.assign(t, markers[t], z_mean, z_cov, gate)
            seen = visible_markers(frame)
            diff = torch.nan_to_num(frame - z_mean)
            distance = (torch.linalg.solve_triangular(_cholesky(z_cov, "predicted marker covariance"),
                                                      diff[..., None], upper=False).squeeze(-1) ** 2).sum(-1)
            # markers with a velocity prediction were gated by it (the closer one, where it
            # was used); gating them again by the filter's would starve it where its prior is off
            outside = seen & (distance > gate)
            if labels is not None:
                outside &= ~torch.as_tensor(labels.by_velocity[t], device=outside.device)
            use = seen & ~outside
            rejected[t] = outside.cpu()
            if bool(use.any()) and labels is not None and int((use & sure).sum()) >= 3 and bool((~sure).any()):
                frame = self._update_in_passes(labels, t, markers[t], frame, use & sure, gate)
                rejected[t] = (seen & ~visible_markers(frame)).cpu()
            elif bool(use.any()):
                self._update(frame, use)
            else:
                coasted[t] = True
                log.info("frame %d: no usable marker (%d seen, %d outside the gate): coasting on the motion prior",
                         t, int(seen.sum()), int(outside.sum()))
            state, state_cov = self._estimate()
            out["states"].append(state)
            out["covariances"].append(state_cov)
            out["predicted"].append(z_mean)
            out["predicted_cov"].append(z_cov)
            out["markers"].append(self.measurement.world(state[self.layout.pose], state[self.layout.latent]))
        self._predict()
        next_mean, next_cov = self._predict_markers()
        if coasted.any():
            idx = coasted.nonzero().flatten().tolist()
            warnings.warn(f"{self.method} tracker coasted on the motion prior through {len(idx)} frame(s) with no "
                          f"usable marker: {idx[:10]}{' ...' if len(idx) > 10 else ''} (see result.coasted)",
                          UserWarning, stacklevel=3)
        if rejected.any():
            log.info("%d marker observation(s) fell outside the gate and were not used", int(rejected.sum()))
        stacked = {k: torch.stack(v) for k, v in out.items()}
        states = stacked["states"]
        return TrackResult(
            method=self.method, states=states, covariances=stacked["covariances"],
            latents=states[:, self.layout.latent], poses=states[:, self.layout.pose],
            reference_rotation=self.measurement.reference_rotation.clone(),
            angles=self.measurement.angles(states[:, self.layout.latent]), markers=stacked["markers"],
            predicted=stacked["predicted"], predicted_cov=stacked["predicted_cov"], next_markers=next_mean,
            next_cov=next_cov, coasted=coasted, rejected=rejected, gate=gate,
            extras={} if labels is None else labels.extras(),
        )

    def _update_in_passes(self, labels, t: int, points: torch.Tensor, frame: torch.Tensor, sure: torch.Tensor,
                          gate: float, passes: int = 4) -> torch.Tensor:
        """Unlabeled points: update on the clear labels, label the other markers again from the
        refined state, update on the new clear ones, and so on; the last pass (or one that finds
        nothing clear) updates on whatever the gates paired. Sequential updates on disjoint sets
        of markers make the joint update. Returns the frame's final labelled points ``(M, 3)``."""
        done = torch.zeros_like(sure)
        for step in range(passes):
            self._update(frame, sure)
            done |= sure
            if bool(done.all()):
                return frame
            refined_mean, refined_cov = self._predict_markers()
            frame, clear = labels.assign(t, points, refined_mean, refined_cov, gate, among=~done)
            paired = visible_markers(frame) & ~done
            sure = clear & paired
            if step == passes - 2 or not bool(sure.any()):
                if bool(paired.any()):
                    self._update(frame, paired)
                return frame
        return frame

    def _measure(self, states: torch.Tensor) -> torch.Tensor:
        return self.measurement(states[..., self.layout.pose], states[..., self.layout.latent])

    def _marker_noise(self, like: torch.Tensor, n_markers: int) -> torch.Tensor:
        dim = like.shape[-1]
        eye = torch.eye(dim, dtype=like.dtype, device=like.device)
        return (self.settings.marker_noise**2 * eye).expand(n_markers, dim, dim)


class UnscentedTracker(_Tracker):
    """Unscented Kalman filter; see the module docstring. ``alpha``, ``beta``, ``kappa``: the
    scaled sigma-point set."""

    method = "ukf"

    def __init__(self, measurement, model, settings=None, *, alpha: float = 1.0, beta: float = 2.0,
                 kappa: float = 0.0):
        super().__init__(measurement, model, settings)
        n = self.layout.size
        lam = alpha**2 * (n + kappa) - n
        self.spread = math.sqrt(n + lam)
        wm = torch.full((2 * n + 1,), 0.5 / (n + lam), dtype=self.dtype, device=self.device)
        wc = wm.clone()
        wm[0] = lam / (n + lam)
        wc[0] = lam / (n + lam) + 1 - alpha**2 + beta
        self.wm, self.wc = wm, wc

    def _sigma(self) -> torch.Tensor:
        factor = _cholesky(self.cov, "state covariance") * self.spread
        return torch.cat([self.mean[None], self.mean + factor.T, self.mean - factor.T])  # (2n+1, n)

    def _start(self, mean, cov):
        self.mean, self.cov = mean, cov

    def _predict(self):
        moved, variance = propagate(self.layout, self.prior, self._sigma())
        self.mean = self.wm @ moved
        d = moved - self.mean
        self.cov = (d.T * self.wc) @ d + self._noise(self.wm @ variance, self.mean)

    def _predict_markers(self):
        sigma = self._sigma()
        z = self._measure(sigma)  # (2n+1, M, 3)
        self._sigma_cache = (sigma, z)
        z_mean = torch.einsum("s,smk->mk", self.wm, z)
        dz = z - z_mean
        cov = torch.einsum("s,smi,smj->mij", self.wc, dz, dz) + self._marker_noise(z, z.shape[1])
        return z_mean, cov

    def _update(self, frame: torch.Tensor, use: torch.Tensor):
        sigma, z = self._sigma_cache
        z = z[:, use].reshape(z.shape[0], -1)  # (2n+1, 3k)
        y = frame[use].reshape(-1)
        z_mean = self.wm @ z
        dz, dx = z - z_mean, sigma - self.wm @ sigma
        s = (dz.T * self.wc) @ dz + self.settings.marker_noise**2 * torch.eye(z.shape[1], dtype=z.dtype,
                                                                                device=z.device)
        cross = (dx.T * self.wc) @ dz  # (n, 3k)
        factor = _cholesky(s, "innovation covariance")
        gain = torch.cholesky_solve(cross.T, factor).T  # cross S^-1
        self.mean = self.mean + gain @ (y - z_mean)
        self.cov = self.cov - gain @ s @ gain.T
        self.cov = 0.5 * (self.cov + self.cov.T)

    def _estimate(self):
        return self.mean.clone(), self.cov.clone()


class IteratedTracker(UnscentedTracker):
    """Unscented prediction, iterated extended Kalman update: Gauss-Newton steps on the
    posterior mode with the measurement Jacobian from autograd (at most ``iterations``), so a
    strongly nonlinear latent -> marker map is linearised where the state ends up, not where the
    prediction put it."""

    method = "iekf"

    def __init__(self, measurement, model, settings=None, *, iterations: int = 5, **sigma_points):
        super().__init__(measurement, model, settings, **sigma_points)
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.iterations = int(iterations)

    def _linearise(self, state: torch.Tensor, use: torch.Tensor):
        """Predicted visible coordinates ``(3k,)`` at ``state (n,)`` and their Jacobian ``(3k, n)``."""
        def coordinates(s):
            markers = self.measurement(s[self.layout.pose], s[self.layout.latent], differentiable=True)
            return markers[use].reshape(-1)

        with torch.enable_grad():
            jacobian = torch.autograd.functional.jacobian(coordinates, state, vectorize=True)
        with torch.no_grad():
            return coordinates(state), jacobian

    def _update(self, frame: torch.Tensor, use: torch.Tensor):
        prior_mean, prior_cov = self.mean, self.cov
        y = frame[use].reshape(-1)
        noise = self.settings.marker_noise**2 * torch.eye(y.shape[0], dtype=y.dtype, device=y.device)
        state = prior_mean
        for _ in range(self.iterations):
            predicted, jacobian = self._linearise(state, use)
            s = jacobian @ prior_cov @ jacobian.T + noise
            gain = torch.cholesky_solve(jacobian @ prior_cov, _cholesky(s, "innovation covariance")).T
            new = prior_mean + gain @ (y - predicted - jacobian @ (prior_mean - state))
            step = float((new - state).norm())
            state = new
            if step <= 1e-9 * (1.0 + float(state.norm())):
                break
        keep = torch.eye(state.shape[0], dtype=y.dtype, device=y.device) - gain @ jacobian
        self.mean = state
        self.cov = keep @ prior_cov @ keep.T + gain @ noise @ gain.T  # Joseph form: stays symmetric PSD


class ParticleTracker(_Tracker):
    """Bootstrap particle filter with ``particles`` particles; ``seed`` makes runs reproducible."""

    method = "particle"

    def __init__(self, measurement, model, settings=None, *, particles: int = 2000, seed: int = 0,
                 max_stages: int = 20):
        super().__init__(measurement, model, settings)
        self.max_stages = int(max_stages)
        if particles < 2:
            raise ValueError(f"a particle filter needs at least 2 particles, got {particles}")
        self.n_particles = int(particles)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.resampled = 0

    def _randn(self, *shape):
        return torch.randn(*shape, dtype=self.dtype, device=self.device, generator=self.generator)

    def _start(self, mean, cov):
        factor = _cholesky(cov, "initial covariance")
        self.particles = mean + self._randn(self.n_particles, mean.shape[0]) @ factor.T
        self.log_weights = torch.full((self.n_particles,), -math.log(self.n_particles), dtype=self.dtype,
                                      device=self.device)

    def _predict(self):
        moved, variance = propagate(self.layout, self.prior, self.particles)
        base = _cholesky(self.layout.base_noise(self.settings, moved), "base process noise")
        moved[:, :12] += self._randn(self.n_particles, 12) @ base.T
        scale = (variance * self.settings.latent_noise_scale).sqrt()[:, None]
        moved[:, self.layout.latent] += scale * self._randn(self.n_particles, self.layout.latent_dim)
        self.particles = moved

    def _weights(self) -> torch.Tensor:
        return torch.softmax(self.log_weights, 0)

    def _predict_markers(self):
        z = self._measure(self.particles)  # (P, M, 3)
        self._z = z
        w = self._weights()
        z_mean = torch.einsum("p,pmk->mk", w, z)
        dz = z - z_mean
        cov = torch.einsum("p,pmi,pmj->mij", w, dz, dz) + self._marker_noise(z, z.shape[1])
        return z_mean, cov

    def _update(self, frame: torch.Tensor, use: torch.Tensor):
        """Progressive correction: the likelihood is applied in powers ``a_1 + a_2 + ... = 1``,
        each the largest that keeps the effective sample size at half the particles; between
        stages the particles are resampled and moved by a small Gaussian kernel (a regularised
        filter), so a sharp likelihood does not collapse the cloud onto one particle."""
        remaining = 1.0
        for stage in range(self.max_stages):
            z = self._z if stage == 0 else self._measure(self.particles)
            loglik = -0.5 * ((z[:, use] - frame[use]) ** 2).sum((-1, -2)) / self.settings.marker_noise**2
            power = remaining if stage == self.max_stages - 1 else self._largest_power(loglik, remaining)
            self.log_weights = torch.log_softmax(self.log_weights + power * loglik, 0)
            remaining -= power
            w = self._weights()
            if remaining <= 1e-12:
                if 1.0 / float((w * w).sum()) < 0.5 * self.n_particles:
                    self._resample(w)
                return
            self._resample(w)
            self._jitter()

    def _largest_power(self, loglik: torch.Tensor, remaining: float) -> float:
        """Largest ``a <= remaining`` with ESS(weights * lik^a) >= P / 2 (bisection)."""
        def ess(a):
            w = torch.softmax(self.log_weights + a * loglik, 0)
            return 1.0 / float((w * w).sum())

        if ess(remaining) >= 0.5 * self.n_particles:
            return remaining
        low, high = 0.0, remaining
        for _ in range(30):
            mid = 0.5 * (low + high)
            low, high = (mid, high) if ess(mid) >= 0.5 * self.n_particles else (low, mid)
        return max(low, 1e-6 * remaining)

    def _jitter(self):
        """Liu-West move of the (equally weighted) particles: shrink towards their mean by
        ``sqrt(1 - h^2)`` and add ``N(0, h^2 C)`` (``C`` their covariance), which keeps the cloud's
        mean and covariance; ``h`` is the Gaussian kernel's optimal bandwidth for ``n`` dimensions,
        at most ``0.3``."""
        n, count = self.layout.size, self.n_particles
        h = min(0.3, (4.0 / (n + 2)) ** (1.0 / (n + 4)) * count ** (-1.0 / (n + 4)))
        mean = self.particles.mean(0)
        d = self.particles - mean
        cov = d.T @ d / count + 1e-12 * torch.eye(n, dtype=self.dtype, device=self.device)
        noise = self._randn(count, n) @ _cholesky(cov, "particle covariance").T
        self.particles = mean + math.sqrt(1.0 - h * h) * d + h * noise

    def _resample(self, w: torch.Tensor):
        """Systematic resampling: one uniform offset, ``P`` evenly spaced pointers."""
        offset = torch.rand((), dtype=self.dtype, device=self.device, generator=self.generator)
        pointers = (offset + torch.arange(self.n_particles, dtype=self.dtype, device=self.device)) / self.n_particles
        idx = torch.searchsorted(torch.cumsum(w, 0), pointers).clamp_max(self.n_particles - 1)
        self.particles = self.particles[idx]
        self.log_weights = torch.full_like(self.log_weights, -math.log(self.n_particles))
        self.resampled += 1

    def _estimate(self):
        w = self._weights()
        mean = w @ self.particles
        d = self.particles - mean
        return mean, (d.T * w) @ d
