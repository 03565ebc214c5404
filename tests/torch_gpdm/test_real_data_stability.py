"""Stability on every real recording in ../shared/data: fits end finite, lower, never NaN.

(A well-known PyTorch GPDM diverges to NaN on the CMU walk within three L-BFGS steps
because it drops the priors; these fits run the full objective from PCA.)
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.datasets import load_amc, load_bat_csv
from torch_gpdm.training import fit

from conftest import require_file

BAT_FILES = [
    "BatData_Breuer_1_Glossophaga.csv",
    "BatData_DavidBoerma_1_Carollia.csv",
    *[f"BatData_Riskin_Cynopterus_0{i}.csv" for i in range(1, 7)],
]
#: right-wing skeleton markers every bat file has
WING = ["shdR", "elbR", "wstR", "t3R", "t4R", "t5R"]


def _fit_and_check(model: GPDM, balance) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        _, history = fit(model, rounds=4, iterations=10, balance=balance)
    assert all(math.isfinite(v) for v in history.objective)
    assert history.final_objective < history.objective[0]
    for name, parameter in model.named_parameters():
        assert torch.isfinite(parameter).all(), name
    mean, var = model.project(model.mean_trajectory(20))
    assert torch.isfinite(mean).all() and (var > 0).all()


@pytest.mark.parametrize("name", ["07_01-walk.amc", "35_01.amc"])
@pytest.mark.parametrize("balance", [1.0, "auto"])
def test_cmu_walks(name, balance):
    data = load_amc(require_file(f"cmu_mocap_walk/{name}"))
    # Every 2nd frame (60 Hz, as the original's demos), all 62 channels, constant ones included.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM([seq[::2] for seq in data.sequences], latent_dim=3, channels=data.channels)
    _fit_and_check(model, balance)


@pytest.mark.parametrize("name", BAT_FILES)
def test_bat_marker_files(name):
    data = load_bat_csv(require_file(f"bat_brown_aeml_kinematics/{name}"), markers=WING,
                        gaps="interpolate", max_gap=10, min_length=30)
    model = GPDM(data.sequences, latent_dim=3, channels=data.channels)
    _fit_and_check(model, "auto")
