"""Tracking with a GPDM motion prior on a synthetic flight whose truth is known.

The truth is generated independently of the trackers: a GPDM trained on flapping joint angles
of the DH wing simulates a latent trajectory, its observation map gives the joint angles, the
wing's forward kinematics the markers, and a known rigid motion (rotation from
``kinematics.transforms.rpy_to_matrix``, constant-velocity translation) places them in the
world; Gaussian noise of known size makes the measurements.

Error bound: per frame, a least-squares fit of the 9 parameters that place the markers (6 pose,
3 latent) to the 36 noisy coordinates of 12 markers reconstructs them with rms error
``sigma * sqrt(9 / 36) = sigma / 2`` per coordinate; a filter that also has the prior must not
do worse. We allow 20% for the nonlinearity and the start (the particle filter, with its Monte
Carlo error, 50%).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kinematics import bat_wing
from kinematics.transforms import rpy_to_matrix
from torch_gpdm import GPDM
from torch_gpdm.app.measurement import SkeletonMeasurement, load_prior, track_markers
from torch_gpdm.tracking import TrackerSettings
from torch_gpdm.tracking.measurement import fit_rigid, rotation_matrix

SIGMA = 0.05  # cm, measurement noise per coordinate
STEPS = 30
BOUND = 1.2 * SIGMA * math.sqrt(9 / 36)


@pytest.fixture(scope="module")
def flight():
    tree = bat_wing("R")
    revolute = [n for n, r in zip(tree.joint_names, tree.is_revolute.tolist()) if r]
    columns = [tree.joint_index(n) for n in revolute]
    g = torch.Generator().manual_seed(1)
    t = torch.arange(72, dtype=torch.float64)[:, None]
    amp = 0.2 + 0.3 * torch.rand(len(revolute), generator=g, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(len(revolute), generator=g, dtype=torch.float64)
    training = (tree.zero()[columns] + amp * torch.sin(2 * math.pi * t / 12 + phase)
                + 0.3 * amp * torch.sin(4 * math.pi * t / 12 + 2 * phase))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM([training], latent_dim=3, order=2, channels=revolute)
        model.fit(rounds=10, iterations=20, balance="auto")
    latents = model.simulate(STEPS, samples=1, generator=torch.Generator().manual_seed(2))[0]
    joint_values, _ = model.project(latents)
    q = tree.zero().expand(STEPS, -1).clone()
    q[:, columns] = joint_values
    rotation = rpy_to_matrix(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64))
    steps = torch.arange(STEPS, dtype=torch.float64)[:, None]
    translation = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64) + 0.3 * steps * torch.tensor(
        [1.0, 0.5, -0.2], dtype=torch.float64)
    truth = tree.point_positions(q) @ rotation.T + translation[:, None]
    observed = truth + SIGMA * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    settings = TrackerSettings(marker_noise=SIGMA, base_acceleration=0.02, rotation_acceleration=0.005)
    return {"tree": tree, "model": model, "truth": truth, "observed": observed, "settings": settings,
            "points": tree.point_names, "translation": translation}


def _rms(a, b):
    return float(((a - b) ** 2).mean().sqrt())


def _inside_gate(result, truth):
    """Fraction of true marker positions inside their predicted gates (frames after the first)."""
    hits = [result.in_gate(truth[t], frame=t).diagonal() for t in range(1, truth.shape[0])]
    return float(torch.stack(hits).double().mean())


def test_unscented_tracker_beats_the_measurement_noise(flight):
    result = track_markers(flight["observed"], flight["model"], flight["tree"], flight["points"], method="ukf",
                           settings=flight["settings"])
    assert result.markers.shape == flight["truth"].shape
    assert _rms(result.markers, flight["truth"]) < BOUND
    assert _rms(flight["observed"], flight["truth"]) > 0.8 * SIGMA  # the noise is what we think it is
    assert not result.coasted.any()
    # base translation estimated: the first marker sits on the shoulder, the base point
    assert float((result.poses[:, :3] - flight["translation"]).norm(dim=-1).median()) < 3 * SIGMA
    # the one-step predictions' gates (99.9%) hold the truth
    assert _inside_gate(result, flight["truth"]) > 0.95
    assert result.covariances.shape == (STEPS, 18, 18)
    assert torch.linalg.eigvalsh(result.covariances).min() > 0


def test_iterated_tracker_beats_the_measurement_noise(flight):
    result = track_markers(flight["observed"][:15], flight["model"], flight["tree"], flight["points"], method="iekf",
                           settings=flight["settings"])
    assert _rms(result.markers, flight["truth"][:15]) < BOUND
    assert _inside_gate(result, flight["truth"][:15]) > 0.95


def test_autograd_measurement_jacobian_matches_finite_differences(flight):
    measurement = SkeletonMeasurement(flight["model"], flight["tree"], flight["points"])
    latent = flight["model"].X.detach()[5] + 0.01
    pose = torch.tensor([0.5, -1.0, 2.0, 0.1, -0.2, 0.3], dtype=torch.float64)
    # the autograd path computes what the batched (no-grad) path computes
    torch.testing.assert_close(measurement(pose, latent, differentiable=True), measurement(pose, latent),
                               rtol=0, atol=1e-10)
    state = torch.cat([pose, latent]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s: measurement(s[:6], s[6:], differentiable=True), (state,),
                                    eps=1e-6, atol=1e-5)


def test_particle_tracker_beats_the_measurement_noise(flight):
    result = track_markers(flight["observed"][:15], flight["model"], flight["tree"], flight["points"], method="particle",
                           settings=flight["settings"], particles=500, seed=3)
    assert _rms(result.markers, flight["truth"][:15]) < 1.5 * SIGMA * math.sqrt(9 / 36)
    assert _inside_gate(result, flight["truth"][:15]) > 0.9


def test_missing_markers_and_empty_frames_coast_on_the_prior(flight):
    observed = flight["observed"].clone()
    g = torch.Generator().manual_seed(5)
    hidden = torch.rand(observed.shape[:2], generator=g) < 0.3
    hidden[0] = False
    observed[hidden] = float("nan")
    empty = [12, 13, 14]
    observed[empty] = float("nan")
    with pytest.warns(UserWarning, match=r"coasted on the motion prior through 3 frame"):
        result = track_markers(observed, flight["model"], flight["tree"], flight["points"], settings=flight["settings"])
    assert result.coasted.nonzero().flatten().tolist() == empty
    truth = flight["truth"]
    # with 70% of the markers: bound scaled by sqrt(1 / 0.7) (fewer coordinates per parameter)
    after = slice(18, None)
    assert _rms(result.markers[after], truth[after]) < BOUND / math.sqrt(0.7)
    # through the gap the prior's predictions keep the truth in their gates
    coast_hits = torch.stack([result.in_gate(truth[t], frame=t).diagonal() for t in empty])
    assert float(coast_hits.double().mean()) > 0.9
    # the gap widens the uncertainty
    assert float(result.predicted_cov[14].diagonal(dim1=-2, dim2=-1).mean()) > float(
        result.predicted_cov[11].diagonal(dim1=-2, dim2=-1).mean())


def test_next_frame_prediction_gates_the_next_detections(flight):
    result = track_markers(flight["observed"][:20], flight["model"], flight["tree"], flight["points"],
                           settings=flight["settings"])
    gate = result.in_gate(flight["truth"][20])  # (K=M, M)
    assert bool(gate.diagonal().all())
    # a detection 1 cm away is far outside a gate a few sigma wide
    assert not bool(result.in_gate(flight["truth"][20] + 1.0).diagonal().any())


def test_outliers_are_gated_out(flight):
    observed = flight["observed"].clone()
    observed[10, 4] += 5.0
    result = track_markers(observed, flight["model"], flight["tree"], flight["points"], settings=flight["settings"])
    assert result.rejected.nonzero().tolist() == [[10, 4]]
    assert _rms(result.markers, flight["truth"]) < BOUND


def test_a_checkpoint_serves_as_prior(flight, tmp_path):
    path = flight["model"].save(tmp_path / "wing.pt")
    model = load_prior(path, flight["tree"])
    result = track_markers(flight["observed"][:10], model, flight["tree"], flight["points"], settings=flight["settings"])
    assert _rms(result.markers, flight["truth"][:10]) < BOUND


def test_checkpoint_with_foreign_joint_names_is_refused(flight, tmp_path):
    model = flight["model"]
    foreign = GPDM([model.Y + model.mean], latent_dim=3, order=2, X=model.X.detach(),
                   channels=[f"knee_{i}" for i in range(model.data_dim)])
    path = foreign.save(tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"do not match skeleton 'bat-wing-R'.*knee_0"):
        load_prior(path, flight["tree"])
    with pytest.raises(ValueError, match=r"do not match skeleton"):
        track_markers(flight["observed"], foreign, flight["tree"], flight["points"])
    nameless = GPDM([model.Y + model.mean], latent_dim=3, order=2, X=model.X.detach())
    with pytest.raises(ValueError, match=r"names no joints"):
        load_prior(nameless.save(tmp_path / "nameless.pt"), flight["tree"])
    with pytest.raises(FileNotFoundError, match=r"no GPDM checkpoint"):
        load_prior(tmp_path / "missing.pt", flight["tree"])


def test_bad_marker_input_gets_clear_messages(flight):
    args = (flight["model"], flight["tree"], flight["points"])
    empty_start = flight["observed"].clone()
    empty_start[0] = float("nan")
    with pytest.raises(ValueError, match=r"first frame shows 0 marker"):
        track_markers(empty_start, *args)
    with pytest.raises(ValueError, match=r"shape \(T, M=12, 3\)"):
        track_markers(flight["observed"][:, :5], *args)
    bad = flight["observed"].clone()
    bad[3, 2, 1] = float("inf")
    with pytest.raises(ValueError, match=r"inf"):
        track_markers(bad, *args)
    with pytest.raises(ValueError, match=r"gate_probability must be in"):
        TrackerSettings(gate_probability=1.5)
    with pytest.raises(ValueError, match=r"method must be one of"):
        track_markers(flight["observed"], *args, method="kalman")
    with pytest.raises(ValueError, match=r"no point named"):
        SkeletonMeasurement(flight["model"], flight["tree"], ["shoulder_R", "nose"])
    with pytest.raises(ValueError, match=r"marker_noise must be a positive"):
        TrackerSettings(marker_noise=0.0)


def test_rotation_matrix_matches_scipy():
    rotvec = torch.tensor([[0.3, -0.2, 1.1], [1e-9, 0.0, 0.0], [2.5, 1.0, -0.4]], dtype=torch.float64)
    expected = torch.from_numpy(Rotation.from_rotvec(rotvec.numpy()).as_matrix())
    torch.testing.assert_close(rotation_matrix(rotvec), expected, rtol=0, atol=1e-12)


def test_fit_rigid_recovers_a_known_motion():
    g = torch.Generator().manual_seed(0)
    source = torch.randn(1, 6, 3, generator=g, dtype=torch.float64)
    rotation = rpy_to_matrix(torch.tensor([2.0, -0.7, 2.9], dtype=torch.float64))  # far from identity
    shift = torch.tensor([0.5, -3.0, 8.0], dtype=torch.float64)
    target = source[0] @ rotation.T + shift
    target[2] = float("nan")
    seen = torch.isfinite(target).all(-1)
    found, moved, rms = fit_rigid(source, target, seen)
    torch.testing.assert_close(found[0], rotation, rtol=0, atol=1e-10)
    torch.testing.assert_close(moved[0], shift, rtol=0, atol=1e-10)
    assert float(rms[0]) < 1e-10


def test_unlabeled_detections_get_their_markers(flight):
    result = track_markers(flight["observed"][:20], flight["model"], flight["tree"], flight["points"],
                           settings=flight["settings"])
    g = torch.Generator().manual_seed(8)
    frame = flight["truth"][20] + SIGMA * torch.randn(12, 3, generator=g, dtype=torch.float64)
    order = torch.randperm(12, generator=g)
    clutter = frame[:1] + 10.0
    detections = torch.cat([frame[order], clutter])
    assignment = result.assign(detections)
    # detection i is marker order[i]: marker m is detection argsort(order)[m]
    np.testing.assert_array_equal(assignment.detection_of, torch.argsort(order).numpy())
    assert assignment.unassigned == [12]
    assert assignment.ambiguous_markers == [] and assignment.ambiguous_detections == []
    # a second detection right next to marker 3 is reported, and one of the two is left over
    doubled = torch.cat([frame, frame[3:4] + 0.5 * SIGMA])
    assignment = result.assign(doubled)
    assert assignment.ambiguous_markers == [3]
    assert assignment.detection_of[3] in (3, 12)
    assert len(assignment.unassigned) == 1
    with pytest.raises(ValueError, match=r"detections must have shape \(N, 3\)"):
        result.assign(frame[:, :2])
    with pytest.raises(ValueError, match=r"NaN"):
        result.assign(torch.full((2, 3), float("nan")))
