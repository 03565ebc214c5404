"""The GPDM module and its exact objective (``docs/gpdm-objective.md`` in shared/).

Rows are frames, columns are dimensions. ``Y (N, D)`` holds all sequences stacked and
mean-subtracted; ``X (N, q)`` the latent positions in the same row order.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from . import checkpoint, predict
from .constraints import to_log
from .dynamics import (
    WANG_INPUT_CODES,
    WANG_OUTPUT_CODES,
    DynamicsIndex,
    DynamicsSpec,
    resolve_balance,
    segment_starts,
)
from .errors import CheckpointError
from .kernels import WANG_KERNEL_CODES, Kernel, RBFKernel, dynamics_kernel, dynamics_kernel_name
from .linalg import safe_cholesky
from .objective import LOG_2PI, W_PRIOR_VARIANCE
from .sparse import INDUCING_INITS, check_inducing_count, collapsed_data_term, column_quadratic_forms, initial_inducing
from .training import fit as fit_model


def as_sequences(data, dtype, device) -> tuple[list[torch.Tensor], torch.dtype, torch.device]:
    """Sequences ``[(T_i, D)]`` from an array, a tensor, a list of them or a MotionData."""
    if hasattr(data, "sequences"):
        data = data.sequences
    if isinstance(data, (torch.Tensor, np.ndarray)) or (
        isinstance(data, Sequence) and len(data) > 0 and not hasattr(data[0], "shape")
    ):
        data = [data]
    if len(data) == 0:
        raise ValueError("no data: give Y as an (N, D) array or a list of (T_i, D) sequences")
    first = data[0]
    if dtype is None:
        dtype = first.dtype if isinstance(first, torch.Tensor) and first.is_floating_point() else torch.float64
    if device is None:
        device = first.device if isinstance(first, torch.Tensor) else torch.device("cpu")
    sequences = []
    for i, seq in enumerate(data):
        tensor = torch.as_tensor(np.asarray(seq) if not isinstance(seq, torch.Tensor) else seq)
        tensor = tensor.to(dtype=dtype, device=device)
        if tensor.ndim != 2 or tensor.shape[0] == 0 or tensor.shape[1] == 0:
            raise ValueError(f"sequence {i} must be a non-empty (T, D) array, got shape {tuple(tensor.shape)}")
        if not torch.isfinite(tensor).all():
            bad = (~torch.isfinite(tensor)).any(dim=1).nonzero().flatten().tolist()
            raise ValueError(
                f"sequence {i} has NaN/inf in {len(bad)} frames (first: {bad[:5]}); choose a gap policy "
                "when loading (gaps='split' or 'interpolate') or remove those frames"
            )
        sequences.append(tensor)
    dims = {seq.shape[1] for seq in sequences}
    if len(dims) != 1:
        raise ValueError(f"all sequences must have the same number of columns, got {sorted(dims)}")
    return sequences, dtype, device


def pca_latents(centered: torch.Tensor, latent_dim: int) -> torch.Tensor:
    """Whitened PCA ``X = Y U_q diag(1/sqrt(eig_q))`` of mean-subtracted ``Y (N, D)`` (the
    original's initialisation; eigenvalues of the unbiased covariance)."""
    n = centered.shape[0]
    covariance = centered.T @ centered / max(n - 1, 1)
    eigenvalues, eigenvectors = torch.linalg.eigh(covariance)
    order = torch.argsort(eigenvalues, descending=True)[:latent_dim]
    scale = eigenvalues[order].clamp_min(torch.finfo(centered.dtype).eps * eigenvalues.max())
    basis = eigenvectors[:, order]
    # eigh's signs are arbitrary: make each component's largest loading positive, for repeatability.
    signs = torch.sign(basis.gather(0, basis.abs().argmax(0, keepdim=True))).squeeze(0)
    return centered @ (basis * signs) / scale.sqrt()


class GPDM(nn.Module):
    """Gaussian Process Dynamical Model (Wang, Fleet & Hertzmann, TPAMI 2008).

    Args:
        Y: observations, an ``(N, D)`` array/tensor, a list of ``(T_i, D)`` sequences of
            different lengths, or a ``MotionData``.
        latent_dim: ``q``, the latent dimension (must be < D).
        order: 1 (``u_t = x_{t-1}``) or 2 (``u_t = [x_{t-1}, x_{t-2}]``).
        output: ``"velocity"`` (``v_t = x_t - x_{t-1}``) or ``"position"``.
        kernel: dynamics kernel, ``"linear+rbf"``, ``"rbf"`` or ``"linear"``.
        inputs: ``"stacked"`` or ``"difference"`` (``[x_{t-1}, x_{t-1}-x_{t-2}]``; order 2 only).
        X: initial latents ``(N, q)``; default whitened PCA.
        theta, thetad, w: initial hyperparameters in the original's storage order; default
            the original's ``[1, 1, e]``, ``[0.9, 1, 0.1, e]`` (linear+RBF) and ``w = 1``.
        center: subtract column means (kept in ``mean`` and added back on prediction).
        channels: optional names of the D columns, kept in checkpoints.
        inducing: ``M``, the number of inducing points of a sparse GPDM (Titsias' collapsed bound
            for both GPs, :mod:`torch_gpdm.sparse`): O(N M^2) per evaluation instead of O(N^3).
            ``None`` (default): exact. ``M >= N`` falls back to exact with a warning; the
            dynamics GP uses ``min(M, pairs)``.
        inducing_init: ``"kmeans"`` (k-means centres of the initial latents and dynamics inputs)
            or ``"subset"`` (evenly spaced rows).
        learn_inducing: optimise the inducing inputs with the latents (default) or keep them fixed.
        dtype, device: default float64 (or a float tensor's dtype) on the data's device.

    Parameters (all positive ones stored as logs): ``X``, ``obs_kernel.log_params``
    (``[gamma, amp, beta]``, amp fixed at 1 as in the original), ``dyn_kernel.log_params``,
    ``log_w``; sparse models also ``Z_obs (M, q)`` and ``Z_dyn (M', order*q)``, the inducing inputs.
    Buffers: ``Y`` (centered), ``mean``, ``lengths``.
    """

    def __init__(
        self,
        Y,
        latent_dim: int = 3,
        *,
        order: int = 2,
        output: str = "velocity",
        kernel: str = "linear+rbf",
        inputs: str = "stacked",
        X=None,
        theta=None,
        thetad=None,
        w=None,
        center: bool = True,
        mean=None,
        channels: Sequence[str] | None = None,
        inducing: int | None = None,
        inducing_init: str = "kmeans",
        learn_inducing: bool = True,
        dtype: torch.dtype | None = None,
        device=None,
    ):
        super().__init__()
        sequences, dtype, device = as_sequences(Y, dtype, device)
        stacked = torch.cat(sequences, dim=0)
        n_frames, data_dim = stacked.shape
        if isinstance(latent_dim, bool) or not float(latent_dim).is_integer():
            raise ValueError(f"latent dimension must be a whole number, got {latent_dim!r}")
        latent_dim = int(latent_dim) if X is None else int(np.shape(X)[-1])
        if not 1 <= latent_dim < data_dim:
            raise ValueError(
                f"latent dimension must be at least 1 and below the data dimension D={data_dim}, got {latent_dim}"
            )
        self.spec = DynamicsSpec(order=order, output=output, inputs=inputs)
        self.kernel_name = dynamics_kernel_name(kernel)
        lengths = [seq.shape[0] for seq in sequences]
        self.index = DynamicsIndex.build(lengths, order, device=device)

        if mean is None:
            mean = stacked.mean(dim=0) if center else torch.zeros(data_dim, dtype=dtype, device=device)
        else:
            mean = torch.as_tensor(np.asarray(mean, dtype=np.float64)).reshape(-1).to(dtype=dtype, device=device)
            if mean.numel() != data_dim:
                raise ValueError(f"mean must have D={data_dim} entries, got {mean.numel()}")
        # center=False means Y is already mean-subtracted (the original's storage); mean is kept.
        centered = stacked - mean if center else stacked
        spread = centered.std(dim=0) if n_frames > 1 else torch.zeros(data_dim, dtype=dtype, device=device)
        # constant: no spread on the data's own scale (tiny-scale data is not constant, only small)
        largest = float(spread.max()) if spread.numel() else 0.0
        if not math.isfinite(largest) or largest > 1e100:
            raise ValueError(f"the data vary by up to {largest:.3g} (standard deviation): too large for the kernels "
                             "(their squared distances overflow); rescale the data (e.g. to cm, mm or degrees)")
        constant = ((spread <= 1e-12 * (1.0 + mean.abs())) & (spread <= 1e-9 * largest)).nonzero().flatten().tolist()
        if X is None and n_frames > 1 and len(constant) == data_dim:
            raise ValueError(f"every one of the {data_dim} data columns is constant over the {n_frames} frames: "
                             "there is no motion to model (check the file, or the columns / markers chosen)")
        if 0 < largest < 1e-6 or largest > 1e8:
            warnings.warn(
                f"the data's columns vary by at most {largest:.3g} (standard deviation): the kernels' noise floor and "
                "initial values assume roughly unit-scale data, so the fit may be poor; rescale the data "
                "(e.g. to cm, mm or degrees)",
                UserWarning,
                stacklevel=2,
            )
        if constant:
            names = [channels[i] for i in constant] if channels else constant
            warnings.warn(
                f"{len(constant)} constant data columns carry no information and only slow the fit: {names}",
                UserWarning,
                stacklevel=2,
            )
        self.register_buffer("Y", centered)
        self.register_buffer("mean", mean)
        self.register_buffer("lengths", torch.tensor(lengths, dtype=torch.long, device=device))
        self.channels = list(channels) if channels is not None else None
        if self.channels is not None and len(self.channels) != data_dim:
            raise ValueError(f"got {len(self.channels)} channel names for D={data_dim} columns")

        if X is None:
            X = pca_latents(centered, latent_dim)
        X = torch.as_tensor(X if isinstance(X, torch.Tensor) else np.asarray(X, dtype=np.float64))
        X = X.to(dtype=dtype, device=device)
        if X.shape != (n_frames, latent_dim):
            raise ValueError(f"X must have shape (N, q) = {(n_frames, latent_dim)}, got {tuple(X.shape)}")
        if not torch.isfinite(X).all():
            raise ValueError("initial latent positions X contain NaN or inf")
        self.X = nn.Parameter(X.clone())
        self.obs_kernel = RBFKernel(theta, fixed=("amp",), dtype=dtype, device=device)
        self.dyn_kernel: Kernel = dynamics_kernel(self.kernel_name, thetad, dtype=dtype, device=device)
        w = torch.ones(data_dim) if w is None else w
        log_w = to_log(w, name="w", dtype=dtype, device=device)
        if log_w.numel() != data_dim:
            raise ValueError(f"w must have D={data_dim} entries, got {log_w.numel()}")
        self.log_w = nn.Parameter(log_w)
        self._init_inducing(check_inducing_count(inducing), inducing_init, learn_inducing)
        #: this process's share of frames and pairs in data-parallel training (torch_gpdm.distributed)
        self.shard = None

    def _init_inducing(self, count: int | None, method: str, learn: bool) -> None:
        """``Z_obs``/``Z_dyn`` for a sparse model (``None`` for an exact one)."""
        if method not in INDUCING_INITS:
            raise ValueError(f"inducing_init must be one of {INDUCING_INITS}, got {method!r}")
        if count is not None and count >= self.n_frames:
            warnings.warn(f"{count} inducing points for {self.n_frames} frames: no saving over the exact GPDM, "
                          "which is used instead", UserWarning, stacklevel=3)
            count = None
        self.register_parameter("Z_obs", None)
        self.register_parameter("Z_dyn", None)
        if count is None:
            return
        inputs, _ = self.dynamics_pairs()
        with torch.no_grad():
            self.Z_obs = nn.Parameter(initial_inducing(self.X, count, method=method), requires_grad=learn)
            self.Z_dyn = nn.Parameter(initial_inducing(inputs, min(count, inputs.shape[0]), method=method),
                                      requires_grad=learn)

    # ------------------------------------------------------------------ sizes
    @property
    def n_frames(self) -> int:
        return self.Y.shape[0]

    @property
    def data_dim(self) -> int:
        return self.Y.shape[1]

    @property
    def latent_dim(self) -> int:
        return self.X.shape[1]

    @property
    def segments(self) -> list[int]:
        """0-based first row of each sequence."""
        return segment_starts(self.lengths.tolist())

    @property
    def w(self) -> torch.Tensor:
        """Per-dimension scale weights ``(D,)``."""
        return torch.exp(self.log_w)

    @property
    def inducing(self) -> int | None:
        """``M``, the observation GP's inducing points; ``None`` for the exact model."""
        return None if self.Z_obs is None else self.Z_obs.shape[0]

    def hyperparameters(self) -> list[nn.Parameter]:
        """Kernel log-hyperparameters optimised by gradient (w is set in closed form), and the
        inducing inputs of a sparse model when they are learned."""
        inducing = [z for z in (self.Z_obs, self.Z_dyn) if z is not None and z.requires_grad]
        return [self.obs_kernel.log_params, self.dyn_kernel.log_params, *inducing]

    def _data_term(self, kernel, inputs, targets, inducing, what: str, rows: slice | None = None) -> torch.Tensor:
        if inducing is None:
            return kernel.data_term(inputs, targets, what=what)
        if self.shard is None:
            return collapsed_data_term(kernel, inputs, targets, inducing, what=what)
        return collapsed_data_term(kernel, inputs[rows], targets[rows], inducing, what=what, reduce=self.shard.reduce)

    # ------------------------------------------------------------- objective
    def dynamics_pairs(self, latents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Dynamics inputs ``U (Np, order*q)`` and outputs ``V (Np, q)``."""
        return self.index.pairs(self.X if latents is None else latents, self.spec)

    def log_posterior_terms(self, balance=1.0, *, boxed_priors: bool = False) -> dict[str, torch.Tensor]:
        """The objective's parts: ``L_Y`` (observation GP with w and theta priors), ``L_dyn``
        (dynamics GP with the initial-state priors, not balanced), ``thetad_prior``,
        and ``objective = -(L_Y + lambda L_dyn + thetad_prior)``.

        ``boxed_priors`` (used while fitting) applies the 1/theta priors to the clamped
        hyperparameters; inside ``[1e-6, 1e6]`` the value is the same."""
        lam = resolve_balance(balance, self.data_dim, self.latent_dim)
        X, Y = self.X, self.Y
        n, d, q = self.n_frames, self.data_dim, self.latent_dim
        w = self.w

        frames, pairs = (self.shard.frames, self.shard.pairs) if self.shard is not None else (None, None)
        data_y = self._data_term(self.obs_kernel, X, Y * w, self.Z_obs, "observation kernel K_Y", frames)
        log_lik_y = -0.5 * d * n * LOG_2PI - data_y
        log_lik_y = log_lik_y + n * self.log_w.sum() + self.obs_kernel.log_prior(boxed=boxed_priors)
        log_lik_y = log_lik_y + d * math.log(2.0) - 0.5 * d * math.log(2.0 * math.pi * W_PRIOR_VARIANCE)
        log_lik_y = log_lik_y - 0.5 / W_PRIOR_VARIANCE * (w * w).sum()

        inputs, outputs = self.dynamics_pairs()
        data_x = self._data_term(self.dyn_kernel, inputs, outputs, self.Z_dyn, "dynamics kernel K_X", pairs)
        n_pairs, n_seq = outputs.shape[0], self.lengths.numel()
        log_lik_dyn = -0.5 * q * n_pairs * LOG_2PI - data_x
        first = X[self.index.starts]
        log_lik_dyn = log_lik_dyn - 0.5 * n_seq * q * LOG_2PI - 0.5 * (first * first).sum()
        if self.spec.order == 2:
            step = X[self.index.starts + 1] - first
            log_lik_dyn = log_lik_dyn - 0.5 * n_seq * q * LOG_2PI - 0.5 * (step * step).sum()
        thetad_prior = self.dyn_kernel.log_prior(boxed=boxed_priors)
        objective = -(log_lik_y + lam * log_lik_dyn + thetad_prior)
        return {"L_Y": log_lik_y, "L_dyn": log_lik_dyn, "thetad_prior": thetad_prior, "objective": objective}

    def neg_log_posterior(self, balance=1.0, *, boxed_priors: bool = False) -> torch.Tensor:
        """The GPDM objective ``-(L_Y + L_X)`` as a scalar tensor (differentiable)."""
        return self.log_posterior_terms(balance, boxed_priors=boxed_priors)["objective"]

    forward = neg_log_posterior

    @torch.no_grad()
    def update_w(self) -> torch.Tensor:
        """Set each weight in closed form, ``w_d^2 = N / (y_d' K_Y^-1 y_d + 1/kappa^2)``; returns w.
        (Sparse: ``(Q + s2 I)^-1`` for ``K_Y^-1``, the bound's own maximiser: its trace term has no w.)"""
        if self.Z_obs is None:
            factor = safe_cholesky(self.obs_kernel.matrix(self.X), what="observation kernel K_Y")
            quad = (self.Y * torch.cholesky_solve(self.Y, factor)).sum(dim=0)
        else:
            rows = self.shard.frames if self.shard is not None else slice(None)
            quad = column_quadratic_forms(self.obs_kernel, self.X[rows], self.Y[rows], self.Z_obs,
                                          what="observation kernel K_Y",
                                          reduce=self.shard.reduce if self.shard is not None else None)
        w_sq = self.n_frames / (quad + 1.0 / W_PRIOR_VARIANCE)
        self.log_w.copy_(0.5 * torch.log(w_sq))
        return self.w

    # ------------------------------------------------ training, prediction, reuse
    def fit(self, **options):
        """Fit in place; returns ``FitResult(model, history)``. See :func:`torch_gpdm.training.fit`."""
        return fit_model(self, **options)

    def motion_prior(self):
        """A :class:`~torch_gpdm.predict.MotionPrior` (batched one-step predictive) of this model."""
        return predict.MotionPrior(self)

    def mean_trajectory(self, steps: int, start=None, **options) -> torch.Tensor:
        """Mean prediction of ``steps`` new latent states ``(steps, q)``; default start: the end of
        the training data. A rollout that diverges raises :class:`GPDMNumericalError` (see
        :func:`torch_gpdm.predict.simulate`)."""
        return predict.mean_trajectory(self, steps, start=start, **options)

    def simulate(self, steps: int, *, start=None, samples: int | None = 1, generator=None, **options) -> torch.Tensor:
        """Stochastic latent trajectories ``(samples, steps, q)``; see :func:`torch_gpdm.predict.simulate`."""
        return predict.simulate(self, steps, start=start, samples=samples, generator=generator, **options)

    def project(self, latents, *, with_variance: bool = True):
        """Observation mean and variance ``(..., D)`` in the data's units at ``latents (..., q)``."""
        return predict.project(self, latents, with_variance=with_variance)

    def config(self) -> dict:
        """The plain values that, with the ``state_dict``, rebuild this model (a checkpoint's config)."""
        return {
            "latent_dim": self.latent_dim,
            "order": self.spec.order,
            "output": self.spec.output,
            "inputs": self.spec.inputs,
            "kernel": self.kernel_name,
            "lengths": self.lengths.tolist(),
            "channels": self.channels,
            "dtype": str(self.X.dtype).removeprefix("torch."),
            "inducing": self.inducing,
            "learn_inducing": bool(self.Z_obs.requires_grad) if self.Z_obs is not None else None,
        }

    def save(self, path, *, metadata: dict | None = None):
        """Write a versioned checkpoint atomically; see :mod:`torch_gpdm.checkpoint`.

        Raises:
            ValueError: a parameter or buffer holds NaN or inf (a model that could only give NaN).
        """
        state = self.state_dict()
        bad = non_finite(state)
        if bad:
            raise ValueError(f"the model's {', '.join(bad)} hold NaN or inf; not saving a model that cannot predict "
                             "(refit it, e.g. with a smaller learning step or scaled data)")
        return checkpoint.write(path, self.config(), state, metadata=metadata)

    @classmethod
    def load(cls, path, *, map_location=None) -> GPDM:
        """Rebuild a model saved by :meth:`save` (no arbitrary unpickling); parameters and buffers
        are restored bit for bit."""
        payload = checkpoint.read(path)
        try:
            model = cls._rebuild(payload["config"], payload["state"])
        except CheckpointError as error:
            raise CheckpointError(f"{path}: {error}") from None
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as error:
            raise CheckpointError(f"{path}: checkpoint contents do not rebuild a GPDM ({error})") from error
        model.metadata = dict(payload.get("metadata", {}))
        return model.to(map_location) if map_location is not None else model

    @classmethod
    def _rebuild(cls, config: dict, state: dict) -> GPDM:
        _check_state(config, state)
        state = {k: v.contiguous() if isinstance(v, torch.Tensor) else v for k, v in state.items()}
        Y, X = state["Y"], state["X"]
        if X.ndim != 2 or X.shape[1] != config["latent_dim"]:
            raise ValueError(f"stored latents have shape {tuple(X.shape)} but the config says q={config['latent_dim']}")
        with warnings.catch_warnings():
            # Warnings about the data (constant columns) were given when the model was first built.
            warnings.simplefilter("ignore", UserWarning)
            model = cls(
                list(torch.split(Y, list(config["lengths"]))),
                order=config["order"],
                output=config["output"],
                kernel=config["kernel"],
                inputs=config["inputs"],
                X=X,
                center=False,
                mean=state["mean"].to(torch.float64).numpy(),
                channels=config["channels"],
                # the stored inducing inputs replace these (a subset is the cheapest start)
                inducing=config.get("inducing"),
                inducing_init="subset",
                learn_inducing=bool(config.get("learn_inducing", True)),
                dtype=getattr(torch, config["dtype"]),
            )
        if config.get("inducing") is not None and model.inducing is None:
            raise ValueError(f"the config has {config['inducing']} inducing points for {model.n_frames} frames")
        model.load_state_dict(state, strict=True)
        return model

    # ---------------------------------------------------- the original's arrays
    @property
    def wang_model_type(self) -> tuple[int, int, int]:
        first = {(2, "stacked"): 0, (2, "difference"): 1, (1, "stacked"): 2}[(self.spec.order, self.spec.inputs)]
        second = 1 if self.spec.output == "velocity" else 0
        third = {name: code for code, name in WANG_KERNEL_CODES.items()}[self.kernel_name]
        return first, second, third

    @classmethod
    def from_wang(cls, Y, X, theta, thetad, w, segments, model_type, *, mean=None, dtype=torch.float64, device=None):
        """A model from arrays stored as the original MATLAB code stores them.

        ``Y (N, D)`` already mean-subtracted, ``X (N, q)``, ``theta (3,)``, ``thetad``,
        ``w (D,)``, ``segments`` the 1-based first row of each sequence, ``model_type`` the
        original triple such as ``(0, 1, 5)`` (second order, velocity output, linear+RBF)."""
        raw = np.asarray(model_type, dtype=np.float64).ravel()
        if raw.size != 3 or not np.all(raw == np.round(raw)):
            raise ValueError(f"model_type must be a triple of whole numbers like (0, 1, 5), got {raw.tolist()}")
        code = [int(c) for c in raw]
        if code[0] not in WANG_INPUT_CODES or code[1] not in WANG_OUTPUT_CODES or code[2] not in WANG_KERNEL_CODES:
            raise ValueError(
                f"unsupported model_type {tuple(code)}: inputs {sorted(WANG_INPUT_CODES)}, "
                f"outputs {sorted(WANG_OUTPUT_CODES)}, kernels {sorted(WANG_KERNEL_CODES)}"
            )
        order, inputs = WANG_INPUT_CODES[code[0]]
        Y = np.asarray(Y, dtype=np.float64)
        if Y.ndim != 2:
            raise ValueError(f"Y must be (N, D), got shape {Y.shape}")
        starts = [int(round(float(s))) - 1 for s in np.asarray(segments, dtype=np.float64).ravel()]
        if not starts or starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])) or starts[-1] >= len(Y):
            raise ValueError(f"segments must be increasing 1-based row numbers starting at 1, got {[s + 1 for s in starts]}")
        bounds = starts + [len(Y)]
        sequences = [Y[a:b] for a, b in zip(bounds, bounds[1:])]
        return cls(
            sequences,
            order=order,
            output=WANG_OUTPUT_CODES[code[1]],
            kernel=WANG_KERNEL_CODES[code[2]],
            inputs=inputs,
            X=np.asarray(X, dtype=np.float64),
            theta=np.asarray(theta, dtype=np.float64).ravel(),
            thetad=np.asarray(thetad, dtype=np.float64).ravel(),
            w=np.asarray(w, dtype=np.float64).ravel(),
            center=False,
            mean=np.zeros(Y.shape[1]) if mean is None else mean,
            dtype=dtype,
            device=device,
        )

    def to_wang(self) -> dict[str, np.ndarray | tuple[int, int, int]]:
        """The original's arrays: ``Y (N, D)`` (mean-subtracted), ``X (N, q)``, ``theta (1, 3)``,
        ``thetad (1, P)``, ``w (D, 1)``, ``segments (1, S)`` 1-based, ``model_type`` triple."""

        def arr(t):
            return t.detach().cpu().to(torch.float64).numpy().copy()

        return {
            "Y": arr(self.Y),
            "X": arr(self.X),
            "theta": arr(torch.exp(self.obs_kernel.log_params)).reshape(1, -1),
            "thetad": arr(torch.exp(self.dyn_kernel.log_params)).reshape(1, -1),
            "w": arr(self.w).reshape(-1, 1),
            "segments": (np.asarray(self.segments, dtype=np.float64) + 1.0).reshape(1, -1),
            "model_type": self.wang_model_type,
        }

    def extra_repr(self) -> str:
        return (
            f"N={self.n_frames}, D={self.data_dim}, q={self.latent_dim}, sequences={self.lengths.numel()}, "
            f"order={self.spec.order}, output={self.spec.output}, kernel={self.kernel_name}"
            + (f", inducing={self.inducing}" if self.inducing is not None else "")
        )


def non_finite(state: dict) -> list[str]:
    """Names of the floating tensors of ``state`` that hold NaN or inf."""
    return [name for name, value in state.items() if isinstance(value, torch.Tensor)
            and value.is_floating_point() and not bool(torch.isfinite(value).all())]


def _check_state(config: dict, state: dict) -> None:
    """``CheckpointError`` for stored tensors that would rebuild a model giving wrong numbers:
    NaN or inf, a floating type other than the config's, or buffers that disagree in size."""
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError("the state holds something other than tensors")
    bad = non_finite(state)
    if bad:
        raise CheckpointError(f"{', '.join(bad)} hold NaN or inf; the model would predict NaN")
    dtype = str(config.get("dtype"))
    if dtype not in ("float32", "float64"):
        raise CheckpointError(f"the config's dtype is {dtype!r}; GPDM checkpoints are float32 or float64")
    odd = [name for name, value in state.items() if value.is_floating_point() and str(value.dtype) != f"torch.{dtype}"]
    if odd:
        raise CheckpointError(f"{', '.join(odd)} are stored as {state[odd[0]].dtype}, but the model is {dtype}; "
                              "the checkpoint was altered")
    Y, X, mean, lengths = (state.get(k) for k in ("Y", "X", "mean", "lengths"))
    if Y is None or X is None or mean is None:
        raise CheckpointError("the state lacks Y, X or mean")
    stored = [int(n) for n in config.get("lengths", [])]
    if sum(stored) != Y.shape[0] or X.shape[0] != Y.shape[0]:
        raise CheckpointError(f"the sequence lengths {stored} (sum {sum(stored)}), data rows {Y.shape[0]} and latent "
                              f"rows {X.shape[0]} disagree")
    if lengths is not None and [int(n) for n in lengths.tolist()] != stored:
        raise CheckpointError(f"the stored sequence lengths {lengths.tolist()} disagree with the config's {stored}")
    if Y.ndim != 2 or mean.shape != (Y.shape[1],):
        raise CheckpointError(f"the data mean has shape {tuple(mean.shape)} for data of shape {tuple(Y.shape)}")
