"""Fitting a GPDM: L-BFGS schedules, closed-form weights, and a guard against divergence.

Two schedules, both with ``w`` set in closed form at the start of every round by default:

* ``"joint"`` (the original code's scheme): rounds of L-BFGS over the latents and the
  log-hyperparameters together;
* ``"alternating"`` (the bat-flight paper's): in each round, latents with the
  hyperparameters held fixed, then hyperparameters with the latents held fixed.

``learn_w=True`` also puts ``ln w`` in the L-BFGS block with the hyperparameters (with or without
the closed form each round: on the reference walk it reaches the original's objective at the
original's latent scale in 21-25 rounds instead of 41; not better on every data set, see the README).

Both stop after ``rounds`` rounds or when a round improves the objective by less than
``tol * (1 + |objective|)``. A log-hyperparameter on an edge of its box whose gradient points out of
the box is held there (:func:`hold_at_box`), so that the fit goes on along the others. The optimiser
is :class:`torch_gpdm.lbfgs.LBFGS` (not ``torch.optim.LBFGS``, whose first use imports
``torch._dynamo``: 1.2 s); an exact model on one
process is evaluated by the hand-written gradient of :mod:`torch_gpdm.objective`, other models by
autograd.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import torch
from tqdm.auto import tqdm

from .constraints import LOG_LOWER, LOG_UPPER
from .distributed import RankZeroScore, sync_gradients
from .dynamics import resolve_balance
from .errors import GPDMNumericalError
from .lbfgs import LBFGS
from .objective import EvaluationCache, objective_and_gradients, supports_hand_gradients

if TYPE_CHECKING:  # annotations only: the model imports this module, not the reverse
    from .model import GPDM
    from .validation import EarlyStopping

log = logging.getLogger(__name__)

SCHEDULES = ("joint", "alternating")
#: how a fit sets ``w`` (the command line's ``--weights``): ``(update_w, learn_w)`` of :func:`fit`
WEIGHT_MODES = {"closed-form": (True, False), "lbfgs": (False, True), "both": (True, True)}

#: up to this many frames a fit on the CPU runs on one intra-op thread (see :func:`fit`)
SMALL_FIT_FRAMES = 512


@contextmanager
def _intra_op_threads(count: int | None):
    """Run the block with ``torch.set_num_threads(count)`` (``None``: unchanged), then restore."""
    previous = torch.get_num_threads()
    if count is not None and count != previous:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


def weight_options(mode: str) -> dict[str, bool]:
    """:func:`fit`'s ``update_w`` and ``learn_w`` for one of ``WEIGHT_MODES``."""
    if mode not in WEIGHT_MODES:
        raise ValueError(f"weights must be one of {tuple(WEIGHT_MODES)}, got {mode!r}")
    update_w, learn_w = WEIGHT_MODES[mode]
    return {"update_w": update_w, "learn_w": learn_w}


def _fit_threads(model: GPDM, threads: int | str | None) -> int | None:
    if threads == "auto":
        small = model.n_frames <= SMALL_FIT_FRAMES and model.X.device.type == "cpu"
        return 1 if small else None
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be 'auto', None or a positive integer, got {threads!r}")
    return threads


@dataclass
class FitHistory:
    """What a fit did: the objective after each round (``objective[0]`` is the start)."""

    schedule: str
    balance: float
    #: how w was fitted: "closed-form" (each round), "lbfgs", "both" or "fixed"
    weights: str = "closed-form"
    objective: list[float] = field(default_factory=list)
    evaluations: int = 0
    rounds: int = 0
    failed_evaluations: int = 0
    converged: bool = False
    seconds: float = 0.0
    #: early stopping (``fit(..., early_stopping=)``): ``(round, score)`` of each check, the round whose
    #: parameters the fit kept, and whether it stopped before its rounds ran out
    validation: list[tuple[int, float]] = field(default_factory=list)
    best_round: int | None = None
    stopped_early: bool = False

    @property
    def final_objective(self) -> float:
        """The objective of the parameters the fit left (early stopping: the best check's round)."""
        return self.objective[self.best_round if self.best_round is not None else -1]

    def as_dict(self) -> dict:
        return {
            "schedule": self.schedule,
            "balance": self.balance,
            "weights": self.weights,
            "final_objective": self.final_objective,
            "initial_objective": self.objective[0],
            "rounds": self.rounds,
            "iterations": self.evaluations,
            "failed_evaluations": self.failed_evaluations,
            "converged": self.converged,
            "seconds": self.seconds,
            "objective_history": self.objective,
            **({"validation": [list(check) for check in self.validation], "best_round": self.best_round,
                "stopped_early": self.stopped_early} if self.validation else {}),
        }


