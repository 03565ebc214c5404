"""Cameras: the OpenCV pinhole model with 5 distortion coefficients, rigs, TOML and DLT files.

Convention (as OpenCV, aniposelib and caliscope): world -> camera is ``x_cam = R @ X + t``; pixel
coordinates are OpenCV's (origin at the centre of the top-left pixel, ``v`` down). Distortions are
``(k1, k2, p1, p2, k3)``.

Rig files (``CameraRig.save`` / ``CameraRig.load``):

* ``layout="aniposelib"`` (default): one table per camera ``[cam_0]`` with ``name``, ``size``
  ``[width, height]``, ``matrix`` (3x3), ``distortions`` (5), ``rotation`` (Rodrigues 3-vector),
  ``translation`` (3), plus a ``[metadata]`` table;
* ``layout="caliscope"``: ``[cameras.<id>]`` tables with the 3x3 ``rotation`` matrix.

``load`` reads either (it is how caliscope's ``camera_array.toml`` is read).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .distortion import distort
from .files import atomic_write, load_toml, write_toml

__all__ = ["Camera", "CameraRig", "project_points", "rodrigues", "rotation_angle_deg", "rotation_vector"]


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from rotation vectors ``(..., 3)``."""
    rvec = np.asarray(rvec, dtype=np.float64)
    theta = np.linalg.norm(rvec, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = rvec / np.where(small, 1.0, theta)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    cross = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1),
                      np.stack([-ky, kx, zero], -1)], -2)
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), cross.shape)
    out = eye + s * cross + (1 - c) * (cross @ cross)
    return np.where(small[..., None], eye, out)


def rotation_vector(matrix) -> np.ndarray:
    """Rotation vector ``(3,)`` of a 3x3 rotation matrix (OpenCV's Rodrigues)."""
    vec, _ = cv2.Rodrigues(np.asarray(matrix, dtype=np.float64))
    return vec.reshape(3)


def rotation_angle_deg(a, b) -> float:
    """Angle in degrees of the rotation taking ``b`` to ``a`` (3x3 matrices).

    ``atan2(sin, cos)`` rather than ``arccos`` of the trace: exact for small angles too."""
    M = np.asarray(a, dtype=np.float64) @ np.asarray(b, dtype=np.float64).T
    sin = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    cos = 0.5 * (np.trace(M) - 1)
    return float(np.degrees(np.arctan2(sin, cos)))


