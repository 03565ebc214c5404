"""``torch-gpdm capture calibrate`` and ``capture triangulate`` through the real entry point.

Sessions are rendered here with known cameras (a ChArUco board in known poses; markers on known
paths), so the command's outputs are checked against that truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.boards import CharucoBoard
from capture.calibrate import compare_rigs
from capture.cameras import Camera, CameraRig, rodrigues
from capture.labels import write_labels
from capture.synthetic_rig import look_at, ring_rig, write_board_session, write_session
from torch_gpdm.app.cli.main import main

K = np.array([[900.0, 0.0, 479.5], [0.0, 900.0, 359.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def board_session(tmp_path_factory):
    board = CharucoBoard(5, 7, 0.03, 0.022, dictionary="DICT_4X4_50")
    cameras = []
    # close enough for the board to fill much of the view, as an intrinsic calibration needs
    for k, eye in enumerate([(0.07, -0.55, 0.25), (0.4, -0.42, 0.18), (-0.3, -0.45, 0.2)]):
        R, t = look_at(eye, target=(0.07, 0.0, 0.1))
        cameras.append(Camera(f"c{k}", (960, 720), K, rotation=R, translation=t))
    rig = CameraRig(cameras)
    rng = np.random.default_rng(5)
    poses = [(rodrigues(rng.normal(0, 0.35, 3)) @ rodrigues(np.array([-np.pi / 2, 0, 0])),
              rng.uniform([-0.05, -0.05, 0.0], [0.1, 0.1, 0.15])) for _ in range(14)]
    return rig, write_board_session(tmp_path_factory.mktemp("board"), rig, board, poses)


def test_calibrate_from_scratch_recovers_the_rig(board_session, tmp_path, capsys):
    rig, manifest = board_session
    out = tmp_path / "rig.toml"
    assert main(["capture", "calibrate", str(manifest), "--out", str(out), "--corners", str(tmp_path / "c.csv")]) == 0
    assert "calibrated 3 cameras" in capsys.readouterr().out
    estimated = CameraRig.load(out)
    report = json.loads((tmp_path / "rig.report.json").read_text())
    assert set(report["intrinsics_rms_px"]) == {"c0", "c1", "c2"}  # no intrinsics given: from the board
    for camera in estimated:
        assert camera.matrix[0, 0] == pytest.approx(900.0, rel=0.02)
    comparison = compare_rigs(estimated, rig)
    # intrinsics from 14 views leave the principal point ~10 px off (~0.7 deg at f = 900 px), which
    # the poses inherit; with the true intrinsics the poses are exact (test_capture_calib)
    assert comparison["max_rotation_deg"] < 1.5
    assert comparison["max_center_m"] < 0.015
    assert comparison["scale"] == pytest.approx(1.0, abs=0.02)
    assert report["board_check"]["square_median"] == pytest.approx(0.03, rel=0.01)


@pytest.fixture(scope="module")
def marker_session(tmp_path_factory):
    rig = ring_rig(3)
    t = np.linspace(0, 1, 12)[:, None]
    truth = np.stack([np.hstack([0.2 * t - 0.1, 0 * t, 0 * t + 0.05]), np.hstack([0 * t, 0.2 * t - 0.1, 0 * t])], 1)
    return rig, truth, write_session(tmp_path_factory.mktemp("markers"), rig, truth)


def test_triangulate_hand_labels(marker_session, tmp_path):
    rig, truth, manifest = marker_session
    labels = write_labels(tmp_path / "labels.csv", rig.names, ["wstR", "elbR"], np.arange(12),
                          rig.project(truth) + 0.1)
    out = tmp_path / "out" / "markers.csv"
    assert main(["capture", "triangulate", str(manifest), "--labels", str(labels), "--out", str(out)]) == 0
    header = out.read_text().splitlines()[0]
    assert header == "wstR_X,wstR_Y,wstR_Z,elbR_X,elbR_Y,elbR_Z"
    points = np.genfromtxt(out, delimiter=",", skip_header=1).reshape(12, 2, 3)
    np.testing.assert_allclose(points, truth, atol=5e-4)
    assert json.loads((tmp_path / "out" / "markers.report.json").read_text())["route"] == "labels"


def test_triangulate_detects_when_there_is_no_table(marker_session, tmp_path):
    _, truth, manifest = marker_session
    out = tmp_path / "m.npz"
    assert main(["capture", "triangulate", str(manifest), "--out", str(out)]) == 0
    from capture.files import MarkerTrajectories

    result = MarkerTrajectories.load_npz(out)
    assert result.points.shape == (12, 2, 3)
    for m in range(2):
        d = np.linalg.norm(result.points - truth[:, m:m + 1], axis=-1)
        assert np.nanmin(d, axis=1).max() < 0.002


def test_errors_are_reported_not_raised(tmp_path, board_session, marker_session, capsys):
    manifest = board_session[1]
    assert main(["capture", "triangulate", str(manifest), "--out", str(tmp_path / "m.csv")]) == 2
    assert "names no calibration" in capsys.readouterr().err
    assert main(["capture", "calibrate", str(marker_session[2]), "--out", str(tmp_path / "r.toml")]) == 2
    assert "names no board" in capsys.readouterr().err
    assert not (tmp_path / "r.toml").exists() and not (tmp_path / "m.csv").exists()
    assert main(["capture", "triangulate", str(marker_session[2]), "--out", str(tmp_path / "m.csv"),
                 "--detections", str(tmp_path / "none.csv")]) == 2
    assert "none.csv" in capsys.readouterr().err
