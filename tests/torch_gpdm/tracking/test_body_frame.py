"""The body-frame motion prior: frames from three torso markers, limb coordinates in them, training
runs, and one-step prediction, checked against motions whose answer is known by construction."""

import math

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, fit
from torch_gpdm.tracking import (
    MOTION_CHANNELS,
    BodyFramePrior,
    body_coordinates,
    body_frame_channels,
    body_frame_data,
    body_frame_runs,
    body_frames,
    frame_motion,
    rotation_matrix,
)

TORSO_LOCAL = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.7, 1.5, 0.0]])  # in its own frame, by construction


def _limbs_local(frames: int, phase: float = 0.0, rate: float = 2 * math.pi / 12) -> torch.Tensor:
    """``(T, 2, 3)`` two limb markers on a wingbeat-like loop in the body frame."""
    angle = phase + rate * torch.arange(frames, dtype=torch.float64)
    tip = torch.stack([1.0 + 3 * torch.cos(angle), 4 + 2 * torch.sin(angle), 1.5 * torch.sin(angle + 0.5)], -1)
    wrist = torch.stack([1.0 + torch.cos(angle), 2 + torch.sin(angle), 0.5 * torch.sin(angle)], -1)
    return torch.stack([wrist, tip], 1)


def _flight(frames: int, phase: float, seed: int):
    """World markers ``(T, 5, 3)`` (torso 0-2, limbs 3-4) of a body moving at constant linear and
    angular velocity, with its limbs' body-frame coordinates ``(T, 2, 3)``."""
    generator = torch.Generator().manual_seed(seed)
    spin = 0.05 * torch.randn(3, generator=generator, dtype=torch.float64)
    start = torch.randn(3, generator=generator, dtype=torch.float64)
    velocity = torch.randn(3, generator=generator, dtype=torch.float64)
    t = torch.arange(frames, dtype=torch.float64)[:, None]
    rotation = rotation_matrix(start)[None] @ rotation_matrix(t * spin)  # (T, 3, 3): a constant increment
    origin = 10 + t * velocity
    limbs = _limbs_local(frames, phase)
    local = torch.cat([TORSO_LOCAL.expand(frames, 3, 3), limbs], 1)
    return local @ rotation.transpose(-1, -2) + origin[:, None], limbs, rotation, origin


def test_the_frame_of_a_moved_torso_is_the_motion_itself():
    markers, _, rotation, origin = _flight(10, 0.0, seed=1)
    found_rotation, found_origin = body_frames(markers[:, :3])
    assert torch.allclose(found_rotation, rotation, atol=1e-12)
    assert torch.allclose(found_origin, origin, atol=1e-12)


def test_limb_coordinates_do_not_depend_on_the_body_motion():
    markers, limbs, _, _ = _flight(15, 0.3, seed=2)
    coordinates, _, _ = body_coordinates(markers, [0, 1, 2], [3, 4])
    assert torch.allclose(coordinates, limbs.reshape(15, 6), atol=1e-10)
    assert body_frame_channels(["wst", "tip"]) == ["wst_x", "wst_y", "wst_z", "tip_x", "tip_y", "tip_z"]


def test_a_missing_or_collinear_torso_gives_no_frame():
    markers, _, _, _ = _flight(6, 0.0, seed=3)
    markers[2, 1] = float("nan")
    markers[4, 2] = markers[4, 0] + 0.5 * (markers[4, 1] - markers[4, 0])  # on the line of the other two
    coordinates, rotation, _ = body_coordinates(markers, [0, 1, 2], [3, 4])
    assert torch.isnan(coordinates[[2, 4]]).all() and torch.isfinite(coordinates[[0, 1, 3, 5]]).all()
    assert torch.isnan(rotation[[2, 4]]).all()


