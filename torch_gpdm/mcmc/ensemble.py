"""An emcee-backed affine-invariant ensemble sampler on the same log-density interface as HMC.

The target is ``log_prob(x (W, d)) -> (W,)``, the batched torch function :func:`~torch_gpdm.mcmc.hmc.run_hmc`
takes: here W walkers are evaluated in one call (emcee's ``vectorize=True``) without gradients.
emcee suits low-dimensional targets (the hyperparameters of a trained model) and is the second,
gradient-free tool that the HMC sampler is checked against (:func:`agreement`).

Randomness: emcee draws from a numpy ``RandomState``; it is seeded from the ``torch.Generator``
given, and its full state travels in :class:`EnsembleState`, so a resumed run equals an
uninterrupted one. A log-density that is NaN or infinite rejects that proposal (counted), and
never reaches emcee, which would stop on a NaN.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import emcee
import numpy as np
import torch

from . import diagnostics
from .hmc import LogProb

log = logging.getLogger(__name__)

STATE_FORMAT = "torch-gpdm/ensemble-state"
STATE_VERSION = 1


@dataclass
class EnsembleState:
    """Walker positions ``(W, d)``, their log-densities ``(W,)``, emcee's RNG state, and how far
    the run is (``iteration`` steps done, the first ``burn`` of them discarded)."""

    position: torch.Tensor
    log_prob: torch.Tensor
    random_state: tuple
    burn: int
    iteration: int = 0

    def state_dict(self) -> dict:
        """Plain tensors and numbers (loadable with ``torch.load(..., weights_only=True)``)."""
        name, keys, pos, has_gauss, cached = self.random_state
        return {"format": STATE_FORMAT, "version": STATE_VERSION, "position": self.position,
                "log_prob": self.log_prob, "rng_keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                "rng_pos": int(pos), "rng_has_gauss": int(has_gauss), "rng_cached": float(cached),
                "rng_name": str(name), "burn": self.burn, "iteration": self.iteration}

    @classmethod
    def from_state_dict(cls, payload: dict) -> EnsembleState:
        if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
            raise ValueError("not an ensemble state saved by EnsembleState.state_dict()")
        if payload.get("version") != STATE_VERSION:
            raise ValueError(f"ensemble state version {payload.get('version')!r}; this torch-gpdm reads {STATE_VERSION}")
        keys = payload["rng_keys"].numpy().astype(np.uint32)
        random_state = (payload["rng_name"], keys, payload["rng_pos"], payload["rng_has_gauss"], payload["rng_cached"])
        return cls(payload["position"], payload["log_prob"], random_state, payload["burn"], payload["iteration"])


@dataclass
class EnsembleResult:
    """Draws kept after burn-in: ``samples (W, S, d)`` and ``log_prob (W, S)`` (walkers play the
    part of chains), ``acceptance (W,)`` per walker over this call, ``rejected_nonfinite`` the
    proposals rejected because the log-density was NaN/inf, ``state`` to resume, ``seconds``
    this call's wall time (burn-in included)."""

    samples: torch.Tensor
    log_prob: torch.Tensor
    acceptance: torch.Tensor
    rejected_nonfinite: int
    state: EnsembleState
    seconds: float

    def autocorr_time(self) -> np.ndarray:
        """emcee's integrated autocorrelation time per dimension ``(d,)`` (averaged over walkers;
        no error when the chain is short, so check ``draws / tau`` yourself)."""
        chain = self.samples.detach().cpu().numpy().transpose(1, 0, 2)  # (S, W, d), emcee's layout
        return emcee.autocorr.integrated_time(chain, quiet=True, tol=0)

    def summary(self) -> dict:
        """``acceptance``, ``ess_min``, ``ess_median``, ``rhat_max`` (walkers taken as chains),
        ``seconds``, ``ess_per_second``, and ``emcee_ess_min`` (walkers x draws / emcee's tau)."""
        report = diagnostics.summarize(self.samples, seconds=self.seconds)
        report["acceptance"] = float(self.acceptance.mean())
        report["rejected_nonfinite"] = int(self.rejected_nonfinite)
        tau = self.autocorr_time()
        report["emcee_ess_min"] = float(self.samples.shape[0] * self.samples.shape[1] / np.max(tau))
        return report


