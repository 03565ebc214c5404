"""Comparing latent dimensions: latent inversion, held-out one-step error, and the 2/3/4-D table.

Known values: the training frames themselves (inverting the observation map there must do at
least as well as the training latents), and an independent baseline for held-out prediction
(the mean pose), which any useful dynamics model must beat.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.datasets.synthetic import synthetic_bat_flight
from torch_gpdm.sampling.compare import compare_latent_dims, infer_latents, one_step_error

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")


@pytest.fixture(scope="module")
def split():
    data = synthetic_bat_flight(n_frames=130, seed=2)
    sequence = torch.as_tensor(data.sequences[0])
    return sequence[:100], sequence[100:]


@pytest.fixture(scope="module")
def fitted(split):
    train, _ = split
    model, _ = GPDM(train, 3).fit(rounds=8, iterations=10)
    return model


def weighted_error(model, latents, frames):
    mean, _ = model.project(latents, with_variance=False)
    return float((((mean - frames) ** 2) * model.w.detach() ** 2).sum())


def test_inverting_training_frames_does_at_least_as_well_as_the_training_latents(fitted, split):
    train, _ = split
    inferred = infer_latents(fitted, train)
    assert inferred.shape == (100, 3)
    assert weighted_error(fitted, inferred, train) <= weighted_error(fitted, fitted.X.detach(), train) * (1 + 1e-9)


def test_heldout_one_step_error_beats_the_mean_pose(fitted, split):
    _, heldout = split
    error = one_step_error(fitted, heldout)
    baseline = float(torch.sqrt(((heldout[2:] - (fitted.mean)) ** 2).mean()))
    assert math.isfinite(error) and error < 0.5 * baseline


def test_compare_two_three_four_latent_dims(split):
    train, heldout = split
    rows = compare_latent_dims(train, heldout, dims=(2, 3, 4), fit_options={"rounds": 3, "iterations": 5},
                               steps=5, samples=4, chains=2, warmup=10, n_steps=5)
    assert [row["latent_dim"] for row in rows] == [2, 3, 4]
    for row in rows:
        assert row["model"].latent_dim == row["latent_dim"]
        assert all(math.isfinite(row[k]) for k in ("objective", "heldout_one_step_rmse", "latent_spread"))
        assert row["samples"].latents.shape == (8, 5, row["latent_dim"])


def test_bad_heldout_frames_are_named(fitted):
    with pytest.raises(ValueError, match="D=|T >"):
        one_step_error(fitted, torch.zeros(5, 3))
    with pytest.raises(ValueError, match="T > 2"):
        one_step_error(fitted, torch.zeros(2, fitted.data_dim))
    with pytest.raises(ValueError, match="NaN"):
        infer_latents(fitted, torch.full((4, fitted.data_dim), math.nan))
    with pytest.raises(ValueError, match="dims is empty"):
        compare_latent_dims(torch.zeros(10, 4), torch.zeros(5, 4), dims=())
