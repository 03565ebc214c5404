"""Training Gram matrices ``lin * U U' + amp * exp(-gamma/2 |u_i - u_j|^2) + noise * I`` and
the GP data term built on them, as autograd functions with hand-written backward passes.

Autograd through the elementwise formula walks the ``(N, N)`` matrices about forty times per
evaluation. Here the Gram matrix costs three passes forward and two backward, and the data
term ``0.5 * C * logdet K + 0.5 * tr(B' K^-1 B)`` builds, factors and differentiates its
kernel in one function, so its ``dK`` never leaves it and is overwritten in place. Every
kernel of :mod:`torch_gpdm.kernels` is this formula with parts left out (``None``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .linalg import safe_cholesky


def _exponent_factors(inputs: torch.Tensor, gamma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``left (N, d+2)``, ``right (N, d+2)`` with ``left_i . right_j = -gamma/2 |u_i - u_j|^2``."""
    sq = (inputs * inputs).sum(-1, keepdim=True)
    ones = torch.ones_like(sq)
    left = torch.cat([inputs, ones, sq], dim=1)
    right = torch.cat([gamma * inputs, -0.5 * gamma * sq, -0.5 * gamma * ones], dim=1)
    return left, right


def _forward(inputs, lin, gamma, amp, noise):
    """Gram matrix ``(N, N)``, and what the backward needs: the ``exp(-gamma/2 |u_i - u_j|^2)``
    matrix and the exponent's ``left (N, d+2)`` factor (``None`` without an RBF part)."""
    if amp is not None:
        left, right = _exponent_factors(inputs, gamma)
        rbf = left @ right.T  # the exponent: one rank-(d+2) product instead of four passes
        # Off the diagonal, round-off is ~1e-16 of |u|^2; on it the distance is exactly zero.
        rbf.diagonal().zero_()
        rbf.exp_()
        if lin is not None:
            gram = torch.addmm(rbf, inputs, inputs.T, beta=float(amp), alpha=float(lin))
        else:
            gram = rbf * amp
    else:
        rbf = left = None
        gram = float(lin) * (inputs @ inputs.T)
    gram.diagonal().add_(noise)
    return gram, rbf, left


def _backward(grad, needs, inputs, lin, gamma, amp, rbf, left):
    """Gradients for ``(inputs, lin, gamma, amp, noise)`` from a *symmetric* ``grad (N, N)``,
    which is overwritten."""
    needs_inputs, needs_lin, needs_gamma, needs_amp, needs_noise = needs
    grad_inputs = grad_lin = grad_gamma = grad_amp = grad_noise = None
    if needs_noise:
        grad_noise = grad.diagonal().sum()
    if lin is not None and (needs_inputs or needs_lin):
        projected = grad @ inputs
        if needs_lin:
            grad_lin = (inputs * projected).sum()
        if needs_inputs:
            # d/du_k of lin * u_i . u_j, row k and column k of a symmetric G: 2 G U.
            grad_inputs = (2.0 * lin) * projected
    if amp is not None and (needs_inputs or needs_gamma or needs_amp):
        weighted = grad.mul_(rbf)  # H = G o exp(...), in place: grad is ours
        d = inputs.shape[1]
        # One thin product H [U, 1, |u|^2] gives everything: with the exponent
        # e_ij = -gamma/2 (|u_i|^2 + |u_j|^2 - 2 u_i . u_j) and H symmetric,
        # sum H o e = -gamma (|u|^2 . H1 - sum U o HU).
        products = weighted @ left
        by_row, row_sums = products[:, :d], products[:, d : d + 1]
        if needs_amp:
            grad_amp = row_sums.sum()
        if needs_gamma:
            # d/dgamma of amp * exp(e) = amp * exp(e) * e / gamma
            grad_gamma = amp * ((inputs * by_row).sum() - (left[:, d + 1 :] * row_sums).sum())
        if needs_inputs:
            # d/du_k of amp * exp(-gamma/2 |u_i - u_j|^2), rows and columns of H together.
            rbf_part = (-2.0 * gamma * amp) * (row_sums * inputs - by_row)
            grad_inputs = rbf_part if grad_inputs is None else grad_inputs.add_(rbf_part)
    if needs_inputs and grad_inputs is None:
        grad_inputs = torch.zeros_like(inputs)
    return grad_inputs, grad_lin, grad_gamma, grad_amp, grad_noise


