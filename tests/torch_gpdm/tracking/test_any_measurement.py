"""The tracker is a library over any measurement model: here a deformable template, no skeleton.

Truth, made independently of the tracker: a GPDM (q = 3) trained on five periodic shape
amplitudes ``y (T, 5)`` simulates a latent trajectory; its observation map gives the amplitudes;
the template ``p_m(y) = base_m + sum_d y_d mode_dm`` gives 8 points; a known rigid motion (scipy's
rotation, constant-velocity translation) places them; Gaussian noise of known size makes the
observations.

Error bound, as for the skeleton: per frame, a least-squares fit of the 9 parameters that place
the points (6 pose, 3 latent) to 24 noisy coordinates reconstructs them with rms error
``sigma * sqrt(9 / 24)`` per coordinate; a filter that also has the prior must not do worse (20%
allowed for the nonlinearity and the start).
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_gpdm import GPDM, ObservationMap
from torch_gpdm.tracking import PosedMeasurement, TrackerSettings, track

SIGMA = 0.05
STEPS = 30
POINTS = 8
BOUND = 1.2 * SIGMA * math.sqrt(9 / (3 * POINTS))


class TemplateMeasurement(PosedMeasurement):
    """Points of a linear deformable template whose amplitudes are the GPDM's observations."""

    def __init__(self, model: GPDM, base: torch.Tensor, modes: torch.Tensor):
        super().__init__(base.shape[0], model.latent_dim, dtype=model.X.dtype, device=model.X.device)
        self.observe = ObservationMap(model)
        self.base, self.modes = base, modes  # (M, 3), (D, M, 3)

    def angles(self, latents: torch.Tensor) -> torch.Tensor:
        return self.observe(latents, with_variance=False)[0]

    def local(self, latents: torch.Tensor) -> torch.Tensor:
        return self.base + torch.einsum("...d,dmk->...mk", self.angles(latents), self.modes)


@pytest.fixture(scope="module")
def template_flight():
    g = torch.Generator().manual_seed(3)
    base = 2.0 * torch.randn(POINTS, 3, generator=g, dtype=torch.float64)
    modes = torch.randn(5, POINTS, 3, generator=g, dtype=torch.float64)
    t = torch.arange(72, dtype=torch.float64)[:, None]
    phase = torch.tensor([0.0, 1.2, 2.5, 3.7, 5.0], dtype=torch.float64)
    training = torch.sin(2 * math.pi * t / 12 + phase) + 0.3 * torch.sin(4 * math.pi * t / 12 + 2 * phase)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM([training], latent_dim=3, order=2)
        model.fit(rounds=10, iterations=20, balance="auto")
    latents = model.simulate(STEPS, samples=1, generator=torch.Generator().manual_seed(4))[0]
    amplitudes, _ = model.project(latents)
    local = base + torch.einsum("td,dmk->tmk", amplitudes, modes)
    rotation = torch.as_tensor(Rotation.from_euler("xyz", [0.4, -0.3, 0.8]).as_matrix(), dtype=torch.float64)
    steps = torch.arange(STEPS, dtype=torch.float64)[:, None]
    translation = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) + 0.2 * steps * torch.tensor(
        [1.0, 0.5, -0.2], dtype=torch.float64)
    truth = local @ rotation.T + translation[:, None]
    observed = truth + SIGMA * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    measurement = TemplateMeasurement(model, base, modes)
    settings = TrackerSettings(marker_noise=SIGMA, base_acceleration=0.02, rotation_acceleration=0.005)
    return {"model": model, "measurement": measurement, "truth": truth, "observed": observed, "settings": settings}


def _rms(a, b):
    return float(((a - b) ** 2).mean().sqrt())


@pytest.mark.parametrize("method", ["ukf", "iekf"])
def test_a_template_measurement_is_tracked_within_the_noise_bound(template_flight, method):
    f = template_flight
    steps = STEPS if method == "ukf" else 15
    result = track(f["observed"][:steps], f["model"], f["measurement"], method=method, settings=f["settings"])
    assert result.markers.shape == (steps, POINTS, 3)
    assert _rms(f["observed"][:steps], f["truth"][:steps]) > 0.8 * SIGMA  # the noise is what we think it is
    assert _rms(result.markers, f["truth"][:steps]) < BOUND
    assert result.angles.shape == (steps, 5)  # what the measurement reports per frame: the amplitudes
    assert not result.coasted.any()


def test_a_measurement_must_give_its_shape():
    class Shapeless(PosedMeasurement):
        pass

    shapeless = Shapeless(4, 2, dtype=torch.float64, device=torch.device("cpu"))
    with pytest.raises(NotImplementedError):
        shapeless(torch.zeros(6, dtype=torch.float64), torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="no marker points"):
        Shapeless(0, 2, dtype=torch.float64, device=torch.device("cpu"))


def test_an_unknown_method_is_named(template_flight):
    f = template_flight
    with pytest.raises(ValueError, match="method must be one of"):
        track(f["observed"], f["model"], f["measurement"], method="kalman")


def test_refitting_every_frame_reaches_the_least_squares_bound(template_flight):
    from torch_gpdm.tracking import fit_frames

    f = template_flight
    before = f["measurement"].reference_rotation.clone()
    fits = fit_frames(f["observed"], f["measurement"], f["model"].X.detach())
    assert bool(fits.fitted.all())
    # each frame's own least-squares fit: the bound of the module docstring
    assert _rms(fits.markers, f["truth"]) < BOUND
    assert torch.equal(f["measurement"].reference_rotation, before)  # its scratch use is undone


def test_the_refit_prediction_follows_the_dynamics_better_than_constant_velocity(template_flight):
    from torch_gpdm.tracking import fit_frames, predict_from_fits

    f = template_flight
    observed, truth = f["observed"], f["truth"]
    fits = fit_frames(observed, f["measurement"], f["model"].X.detach())
    predicted = predict_from_fits(fits, f["measurement"], f["model"].motion_prior())
    assert torch.isnan(predicted[:2]).all() and torch.isfinite(predicted[2:]).all()
    velocity = 2 * observed[1:-1] - observed[:-2]  # frame t from t-1, t-2: the yardstick
    assert _rms(predicted[2:], truth[2:]) < 0.7 * _rms(velocity, truth[2:])


def test_frames_with_too_few_markers_get_no_fit_and_no_prediction(template_flight):
    from torch_gpdm.tracking import fit_frames, predict_from_fits

    f = template_flight
    observed = f["observed"][:8].clone()
    observed[3, 2:] = float("nan")  # two markers left
    fits = fit_frames(observed, f["measurement"], f["model"].X.detach())
    assert fits.fitted.tolist() == [True] * 3 + [False] + [True] * 4
    predicted = predict_from_fits(fits, f["measurement"], f["model"].motion_prior())
    assert torch.isnan(predicted[[0, 1, 4, 5]]).all() and torch.isfinite(predicted[[2, 3, 6, 7]]).all()
