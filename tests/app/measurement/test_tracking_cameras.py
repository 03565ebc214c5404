"""Tracking 2-D detections in calibrated cameras (with distortion).

The torch projection is checked against ``cv2.projectPoints`` (an independent implementation);
the tracker against the synthetic flight's known truth (see ``test_tracking``), seen by three
cameras with pixel noise ``SIGMA_PX``. Error bound: a camera at depth ``Z`` with focal length
``f`` turns pixel noise into lateral noise ``SIGMA_PX * Z / f``; with 3 cameras x 12 markers x 2
coordinates = 72 measurements of the 9 parameters that place the markers, the filter's 3-D
error must stay below that single-view lateral noise.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from capture.cameras import Camera
from torch_gpdm.app.measurement import project_points, track_markers
from torch_gpdm.tracking import TrackerSettings

from test_tracking import flight  # noqa: F401 (the shared synthetic-flight fixture)

SIGMA_PX = 0.5
FOCAL = 1000.0
DISTANCE = 80.0
DISTORTIONS = np.array([-0.12, 0.05, 1e-3, -1e-3, 0.01])


def _look_at(name: str, centre, target) -> Camera:
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z])
    matrix = np.array([[FOCAL, 0.0, 640.0], [0.0, FOCAL, 512.0], [0.0, 0.0, 1.0]])
    return Camera(name, (1280, 1024), matrix, DISTORTIONS, rotation, -rotation @ centre)


@pytest.fixture(scope="module")
def rig():
    target = np.array([5.0, 5.0, 0.0])
    return [_look_at(f"cam{i}", target + DISTANCE * np.array([np.cos(a), np.sin(a), 0.4]), target)
            for i, a in enumerate((0.3, 2.2, 4.1))]


def _detections(rig, points: torch.Tensor) -> torch.Tensor:
    """``(T, C * M, 2)`` pixel positions from OpenCV (the independent projection)."""
    frames = []
    for frame in points.numpy():
        views = [cv2.projectPoints(frame, cv2.Rodrigues(c.rotation)[0], c.translation, c.matrix,
                                   c.distortions)[0][:, 0] for c in rig]
        frames.append(np.concatenate(views))
    return torch.as_tensor(np.stack(frames))


def test_projection_matches_opencv(rig):
    g = torch.Generator().manual_seed(0)
    points = torch.tensor([5.0, 5.0, 0.0], dtype=torch.float64) + 15 * torch.randn(40, 3, generator=g,
                                                                                    dtype=torch.float64)
    for camera in rig:
        expected = cv2.projectPoints(points.numpy(), cv2.Rodrigues(camera.rotation)[0], camera.translation,
                                     camera.matrix, camera.distortions)[0][:, 0]
        ours = project_points(points, *(torch.as_tensor(a) for a in (camera.matrix, camera.distortions,
                                                                     camera.rotation, camera.translation)))
        np.testing.assert_allclose(ours.numpy(), expected, rtol=0, atol=1e-8)


def test_points_behind_the_camera_are_nan(rig):
    camera = rig[0]
    behind = torch.as_tensor(camera.center - 10 * camera.rotation[2])[None]
    pixels = project_points(behind, *(torch.as_tensor(a) for a in (camera.matrix, camera.distortions,
                                                                   camera.rotation, camera.translation)))
    assert torch.isnan(pixels).all()


@pytest.mark.parametrize("method", ["ukf", "iekf"])
def test_tracking_in_three_cameras(flight, rig, method):  # noqa: F811
    truth = flight["truth"][:15]
    g = torch.Generator().manual_seed(4)
    pixels = _detections(rig, truth)
    pixels = pixels + SIGMA_PX * torch.randn(pixels.shape, generator=g, dtype=torch.float64)
    pixels[4:7, 12:24] = float("nan")  # camera 1 sees nothing for three frames
    pixels[9] = float("nan")  # no camera sees anything
    start = truth[0] + 0.05 * torch.randn(truth[0].shape, generator=g, dtype=torch.float64)
    settings = TrackerSettings(marker_noise=SIGMA_PX, base_acceleration=0.02, rotation_acceleration=0.005,
                               initial_position=0.1)
    with pytest.warns(UserWarning, match=r"coasted on the motion prior through 1 frame"):
        result = track_markers(pixels, flight["model"], flight["tree"], flight["points"], method=method,
                               settings=settings, cameras=rig, start=start)
    assert result.coasted.nonzero().flatten().tolist() == [9]
    assert result.predicted.shape == (15, 36, 2)
    bound = SIGMA_PX * (DISTANCE + 15.0) / FOCAL  # farthest markers
    assert float(((result.markers - truth) ** 2).mean().sqrt()) < bound
    # each frame's predicted detections gate the true (noise-free) ones
    clean = _detections(rig, truth)
    hits = torch.stack([result.in_gate(clean[t], frame=t).diagonal() for t in range(1, 15)])
    assert float(hits.double().mean()) > 0.95


def test_camera_input_errors(flight, rig):  # noqa: F811
    args = (flight["model"], flight["tree"], flight["points"])
    pixels = _detections(rig, flight["truth"][:3])
    with pytest.raises(ValueError, match=r"needs start="):
        track_markers(pixels, *args, cameras=rig)
    with pytest.raises(ValueError, match=r"at least one calibrated camera"):
        track_markers(pixels, *args, cameras=[], start=flight["truth"][0])
    uncalibrated = Camera("cam9", (1280, 1024), np.eye(3))
    uncalibrated.distortions = None
    with pytest.raises(ValueError, match=r"camera 'cam9' has no calibration \(distortions missing\)"):
        track_markers(pixels, *args, cameras=[uncalibrated], start=flight["truth"][0])
    with pytest.raises(ValueError, match=r"shape \(T, C\*M=36, 2\)"):
        track_markers(pixels[:, :20], *args, cameras=rig, start=flight["truth"][0])