def test_training_runs_split_at_gaps_and_keep_the_rate():
    markers, limbs, _, _ = _flight(40, 0.0, seed=4)
    markers[20, 4] = float("nan")  # one tip missing at frame 20
    runs = body_frame_runs(markers, [0, 1, 2], [3, 4], 2, min_length=3)
    expected = limbs.reshape(40, 6)
    assert [len(r) for r in runs] == [10, 9]  # frames 0..18 and 22..38 at every 2nd frame
    assert torch.allclose(runs[0], expected[0:20:2], atol=1e-10)
    assert torch.allclose(runs[1], expected[22::2], atol=1e-10)
    both = body_frame_runs(markers, [0, 1, 2], [3, 4], 2, offsets=2, min_length=3)
    # the odd frames 1..39 at the same rate: frame 20 is not among them, so one unbroken run
    assert [len(r) for r in both] == [10, 9, 20] and torch.allclose(both[2], expected[1::2], atol=1e-10)
    filled = body_frame_runs(markers, [0, 1, 2], [3, 4], 2, min_length=3,
                             fill=lambda block: np.nan_to_num(block, nan=0.0))
    assert [len(r) for r in filled] == [20]


def test_bad_arguments_are_named():
    markers, _, _, _ = _flight(6, 0.0, seed=5)
    with pytest.raises(ValueError, match=r"\(T, M, 3\)"):
        body_coordinates(markers[..., :2], [0, 1, 2], [3])
    with pytest.raises(ValueError, match="exactly 3"):
        body_coordinates(markers, [0, 1], [3])
    with pytest.raises(ValueError, match="both torso and limb"):
        body_coordinates(markers, [0, 1, 2], [2, 3])
    with pytest.raises(ValueError, match="offsets"):
        body_frame_runs(markers, [0, 1, 2], [3, 4], 2, offsets=3)


@pytest.fixture(scope="module")
def trained_prior():
    """A GPDM on three training flights' limb coordinates (different phases and body motions)."""
    runs = [_limbs_local(48, phase).reshape(48, 6) for phase in (0.0, 1.1, 2.3)]
    model = GPDM(runs, latent_dim=2, order=2, kernel="linear+rbf")
    return fit(model, rounds=15).model


def test_prediction_follows_an_unseen_flight_far_better_than_constant_velocity(trained_prior):
    markers, _, _, _ = _flight(30, 0.5, seed=6)  # a phase and a body motion the prior has not seen
    predicted = BodyFramePrior(trained_prior, [0, 1, 2], [3, 4]).predict(markers)
    assert torch.isnan(predicted[:2]).all() and torch.isfinite(predicted[2:]).all()
    # the torso moves at constant velocity: its prediction is exact
    assert torch.allclose(predicted[2:, :3], markers[2:, :3], atol=1e-9)
    errors = (predicted[3:, 3:] - markers[3:, 3:]).norm(dim=-1)
    constant_velocity = (2 * markers[2:-1, 3:] - markers[1:-2, 3:] - markers[3:, 3:]).norm(dim=-1)
    assert float(errors.median()) < 0.2 * float(constant_velocity.median())


def test_a_marker_missing_the_frame_before_is_still_predicted(trained_prior):
    markers, _, _, _ = _flight(20, 0.5, seed=7)
    markers[9, 4] = float("nan")  # the tip unseen at t-1 = 9: the mapped mean stands in
    markers[14, 0] = float("nan")  # no body frame at 14: frames 15 and 16 have no prediction
    predicted = BodyFramePrior(trained_prior, [0, 1, 2], [3, 4]).predict(markers)
    assert torch.isfinite(predicted[10]).all()
    constant_velocity = float((2 * markers[8, 4] - markers[7, 4] - markers[10, 4]).norm())
    assert float((predicted[10, 4] - markers[10, 4]).norm()) < constant_velocity
    assert torch.isnan(predicted[[15, 16]]).all() and torch.isfinite(predicted[17]).all()


