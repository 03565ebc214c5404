"""Sampling new latent trajectories from a trained GPDM with HMC (TPAMI section 5.1).

Trajectory sampling, as the original code does it: a new trajectory ``X* (T, q)`` is appended to
the training latents as a new sequence whose first ``order`` states are fixed (the ``start``),
the training latents and every hyperparameter are held fixed, and the target is the
(unbalanced) dynamics log-density of ``[X; start; X*]`` including the first-state priors.
Chains start from the mean prediction. :class:`TrajectoryTarget` evaluates that density for a
batch of chains at once: the training block of the joint kernel is factored once, and each
evaluation only conditions the new pairs on it (a ``T x T`` Schur complement per chain).
By default HMC moves in coordinates whitened at the density's mode (:class:`LaplaceWhitening`),
an exact change of variables that lets it take far larger steps. For long trajectories, where the
density is far from Gaussian in the latents (the predictive variance grows away from the data),
``precondition="innovations"`` moves in the GP's standardised innovations
(:class:`~torch_gpdm.sampling.reparam.InnovationWhitening`), in which the target is a standard normal.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from torch_gpdm.mcmc.hmc import HMCResult, HMCState, run_hmc

from ..dynamics import DynamicsIndex
from ..errors import GPDMNumericalError
from ..mcmc import diagnostics
from ..predict import conditioned_gp
from ..sparse import collapsed_data_term
from .reparam import InnovationWhitening

LOG_2PI = math.log(2.0 * math.pi)
PRECONDITIONERS = ("laplace", "innovations", None)
LEAPFROG_GRADIENTS = ("auto", "autograd", "analytic")


def require_dynamics(model, what: str = "trajectory sampling") -> None:
    """Raise a clear ``TypeError``/``ValueError`` unless ``model`` is a GPDM with learned dynamics."""
    missing = [name for name in ("X", "dyn_kernel", "spec", "index", "dynamics_pairs") if not hasattr(model, name)]
    if missing:
        raise TypeError(
            f"{what} needs a GPDM with learned dynamics; {type(model).__name__} has no {', '.join(missing)} "
            "(a model without a dynamics GP, such as a plain GPLVM, has no trajectory density): fit a "
            "torch_gpdm.GPDM first"
        )
    if model.index.current.numel() == 0:
        raise ValueError(f"{what}: the model has no dynamics pairs (every training sequence is too short)")


def _start_states(model, start) -> torch.Tensor:
    """``(order, q)`` fixed first states; default the last ``order`` training frames."""
    order, q = model.spec.order, model.latent_dim
    if start is None:
        return model.X.detach()[-order:].clone()
    start = torch.as_tensor(start, dtype=model.X.dtype, device=model.X.device).detach()
    if start.ndim == 1:
        start = start.unsqueeze(0)
    if start.ndim != 2 or start.shape[1] != q or start.shape[0] < order:
        raise ValueError(f"start must hold the {order} first state(s) as ({order}, q={q}), got shape {tuple(start.shape)}")
    if not torch.isfinite(start).all():
        raise ValueError("start contains NaN or inf")
    return start[-order:].clone()


class TrajectoryTarget:
    """Log-density of new latent trajectories given a trained GPDM, batched over chains.

    Args:
        model: a trained :class:`~torch_gpdm.GPDM` (its latents and hyperparameters are
            copied now; later changes to the model do not affect the target).
        steps: ``T``, the number of new (free) states.
        start: the fixed first ``order`` states ``(order, q)``; default the last ``order``
            training frames, so that ``X*`` continues the training data.

    Calling the target on ``x (C, T*q)`` (flattened trajectories, one row per chain) returns
    ``(C,)`` log-densities, differentiable in ``x``; :meth:`log_prob` takes ``(..., T, q)``.
    A chain whose conditional kernel cannot be factored gets ``-inf``.
    """

    def __init__(self, model, steps: int, *, start=None):
        require_dynamics(model)
        if isinstance(steps, bool) or int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        self.steps, self.latent_dim = int(steps), model.latent_dim
        self.spec = model.spec
        self.start = _start_states(model, start)
        with torch.no_grad():
            latents = model.X.detach()
            inputs, outputs = model.dynamics_pairs(latents)
            # The learned dynamics GP given its training pairs: exact, or a sparse model's predictive.
            inducing = getattr(model, "Z_dyn", None)
            self.conditional = conditioned_gp(model.dyn_kernel, inputs, outputs, inducing, what="dynamics kernel K_X")
            self.kernel = self.conditional.kernel
            self.train_inputs, self.train_alpha = self.conditional.inputs, self.conditional.alpha
            if inducing is None:
                factor = self.conditional.factor
                self.train_logdet = 2.0 * torch.log(factor.diagonal()).sum()
                self.train_quad = (outputs * self.train_alpha).sum()
            else:  # the training pairs' term is the collapsed bound: a constant here, like the exact one
                self.train_logdet = torch.zeros((), dtype=latents.dtype, device=latents.device)
                self.train_quad = 2.0 * collapsed_data_term(self.kernel, inputs, outputs, inducing.detach())
            self.noise = self.kernel.noise.detach()
            self.mean_prediction = model.mean_trajectory(self.steps, start=self.start)
            # The first-state priors of every sequence (training and new) are constants here.
            starts = model.index.starts
            first = torch.cat([latents[starts], self.start[:1]])
            prior = -0.5 * first.numel() * LOG_2PI - 0.5 * (first * first).sum()
            if self.spec.order == 2:
                second = torch.cat([latents[starts + 1], self.start[1:2]])
                step = second - first
                prior = prior - 0.5 * step.numel() * LOG_2PI - 0.5 * (step * step).sum()
        self.n_pairs = inputs.shape[0] + self.steps
        self.constant = float(prior) - 0.5 * self.latent_dim * self.n_pairs * LOG_2PI
        self.new_index = DynamicsIndex.build([self.spec.order + self.steps], self.spec.order, device=latents.device)

    @property
    def dim(self) -> int:
        """Number of free coordinates, ``T * q``."""
        return self.steps * self.latent_dim

    def flatten(self, trajectories: torch.Tensor) -> torch.Tensor:
        """``(..., T, q)`` -> ``(..., T*q)``."""
        return trajectories.reshape(*trajectories.shape[:-2], self.dim)

    def unflatten(self, flat: torch.Tensor) -> torch.Tensor:
        """``(..., T*q)`` -> ``(..., T, q)``."""
        return flat.reshape(*flat.shape[:-1], self.steps, self.latent_dim)

    def __call__(self, flat: torch.Tensor) -> torch.Tensor:
        """Log-density ``(C,)`` of flattened trajectories ``(C, T*q)``, differentiable."""
        if flat.ndim != 2 or flat.shape[1] != self.dim:
            raise ValueError(f"trajectory target takes (C, T*q) = (C, {self.dim}), got {tuple(flat.shape)}")
        return self.log_prob(self.unflatten(flat))

    def log_prob(self, trajectories: torch.Tensor) -> torch.Tensor:
        """Dynamics log-density of ``[X; start; X*]`` for ``trajectories (..., T, q)``; ``(...)``."""
        shape = (self.steps, self.latent_dim)
        if trajectories.ndim < 2 or tuple(trajectories.shape[-2:]) != shape:
            raise ValueError(f"trajectories must be (..., T, q) = (..., {shape[0]}, {shape[1]}), "
                             f"got {tuple(trajectories.shape)}")
        batch = trajectories.shape[:-2]
        white, diagonal, ok = self._whiten(trajectories.reshape(-1, *shape))
        logdet = self.train_logdet + 2.0 * torch.log(diagonal).sum(-1)
        quad = self.train_quad + (white * white).sum((-2, -1))
        value = self.constant - 0.5 * self.latent_dim * logdet - 0.5 * quad
        value = torch.where(ok, value, torch.full_like(value, -math.inf))
        return value.reshape(batch)

    def innovations(self, trajectories: torch.Tensor) -> torch.Tensor:
        """The standardised innovations ``eps (..., T, q)`` of ``trajectories (..., T, q)``: each new
        dynamics output minus its GP mean given the training pairs and the new pairs before it, over
        that conditional sd (see :mod:`torch_gpdm.sampling.reparam`); NaN for a chain that cannot be factored."""
        shape = (self.steps, self.latent_dim)
        white, _, ok = self._whiten(trajectories.reshape(-1, *shape))
        white = torch.where(ok[:, None, None], white, torch.full_like(white, math.nan))
        return white.reshape(trajectories.shape)

    def _whiten(self, x: torch.Tensor):
        """Whitened residuals ``(C, T, q)``, Schur-factor diagonal ``(C, T)`` and a success mask ``(C,)``."""
        chains = x.shape[0]
        states = torch.cat([self.start.expand(chains, *self.start.shape), x], dim=1)  # (C, order+T, q)
        inputs, outputs = self.new_index.pairs(states.transpose(0, 1), self.spec)  # (T, C, .)
        inputs, outputs = inputs.transpose(0, 1), outputs.transpose(0, 1)
        cross = self.kernel.cross(inputs, self.train_inputs)  # (C, T, Np)
        solved, signs = self.conditional.features(cross.transpose(-1, -2))  # (C, P, T), (P,)
        eye = torch.eye(self.steps, dtype=x.dtype, device=x.device)
        explained = solved.transpose(-1, -2) @ (signs[:, None] * solved)
        schur = self.kernel.cross(inputs, inputs) + self.noise * eye - explained
        factor, info = torch.linalg.cholesky_ex(schur)
        ok = info == 0
        factor = torch.where(ok[:, None, None], factor, eye)  # a failed chain gets -inf / NaN
        residual = outputs - cross @ self.train_alpha  # (C, T, q)
        white = torch.linalg.solve_triangular(factor, residual, upper=False)
        return white, factor.diagonal(dim1=-2, dim2=-1), ok


class LaplaceWhitening:
    """An exact affine change of variables ``x = centre + R z`` that makes a target look like
    N(0, I) near its mode: ``centre`` is the mode (L-BFGS from ``start``), ``R R' = H^-1`` with
    ``H`` the Hessian of ``-log p`` there (eigenvalues floored at ``1e-8`` of the largest).

    The trajectory density couples neighbouring states tightly (the one-step noise) while the
    whole trajectory drifts freely, so its coordinates differ in scale by orders of magnitude
    and a diagonal mass matrix cannot help; whitened, HMC takes steps ~100x larger. The
    Jacobian is constant, so the whitened density is the same target.

    Args:
        target: ``x (C, d) -> (C,)``.
        start: ``(d,)`` point to search for the mode from.
        iterations: L-BFGS iterations for the mode.
    """

    def __init__(self, target, start: torch.Tensor, *, iterations: int = 200):
        point = start.detach().clone().requires_grad_(True)
        optimiser = torch.optim.LBFGS([point], max_iter=iterations, line_search_fn="strong_wolfe",
                                      tolerance_grad=1e-10, tolerance_change=1e-14)

        def closure():
            optimiser.zero_grad()
            value = -target(point.unsqueeze(0))[0]
            value.backward()
            return value

        optimiser.step(closure)
        centre = point.detach()
        if not bool(torch.isfinite(target(centre.unsqueeze(0))).all()):
            centre = start.detach().clone()  # the search failed: whiten around the start instead
        hessian = -torch.autograd.functional.hessian(lambda v: target(v.unsqueeze(0))[0], centre)
        if not torch.isfinite(hessian).all():
            raise GPDMNumericalError("the Hessian of the trajectory density is not finite at its mode; "
                                     "sample without preconditioning (precondition=None)")
        eigenvalues, eigenvectors = torch.linalg.eigh(0.5 * (hessian + hessian.T))
        # Not a strict mode (or round-off): a flat or negative direction gets a moderate scale.
        eigenvalues = eigenvalues.abs().clamp_min(1e-8 * float(eigenvalues.abs().max()))
        self.target, self.centre = target, centre
        self.root = eigenvectors * eigenvalues.rsqrt()  # (d, d), R R' = H^-1
        self.root_inverse = (eigenvectors * eigenvalues.sqrt()).T  # R^-1

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        return self.target(self.to_target(z))

    def to_target(self, z: torch.Tensor) -> torch.Tensor:
        """``(..., d)`` whitened -> target coordinates."""
        return self.centre + z @ self.root.T

    def from_target(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., d)`` target -> whitened coordinates."""
        return (x - self.centre) @ self.root_inverse.T


