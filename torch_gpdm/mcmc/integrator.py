"""The leapfrog (velocity Verlet) integrator of Hamiltonian dynamics, batched over chains.

For a log-density ``log p(x)`` and a diagonal mass matrix ``M`` the Hamiltonian is
``H(x, r) = -log p(x) + 0.5 r' M^-1 r``; one leapfrog step of size ``eps`` is

    r <- r + eps/2 * grad log p(x);   x <- x + eps * M^-1 r;   r <- r + eps/2 * grad log p(x).

The integrator is volume preserving and exactly reversible: integrating ``n`` steps, negating
the momentum and integrating ``n`` steps again returns to the start (up to round-off).

Everything here is pure maths on tensors: no random numbers, no adaptation, no acceptance.
A chain whose log-density or gradient turns non-finite is *frozen* at its last good position
(its later steps leave it there) and flagged, so no NaN ever reaches the log-density function or the
other chains; the kernel (:mod:`torch_gpdm.mcmc.hmc`) then rejects its proposal.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

#: ``grad_fn(x (C, d)) -> (log_prob (C,), grad (C, d))``
GradFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class LeapfrogResult(NamedTuple):
    """End point of a leapfrog trajectory; ``finite (C,)`` is False for chains that hit a
    non-finite log-density or gradient on the way (those chains were frozen there)."""

    position: torch.Tensor
    momentum: torch.Tensor
    log_prob: torch.Tensor
    grad: torch.Tensor
    finite: torch.Tensor


def kinetic_energy(momentum: torch.Tensor, inverse_mass: torch.Tensor) -> torch.Tensor:
    """``0.5 r' M^-1 r`` for ``momentum (C, d)`` and a diagonal ``inverse_mass (C, d)`` or ``(d,)``; ``(C,)``."""
    return 0.5 * (momentum * momentum * inverse_mass).sum(-1)


def hamiltonian(log_prob: torch.Tensor, momentum: torch.Tensor, inverse_mass: torch.Tensor) -> torch.Tensor:
    """Total energy ``-log p(x) + 0.5 r' M^-1 r``, shape ``(C,)``."""
    return -log_prob + kinetic_energy(momentum, inverse_mass)


def _per_chain(value: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    """A step size as a ``(C, 1)`` column that broadcasts against ``(C, d)``."""
    value = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    return value.reshape(-1, 1) if value.ndim else value


def leapfrog(
    position: torch.Tensor,
    momentum: torch.Tensor,
    grad_fn: GradFn,
    step_size,
    n_steps: int,
    *,
    inverse_mass: torch.Tensor | float = 1.0,
    log_prob: torch.Tensor | None = None,
    grad: torch.Tensor | None = None,
) -> LeapfrogResult:
    """Integrate ``n_steps`` leapfrog steps from ``(position, momentum)``.

    Args:
        position, momentum: ``(C, d)``, one row per chain.
        grad_fn: ``x (C, d) -> (log p (C,), grad log p (C, d))``.
        step_size: a float or ``(C,)`` per-chain step sizes.
        n_steps: number of leapfrog steps (>= 1).
        inverse_mass: diagonal of ``M^-1``, a float, ``(d,)`` or ``(C, d)``.
        log_prob, grad: log-density and gradient at ``position`` if already known (saves
            one evaluation); both or neither.

    Returns:
        :class:`LeapfrogResult` at the end point.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    eps = _per_chain(step_size, position)
    if grad is None or log_prob is None:
        log_prob, grad = grad_fn(position)
    finite = torch.isfinite(log_prob) & torch.isfinite(grad).all(-1)
    grad = torch.where(finite.unsqueeze(-1), grad, torch.zeros_like(grad))
    x, r = position, momentum + 0.5 * eps * grad
    for step in range(n_steps):
        candidate = x + eps * inverse_mass * r
        # A chain already flagged, or whose move overflowed, is evaluated where it was.
        moved = finite & torch.isfinite(candidate).all(-1)
        new_log_prob, new_grad = grad_fn(torch.where(moved.unsqueeze(-1), candidate, x))
        finite = moved & torch.isfinite(new_log_prob) & torch.isfinite(new_grad).all(-1)
        x = torch.where(finite.unsqueeze(-1), candidate, x)
        log_prob = torch.where(finite, new_log_prob, log_prob)
        grad = torch.where(finite.unsqueeze(-1), new_grad, torch.zeros_like(new_grad))
        r = r + (eps if step < n_steps - 1 else 0.5 * eps) * grad
    return LeapfrogResult(x, r, log_prob, grad, finite)
