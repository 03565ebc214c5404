"""Labelling unlabelled points with a body-frame predictor, on bobbing flights whose labels are
known by construction: the start search, torso first, recovery after the torso is lost, and
points that belong to no modelled marker."""

import math

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, fit
from torch_gpdm.tracking import BodyFramePrior, body_frame_runs, label_body_frame, rotation_matrix

TORSO_LOCAL = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.7, 1.5, 0.0]])
RATE = 2 * math.pi / 12  # frames per wingbeat: 12


def _limbs_local(angle: torch.Tensor) -> torch.Tensor:
    """``(T, 3, 3)`` three limb markers on wingbeat loops in the body frame (about 1.5-3 apart)."""
    wrist = torch.stack([1.0 + torch.cos(angle), 2 + torch.sin(angle), 0.5 * torch.sin(angle)], -1)
    tip = torch.stack([1.0 + 3 * torch.cos(angle), 4 + 2 * torch.sin(angle), 1.5 * torch.sin(angle + 0.5)], -1)
    knee = torch.stack([-1.5 + 0.3 * torch.cos(angle), 0.5 + 0.2 * torch.sin(angle),
                        -1.0 + 0.2 * torch.cos(angle + 0.3)], -1)
    return torch.stack([wrist, tip, knee], 1)


def _flight(frames: int, phase: float, heading: float) -> torch.Tensor:
    """World markers ``(T, 6, 3)`` (torso 0-2, limbs 3-5) of a body flying along its x axis that
    heaves and pitches with the beat."""
    angle = phase + RATE * torch.arange(frames, dtype=torch.float64)
    sway = torch.stack([0.1 * torch.sin(angle + 1), 0.3 * torch.sin(angle), 0.05 * torch.cos(angle)], -1)
    turn = rotation_matrix(torch.tensor([0.0, 0.0, heading], dtype=torch.float64))
    rotation = turn @ rotation_matrix(sway)
    course = torch.stack([0.8 * torch.arange(frames, dtype=torch.float64), 0.4 * torch.sin(angle + 1.2),
                          1.5 * torch.sin(angle + 0.4)], -1)
    local = torch.cat([TORSO_LOCAL.expand(frames, 3, 3), _limbs_local(angle)], 1)
    return local @ rotation.transpose(-1, -2) + (course @ turn.T)[:, None]


@pytest.fixture(scope="module")
def prior():
    runs = [r for phase, heading in ((0.0, 0.0), (1.1, 1.0), (2.3, -0.8))
            for r in body_frame_runs(_flight(48, phase, heading), [0, 1, 2], [3, 4, 5], 1, motion=True)]
    model = fit(GPDM(runs, latent_dim=2, order=2, kernel="linear+rbf"), rounds=15).model
    return BodyFramePrior(model, [0, 1, 2], [3, 4, 5])


def _templates(prior) -> np.ndarray:
    model = prior.model
    return (model.Y + model.mean).detach().numpy()[:, :9].reshape(-1, 3, 3)


def _shuffled(markers: torch.Tensor, seed: int, clutter: int = 0):
    """Each frame's points in a random order (``clutter`` extra points far from every marker
    appended first): ``(points (T, K, 3), truth (T, K))``, -1 for the clutter."""
    generator = np.random.default_rng(seed)
    frames, count = markers.shape[:2]
    extra = markers[:, :1].numpy() + np.array([0.0, 0.0, 9.0]) + generator.normal(size=(frames, clutter, 3))
    points = np.concatenate([markers.numpy(), extra], 1)
    truth = np.concatenate([np.arange(count), -np.ones(clutter, dtype=int)])
    order = np.stack([generator.permutation(count + clutter) for _ in range(frames)])
    return np.take_along_axis(points, order[..., None], 1), truth[order]


