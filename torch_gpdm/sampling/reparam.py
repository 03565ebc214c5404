"""Non-centred trajectory coordinates: the GP's own standardised innovations.

The trajectory density of :class:`~torch_gpdm.sampling.TrajectoryTarget` is the joint GP
density of the new dynamics pairs given the training pairs. It factors exactly, in time
order, into Gaussians ``v_t | v_<t ~ N(m_t, L_tt^2 I)`` whose mean and variance depend only
on earlier states (the inputs ``u_t`` are built from ``x_<t``), where ``L`` is the Cholesky
factor of the ``T x T`` Schur complement. So the innovations

    eps_t = (v_t - m_t(x_<t)) / L_tt(x_<t)        (v_t = x_t or x_t - x_{t-1})

are an exact, triangular bijection ``x <-> eps`` with ``log|dx/deps| = q sum_t log L_tt``,
and in ``eps`` the target is a standard normal: the predictive variance that grows away from
the data (the density's funnel, which collapses HMC's step size in ``x``) is divided out.

:class:`InnovationWhitening` evaluates the target in ``eps`` honestly, as
``log p(x(eps)) + log|dx/deps|`` with ``log p`` from the target's own (Schur complement)
code, so HMC samples the trajectory density even if the factorisation argument were wrong.
Differentiating that through the ``T``-step recursion costs 12-15x the plain target's gradient;
since the result is ``-eps`` wherever the argument holds, HMC's leapfrog may follow
:meth:`InnovationWhitening.gradient` instead and keep the honest density for its Metropolis test
only (``HMC(gradient=...)``): still exact, and one density evaluation per transition.
"""

from __future__ import annotations

import torch


class InnovationWhitening:
    """The change of variables ``x = x(eps)`` from standardised innovations, batched over chains.

    Same interface as :class:`~torch_gpdm.sampling.LaplaceWhitening`: calling it on
    ``eps (C, T*q)`` returns the target's log-density in ``eps`` (log-Jacobian included),
    ``(C,)``; :meth:`to_target` / :meth:`from_target` map ``(..., T*q)`` both ways.

    Args:
        target: a :class:`~torch_gpdm.sampling.TrajectoryTarget`.
    """

    def __init__(self, target):
        self.target = target
        self.kernel, self.spec = target.kernel, target.spec
        self.steps, self.latent_dim = target.steps, target.latent_dim

    def __call__(self, eps: torch.Tensor) -> torch.Tensor:
        flat, log_jacobian = self.transform(eps)
        return self.target(flat) + log_jacobian

    @staticmethod
    def gradient(eps: torch.Tensor) -> torch.Tensor:
        """The target's gradient in ``eps`` if the factorisation holds (a standard normal's,
        ``-eps``): the leapfrog's guide in :func:`~torch_gpdm.sampling.sample_trajectories`,
        whose Metropolis test still evaluates the honest density (:meth:`__call__`)."""
        return -eps

    def to_target(self, eps: torch.Tensor) -> torch.Tensor:
        """``(..., T*q)`` innovations -> flattened trajectories ``(..., T*q)``."""
        return self.transform(eps)[0]

    def from_target(self, flat: torch.Tensor) -> torch.Tensor:
        """Flattened trajectories ``(..., T*q)`` -> innovations ``(..., T*q)``."""
        return self.target.flatten(self.target.innovations(self.target.unflatten(flat)))

    def transform(self, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trajectories ``(..., T*q)`` and ``log|dx/deps|`` ``(...)`` from innovations ``(..., T*q)``.

        A forward recursion over the ``T`` steps, each conditioning on the training pairs and on
        the new pairs before it (one new row of the Schur complement's Cholesky factor).
        """
        target, steps, q = self.target, self.steps, self.latent_dim
        batch = eps.shape[:-1]
        eps = eps.reshape(-1, steps, q)
        chains = eps.shape[0]
        history = [s.expand(chains, q) for s in target.start]  # x_{t-order}, ..., x_{t-1}
        # Fixed-size buffers grown by adding one row per step (cheaper than re-stacking a growing
        # list): the new inputs (C, T, d_in), their training solves (C, T, Np), and the Schur
        # factor (C, T, T), whose rows not yet filled are the identity's (so that a full-size
        # triangular solve with zeros there returns zeros there).
        eye = torch.eye(steps, dtype=eps.dtype, device=eps.device)
        factor = eye.expand(chains, steps, steps)
        new_inputs = eps.new_zeros(chains, steps, self.spec.input_dim(q))
        signs = target.conditional.signs  # (P,): see the conditioned GP's features
        train_solved = eps.new_zeros(chains, steps, signs.shape[0])
        diagonal, states = [], []
        for t in range(steps):
            before = history[-2] if self.spec.order == 2 else None
            u = self.spec.make_inputs(history[-1], before)  # (C, d_in)
            k_train = self.kernel.cross(u.unsqueeze(1), target.train_inputs).squeeze(1)  # (C, Np)
            solved = target.conditional.features(k_train.T)[0].T  # (C, P)
            mean = k_train @ target.train_alpha  # (C, q)
            variance = self.kernel.diag(u) + target.noise - (solved * solved * signs).sum(-1)  # (C,)
            if t:
                column = (self.kernel.cross(u.unsqueeze(1), new_inputs[:, :t]).squeeze(1)
                          - (train_solved[:, :t] @ (signs * solved).unsqueeze(-1)).squeeze(-1))  # (C, t)
                column = torch.nn.functional.pad(column, (0, steps - t))  # (C, T), zeros from t on
                row = torch.linalg.solve_triangular(factor, column.unsqueeze(-1), upper=False).squeeze(-1)
                mean = mean + (row.unsqueeze(1) @ eps).squeeze(1)
                variance = variance - (row * row).sum(-1)
            else:
                row = eps.new_zeros(chains, steps)
            # A non-positive conditional variance is a failed factorisation: NaN, and -inf below.
            scale = torch.where(variance > 0, variance, torch.full_like(variance, float("nan"))).sqrt()
            factor = torch.select_scatter(factor, row + (scale.unsqueeze(-1) - 1.0) * eye[t] + eye[t], 1, t)
            new_inputs = torch.select_scatter(new_inputs, u, 1, t)
            train_solved = torch.select_scatter(train_solved, solved, 1, t)
            output = mean + scale.unsqueeze(-1) * eps[:, t]
            state = self.spec.next_state(history[-1], output)
            diagonal.append(scale)
            states.append(state)
            history = [*history[1:], state] if self.spec.order == 2 else [state]
        log_jacobian = q * torch.log(torch.stack(diagonal, -1)).sum(-1)
        log_jacobian = torch.nan_to_num(log_jacobian, nan=-float("inf"))
        flat = torch.stack(states, 1).reshape(*batch, steps * q)
        return flat, log_jacobian.reshape(batch)