def project_points(points, matrix, distortions, rotation, translation) -> np.ndarray:
    """Pixels ``(..., 2)`` of world points ``(..., 3)``; NaN for NaN points or points behind the camera."""
    points = np.asarray(points, dtype=np.float64)
    cam = points @ np.asarray(rotation).T + np.asarray(translation)
    z = cam[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y = cam[..., 0] / z, cam[..., 1] / z
    k1, k2, p1, p2, k3 = np.asarray(distortions, dtype=np.float64)[:5]
    xd, yd = distort(x, y, k1, k2, p1, p2, k3)
    K = np.asarray(matrix)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    out = np.stack([u, v], axis=-1)
    out[~(z > 0)] = np.nan
    return out


# OpenCV's default is 5 fixed iterations, visibly short of convergence near strong-distortion corners.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


def _distortions(values) -> np.ndarray:
    d = np.zeros(5)
    values = np.asarray(values if values is not None else [], dtype=np.float64).ravel()
    if values.size > 5:
        raise ValueError(f"5 distortion coefficients (k1, k2, p1, p2, k3) are supported, got {values.size}")
    d[: values.size] = values
    return d


@dataclass
class Camera:
    """One calibrated camera.

    Attributes:
        name: camera name (as in the session manifest).
        size: ``(width, height)`` in pixels.
        matrix: ``(3, 3)`` intrinsic matrix K.
        distortions: ``(5,)`` OpenCV coefficients ``k1, k2, p1, p2, k3``.
        rotation: ``(3, 3)`` world -> camera rotation R.
        translation: ``(3,)`` world -> camera translation t (the calibration's units).
    """

    name: str
    size: tuple[int, int]
    matrix: np.ndarray
    distortions: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.name = str(self.name)
        self.size = (int(self.size[0]), int(self.size[1]))
        self.matrix = np.asarray(self.matrix, dtype=np.float64).reshape(3, 3)
        self.distortions = _distortions(self.distortions)
        rotation = np.asarray(self.rotation, dtype=np.float64)
        self.rotation = rodrigues(rotation.reshape(3)) if rotation.size == 3 else rotation.reshape(3, 3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)
        for what, values in (("matrix", self.matrix), ("distortions", self.distortions),
                             ("rotation", self.rotation), ("translation", self.translation)):
            if not np.isfinite(values).all():
                raise ValueError(f"camera {self.name}: {what} holds NaN or inf ({np.asarray(values).ravel().tolist()})")
        if self.size[0] < 1 or self.size[1] < 1:
            raise ValueError(f"camera {self.name}: size must be positive pixels, got {self.size}")
        if not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-6):
            raise ValueError(f"camera {self.name}: rotation is not orthonormal")

    @property
    def rvec(self) -> np.ndarray:
        return rotation_vector(self.rotation)

    @property
    def center(self) -> np.ndarray:
        """``(3,)`` camera centre in world coordinates."""
        return -self.rotation.T @ self.translation

    @property
    def extrinsic(self) -> np.ndarray:
        """``(3, 4)`` ``[R | t]``."""
        return np.hstack([self.rotation, self.translation[:, None]])

    @property
    def projection(self) -> np.ndarray:
        """``(3, 4)`` ``K [R | t]`` (for undistorted pixels)."""
        return self.matrix @ self.extrinsic

    def project(self, points) -> np.ndarray:
        """Pixels ``(..., 2)`` of world points ``(..., 3)`` (with distortion)."""
        return project_points(points, self.matrix, self.distortions, self.rotation, self.translation)

    def normalize(self, pixels) -> np.ndarray:
        """Undistorted normalised image coordinates ``(..., 2)`` of pixels ``(..., 2)``; NaN stays NaN."""
        pixels = np.asarray(pixels, dtype=np.float64)
        flat = pixels.reshape(-1, 2)
        out = np.full_like(flat, np.nan)
        good = np.isfinite(flat).all(axis=1)
        if good.any():
            out[good] = cv2.undistortPoints(
                flat[good].reshape(-1, 1, 2), self.matrix, self.distortions, None, None, None,
                _UNDISTORT_CRITERIA).reshape(-1, 2)
        return out.reshape(pixels.shape)

    def dlt(self, origin: str = "top-left") -> np.ndarray:
        """The 11 DLT coefficients ``L1..L11`` (``P`` scaled so ``P[2, 3] = 1``), ignoring distortion.

        ``u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)``, ``v`` likewise with
        ``L5..L8``. ``origin="bottom-left"`` gives ``v`` measured up from the image's bottom edge, as
        DLTdv and Argus digitise."""
        P = self.projection.copy()
        if origin == "bottom-left":
            P[1] = self.size[1] * P[2] - P[1]
        elif origin != "top-left":
            raise ValueError(f"origin must be 'top-left' or 'bottom-left', got {origin!r}")
        if abs(P[2, 3]) < 1e-12:
            raise ValueError(f"camera {self.name}: the world origin lies in its focal plane; "
                             "DLT coefficients normalised by P[2, 3] are undefined")
        return (P / P[2, 3]).ravel()[:11]

    def copy(self, **changes) -> Camera:
        values = {"name": self.name, "size": self.size, "matrix": self.matrix.copy(),
                      "distortions": self.distortions.copy(), "rotation": self.rotation.copy(),
                      "translation": self.translation.copy(), "extra": dict(self.extra)}
        values.update(changes)
        return Camera(**values)