class FitResult(NamedTuple):
    model: GPDM
    history: FitHistory


class _Objective:
    """The closure L-BFGS calls: objective and gradient on the given parameters.

    A kernel that cannot be factored or a non-finite value at a trial point becomes a large
    finite penalty with zero gradient, so the line search backs off instead of stepping into NaN.
    """

    def __init__(self, model: GPDM, params: list[torch.nn.Parameter], balance: float, history: FitHistory):
        self.model, self.params, self.balance, self.history = model, params, balance, history
        self.best = math.inf
        # An exact model on one process takes the hand-written gradient (torch_gpdm.objective):
        # the same values, without autograd's per-operation cost that dominates small fits.
        names = {id(p): name for name, p in model.named_parameters()}
        self.by_hand = [names[id(p)] for p in params] if supports_hand_gradients(model) else None
        self.boxed = [p for p in params if names[id(p)].endswith("kernel.log_params")]
        self.cache = EvaluationCache()

    def _evaluate(self) -> float:
        if self.by_hand is not None:
            value, grads = objective_and_gradients(self.model, self.balance, boxed_priors=True,
                                                   weights_gradient="log_w" in self.by_hand, cache=self.cache)
            for p, name in zip(self.params, self.by_hand):
                p.grad = grads[name]
            return float(value)
        value = self.model.neg_log_posterior(self.balance, boxed_priors=True)
        if torch.isfinite(value):  # the same value on every rank of a data-parallel fit
            value.backward()
            if getattr(self.model, "shard", None) is not None:
                sync_gradients(self.params)
        return float(value.detach())

    def __call__(self) -> float:
        for p in self.params:
            p.grad = None
        self.history.evaluations += 1
        try:
            value = self._evaluate()
            # A sum is finite only where every entry is (one that overflows is rejected too): one
            # operation per gradient instead of five.
            if math.isfinite(value) and all(p.grad is None or math.isfinite(float(p.grad.sum())) for p in self.params):
                self.best = min(self.best, value)
                for p in self.boxed:
                    if p.grad is not None:
                        p.grad = hold_at_box(p.detach(), p.grad)
                return value
        except GPDMNumericalError:
            pass
        self.history.failed_evaluations += 1
        for p in self.params:
            p.grad = torch.zeros_like(p)
        anchor = self.best if math.isfinite(self.best) else 0.0
        return anchor + 1e4 * (1.0 + abs(anchor))


