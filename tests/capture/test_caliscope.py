"""The real 4-camera ChArUco recording (caliscope's test session), end to end.

Known values come from the recording's own files, written by caliscope: ``xy.csv`` (its corner
detections), ``camera_array.toml`` (its calibrated rig) and ``charuco.toml`` (the printed board,
5.4 cm squares). The default run uses every second frame set (24 of 48); the full recording runs in
the ``slow`` tests.
"""

from __future__ import annotations

import csv
import json
from collections import Counter

import numpy as np
import pytest

from capture.boards import load_board
from capture.calibrate import calibrate_extrinsics, calibrate_intrinsics, compare_rigs
from capture.calibrate_session import board_check, detect_board_corners
from capture.cameras import CameraRig
from capture.session import Session

FOLDER = "caliscope_4cam_charuco"
FIRST_SYNC_INDEX = 416  # frame k of every video is sync_index 416 + k (PROVENANCE)
STEP = 2


@pytest.fixture(scope="module")
def data(shared_data):
    folder = shared_data / FOLDER
    for name in ("cam_0.mp4", "cam_1.mp4", "cam_2.mp4", "cam_3.mp4", "xy.csv", "camera_array.toml", "charuco.toml"):
        if not (folder / name).is_file():
            pytest.skip(f"real-data file not available: {folder / name}")
    return folder


@pytest.fixture(scope="module")
def board(data):
    return load_board(data / "charuco.toml")


@pytest.fixture(scope="module")
def caliscope_rig(data):
    return CameraRig.load(data / "camera_array.toml")


@pytest.fixture(scope="module")
def xy_rows(data):
    with open(data / "xy.csv", newline="") as stream:
        return list(csv.DictReader(stream))


def _detect(data, board, step):
    session = Session.load(data)
    try:
        return detect_board_corners(session, board, step=step)
    finally:
        session.close()


@pytest.fixture(scope="module")
def detections(data, board):
    return _detect(data, board, STEP)


def test_board_file_is_read(board):
    assert (board.columns, board.rows) == (4, 5)
    assert board.square == pytest.approx(0.054) and board.marker == pytest.approx(0.75 * 0.054)
    assert board.inverted and board.n_corners == 12


def test_inversion_is_needed(data, board):
    import cv2

    capture = cv2.VideoCapture(str(data / "cam_0.mp4"))
    ok, image = capture.read()
    capture.release()
    assert ok
    plain = load_board({"columns": 4, "rows": 5, "square": 0.054, "marker": 0.0405, "inverted": False})
    assert len(plain.detect(image)[0]) == 0
    assert len(board.detect(image)[0]) > 0


def _check_counts(detections, xy_rows, step):
    reference = Counter(f"cam_{r['cam_id']}" for r in xy_rows if (int(r["sync_index"]) - FIRST_SYNC_INDEX) % step == 0)
    ours = detections.counts()
    for camera, expected in reference.items():
        assert abs(ours[camera] / expected - 1) <= 0.03, (camera, ours[camera], expected)


def test_corner_counts_within_3_percent_of_xy_csv(detections, xy_rows):
    _check_counts(detections, xy_rows, STEP)


def test_corner_pixels_agree_with_xy_csv(detections, xy_rows):
    offsets: dict[str, list] = {}
    for row in xy_rows:
        camera, frame = f"cam_{row['cam_id']}", int(row["sync_index"]) - FIRST_SYNC_INDEX
        if frame not in detections[camera]:
            continue
        ids, xy = detections[camera][frame]
        k = np.flatnonzero(ids == int(row["keypoint_id"]))
        if k.size:
            offsets.setdefault(camera, []).append(xy[k[0]] - (float(row["img_loc_x"]), float(row["img_loc_y"])))
    for camera, d in offsets.items():
        d = np.array(d)
        if camera == "cam_1":
            # the mirrored camera: we map a flipped x' back with x = W - 1 - x' (OpenCV's pixel centres),
            # caliscope with x = W - x', one pixel apart
            assert np.median(d[:, 0]) == pytest.approx(-1.0, abs=0.25)
            d[:, 0] += 1.0
        assert np.median(np.linalg.norm(d, axis=1)) < 0.6, camera


@pytest.fixture(scope="module")
def calibration(detections, caliscope_rig, board):
    return calibrate_extrinsics(caliscope_rig, detections, board)


def test_bundle_adjustment_reprojects_within_a_pixel(calibration):
    assert calibration.report["median_px"] <= 1.0
    assert calibration.report["converged"]
    for camera, stats in calibration.report["cameras"].items():
        assert stats["median_px"] <= 1.0, camera


def test_triangulated_corners_and_square_size(calibration, detections, board):
    check = board_check(calibration.rig, detections, board, threshold=10.0)
    assert check["reprojection_median_px"] <= 1.0
    assert abs(check["square_median"] / 0.054 - 1) <= 0.02
    assert check["square_pairs"] > 300