def exact_trajectories(target: TrajectoryTarget, count: int, *, generator: torch.Generator | None = None,
                       chunk: int = 500) -> torch.Tensor:
    """``count`` independent exact draws ``(count, T, q)`` of a trajectory density: standard normal
    innovations pushed through the exact transform of :mod:`~torch_gpdm.sampling.reparam` (the density
    factors in time order, so this is the ancestral sampler of the GP dynamics). No Markov chain:
    the ground truth that :func:`~torch_gpdm.mcmc.diagnostics.ess_against_exact` scores samplers
    against. Rows go through the ``T``-step recursion ``chunk`` at a time (it holds
    ``(chunk, T, T)`` buffers)."""
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    whitening = InnovationWhitening(target)
    eps = torch.randn(int(count), target.dim, dtype=target.start.dtype, device=target.start.device,
                      generator=generator)
    with torch.no_grad():
        flat = torch.cat([whitening.to_target(rows) for rows in eps.split(chunk)])
    return target.unflatten(flat)


@dataclass
class TrajectorySamples:
    """Sampled trajectories and their projections.

    ``chains (C, n, T, q)`` draws per chain; ``latents (C*n, T, q)`` the same, chain-major;
    ``obs_mean``/``obs_var (C*n, T, D)`` their projections to observation space (data units);
    ``mean_prediction (T, q)`` the starting point; ``start (order, q)`` the fixed first states;
    ``result`` the :class:`~torch_gpdm.mcmc.hmc.HMCResult` (diagnostics, ``state`` to resume);
    ``seconds`` the wall time of it all (preconditioning, warm-up, sampling, projection).
    """

    chains: torch.Tensor
    obs_mean: torch.Tensor
    obs_var: torch.Tensor
    mean_prediction: torch.Tensor
    start: torch.Tensor
    result: HMCResult
    seconds: float = math.nan

    @property
    def latents(self) -> torch.Tensor:
        return self.chains.reshape(-1, *self.chains.shape[2:])

    @property
    def latent_spread(self) -> float:
        """Posterior sd of the latent states, averaged over steps and dimensions."""
        return float(self.latents.std(dim=0).mean()) if self.latents.shape[0] > 1 else math.nan

    @property
    def observation_spread(self) -> float:
        """Sd of the projected means across samples, averaged over steps and channels (data units)."""
        return float(self.obs_mean.std(dim=0).mean()) if self.obs_mean.shape[0] > 1 else math.nan

    def summary(self) -> dict:
        """Diagnostics of the sampled latents (``acceptance``, ``divergences``, ``ess_min``,
        ``rhat_max``, ``seconds``, ...; see :func:`~torch_gpdm.mcmc.diagnostics.summarize`) and the spreads."""
        chains, draws = self.chains.shape[:2]
        result = self.result
        report = diagnostics.summarize(self.chains.reshape(chains, draws, -1), accept_prob=result.accept_prob,
                                       divergences=result.diverged,
                                       seconds=self.seconds if math.isfinite(self.seconds) else result.seconds)
        report["warmup_divergences"] = int(result.state.warmup_divergences.sum())
        report["step_size"] = [float(v) for v in result.state.step_size]
        report.update(steps=int(self.chains.shape[2]), latent_dim=int(self.chains.shape[3]),
                      samples=int(self.latents.shape[0]), latent_spread=self.latent_spread,
                      observation_spread=self.observation_spread)
        return report


