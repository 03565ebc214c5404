"""Training Gram matrices ``lin * U U' + amp * exp(-gamma/2 |u_i - u_j|^2) + noise * I`` and
the GP data term built on them, as autograd functions with hand-written backward passes.

Autograd through the elementwise formula walks the ``(N, N)`` matrices about forty times per
evaluation. Here the Gram matrix costs three passes forward and two backward, and the data
term ``0.5 * C * logdet K + 0.5 * tr(B' K^-1 B)`` builds, factors and differentiates its
kernel in one function, so its ``dK`` never leaves it and is overwritten in place. Every
kernel of :mod:`torch_gpdm.kernels` is this formula with parts left out (``None``).
"""

from __future__ import annotations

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
    """Gram matrix ``(N, N)`` and the ``exp(-gamma/2 |u_i - u_j|^2)`` matrix the backward needs."""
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
        rbf = None
        gram = float(lin) * (inputs @ inputs.T)
    gram.diagonal().add_(noise)
    return gram, rbf


def _backward(grad, needs, inputs, lin, gamma, amp, rbf):
    """Gradients for ``(inputs, lin, gamma, amp, noise)`` from a *symmetric* ``grad (N, N)``,
    which is overwritten."""
    needs_inputs, needs_lin, needs_gamma, needs_amp, needs_noise = needs
    grad_inputs = torch.zeros_like(inputs) if needs_inputs else None
    grad_lin = grad_gamma = grad_amp = grad_noise = None
    if needs_noise:
        grad_noise = grad.diagonal().sum()
    if lin is not None and (needs_inputs or needs_lin):
        projected = grad @ inputs
        if needs_lin:
            grad_lin = (inputs * projected).sum()
        if needs_inputs:
            # d/du_k of lin * u_i . u_j, row k and column k of a symmetric G: 2 G U.
            grad_inputs += 2.0 * lin * projected
    if amp is not None and (needs_inputs or needs_gamma or needs_amp):
        weighted = grad.mul_(rbf)  # H = G o exp(...), in place: grad is ours
        left, right = _exponent_factors(inputs, gamma)
        d = inputs.shape[1]
        # One thin product gives H U, H 1 and H right (for sum H o exponent = sum_i left_i . (H right)_i).
        products = weighted @ torch.cat([inputs, torch.ones_like(inputs[:, :1]), right], dim=1)
        by_row, row_sums, by_right = products[:, :d], products[:, d : d + 1], products[:, d + 1 :]
        if needs_amp:
            grad_amp = row_sums.sum()
        if needs_gamma:
            # d/dgamma of amp * exp(-gamma/2 s) = amp * exp(...) * exponent / gamma
            grad_gamma = amp / gamma * (left * by_right).sum()
        if needs_inputs:
            # d/du_k of amp * exp(-gamma/2 |u_i - u_j|^2), rows and columns of H together.
            grad_inputs -= 2.0 * gamma * amp * (row_sums * inputs - by_row)
    return grad_inputs, grad_lin, grad_gamma, grad_amp, grad_noise


class _Gram(torch.autograd.Function):
    @staticmethod
    def forward(ctx, inputs, lin, gamma, amp, noise):
        gram, rbf = _forward(inputs, lin, gamma, amp, noise)
        ctx.save_for_backward(inputs, lin, gamma, amp, rbf)
        return gram

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        # A caller may use K asymmetrically: K depends on it only through (G + G') / 2.
        symmetric = 0.5 * (grad + grad.T)
        return _backward(symmetric, ctx.needs_input_grad, *ctx.saved_tensors)


class _DataTerm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, inputs, lin, gamma, amp, noise, targets, what):
        gram, rbf = _forward(inputs, lin, gamma, amp, noise)
        factor = safe_cholesky(gram, what=what)
        del gram
        alpha = torch.cholesky_solve(targets, factor)
        logdet = 2.0 * torch.log(factor.diagonal()).sum()
        ctx.save_for_backward(inputs, lin, gamma, amp, rbf, factor, alpha)
        return 0.5 * targets.shape[-1] * logdet + 0.5 * (targets * alpha).sum()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        inputs, lin, gamma, amp, rbf, factor, alpha = ctx.saved_tensors
        needs = ctx.needs_input_grad
        scale = float(grad_output)
        grads = (None,) * 5
        if any(needs[:5]):
            # dK = 0.5 * g * (C K^-1 - A A'), written over K^-1 in one pass.
            grad_gram = torch.cholesky_inverse(factor)
            grad_gram.addmm_(alpha, alpha.T, beta=0.5 * scale * alpha.shape[-1], alpha=-0.5 * scale)
            grads = _backward(grad_gram, needs[:5], inputs, lin, gamma, amp, rbf)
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