def test_a_prior_of_the_wrong_shape_is_refused(trained_prior):
    with pytest.raises(ValueError, match="D=6 columns.*need 3 \\(or 9 with the frame's motion\\)"):
        BodyFramePrior(trained_prior, [0, 1, 2], [3])
    first_order = GPDM([_limbs_local(20).reshape(20, 6)], latent_dim=2, order=1)
    with pytest.raises(ValueError, match="order-2"):
        BodyFramePrior(first_order, [0, 1, 2], [3, 4])
    with pytest.raises(ValueError, match="three torso markers"):
        BodyFramePrior(trained_prior, [0, 1, 3], [3, 4])


def _bobbing_flight(frames: int, phase: float, heading: float):
    """World markers ``(T, 5, 3)`` of a body flying forward along its own x axis that heaves and
    pitches with its wingbeat (the limbs' loop), under a constant heading."""
    angle = phase + 2 * math.pi / 12 * torch.arange(frames, dtype=torch.float64)
    # pitch with the beat, a little roll and yaw
    sway = torch.stack([0.1 * torch.sin(angle + 1), 0.3 * torch.sin(angle), 0.05 * torch.cos(angle)], -1)
    pitch = rotation_matrix(sway)
    turn = rotation_matrix(torch.tensor([0.0, 0.0, heading], dtype=torch.float64))
    rotation = turn @ pitch
    course = torch.stack([0.8 * torch.arange(frames, dtype=torch.float64), 0.4 * torch.sin(angle + 1.2),
                          1.5 * torch.sin(angle + 0.4)], -1)
    origin = course @ turn.T
    local = torch.cat([TORSO_LOCAL.expand(frames, 3, 3), _limbs_local(frames, phase)], 1)
    return local @ rotation.transpose(-1, -2) + origin[:, None]


def test_the_frame_motion_round_trips():
    markers = _bobbing_flight(12, 0.2, 0.7)
    _, rotation, origin = body_coordinates(markers, [0, 1, 2], [3, 4])
    motion = frame_motion(rotation, origin)
    assert torch.isnan(motion[0]).all()
    rebuilt_rotation = rotation[:-1] @ rotation_matrix(motion[1:, 3:])
    rebuilt_origin = origin[:-1] + (rotation[:-1] @ motion[1:, :3, None])[..., 0]
    assert torch.allclose(rebuilt_rotation, rotation[1:], atol=1e-12)
    assert torch.allclose(rebuilt_origin, origin[1:], atol=1e-12)
    data, _, _ = body_frame_data(markers, [0, 1, 2], [3, 4], motion=True)
    assert data.shape == (12, 12) and torch.equal(data[:, 6:].isnan(), motion.isnan())
    assert body_frame_channels(["a"], motion=True)[3:] == list(MOTION_CHANNELS)


def test_a_prior_on_the_frame_motion_follows_the_body_bobbing_with_the_wingbeat():
    runs = [r for phase, heading in ((0.0, 0.0), (1.1, 1.0), (2.3, -0.8))
            for r in body_frame_runs(_bobbing_flight(48, phase, heading), [0, 1, 2], [3, 4], 1, motion=True)]
    assert [r.shape for r in runs] == [(47, 12)] * 3  # the first frame has no motion into it
    model = fit(GPDM(runs, latent_dim=2, order=2, kernel="linear+rbf"), rounds=15).model
    prior = BodyFramePrior(model, [0, 1, 2], [3, 4])
    assert prior.motion
    markers = _bobbing_flight(30, 0.5, 2.0)  # an unseen phase and heading
    predicted = prior.predict(markers)
    assert torch.isnan(predicted[:2]).all() and torch.isfinite(predicted[3:]).all()
    errors = (predicted[3:] - markers[3:]).norm(dim=-1)
    constant_velocity = (2 * markers[2:-1] - markers[1:-2] - markers[3:]).norm(dim=-1)
    # the torso bobs: constant velocity misses it, the prior's frame motion follows it
    assert float(errors[:, :3].median()) < 0.2 * float(constant_velocity[:, :3].median())
    assert float(errors[:, 3:].median()) < 0.2 * float(constant_velocity[:, 3:].median())


