"""Board detection and calibration on rendered views with known cameras and board poses.

The images are made here: OpenCV draws the ChArUco board, and each view is that drawing warped by
the exact plane-to-image homography ``K [r1 r2 t]`` of a camera we chose. So the true intrinsics,
extrinsics and corner pixels are known independently of the calibration code.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.boards import BoardDetections, CharucoBoard, Checkerboard, load_board
from capture.calibrate import calibrate_extrinsics, calibrate_intrinsics, compare_rigs
from capture.calibrate_session import board_check
from capture.cameras import Camera, CameraRig, rodrigues
from capture.errors import CalibrationError
from capture.synthetic_rig import look_at

PPS = 120  # board drawing: pixels per square
MARGIN = 60
SIZE = (960, 720)
K = np.array([[900.0, 0.0, 479.5], [0.0, 900.0, 359.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def board() -> CharucoBoard:
    return CharucoBoard(5, 7, 0.03, 0.022, dictionary="DICT_4X4_50")


def _render(board, drawing, camera: Camera, board_R, board_t) -> np.ndarray:
    """The board (pose board -> world ``X = board_R @ Xb + board_t``) seen by ``camera``."""
    R = camera.rotation @ board_R
    t = camera.rotation @ board_t + camera.translation
    to_metres = np.array([[board.square / PPS, 0, -MARGIN * board.square / PPS],
                          [0, board.square / PPS, -MARGIN * board.square / PPS], [0, 0, 1]])
    H = camera.matrix @ np.column_stack([R[:, 0], R[:, 1], t]) @ to_metres
    return cv2.warpPerspective(drawing, H, camera.size, flags=cv2.INTER_AREA, borderValue=255)


def _truth_corners(board, camera, board_R, board_t):
    X = board.corners3d @ board_R.T + board_t
    return camera.project(X)


@pytest.fixture(scope="module")
def scene(board):
    drawing = board.image(PPS, MARGIN)
    cameras = []
    for k, eye in enumerate([(0.1, -0.9, 0.35), (0.7, -0.6, 0.25), (-0.6, -0.7, 0.3)]):
        R, t = look_at(eye, target=(0.07, 0.0, 0.1))
        cameras.append(Camera(f"c{k}", SIZE, K, rotation=R, translation=t))
    rig = CameraRig(cameras)
    rng = np.random.default_rng(7)
    poses = []
    for _ in range(8):
        # the board upright, its printed side towards the cameras (board z away from them), tilted, moved
        tilt = rodrigues(rng.normal(0, 0.25, 3)) @ rodrigues(np.array([-np.pi / 2, 0, 0]))
        poses.append((tilt, rng.uniform([-0.05, -0.05, 0.0], [0.1, 0.1, 0.15])))
    detections = BoardDetections({c.name: {} for c in rig})
    truth = {}
    for f, (R, t) in enumerate(poses):
        for camera in rig:
            ids, xy = board.detect(_render(board, drawing, camera, R, t), mirror=False)
            detections.add(camera.name, f, ids, xy)
            truth[camera.name, f] = _truth_corners(board, camera, R, t)
    return rig, poses, detections, truth


def test_board_corner_coordinates_match_the_drawing(board):
    ids, xy = board.detect(board.image(PPS, MARGIN))
    assert len(ids) == board.n_corners == 24
    expected = board.object_points(ids)[:, :2] * PPS / board.square + MARGIN
    np.testing.assert_allclose(xy, expected - 0.5, atol=0.6)


def test_detected_corners_match_the_true_projection(scene):
    _, _, detections, truth = scene
    errors = []
    for (camera, frame), expected in truth.items():
        if frame in detections[camera]:
            ids, xy = detections[camera][frame]
            errors.append(np.linalg.norm(xy - expected[ids], axis=1))
    errors = np.concatenate(errors)
    assert errors.size > 300
    assert np.median(errors) < 0.3


def test_extrinsics_recover_the_rig(scene, board):
    rig, _, detections, _ = scene
    start = CameraRig([c.copy(rotation=np.eye(3), translation=np.zeros(3)) for c in rig])
    result = calibrate_extrinsics(start, detections, board)
    comparison = compare_rigs(result.rig, rig, scale=False)
    assert result.report["median_px"] < 0.3
    assert comparison["max_rotation_deg"] < 0.1
    assert comparison["max_center_m"] < 0.002
    check = board_check(result.rig, detections, board)
    assert check["square_median"] == pytest.approx(board.square, rel=0.005)


def test_compare_rigs_undoes_a_similarity(scene):
    rig = scene[0]
    Q = rodrigues(np.array([0.3, -0.2, 0.5]))
    moved = rig.transformed(Q, [1.0, 2.0, 3.0], scale=0.01)  # e.g. metres -> centimetres... and turned
    comparison = compare_rigs(moved, rig)
    assert comparison["scale"] == pytest.approx(0.01, rel=1e-9)
    assert comparison["max_rotation_deg"] < 1e-6 and comparison["max_center_m"] < 1e-9


def test_rig_in_board_frame_puts_the_board_at_the_origin(scene, board):
    rig, _, detections, _ = scene
    result = calibrate_extrinsics(rig, detections, board)
    frame = 3
    moved = result.rig_in_board_frame(frame)
    ids, xy = detections[rig[0].name][frame]
    np.testing.assert_allclose(moved[0].project(board.object_points(ids)), xy, atol=1.0)


def test_intrinsics_from_rendered_views(board):
    drawing = board.image(PPS, MARGIN)
    camera = Camera("c", SIZE, K)
    rng = np.random.default_rng(11)
    detections = {}
    for f in range(12):
        R = rodrigues(rng.normal(0, 0.35, 3))
        t = np.array([rng.uniform(-0.12, 0.02), rng.uniform(-0.1, 0.0), rng.uniform(0.35, 0.5)])
        ids, xy = board.detect(_render(board, drawing, camera, R, t))
        if len(ids):
            detections[f] = (ids, xy)
    estimated, rms = calibrate_intrinsics(detections, board, SIZE)
    assert rms < 0.5
    np.testing.assert_allclose(estimated.matrix[[0, 1], [0, 1]], K[[0, 1], [0, 1]], rtol=0.01)
    np.testing.assert_allclose(estimated.matrix[:2, 2], K[:2, 2], atol=6.0)


def test_checkerboard_is_found(board):
    checker = Checkerboard(6, 4, 0.025)
    squares = (np.indices((5, 7)).sum(axis=0) % 2 * 255).astype(np.uint8)
    image = cv2.copyMakeBorder(cv2.resize(squares, (7 * 60, 5 * 60), interpolation=cv2.INTER_NEAREST),
                               40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    ids, xy = checker.detect(image)
    assert len(ids) == 24
    # inner corners lie on the 60 px grid, offset by the 40 px border
    np.testing.assert_allclose(np.sort(np.unique(np.round(xy[:, 0] + 0.5))), 40 + 60 * np.arange(1, 7), atol=1.0)


def test_mirrored_view_maps_back_to_raw_pixels(board):
    drawing = cv2.copyMakeBorder(board.image(PPS, MARGIN), 50, 50, 50, 50, cv2.BORDER_CONSTANT, value=255)
    ids, xy = board.detect(drawing, mirror=False)
    mirrored = np.ascontiguousarray(drawing[:, ::-1])
    assert len(board.detect(mirrored, mirror=False)[0]) == 0
    f_ids, f_xy = board.detect(mirrored, mirror="auto")
    np.testing.assert_array_equal(ids, f_ids)
    # pixel column i of the mirrored image is column W - 1 - i of the drawing
    expected = np.column_stack([drawing.shape[1] - 1 - xy[:, 0], xy[:, 1]])
    np.testing.assert_allclose(f_xy, expected, atol=0.1)


def test_inverted_board_needs_inversion(board):
    inverted = 255 - board.image(PPS, MARGIN)
    assert len(board.detect(inverted)[0]) == 0
    flipped = CharucoBoard(5, 7, 0.03, 0.022, dictionary="DICT_4X4_50", inverted=True)
    assert len(flipped.detect(inverted)[0]) == 24


def test_detections_csv_round_trip(tmp_path, scene):
    detections = scene[2]
    back = BoardDetections.load_csv(detections.save_csv(tmp_path / "corners.csv"))
    assert back.counts() == {k: v for k, v in detections.counts().items() if v}
    camera = detections.cameras[0]
    frame = next(iter(detections[camera]))
    np.testing.assert_array_equal(back[camera][frame][0], detections[camera][frame][0])
    np.testing.assert_allclose(back[camera][frame][1], detections[camera][frame][1])


def test_bad_boards_and_unlinked_cameras_are_named(tmp_path, scene, board):
    with pytest.raises(ValueError, match="square size is missing"):
        load_board({"columns": 4, "rows": 5})
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        CharucoBoard(4, 5, 0.05, 0.03, dictionary="DICT_NOPE")
    with pytest.raises(FileNotFoundError, match="board.toml"):
        load_board(tmp_path / "board.toml")
    rig, _, detections, _ = scene
    alone = BoardDetections({name: dict(detections[name]) for name in detections.cameras})
    alone.data[rig[2].name] = {f + 100: v for f, v in alone.data[rig[2].name].items()}
    with pytest.raises(CalibrationError, match=rig[2].name):
        calibrate_extrinsics(rig, alone, board)
    with pytest.raises(CalibrationError, match="usable board views"):
        calibrate_intrinsics({}, board, SIZE, name="lonely")