class _NumpyTarget:
    """emcee's view of a torch log-density: ``(W, d)`` numpy in, ``(W,)`` numpy out, NaN/inf -> -inf."""

    def __init__(self, log_prob: LogProb, dtype: torch.dtype, device: torch.device):
        self.log_prob, self.dtype, self.device = log_prob, dtype, device
        self.nonfinite = 0

    def __call__(self, coords: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.ascontiguousarray(coords), dtype=self.dtype, device=self.device)
        with torch.no_grad():
            value = self.log_prob(x)
        if not isinstance(value, torch.Tensor) or value.shape != x.shape[:1]:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"log_prob must map (W, d) = {tuple(x.shape)} to a (W,) tensor, got {shape}")
        value = value.detach().to(torch.float64).cpu().numpy()
        bad = ~np.isfinite(value)
        # +inf is as invalid as NaN: an improper density would otherwise capture every walker.
        self.nonfinite += int(bad.sum())
        return np.where(bad, -np.inf, value)


def _check_initial(initial) -> torch.Tensor:
    if not isinstance(initial, torch.Tensor) or not initial.is_floating_point():
        raise TypeError("initial must be a floating-point torch tensor (W, d), one row per walker")
    if initial.ndim != 2:
        raise ValueError(f"initial must have shape (W, d) (walkers, dimensions), got {tuple(initial.shape)}")
    walkers, dim = initial.shape
    if walkers < 2 * dim or walkers % 2:
        raise ValueError(f"emcee needs an even number of walkers, at least 2 d = {2 * dim}; got {walkers}")
    if not torch.isfinite(initial).all():
        raise ValueError("initial walker positions contain NaN or inf")
    return initial.detach()


