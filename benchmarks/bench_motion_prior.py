"""One-step predictive distribution for 10,000 particles against a 500-frame model
(second order, linear+RBF, q=3): mean and variance (target: <= 20 ms on CPU).

Also timed, as a floor for any exact float64 variance: the one (N, N) x (N, P) triangular
solve that ``k' K^-1 k`` needs for P particles, on its own.
"""

from __future__ import annotations

import argparse
import warnings

import torch

from torch_gpdm import GPDM
from torch_gpdm.datasets.synthetic import synthetic_bat_flight

from _common import best_of, emit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument("--order", type=int, default=2)
    args = parser.parse_args()
    data = synthetic_bat_flight(n_frames=args.frames, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(data.sequences, 3, order=args.order)
    model.fit(rounds=5, iterations=10)  # realistic hyperparameters; speed does not depend on them
    prior = model.motion_prior()
    generator = torch.Generator().manual_seed(0)
    rows = torch.randint(args.order, model.n_frames, (args.particles,), generator=generator)
    latents = model.X.detach()
    jitter = 0.05 * torch.randn(args.particles, 3, dtype=torch.float64, generator=generator)
    previous = latents[rows - 1] + jitter
    before = latents[rows - 2] + jitter if args.order == 2 else None
    both = best_of(lambda: prior.one_step(previous, before), repeats=10)
    mean_only = best_of(lambda: prior.one_step(previous, before, with_variance=False), repeats=10)
    cross = torch.randn(prior.gp.inputs.shape[0], args.particles, dtype=torch.float64, generator=generator)
    solve_floor = best_of(lambda: torch.linalg.solve_triangular(prior.gp.factor, cross, upper=False), repeats=10)
    emit(
        "motion_prior_one_step",
        frames=args.frames,
        particles=args.particles,
        order=args.order,
        mean_and_variance_ms=1e3 * both,
        mean_only_ms=1e3 * mean_only,
        variance_solve_floor_ms=1e3 * solve_floor,
        target_ms=20.0,
    )


if __name__ == "__main__":
    main()
