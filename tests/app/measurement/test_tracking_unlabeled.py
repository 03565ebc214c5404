"""Tracking unlabeled points: the labels come from the tracker's own predictions (and, at the
first frame, from the prior's poses), checked against the known permutation that shuffled the
synthetic flight's markers (``test_tracking.flight``: truth independent of the trackers)."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kinematics.transforms import rpy_to_matrix
from torch_gpdm.app.measurement import SkeletonMeasurement, track_markers
from torch_gpdm.tracking import TrackerSettings
from torch_gpdm.tracking.labelling import locate_markers, start_rotations

from test_tracking import BOUND, SIGMA, flight  # noqa: F401 (the shared synthetic-flight fixture)


def _shuffle(markers: torch.Tensor, seed: int, clutter: int = 3, drop: float = 0.1):
    """Points ``(T, M + clutter, 3)``: each frame's markers in a random order, ``clutter`` stray
    points around the body, a fraction ``drop`` of the rows missing (not at the first frame);
    and ``order (T, M + clutter)``: the marker of each row (-1: clutter)."""
    g = torch.Generator().manual_seed(seed)
    frames, m, _ = markers.shape
    stray = markers.nanmean(1, keepdim=True) + 3.0 * torch.randn(frames, clutter, 3, generator=g, dtype=markers.dtype)
    points = torch.cat([markers, stray], 1)
    order = torch.stack([torch.randperm(m + clutter, generator=g) for _ in range(frames)])
    points = torch.stack([points[t, order[t]] for t in range(frames)])
    marker_of = torch.where(order < m, order, -1)
    gone = torch.rand(frames, m + clutter, generator=g) < drop
    gone[0] = False
    points[gone] = float("nan")
    return points, marker_of, gone


def _label_scores(point_of: np.ndarray, marker_of: torch.Tensor, gone: torch.Tensor):
    """(fraction of given labels that are right, fraction of the visible markers labelled)."""
    right = given = 0
    for t in range(point_of.shape[0]):
        for m, row in enumerate(point_of[t]):
            if row >= 0:
                given += 1
                right += int(marker_of[t, row]) == m
    visible = int(((marker_of >= 0) & ~gone).sum())
    return right / max(given, 1), given / visible


@pytest.mark.parametrize("method", ["ukf", "iekf"])
def test_shuffled_points_with_clutter_are_labelled_and_tracked(flight, method):  # noqa: F811
    points, marker_of, gone = _shuffle(flight["observed"], seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = track_markers(points, flight["model"], flight["tree"], flight["points"], settings=flight["settings"],
                               method=method, unlabeled=True)
    right, labelled = _label_scores(result.extras["point_of"], marker_of, gone)
    assert right == 1.0
    assert labelled >= 0.98
    assert result.extras["start"].n_labelled == 12
    # tracked as well as from labelled markers (test_tracking's bound)
    assert float(((result.markers - flight["truth"]) ** 2).mean().sqrt()) <= BOUND
    # the labelled points are the observed markers where labelled
    ordered = result.labelled(points)
    have = torch.isfinite(ordered).all(-1)
    torch.testing.assert_close(ordered[have], flight["observed"][have])


def _other_flight(tree, period: float = 10.0, scale: float = 1.3, steps: int = 40) -> torch.Tensor:
    """Observed markers ``(steps, M, 3)`` of a flight the prior has not seen: the joints of
    ``test_tracking.flight``'s training motion (same seed, same amplitudes and phases) beating
    faster (``period`` frames, the prior's 12) and wider (``scale``), half a radian later,
    placed by the same rigid motion, with the same noise."""
    revolute = [n for n, r in zip(tree.joint_names, tree.is_revolute.tolist()) if r]
    columns = [tree.joint_index(n) for n in revolute]
    g = torch.Generator().manual_seed(1)
    amp = scale * (0.2 + 0.3 * torch.rand(len(revolute), generator=g, dtype=torch.float64))
    phase = 2 * math.pi * torch.rand(len(revolute), generator=g, dtype=torch.float64) + 0.7
    t = torch.arange(steps, dtype=torch.float64)[:, None]
    q = tree.zero().expand(steps, -1).clone()
    q[:, columns] = (tree.zero()[columns] + amp * torch.sin(2 * math.pi * t / period + phase)
                     + 0.3 * amp * torch.sin(4 * math.pi * t / period + 2 * phase))
    rotation = rpy_to_matrix(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64))
    translation = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64) + 0.3 * t * torch.tensor(
        [1.0, 0.5, -0.2], dtype=torch.float64)
    truth = tree.point_positions(q) @ rotation.T + translation[:, None]
    return truth + SIGMA * torch.randn(truth.shape, generator=g, dtype=torch.float64)


def _track_shuffled(flight, observed, seed: int, **settings):  # noqa: F811
    points, marker_of, gone = _shuffle(observed, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = track_markers(points, flight["model"], flight["tree"], flight["points"], method="iekf", unlabeled=True,
                               settings=dataclasses.replace(flight["settings"], **settings))
    return result, _label_scores(result.extras["point_of"], marker_of, gone)


def test_velocity_labels_keep_a_flight_the_prior_models(flight):  # noqa: F811
    """With velocity labels on the prior's own kind of flight, the prior's labels still win
    where they explain the points better: every label right, as without them."""
    result, (right, labelled) = _track_shuffled(flight, flight["observed"], seed=5, velocity_labels=True)
    assert right == 1.0 and labelled >= 0.98
    assert result.extras["by_velocity"].any()
    assert float(((result.markers - flight["truth"]) ** 2).mean().sqrt()) <= BOUND


def test_velocity_labels_on_a_flight_the_prior_has_not_seen(flight):  # noqa: F811
    """A flight beating faster and wider than the prior's (``_other_flight``): the prior's
    predictions miss by more than the markers' own motion, so its labels go wrong; each marker's
    velocity, checked by the prior's shapes, labels it. Over six shuffles of the points, since one
    shuffle's score ranges widely (0.64-1.0 right with velocity labels, 0.59-0.94 without). The
    prior's fit decides the averages too: over four fit paths (the fixture's and three started 1e-13
    off it) 0.865-0.877 right against 0.743-0.802 without (a gain of 0.065-0.12), 0.526-0.552
    labelled; before the fit held its noise precisions on the box edge, 0.853-0.958 against
    0.733-0.777."""
    observed = _other_flight(flight["tree"])
    right_with, labelled_with, right_without = [], [], []
    for seed in range(6):
        _, (right, labelled) = _track_shuffled(flight, observed, seed=seed, velocity_labels=True)
        right_with.append(right)
        labelled_with.append(labelled)
        right_without.append(_track_shuffled(flight, observed, seed=seed, velocity_labels=False)[1][0])
    mean = {name: sum(v) / len(v) for name, v in
            (("right", right_with), ("labelled", labelled_with), ("right without", right_without))}
    assert mean["right"] >= 0.84 and mean["right"] >= mean["right without"] + 0.05, mean
    assert mean["labelled"] >= 0.5, mean


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("between", [False, True])
def test_first_frame_labels_any_orientation(flight, seed, between):  # noqa: F811
    """A training pose turned to a random orientation (scipy's uniform rotations), moved, shuffled,
    one marker missing and two stray points added: every remaining marker gets its point when the
    pose is a candidate; halfway between two training poses (every other one a candidate), no
    label is wrong and most markers get one."""
    model, tree = flight["model"], flight["tree"]
    measurement = SkeletonMeasurement(model, tree, flight["points"])
    latents = model.X.detach()
    shapes = measurement.local(latents[::2])
    rotation = torch.as_tensor(Rotation.random(random_state=seed).as_matrix())
    g = torch.Generator().manual_seed(seed)
    k = 8 + 6 * seed
    pose = measurement.local((latents[k] + latents[k + 1]) / 2 if between else latents[k])
    world = pose @ rotation.T + torch.tensor([10.0, -4.0, 2.0], dtype=torch.float64)
    world = world + 0.05 * torch.randn(world.shape, generator=g, dtype=torch.float64)
    keep = torch.ones(12, dtype=torch.bool)
    keep[seed] = False
    stray = world.mean(0) + 3.0 * torch.randn(2, 3, generator=g, dtype=torch.float64)
    candidates = torch.cat([world[keep], stray])
    order = torch.randperm(candidates.shape[0], generator=g)
    located = locate_markers(shapes, candidates[order])
    marker_rows = torch.arange(12)[keep]
    expected = np.full(12, -1)
    for row, source in enumerate(order.tolist()):
        if source < len(marker_rows):
            expected[int(marker_rows[source])] = row
    if between:
        given = located.point_of >= 0
        np.testing.assert_array_equal(located.point_of[given], expected[given])
        assert given.sum() >= 7, located.point_of
    else:
        np.testing.assert_array_equal(located.point_of, expected)
        assert located.rms < 0.2


def test_start_rotations_cover_every_orientation():
    """No orientation is more than ~45 degrees from a start (checked on 400 uniform ones)."""
    starts = Rotation.from_matrix(start_rotations().numpy())
    probes = Rotation.random(400, random_state=0)
    worst = max(min((probe * s.inv()).magnitude() for s in starts) for probe in probes)
    assert len(starts) == 84 and math.degrees(worst) < 50


def test_empty_frames_coast_and_bad_unlabeled_input(flight):  # noqa: F811
    points, _, _ = _shuffle(flight["observed"][:12], seed=2, clutter=0, drop=0.0)
    points[5] = float("nan")
    with pytest.warns(UserWarning, match="coasted"):
        result = track_markers(points, flight["model"], flight["tree"], flight["points"], settings=flight["settings"],
                               unlabeled=True)
    assert result.coasted.tolist() == [t == 5 for t in range(12)]
    assert (result.extras["point_of"][5] == -1).all()
    few = points.clone()
    few[0, 2:] = float("nan")
    with pytest.raises(ValueError, match="at least 3"):
        track_markers(few, flight["model"], flight["tree"], flight["points"], unlabeled=True)
    with pytest.raises(ValueError, match=r"shape \(T, M=.*, 3\)"):
        track_markers(points[..., :2], flight["model"], flight["tree"], flight["points"], unlabeled=True)
    with pytest.raises(ValueError, match="needs a gate"):
        track_markers(points, flight["model"], flight["tree"], flight["points"], unlabeled=True,
                      settings=TrackerSettings(gate_probability=1.0))
    labelled = track_markers(flight["observed"][:5], flight["model"], flight["tree"], flight["points"],
                             settings=flight["settings"])
    with pytest.raises(ValueError, match="unlabeled=True"):
        labelled.labelled(points[:5])