def test_poses_close_to_caliscope(calibration, caliscope_rig):
    comparison = compare_rigs(calibration.rig, caliscope_rig)
    assert comparison["scale"] == pytest.approx(1.0, abs=0.01)
    assert comparison["max_rotation_deg"] < 0.5
    assert comparison["max_center_m"] < 0.01


def test_triangulated_corners_agree_with_caliscopes_3d_points(data, calibration, detections):
    """caliscope's own pairwise-triangulated corners (cameras 0-2; its pairs with camera 3 reproject
    at ~2 px), averaged over pairs, against ours after a best similarity (Umeyama) alignment."""
    from capture.triangulate import triangulate

    theirs: dict[tuple[int, int], list] = {}
    with open(data / "stereotriangulated_points.csv", newline="") as stream:
        for row in csv.DictReader(stream):
            if "3" not in (row["cam_id_A"], row["cam_id_B"]):
                key = (int(row["sync_index"]) - FIRST_SYNC_INDEX, int(row["keypoint_id"]))
                theirs.setdefault(key, []).append([float(row[k]) for k in ("x_pos", "y_pos", "z_pos")])
    keys = sorted(k for k in theirs if k[0] % STEP == 0)
    pixels = np.full((4, len(keys), 2), np.nan)
    for c, name in enumerate(calibration.rig.names):
        for i, (frame, corner) in enumerate(keys):
            if frame in detections[name]:
                ids, xy = detections[name][frame]
                j = np.flatnonzero(ids == corner)
                if j.size:
                    pixels[c, i] = xy[j[0]]
    ours = triangulate(calibration.rig, pixels, threshold=10.0).points
    reference = np.array([np.mean(theirs[k], axis=0) for k in keys])
    ok = np.isfinite(ours).all(axis=1)
    a, b = ours[ok], reference[ok]
    assert len(a) > 200
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, S, Vt = np.linalg.svd((a - ma).T @ (b - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    Q = Vt.T @ D @ U.T
    scale = np.trace(np.diag(S) @ D) / np.sum((a - ma) ** 2)
    residual = np.linalg.norm(scale * (a - ma) @ Q.T + mb - b, axis=1)
    assert scale == pytest.approx(1.0, abs=0.01)
    assert np.median(residual) < 0.003  # 3 mm, on a board 1 m or so from the cameras


def test_cli_calibrate_writes_rig_report_and_dlt(data, tmp_path):
    from torch_gpdm.app.cli.capture_rig import build_parser

    args = build_parser().parse_args(["calibrate", str(data), "--every", "4", "--out", str(tmp_path / "rig.toml"),
                                      "--dlt", str(tmp_path / "dlt.csv"), "--world", "board"])
    assert args.run(args) == 0
    rig = CameraRig.load(tmp_path / "rig.toml")
    assert rig.names == ["cam_0", "cam_1", "cam_2", "cam_3"]
    report = json.loads((tmp_path / "rig.report.json").read_text())
    assert report["bundle_adjustment"]["median_px"] <= 1.0
    assert np.loadtxt(tmp_path / "dlt.csv", delimiter=",").shape == (11, 4)


@pytest.fixture(scope="module")
def full_detections(data, board):
    return _detect(data, board, 1)


@pytest.mark.slow
def test_full_recording(full_detections, board, caliscope_rig, xy_rows):
    detections = full_detections
    _check_counts(detections, xy_rows, 1)
    calibration = calibrate_extrinsics(caliscope_rig, detections, board)
    check = board_check(calibration.rig, detections, board, threshold=10.0)
    assert calibration.report["median_px"] <= 1.0 and check["reprojection_median_px"] <= 1.0
    assert abs(check["square_median"] / 0.054 - 1) <= 0.02
    assert compare_rigs(calibration.rig, caliscope_rig)["max_rotation_deg"] < 0.5


@pytest.mark.slow
def test_intrinsics_from_the_board_alone(full_detections, board, caliscope_rig):
    """Intrinsics from this short extrinsic recording are rougher than caliscope's own intrinsic
    sessions, but land near them."""
    detections = full_detections
    cameras = []
    for reference in caliscope_rig:
        camera, rms = calibrate_intrinsics(detections[reference.name], board, reference.size, name=reference.name)
        assert rms < 1.0
        assert camera.matrix[0, 0] == pytest.approx(reference.matrix[0, 0], rel=0.05)
        cameras.append(camera)
    calibration = calibrate_extrinsics(CameraRig(cameras), detections, board)
    comparison = compare_rigs(calibration.rig, caliscope_rig)
    assert calibration.report["median_px"] <= 1.0
    assert comparison["max_rotation_deg"] < 3.0 and comparison["scale"] == pytest.approx(1.0, abs=0.03)
