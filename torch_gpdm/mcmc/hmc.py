"""Hybrid (Hamiltonian) Monte Carlo for any batched torch log-density.

Layered as Pyro and NumPyro are: the leapfrog maths lives in :mod:`torch_gpdm.mcmc.integrator`,
warm-up rules in :mod:`torch_gpdm.mcmc.adaptation`, ESS and R-hat in :mod:`torch_gpdm.mcmc.diagnostics`;
this module has the transition kernel (:class:`HMC`, with ``setup`` / ``sample`` /
``diagnostics``) and the driver that loops it (:func:`run_hmc`).

The target is ``log_prob(x (C, d)) -> (C,)``: C chains (batched, independent) in d dimensions,
differentiable by autograd. Every random number comes from one ``torch.Generator`` whose state
travels in :class:`HMCState`, so a run continued from a saved state equals an uninterrupted one
bit for bit. A log-density or gradient that is NaN or infinite on a trajectory rejects that
proposal and counts as a divergence (as does an energy error above ``max_energy_error``); it
never reaches the samples.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from tqdm.auto import tqdm

from ..errors import GPDMNumericalError
from . import diagnostics
from .adaptation import STEP_ADAPTATIONS, DualAveraging, Welford, band_update, mass_windows
from .integrator import hamiltonian, leapfrog

log = logging.getLogger(__name__)

LogProb = Callable[[torch.Tensor], torch.Tensor]
STATE_FORMAT = "torch-gpdm/hmc-state"
STATE_VERSION = 1


class SamplerWarning(RuntimeWarning):
    """The sampler is struggling (collapsing step size, many divergences, little acceptance)."""


COLLAPSE_ADVICE = (
    "the log-density is probably NaN/inf over much of the space, not smooth, or very badly "
    "scaled. Check that it is finite and differentiable near the starting point, standardise "
    "the variables (or set adapt_mass=True), start closer to the mode, or reduce n_steps"
)


# ------------------------------------------------------------------ evaluation
def _chain_by_chain(evaluate, x: torch.Tensor, failed) -> tuple[torch.Tensor, ...]:
    """``evaluate(x)`` (a tuple of per-chain tensors); a numerical failure of the whole batch (a
    typed :class:`GPDMNumericalError`, a failed factorisation) is retried chain by chain, and a
    chain that still fails gets ``failed(row)``. Other exceptions propagate."""
    try:
        return evaluate(x)
    except (GPDMNumericalError, torch.linalg.LinAlgError):
        if x.shape[0] == 1:
            return failed(x)
    parts = [_chain_by_chain(evaluate, row, failed) for row in x.split(1)]
    return tuple(torch.cat(column) for column in zip(*parts))


def _minus_inf(x: torch.Tensor) -> torch.Tensor:
    return torch.full(x.shape[:1], -math.inf, dtype=x.dtype, device=x.device)


def value_and_grad(log_prob: LogProb, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``log_prob(x)`` ``(C,)`` and its gradient ``(C, d)`` by autograd, detached.

    A numerical failure of the whole batch is retried chain by chain; chains that still fail get
    ``-inf`` (and a zero gradient) so that the kernel rejects them. Other exceptions propagate.
    """
    return _chain_by_chain(lambda rows: _value_and_grad(log_prob, rows), x,
                           lambda row: (_minus_inf(row), torch.zeros_like(row)))


def value_only(log_prob: LogProb, x: torch.Tensor) -> torch.Tensor:
    """``log_prob(x)`` ``(C,)`` without autograd (the Metropolis test of a guided kernel); a
    numerical failure is retried chain by chain, and chains that still fail get ``-inf``."""
    def evaluate(rows):
        with torch.no_grad():
            value = log_prob(rows.detach())
        _check_value(value, rows)
        return (value.detach(),)

    return _chain_by_chain(evaluate, x, lambda row: (_minus_inf(row),))[0]