class CameraRig:
    """An ordered set of cameras; index by position or by name."""

    def __init__(self, cameras, metadata: dict | None = None):
        self.cameras = list(cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique: {names}")
        self.metadata = dict(metadata or {})

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, key) -> Camera:
        if isinstance(key, str):
            for camera in self.cameras:
                if camera.name == key:
                    return camera
            raise KeyError(f"no camera named {key!r}; cameras: {', '.join(self.names)}")
        return self.cameras[key]

    def index(self, name: str) -> int:
        return self.names.index(self[name].name)

    def subset(self, names) -> CameraRig:
        return CameraRig([self[n] for n in names], self.metadata)

    def transformed(self, rotation=None, translation=None, scale: float = 1.0) -> CameraRig:
        """The same rig in a new world frame ``X' = scale * rotation @ X + translation``.

        E.g. ``rig.transformed(translation=-centre)`` puts the world origin at ``centre`` (DLT
        coefficients need an origin in front of every camera, not at a camera centre)."""
        Q = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        b = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64).reshape(3)
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        cameras = [c.copy(rotation=c.rotation @ Q.T, translation=scale * c.translation - c.rotation @ Q.T @ b)
                   for c in self.cameras]
        return CameraRig(cameras, self.metadata)

    def project(self, points) -> np.ndarray:
        """``(C, ..., 2)`` pixels of ``(..., 3)`` world points in every camera."""
        return np.stack([c.project(points) for c in self.cameras])

    # ------------------------------------------------------------------ files
    def to_dict(self, layout: str = "aniposelib") -> dict:
        if layout == "aniposelib":
            data = {}
            for k, cam in enumerate(self.cameras):
                data[f"cam_{k}"] = {"name": cam.name, "size": list(cam.size), "matrix": cam.matrix.tolist(),
                                    "distortions": cam.distortions.tolist(), "rotation": cam.rvec.tolist(),
                                    "translation": cam.translation.tolist()}
            data["metadata"] = {"adjusted": True, **self.metadata}
            return data
        if layout == "caliscope":
            cameras = {}
            for k, cam in enumerate(self.cameras):
                cam_id = int(cam.extra.get("cam_id", k))
                cameras[str(cam_id)] = {
                    "cam_id": cam_id, "rotation_count": int(cam.extra.get("rotation_count", 0)),
                    "error": float(cam.extra.get("error", 0.0)), "ignore": False, "size": list(cam.size),
                    "matrix": cam.matrix.tolist(), "distortions": cam.distortions.tolist(),
                    "translation": cam.translation.tolist(), "rotation": cam.rotation.tolist()}
            return {"cameras": cameras}
        raise ValueError(f"layout must be 'aniposelib' or 'caliscope', got {layout!r}")

    def save(self, path, layout: str = "aniposelib") -> Path:
        """Write the rig as TOML (see the module docstring for the layouts)."""
        return write_toml(path, self.to_dict(layout))

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> CameraRig:
        cameras = []
        if isinstance(data.get("cameras"), dict):  # caliscope
            for key, entry in data["cameras"].items():
                cameras.append(cls._camera(entry, str(entry.get("name", f"cam_{key}")), source,
                                           {k: entry[k] for k in ("cam_id", "rotation_count", "error") if k in entry}))
        else:
            for key, entry in data.items():
                if isinstance(entry, dict) and "matrix" in entry:
                    cameras.append(cls._camera(entry, str(entry.get("name", key)), source, {}))
        if not cameras:
            raise ValueError(f"{source}: no cameras found (expected aniposelib [cam_N] or caliscope "
                             "[cameras.N] tables with a 'matrix')")
        metadata = data.get("metadata", {}) if isinstance(data.get("metadata"), dict) else {}
        return cls(cameras, {k: v for k, v in metadata.items() if k != "adjusted"})

    @staticmethod
    def _camera(entry: dict, name: str, source: str, extra: dict) -> Camera:
        missing = [k for k in ("size", "matrix") if k not in entry]
        if missing:
            raise ValueError(f"{source}: camera {name} lacks {missing}")
        try:
            return Camera(name=name, size=entry["size"], matrix=entry["matrix"],
                          distortions=entry.get("distortions", np.zeros(5)),
                          rotation=entry.get("rotation", np.eye(3)),
                          translation=entry.get("translation", np.zeros(3)), extra=extra)
        except (ValueError, TypeError) as error:  # TypeError: a table where numbers belong
            text = str(error)
            raise ValueError(f"{source}: {text}" if text.startswith(f"camera {name}") else
                             f"{source}: camera {name}: {text}") from None

    @classmethod
    def load(cls, path) -> CameraRig:
        """Read an aniposelib or caliscope camera TOML."""
        path = Path(path)
        return cls.from_dict(load_toml(path), str(path))

    def dlt_coefficients(self, origin: str = "top-left") -> np.ndarray:
        """``(11, C)``: one column of DLT coefficients per camera."""
        return np.stack([c.dlt(origin) for c in self.cameras], axis=1)

    def save_dlt(self, path, origin: str = "top-left") -> Path:
        """DLTdv / Argus coefficient file: 11 rows, one comma-separated column per camera, no header."""
        coefficients = self.dlt_coefficients(origin)
        text = "\n".join(",".join(repr(float(v)) for v in row) for row in coefficients) + "\n"
        return atomic_write(path, lambda stream: stream.write(text), binary=False)
