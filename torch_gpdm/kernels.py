"""Kernels of the GPDM: RBF (observation and dynamics), linear, and linear + RBF.

Each kernel stores its hyperparameters as one unconstrained ``log_params`` vector in the
original code's storage order and only writes its covariance. ``noise`` is the ``1/beta``
term that :meth:`Kernel.matrix` adds to the diagonal.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .constraints import LOG_LOWER, LOG_UPPER, positive, to_log
from .gram import gp_data_term, gram_matrix


def _rbf_exponent_factors(a, b, gamma, amp):
    """Factors whose product ``A @ B.T`` is ``ln amp - gamma/2 |a_i - b_j|^2`` (one matmul
    instead of four elementwise passes over the ``(M, N)`` result)."""
    ones_a = torch.ones_like(a[:, :1])
    ones_b = torch.ones_like(b[:, :1])
    left = torch.cat([a, ones_a, (a * a).sum(-1, keepdim=True)], dim=1)
    bias = torch.log(amp) - 0.5 * gamma * (b * b).sum(-1, keepdim=True)
    right = torch.cat([gamma * b, bias, -0.5 * gamma * ones_b], dim=1)
    return left, right


def _rbf_predict_cross(a, b, gamma, amp):
    left, right = _rbf_exponent_factors(a, b, gamma, amp)
    # Round-off in the exponent is ~1e-16 of |a|^2 + |b|^2: harmless after exp.
    return (left @ right.T).exp_()


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise ``|a_i - b_j|^2`` for ``a (..., M, d)``, ``b (..., N, d)``; clamped at zero."""
    sq = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(-2) - 2.0 * a @ b.transpose(-1, -2)
    return sq.clamp_min(0.0)


