"""Train on the built-in synthetic bat flight, save, reload, and use the model as a motion prior."""

import os
import tempfile
from pathlib import Path

import torch

from torch_gpdm import GPDM
from torch_gpdm.datasets.synthetic import synthetic_bat_flight


def main() -> None:
    data = synthetic_bat_flight(n_frames=240, seed=1)
    model, _ = GPDM(data.sequences, latent_dim=3, channels=data.channels).fit(rounds=5 if os.environ.get("CI") else 40)
    path = Path(tempfile.mkdtemp()) / "bat.pt"
    model.save(path)

    prior = GPDM.load(path).motion_prior()  # the checkpoint is all a tracker needs
    latents = model.X.detach()
    particles = latents[-1] + 0.05 * torch.randn(1000, 3, dtype=latents.dtype, generator=torch.Generator().manual_seed(0))
    mean, variance = prior.one_step(particles, latents[-2].expand_as(particles))
    print(f"1000 particles: predicted mean spread {mean.std(0).tolist()}, median variance {variance.median():.3g}")
    print(f"log-density of the training trajectory under the prior: {prior.log_prob(latents).item():.1f}")


if __name__ == "__main__":
    main()
