"""Inducing-point GP terms: Titsias' collapsed variational bound and its predictive (SGPR).

For a GP with kernel ``k``, noise ``s2 = 1/beta``, inputs ``U (N, d)``, targets ``B (N, C)`` and
inducing inputs ``Z (M, d)``, the exact data term ``0.5 C logdet K + 0.5 tr(B' K^-1 B)`` is replaced
by the negative of Titsias' (AISTATS 2009) collapsed lower bound:

    0.5 C logdet(Q + s2 I) + 0.5 tr(B' (Q + s2 I)^-1 B) + C / (2 s2) tr(K - Q),
    Q = K_NM K_MM^-1 K_MN  (noise-free), K with its noise left out of the trace.

Why this bound and not DTC or FITC: it is a lower bound on the exact marginal likelihood for
every ``Z``, so learning the inducing inputs can only tighten it (FITC can overfit them and
underestimate the noise; Bauer, van der Wilk & Rasmussen, NeurIPS 2016), and with ``Z = U``
it equals the exact term (up to the inducing jitter). Every product is ``(M, N)`` or smaller:
O(N M^2) time and O(N M) memory; no ``(N, N)`` matrix is ever formed.

With ``L L' = K_MM``, ``A = L^-1 K_MN / s``, ``L_B L_B' = I + A A'`` and ``c = L_B^-1 A B``:
``logdet(Q + s2 I) = N ln s2 + 2 sum ln diag L_B`` and
``tr(B' (Q + s2 I)^-1 B) = (|B|^2 - |c|^2) / s2`` (Woodbury). ``A A'`` and ``A B`` are sums over rows
(:func:`collapsed_statistics`), so they add across processes.
"""

from __future__ import annotations

import copy
import math
import warnings

import torch

from .errors import JitterWarning
from .linalg import safe_cholesky

#: the jitter always added to K_MM, relative to its mean diagonal: keeps a kernel whose rank is
#: below M (the linear kernel, near-duplicate inducing inputs) factorable in float64
INDUCING_JITTER = {torch.float64: 1e-8, torch.float32: 1e-5}
#: the inducing-point initialisations
INDUCING_INITS = ("kmeans", "subset")


def _inducing_factor(kernel, inducing: torch.Tensor, what: str, *, check: bool = False) -> torch.Tensor:
    """Lower Cholesky factor ``(M, M)`` of ``K_MM + jitter I``; more jitter with a warning if needed."""
    gram = kernel.cross(inducing, inducing)
    jitter = INDUCING_JITTER.get(gram.dtype, 1e-5) * gram.diagonal().mean().detach().abs().clamp_min(1e-300)
    eye = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    gram = gram + jitter * eye
    factor = safe_cholesky(gram, what=f"{what} at the inducing inputs (K_MM)")
    # A pivot at the jitter's level: an inducing input (nearly) repeats others, so it adds nothing.
    # (The linear kernel's K_MM has rank d < M by nature; only kernels with an RBF part are checked.)
    # Checked once per predictor, not per objective evaluation: a smooth kernel passes through such
    # pivots while it is being fitted.
    if check and "gamma" in kernel.names:
        pivots = factor.diagonal().detach() ** 2
        collapsed = int((pivots < 2.0 * jitter.detach()).sum())
        if collapsed:
            warnings.warn(f"{collapsed} of the {gram.shape[0]} inducing inputs of the {what} have collapsed onto "
                          "others (K_MM is singular but for its jitter): they add nothing; use fewer inducing points "
                          "or fix them (learn_inducing=False)", JitterWarning, stacklevel=5)
    return factor


def collapsed_statistics(kernel, inputs: torch.Tensor, targets: torch.Tensor, inducing: torch.Tensor, *,
                         what: str = "kernel matrix") -> dict:
    """The bound's sums over rows, which add over any split of the rows (one rank's frames):
    ``AA (M, M) = A A'``, ``AB (M, C) = A B``, ``BB (C,)`` the columns' ``|b|^2``, ``diag ()`` the sum
    of ``k(u_i, u_i)`` and ``rows ()``, with ``A = L^-1 K_MN / s``."""
    return _statistics(kernel, _inducing_factor(kernel, inducing, what), inputs, targets, inducing)


def _statistics(kernel, factor, inputs, targets, inducing) -> dict:
    """:func:`collapsed_statistics` given the inducing factor ``L``."""
    cross = kernel.wide_cross(inducing, inputs)  # K_MN (M, N)
    products, projected = _WhitenedProducts.apply(factor, cross, targets)
    noise = kernel.noise  # divided out of the small products, not the (M, N) one
    return {"AA": products / noise, "AB": projected / noise.sqrt(), "BB": (targets * targets).sum(0),
            "diag": kernel.diag(inputs).sum(),
            "rows": torch.tensor(float(inputs.shape[0]), dtype=inputs.dtype, device=inputs.device)}