class _Gram(torch.autograd.Function):
    @staticmethod
    def forward(ctx, inputs, lin, gamma, amp, noise):
        gram, rbf, left = _forward(inputs, lin, gamma, amp, noise)
        ctx.save_for_backward(inputs, lin, gamma, amp, rbf, left)
        return gram

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        # A caller may use K asymmetrically: K depends on it only through (G + G') / 2.
        symmetric = 0.5 * (grad + grad.T)
        return _backward(symmetric, ctx.needs_input_grad, *ctx.saved_tensors)


def _factor(gram: torch.Tensor, what: str) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``gram`` and ``logdet gram``. NaN or inf in the matrix or its factor
    shows in the log-determinant: that check is free, where safe_cholesky's own costs four
    operations (a quarter of a data term's at N ~ 100)."""
    factor, info = torch.linalg.cholesky_ex(gram)
    logdet = 2.0 * float(torch.log(factor.diagonal()).sum())
    if int(info) != 0 or not math.isfinite(logdet):
        factor = safe_cholesky(gram, what=what)  # jitter with a warning, or a clear error
        logdet = 2.0 * float(torch.log(factor.diagonal()).sum())
    return factor, logdet


def _data_term_value(factor: torch.Tensor, logdet: float, targets: torch.Tensor) -> float:
    """``0.5 C logdet K + 0.5 tr(B' K^-1 B)``, with ``tr(B' K^-1 B) = |L^-1 B|^2``: one triangular
    solve, half a ``cholesky_solve``."""
    whitened = torch.linalg.solve_triangular(factor, targets, upper=False)
    return 0.5 * targets.shape[-1] * logdet + 0.5 * float((whitened * whitened).sum())


def _gram_gradient(scale: float, inverse: torch.Tensor, targets: torch.Tensor,
                   keep_inverse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``dK`` of ``scale`` times the data term, and ``A = K^-1 B``.

    ``dK = 0.5 * g * (C K^-1 - A A')``, written over ``inverse`` in one pass (over a copy with
    ``keep_inverse``: an out-of-place ``addmm`` costs more here, and on ``cholesky_inverse``'s
    column-major result rounds differently). A from K^-1 is as accurate as the K^-1 term beside
    it, and a product instead of two triangular solves."""
    alpha = inverse @ targets
    grad_gram = inverse.clone() if keep_inverse else inverse
    grad_gram.addmm_(alpha, alpha.T, beta=0.5 * scale * alpha.shape[-1], alpha=-0.5 * scale)
    return grad_gram, alpha


def _data_term_forward(inputs, lin, gamma, amp, noise, targets, what):
    """Value of the data term (a float) and what its gradient needs: ``rbf``, ``left`` and the factor ``L``."""
    gram, rbf, left = _forward(inputs, lin, gamma, amp, noise)
    factor, logdet = _factor(gram, what)
    del gram
    return _data_term_value(factor, logdet, targets), rbf, left, factor


def _data_term_backward(scale, needs, inputs, lin, gamma, amp, rbf, left, factor, targets):
    """Gradients for ``(inputs, lin, gamma, amp, noise)`` of ``scale`` times the data term, and
    ``K^-1 B`` (the gradient for the targets, unscaled)."""
    if not any(needs):
        return (None,) * 5, torch.cholesky_solve(targets, factor)
    grad_gram, alpha = _gram_gradient(scale, torch.cholesky_inverse(factor), targets)
    return _backward(grad_gram, needs, inputs, lin, gamma, amp, rbf, left), alpha


class _DataTerm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, inputs, lin, gamma, amp, noise, targets, what):
        value, rbf, left, factor = _data_term_forward(inputs, lin, gamma, amp, noise, targets, what)
        ctx.save_for_backward(inputs, lin, gamma, amp, rbf, left, factor, targets)
        return factor.new_tensor(value)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        inputs, lin, gamma, amp, rbf, left, factor, targets = ctx.saved_tensors
        needs = ctx.needs_input_grad
        grads, alpha = _data_term_backward(float(grad_output), needs[:5], inputs, lin, gamma, amp, rbf, left, factor,
                                           targets)
        grad_targets = grad_output * alpha if needs[5] else None
        return (*grads, grad_targets, None)


def _check_parts(lin, gamma, amp):
    if amp is None and lin is None:
        raise ValueError("a Gram matrix needs a linear part, an RBF part, or both")
    if (amp is None) != (gamma is None):
        raise ValueError("the RBF part needs both gamma and amp")


def gram_matrix(inputs: torch.Tensor, *, lin=None, gamma=None, amp=None, noise) -> torch.Tensor:
    """``(N, N)`` training Gram matrix of ``inputs (N, d)``; ``lin``, ``gamma``/``amp`` and
    ``noise`` are scalar tensors (``None`` leaves that part out). Differentiable in all."""
    _check_parts(lin, gamma, amp)
    return _Gram.apply(inputs, lin, gamma, amp, noise)


def gp_data_term(inputs, targets, *, lin=None, gamma=None, amp=None, noise, what="kernel matrix") -> torch.Tensor:
    """``0.5 * C * logdet K + 0.5 * tr(B' K^-1 B)`` for ``K = gram_matrix(inputs (N, d))`` and
    ``targets B (N, C)``: the negative log-density of C independent GP columns less its
    ``(N C / 2) ln 2 pi`` constant. Factors K once (jitter with a warning if needed);
    differentiable in the inputs, the kernel parameters and the targets."""
    _check_parts(lin, gamma, amp)
    return _DataTerm.apply(inputs, lin, gamma, amp, noise, targets, what)


class FactoredGram(NamedTuple):
    """A training Gram matrix ``K (N, N)`` built and factored: all its data term needs, for any
    targets (:func:`factor_gram`)."""

    rbf: torch.Tensor | None  # exp(-gamma/2 |u_i - u_j|^2) (N, N); None without an RBF part
    left: torch.Tensor | None  # the exponent's left factor (N, d+2)
    factor: torch.Tensor  # lower Cholesky factor L (N, N)
    logdet: float  # ln det K
    inverse: torch.Tensor  # K^-1 (N, N)


@torch.no_grad()
def factor_gram(inputs, *, lin=None, gamma=None, amp=None, noise, what="kernel matrix") -> FactoredGram:
    """The Gram matrix of ``inputs (N, d)`` (see :func:`gram_matrix`; the parts are floats or
    scalar tensors) built, factored (jitter with a warning if needed) and inverted."""
    _check_parts(lin, gamma, amp)
    gram, rbf, left = _forward(inputs, lin, gamma, amp, noise)
    factor, logdet = _factor(gram, what)
    return FactoredGram(rbf, left, factor, logdet, torch.cholesky_inverse(factor))


@torch.no_grad()
def gp_data_term_and_gradients(inputs, targets, *, lin=None, gamma=None, amp=None, noise, what="kernel matrix",
                               factored: FactoredGram | None = None):
    """:func:`gp_data_term` and its gradients, without an autograd graph (a fit's hand-written
    closure, :mod:`torch_gpdm.objective`).

    Args:
        factored: this Gram matrix already built and factored by :func:`factor_gram` (at the same
            inputs and parameters): an evaluation that differs from the last only in the targets
            reuses it, and gets the same numbers.

    Returns:
        ``(value, grads, grad_targets, factored)``: the term (a float), the gradients for ``(inputs
        (N, d), lin, gamma, amp, noise)`` (``None`` for a part left out), ``K^-1 B (N, C)`` (the
        gradient for the targets) and the :class:`FactoredGram` used.
    """
    if factored is None:
        factored = factor_gram(inputs, lin=lin, gamma=gamma, amp=amp, noise=noise, what=what)
    needs = (True, lin is not None, gamma is not None, amp is not None, True)
    value = _data_term_value(factored.factor, factored.logdet, targets)
    grad_gram, alpha = _gram_gradient(1.0, factored.inverse, targets, keep_inverse=True)
    grads = _backward(grad_gram, needs, inputs, lin, gamma, amp, factored.rbf, factored.left)
    return value, grads, alpha, factored
