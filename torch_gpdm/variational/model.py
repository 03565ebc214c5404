"""VGPDS: the variational GP dynamical system (Damianou, Titsias & Lawrence, NeurIPS 2011).

A Bayesian GP-LVM whose latents carry a temporal GP prior (:mod:`.temporal`): the latent
trajectory of each sequence is integrated out under a Gaussian ``q(X)``, and the observation GP
``Y = f(X) + noise`` (ARD RBF kernel, noise precision ``beta``) under ``M`` inducing inputs, with
Titsias' collapsed bound (Titsias & Lawrence, AISTATS 2010):

    F = -ND/2 log 2pi + ND/2 log beta - D/2 log det B - beta/2 |Y|^2 + beta^2/2 |c|^2
        - beta D/2 sum_n psi0_n + beta D/2 tr(A),      the bound is  F - KL(q(X) || p(X)),

``L L' = K_MM``, ``A = L^-1 Psi2 L^-T``, ``B = L_B L_B' = I + beta A``, ``c = L_B^-1 L^-1 Psi1' Y``
(the psi statistics of :mod:`.psi`). Every parameter is learned by autograd and L-BFGS.

Where it differs from the GPDM: the GPDM fits one point per frame and a GP on its one-step map; this
model averages over the latents, which shapes a latent space where part of a frame's columns pins
its latent down (the CMU-35 missing-data benchmark, ``benchmarks/bench_cmu35_missing.py``). It is
an inducing-point model throughout: O(N M^2 q) per evaluation, O(N M^2 / 2) memory for the
gradient of ``Psi2``.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field

import torch
from torch import nn
from tqdm.auto import tqdm

from ..checkpoint import VGPDS_FORMAT
from ..checkpoint import read as read_checkpoint
from ..checkpoint import write as write_checkpoint
from ..errors import CheckpointError, GPDMNumericalError
from ..lbfgs import LBFGS, GuardedClosure
from ..linalg import safe_cholesky
from ..model import as_sequences, non_finite, pca_latents
from .psi import InducingPairs, rbf_psi_statistics
from .temporal import SequenceLayout, temporal_kernel, temporal_posterior

__all__ = ["VGPDS", "VGPDSHistory"]

log = logging.getLogger(__name__)

#: jitter on K_MM relative to the kernel variance (VGPDS's base kernel carries a white term for this)
INDUCING_JITTER = 1e-6
#: initial values, VGPDS's CMU settings: beta = 1 / (0.01 var(Y)), lambda giving S ~ 0.1
INITIAL_SIGNAL_TO_NOISE, INITIAL_LAMBDA = 100.0, 10.0


@dataclass
class VGPDSHistory:
    """``bound`` after each block of iterations (the first entry at the start), the number of
    objective ``evaluations`` and of evaluations that failed numerically (retried by the line search)."""

    bound: list[float] = field(default_factory=list)
    evaluations: int = 0
    failed_evaluations: int = 0


class VGPDS(nn.Module):
    """VGPDS over one or more sequences (module docstring).

    Args:
        Y: an ``(N, D)`` array/tensor or a list of ``(T_i, D)`` sequences (each its own temporal prior).
        latent_dim: ``q`` (default 6; the ARD lengthscales switch off the dimensions the data do not
            need. VGPDS's own CMU-35 settings, q = 9 among them, reached a far lower bound here: -125k
            against -77k).
        inducing: ``M`` inducing inputs (default 100), a random subset of the initial latent means.
        temporal_lengthscale: the temporal prior's initial lengthscale, in frames (learned).
        seed: for the inducing subset.
        dtype, device: default float64 on the data's device.

    Parameters (positive ones as logs): ``latent_centre (N, q)`` (``mubar``), ``latent_log_lambda
    (N, q)``, ``inducing_inputs (M, q)``, ``log_lengthscales (q,)``, ``log_variance``,
    ``log_precision`` (beta), and the temporal prior's ``log_temporal_lengthscale``.
    Buffers: ``Y`` (centred), ``mean``.
    """

    def __init__(self, Y, latent_dim: int = 6, inducing: int = 100, *, temporal_lengthscale: float = 5.0,
                 seed: int = 0, dtype=None, device=None):
        super().__init__()
        sequences, dtype, device = as_sequences(Y, dtype, device)
        stacked = torch.cat(sequences)
        frames, data_dim = stacked.shape
        if not isinstance(latent_dim, int) or not 1 <= latent_dim < data_dim:
            raise ValueError(f"latent_dim must be a whole number in [1, D={data_dim}), got {latent_dim!r}")
        if not isinstance(inducing, int) or inducing < 1:
            raise ValueError(f"inducing must be a positive whole number, got {inducing!r}")
        if inducing > frames:
            warnings.warn(f"{inducing} inducing inputs for {frames} frames: using {frames}", UserWarning, stacklevel=2)
            inducing = frames
        if not temporal_lengthscale > 0:
            raise ValueError(f"temporal_lengthscale must be positive (frames), got {temporal_lengthscale!r}")
        mean = stacked.mean(0)
        centred = stacked - mean
        if not bool((centred.std(0) > 0).any()):
            raise ValueError(f"every one of the {data_dim} data columns is constant over the {frames} frames")
        self.register_buffer("Y", centred)
        self.register_buffer("mean", mean)
        self.layout = SequenceLayout([len(s) for s in sequences], device=device)
        self.pairs = InducingPairs(inducing, device=device)

        def log(value):
            return nn.Parameter(torch.tensor(math.log(value), dtype=dtype, device=device))

        self.log_temporal_lengthscale = log(temporal_lengthscale)
        start = pca_latents(centred, latent_dim)
        start = start / start.std(0).clamp_min(torch.finfo(dtype).eps)
        self.latent_centre = nn.Parameter(self._centre_for(start))
        self.latent_log_lambda = nn.Parameter(torch.full_like(start, math.log(INITIAL_LAMBDA)))
        generator = torch.Generator().manual_seed(seed)
        chosen = torch.randperm(frames, generator=generator)[:inducing].to(device)
        self.inducing_inputs = nn.Parameter(start[chosen].clone())
        self.log_lengthscales = nn.Parameter(torch.full((latent_dim,), math.log(2.0), dtype=dtype, device=device))
        self.log_variance = log(1.0)
        self.log_precision = log(INITIAL_SIGNAL_TO_NOISE / float(centred.var()))

    # ---- sizes and constrained views
    @property
    def n_frames(self) -> int:
        return self.Y.shape[0]

    @property
    def data_dim(self) -> int:
        return self.Y.shape[1]

    @property
    def latent_dim(self) -> int:
        return self.latent_centre.shape[1]

    def temporal_prior(self, steps: int) -> torch.Tensor:
        """``K_t (steps, steps)`` of the latents' temporal prior."""
        return temporal_kernel(steps, torch.exp(self.log_temporal_lengthscale))

    def _centre_for(self, means: torch.Tensor) -> torch.Tensor:
        """``mubar`` with ``(K_t + 1e-3 I) mubar = means`` per training sequence: regularised, since
        ``K_t`` is near singular (its jitter is 1e-6) and an exact solve would start ``mubar`` far out."""
        layout = self.layout
        kernel = self.temporal_prior(layout.longest).detach()
        eye = torch.eye(layout.longest, dtype=kernel.dtype, device=kernel.device)
        centre = torch.empty_like(means)
        for row, n in enumerate(layout.lengths):
            rows = layout.index[row, :n]
            centre[rows] = torch.cholesky_solve(means[rows], torch.linalg.cholesky(kernel[:n, :n] + 1e-3 * eye[:n, :n]))
        return centre

    def latent_posterior(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The training latents' ``q(X)``: means, variances ``(N, q)`` and its KL from the prior."""
        return temporal_posterior(self.latent_centre, self.latent_log_lambda, self.layout,
                                  self.temporal_prior(self.layout.longest))

    def _inducing_factor(self) -> torch.Tensor:
        inducing, lengthscales = self.inducing_inputs, torch.exp(self.log_lengthscales)
        gram = torch.exp(self.log_variance) * torch.exp(
            -0.5 * (((inducing[:, None] - inducing[None]) / lengthscales) ** 2).sum(-1))
        eye = torch.eye(len(inducing), dtype=gram.dtype, device=gram.device)
        return safe_cholesky(gram + INDUCING_JITTER * torch.exp(self.log_variance) * eye,
                             what="VGPDS kernel at the inducing inputs (K_MM)")

    def psi_statistics(self, means, variances, *, per_frame: bool = False):
        """:func:`~.psi.rbf_psi_statistics` of this model's kernel at inputs ``N(means, variances)``."""
        return rbf_psi_statistics(means, variances, self.inducing_inputs, torch.exp(self.log_lengthscales),
                                  torch.exp(self.log_variance), self.pairs, per_frame=per_frame)

    def bound(self) -> torch.Tensor:
        """The variational lower bound on ``log p(Y)`` (module docstring), differentiable."""
        return self.bound_terms()[0]

    def bound_terms(self) -> tuple[torch.Tensor, dict]:
        """The bound and the pieces prediction reuses (:func:`collapsed_bound`'s)."""
        means, variances, kl = self.latent_posterior()
        psi1, psi2 = self.psi_statistics(means, variances)
        factor = self._inducing_factor()
        variance_total = self.n_frames * torch.exp(self.log_variance)
        data, parts = collapsed_bound(self.Y, variance_total, psi1, psi2, factor, self.log_precision)
        return data - kl, parts

    # ---- checkpoints
    def save(self, path, *, metadata: dict | None = None):
        """Write a versioned checkpoint atomically (:mod:`torch_gpdm.checkpoint`, format
        ``torch-gpdm/vgpds``): the config, every parameter and the (centred) data."""
        state = self.state_dict()
        bad = non_finite(state)
        if bad:
            raise ValueError(f"the model's {', '.join(bad)} hold NaN or inf; not saving it")
        config = {"latent_dim": self.latent_dim, "inducing": int(self.inducing_inputs.shape[0]),
                  "lengths": list(self.layout.lengths), "dtype": str(self.Y.dtype).removeprefix("torch.")}
        return write_checkpoint(path, config, state, metadata=metadata, kind=VGPDS_FORMAT)

    @classmethod
    def load(cls, path, *, map_location=None) -> VGPDS:
        """Rebuild a model saved by :meth:`save`, bit for bit (no arbitrary unpickling)."""
        payload = read_checkpoint(path, kind=VGPDS_FORMAT)
        config, state = payload["config"], payload["state"]
        try:
            centred = state["Y"]
            pieces = list(torch.split(centred, [int(n) for n in config["lengths"]]))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = cls(pieces, latent_dim=int(config["latent_dim"]), inducing=int(config["inducing"]),
                            dtype=getattr(torch, config["dtype"]))
            model.load_state_dict(state)
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as error:
            raise CheckpointError(f"{path}: checkpoint contents do not rebuild a VGPDS ({error})") from error
        model.metadata = dict(payload.get("metadata", {}))
        return model.to(map_location) if map_location is not None else model

    # ---- fitting
    def fit(self, iterations: int = 1000, *, fixed_noise_iterations: int = 200, tol: float = 1e-7,
            block: int = 10, progress: bool = False) -> VGPDSHistory:
        """Maximise the bound by L-BFGS: first ``fixed_noise_iterations`` with the noise precision
        fixed (VGPDS's initialisation, so the latents explain the data before the noise can), then up
        to ``iterations`` with everything free, stopping when ``block`` iterations gain less than
        ``tol (1 + |bound|)``. Returns the history; the model is updated in place."""
        if iterations < 0 or fixed_noise_iterations < 0 or block < 1:
            raise ValueError(f"iterations, fixed_noise_iterations must be >= 0 and block >= 1, got "
                             f"{iterations}, {fixed_noise_iterations}, {block}")
        history = VGPDSHistory()
        with torch.no_grad():
            start = float(self.bound())
        if not math.isfinite(start):
            raise GPDMNumericalError(f"the VGPDS bound is {start} at the initial parameters: standardise the data")
        history.bound.append(start)
        free = [p for name, p in self.named_parameters() if name != "log_precision"]
        stages = [(free, fixed_noise_iterations), (list(self.parameters()), iterations)]
        bar = tqdm(total=fixed_noise_iterations + iterations, desc="VGPDS fit", disable=not progress, leave=False)
        for params, count in stages:
            if count == 0:
                continue
            optimiser = LBFGS(params, max_iter=min(block, count), history_size=20)
            closure = GuardedClosure(lambda: -self.bound(), params,
                                     errors=(torch.linalg.LinAlgError, GPDMNumericalError))
            done = 0
            while done < count:
                optimiser.step(closure)
                step = min(block, count - done)
                done += step
                bar.update(step)
                current = -optimiser.value  # the bound where the step left the parameters
                previous = history.bound[-1]
                history.bound.append(current)
                if not math.isfinite(current):
                    raise GPDMNumericalError("the VGPDS bound became non-finite; try fewer latent dimensions "
                                             "or inducing inputs")
                if params is stages[-1][0] and current - previous <= tol * (1 + abs(current)):
                    break
            history.evaluations += closure.calls
            history.failed_evaluations += closure.failures
        bar.close()
        log.info("VGPDS fit: bound %.6g -> %.6g in %d evaluations", history.bound[0], history.bound[-1],
                 history.evaluations)
        return history


def collapsed_bound(targets: torch.Tensor, psi0: torch.Tensor, psi1: torch.Tensor, psi2: torch.Tensor,
                    factor: torch.Tensor, log_precision: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Titsias & Lawrence's collapsed bound ``F`` (module docstring) on ``log p(targets (N, D))``.

    Args:
        psi0: ``()`` the sum over frames of ``E[k(x_n, x_n)]``; psi1 ``(N, M)``; psi2 ``(M, M)``.
        factor: ``L (M, M)``, the lower Cholesky factor of ``K_MM``.
        log_precision: ``()`` log beta.
    Returns:
        ``F`` and the pieces prediction reuses (``factor``, ``inner_factor`` = L_B, ``projected`` = c,
        ``precision``).
    """
    precision = torch.exp(log_precision)
    whitened = torch.linalg.solve_triangular(factor, psi2, upper=False)
    inner = torch.linalg.solve_triangular(factor, whitened.T, upper=False)  # A = L^-1 Psi2 L^-T
    eye = torch.eye(inner.shape[0], dtype=inner.dtype, device=inner.device)
    inner_factor = safe_cholesky(eye + precision * inner, what="VGPDS inner matrix I + beta A")
    projected = torch.linalg.solve_triangular(
        inner_factor, torch.linalg.solve_triangular(factor, psi1.T @ targets, upper=False), upper=False)
    frames, dims = targets.shape
    value = (0.5 * frames * dims * (log_precision - math.log(2 * math.pi))
             - dims * torch.log(torch.diagonal(inner_factor)).sum()
             - 0.5 * precision * (targets ** 2).sum() + 0.5 * precision ** 2 * (projected ** 2).sum()
             - 0.5 * precision * dims * psi0 + 0.5 * precision * dims * torch.trace(inner))
    return value, dict(factor=factor, inner_factor=inner_factor, projected=projected, precision=precision)
