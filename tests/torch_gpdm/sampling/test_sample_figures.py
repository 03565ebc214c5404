"""The latent-space figure with HMC trajectory samples (the paper's Fig. 2), for q = 2, 3, 4."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.datasets.synthetic import synthetic_bat_flight
from torch_gpdm.plotting import plot_trajectory_samples
from torch_gpdm.sampling.trajectories import sample_trajectories

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")


@pytest.fixture(scope="module")
def flight():
    return synthetic_bat_flight(n_frames=60, seed=0)


def samples_for(flight, q, draws=6):
    model = GPDM(flight.sequences, q)  # unfitted is enough to draw; fitting is tested elsewhere
    result = sample_trajectories(model, 8, draws // 2, chains=2, warmup=4, n_steps=3,
                                 generator=torch.Generator().manual_seed(q))
    return model, result


def lines(figure, gid):
    return [line for axes in figure.axes for line in axes.get_lines() if line.get_gid() == gid]


@pytest.mark.parametrize("q, panels, projection", [(2, 1, "rectilinear"), (3, 1, "3d"), (4, 6, "rectilinear")])
def test_figure_has_training_mean_samples_and_arrows(flight, q, panels, projection, tmp_path):
    model, result = samples_for(flight, q)
    path = tmp_path / "fig2.png"
    figure = plot_trajectory_samples(model, result, path=path)
    assert path.stat().st_size > 10_000
    assert len(figure.axes) == panels and figure.axes[0].name == projection
    per_panel = len(lines(figure, "sample")) // panels
    assert per_panel == 6 and len(lines(figure, "mean")) == panels
    assert all(any(c.get_gid() == "direction" for c in axes.get_children()) for axes in figure.axes)
    # every sample line starts at the fixed start states, then follows the draw
    first = lines(figure, "sample")[0]
    x, y = first.get_data()[:2] if projection != "3d" else first.get_data_3d()[:2]
    start = result.start.numpy()
    np.testing.assert_allclose(np.c_[x, y][: len(start)], start[:, :2])
    np.testing.assert_allclose(np.c_[x, y][len(start):], result.latents[0, :, :2].numpy())


def test_at_most_max_samples_are_drawn(flight):
    model, result = samples_for(flight, 2, draws=10)
    figure = plot_trajectory_samples(model, result, max_samples=4)
    assert len(lines(figure, "sample")) == 4
    assert "10 HMC trajectory samples" in figure.get_suptitle()
    with pytest.raises(ValueError, match="max_samples"):
        plot_trajectory_samples(model, result, max_samples=0)
