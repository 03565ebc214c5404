"""Continuous joint-angle trajectories: unwrapping, held joints, branches, and a real trial.

Truth comes from outside the fit: joint trajectories we generate (smooth, crossing +-pi), the
markers the skeleton's forward kinematics puts at them, and, for the real trial, the
physical fact that a wing joint cannot turn by a quarter turn in a millisecond.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from capture.files import read_markers_csv
from kinematics import bat_joint_groups, bat_skeleton, fit_trial
from kinematics.continuity import frame_observed, hold_unobserved, unwrap_angles
from kinematics.fitting import fit_joint_angles
from kinematics.skeletons import AEML_BAT_MARKERS, bat_wing

from test_fitting import WING_MARKERS, smooth_wing_motion, wing_markers


def test_unwrapping_removes_whole_turns_and_moves_no_point():
    tree = bat_skeleton(legs=(), tail=False)
    yaw, roll = tree.joint_index("body_yaw"), tree.joint_index("body_roll")
    t = torch.linspace(0, 1, 40, dtype=torch.float64)
    truth = tree.zero().expand(40, -1).clone()
    truth[:, yaw] = 2.6 + 1.2 * t  # crosses pi
    truth[:, roll] = -0.5 + 0.3 * torch.sin(6 * t)
    wrapped = truth.clone()
    wrapped[:, yaw] = torch.remainder(truth[:, yaw] + math.pi, 2 * math.pi) - math.pi  # as atan2 would give
    wrapped[::7, roll] += 4 * math.pi  # and a fit that wandered by two turns here and there
    wrapped[5] = float("nan")  # a frame not fitted
    out = unwrap_angles(tree, wrapped)
    ok = torch.isfinite(out).all(-1)
    steps = torch.diff(out[ok][:, [yaw, roll]], dim=0).abs()
    assert float(steps.max()) < 0.2
    # the trajectory's own turn: the median within (-pi, pi]; the truth's yaw median is above pi
    np.testing.assert_allclose(out[ok][:, roll], truth[ok][:, roll], atol=1e-12)
    np.testing.assert_allclose(out[ok][:, yaw], truth[ok][:, yaw] - 2 * math.pi, atol=1e-12)
    assert torch.allclose(tree.point_positions(out[ok]), tree.point_positions(truth[ok]), atol=1e-9)


def test_joints_no_visible_marker_moves_are_interpolated_in_time():
    tree = bat_wing("R")
    points = [AEML_BAT_MARKERS[m] for m in WING_MARKERS]
    pidx = torch.tensor([tree.point_index(p) for p in points])
    visible = torch.ones(10, len(points), dtype=torch.bool)
    hidden = [WING_MARKERS.index(m) for m in ("mcp4R", "ip4R", "t4R")]
    visible[3:7, hidden] = False  # digit 4 occluded for four frames
    observed = frame_observed(tree, visible, pidx)
    spread = tree.joint_index("cmc4_R_spread")
    assert not observed[3:7, spread].any() and observed[[2, 7], spread].all()
    assert observed[3:7, tree.joint_index("cmc3_R_spread")].all()
    angles = torch.zeros(10, tree.n_joints, dtype=torch.float64)
    angles[:, spread] = torch.tensor([0, 0, 0.2, 9, 9, 9, 9, 0.7, 0, 0], dtype=torch.float64)
    out = hold_unobserved(angles, observed)
    np.testing.assert_allclose(out[2:8, spread], [0.2, 0.3, 0.4, 0.5, 0.6, 0.7], atol=1e-12)


def test_a_flight_through_pi_with_occlusions_is_fitted_continuously():
    """A body yaw crossing pi and a digit hidden for a stretch: the fitted angles move like the truth
    (no wraps, no jumps from random restarts of joints no marker sees)."""
    tree = bat_skeleton(legs=(), tail=False)
    wing = bat_wing("R")
    q = tree.zero().expand(60, -1).clone()
    motion = smooth_wing_motion(wing, 60, seed=3)
    for name in wing.joint_names:
        if name in tree.joint_names and not name.startswith("shoulder_R_") or name.startswith("shoulder_R_") \
                and name[-1] not in "xyz":
            q[:, tree.joint_index(name)] = motion[:, wing.joint_index(name)]
    q[:, tree.joint_index("body_yaw")] = torch.linspace(2.9, 3.5, 60, dtype=torch.float64)
    names = WING_MARKERS + ["str", "lmb"]
    markers = tree.point_positions(q, [AEML_BAT_MARKERS[m] for m in names]).clone()
    markers[20:35, [names.index(m) for m in ("mcp4R", "ip4R", "t4R")]] = float("nan")
    fit = fit_joint_angles(tree, markers, [AEML_BAT_MARKERS[m] for m in names], marker_names=names)
    groups = bat_joint_groups(tree)
    modelled = [tree.joint_index(n) for n in groups["body_rotation"] + groups["wing_R"]]
    steps = torch.diff(fit.angles[:, modelled], dim=0).abs()
    true_steps = torch.diff(q[:, modelled], dim=0).abs()
    assert float(steps.max()) < 3 * float(true_steps.max()) + 0.05
    # exact markers: a refit kept on its neighbour's branch may cost a hundredth of the markers' noise floor
    assert float(fit.residuals[torch.isfinite(fit.residuals)].max()) < 0.01
    yaw = fit.angles[:, tree.joint_index("body_yaw")]
    # one unbroken turn (the trajectory's median within (-pi, pi]), within a hundredth of a radian
    assert float((yaw + 2 * math.pi - q[:, tree.joint_index("body_yaw")]).abs().max()) < 0.01


def test_a_real_trial_at_full_rate_moves_no_modelled_joint_by_a_quarter_turn(shared_file):
    """Cynopterus 02 at its ~1000 fps: no modelled joint (body rotation, determined wing joints)
    steps by a quarter turn between frames (the plain fit flipped branches by up to 4.2 rad), and
    the legs' weakly seen hip joints are named."""
    markers = read_markers_csv(shared_file("bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_02.csv")).rows(0, 200)
    result = fit_trial(bat_skeleton(), markers)
    fit = result.fit
    groups = bat_joint_groups(result.tree)
    modelled = [n for n in groups["body_rotation"] + groups["wing_R"] if n in fit.determined_joints]
    assert {"shoulder_R_flap", "elbow_R_flexion", "mcp3_R_flexion"} <= set(modelled)
    columns = [fit.joint_names.index(n) for n in modelled]
    angles = fit.angles[fit.fitted][:, columns]
    assert float(torch.diff(angles, dim=0).abs().max()) < math.pi / 2
    report = fit.summary()
    assert "hip_R_rotation" in report["poorly_determined_joints"]
    assert report["joints"]["elbow_R_flexion"]["determined"]
    assert report["median_residual"] < 0.1  # cm


@pytest.mark.parametrize("continuous", [True, False])
def test_continuity_keeps_an_exact_fit_exact(continuous):
    tree = bat_wing("R")
    q_true = smooth_wing_motion(tree, 25, seed=5)
    markers, points = wing_markers(tree, q_true)
    fit = fit_joint_angles(tree, markers, points, marker_names=WING_MARKERS, continuous=continuous)
    assert float(fit.residuals.max()) < 1e-6