class Kernel(nn.Module):
    """Shared base: ``log_params`` storage, the ``1/theta`` prior, and the noisy Gram matrix."""

    names: tuple[str, ...] = ()
    #: default initial values (the original code's), same order as ``names``
    defaults: tuple[float, ...] = ()

    def __init__(self, params=None, *, fixed: tuple[str, ...] = (), dtype=torch.float64, device=None):
        super().__init__()
        values = self.defaults if params is None else params
        log_params = to_log(values, name=f"{type(self).__name__} parameters", dtype=dtype, device=device)
        if log_params.numel() != len(self.names):
            raise ValueError(
                f"{type(self).__name__} takes {len(self.names)} parameters {self.names}, got {log_params.numel()}"
            )
        self.log_params = nn.Parameter(log_params)
        self.fixed: tuple[str, ...] = ()
        self.fix(*fixed)

    def fix(self, *names: str) -> None:
        """Keep the parameters ``names`` (besides those already fixed) where they are in every fit: their
        gradient is zero, under autograd and in the exact model's hand-written gradient alike. Not saved
        in checkpoints (a kernel's fixed parameters are its constructor's)."""
        unknown = set(names) - set(self.names)
        if unknown:
            raise ValueError(f"cannot fix unknown parameters {sorted(unknown)}; {type(self).__name__} has {self.names}")
        if not names:
            return
        first = not self.fixed
        self.fixed = tuple(n for n in self.names if n in self.fixed or n in names)
        # Fixed entries keep a zero gradient, so every optimiser leaves them where they are.
        free = torch.tensor([n not in self.fixed for n in self.names], dtype=self.log_params.dtype,
                            device=self.log_params.device)
        self.register_buffer("free_mask", free, persistent=False)
        if first:  # one hook, reading the current mask
            self.log_params.register_hook(lambda grad: grad * self.free_mask)

    @property
    def params(self) -> torch.Tensor:
        """Clamped positive values ``(P,)``, in storage order."""
        return positive(self.log_params)

    def value(self, name: str) -> torch.Tensor:
        return self.params[self.names.index(name)]

    @property
    def noise(self) -> torch.Tensor:
        """Diagonal noise variance ``1 / beta``."""
        return 1.0 / self.params[-1]

    def cross(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Noise-free covariance ``(..., M, N)`` between ``a (..., M, d)`` and ``b (..., N, d)``."""
        raise NotImplementedError

    def diag(self, a: torch.Tensor) -> torch.Tensor:
        """Noise-free prior variance ``k(a_i, a_i)``, shape ``(..., M)``."""
        raise NotImplementedError

    def wide_cross(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """:meth:`cross` for ``a (M, d)``, ``b (N, d)`` with many more columns than rows (the sparse
        bound's ``K_MN``), differentiable, in as few passes over the result as autograd allows."""
        return self.cross(a, b)

    @torch.no_grad()
    def predict_cross(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """:meth:`cross` for ``a (M, d)``, ``b (N, d)`` without autograd, in as few passes over
        the ``(M, N)`` result as possible (the cost of batched prediction)."""
        return self.cross(a, b)

    def matrix(self, a: torch.Tensor) -> torch.Tensor:
        """Training Gram matrix ``(N, N)`` of ``a (N, d)`` with the noise on its diagonal."""
        return gram_matrix(a, noise=self.noise, **self._gram_parts())

    def data_term(self, a: torch.Tensor, targets: torch.Tensor, *, what: str = "kernel matrix") -> torch.Tensor:
        """``0.5 C logdet K + 0.5 tr(B' K^-1 B)`` for ``K = matrix(a)`` and ``targets B (N, C)``,
        factoring K once; see :func:`~torch_gpdm.gram.gp_data_term`."""
        return gp_data_term(a, targets, noise=self.noise, what=what, **self._gram_parts())

    def _gram_parts(self) -> dict[str, torch.Tensor]:
        """``lin``, ``gamma``, ``amp`` for :func:`~torch_gpdm.gram.gram_matrix`."""
        raise NotImplementedError

    def log_prior(self, *, boxed: bool = False) -> torch.Tensor:
        """The original's ``-sum ln theta`` (1/theta priors on the unclamped log values).

        ``boxed=True`` applies it to the clamped values instead: identical inside
        ``[1e-6, 1e6]``, flat outside, so an optimiser is not drawn off to ``ln theta -> -inf``
        where the kernel no longer changes but the unclamped prior keeps growing."""
        log_params = self.log_params.clamp(LOG_LOWER, LOG_UPPER) if boxed else self.log_params
        return -log_params.sum()

    @torch.no_grad()
    def project_to_box(self) -> None:
        """Clamp the stored log values into ``[ln 1e-6, ln 1e6]`` (no change to the kernel)."""
        self.log_params.clamp_(LOG_LOWER, LOG_UPPER)


class RBFKernel(Kernel):
    """``amp * exp(-gamma/2 |a - b|^2)``; parameters ``[gamma, amp, beta]``."""

    names = ("gamma", "amp", "beta")
    defaults = (1.0, 1.0, math.e)

    def cross(self, a, b):
        gamma, amp, _ = self.params
        return amp * torch.exp(-0.5 * gamma * squared_distances(a, b))

    def diag(self, a):
        return self.params[1].expand(a.shape[:-1])

    def _gram_parts(self):
        gamma, amp, _ = self.params
        return {"gamma": gamma, "amp": amp}

    @torch.no_grad()
    def predict_cross(self, a, b):
        gamma, amp, _ = self.params
        return _rbf_predict_cross(a, b, gamma, amp)

    def wide_cross(self, a, b):
        gamma, amp, _ = self.params
        left, right = _rbf_exponent_factors(a, b, gamma, amp)
        return torch.exp(left @ right.T)  # exponent in one thin matmul: two passes forward, three back


class LinearKernel(Kernel):
    """``lin * a . b``; parameters ``[lin, beta]``."""

    names = ("lin", "beta")
    defaults = (0.9, math.e)

    def cross(self, a, b):
        return self.params[0] * (a @ b.transpose(-1, -2))

    def diag(self, a):
        return self.params[0] * (a * a).sum(-1)

    def _gram_parts(self):
        return {"lin": self.params[0]}


class LinearRBFKernel(Kernel):
    """``lin * a . b + amp * exp(-gamma/2 |a - b|^2)``; parameters ``[lin, gamma, amp, beta]``
    (the original's storage order: the paper's alpha_1 is ``amp``, stored third)."""

    names = ("lin", "gamma", "amp", "beta")
    defaults = (0.9, 1.0, 0.1, math.e)

    def cross(self, a, b):
        lin, gamma, amp, _ = self.params
        return lin * (a @ b.transpose(-1, -2)) + amp * torch.exp(-0.5 * gamma * squared_distances(a, b))

    def diag(self, a):
        lin, _, amp, _ = self.params
        return lin * (a * a).sum(-1) + amp

    def _gram_parts(self):
        lin, gamma, amp, _ = self.params
        return {"lin": lin, "gamma": gamma, "amp": amp}

    @torch.no_grad()
    def predict_cross(self, a, b):
        lin, gamma, amp, _ = self.params
        return _rbf_predict_cross(a, b, gamma, amp).addmm_(a, b.T, alpha=float(lin))

    def wide_cross(self, a, b):
        lin, gamma, amp, _ = self.params
        left, right = _rbf_exponent_factors(a, b, gamma, amp)
        return torch.exp(left @ right.T) + (lin * a) @ b.T


#: dynamics kernels by user-facing name and by the original code's ``modelType(3)``
DYNAMICS_KERNELS = {"rbf": RBFKernel, "linear": LinearKernel, "linear+rbf": LinearRBFKernel}
WANG_KERNEL_CODES = {1: "rbf", 2: "linear", 5: "linear+rbf"}


def dynamics_kernel_name(name) -> str:
    """The canonical name of a dynamics kernel (``"linear+rbf"``, ``"rbf"``, ``"linear"``)."""
    key = name.lower().replace(" ", "") if isinstance(name, str) else None
    if key not in DYNAMICS_KERNELS:
        raise ValueError(
            f"unknown dynamics kernel {name!r}; choose one of {sorted(DYNAMICS_KERNELS)} "
            f"(the original's codes {sorted(WANG_KERNEL_CODES)} go through GPDM.from_wang)"
        )
    return key


def dynamics_kernel(name: str, params=None, *, dtype=torch.float64, device=None) -> Kernel:
    """Build a dynamics kernel by name (``"linear+rbf"``, ``"rbf"``, ``"linear"``)."""
    return DYNAMICS_KERNELS[dynamics_kernel_name(name)](params, dtype=dtype, device=device)