def _check_value(value, x: torch.Tensor) -> None:
    if not isinstance(value, torch.Tensor) or value.shape != x.shape[:1]:
        shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise ValueError(
            f"log_prob must map positions (C, d) = {tuple(x.shape)} to a (C,) = ({x.shape[0]},) tensor "
            f"of log-densities, one per chain; got {shape}"
        )


def _value_and_grad(log_prob: LogProb, x: torch.Tensor):
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        value = log_prob(x)
        _check_value(value, x)
        if not value.requires_grad:
            raise ValueError("log_prob's value does not depend on x through autograd: HMC needs its gradient")
        (grad,) = torch.autograd.grad(value.sum(), x)
    return value.detach(), grad.detach()


# ------------------------------------------------------------------ state
@dataclass
class HMCState:
    """Everything a run needs to continue: chain positions, adaptation and the RNG state.

    Shapes: ``position (C, d)``, ``log_prob (C,)``, ``grad (C, d)``, ``step_size (C,)``,
    ``inverse_mass (C, d)``. ``iteration`` counts transitions so far, the first ``warmup`` of
    which adapt. Save it with ``torch.save(state.state_dict(), path)`` and read it back with
    ``HMCState.from_state_dict(torch.load(path, weights_only=True))``.
    """

    position: torch.Tensor
    log_prob: torch.Tensor
    grad: torch.Tensor
    step_size: torch.Tensor
    inverse_mass: torch.Tensor
    warmup: int
    iteration: int = 0
    dual: DualAveraging | None = None
    accept_avg: torch.Tensor | None = None
    welford: Welford | None = None
    rng_state: torch.Tensor | None = None
    accepted: torch.Tensor | None = None  # (C,) accepted transitions after warm-up
    divergences: torch.Tensor | None = None  # (C,) after warm-up
    warmup_divergences: torch.Tensor | None = None  # (C,)

    @property
    def chains(self) -> int:
        return self.position.shape[0]

    @property
    def in_warmup(self) -> bool:
        return self.iteration < self.warmup

    def state_dict(self) -> dict:
        """Plain tensors, numbers and dicts (loadable with ``weights_only=True``)."""
        out = {"format": STATE_FORMAT, "version": STATE_VERSION}
        for name in ("position", "log_prob", "grad", "step_size", "inverse_mass", "warmup", "iteration",
                     "accept_avg", "rng_state", "accepted", "divergences", "warmup_divergences"):
            out[name] = getattr(self, name)
        out["dual"] = None if self.dual is None else self.dual.state_dict()
        out["welford"] = None if self.welford is None else self.welford.state_dict()
        return out

    @classmethod
    def from_state_dict(cls, payload: dict) -> HMCState:
        if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
            raise ValueError("not an HMC state saved by HMCState.state_dict()")
        if payload.get("version") != STATE_VERSION:
            raise ValueError(f"HMC state version {payload.get('version')!r}; this torch-gpdm reads {STATE_VERSION}")
        values = {k: v for k, v in payload.items() if k not in ("format", "version", "dual", "welford")}
        dual = None if payload["dual"] is None else DualAveraging(**payload["dual"])
        welford = None if payload["welford"] is None else Welford(**payload["welford"])
        return cls(dual=dual, welford=welford, **values)


class Transition(NamedTuple):
    """What one transition did, per chain ``(C,)``."""

    accept_prob: torch.Tensor
    accepted: torch.Tensor
    diverged: torch.Tensor
    energy_error: torch.Tensor
    step_size: torch.Tensor