def test_frames_fitted_on_their_own_also_predict_and_a_bad_window_is_named(trained_prior):
    markers, _, _, _ = _flight(20, 0.5, seed=8)
    alone = BodyFramePrior(trained_prior, [0, 1, 2], [3, 4], window=0).predict(markers)
    constant_velocity = (2 * markers[2:-1, 3:] - markers[1:-2, 3:] - markers[3:, 3:]).norm(dim=-1)
    assert float((alone[3:, 3:] - markers[3:, 3:]).norm(dim=-1).median()) < 0.2 * float(constant_velocity.median())
    with pytest.raises(ValueError, match="window"):
        BodyFramePrior(trained_prior, [0, 1, 2], [3, 4], window=2.5)


def test_a_wingbeat_long_gap_is_filled_far_better_than_by_interpolation(trained_prior):
    from capture.gapfill import interpolate_gaps

    markers, _, _, _ = _flight(40, 0.5, seed=9)
    gappy = markers.clone()
    gappy[15:27, 4] = float("nan")  # the tip hidden for one whole loop (12 frames)
    gappy[5, 3] = float("nan")  # and the wrist for one frame
    filled = BodyFramePrior(trained_prior, [0, 1, 2], [3, 4]).fill(gappy)
    assert torch.equal(filled[~torch.isnan(gappy)], gappy[~torch.isnan(gappy)])  # what was seen stays
    assert torch.isfinite(filled).all()
    error = (filled[15:27, 4] - markers[15:27, 4]).norm(dim=-1)
    spline = torch.as_tensor(interpolate_gaps(gappy.numpy(), method="spline"))
    assert float(error.median()) < 0.1 * float((spline[15:27, 4] - markers[15:27, 4]).norm(dim=-1).median())
    assert float((filled[5, 3] - markers[5, 3]).norm()) < 0.05


def test_the_flights_own_offset_is_averaged_over_frames_not_taken_from_one(trained_prior):
    """The tip sits 0.4 off the training flights' (its own marker placement) and carries marker noise
    in every frame: the offset averaged over 6 frames either side of the gap carries less of the
    frames' noise into the gap than the two edge frames' own residuals (1/sqrt(6) of it, for
    independent noise). Measured as the fill's change when the noise is added, over four draws of
    it, so that the GP's own fill error on this unseen flight (the same with and without noise)
    does not decide the comparison."""
    markers, _, _, _ = _flight(40, 0.5, seed=10)
    rotation, _ = body_frames(markers[:, :3])
    markers[:, 4] += 0.4 * rotation[:, :, 2]  # off the loop by 0.4 along the body's z axis
    truth = markers.clone()
    prior = BodyFramePrior(trained_prior, [0, 1, 2], [3, 4])
    clean = truth.clone()
    clean[15:27, 4] = float("nan")
    clean_fill = {k: prior.fill(clean, offset_frames=k)[15:27, 4] for k in (0, 6)}
    carried, errors = {0: [], 6: []}, {0: [], 6: []}
    for seed in range(11, 15):
        generator = torch.Generator().manual_seed(seed)
        markers = truth + 0.0
        markers[:, 4] += 0.1 * torch.randn(markers[:, 4].shape, generator=generator, dtype=torch.float64)
        markers[15:27, 4] = float("nan")
        for k in (0, 6):
            filled = prior.fill(markers, offset_frames=k)[15:27, 4]
            carried[k].append(float((filled - clean_fill[k]).norm(dim=-1).median()))
            errors[k].append(float((filled - truth[15:27, 4]).norm(dim=-1).median()))
    mean = {k: sum(v) / len(v) for k, v in carried.items()}
    assert mean[6] < 0.6 * mean[0], carried
    assert sum(errors[6]) / len(errors[6]) < 0.25, errors
    with pytest.raises(ValueError, match="offset_frames"):
        prior.fill(markers, offset_frames=-1)