def _count(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def run_emcee(
    log_prob: LogProb,
    initial: torch.Tensor | None = None,
    *,
    steps: int,
    burn: int = 0,
    thin: int = 1,
    generator: torch.Generator | None = None,
    state: EnsembleState | None = None,
    moves=None,
    progress: bool = False,
) -> EnsembleResult:
    """Sample ``log_prob`` with emcee's ensemble sampler.

    Args:
        log_prob: ``x (W, d) -> (W,)`` log-density (up to a constant), evaluated without gradients.
        initial: starting walker positions ``(W, d)``, an even W >= 2 d, spread out (a tight
            ball around a mode is the usual start); ignored when resuming.
        steps: draws kept per walker in this call (each ``thin`` ensemble steps apart).
        burn: ensemble steps discarded at the start of a fresh run.
        generator: seeds emcee's numpy RNG (default a fresh unseeded one).
        state: a previous result's ``state`` to continue.
        moves: emcee moves (default its stretch move).
        progress: show emcee's tqdm progress bar.

    Returns:
        :class:`EnsembleResult`.
    """
    steps, burn, thin = _count(steps, "steps"), _count(burn, "burn"), _count(thin, "thin")
    if thin < 1:
        raise ValueError("thin must be >= 1")
    begin = time.perf_counter()
    if state is None:
        initial = _check_initial(initial)
        if generator is None:
            generator = torch.Generator()
            generator.seed()
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator, device=generator.device))
        random_state = np.random.RandomState(seed).get_state()
        target = _NumpyTarget(log_prob, initial.dtype, initial.device)
        start_lp = torch.as_tensor(target(initial.cpu().numpy()))
        if not torch.isfinite(start_lp).all():
            bad = (~torch.isfinite(start_lp)).nonzero().flatten().tolist()
            raise ValueError(f"the log-density is not finite at the initial position of walkers {bad[:10]}: "
                             "start every walker where the density is positive")
        state = EnsembleState(initial.clone(), start_lp, random_state, burn)
    position = state.position
    target = _NumpyTarget(log_prob, position.dtype, position.device)
    walkers, dim = position.shape
    sampler = emcee.EnsembleSampler(walkers, dim, target, vectorize=True, moves=moves)
    start = emcee.State(position.cpu().numpy(), log_prob=state.log_prob.cpu().numpy(), random_state=state.random_state)
    remaining_burn = max(state.burn - state.iteration, 0)
    total = remaining_burn + steps * thin
    if total:
        last = sampler.run_mcmc(start, total, progress=progress, skip_initial_state_check=True)
        chain = sampler.get_chain(discard=remaining_burn, thin=thin)  # (S, W, d)
        chain_lp = sampler.get_log_prob(discard=remaining_burn, thin=thin)  # (S, W)
        acceptance = torch.as_tensor(sampler.acceptance_fraction)
        new_state = EnsembleState(torch.as_tensor(last.coords, dtype=position.dtype, device=position.device),
                                  torch.as_tensor(last.log_prob), last.random_state, state.burn,
                                  state.iteration + total)
    else:
        chain, chain_lp = np.empty((0, walkers, dim)), np.empty((0, walkers))
        acceptance = torch.full((walkers,), math.nan, dtype=torch.float64)
        new_state = state
    samples = torch.as_tensor(chain, dtype=position.dtype, device=position.device).transpose(0, 1)
    log_probs = torch.as_tensor(chain_lp, dtype=torch.float64).transpose(0, 1)
    seconds = time.perf_counter() - begin
    if target.nonfinite:
        log.info("emcee: %d proposals had a NaN/inf log-density and were rejected", target.nonfinite)
    log.info("emcee: %d walkers x %d draws in %.2f s, acceptance %.3f", walkers, samples.shape[1], seconds,
             float(acceptance.mean()))
    return EnsembleResult(samples.contiguous(), log_probs.contiguous(), acceptance, target.nonfinite, new_state,
                          seconds)


def agreement(first: torch.Tensor, second: torch.Tensor) -> dict:
    """Do two samplers' draws ``(C, n, d)`` describe the same distribution? Per dimension:

    * ``z``: the difference of the means over its Monte Carlo standard error,
      ``(m1 - m2) / sqrt(v1 / ess1 + v2 / ess2)`` (about N(0, 1) when they agree);
    * ``sd_ratio``: the ratio of the standard deviations.

    Returns ``z`` and ``sd_ratio`` lists, ``z_max`` (largest ``|z|``) and ``sd_ratio_worst``
    (furthest from 1 on a log scale). Agreement is usually read as ``z_max < 4`` and
    ``sd_ratio`` within 20 % with a few hundred effective draws each.
    """
    stats = []
    for name, draws in (("first", first), ("second", second)):
        draws = torch.as_tensor(draws, dtype=torch.float64)
        if draws.ndim != 3:
            raise ValueError(f"{name} draws must be (chains, draws, d), got shape {tuple(draws.shape)}")
        flat = draws.reshape(-1, draws.shape[-1])
        stats.append((flat.mean(0), flat.var(0), diagnostics.effective_sample_size(draws)))
    if stats[0][0].shape != stats[1][0].shape:
        raise ValueError(f"the draws have different dimensions: {first.shape[-1]} and {second.shape[-1]}")
    (m1, v1, e1), (m2, v2, e2) = stats
    z = (m1 - m2) / torch.sqrt(v1 / e1 + v2 / e2)
    ratio = torch.sqrt(v1 / v2)
    return {"z": z.tolist(), "sd_ratio": ratio.tolist(), "z_max": float(z.abs().max()),
            "sd_ratio_worst": float(ratio[torch.argmax(torch.log(ratio).abs())])}
