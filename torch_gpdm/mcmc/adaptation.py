"""Warm-up adaptation for HMC, per chain: step size (dual averaging, or the original GPDM code's
acceptance band) and a diagonal mass matrix (Stan's windowed variance estimate).

Pure functions on ``(C,)`` / ``(C, d)`` tensors and small dataclasses of tensors, so that the
whole adaptation state can be saved and a resumed run continues exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

STEP_ADAPTATIONS = ("dual_averaging", "band", None)


@dataclass
class DualAveraging:
    """Nesterov dual averaging of ``log step_size`` (Hoffman & Gelman 2014, Algorithm 5), per chain.

    ``mu`` is the shrinkage point (``log(10 * eps0)``), ``h_bar`` the running acceptance error,
    ``log_step_bar`` the averaged iterate used once warm-up ends, ``count`` transitions since
    the last restart.
    """

    mu: torch.Tensor
    log_step_bar: torch.Tensor
    h_bar: torch.Tensor
    count: int = 0
    gamma: float = 0.05
    t0: float = 10.0
    kappa: float = 0.75

    @classmethod
    def start(cls, step_size: torch.Tensor) -> DualAveraging:
        return cls(mu=torch.log(10.0 * step_size), log_step_bar=torch.zeros_like(step_size),
                   h_bar=torch.zeros_like(step_size))

    def update(self, accept_prob: torch.Tensor, target: float) -> torch.Tensor:
        """Take in this transition's acceptance probabilities ``(C,)``; return the next step sizes."""
        self.count += 1
        m = float(self.count)
        weight = 1.0 / (m + self.t0)
        self.h_bar = (1.0 - weight) * self.h_bar + weight * (target - accept_prob)
        log_step = self.mu - math.sqrt(m) / self.gamma * self.h_bar
        eta = m ** (-self.kappa)
        self.log_step_bar = eta * log_step + (1.0 - eta) * self.log_step_bar
        return torch.exp(log_step)

    @property
    def final_step_size(self) -> torch.Tensor:
        """The averaged step size to sample with after warm-up."""
        return torch.exp(self.log_step_bar)

    def state_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def band_update(step_size: torch.Tensor, accept_avg: torch.Tensor, accept_prob: torch.Tensor,
                band: tuple[float, float], *, factor: float = 1.1, memory: float = 0.8):
    """The original GPDM code's rule: keep the (exponentially averaged) acceptance inside
    ``band = (low, high)``, shrinking the step size by ``factor`` below it and growing it above.
    Returns ``(step_size, accept_avg)``, both ``(C,)``."""
    accept_avg = memory * accept_avg + (1.0 - memory) * accept_prob
    low, high = band
    step_size = torch.where(accept_avg < low, step_size / factor, step_size)
    step_size = torch.where(accept_avg > high, step_size * factor, step_size)
    return step_size, accept_avg


@dataclass
class Welford:
    """Running mean and variance per chain and dimension (Welford's algorithm)."""

    count: int
    mean: torch.Tensor
    m2: torch.Tensor

    @classmethod
    def start(cls, like: torch.Tensor) -> Welford:
        return cls(0, torch.zeros_like(like), torch.zeros_like(like))

    def update(self, x: torch.Tensor) -> None:
        self.count += 1
        delta = x - self.mean
        self.mean = self.mean + delta / self.count
        self.m2 = self.m2 + delta * (x - self.mean)

    def regularized_variance(self) -> torch.Tensor:
        """Stan's estimate: ``n/(n+5) var + 1e-3 * 5/(n+5)``, shrunk towards a small constant."""
        n = self.count
        variance = self.m2 / max(n - 1, 1)
        return (n / (n + 5.0)) * variance + 1e-3 * (5.0 / (n + 5.0))

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}


def mass_windows(warmup: int, *, init_buffer: int = 75, term_buffer: int = 50, base_window: int = 25):
    """Iterations (0-based, exclusive ends) that close Stan's slow mass-matrix windows.

    Warm-up is an initial fast buffer (step size only), slow windows doubling in length
    (variance collected, the mass matrix updated at each end) and a terminal fast buffer.
    Short warm-ups use Stan's 15% / 75% / 10% split; under 20 iterations nothing is adapted.
    Returns ``(first, ends)``: the iteration the first window starts and the window ends.
    """
    if warmup < 20:
        return warmup, []
    if init_buffer + base_window + term_buffer > warmup:
        init_buffer, term_buffer = int(0.15 * warmup), int(0.1 * warmup)
        base_window = warmup - init_buffer - term_buffer
    end_slow = warmup - term_buffer
    ends, start, size = [], init_buffer, base_window
    while start < end_slow:
        # A window that would leave less than twice its size to the end absorbs the rest.
        end = start + size if start + 3 * size <= end_slow else end_slow
        ends.append(end)
        start, size = end, 2 * size
    return init_buffer, ends