class _WhitenedProducts(torch.autograd.Function):
    """``(P, R) = (S S', S B)`` with ``S = L^-1 K`` for a lower factor ``L (M, M)``, ``K (M, N)``, ``B (N, C)``.

    The stable route (a triangular solve, as GPflow's SGPR; forming ``K K'`` first loses the digits
    that a near-singular ``K_MM`` needs, by cond(K_MM) ~ 1e10 for a fitted dynamics GP). The backward
    costs one ``(M, M) x (M, N)`` product: with ``dS = (G + G') S + G_B B'``, the solve ``L^-T`` is
    applied to the small factors first, ``dK = L^-T dS = E S + F B'`` with ``E = L^-T (G + G')`` and
    ``F = L^-T G_B``, and ``dL = -tril(dK S') = -tril(E P + F R')`` from the outputs, with no pass over
    ``N`` (the textbook order, ``dS`` then a solve then ``dK S'``, takes three such passes)."""

    @staticmethod
    def forward(ctx, factor, cross, targets):
        solved = torch.linalg.solve_triangular(factor, cross, upper=False)  # S (M, N)
        products, projected = solved @ solved.T, solved @ targets
        ctx.save_for_backward(factor, solved, targets, products, projected)
        return products, projected

    @staticmethod
    def backward(ctx, grad_products, grad_projected):
        factor, solved, targets, products, projected = ctx.saved_tensors
        left = torch.linalg.solve_triangular(factor.T, grad_products + grad_products.T, upper=True)  # E (M, M)
        left_targets = torch.linalg.solve_triangular(factor.T, grad_projected, upper=True)  # F (M, C)
        grad_cross = torch.addmm(left @ solved, left_targets, targets.T)
        grad_factor = None
        if ctx.needs_input_grad[0]:
            grad_factor = -torch.tril(torch.addmm(left @ products, left_targets, projected.T))
        grad_targets = solved.T @ grad_projected if ctx.needs_input_grad[2] else None
        return grad_factor, grad_cross, grad_targets


