"""Fitting joint angles to markers: synthetic markers made by a known pose, gaps, limits,
calibration, bad input, and one real Cynopterus trial against the issue's accuracy targets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from capture.files import MarkerTrajectories, read_markers_csv
from kinematics.calibration import calibrate_lengths, refine_constants, segment_lengths, wing_constants
from kinematics.dh import DHJoint, dh_chain
from kinematics.fitting import fit_joint_angles
from kinematics.markers import resolve_markers
from kinematics.skeletons import AEML_BAT_MARKERS, bat_wing
from kinematics.trial import fit_trial

WING_MARKERS = ["shdR", "elbR", "wstR", "mcp3R", "ip3R", "t3R", "mcp4R", "ip4R", "t4R", "mcp5R", "ip5R", "t5R"]


def smooth_wing_motion(tree, frames: int, seed: int = 0) -> torch.Tensor:
    """``(frames, J)`` joint values: a flapping-like sinusoid around a mid-range pose, in the limits."""
    g = torch.Generator().manual_seed(seed)
    lower = torch.where(torch.isfinite(tree.lower), tree.lower, torch.full_like(tree.lower, -1.0))
    upper = torch.where(torch.isfinite(tree.upper), tree.upper, torch.full_like(tree.upper, 1.0))
    centre = lower + (upper - lower) * (0.35 + 0.3 * torch.rand(tree.n_joints, generator=g, dtype=torch.float64))
    amplitude = 0.15 * (upper - lower).clamp(max=2.0)
    phase = 2 * math.pi * torch.rand(tree.n_joints, generator=g, dtype=torch.float64)
    t = torch.linspace(0, 2 * math.pi, frames, dtype=torch.float64).unsqueeze(1)
    return tree.clamp(centre + amplitude * torch.sin(t + phase))


def wing_markers(tree, q):
    points = [AEML_BAT_MARKERS[m] for m in WING_MARKERS]
    return tree.point_positions(q, points), points


def test_fit_reproduces_markers_made_by_the_skeleton():
    tree = bat_wing("R")
    q_true = smooth_wing_motion(tree, 30)
    markers, points = wing_markers(tree, q_true)
    fit = fit_joint_angles(tree, markers, points, marker_names=WING_MARKERS)
    assert fit.angles.shape == (30, tree.n_joints)
    assert float(fit.residuals.max()) < 1e-6  # the data has an exact solution
    assert fit.summary()["median_residual"] < 1e-7
    assert bool(((fit.angles >= tree.lower) & (fit.angles <= tree.upper)).all())


def test_missing_markers_are_ignored_and_all_nan_frames_skipped():
    tree = bat_wing("R")
    q_true = smooth_wing_motion(tree, 20, seed=1)
    markers, points = wing_markers(tree, q_true)
    markers = markers.clone()
    markers[3, 1] = float("nan")  # the elbow missing in one frame
    markers[7] = float("nan")  # an all-NaN frame
    markers[8, 2:] = float("nan")  # only two markers: too few to fit
    fit = fit_joint_angles(tree, markers, points, marker_names=WING_MARKERS, frame_index=np.arange(100, 120))
    summary = fit.summary()
    assert summary["frames_skipped"] == [107, 108]
    assert torch.isnan(fit.angles[7]).all() and torch.isnan(fit.angles[8]).all()
    assert torch.isnan(fit.residuals[3, 1]) and torch.isfinite(fit.residuals[3, 0])
    # the missing elbow is still where the skeleton puts it: the other markers fix the arm
    elbow = tree.point_positions(fit.angles[3], ["elbow_R"])[0]
    true_elbow = tree.point_positions(q_true[3], ["elbow_R"])[0]
    assert float((elbow - true_elbow).norm()) < 1e-5
    assert summary["frames"] == 20 and summary["frames_fitted"] == 18
    assert len(fit.sequences()) == 2


def test_all_nan_recording_is_a_clear_error():
    tree = bat_wing("R")
    with pytest.raises(ValueError, match="no frame has at least"):
        fit_joint_angles(tree, torch.full((5, 3, 3), float("nan")), ["shoulder_R", "elbow_R", "wrist_R"])


def test_joint_limits_hold_when_the_markers_ask_for_more():
    arm = dh_chain([DHJoint("q1", a=1.0, lower=-0.5, upper=0.5), DHJoint("q2", a=1.0, lower=-0.2, upper=0.2)])
    target = torch.tensor([[[0.0, 2.0, 0.0]]], dtype=torch.float64)  # straight up needs q1 = pi/2
    fit = fit_joint_angles(arm, target, ["tip"], min_markers=1)
    torch.testing.assert_close(fit.angles[0], torch.tensor([0.5, 0.2], dtype=torch.float64))


def test_length_calibration_recovers_the_generating_lengths():
    truth = bat_wing("R", lengths={"humerus": 3.1, "radius": 5.2, "metacarpal3": 3.0, "phalanx5_2": 1.7})
    q = smooth_wing_motion(truth, 25, seed=2)
    markers, points = wing_markers(truth, q)
    trajectory = MarkerTrajectories(WING_MARKERS, markers.numpy())
    lengths = segment_lengths(bat_wing("R"), trajectory, dict(zip(points, WING_MARKERS)))
    for name, value in {"humerus_R": 3.1, "radius_R": 5.2, "metacarpal3_R": 3.0, "phalanx5_2_R": 1.7,
                        "phalanx4_1_R": 2.21}.items():
        assert lengths[name].measured
        assert abs(lengths[name].length - value) < 1e-9, name
    calibrated, _ = calibrate_lengths(bat_wing("R"), trajectory, dict(zip(points, WING_MARKERS)))
    fit = fit_joint_angles(calibrated, markers, points)
    assert float(fit.residuals.max()) < 1e-6


def test_unmeasured_segments_scale_with_the_measured_ones():
    truth = bat_wing("R", lengths={k: 2.0 * v for k, v in
                                   {"humerus": 3.66, "radius": 6.30, "metacarpal3": 3.79}.items()})
    q = smooth_wing_motion(truth, 12, seed=3)
    markers, _ = wing_markers(truth, q)
    trajectory = MarkerTrajectories(["shdR", "elbR", "wstR", "mcp3R"], markers[:, :4].numpy())
    lengths = segment_lengths(bat_wing("R"), trajectory, {"shoulder_R": "shdR", "elbow_R": "elbR",
                                                          "wrist_R": "wstR", "mcp3_R": "mcp3R"})
    assert not lengths["phalanx4_1_R"].measured
    assert abs(lengths["phalanx4_1_R"].length - 2.0 * 2.21) < 1e-9


def test_whole_trial_calibration_finds_changed_twists():
    truth = bat_wing("R")
    for name, delta in (("elbow_R_flexion", 0.25), ("cmc5_R_spread", -0.2)):
        f = truth.frame_index(name)
        truth.set_parameter("alpha", f, truth.get_parameter("alpha", f) + delta)
    q = smooth_wing_motion(truth, 40, seed=4)
    markers, points = wing_markers(truth, q)
    tree = bat_wing("R")
    before = fit_joint_angles(tree, markers, points)
    refined, history = refine_constants(tree, before.angles, markers, points, wing_constants(tree), offsets=False)
    after = fit_joint_angles(tree, markers, points, start=refined)
    assert history[-1] < history[0]
    # the twists trade against each other (elbow and wrist), so test the fit, not each value
    assert after.summary()["p95_residual"] < 0.05 * before.summary()["p95_residual"]


def test_marker_names_and_shapes_are_checked():
    tree = bat_wing("R")
    with pytest.raises(ValueError, match="unknown marker"):
        resolve_markers(tree, ["shdR", "elbR"], markers=["shdR", "noseR"])
    with pytest.raises(ValueError, match="no skeleton point"):
        resolve_markers(tree, ["shdR", "xyz"], markers=["xyz"])
    with pytest.raises(ValueError, match="does not have"):
        resolve_markers(tree, ["shdL"], markers=["shdL"])
    with pytest.raises(ValueError, match="none of the recording"):
        resolve_markers(tree, ["Mf01", "Te02"])
    names, points = resolve_markers(tree, ["shdR", "shdL", "wstR"], mapping={"shdR": "shoulder_R", "wstR": "wrist_R"})
    assert (names, points) == (["shdR", "wstR"], ["shoulder_R", "wrist_R"])
    with pytest.raises(ValueError, match=r"\(T, M, 3\)"):
        fit_joint_angles(tree, torch.zeros(4, 3), ["shoulder_R"])
    with pytest.raises(ValueError, match="2 markers but 1 point"):
        fit_joint_angles(tree, torch.zeros(4, 2, 3), ["shoulder_R"])
    with pytest.raises(ValueError, match="unknown point"):
        fit_joint_angles(tree, torch.zeros(4, 1, 3), ["beak"])


def test_joint_csv_round_trip(tmp_path):
    tree = bat_wing("R")
    q_true = smooth_wing_motion(tree, 6, seed=5)
    markers, points = wing_markers(tree, q_true)
    markers[2] = float("nan")
    fit = fit_joint_angles(tree, markers, points)
    path = fit.write_csv(tmp_path / "joints.csv")
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == ["frame"] + tree.joint_names
    assert lines[3].split(",")[1:] == [""] * tree.n_joints
    values = np.array([[float(v) for v in line.split(",")] for i, line in enumerate(lines[1:]) if i != 2])
    np.testing.assert_allclose(values[:, 1:], fit.angles[torch.isfinite(fit.angles).all(-1)].numpy(), rtol=1e-15)


def test_real_cynopterus_right_wing_reaches_the_accuracy_targets(shared_file):
    path = shared_file("bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_04.csv")
    trajectory = read_markers_csv(path).rows(0, 200)
    result = fit_trial(bat_wing("R"), trajectory)
    report = result.report()
    assert report["markers_used"] == WING_MARKERS
    # the targets, in the data's cm (markers on skin: segment lengths vary 0.15-0.5 cm)
    assert report["median_residual"] <= 0.3
    assert report["p95_residual"] <= 0.8
    assert report["segment_lengths"]["radius_R"]["measured"]
    # forearm length: PROVENANCE.md gives a 6.3 cm median over the 9 Cynopterus trials
    assert abs(report["segment_lengths"]["radius_R"]["length"] - 6.3) < 0.3


def test_smoothness_pass_damps_jitter_from_marker_noise():
    tree = bat_wing("R")
    q_true = smooth_wing_motion(tree, 40, seed=6)
    markers, points = wing_markers(tree, q_true)
    noisy = markers + 0.05 * torch.randn(markers.shape, dtype=torch.float64,
                                          generator=torch.Generator().manual_seed(7))

    def roughness(angles):  # mean squared second difference of the arm joints (well determined)
        return float((angles[2:, 3:8] - 2 * angles[1:-1, 3:8] + angles[:-2, 3:8]).pow(2).mean())

    plain = fit_joint_angles(tree, noisy, points)
    smooth = fit_joint_angles(tree, noisy, points, smoothness=50.0, polish_iterations=20)
    assert roughness(smooth.angles) < 0.5 * roughness(plain.angles)
    # ... at little cost in fit: markers stay within noise of the model
    assert smooth.summary()["median_residual"] < 0.1


def test_joint_trajectories_feed_a_gpdm():
    from torch_gpdm import GPDM

    tree = bat_wing("R")
    markers, points = wing_markers(tree, smooth_wing_motion(tree, 30, seed=8))
    markers[15] = float("nan")
    runs = fit_joint_angles(tree, markers, points).sequences()
    assert [r.shape for r in runs] == [(15, tree.n_joints), (14, tree.n_joints)]
    model = GPDM(runs, 3, order=1)
    assert torch.isfinite(model.neg_log_posterior())


def test_float32_skeleton_fits_in_float32():
    tree = bat_wing("R", dtype=torch.float32)
    q_true = smooth_wing_motion(bat_wing("R"), 10, seed=9)
    markers, points = wing_markers(bat_wing("R"), q_true)
    fit = fit_joint_angles(tree, markers.float(), points)
    assert fit.angles.dtype == torch.float32 and fit.residuals.dtype == torch.float32
    assert float(fit.residuals.max()) < 1e-3  # cm: float32 rounding of ~20 cm coordinates


def test_a_recording_in_mm_fits_the_cm_skeleton_after_length_calibration():
    from kinematics import bat_skeleton, skeleton_from_dict, skeleton_to_dict

    data = skeleton_to_dict(bat_skeleton(legs=(), tail=False))
    for link in data["links"]:  # the same bat, every length in mm
        link["origin_xyz"] = [10.0 * v for v in link.get("origin_xyz", (0.0, 0.0, 0.0))]
        for spec in link.get("points", {}).values():
            spec["offset"] = [10.0 * v for v in spec["offset"]]
        for joint in link["joints"]:
            joint["a"], joint["d"] = 10.0 * joint["a"], 10.0 * joint["d"]
    truth = skeleton_from_dict(data)
    q = smooth_wing_motion(truth, 12, seed=10)
    names = [m for m, p in AEML_BAT_MARKERS.items() if p in truth.point_names]
    markers = truth.point_positions(q, [AEML_BAT_MARKERS[m] for m in names])
    result = fit_trial(bat_skeleton(legs=(), tail=False), MarkerTrajectories(names, markers.numpy()),
                       calibration="lengths")
    assert result.report()["p95_residual"] < 1e-4  # mm
    radius = result.tree.get_parameter("a", result.tree.frame_index("elbow_R_flexion"))
    assert abs(radius - 63.0) < 1e-6