# ------------------------------------------------------------------ kernel
class HMC:
    """HMC transition kernel with warm-up adaptation, batched over chains.

    Args:
        log_prob: ``x (C, d) -> (C,)`` log-density (up to a constant), differentiable.
        n_steps: leapfrog steps per transition (the original GPDM code used 100).
        step_size: initial step size; default: found by Hoffman & Gelman's heuristic.
        adapt_step_size: ``"dual_averaging"`` (towards ``target_accept``), ``"band"`` (the
            original's rule: keep acceptance inside ``accept_band``) or ``None`` (fixed).
        target_accept: dual averaging's target acceptance probability.
        accept_band: ``(low, high)`` for ``"band"``.
        adapt_mass: estimate a diagonal mass matrix in warm-up (Stan's windows).
        inverse_mass: initial diagonal of ``M^-1``, ``(d,)`` or ``(C, d)``; default ones.
        step_size_jitter: each transition scales the step size by ``U(1-j, 1+j)``.
        max_energy_error: a proposal whose energy error exceeds this counts as a divergence.
        min_step_size: a step size below this after adaptation triggers a :class:`SamplerWarning`.
        gradient: ``x (C, d) -> (C, d)``, the force the leapfrog follows instead of autograd's
            gradient of ``log_prob``: the analytic gradient of a density known to equal (or to
            approximate) the target, e.g. ``-x`` where the target is a standard normal. The
            Metropolis test still evaluates ``log_prob`` itself (once per transition, without
            autograd), and the leapfrog stays volume preserving and reversible for any force that
            depends on the position only, so the chain samples ``log_prob`` exactly either way; a
            poor guide only lowers the acceptance (Neal 2011, section 5.5; Rasmussen 2003).
    """

    def __init__(
        self,
        log_prob: LogProb,
        *,
        n_steps: int = 10,
        step_size: float | None = None,
        adapt_step_size: str | None = "dual_averaging",
        target_accept: float = 0.8,
        accept_band: tuple[float, float] = (0.6, 0.9),
        adapt_mass: bool = False,
        inverse_mass=None,
        step_size_jitter: float = 0.2,
        max_energy_error: float = 1000.0,
        min_step_size: float = 1e-8,
        gradient: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ):
        if not callable(log_prob):
            raise TypeError(f"log_prob must be callable x (C, d) -> (C,), got {type(log_prob).__name__}")
        if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        if step_size is not None and not (math.isfinite(step_size) and step_size > 0):
            raise ValueError(f"step_size must be a positive finite number, got {step_size!r}")
        if adapt_step_size not in STEP_ADAPTATIONS:
            raise ValueError(f"adapt_step_size must be one of {STEP_ADAPTATIONS}, got {adapt_step_size!r}")
        if not 0.0 < target_accept < 1.0:
            raise ValueError(f"target_accept must be in (0, 1), got {target_accept!r}")
        low, high = accept_band
        if not 0.0 < low < high < 1.0:
            raise ValueError(f"accept_band must be (low, high) with 0 < low < high < 1, got {accept_band!r}")
        if gradient is not None and not callable(gradient):
            raise TypeError(f"gradient must be callable x (C, d) -> (C, d), got {type(gradient).__name__}")
        if not 0.0 <= step_size_jitter < 1.0:
            raise ValueError(f"step_size_jitter must be in [0, 1), got {step_size_jitter!r}")
        self.log_prob = log_prob
        self.n_steps = int(n_steps)
        self.initial_step_size = step_size
        self.adapt_step_size = adapt_step_size
        self.target_accept = float(target_accept)
        self.accept_band = (float(low), float(high))
        self.adapt_mass = bool(adapt_mass)
        self.initial_inverse_mass = inverse_mass
        self.step_size_jitter = float(step_size_jitter)
        self.max_energy_error = float(max_energy_error)
        self.min_step_size = float(min_step_size)
        self.gradient = gradient

    def _grad_fn(self, x):
        """What the leapfrog evaluates: ``(log p, grad)``; with a guide ``gradient`` the value is
        a placeholder (zeros) and the true ``log p`` is computed at the end point only."""
        if self.gradient is None:
            return value_and_grad(self.log_prob, x)
        return torch.zeros(x.shape[:1], dtype=x.dtype, device=x.device), self._guide(x)

    def _guide(self, x):
        with torch.no_grad():
            grad = self.gradient(x.detach())
        if not isinstance(grad, torch.Tensor) or grad.shape != x.shape:
            shape = tuple(grad.shape) if isinstance(grad, torch.Tensor) else type(grad).__name__
            raise ValueError(f"gradient must map positions (C, d) = {tuple(x.shape)} to (C, d); got {shape}")
        return grad.detach()

    def _evaluate(self, x):
        """``(log p (C,), leapfrog gradient (C, d))`` at ``x``."""
        if self.gradient is None:
            return value_and_grad(self.log_prob, x)
        return value_only(self.log_prob, x), self._guide(x)

    def _trajectory(self, x, momentum, step, n_steps, inverse_mass, log_prob, grad):
        """Leapfrog from ``x``; the end point's ``log_prob`` is the target's (guided or not)."""
        end = leapfrog(x, momentum, self._grad_fn, step, n_steps, inverse_mass=inverse_mass,
                       log_prob=log_prob, grad=grad)
        if self.gradient is not None:
            end = end._replace(log_prob=value_only(self.log_prob, end.position))
        return end

    # ---------------------------------------------------------------- setup
    def setup(self, initial: torch.Tensor, *, warmup: int, generator: torch.Generator | None = None) -> HMCState:
        """Initial state for chains starting at ``initial (C, d)``; ``warmup`` transitions adapt."""
        if not isinstance(initial, torch.Tensor) or not initial.is_floating_point():
            raise TypeError("initial must be a floating-point torch tensor (C, d), one row per chain")
        if initial.ndim != 2 or initial.shape[0] < 1 or initial.shape[1] < 1:
            raise ValueError(
                f"initial must have shape (C, d) (chains, dimensions), got {tuple(initial.shape)}; "
                "for one chain use initial.unsqueeze(0)"
            )
        if not torch.isfinite(initial).all():
            raise ValueError("initial positions contain NaN or inf")
        if isinstance(warmup, bool) or int(warmup) != warmup or warmup < 0:
            raise ValueError(f"warmup must be a non-negative integer, got {warmup!r}")
        generator = generator if generator is not None else torch.Generator(device=initial.device)
        if generator.device.type != initial.device.type:
            raise ValueError(f"the generator is on {generator.device} but the chains on {initial.device}: HMC draws "
                             f"its momenta beside the chains, so pass torch.Generator(device={str(initial.device)!r})")
        position = initial.detach().clone()
        log_prob, grad = self._evaluate(position)
        bad = (~(torch.isfinite(log_prob) & torch.isfinite(grad).all(-1))).nonzero().flatten().tolist()
        if bad:
            raise ValueError(
                f"the log-density or its gradient is not finite at the initial position of chains {bad[:10]}: "
                "start every chain where the density is positive and smooth"
            )
        chains, dim = position.shape
        inverse_mass = self._initial_inverse_mass(chains, dim, position)
        if self.initial_step_size is None:
            step_size = self._find_step_size(position, log_prob, grad, inverse_mass, generator)
        else:
            step_size = torch.full((chains,), self.initial_step_size, dtype=position.dtype, device=position.device)
        zeros = torch.zeros(chains, dtype=torch.long, device=position.device)
        return HMCState(
            position=position,
            log_prob=log_prob,
            grad=grad,
            step_size=step_size,
            inverse_mass=inverse_mass,
            warmup=int(warmup),
            dual=DualAveraging.start(step_size) if self.adapt_step_size == "dual_averaging" else None,
            accept_avg=torch.full_like(step_size, sum(self.accept_band) / 2) if self.adapt_step_size == "band" else None,
            welford=Welford.start(position) if self.adapt_mass else None,
            rng_state=generator.get_state(),
            accepted=zeros.clone(),
            divergences=zeros.clone(),
            warmup_divergences=zeros.clone(),
        )

    def _initial_inverse_mass(self, chains, dim, like):
        if self.initial_inverse_mass is None:
            return torch.ones(chains, dim, dtype=like.dtype, device=like.device)
        inverse_mass = torch.as_tensor(self.initial_inverse_mass, dtype=like.dtype, device=like.device)
        if inverse_mass.shape not in ((dim,), (chains, dim)):
            raise ValueError(f"inverse_mass must have shape (d,) = ({dim},) or (C, d) = {(chains, dim)}, "
                             f"got {tuple(inverse_mass.shape)}")
        if not (torch.isfinite(inverse_mass).all() and (inverse_mass > 0).all()):
            raise ValueError("inverse_mass must be positive and finite")
        return inverse_mass.expand(chains, dim).clone()

    def _momentum(self, like, inverse_mass, generator):
        noise = torch.randn(like.shape, dtype=like.dtype, device=like.device, generator=generator)
        return noise / inverse_mass.sqrt()

    def _find_step_size(self, position, log_prob, grad, inverse_mass, generator, max_tries: int = 60):
        """Hoffman & Gelman (2014), Algorithm 4, per chain: double or halve a one-step
        trajectory's step size until its acceptance probability crosses 0.5."""
        step = torch.ones_like(log_prob)
        direction = None
        done = torch.zeros_like(log_prob, dtype=torch.bool)
        for _ in range(max_tries):
            momentum = self._momentum(position, inverse_mass, generator)
            start = hamiltonian(log_prob, momentum, inverse_mass)
            end = self._trajectory(position, momentum, step, 1, inverse_mass, log_prob, grad)
            delta = start - hamiltonian(end.log_prob, end.momentum, inverse_mass)
            delta = torch.where(end.finite & torch.isfinite(delta), delta, torch.full_like(delta, -math.inf))
            above = delta > math.log(0.5)
            if direction is None:
                direction = torch.where(above, 2.0, 0.5).to(step.dtype)
            done = done | (above != (direction > 1))
            if done.all():
                break
            step = torch.where(done, step, step * direction)
        return step

    # ---------------------------------------------------------------- sample
    def sample(self, state: HMCState, generator: torch.Generator) -> tuple[HMCState, Transition]:
        """One transition of every chain; adapts while ``state.in_warmup``. Updates ``state``
        in place (and returns it) with the transition's per-chain record."""
        x, lp, grad = state.position, state.log_prob, state.grad
        step = state.step_size
        if self.step_size_jitter > 0:
            u = torch.rand(step.shape, dtype=step.dtype, device=step.device, generator=generator)
            step = step * (1.0 + self.step_size_jitter * (2.0 * u - 1.0))
        momentum = self._momentum(x, state.inverse_mass, generator)
        log_u = torch.log(torch.rand(lp.shape, dtype=lp.dtype, device=lp.device, generator=generator))
        start = hamiltonian(lp, momentum, state.inverse_mass)
        end = self._trajectory(x, momentum, step, self.n_steps, state.inverse_mass, lp, grad)
        energy_error = hamiltonian(end.log_prob, end.momentum, state.inverse_mass) - start
        diverged = ~end.finite | ~torch.isfinite(energy_error) | (energy_error > self.max_energy_error)
        energy_error = torch.where(diverged, torch.full_like(energy_error, math.inf), energy_error)
        accept_prob = torch.exp(-energy_error).clamp(max=1.0)
        accepted = ~diverged & (log_u < -energy_error)
        state.position = torch.where(accepted.unsqueeze(-1), end.position, x)
        state.log_prob = torch.where(accepted, end.log_prob, lp)
        state.grad = torch.where(accepted.unsqueeze(-1), end.grad, grad)
        record = Transition(accept_prob, accepted, diverged, energy_error, step)
        if state.in_warmup:
            state.warmup_divergences = state.warmup_divergences + diverged.long()
            self._adapt(state, accept_prob)
        else:
            state.accepted = state.accepted + accepted.long()
            state.divergences = state.divergences + diverged.long()
        state.iteration += 1
        state.rng_state = generator.get_state()
        return state, record

    def _adapt(self, state: HMCState, accept_prob: torch.Tensor) -> None:
        i = state.iteration  # 0-based index of the transition just made
        if self.adapt_step_size == "dual_averaging":
            state.step_size = state.dual.update(accept_prob, self.target_accept)
        elif self.adapt_step_size == "band":
            state.step_size, state.accept_avg = band_update(state.step_size, state.accept_avg, accept_prob,
                                                            self.accept_band)
        if self.adapt_mass:
            first, ends = mass_windows(state.warmup)
            if first <= i < (ends[-1] if ends else first):
                state.welford.update(state.position)
            if i + 1 in ends:
                state.inverse_mass = state.welford.regularized_variance()
                state.welford = Welford.start(state.position)
                if state.dual is not None:  # restart the step size around the current one
                    state.dual = DualAveraging.start(state.step_size)
        if i + 1 == state.warmup:
            if state.dual is not None:
                state.step_size = state.dual.final_step_size
            self._check_step_size(state)

    def _check_step_size(self, state: HMCState) -> None:
        small = (state.step_size < self.min_step_size) | ~torch.isfinite(state.step_size)
        if small.any():
            warnings.warn(
                f"the step size collapsed to {float(state.step_size.min()):.3g} in chains "
                f"{small.nonzero().flatten().tolist()[:10]} during warm-up (warm-up divergences: "
                f"{state.warmup_divergences.tolist()}): {COLLAPSE_ADVICE}",
                SamplerWarning,
                stacklevel=4,
            )

    # ------------------------------------------------------------ diagnostics
    def diagnostics(self, state: HMCState) -> dict:
        """Adaptation and counts so far: step sizes, mass-matrix range, acceptance and
        divergences after warm-up, warm-up divergences."""
        drawn = max(state.iteration - state.warmup, 0)
        return {
            "iteration": state.iteration,
            "warmup": state.warmup,
            "step_size": state.step_size.tolist(),
            "inverse_mass_range": [float(state.inverse_mass.min()), float(state.inverse_mass.max())],
            "accept_rate": (state.accepted.double() / drawn).tolist() if drawn else None,
            "divergences": state.divergences.tolist(),
            "warmup_divergences": state.warmup_divergences.tolist(),
        }