def _inner_system(stats: dict, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(L_B, c)``: the factor of ``I + A A'`` ``(M, M)`` and ``c = L_B^-1 A B`` ``(M, C)``."""
    eye = torch.eye(stats["AA"].shape[0], dtype=stats["AA"].dtype, device=stats["AA"].device)
    inner_factor = safe_cholesky(eye + stats["AA"], what=f"{what} (inducing-point system I + A A')")
    return inner_factor, torch.linalg.solve_triangular(inner_factor, stats["AB"], upper=False)


def _from_statistics(stats: dict, noise: torch.Tensor, what: str):
    """``(logdet(Q + s2 I), |c|^2 per column, tr Q)`` from summed statistics (module docstring)."""
    inner_factor, projected = _inner_system(stats, what)
    logdet = stats["rows"] * torch.log(noise) + 2.0 * torch.log(inner_factor.diagonal()).sum()
    return logdet, (projected * projected).sum(0), noise * stats["AA"].diagonal().sum()


def collapsed_data_term(kernel, inputs: torch.Tensor, targets: torch.Tensor, inducing: torch.Tensor, *,
                        what: str = "kernel matrix", reduce=None) -> torch.Tensor:
    """The negative collapsed bound's data part (differentiable), in the units of the exact
    :meth:`~torch_gpdm.kernels.Kernel.data_term`: ``inputs (N, d)``, ``targets (N, C)``,
    ``inducing (M, d)``; constants ``0.5 C N ln 2pi`` left out as there.

    ``reduce``: a function summing :func:`collapsed_statistics` over processes (each holding some of
    the rows; :mod:`torch_gpdm.distributed`); ``None``: these rows are all of them."""
    n_cols = targets.shape[1]
    stats = collapsed_statistics(kernel, inputs, targets, inducing, what=what)
    if reduce is not None:
        stats = reduce(stats)
    noise = kernel.noise
    logdet, projected_sq, explained = _from_statistics(stats, noise, what)
    quad = (stats["BB"].sum() - projected_sq.sum()) / noise
    trace = (stats["diag"] - explained) / noise
    return 0.5 * n_cols * logdet + 0.5 * quad + 0.5 * n_cols * trace


@torch.no_grad()
def column_quadratic_forms(kernel, inputs, targets, inducing, *, what: str = "kernel matrix",
                           reduce=None) -> torch.Tensor:
    """``b_c' (Q + s2 I)^-1 b_c`` for each column of ``targets (N, C)``; shape ``(C,)``."""
    stats = collapsed_statistics(kernel, inputs, targets, inducing, what=what)
    if reduce is not None:
        stats = reduce(stats)
    _, projected_sq, _ = _from_statistics(stats, kernel.noise, what)
    return (stats["BB"] - projected_sq) / kernel.noise


class SparseConditionedGP:
    """The collapsed bound's predictive (Titsias 2009, eq. 6): mean ``k_*M alpha`` and variance
    ``k_** - k_*M (K_MM^-1 - Sigma) k_M* + s2`` with ``Sigma = (K_MM + K_MN K_NM / s2)^-1``.
    Queries cost O(M^2) each, against O(N^2) for the exact GP. Same call as the exact predictor."""

    def __init__(self, kernel, inputs: torch.Tensor, targets: torch.Tensor, inducing: torch.Tensor, *, what: str):
        with torch.no_grad():
            # a frozen copy: differentiable queries never reach the model's parameters
            self.kernel = copy.deepcopy(kernel).requires_grad_(False)
            self.inputs = inducing.detach()
            noise = kernel.noise
            factor = _inducing_factor(kernel, self.inputs, what, check=True)
            stats = _statistics(kernel, factor, inputs.detach(), targets.detach(), self.inputs)
            inner_factor, projected = _inner_system(stats, what)
            self.factor, self.inner_factor, self.noise = factor, inner_factor, noise.detach()
            # alpha = L^-T L_B^-T c / s: the mean is one cross product
            inner = torch.linalg.solve_triangular(inner_factor.T, projected, upper=True)
            self.alpha = torch.linalg.solve_triangular(factor.T, inner, upper=True) / noise.sqrt()
            ones = torch.ones(self.inputs.shape[0], dtype=self.inputs.dtype, device=self.inputs.device)
            self.signs = torch.cat([ones, -ones])  # (2M,): see features

    def whiten(self, cross_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L^-1 k, L_B^-1 L^-1 k)`` for cross-covariances ``cross_t (..., M, B)``: the query
        covariance is ``k_** - |first|^2 + |second|^2`` (column by column)."""
        first = torch.linalg.solve_triangular(self.factor, cross_t, upper=False)
        second = torch.linalg.solve_triangular(self.inner_factor, first, upper=False)
        return first, second

    def features(self, cross_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F (..., 2M, B), signs (2M,))`` with the posterior covariance of two queries
        ``k(a, b) - F_a' diag(signs) F_b``: the exact predictor's interface (``cross_t (..., M, B)``)."""
        first, second = self.whiten(cross_t)
        return torch.cat([first, second], dim=-2), self.signs

    def __call__(self, query: torch.Tensor, *, with_variance: bool = True, differentiable: bool = False):
        """Mean ``(..., C)`` and variance ``(...)`` (with the noise) at ``query (..., d)``;
        ``differentiable=True`` keeps autograd's graph to ``query``."""
        flat = query.reshape(-1, query.shape[-1])
        cross = (self.kernel.cross if differentiable else self.kernel.predict_cross)(flat, self.inputs)  # (B, M)
        mean = (cross @ self.alpha).reshape(*query.shape[:-1], -1)
        if not with_variance:
            return mean, None
        first, second = self.whiten(cross.T)
        variance = self.kernel.diag(flat) + self.noise - (first * first).sum(0) + (second * second).sum(0)
        return mean, variance.clamp_min(self.noise).reshape(query.shape[:-1])


def initial_inducing(points: torch.Tensor, count: int, *, method: str = "kmeans", iterations: int = 25,
                     seed: int = 0) -> torch.Tensor:
    """``count`` inducing inputs ``(M, d)`` for ``points (N, d)``: k-means centres (k-means++ start,
    Lloyd iterations) or an evenly spaced subset of the rows; deterministic for a given ``seed``."""
    if method not in INDUCING_INITS:
        raise ValueError(f"inducing initialisation must be one of {INDUCING_INITS}, got {method!r}")
    points = points.detach()
    n_points = points.shape[0]
    if not 1 <= count <= n_points:
        raise ValueError(f"need 1 <= inducing points <= {n_points} rows, got {count}")
    if method == "subset":
        rows = torch.linspace(0, n_points - 1, count, device=points.device).round().long()
        return points[rows].clone()
    generator = torch.Generator(device="cpu").manual_seed(seed)
    cpu = points.to("cpu")
    centres = cpu[torch.randint(n_points, (1,), generator=generator)]
    nearest = ((cpu - centres[0]) ** 2).sum(-1)
    for _ in range(1, count):  # k-means++: each new centre drawn in proportion to its squared distance
        weights = nearest.clamp_min(0.0)
        row = torch.multinomial(weights / weights.sum(), 1, generator=generator) if weights.sum() > 0 else \
            torch.randint(n_points, (1,), generator=generator)
        centres = torch.cat([centres, cpu[row]])
        nearest = torch.minimum(nearest, ((cpu - cpu[row]) ** 2).sum(-1))
    for _ in range(iterations):
        label = torch.cdist(cpu, centres).argmin(1)
        sums = torch.zeros_like(centres).index_add_(0, label, cpu)
        counts = torch.bincount(label, minlength=count).to(cpu.dtype).unsqueeze(1)
        moved = torch.where(counts > 0, sums / counts.clamp_min(1.0), centres)  # an empty cluster stays put
        if torch.allclose(moved, centres, rtol=0.0, atol=1e-12 * (1.0 + float(cpu.abs().max()))):
            break
        centres = moved
    return centres.to(points.device)


def check_inducing_count(count) -> int | None:
    """``count`` as an int (``None``: the exact model); ``ValueError`` for anything but a positive
    whole number."""
    if count is None:
        return None
    if isinstance(count, bool) or not isinstance(count, (int, float)) or not math.isfinite(count) \
            or not float(count).is_integer() or count < 1:
        raise ValueError(f"inducing must be a positive whole number of inducing points (or None: exact), got {count!r}")
    return int(count)
