"""2-D detections in calibrated cameras as the tracker's measurement.

:func:`project_points` is OpenCV's pinhole + 5-coefficient distortion model (``k1, k2, p1, p2,
k3``, as ``cv2.projectPoints``) written in torch, so that autograd can differentiate it; the
:class:`CameraMeasurement` predicts each marker's pixel position in every camera from the state
(observation ``c * M + m`` is marker ``m`` in camera ``c``). A camera with no detections in a
frame (NaN rows) simply contributes nothing to that frame's update.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .tracking_measure import MarkerMeasurement

__all__ = ["CameraMeasurement", "project_points"]


def project_points(points: torch.Tensor, matrix: torch.Tensor, distortions: torch.Tensor, rotation: torch.Tensor,
                   translation: torch.Tensor) -> torch.Tensor:
    """Pixel positions ``(..., N, 2)`` of world points ``(..., N, 3)`` in a camera with intrinsics
    ``matrix (3, 3)``, distortions ``(5,)`` and world -> camera ``rotation (3, 3)``,
    ``translation (3,)``. Points behind the camera come out NaN."""
    cam = points @ rotation.T + translation
    depth = cam[..., 2]
    x, y = cam[..., 0] / depth, cam[..., 1] / depth
    k1, k2, p1, p2, k3 = distortions.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = matrix[0, 0] * xd + matrix[0, 1] * yd + matrix[0, 2]
    v = matrix[1, 1] * yd + matrix[1, 2]
    pixels = torch.stack([u, v], dim=-1)
    return torch.where((depth > 0)[..., None], pixels, torch.full_like(pixels, float("nan")))


class CameraMeasurement:
    """Pixel positions ``(..., C * M, 2)`` of the markers of ``markers`` in ``cameras``.

    Args:
        markers: the 3-D measurement model (GPDM + skeleton + base pose).
        cameras: calibrated cameras (``capture.cameras.Camera``: ``matrix``, ``distortions``,
            ``rotation``, ``translation``, ``name``), in the order of the detections.
    """

    coordinate_dim = 2

    def __init__(self, markers: MarkerMeasurement, cameras: Sequence):
        cameras = list(cameras)
        if not cameras:
            raise ValueError("tracking in images needs at least one calibrated camera")
        self.markers = markers
        self.names = []
        params = []
        dtype, device = markers.model_dtype, markers.device
        for i, camera in enumerate(cameras):
            name = getattr(camera, "name", f"camera {i}")
            missing = [a for a in ("matrix", "distortions", "rotation", "translation")
                       if getattr(camera, a, None) is None]
            if missing:
                raise ValueError(f"camera {name!r} has no calibration ({', '.join(missing)} missing)")
            param = tuple(torch.as_tensor(getattr(camera, a), dtype=dtype, device=device).reshape(shape)
                          for a, shape in (("matrix", (3, 3)), ("distortions", (-1,)), ("rotation", (3, 3)),
                                           ("translation", (3,))))
            if param[1].numel() != 5:
                raise ValueError(f"camera {name!r}: 5 distortion coefficients (k1 k2 p1 p2 k3) expected, "
                                 f"got {param[1].numel()}")
            self.names.append(str(name))
            params.append(param)
        self.cameras = params

    @property
    def n_markers(self) -> int:
        return self.markers.n_markers

    @property
    def n_observations(self) -> int:
        return len(self.cameras) * self.markers.n_markers

    # the 3-D model's parts the filters use
    @property
    def reference_rotation(self) -> torch.Tensor:
        return self.markers.reference_rotation

    @reference_rotation.setter
    def reference_rotation(self, value: torch.Tensor) -> None:
        self.markers.reference_rotation = value

    def local(self, latents):
        return self.markers.local(latents)

    def angles(self, latents):
        return self.markers.angles(latents)

    def world(self, poses, latents, *, differentiable: bool = False) -> torch.Tensor:
        return self.markers(poses, latents, differentiable=differentiable)

    def __call__(self, poses: torch.Tensor, latents: torch.Tensor, *, differentiable: bool = False) -> torch.Tensor:
        world = self.markers(poses, latents, differentiable=differentiable)  # (..., M, 3)
        return torch.cat([project_points(world, *camera) for camera in self.cameras], dim=-2)
