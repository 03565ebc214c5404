"""The psi statistics of an ARD RBF kernel under Gaussian inputs (Titsias & Lawrence, AISTATS 2010).

For ``k(x, z) = s2 exp(-0.5 sum_q (x_q - z_q)^2 / l_q^2)``, inducing inputs ``Z (M, q)`` and
independent Gaussian inputs ``x_n ~ N(mu_n, diag(S_n))``:

    psi0_n       = E[k(x_n, x_n)]                  = s2
    psi1_nm      = E[k(x_n, z_m)]                  = s2 prod_q (1 + S_nq / l_q^2)^-1/2
                                                     exp(-(mu_nq - z_mq)^2 / (2 (l_q^2 + S_nq)))
    psi2_n,mm'   = E[k(x_n, z_m) k(x_n, z_m')]     = s2^2 prod_q (1 + 2 S_nq / l_q^2)^-1/2
                                                     exp(-(z_mq - z_m'q)^2 / (4 l_q^2)
                                                         - (mu_nq - zbar_q)^2 / (l_q^2 + 2 S_nq)),

``zbar = (z_m + z_m') / 2``. The ``(n, M, M)`` exponent is one matrix product: ``(mu - zbar)^2 w`` with
``w = 1 / (l^2 + 2 S)`` expands to ``mu^2 w - 2 mu w . zbar + w . zbar^2``, linear in the pair
features ``[zbar, zbar^2]``. Only the ``M (M + 1) / 2`` pairs ``m <= m'`` are computed (psi2 is
symmetric): O(N M^2 q / 2) time, as the statistic needs.
"""

from __future__ import annotations

import torch

__all__ = ["InducingPairs", "rbf_psi_statistics"]


class InducingPairs:
    """The index pairs ``m <= m'`` of ``M`` inducing inputs, and the map back to ``(M, M)``."""

    def __init__(self, count: int, device=None):
        self.first, self.second = torch.triu_indices(count, count, device=device)
        ids = torch.arange(len(self.first), device=device)
        self.square = torch.empty(count, count, dtype=torch.long, device=device)  # (M, M) -> pair id
        self.square[self.first, self.second] = ids
        self.square[self.second, self.first] = ids


def rbf_psi_statistics(means: torch.Tensor, variances: torch.Tensor, inducing: torch.Tensor,
                       lengthscales: torch.Tensor, variance: torch.Tensor, pairs: InducingPairs, *,
                       per_frame: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``psi1 (N, M)`` and ``psi2``: ``(M, M)`` summed over the N inputs, or ``(N, M, M)`` with
    ``per_frame`` (module docstring); ``psi0`` is ``variance`` per input.

    Args:
        means, variances: ``(N, q)`` the inputs' Gaussian means and (diagonal) variances.
        inducing: ``(M, q)``; lengthscales ``(q,)`` and variance ``()`` the kernel's.
        pairs: :class:`InducingPairs` for ``M``.
    """
    scaled_sq = lengthscales ** 2  # (q,)
    distance = ((means[:, None, :] - inducing[None]) ** 2 / (scaled_sq + variances)[:, None, :]).sum(-1)
    shrink = 0.5 * torch.log1p(variances / scaled_sq).sum(-1, keepdim=True)  # (N, 1)
    psi1 = variance * torch.exp(-0.5 * distance - shrink)

    weight = 1.0 / (scaled_sq + 2.0 * variances)  # (N, q)
    offset = -0.5 * torch.log1p(2.0 * variances / scaled_sq).sum(-1) - (weight * means ** 2).sum(-1)  # (N,)
    first, second = inducing[pairs.first], inducing[pairs.second]  # (P, q)
    midpoint = 0.5 * (first + second)
    pair_features = torch.cat([midpoint, midpoint ** 2], 1).T  # (2q, P)
    frame_features = torch.cat([2.0 * weight * means, -weight], 1)  # (N, 2q)
    per_pair = torch.exp(torch.addmm(offset[:, None], frame_features, pair_features))  # (N, P)
    apart = variance ** 2 * torch.exp(-((first - second) ** 2 / (4.0 * scaled_sq)).sum(-1))  # (P,)
    if per_frame:
        return psi1, (apart * per_pair)[:, pairs.square]
    return psi1, (apart * per_pair.sum(0))[pairs.square]