def test_an_unseen_flight_is_labelled_from_scratch_without_a_wrong_label(prior):
    markers = _flight(36, 0.5, 2.0)  # an unseen phase and heading; no frame's labels given
    points, truth = _shuffled(markers, seed=1, clutter=2)
    labels = label_body_frame(points, prior, torso_shape=TORSO_LOCAL, templates=_templates(prior), gate=0.8)
    given = labels.marker_of_point >= 0
    assert not (given & (labels.marker_of_point != truth)).any()
    assert (given == (truth >= 0)).mean() > 0.97  # nearly every marker labelled, no clutter point
    assert labels.searched[:2].all() and labels.searched.sum() <= 3  # searched only to start
    placed = labels.labelled(points)
    labelled = np.isfinite(placed).all(-1)
    assert np.array_equal(placed[labelled], markers.numpy()[labelled])


def test_a_lost_torso_is_found_again_by_the_search(prior):
    """Over 6 fit paths of the prior (the fixture's start and five perturbed by 1e-13, 2026-12-24): no
    wrong label, nothing labelled in the gap, the search from frame 14 to 18, and 0-3 of the 198
    marker-frames outside the gap left unlabelled (one path labelled all; the bar had assumed it).
    A search that never found the torso again would leave the 114 after the gap unlabelled."""
    markers = _flight(36, 1.7, -1.2)
    markers[14:17, 1] = float("nan")  # the second torso marker unseen for three frames
    points, truth = _shuffled(markers, seed=2)
    labels = label_body_frame(points, prior, torso_shape=TORSO_LOCAL, templates=_templates(prior), gate=0.8)
    given = labels.marker_of_point >= 0
    assert not (given & (labels.marker_of_point != truth)).any()
    assert labels.searched[14:19].any()  # where the torso came back without a labelled history
    # without its torso a frame has no body frame, so its limbs are left unlabelled, not guessed
    assert not given[14:17].any()
    outside = np.concatenate([given[:14], given[17:]])
    assert (~outside).sum() <= 6  # at least 97 % labelled


def test_constant_velocity_history_labelling_is_beaten_where_markers_cross(prior):
    """The independent yardstick: a history labeller that predicts each marker at constant velocity
    (the same gate and Hungarian assignment, given the first two frames' true labels) at 6 frames a
    wingbeat, where the tips' paths curve and cross between frames. It labels none right. The prior
    labels 0.90 on three fit paths started 1e-13 off the fixture's, and 0.82 on the fixture's own
    since its fit holds noise precisions on the box edge (three frames a wingbeat lose markers there
    and are searched again), so the bar is 0.75."""
    from scipy.optimize import linear_sum_assignment

    markers = _flight(48, 0.5, 2.0)[::2]  # 6 frames a beat: large motions between frames
    points, truth = _shuffled(markers, seed=3)
    labels = label_body_frame(points, prior, torso_shape=TORSO_LOCAL, templates=_templates(prior), gate=0.8)
    ours = ((labels.marker_of_point >= 0) & (labels.marker_of_point == truth)).mean()
    placed = markers.numpy().copy()  # the truth for the first two frames, then constant velocity
    right = 0
    for t in range(2, len(points)):
        prediction = 2 * placed[t - 1] - placed[t - 2]
        prediction = np.where(np.isfinite(prediction), prediction, placed[t - 1])  # a lost marker: its last place
        cost = np.nan_to_num(np.linalg.norm(prediction[:, None] - points[t][None], axis=-1), nan=1e9)
        rows, cols = linear_sum_assignment(cost)
        keep = cost[rows, cols] < 0.8
        placed[t] = np.nan
        placed[t, rows[keep]] = points[t, cols[keep]]
        right += int((truth[t, cols[keep]] == rows[keep]).sum())
    assert ours > 0.75 and right / truth[2:].size < ours - 0.2, (ours, right / truth[2:].size)


def test_bad_input_is_named(prior):
    points = np.zeros((4, 6, 2))
    with pytest.raises(ValueError, match=r"\(T, K, 3\)"):
        label_body_frame(points, prior, torso_shape=TORSO_LOCAL, templates=_templates(prior), gate=1.0)
    with pytest.raises(ValueError, match="gate"):
        label_body_frame(np.zeros((4, 6, 3)), prior, torso_shape=TORSO_LOCAL, templates=_templates(prior), gate=0.0)
    with pytest.raises(ValueError, match="templates"):
        label_body_frame(np.zeros((4, 6, 3)), prior, torso_shape=TORSO_LOCAL, templates=np.zeros((5, 2, 3)), gate=1.0)
