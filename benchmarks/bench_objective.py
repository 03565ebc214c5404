"""One objective + gradient evaluation at N=2000, D=60, q=3, first order, against one
2000 x 2000 float64 Cholesky in the same process (target: <= 10x the Cholesky): by autograd
(``neg_log_posterior().backward()``) and by the hand-written gradient a fit's closure uses
(``torch_gpdm.objective.objective_and_gradients``). ``--frames 130`` is the reference walk's size,
where per-operation overhead, not the factorisations, sets the cost."""

from __future__ import annotations

import argparse
import math

import torch

from torch_gpdm import GPDM
from torch_gpdm.objective import objective_and_gradients

from _common import best_of, emit


def synthetic_observations(frames: int, dims: int, generator: torch.Generator) -> torch.Tensor:
    """A smooth 3-D cycle pushed through a random nonlinear map to ``dims`` columns, plus noise."""
    t = torch.linspace(0, 12 * math.pi, frames, dtype=torch.float64)
    latent = torch.stack([torch.cos(t), torch.sin(t), torch.sin(0.5 * t)], dim=1)
    mixing = torch.randn(3, dims, dtype=torch.float64, generator=generator)
    return torch.tanh(latent @ mixing) + 0.05 * torch.randn(frames, dims, dtype=torch.float64, generator=generator)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--dims", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    model = GPDM(synthetic_observations(args.frames, args.dims, generator), 3, order=1, output="position")
    model.update_w()

    def evaluate():
        model.zero_grad(set_to_none=True)
        model.neg_log_posterior().backward()

    a = torch.randn(args.frames, args.frames, dtype=torch.float64, generator=generator)
    spd = a @ a.T / args.frames + torch.eye(args.frames, dtype=torch.float64)
    objective_seconds = best_of(evaluate, repeats=args.repeats)
    hand_seconds = best_of(lambda: objective_and_gradients(model), repeats=args.repeats)
    cholesky_seconds = best_of(lambda: torch.linalg.cholesky(spd), repeats=args.repeats)
    emit(
        "objective_gradient",
        frames=args.frames,
        dims=args.dims,
        latent_dim=3,
        order=1,
        objective_gradient_seconds=objective_seconds,
        hand_gradient_seconds=hand_seconds,
        cholesky_seconds=cholesky_seconds,
        ratio=objective_seconds / cholesky_seconds,
        hand_ratio=hand_seconds / cholesky_seconds,
        target_ratio=10.0,
    )


if __name__ == "__main__":
    main()
