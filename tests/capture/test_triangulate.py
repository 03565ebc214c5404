"""Cameras and N-view triangulation against analytic truth and OpenCV.

Known values: world points chosen here and projected by ``cv2.projectPoints`` (an independent
implementation of the camera model), DLT formulas written out by hand, and the camera file
itself for the TOML reader.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

from capture.cameras import Camera, CameraRig, rotation_angle_deg
from capture.synthetic_rig import look_at, ring_rig
from capture.triangulate import triangulate


@pytest.fixture
def rig() -> CameraRig:
    return ring_rig(4, distortions=(-0.12, 0.03, 0.001, -0.002, 0.0))


@pytest.fixture
def points() -> np.ndarray:
    return np.random.default_rng(3).uniform(-0.3, 0.3, (50, 3))


def _cv_project(camera: Camera, points) -> np.ndarray:
    out, _ = cv2.projectPoints(points.reshape(-1, 1, 3), camera.rvec, camera.translation, camera.matrix,
                               camera.distortions)
    return out.reshape(-1, 2)


def test_projection_matches_opencv(rig, points):
    for camera in rig:
        np.testing.assert_allclose(camera.project(points), _cv_project(camera, points), atol=1e-9)


def test_normalize_inverts_projection(rig, points):
    camera = rig[1]
    cam = points @ camera.rotation.T + camera.translation
    expected = cam[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(camera.normalize(_cv_project(camera, points)), expected, atol=1e-9)


def test_triangulate_recovers_points_exactly(rig, points):
    pixels = np.stack([_cv_project(c, points) for c in rig])
    result = triangulate(rig, pixels)
    np.testing.assert_allclose(result.points, points, atol=1e-8)
    assert np.nanmax(result.errors) < 1e-6
    assert result.used.all()


def test_triangulate_is_nan_aware(rig, points):
    pixels = np.stack([_cv_project(c, points) for c in rig])
    pixels[0, :10] = np.nan  # three views left
    pixels[1:3, 10:20] = np.nan  # two views left
    pixels[1:, 20:25] = np.nan  # one view: cannot be triangulated
    result = triangulate(rig, pixels)
    np.testing.assert_allclose(result.points[:20], points[:20], atol=1e-8)
    assert np.isnan(result.points[20:25]).all()
    np.testing.assert_allclose(result.points[25:], points[25:], atol=1e-8)
    np.testing.assert_array_equal(result.n_views[:10], 3)
    assert np.isnan(result.errors[0, :10]).all()


def test_outlier_view_is_rejected(rig, points):
    pixels = np.stack([_cv_project(c, points) for c in rig])
    noise = np.random.default_rng(0).normal(0, 0.3, pixels.shape)
    pixels = pixels + noise
    pixels[2, :15] += 40.0  # a wrong detection in camera 2
    plain = triangulate(rig, pixels)
    robust = triangulate(rig, pixels, threshold=3.0)
    assert np.linalg.norm(plain.points[:15] - points[:15], axis=1).min() > 0.005
    assert np.linalg.norm(robust.points - points, axis=1).max() < 0.003
    assert not robust.used[2, :15].any() and robust.used[:, 15:].all()


def test_triangulate_batched_shape(rig, points):
    pixels = np.stack([_cv_project(c, points) for c in rig]).reshape(4, 5, 10, 2)
    result = triangulate(rig, pixels)
    assert result.points.shape == (5, 10, 3) and result.errors.shape == (4, 5, 10)
    np.testing.assert_allclose(result.points.reshape(-1, 3), points, atol=1e-8)


def test_bad_input_is_named(rig):
    with pytest.raises(ValueError, match="pixels must be"):
        triangulate(rig, np.zeros((3, 5, 2)))
    with pytest.raises(ValueError, match="min_views"):
        triangulate(rig, np.zeros((4, 5, 2)), min_views=1)
    with pytest.raises(ValueError, match="orthonormal"):
        Camera("bad", (10, 10), np.eye(3), rotation=np.ones((3, 3)))


def test_dlt_coefficients_reproduce_pinhole_projection():
    R, t = look_at((1.5, -2.0, 0.8))
    camera = Camera("c", (1280, 720), [[900, 0, 640], [0, 905, 360], [0, 0, 1]], rotation=R, translation=t)
    X = np.random.default_rng(1).uniform(-0.2, 0.2, (20, 3))
    L = camera.dlt()
    den = L[8] * X[:, 0] + L[9] * X[:, 1] + L[10] * X[:, 2] + 1
    u = (L[0] * X[:, 0] + L[1] * X[:, 1] + L[2] * X[:, 2] + L[3]) / den
    v = (L[4] * X[:, 0] + L[5] * X[:, 1] + L[6] * X[:, 2] + L[7]) / den
    expected = _cv_project(camera, X)
    np.testing.assert_allclose(np.stack([u, v], 1), expected, atol=1e-8)
    Lb = camera.dlt(origin="bottom-left")
    vb = (Lb[4] * X[:, 0] + Lb[5] * X[:, 1] + Lb[6] * X[:, 2] + Lb[7]) / den
    np.testing.assert_allclose(vb, 720 - expected[:, 1], atol=1e-8)


def test_dlt_file_has_11_rows_one_column_per_camera(tmp_path, rig):
    moved = rig.transformed(translation=[0.0, 0.0, -0.1])
    path = moved.save_dlt(tmp_path / "dlt.csv")
    table = np.loadtxt(path, delimiter=",")
    assert table.shape == (11, 4)
    np.testing.assert_allclose(table[:, 2], moved[2].dlt(), rtol=1e-12)
    with pytest.raises(ValueError, match="focal plane"):
        rig.transformed(translation=-rig[0].center).save_dlt(tmp_path / "bad.csv")


def test_transformed_rig_sees_the_same_pixels(rig, points):
    angle = np.deg2rad(30)
    Q = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    b, s = np.array([0.1, -0.2, 0.3]), 2.5
    moved = rig.transformed(Q, b, s)
    np.testing.assert_allclose(moved.project(s * points @ Q.T + b), rig.project(points), atol=1e-8)


@pytest.mark.parametrize("layout", ["aniposelib", "caliscope"])
def test_rig_toml_round_trip(tmp_path, rig, layout):
    path = rig.save(tmp_path / "rig.toml", layout=layout)
    raw = tomllib.loads(path.read_text())
    back = CameraRig.load(path)
    if layout == "aniposelib":
        entry = raw["cam_0"]
        assert set(entry) == {"name", "size", "matrix", "distortions", "rotation", "translation"}
        assert entry["name"] == rig[0].name and len(entry["rotation"]) == 3
        assert back.names == rig.names
    for a, b in zip(back, rig):
        np.testing.assert_allclose(a.matrix, b.matrix)
        np.testing.assert_allclose(a.distortions, b.distortions)
        assert rotation_angle_deg(a.rotation, b.rotation) < 1e-6
        np.testing.assert_allclose(a.translation, b.translation, atol=1e-12)


def test_reads_caliscope_camera_array(shared_file):
    path = shared_file("caliscope_4cam_charuco/camera_array.toml")
    raw = tomllib.loads(path.read_text())["cameras"]
    rig = CameraRig.load(path)
    assert rig.names == ["cam_0", "cam_1", "cam_2", "cam_3"]
    for k, camera in enumerate(rig):
        np.testing.assert_array_equal(camera.matrix, np.array(raw[str(k)]["matrix"]))
        np.testing.assert_array_equal(camera.rotation, np.array(raw[str(k)]["rotation"]))
        np.testing.assert_array_equal(camera.translation, np.array(raw[str(k)]["translation"]))
        assert camera.size == tuple(raw[str(k)]["size"])


def test_missing_rig_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        CameraRig.load(tmp_path / "nope.toml")
    (tmp_path / "empty.toml").write_text("[metadata]\nx = 1\n")
    with pytest.raises(ValueError, match="no cameras found"):
        CameraRig.load(tmp_path / "empty.toml")