def sample_trajectories(
    model,
    steps: int,
    samples: int = 20,
    *,
    chains: int = 4,
    warmup: int = 100,
    n_steps: int = 100,
    thin: int = 1,
    start=None,
    init_jitter: float = 0.0,
    precondition: str | None = "laplace",
    leapfrog_gradient: str = "auto",
    generator: torch.Generator | None = None,
    state: HMCState | None = None,
    progress: bool = False,
    **hmc_options,
) -> TrajectorySamples:
    """Sample new latent trajectories from a trained GPDM with HMC (TPAMI section 5.1).

    Args:
        model: a trained :class:`~torch_gpdm.GPDM`.
        steps: ``T``, new states per trajectory.
        samples: draws kept per chain.
        chains: independent chains, batched.
        warmup: adapting transitions (discarded).
        n_steps: leapfrog steps per transition (the original used 100).
        thin: keep every ``thin``-th draw.
        start: fixed first states ``(order, q)``; default the end of the training data.
        init_jitter: sd of Gaussian noise added to the mean prediction to start each chain
            (0: all chains start exactly at the mean prediction, as the original).
        precondition: ``"laplace"`` (default) runs HMC in coordinates whitened by the
            density's curvature at its mode (:class:`LaplaceWhitening`; the same target, mixing
            much faster); ``"innovations"`` in the GP's standardised innovations
            (:class:`~torch_gpdm.sampling.reparam.InnovationWhitening`: an exact bijection in which the
            target is a standard normal, so long trajectories mix); ``None`` moves the latents
            themselves, as the original code did.
        leapfrog_gradient: what the leapfrog follows: ``"autograd"`` differentiates the density
            HMC samples; ``"analytic"`` (innovations only) follows the standard normal's gradient
            ``-eps`` that the density has in innovations, and evaluates the honest density once
            per transition for the Metropolis test (exact either way, see ``HMC(gradient=...)``;
            one forward recursion per transition instead of ``n_steps`` differentiated ones);
            ``"auto"``: analytic with innovations, autograd otherwise.
        generator: source of randomness (seed it for reproducibility).
        state: a previous ``result.state`` to continue that run (same model, steps, start).
        progress: show a progress bar.
        hmc_options: more :class:`~torch_gpdm.mcmc.hmc.HMC` options, e.g.
            ``adapt_step_size="band", accept_band=(0.6, 0.9)`` (the original's rule),
            ``target_accept``, ``adapt_mass``, ``step_size``.

    Returns:
        :class:`TrajectorySamples` with the draws, their projections and the diagnostics.
    """
    target = TrajectoryTarget(model, steps, start=start)
    if isinstance(chains, bool) or int(chains) != chains or chains < 1:
        raise ValueError(f"chains must be a positive integer, got {chains!r}")
    generator = generator if generator is not None else torch.Generator(device=model.X.device).manual_seed(0)
    if precondition not in PRECONDITIONERS:
        raise ValueError(f"precondition must be one of {PRECONDITIONERS}, got {precondition!r}")
    if leapfrog_gradient not in LEAPFROG_GRADIENTS:
        raise ValueError(f"leapfrog_gradient must be one of {LEAPFROG_GRADIENTS}, got {leapfrog_gradient!r}")
    if leapfrog_gradient == "analytic" and precondition != "innovations":
        raise ValueError("leapfrog_gradient='analytic' needs precondition='innovations' (only there is the "
                         "density's gradient known in closed form)")
    initial = target.flatten(target.mean_prediction).expand(int(chains), target.dim).clone()
    if init_jitter:
        initial = initial + init_jitter * torch.randn(initial.shape, dtype=initial.dtype, device=initial.device,
                                                      generator=generator)
    density, to_latents = target, target.unflatten
    begin = time.perf_counter()
    if precondition == "laplace":
        whitening = LaplaceWhitening(target, initial[0])
        density, initial = whitening, whitening.from_target(initial)

    elif precondition == "innovations":
        whitening = InnovationWhitening(target)
        density, initial = whitening, whitening.from_target(initial)
        if leapfrog_gradient in ("auto", "analytic"):
            hmc_options.setdefault("gradient", whitening.gradient)
    if precondition is not None:
        def to_latents(z):
            return target.unflatten(whitening.to_target(z))
    if state is not None and tuple(state.position.shape) != tuple(initial.shape):
        raise ValueError(f"state holds chains {tuple(state.position.shape)}, expected {tuple(initial.shape)} "
                         "(chains, T*q) for this model and steps")
    result = run_hmc(density, initial, samples=samples, warmup=warmup, thin=thin, generator=generator, state=state,
                     progress=progress, n_steps=n_steps, **hmc_options)
    draws = to_latents(result.samples)  # (C, n, T, q)
    obs_mean, obs_var = model.project(draws.reshape(-1, steps, model.latent_dim))
    seconds = time.perf_counter() - begin
    return TrajectorySamples(draws, obs_mean, obs_var, target.mean_prediction, target.start, result, seconds)
