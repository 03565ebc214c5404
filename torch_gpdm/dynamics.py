"""Dynamics inputs and outputs: which latent rows feed the dynamics GP, built per sequence.

For a sequence with rows ``s..e`` (all indices here are 0-based rows of the stacked ``X``):

* first order: ``u_t = x_{t-1}``, ``t = s+1..e``;
* second order: ``u_t = [x_{t-1}, x_{t-2}]`` (or ``[x_{t-1}, x_{t-1} - x_{t-2}]`` with
  ``inputs="difference"``), ``t = s+2..e``;
* output ``v_t = x_t`` (position) or ``x_t - x_{t-1}`` (velocity).

Nothing crosses from one sequence into the next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

ORDERS = (1, 2)
OUTPUTS = ("position", "velocity")
INPUTS = ("stacked", "difference")

#: original ``modelType(1)`` -> (order, inputs); ``modelType(2)`` -> output
WANG_INPUT_CODES = {0: (2, "stacked"), 1: (2, "difference"), 2: (1, "stacked")}
WANG_OUTPUT_CODES = {0: "position", 1: "velocity"}


@dataclass(frozen=True)
class DynamicsSpec:
    """Order of the dynamics, what its inputs are and what it predicts."""

    order: int = 2
    output: str = "velocity"
    inputs: str = "stacked"

    def __post_init__(self):
        if self.order not in ORDERS:
            raise ValueError(f"dynamics order must be 1 or 2, got {self.order!r}")
        if self.output not in OUTPUTS:
            raise ValueError(f"dynamics output must be one of {OUTPUTS}, got {self.output!r}")
        if self.inputs not in INPUTS:
            raise ValueError(f"dynamics inputs must be one of {INPUTS}, got {self.inputs!r}")
        if self.order == 1 and self.inputs != "stacked":
            raise ValueError("first-order dynamics take u_t = x_{t-1}; inputs='difference' needs order 2")

    def input_dim(self, latent_dim: int) -> int:
        return self.order * latent_dim

    def make_inputs(self, previous: torch.Tensor, before_previous: torch.Tensor | None) -> torch.Tensor:
        """Dynamics input ``u (..., order*q)`` from ``x_{t-1} (..., q)`` and ``x_{t-2} (..., q)``."""
        if self.order == 1:
            return previous
        if before_previous is None:
            raise ValueError("second-order dynamics need both x_{t-1} and x_{t-2}")
        second = before_previous if self.inputs == "stacked" else previous - before_previous
        return torch.cat([previous, second], dim=-1)

    def next_state(self, previous: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
        """``x_t`` from ``x_{t-1}`` and the dynamics GP's output ``v_t``."""
        return previous + output if self.output == "velocity" else output


def segment_starts(lengths: list[int]) -> list[int]:
    """0-based first row of each sequence, for sequence lengths stacked in order."""
    starts, row = [], 0
    for length in lengths:
        starts.append(row)
        row += length
    return starts


@dataclass
class DynamicsIndex:
    """Row indices into the stacked ``X (N, q)`` that build the dynamics pairs.

    ``current``/``previous``/``before`` are ``(Np,)`` long tensors of ``t``, ``t-1``, ``t-2``;
    ``starts`` holds each sequence's first row (``(P,)``).
    """

    current: torch.Tensor
    previous: torch.Tensor
    before: torch.Tensor | None
    starts: torch.Tensor

    @classmethod
    def build(cls, lengths: list[int], order: int, device=None) -> DynamicsIndex:
        current = []
        for start, length in zip(segment_starts(lengths), lengths):
            if length <= order:
                raise ValueError(
                    f"a sequence of {length} frames is too short for order-{order} dynamics "
                    f"(needs at least {order + 1})"
                )
            current.extend(range(start + order, start + length))
        current = torch.tensor(current, dtype=torch.long, device=device)
        starts = torch.tensor(segment_starts(lengths), dtype=torch.long, device=device)
        before = current - 2 if order == 2 else None
        return cls(current=current, previous=current - 1, before=before, starts=starts)

    def pairs(self, latents: torch.Tensor, spec: DynamicsSpec) -> tuple[torch.Tensor, torch.Tensor]:
        """Dynamics inputs ``U (Np, order*q)`` and outputs ``V (Np, q)`` from ``X (N, q)``."""
        previous = latents[self.previous]
        before = latents[self.before] if self.before is not None else None
        inputs = spec.make_inputs(previous, before)
        current = latents[self.current]
        outputs = current - previous if spec.output == "velocity" else current
        return inputs, outputs

    def add_pair_gradients(self, grad_latents: torch.Tensor, grad_inputs: torch.Tensor, grad_outputs: torch.Tensor,
                           spec: DynamicsSpec, scale: float = 1.0) -> None:
        """The adjoint of :meth:`pairs`: add ``scale`` times the gradients for ``U (Np, order*q)`` and
        ``V (Np, q)`` onto the rows of ``X`` they were built from, in ``grad_latents (N, q)``."""
        q = grad_outputs.shape[-1]
        grad_latents.index_add_(0, self.current, scale * grad_outputs)
        if spec.output == "velocity":
            grad_latents.index_add_(0, self.previous, -scale * grad_outputs)
        if spec.order == 1:
            grad_latents.index_add_(0, self.previous, scale * grad_inputs)
        elif spec.inputs == "stacked":  # u = [x_{t-1}, x_{t-2}]
            grad_latents.index_add_(0, self.previous, scale * grad_inputs[:, :q])
            grad_latents.index_add_(0, self.before, scale * grad_inputs[:, q:])
        else:  # u = [x_{t-1}, x_{t-1} - x_{t-2}]
            grad_latents.index_add_(0, self.previous, scale * (grad_inputs[:, :q] + grad_inputs[:, q:]))
            grad_latents.index_add_(0, self.before, -scale * grad_inputs[:, q:])


def resolve_balance(balance, data_dim: int, latent_dim: int) -> float:
    """``lambda`` from ``1.0``, ``"auto"`` (B-GPDM: ``D / q``) or any positive float."""
    if isinstance(balance, str):
        if balance.lower() != "auto":
            raise ValueError(f"balance must be a positive number or 'auto', got {balance!r}")
        return data_dim / latent_dim
    if isinstance(balance, bool) or not isinstance(balance, (int, float, np.floating, np.integer)):
        raise ValueError(f"balance must be a positive number or 'auto', got {balance!r}")
    value = float(balance)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"balance must be a positive finite number, got {balance!r}")
    return value
