"""MCMC convergence diagnostics: effective sample size and split R-hat per dimension.

Both follow Stan's estimators (Gelman et al., *Bayesian Data Analysis*, 3rd ed., ch. 11; the
Stan reference manual, "Effective sample size"), so numbers are comparable with Stan, ArviZ and
NumPyro (their classic, not rank-normalised, variants):

* ESS: autocovariances by FFT per chain, combined over chains with the between-chain variance,
  summed with Geyer's initial monotone sequence estimator; ``ESS = M N / tau``.
* split R-hat: each chain cut in two halves, then ``sqrt(var_plus / W)``.

Samples are ``(C, n, ...)``: chains first, then draws, then any event shape; results have the
event shape. Dimensions that never move (zero variance) give NaN.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def _as_draws(samples, name: str = "samples") -> torch.Tensor:
    """``samples`` as a float64 ``(C, n, k)`` tensor (event dimensions flattened)."""
    array = samples if isinstance(samples, torch.Tensor) else torch.as_tensor(np.asarray(samples))
    array = array.detach().to(dtype=torch.float64)
    if array.ndim < 2:
        raise ValueError(f"{name} must be (chains, draws, ...), got shape {tuple(array.shape)}")
    if array.shape[1] < 4:
        raise ValueError(f"{name} needs at least 4 draws per chain, got shape {tuple(array.shape)}")
    if not torch.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array.reshape(array.shape[0], array.shape[1], -1)


def autocovariance(draws: torch.Tensor) -> torch.Tensor:
    """Biased autocovariance ``(1/n) sum_i (x_i - m)(x_{i+t} - m)`` for lags ``t = 0..n-1``
    along dimension 1 of ``draws (C, n, k)``, by FFT (zero-padded, so no wrap-around)."""
    n = draws.shape[1]
    centered = draws - draws.mean(dim=1, keepdim=True)
    size = 1 << (2 * n - 1).bit_length()
    spectrum = torch.fft.rfft(centered, n=size, dim=1)
    return torch.fft.irfft(spectrum * spectrum.conj(), n=size, dim=1)[:, :n] / n


def effective_sample_size(samples) -> torch.Tensor:
    """Multi-chain effective sample size per dimension.

    Args:
        samples: ``(C, n, ...)`` draws (chains, draws, event shape); at least 4 draws.

    Returns:
        ESS with the event shape, at most ``C n log10(C n)`` (Stan's cap for antithetic chains).
    """
    draws = _as_draws(samples)
    chains, n, _ = draws.shape
    acov = autocovariance(draws)  # (C, n, k)
    mean_var = acov[:, 0].mean(0) * n / (n - 1.0)  # mean within-chain variance W
    var_plus = mean_var * (n - 1.0) / n
    if chains > 1:
        var_plus = var_plus + draws.mean(dim=1).var(dim=0, unbiased=True)
    rho = 1.0 - (mean_var - acov.mean(0)) / var_plus  # (n, k), rho[0] = 1
    rho[0] = 1.0
    pairs = rho[: 2 * (n // 2)].reshape(n // 2, 2, -1).sum(1)  # Gamma_m = rho_2m + rho_2m+1
    # Initial positive sequence: keep pairs up to the first non-positive one ...
    positive = torch.cumprod((pairs > 0).to(pairs.dtype), dim=0)
    # ... made monotone (non-increasing), Geyer (1992).
    monotone = torch.cummin(torch.where(positive > 0, pairs, torch.zeros_like(pairs)), dim=0).values
    tau = -1.0 + 2.0 * (monotone * positive).sum(0)
    total = chains * n
    tau = tau.clamp_min(1.0 / math.log10(total))
    ess = total / tau
    ess = torch.where(var_plus > 0, ess, torch.full_like(ess, math.nan))
    return ess.reshape(samples.shape[2:])


def split_rhat(samples) -> torch.Tensor:
    """Split potential scale reduction R-hat per dimension (≈ 1 when chains agree; > 1.01
    is Stan's warning level, > 1.1 a clear failure).

    Args:
        samples: ``(C, n, ...)`` draws; each chain is cut in two halves (a middle draw of an
            odd-length chain is dropped), so one chain suffices.
    """
    draws = _as_draws(samples)
    half = draws.shape[1] // 2
    halves = torch.cat([draws[:, :half], draws[:, -half:]], dim=0)  # (2C, half, k)
    within = halves.var(dim=1, unbiased=True).mean(0)
    between = halves.mean(dim=1).var(dim=0, unbiased=True)  # B / n
    var_plus = within * (half - 1.0) / half + between
    rhat = torch.sqrt(var_plus / within)
    rhat = torch.where(within > 0, rhat, torch.full_like(rhat, math.nan))
    return rhat.reshape(samples.shape[2:])


def summarize(samples, *, accept_prob=None, divergences=None, seconds: float | None = None) -> dict:
    """A JSON-ready summary: ``ess_min``, ``ess_median``, ``rhat_max`` (over the coordinates that
    moved; ``None`` when none did or with under 4 draws per chain), ``frozen_dims`` (how many never moved), ``draws``, ``chains`` and,
    when given, ``acceptance`` (mean of ``accept_prob``), ``divergences`` (their total),
    ``seconds`` and ``ess_per_second``."""
    shape = tuple(samples.shape)
    if len(shape) >= 2 and shape[1] < 4:  # too short to estimate: report the counts, no estimates
        ess = rhat = torch.full((1,), math.nan, dtype=torch.float64)
    else:
        ess = effective_sample_size(samples).reshape(-1)
        rhat = split_rhat(samples).reshape(-1)
    moving = ~torch.isnan(ess)  # coordinates that never moved have no ESS or R-hat
    report = {
        "chains": int(shape[0]),
        "draws": int(shape[1]),
        "ess_min": float(ess[moving].min()) if moving.any() else None,
        "ess_median": float(ess[moving].median()) if moving.any() else None,
        "rhat_max": float(rhat[moving].max()) if moving.any() else None,
        "frozen_dims": int((~moving).sum()),
    }
    if accept_prob is not None:
        report["acceptance"] = float(torch.as_tensor(accept_prob, dtype=torch.float64).mean())
    if divergences is not None:
        report["divergences"] = int(torch.as_tensor(divergences).sum())
    if seconds is not None:
        report["seconds"] = float(seconds)
        if report["ess_min"] is not None and seconds > 0:
            report["ess_per_second"] = report["ess_min"] / seconds
    return report


def ess_against_exact(samples, exact) -> dict:
    """Effective sample sizes read off the *errors* of a run's estimates against exact draws.

    Where independent exact draws of the target exist (the trajectory density has them: standard
    normal innovations pushed through :mod:`torch_gpdm.sampling.reparam`), a run of any sampler, mixed or
    not, can be scored by how well it estimates the target's moments: for an estimate with
    effective sample size ``n``, ``(estimate - truth)^2 / var = 1 / n`` on average. Averaged over
    coordinates (and corrected for the exact draws' own error):

    * ``mean``: ``1 / mean_j (m_j - m*_j)^2 / v*_j - 1 / N*`` for the means;
    * ``second_moment``: the same for the second central moments ``(x - m*)^2``, whose variance
      comes from the exact draws. A run that never left its starting ball can have a fine mean
      (if it started near it) but not this;
    * ``ess``: the smaller of the two (``inf`` when the errors are within the exact draws' own).

    Unlike :func:`effective_sample_size`, this needs no assumption that the chains reached the
    target: an unmixed run simply scores low.

    Args:
        samples: ``(C, n, ...)`` draws of the run.
        exact: ``(N*, ...)`` independent exact draws with the same event shape.
    """
    draws = _as_draws(samples)
    draws = draws.reshape(-1, draws.shape[-1])
    truth = torch.as_tensor(exact).detach().to(torch.float64)
    truth = truth.reshape(truth.shape[0], -1)
    if truth.shape[1] != draws.shape[1] or truth.shape[0] < 2:
        raise ValueError(f"exact draws must be (N*, ...) with the samples' event size {draws.shape[1]}, "
                         f"got shape {tuple(truth.shape)}")
    mean, var = truth.mean(0), truth.var(0)
    moving = var > 0
    squared = (truth - mean) ** 2
    result = {}
    for name, estimate, reference, spread in (
        ("mean", draws.mean(0), mean, var),
        ("second_moment", ((draws - mean) ** 2).mean(0), squared.mean(0), squared.var(0)),
    ):
        relative = ((estimate - reference) ** 2 / spread)[moving].mean()
        excess = float(relative) - 1.0 / truth.shape[0]
        result[name] = 1.0 / excess if excess > 0 else math.inf
    result["ess"] = min(result["mean"], result["second_moment"])
    return result
