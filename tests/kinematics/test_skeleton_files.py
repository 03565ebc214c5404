"""Skeleton files (TOML, JSON, DH-table CSV, URDF) and the ``torch-gpdm kinematics`` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from kinematics import (
    AEML_BAT_MARKERS,
    bat_skeleton,
    bat_wing,
    load_skeleton,
    read_dh_csv,
    save_skeleton,
    to_urdf,
    write_dh_csv,
)
from kinematics.dh import DHJoint, dh_chain
from torch_gpdm.app.cli.main import main

# Puma 560, standard DH as published in Corke's Robotics Toolbox (metres, degrees; d1 the shoulder height)
PUMA_CSV = """name,type,theta,d,a,alpha,lower,upper
j1,revolute,0,0.67183,0,90,-160,160
j2,revolute,0,0,0.4318,0,-110,110
j3,revolute,0,0.15005,0.0203,-90,-135,135
j4,revolute,0,0.4318,0,90,-266,266
j5,revolute,0,0,0,-90,-100,100
j6,revolute,0,0,0,0,-266,266
"""


def _random_q(tree, n=4, seed=0):
    return 0.5 * torch.randn(n, tree.n_joints, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_skeleton_file_round_trip_keeps_the_kinematics(tmp_path, suffix):
    tree = bat_skeleton()
    tree.set_parameter("a", tree.frame_index("elbow_R_flexion"), 5.5)  # a calibrated value survives
    path = save_skeleton(tree, tmp_path / f"bat{suffix}")
    loaded = load_skeleton(path)
    assert loaded.joint_names == tree.joint_names and loaded.point_names == tree.point_names
    assert [s.name for s in loaded.segments] == [s.name for s in tree.segments]
    q = _random_q(tree)
    torch.testing.assert_close(loaded.point_positions(q), tree.point_positions(q), rtol=0, atol=1e-12)
    torch.testing.assert_close(loaded.lower, tree.lower, rtol=0, atol=1e-12)


def test_puma_dh_table_from_csv_matches_the_toolbox(tmp_path):
    rtb = pytest.importorskip("roboticstoolbox")
    path = tmp_path / "puma.csv"
    path.write_text(PUMA_CSV)
    tree = read_dh_csv(path)
    assert tree.n_joints == 6
    assert math.isclose(float(tree.upper[1]), math.radians(110))
    robot = rtb.models.DH.Puma560()
    q = np.random.default_rng(0).uniform(-1.5, 1.5, size=(5, 6))
    ours = tree.forward_kinematics(torch.from_numpy(q), frames=["j6"])[:, 0].numpy()
    np.testing.assert_allclose(ours, np.stack([robot.fkine(qi).A for qi in q]), rtol=0, atol=1e-9)
    again = read_dh_csv(write_dh_csv(tree, tmp_path / "again.csv"))
    torch.testing.assert_close(again.forward_kinematics(torch.from_numpy(q)),
                               tree.forward_kinematics(torch.from_numpy(q)), rtol=0, atol=1e-12)


def test_urdf_export_agrees_with_pytorch_kinematics():
    pk = pytest.importorskip("pytorch_kinematics")
    tree = bat_skeleton()
    chain = pk.build_chain_from_urdf(to_urdf(tree).encode()).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    assert sorted(names) == sorted(tree.joint_names)
    q = _random_q(tree, 3, seed=1)
    poses = chain.forward_kinematics(q[:, [tree.joint_index(n) for n in names]])
    ours = tree.point_positions(q)
    for i, point in enumerate(tree.point_names):
        # pytorch_kinematics parses URDF origins in float32: agreement to its precision
        torch.testing.assert_close(poses[f"point_{point}"].get_matrix()[:, :3, 3], ours[:, i], rtol=0, atol=1e-4)


def test_bad_skeleton_files_name_the_problem(tmp_path):
    def write(name, data):
        path = tmp_path / name
        path.write_text(json.dumps(data))
        return path

    links = [{"name": "a", "parent": "b", "joints": [{"name": "qa"}]}, {"name": "b", "parent": "a"}]
    with pytest.raises(ValueError, match="cycle"):
        load_skeleton(write("cycle.json", {"links": links}))
    with pytest.raises(ValueError, match="names parent 'ghost'"):
        load_skeleton(write("orphan.json", {"links": [{"name": "a", "parent": "ghost"}]}))
    with pytest.raises(ValueError, match="unknown key"):
        load_skeleton(write("typo.json", {"links": [{"name": "a", "joints": [{"name": "q", "lenght": 1}]}]}))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_skeleton(bad)
    with pytest.raises(FileNotFoundError):
        load_skeleton(tmp_path / "missing.toml")
    toml = tmp_path / "cycle.toml"
    toml.write_text('[[links]]\nname = "a"\nparent = "a"\n')
    with pytest.raises(ValueError, match="cycle"):
        load_skeleton(toml)


def _write_marker_csv(path, names, positions):
    header = ",".join(f"{n}_{axis}" for n in names for axis in "XYZ")
    rows = ["," .join("NaN" if not np.isfinite(v) else repr(float(v)) for v in frame.reshape(-1))
            for frame in positions]
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def _synthetic_recording(tmp_path, frames=24):
    tree = bat_wing("R")
    t = torch.linspace(0, 2 * math.pi, frames, dtype=torch.float64).unsqueeze(1)
    q = tree.clamp(0.3 * torch.sin(t + torch.arange(tree.n_joints, dtype=torch.float64)) + 0.2)
    names = ["shdR", "elbR", "wstR", "mcp3R", "ip3R", "t3R", "mcp5R", "ip5R", "t5R"]
    x = tree.point_positions(q, [AEML_BAT_MARKERS[n] for n in names]).numpy()
    x[5, 2] = np.nan
    x[9] = np.nan  # an all-NaN frame
    return _write_marker_csv(tmp_path / "markers.csv", names, x), names


def test_cli_fit_writes_joints_and_report(tmp_path):
    markers, names = _synthetic_recording(tmp_path)
    out, report, skeleton = tmp_path / "joints.csv", tmp_path / "fit.json", tmp_path / "wing.toml"
    residuals = tmp_path / "residuals.csv"
    code = main(["kinematics", "fit", str(markers), "--skeleton", "bat-wing-R", "--out", str(out), "--report",
                 str(report), "--calibration", "lengths", "--save-skeleton", str(skeleton),
                 "--residuals", str(residuals)])
    assert code == 0
    data = json.loads(report.read_text())
    for key in ("frames", "markers_used", "median_residual", "p95_residual", "seconds"):
        assert key in data
    assert data["frames"] == 24 and data["frames_skipped"] == [9]
    assert data["markers_used"] == names
    assert data["p95_residual"] < 1e-6  # the markers were made by this skeleton
    lines = out.read_text().splitlines()
    assert len(lines) == 25 and lines[0].startswith("frame,shoulder_R_x")
    assert load_skeleton(skeleton).joint_names == bat_wing("R").joint_names
    rows = residuals.read_text().splitlines()
    assert rows[0] == "frame," + ",".join(names)
    assert rows[6].split(",")[3] == ""  # the wrist missing in frame 5
    assert rows[10].split(",")[1:] == [""] * len(names)  # the skipped frame
    assert max(float(v) for row in rows[1:] for v in row.split(",")[1:] if v) < 1e-6


def test_cli_errors_are_named_and_write_nothing(tmp_path, capsys):
    markers, _ = _synthetic_recording(tmp_path)
    out = tmp_path / "joints.csv"
    code = main(["kinematics", "fit", str(markers), "--skeleton", "bat-wing-R", "--out", str(out),
                 "--markers", "shdR", "noseR"])
    assert code == 2 and "unknown marker" in capsys.readouterr().err
    assert not out.exists()
    code = main(["kinematics", "fit", str(tmp_path / "absent.csv"), "--out", str(out)])
    assert code == 2 and "not found" in capsys.readouterr().err
    code = main(["kinematics", "fit", str(markers), "--skeleton", "octopus", "--out", str(out)])
    assert code == 2 and "built-in" in capsys.readouterr().err
    assert not out.exists()


def test_cli_skeleton_export(tmp_path):
    assert main(["kinematics", "skeleton", "bat", "--out", str(tmp_path / "bat.toml")]) == 0
    assert load_skeleton(tmp_path / "bat.toml").n_joints == bat_skeleton().n_joints
    assert main(["kinematics", "skeleton", "bat-wing-R", "--out", str(tmp_path / "wing.urdf")]) == 0
    assert (tmp_path / "wing.urdf").read_text().startswith("<robot")


def test_dh_chain_tool_frame():
    tool = torch.eye(4, dtype=torch.float64)
    tool[2, 3] = 0.1
    chain = dh_chain([DHJoint("q", a=1.0)], tool=tool)
    tip = chain.point_positions(torch.tensor([0.0], dtype=torch.float64), ["tool"])[0]
    torch.testing.assert_close(tip, torch.tensor([1.0, 0.0, 0.1], dtype=torch.float64))


def test_cli_fit_with_a_user_skeleton_file_and_marker_map(tmp_path):
    # a planar three-link arm from a DH table, with markers named by another lab's convention
    table = tmp_path / "arm.csv"
    table.write_text("link,parent,name,type,theta,d,a,alpha\nupper,,shoulder,revolute,0,0,2.0,0\n"
                     "fore,upper,elbow,revolute,0,0,1.5,0\nhand,fore,wrist,revolute,0,0,0.5,0\n")
    tree = read_dh_csv(table)
    q = torch.stack([torch.linspace(0.1, 1.0, 10), torch.linspace(-0.5, 0.4, 10), torch.linspace(0.3, -0.3, 10)], -1)
    x = tree.point_positions(q.double(), ["upper_tip", "fore_tip", "hand_tip"]).numpy()
    markers = _write_marker_csv(tmp_path / "arm_markers.csv", ["ELB", "WRI", "FIN"], x)
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"ELB": "upper_tip", "WRI": "fore_tip", "FIN": "hand_tip"}))
    report = tmp_path / "fit.json"
    code = main(["kinematics", "fit", str(markers), "--skeleton", str(table), "--mapping", str(mapping),
                 "--calibration", "none", "--out", str(tmp_path / "q.csv"), "--report", str(report), "--degrees"])
    assert code == 0
    data = json.loads(report.read_text())
    assert data["markers_used"] == ["ELB", "WRI", "FIN"] and data["p95_residual"] < 1e-8
    angles = np.loadtxt(tmp_path / "q.csv", delimiter=",", skiprows=1)[:, 1:]
    np.testing.assert_allclose(angles, np.degrees(q.numpy()), atol=1e-5)