# ------------------------------------------------------------------ driver
@dataclass
class HMCResult:
    """Draws kept after warm-up and how they were obtained.

    ``samples (C, S, d)``, ``log_prob (C, S)``, ``accept_prob (C, S)`` and ``diverged (C, S)``
    for the draws of this call; ``state`` resumes the run; ``seconds`` is this call's wall time
    (warm-up included).
    """

    samples: torch.Tensor
    log_prob: torch.Tensor
    accept_prob: torch.Tensor
    diverged: torch.Tensor
    state: HMCState
    seconds: float
    kernel_diagnostics: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """``acceptance``, ``divergences``, ``ess_min``, ``ess_median``, ``rhat_max``, ``seconds``,
        ``ess_per_second`` (see :func:`torch_gpdm.mcmc.diagnostics.summarize`)."""
        report = diagnostics.summarize(self.samples, accept_prob=self.accept_prob, divergences=self.diverged,
                                       seconds=self.seconds)
        report["warmup_divergences"] = int(self.state.warmup_divergences.sum())
        report["step_size"] = [float(s) for s in self.state.step_size]
        return report


def run_transitions(kernel: HMC, state: HMCState, transitions: int, *, generator=None, thin: int = 1,
                    progress: bool = False):
    """Run exactly ``transitions`` transitions from ``state`` (which is updated in place);
    returns ``(state, draws)`` with the post-warm-up draws kept every ``thin``-th sampling
    transition: a dict of lists ``position``, ``log_prob``, ``accept_prob``, ``diverged``.

    The generator's state is set from ``state.rng_state`` first, so the continuation is exact.
    """
    generator = generator if generator is not None else torch.Generator(device=state.position.device)
    if state.rng_state is not None:
        generator.set_state(state.rng_state)
    draws = {"position": [], "log_prob": [], "accept_prob": [], "diverged": []}
    for _ in tqdm(range(transitions), desc="HMC", disable=not progress, leave=False):
        sampling = not state.in_warmup
        state, record = kernel.sample(state, generator)
        if sampling and (state.iteration - state.warmup - 1) % thin == 0:
            draws["position"].append(state.position)
            draws["log_prob"].append(state.log_prob)
            draws["accept_prob"].append(record.accept_prob)
            draws["diverged"].append(record.diverged)
    return state, draws


