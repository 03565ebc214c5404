"""Prediction with a trained GPDM (TPAMI section 5.1): mean trajectories, simulation,
projection to observation space, and the batched one-step motion prior.

Each predictor factors its training kernel once (detached from the model's graph), so
many queries cost only cross-kernels and triangular solves. Rebuild a predictor after
the model changes.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING

import torch

from .errors import GPDMNumericalError
from .linalg import safe_cholesky
from .sparse import SparseConditionedGP

if TYPE_CHECKING:  # annotations only: the model imports this module, not the reverse
    from .model import GPDM

LOG_2PI = math.log(2.0 * math.pi)
#: size of one block of the (queries, training points) cross-kernel: about an L2 cache
_BLOCK_BYTES = 1 << 20


class _ConditionedGP:
    """A GP conditioned on training inputs ``(N, d)`` and targets ``(N, C)``, for prediction."""

    def __init__(self, kernel, inputs: torch.Tensor, targets: torch.Tensor, *, what: str):
        with torch.no_grad():
            # a frozen copy: differentiable queries never reach the model's parameters
            self.kernel = copy.deepcopy(kernel).requires_grad_(False)
            self.inputs = inputs.detach()
            self.factor = safe_cholesky(kernel.matrix(self.inputs), what=what)
            self.alpha = torch.cholesky_solve(targets.detach(), self.factor)
            self.noise = kernel.noise.detach()
            self.signs = torch.ones(self.inputs.shape[0], dtype=self.inputs.dtype, device=self.inputs.device)

    def __call__(self, query: torch.Tensor, *, with_variance: bool = True, differentiable: bool = False):
        """Mean ``(..., C)`` and variance ``(...)`` (including the noise) at ``query (..., d)``;
        ``differentiable=True`` keeps autograd's graph to ``query`` (for fitting latents to data)."""
        flat = query.reshape(-1, query.shape[-1])
        # Blocks of queries keep each (block, N) cross-kernel in cache through its passes.
        rows = max(64, _BLOCK_BYTES // (flat.element_size() * max(self.inputs.shape[0], 1)))
        means, variances = [], []
        for block in torch.split(flat, rows):
            mean, variance = self._block(block, with_variance, differentiable)
            means.append(mean)
            variances.append(variance)
        mean = torch.cat(means).reshape(*query.shape[:-1], -1)
        variance = torch.cat(variances).reshape(query.shape[:-1]) if with_variance else None
        return mean, variance

    def features(self, cross_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F (..., P, B), signs (P,))`` for cross-covariances ``cross_t (..., N, B)`` to the
        training inputs: the posterior covariance of two queries is ``k(a, b) - F_a' diag(signs) F_b``
        (here ``F = L^-1 k`` and every sign is +1; the sparse GP adds a -1 block)."""
        return torch.linalg.solve_triangular(self.factor, cross_t, upper=False), self.signs

    def _block(self, block: torch.Tensor, with_variance: bool, differentiable: bool):
        cross = (self.kernel.cross if differentiable else self.kernel.predict_cross)(block, self.inputs)  # (B, N)
        mean = cross @ self.alpha
        if not with_variance:
            return mean, None
        solved, _ = self.features(cross.T)  # (N, B)
        variance = self.kernel.diag(block) + self.noise - (solved * solved).sum(0)
        # Round-off can push a tiny variance below the noise floor; never below it.
        return mean, variance.clamp_min(self.noise)


def conditioned_gp(kernel, inputs: torch.Tensor, targets: torch.Tensor, inducing: torch.Tensor | None = None, *,
                   what: str):
    """The exact GP conditioned on ``inputs``/``targets``, or with ``inducing (M, d)`` the collapsed
    bound's predictive (:class:`~torch_gpdm.sparse.SparseConditionedGP`); both are called alike."""
    if inducing is None:
        return _ConditionedGP(kernel, inputs, targets, what=what)
    return SparseConditionedGP(kernel, inputs, targets, inducing, what=what)


def _check_states(name: str, states: torch.Tensor, latent_dim: int) -> None:
    if states.shape[-1] != latent_dim:
        raise ValueError(f"{name} must have last dimension q={latent_dim}, got shape {tuple(states.shape)}")
    if not torch.isfinite(states).all():
        raise ValueError(f"{name} contains NaN or inf")


class MotionPrior:
    """The learned dynamics as a motion prior: ``p(x_t | x_{t-1}[, x_{t-2}]) = N(mean, var I)``.

    Built once from a trained model (``model.motion_prior()``); every call is batched over
    any leading dimensions, e.g. ``(P, q)`` particles.
    """

    def __init__(self, model: GPDM):
        self.spec = model.spec
        self.latent_dim = model.latent_dim
        inputs, outputs = model.dynamics_pairs()
        self.gp = conditioned_gp(model.dyn_kernel, inputs, outputs, model.Z_dyn, what="dynamics kernel K_X")
        self.dtype, self.device = inputs.dtype, inputs.device

    @property
    def order(self) -> int:
        return self.spec.order

    def _as_states(self, name, states):
        if states is None:
            return None
        states = torch.as_tensor(states, dtype=self.dtype, device=self.device)
        _check_states(name, states, self.latent_dim)
        return states

    @torch.no_grad()
    def one_step(self, previous, before=None, *, with_variance: bool = True):
        """Predictive mean ``(..., q)`` and isotropic variance ``(...)`` of ``x_t``.

        Args:
            previous: ``x_{t-1}``, shape ``(..., q)``.
            before: ``x_{t-2}``, shape ``(..., q)``; required for second-order models.
        """
        previous = self._as_states("previous", previous)
        before = self._as_states("before", before)
        if self.order == 2 and before is None:
            raise ValueError("this model has second-order dynamics: pass both x_{t-1} and x_{t-2}")
        inputs = self.spec.make_inputs(previous, before)
        output_mean, variance = self.gp(inputs, with_variance=with_variance)
        return self.spec.next_state(previous, output_mean), variance

    def step_log_prob(self, current, previous, before=None) -> torch.Tensor:
        """``log p(x_t | x_{t-1}[, x_{t-2}])`` for batched states, shape ``(...)``."""
        current = self._as_states("current", current)
        mean, variance = self.one_step(previous, before)
        sq = ((current - mean) ** 2).sum(-1)
        return -0.5 * (self.latent_dim * (LOG_2PI + torch.log(variance)) + sq / variance)

    def log_prob(self, trajectory) -> torch.Tensor:
        """Log-density of latent trajectories ``(..., T, q)`` under the one-step prior, given
        their first ``order`` states: ``sum_t log p(x_t | x_{t-1}[, x_{t-2}])``; shape ``(...)``."""
        trajectory = self._as_states("trajectory", trajectory)
        if trajectory.ndim < 2 or trajectory.shape[-2] <= self.order:
            raise ValueError(
                f"a trajectory needs more than {self.order} states (..., T, q), got shape {tuple(trajectory.shape)}"
            )
        before = trajectory[..., : -2, :] if self.order == 2 else None
        previous = trajectory[..., self.order - 1 : -1, :]
        current = trajectory[..., self.order :, :]
        return self.step_log_prob(current, previous, before).sum(-1)


def _start_states(model: GPDM, start) -> torch.Tensor:
    """``(order, q)`` start states; default: the last ``order`` frames of the last sequence."""
    order = model.spec.order
    if start is None:
        return model.X.detach()[-order:].clone()
    start = torch.as_tensor(start, dtype=model.X.dtype, device=model.X.device)
    if start.ndim == 1:
        start = start.unsqueeze(0)
    _check_states("start", start, model.latent_dim)
    if start.shape[-2] < order:
        raise ValueError(f"order-{order} dynamics need {order} start states (order, q), got shape {tuple(start.shape)}")
    return start[..., -order:, :]


#: a rollout that leaves the training latents' ball by this many times its radius has diverged
DIVERGENCE_RADII = 10.0


@torch.no_grad()
def mean_trajectory(model: GPDM, steps: int, start=None, *, max_radii: float = DIVERGENCE_RADII) -> torch.Tensor:
    """Mean prediction: ``steps`` new states ``(steps, q)`` from ``start`` (``(order, q)``,
    default the end of the training data, so this extrapolates past it). Raises
    :class:`GPDMNumericalError` when it diverges (see :func:`simulate`)."""
    return simulate(model, steps, start=start, samples=None, max_radii=max_radii)


def _check_bounded(states: torch.Tensor, centre: torch.Tensor, limit: float, step: int) -> None:
    distance = torch.linalg.vector_norm(states - centre, dim=-1)
    if not bool(torch.isfinite(distance).all()) or float(distance.max()) > limit:
        worst = float(distance.max()) if bool(torch.isfinite(distance).all()) else math.inf
        raise GPDMNumericalError(
            f"the rollout diverged at step {step}: a latent state {worst:.3g} from the training latents' centre, "
            f"past {limit:.3g} (the learned dynamics are unstable there); nothing is returned. Refit with other "
            "settings (e.g. balance='auto', a different kernel) or roll out fewer steps")


@torch.no_grad()
def simulate(model: GPDM, steps: int, *, start=None, samples: int | None = 1, generator: torch.Generator | None = None,
             max_radii: float = DIVERGENCE_RADII):
    """Roll the dynamics forward ``steps`` times from ``start (..., order, q)``.

    ``samples=None`` gives the mean prediction ``(steps, q)``; an integer draws that many
    stochastic trajectories ``(samples, steps, q)``, each step ``x_t ~ N(mean, var I)``,
    with noise from ``generator`` for reproducibility.

    A rollout is bounded by construction only for some kernels (RBF dynamics fall back to the
    prior mean far from the data; linear terms can grow without bound), so every step is checked:
    a state farther than ``max_radii`` times the training latents' radius from their centre (plus,
    for samples, ``max_radii`` times the spread their noise has added) or not finite stops the
    rollout with :class:`GPDMNumericalError`, and nothing is returned.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not max_radii > 0:
        raise ValueError(f"max_radii must be positive, got {max_radii!r}")
    latents = model.X.detach()
    centre = latents.mean(0)
    radius = float(torch.linalg.vector_norm(latents - centre, dim=-1).max())
    limit = max_radii * max(radius, float(torch.finfo(latents.dtype).tiny))
    prior = MotionPrior(model)
    history = _start_states(model, start)
    if samples is not None:
        history = history.expand(samples, *history.shape[-2:]).clone()
    states = []
    previous = history[..., -1, :]
    before = history[..., -2, :] if prior.order == 2 else None
    spread = 0.0  # the largest variance the noise has added up to so far
    for _ in range(steps):
        mean, variance = prior.one_step(previous, before, with_variance=samples is not None)
        if samples is not None:
            noise = torch.randn(mean.shape, dtype=mean.dtype, device=mean.device, generator=generator)
            mean = mean + variance.sqrt().unsqueeze(-1) * noise
            spread += float(variance.max())
        # a sample may also wander by its own noise: the bound grows with that noise's spread
        _check_bounded(mean, centre, limit + max_radii * math.sqrt(spread * mean.shape[-1]), len(states) + 1)
        states.append(mean)
        before, previous = previous, mean
    return torch.stack(states, dim=-2)


class ObservationMap:
    """The GP map from latent positions to observations, in the data's original units."""

    def __init__(self, model: GPDM):
        self.gp = conditioned_gp(model.obs_kernel, model.X, model.Y, model.Z_obs, what="observation kernel K_Y")
        self.mean = model.mean.detach()
        self.w_sq = (model.w.detach()) ** 2
        self.dtype, self.device, self.latent_dim = model.X.dtype, model.X.device, model.latent_dim

    @torch.no_grad()
    def __call__(self, latents, *, with_variance: bool = True):
        """Mean ``(..., D)`` (column means added back) and per-dimension predictive variance
        ``(..., D)`` (``(k(x,x) + 1/beta - k' K_Y^-1 k) / w_d^2``) at ``latents (..., q)``."""
        latents = torch.as_tensor(latents, dtype=self.dtype, device=self.device)
        _check_states("latents", latents, self.latent_dim)
        mean, variance = self.gp(latents, with_variance=with_variance)
        mean = mean + self.mean
        if variance is not None:
            variance = variance.unsqueeze(-1) / self.w_sq
        return mean, variance


@torch.no_grad()
def project(model: GPDM, latents, *, with_variance: bool = True):
    """Observation-space mean and variance at ``latents (..., q)``; see :class:`ObservationMap`."""
    return ObservationMap(model)(latents, with_variance=with_variance)
