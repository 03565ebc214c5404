"""Fit a GPDM to a motion-capture lab's C3D file and draw its latent space.

    python examples/fit_c3d.py ../shared/data/c3d_samples/Qualisys.c3d --out c3d_out/

The file's points (occlusions bridged up to 10 frames, longer gaps split the trial) become the
GPDM's channels in the file's units; the script writes ``model.pt``, the latent-space figure with
two seconds of mean prediction past the data, and prints the fit's reconstruction error per marker.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np
import torch

from torch_gpdm import GPDM, fit
from torch_gpdm.datasets import load_c3d
from torch_gpdm.plotting import plot_latent_space


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("c3d", type=Path)
    parser.add_argument("--out", type=Path, default=Path("c3d_out"))
    parser.add_argument("--rounds", type=int, default=100)
    args = parser.parse_args()
    data = load_c3d(args.c3d, gaps="interpolate")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # markers that never move
        model = GPDM(data.sequences, latent_dim=3, order=2, kernel="linear+rbf", channels=data.channels)
        fitted = fit(model, rounds=args.rounds).model
    args.out.mkdir(parents=True, exist_ok=True)
    fitted.save(args.out / "model.pt", metadata={"source": str(args.c3d), "frame_rate": data.frame_rate})
    with torch.no_grad():
        mean, _ = fitted.project(fitted.X)
        truth = torch.cat([torch.as_tensor(s) for s in data.sequences])
        error = (mean - truth).reshape(len(truth), -1, 3).norm(dim=-1)  # (N, markers)
        steps = round(2 * (data.frame_rate or 100))
        plot_latent_space(fitted, simulated=fitted.mean_trajectory(steps), path=args.out / "latent_space.png",
                          title=f"{args.c3d.name}: {len(data.meta['markers'])} markers, {len(truth)} frames")
    print(f"{args.c3d.name}: {len(truth)} frames at {data.frame_rate:g} Hz, {len(data.meta['markers'])} markers "
          f"({data.meta['unit']}); reconstruction median {float(error.median()):.2f} {data.meta['unit']}, "
          f"90th percentile {float(np.percentile(error.numpy(), 90)):.2f}; wrote {args.out}/")


if __name__ == "__main__":
    main()