def _stack(values: list[torch.Tensor], like: torch.Tensor, dtype=None) -> torch.Tensor:
    if not values:
        return torch.empty(like.shape[0], 0, *like.shape[1:], dtype=dtype or like.dtype, device=like.device)
    return torch.stack(values, dim=1)


def run_hmc(
    log_prob: LogProb | HMC,
    initial: torch.Tensor | None = None,
    *,
    samples: int,
    warmup: int = 500,
    thin: int = 1,
    generator: torch.Generator | None = None,
    state: HMCState | None = None,
    progress: bool = False,
    **kernel_options,
) -> HMCResult:
    """Draw ``samples`` draws per chain with HMC after ``warmup`` adapting transitions.

    Args:
        log_prob: ``x (C, d) -> (C,)`` (a kernel is built with ``kernel_options``, see
            :class:`HMC`) or a ready :class:`HMC` kernel.
        initial: starting positions ``(C, d)``, one row per chain (ignored when resuming).
        samples: draws to keep per chain in this call (each ``thin`` transitions apart).
        warmup: adapting transitions at the start of a fresh run (the count is kept in the
            state: a resumed run finishes any warm-up left, then samples).
        generator: source of all randomness (default a fresh unseeded one); a resumed run
            sets its state from ``state.rng_state``.
        state: a previous result's ``state`` (or ``HMCState.from_state_dict``) to continue.
        progress: show a tqdm progress bar.

    Returns:
        :class:`HMCResult`. ``run_hmc(f, x0, samples=a+b, ...)`` gives the same draws as
        ``r = run_hmc(f, x0, samples=a, ...)`` followed by ``run_hmc(f, state=r.state, samples=b)``.
    """
    kernel = log_prob if isinstance(log_prob, HMC) else HMC(log_prob, **kernel_options)
    if isinstance(log_prob, HMC) and kernel_options:
        raise TypeError(f"options {sorted(kernel_options)} go to HMC(...) when a kernel is passed")
    if isinstance(samples, bool) or int(samples) != samples or samples < 0:
        raise ValueError(f"samples must be a non-negative integer, got {samples!r}")
    if isinstance(thin, bool) or int(thin) != thin or thin < 1:
        raise ValueError(f"thin must be a positive integer, got {thin!r}")
    begin = time.perf_counter()
    if state is None:
        if initial is None:
            raise ValueError("give initial positions (C, d), or a state to resume")
        if generator is None:
            generator = torch.Generator(device=initial.device)
            generator.seed()
        state = kernel.setup(initial, warmup=warmup, generator=generator)
    remaining_warmup = max(state.warmup - state.iteration, 0)
    state, draws = run_transitions(kernel, state, remaining_warmup + int(samples) * int(thin),
                                   generator=generator, thin=int(thin), progress=progress)
    seconds = time.perf_counter() - begin
    result = HMCResult(
        samples=_stack(draws["position"], state.position),
        log_prob=_stack(draws["log_prob"], state.log_prob),
        accept_prob=_stack(draws["accept_prob"], state.log_prob),
        diverged=_stack(draws["diverged"], state.divergences, dtype=torch.bool),
        state=state,
        seconds=seconds,
        kernel_diagnostics=kernel.diagnostics(state),
    )
    _warn_if_struggling(result)
    log.info("HMC: %d chains x %d draws in %.2f s, acceptance %.3f, %d divergences",
             state.chains, result.samples.shape[1], seconds,
             float(result.accept_prob.mean()) if result.accept_prob.numel() else math.nan,
             int(result.diverged.sum()))
    return result


def _warn_if_struggling(result: HMCResult) -> None:
    if result.accept_prob.numel() == 0:
        return
    acceptance = float(result.accept_prob.mean())
    divergent = float(result.diverged.double().mean())
    if acceptance < 0.05 or divergent > 0.1:
        warnings.warn(
            f"HMC accepted {acceptance:.1%} of proposals and {divergent:.1%} diverged after warm-up: "
            f"the draws are unreliable; {COLLAPSE_ADVICE}",
            SamplerWarning,
            stacklevel=3,
        )