def hold_at_box(log_values: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``grad`` with the entries zeroed whose ``log_values`` sit on an edge of the box
    ``[ln 1e-6, ln 1e6]`` and whose descent direction ``-grad`` points out of it (active bounds).

    Outside the box the boxed objective is flat, so a step along such an entry changes nothing:
    L-BFGS would spend its line search on it, find no decrease and end the round, a stall that
    looks like convergence (a 300-frame synthetic flight "converged" in round 12 at 991.6 with
    gradient entries of 700, its dynamics noise precision on the upper edge; with the entry held,
    its 6 fit paths end at -64 to -74).
    """
    held = [(v >= LOG_UPPER and g < 0) or (v <= LOG_LOWER and g > 0) for v, g in zip(log_values.tolist(),
                                                                                    grad.tolist())]
    if not any(held):
        return grad  # the usual case: no copy
    return grad.masked_fill(torch.tensor(held, device=grad.device), 0.0)


def _lbfgs(params, iterations: int) -> LBFGS:
    return LBFGS(params, max_iter=iterations, history_size=20, tolerance_grad=1e-9, tolerance_change=1e-12)


def _snapshot(model: GPDM) -> dict[str, torch.Tensor]:
    return {name: p.detach().clone() for name, p in model.named_parameters()}


def _objective_or_nan(model: GPDM, balance: float) -> float:
    try:
        with torch.no_grad():
            return float(model.neg_log_posterior(balance))
    except GPDMNumericalError:
        return math.nan


def _round_objective(model: GPDM, balance: float, last: LBFGS, clean: bool) -> float:
    """The objective after a round. The last optimiser's value is it when the round rejected no
    evaluation (a penalty could be that value): the closure's boxed objective at the point the
    parameters were left at, where the clamp and the box, flat outside, change nothing, and inside
    the box the boxed objective is the objective. Saves an evaluation per round."""
    if clean and last.value is not None and math.isfinite(last.value):
        return last.value
    return _objective_or_nan(model, balance)


def _restore(model: GPDM, snapshot: dict[str, torch.Tensor]) -> None:
    model.load_state_dict({**model.state_dict(), **snapshot})


def _keep_best(model: GPDM, early_stopping: EarlyStopping, history: FitHistory,
               best: dict[str, torch.Tensor] | None) -> None:
    """After the rounds: check the last round if no check saw it, put the best check's parameters
    (``best``, the snapshot of that round) back, and record the checks in ``history``."""
    if not early_stopping.checks or early_stopping.checks[-1][0] != history.rounds:
        early_stopping.after_round(history.rounds, model, last=True)
    if best is not None and early_stopping.best_round != history.rounds:
        _restore(model, best)
    history.validation, history.best_round = list(early_stopping.checks), early_stopping.best_round
    if history.best_round is None:  # the fit may have stopped on failed checks alone: say so
        log.warning("early stopping: every held-out check failed (rounds %s; e.g. a rollout that diverged), so "
                    "the model is left at its last round, %d, unvalidated", [r for r, _ in early_stopping.checks],
                    history.rounds)
        return
    log.info("early stopping: kept round %s of %d (held-out score %.6g; checks %s)", history.best_round,
             history.rounds, early_stopping.best_score, ", ".join(f"{r}: {v:.4g}" for r, v in early_stopping.checks))


def _all_finite(model: GPDM) -> bool:
    return all(torch.isfinite(p).all() for p in model.parameters())


def fit(
    model: GPDM,
    *,
    schedule: str = "joint",
    balance=1.0,
    rounds: int = 100,
    iterations: int = 10,
    tol: float = 1e-9,
    update_w: bool = True,
    learn_w: bool = False,
    progress: bool = False,
    callback=None,
    threads: int | str | None = "auto",
    early_stopping: EarlyStopping | None = None,
) -> FitResult:
    """Fit ``model`` in place by maximising the GPDM posterior.

    Args:
        schedule: ``"joint"`` or ``"alternating"`` (see the module docstring).
        balance: ``1.0`` (GPDM), ``"auto"`` (B-GPDM, ``D/q``) or any positive float.
        rounds: at most this many rounds; ``iterations``: L-BFGS iterations per block and round.
        tol: stop when a round improves the objective by less than ``tol * (1 + |f|)``.
        update_w: set ``w`` in closed form at the start of each round (the original's scheme).
        learn_w: also optimise ``ln w`` by L-BFGS, with the hyperparameters (exact and sparse models
            on one process; a data-parallel fit sets ``w`` in closed form only).
        progress: show a progress bar over rounds.
        callback: called as ``callback(round, objective)`` after each round.
        early_stopping: a :class:`~torch_gpdm.validation.EarlyStopping` that scores the model on
            held-out data every few rounds, stops the fit when it stops improving and leaves the
            model at its best check (its time counts in the fit's); its checks start afresh. In a
            data-parallel fit rank 0 scores and every rank stops at and keeps the same round
            (:class:`~torch_gpdm.distributed.RankZeroScore`).
        threads: torch intra-op threads during the fit, restored afterwards. ``"auto"``: one
            thread for CPU models of at most ``SMALL_FIT_FRAMES`` frames, whose kernel matrices
            are too small to split (waking OpenMP threads for a 130 x 130 Cholesky cost more than
            it saved: 2-4x slower on a busy 2-core machine), else unchanged; ``None``: unchanged.

    Returns:
        ``FitResult(model, history)``; ``history.objective`` holds the objective at the start
        and after each round.

    Raises:
        GPDMNumericalError: the parameters became non-finite; the model is restored to its last
            finite state first, and the message says what to try.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if rounds < 1 or iterations < 1:
        raise ValueError(f"rounds and iterations must be >= 1, got {rounds} and {iterations}")
    if learn_w and getattr(model, "shard", None) is not None:
        raise ValueError("learn_w is for fits on one process: a data-parallel fit sets w in closed form only")
    lam = resolve_balance(balance, model.data_dim, model.latent_dim)
    shard = getattr(model, "shard", None)
    across_ranks = early_stopping is not None and shard is not None and shard.world > 1
    if across_ranks:  # every rank holds the whole model: rank 0 scores it, every rank gets the score
        user_score, early_stopping.score = early_stopping.score, RankZeroScore(early_stopping.score, shard)
    try:
        with _intra_op_threads(_fit_threads(model, threads)):
            return _fit(model, schedule, lam, rounds, iterations, tol, update_w, learn_w, progress, callback,
                        early_stopping)
    finally:
        if across_ranks:
            early_stopping.score = user_score


def _fit(model: GPDM, schedule: str, lam: float, rounds: int, iterations: int, tol: float, update_w: bool,
         learn_w: bool, progress: bool, callback, early_stopping: EarlyStopping | None) -> FitResult:
    weights = next((mode for mode, flags in WEIGHT_MODES.items() if flags == (update_w, learn_w)), "fixed")
    history = FitHistory(schedule=schedule, balance=lam, weights=weights)
    if early_stopping is not None:
        early_stopping.reset(model)
    start = time.perf_counter()
    latents, hypers = [model.X], model.hyperparameters() + ([model.log_w] if learn_w else [])
    blocks = [latents + hypers] if schedule == "joint" else [latents, hypers]
    # Only the optimised tensors get gradients: w, unless learned, is set in closed form or held.
    model.log_w.requires_grad_(learn_w)
    closures = [_Objective(model, block, lam, history) for block in blocks]
    optimisers = [_lbfgs(block, iterations) for block in blocks]

    with torch.no_grad():
        if update_w:
            model.update_w()
        current = float(model.neg_log_posterior(lam))
    if not math.isfinite(current):
        raise GPDMNumericalError(
            f"the objective is {current} at the initial parameters: check the data for huge values "
            "and try standardising it or fewer latent dimensions"
        )
    history.objective.append(current)
    good = _snapshot(model)
    best = None  # early stopping: the snapshot of the best check's round
    bar = tqdm(range(rounds), desc=f"GPDM fit ({schedule})", disable=not progress, leave=False)
    try:
        for round_index in bar:
            if update_w and round_index > 0:
                model.update_w()
            failures_before = history.failed_evaluations
            for optimiser, closure in zip(optimisers, closures):
                optimiser.step(closure)
                # The boxed objective is flat outside [1e-6, 1e6]: clamping changes nothing.
                model.obs_kernel.project_to_box()
                model.dyn_kernel.project_to_box()
            previous, current = current, _round_objective(model, lam, optimisers[-1],
                                                          history.failed_evaluations == failures_before)
            if not (_all_finite(model) and math.isfinite(current)):
                _restore(model, good)
                raise GPDMNumericalError(
                    f"the fit diverged in round {round_index + 1} (non-finite parameters or objective); the "
                    "model was restored to its last finite state. Try balance='auto', fewer latent "
                    "dimensions, standardised data, or fewer iterations per round."
                )
            history.objective.append(current)
            history.rounds = round_index + 1
            good = _snapshot(model)
            bar.set_postfix(objective=f"{current:.6g}")
            if callback is not None:
                callback(round_index, current)
            if abs(previous - current) < tol * (1.0 + abs(current)):
                history.converged = True
                break
            if early_stopping is not None:
                stop = early_stopping.after_round(history.rounds, model, last=history.rounds == rounds)
                if early_stopping.best_round == history.rounds:
                    best = good
                if stop:
                    history.stopped_early = True
                    break
        if early_stopping is not None:
            _keep_best(model, early_stopping, history, best)
    finally:
        bar.close()
        model.log_w.requires_grad_(True)
    history.seconds = time.perf_counter() - start
    log.info(
        "GPDM fit (%s): objective %.6f -> %.6f in %d rounds, %d evaluations, %.2f s",
        schedule, history.objective[0], history.final_objective, history.rounds, history.evaluations, history.seconds,
    )
    if history.failed_evaluations:
        log.warning(
            "%d objective evaluations hit a non-factorable kernel or a non-finite value and were rejected",
            history.failed_evaluations,
        )
    return FitResult(model, history)
