"""Manifold uncertainty as in the paper's Fig. 2: fit GPDMs with 2, 3 and 4 latent dimensions to
synthetic bat flight, compare them (objective, held-out one-step error, sample spread) and draw
each latent space with its mean prediction and HMC trajectory samples.

Runs in seconds when ``CI`` is set (shorter fits and chains), on the same code paths.
"""

import logging
import os
import tempfile
from pathlib import Path

import torch

from torch_gpdm.datasets.synthetic import synthetic_bat_flight
from torch_gpdm.plotting import plot_trajectory_samples
from torch_gpdm.sampling.compare import compare_latent_dims


def main() -> None:
    quick = bool(os.environ.get("CI"))
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    flight = torch.as_tensor(synthetic_bat_flight(n_frames=160 if quick else 400, seed=0).sequences[0])
    train, heldout = flight[: -40], flight[-40:]
    rows = compare_latent_dims(
        train, heldout, dims=(2, 3, 4),
        fit_options={"rounds": 5 if quick else 60},
        steps=20 if quick else 60, samples=5 if quick else 25, chains=2 if quick else 4,
        warmup=20 if quick else 200, n_steps=10 if quick else 20,
    )
    out = Path(tempfile.mkdtemp(prefix="gpdm_manifold_"))
    print(f"{'q':>2} {'objective':>12} {'held-out RMSE':>14} {'latent sd':>10} {'R-hat max':>10}")
    for row in rows:
        q = row["latent_dim"]
        plot_trajectory_samples(row["model"], row["samples"], path=out / f"fig2_q{q}.png")
        print(f"{q:>2} {row['objective']:>12.2f} {row['heldout_one_step_rmse']:>14.4f} "
              f"{row['latent_spread']:>10.4f} {row['rhat_max']:>10.3f}")
    print(f"figures in {out}/")


if __name__ == "__main__":
    main()
