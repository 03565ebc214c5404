"""Rollouts that stay bounded, or stop: mean prediction and simulation for every kernel and balance.

An unstable model is made on purpose (independently of the guard): latents that grow
geometrically, ``x_t = 1.15^t x_0``, under a linear dynamics kernel, whose mean prediction (the
least-squares linear map of those pairs, ``x_{t+1} = 1.15 x_t``) grows without bound.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torch_gpdm import GPDM, GPDMNumericalError
from torch_gpdm.app.cli import main
from torch_gpdm.kernels import DYNAMICS_KERNELS
from torch_gpdm.predict import DIVERGENCE_RADII


def _cycle(frames: int = 60) -> torch.Tensor:
    t = torch.arange(frames, dtype=torch.float64)[:, None]
    phase = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    return torch.sin(2 * math.pi * t / 15 + phase) + 0.2 * torch.sin(4 * math.pi * t / 15 + phase)


def _unstable() -> GPDM:
    t = torch.arange(30, dtype=torch.float64)[:, None]
    latents = 1.15 ** t * torch.tensor([1.0, 0.5], dtype=torch.float64)
    data = latents @ torch.tensor([[1.0, 0.5, -0.3, 0.8], [0.2, -1.0, 0.4, 0.1]], dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return GPDM([data], latent_dim=2, order=1, kernel="linear", X=latents, center=False)


def _fit(data, kernel, balance, order=2):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = GPDM([data], latent_dim=2, order=order, kernel=kernel)
        model.fit(rounds=6, iterations=10, balance=balance)
    return model


def _radius(model) -> float:
    x = model.X.detach()
    return float(torch.linalg.vector_norm(x - x.mean(0), dim=-1).max())


@pytest.mark.parametrize("kernel", sorted(DYNAMICS_KERNELS))
@pytest.mark.parametrize("balance", [1.0, "auto", 20.0])
def test_every_rollout_stays_bounded_or_stops(kernel, balance):
    model = _fit(_cycle(), kernel, balance)
    limit = DIVERGENCE_RADII * _radius(model)
    centre = model.X.detach().mean(0)
    for sampled, rollout in ((False, lambda: model.mean_trajectory(400)),
                             (True, lambda: model.simulate(400, samples=3, generator=torch.Generator().manual_seed(0)))):
        try:
            states = rollout()
        except GPDMNumericalError as error:
            assert "diverged" in str(error)
            continue
        assert bool(torch.isfinite(states).all())
        if not sampled:  # (a sample may also wander by its noise's own spread)
            assert float(torch.linalg.vector_norm(states - centre, dim=-1).max()) <= limit


def test_an_unstable_model_is_stopped_and_named():
    model = _unstable()
    # the guard is what stops it: without it the same rollout grows past any bound
    unguarded = model.mean_trajectory(200, max_radii=1e300)
    assert float(unguarded.abs().max()) > 1e3 * _radius(model)
    with pytest.raises(GPDMNumericalError, match=r"diverged at step \d+"):
        model.mean_trajectory(200)
    with pytest.raises(GPDMNumericalError, match="diverged"):
        model.simulate(200, samples=2, generator=torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match="max_radii"):
        model.mean_trajectory(5, max_radii=0)


def test_the_command_line_reports_a_diverging_simulation_and_writes_nothing(tmp_path, capsys):
    model = _unstable()
    path = model.save(tmp_path / "unstable.pt")
    out = tmp_path / "traj.csv"
    assert main(["simulate", str(path), "--steps", "200", "--out", str(out)]) == 2
    assert "diverged" in capsys.readouterr().err
    assert not out.exists()
    assert not list(tmp_path.glob(".traj.csv.*"))
    assert main(["simulate", str(path), "--steps", "3", "--out", str(out)]) == 0
    assert out.exists()  # a short rollout, still within the bound, is written
