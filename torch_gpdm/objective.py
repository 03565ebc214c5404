"""The exact GPDM objective with its gradient written by hand, for a fit's closure.

:meth:`GPDM.neg_log_posterior` builds the objective from about ninety small tensor operations and
lets autograd walk them back. At the sizes of a single trial (N ~ 100-500 frames) that bookkeeping,
not the two Cholesky factorisations, is most of an evaluation's cost (3.3 ms at N = 130, of which
the linear algebra is about 0.9 ms). :func:`objective_and_gradients` computes the same value
(``docs/gpdm-objective.md``, every term) and its gradient in one pass with no graph: the two GP data
terms through :func:`~torch_gpdm.gram.gp_data_term_and_gradients`, the dynamics pairs' gradient
scattered back onto the latents, and the priors and hyperparameter chain rule in closed form.
An :class:`EvaluationCache` lets a fit's evaluation that follows a change of ``w`` alone reuse the
last evaluation's factorisations.

Exact models on one process only (sparse and data-parallel fits keep autograd).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from .constraints import LOG_LOWER, LOG_UPPER, LOWER, UPPER
from .dynamics import resolve_balance
from .gram import FactoredGram, gp_data_term_and_gradients

if TYPE_CHECKING:  # annotations only: the model imports this module, not the reverse
    from .model import GPDM

__all__ = ["LOG_2PI", "W_PRIOR_VARIANCE", "EvaluationCache", "objective_and_gradients", "supports_hand_gradients"]

#: variance ``kappa^2`` of the original's Gaussian prior on each weight ``w_d``
W_PRIOR_VARIANCE = 1e6
LOG_2PI = math.log(2.0 * math.pi)


def supports_hand_gradients(model: GPDM) -> bool:
    """Whether :func:`objective_and_gradients` covers ``model``: exact, on one process, and with the
    objective :class:`~torch_gpdm.GPDM` defines (not replaced on the instance or in a subclass)."""
    own_objective = all(name not in vars(model) and getattr(type(model), name).__qualname__ == f"GPDM.{name}"
                        for name in ("neg_log_posterior", "log_posterior_terms"))
    return own_objective and model.Z_obs is None and model.Z_dyn is None and getattr(model, "shard", None) is None


class EvaluationCache:
    """What one fit's next evaluation can reuse from its last: the observation kernel's factored Gram
    matrix and the whole dynamics term, which depend only on the latents and the kernel parameters.

    Each round of a fit sets ``w`` in closed form and then evaluates where the round before stopped:
    that evaluation differs from the last one only in ``w``, and with this cache costs the
    observation term's solve and products instead of two factorisations and inversions. The numbers
    are the same. Use one cache per fit (the model's structure and data must stay as they are)."""

    def __init__(self):
        self.latents: torch.Tensor | None = None  # a copy of the last evaluation's X (N, q)
        self.obs_params: list[float] | None = None
        self.obs: FactoredGram | None = None
        self.dyn_key: tuple | None = None  # (log_params, balance, boxed)
        self.dyn: tuple | None = None  # _kernel_term's value and gradients for the dynamics kernel


def _kernel_term(kernel, log_params: list[float], inputs, targets, weight: float, boxed: bool, what: str,
                 factored: FactoredGram | None = None):
    """A kernel's data term, its gradients for the inputs and the targets, the gradient of ``weight``
    times the data term plus ``sum ln theta`` (the negated 1/theta prior) for ``log_params``, that
    sum, and the :class:`~torch_gpdm.gram.FactoredGram` (``factored``: the one to reuse).

    The hyperparameters are a handful of scalars: their chain rule runs on Python floats, so that it
    costs no tensor operations (the values equal :func:`~torch_gpdm.constraints.positive`'s)."""
    raw = [math.exp(v) if v < 700.0 else math.inf for v in log_params]  # exp overflows to inf, as torch's
    parts = dict(zip(kernel.names, (min(max(v, LOWER), UPPER) for v in raw)))
    value, (grad_inputs, *grad_parts), grad_targets, factored = gp_data_term_and_gradients(
        inputs, targets, lin=parts.get("lin"), gamma=parts.get("gamma"), amp=parts.get("amp"),
        noise=1.0 / parts["beta"], what=what, factored=factored)
    grad_lin, grad_gamma, grad_amp, grad_noise = (None if g is None else float(g) for g in grad_parts)
    by_name = {"lin": grad_lin, "gamma": grad_gamma, "amp": grad_amp, "beta": -grad_noise / parts["beta"] ** 2}
    free = getattr(kernel, "free_mask", None)
    free = [True] * len(log_params) if free is None else [bool(f) for f in free.tolist()]
    grad_log = []
    for name, log_value, value_raw, is_free in zip(kernel.names, log_params, raw, free):
        inside = LOWER <= value_raw <= UPPER  # the clamp passes the gradient (torch's clamp: inclusive)
        prior_slope = 1.0 if not boxed or LOG_LOWER <= log_value <= LOG_UPPER else 0.0
        grad_log.append((weight * by_name[name] * value_raw * inside + prior_slope) if is_free else 0.0)
    neg_log_prior = sum(min(max(v, LOG_LOWER), LOG_UPPER) if boxed else v for v in log_params)
    return value, grad_inputs, grad_targets, grad_log, neg_log_prior, factored


@torch.no_grad()
def objective_and_gradients(model: GPDM, balance=1.0, *, boxed_priors: bool = False, weights_gradient: bool = False,
                            cache: EvaluationCache | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``model.neg_log_posterior(balance, boxed_priors=...)`` and its gradients, without autograd.

    Args:
        model: an exact GPDM on one process (:func:`supports_hand_gradients`).
        balance, boxed_priors: as for :meth:`GPDM.log_posterior_terms`.
        weights_gradient: also the gradient for ``log_w`` (a fit that sets ``w`` in closed form
            does not need it).
        cache: an :class:`EvaluationCache` that this evaluation reuses from and updates.

    Returns:
        ``(objective, grads)``: the scalar objective and a dict from parameter name (``"X"``,
        ``"obs_kernel.log_params"``, ``"dyn_kernel.log_params"``, ``"log_w"``) to its gradient,
        shaped like the parameter; fixed kernel parameters get zero, as under autograd.

    Raises:
        GPDMNumericalError: a kernel matrix cannot be factored even with jitter.
    """
    if not supports_hand_gradients(model):
        raise ValueError("hand-written gradients cover exact GPDMs on one process; use autograd otherwise")
    lam = resolve_balance(balance, model.data_dim, model.latent_dim)
    X, Y, log_w = model.X, model.Y, model.log_w
    n, d, q = model.n_frames, model.data_dim, model.latent_dim
    same_latents = cache is not None and cache.latents is not None and torch.equal(cache.latents, X)
    w = torch.exp(log_w)
    targets_y = Y * w
    obs_params = model.obs_kernel.log_params.tolist()
    reuse = cache.obs if same_latents and obs_params == cache.obs_params else None
    if cache is not None and reuse is None:
        cache.obs = None  # freed before its successor is built, so that the cache adds nothing to the peak
    data_y, grad_x, alpha_y, grad_obs, obs_neg_log_prior, factored = _kernel_term(
        model.obs_kernel, obs_params, X, targets_y, 1.0, boxed_priors, "observation kernel K_Y", reuse)
    # The scalar terms are Python floats: the same IEEE arithmetic as on float64 tensors, with no
    # operation each (at N ~ 100, a small operation costs as much as a 100-element product).
    log_lik_y = -0.5 * d * n * LOG_2PI - data_y + n * float(log_w.sum()) - obs_neg_log_prior
    log_lik_y = log_lik_y + d * math.log(2.0) - 0.5 * d * math.log(2.0 * math.pi * W_PRIOR_VARIANCE)
    log_lik_y = log_lik_y - 0.5 / W_PRIOR_VARIANCE * float((w * w).sum())

    index, spec = model.index, model.spec
    dyn_key = (model.dyn_kernel.log_params.tolist(), lam, boxed_priors)
    if same_latents and dyn_key == cache.dyn_key:
        dynamics = cache.dyn
    else:
        if cache is not None:
            cache.dyn = None
        inputs, outputs = index.pairs(X, spec)
        dynamics = _kernel_term(model.dyn_kernel, dyn_key[0], inputs, outputs, lam, boxed_priors,
                                "dynamics kernel K_X")[:5]  # its (N, N) factors are not needed again
    data_x, grad_inputs, grad_outputs, grad_dyn, dyn_neg_log_prior = dynamics
    if cache is not None:
        if not same_latents:
            cache.latents = X.detach().clone()
        cache.obs_params, cache.obs, cache.dyn_key, cache.dyn = obs_params, factored, dyn_key, dynamics
    n_pairs, n_seq = grad_outputs.shape[0], model.lengths.numel()
    first = X[index.starts]
    log_lik_dyn = (-0.5 * q * n_pairs * LOG_2PI - data_x - 0.5 * n_seq * q * LOG_2PI
                   - 0.5 * float((first * first).sum()))
    # d(-lambda L_dyn)/dX: the dynamics pairs' gradient back onto the rows they were built from
    index.add_pair_gradients(grad_x, grad_inputs, grad_outputs, spec, lam)
    grad_x.index_add_(0, index.starts, lam * first)
    if spec.order == 2:
        step = X[index.starts + 1] - first
        log_lik_dyn = log_lik_dyn - 0.5 * n_seq * q * LOG_2PI - 0.5 * float((step * step).sum())
        grad_x.index_add_(0, index.starts + 1, lam * step)
        grad_x.index_add_(0, index.starts, -lam * step)
    like = dict(dtype=X.dtype, device=X.device)
    objective = torch.tensor(-(log_lik_y + lam * log_lik_dyn - dyn_neg_log_prior), **like)
    grads = {"X": grad_x, "obs_kernel.log_params": torch.tensor(grad_obs, **like),
             "dyn_kernel.log_params": torch.tensor(grad_dyn, **like)}
    if weights_gradient:  # d/d ln w_d of data_y - n ln w_d + w_d^2 / (2 kappa^2)
        grads["log_w"] = (alpha_y * targets_y).sum(0) - n + w * w / W_PRIOR_VARIANCE
    return objective, grads
