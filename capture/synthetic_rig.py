"""A synthetic camera rig for end-to-end tests: known cameras, known 3-D marker paths, rendered videos.

``ring_rig`` places cameras on a circle looking at the origin; ``flapping_markers`` makes smooth
marker paths, two of which cross in front of the first camera (their blobs merge in its view) while
staying apart in 3-D; ``render_frame`` draws white markers (discs with a Gaussian rim, their size
shrinking with depth) on a dark textured background; ``write_session`` writes one lossless video
per camera (FFV1 in Matroska: decoded frames equal the rendered ones bit for bit), a session
manifest and the rig's calibration TOML, so that the whole pipeline can run on it.
``render_board`` / ``write_board_session`` do the same for a ChArUco board in known poses, for
calibration from scratch.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .cameras import Camera, CameraRig
from .files import write_toml

__all__ = ["flapping_markers", "look_at", "merged_pairs", "render_board", "render_frame", "ring_rig",
           "write_board_session", "write_session"]


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera ``(R (3, 3), t (3,))`` of a camera at ``eye`` looking at ``target``
    (OpenCV axes: z forward, y down, x right; ``up`` points up in the image)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("the viewing direction is parallel to 'up'; choose another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def ring_rig(n_cameras: int = 4, *, radius: float = 2.0, height: float = 0.6, size=(640, 480),
             focal: float = 800.0, distortions=(-0.05, 0.01, 0.0, 0.0, 0.0)) -> CameraRig:
    """``n_cameras`` identical cameras evenly spaced on a circle of ``radius`` (m) at ``height``,
    all looking at the origin."""
    if n_cameras < 2:
        raise ValueError(f"a rig needs >= 2 cameras, got {n_cameras}")
    width, height_px = size
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height_px - 1) / 2], [0.0, 0.0, 1.0]])
    cameras = []
    for k in range(n_cameras):
        angle = 2 * np.pi * k / n_cameras + 0.3
        R, t = look_at((radius * np.cos(angle), radius * np.sin(angle), height))
        cameras.append(Camera(f"cam{k + 1:02d}", size, K, distortions, R, t))
    return CameraRig(cameras)


def flapping_markers(n_frames: int = 40, n_markers: int = 6, *, rig: CameraRig | None = None,
                     seed: int = 0) -> np.ndarray:
    """``(T, M, 3)`` smooth marker paths (m) within about 0.3 m of the origin.

    Markers 0 and 1 circle in opposite directions in two parallel planes 4 cm apart, facing the first
    camera of ``rig`` (or the x axis): seen from that camera they pass over each other (merged
    blobs), while 3-D they never come closer than 4 cm. The others flap on wing-like arcs."""
    if n_markers < 2:
        raise ValueError(f"need >= 2 markers, got {n_markers}")
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / max(n_frames - 1, 1)
    view = np.array([1.0, 0.0, 0.0]) if rig is None else -rig[0].center / np.linalg.norm(rig[0].center)
    side = np.cross(view, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, view)
    out = np.zeros((n_frames, n_markers, 3))
    phase = 2 * np.pi * t
    for k, sign in ((0, 1.0), (1, -1.0)):
        out[:, k] = (0.12 * np.cos(sign * phase)[:, None] * side + 0.05 * np.sin(sign * phase)[:, None] * up
                     + (0.02 if k == 0 else -0.02) * view)
    for m in range(2, n_markers):
        span = 0.08 + 0.05 * m
        freq, lag = 1.5 + 0.5 * rng.random(), 2 * np.pi * rng.random()
        wing = span * np.array([np.cos(0.6 * np.sin(2 * np.pi * freq * t + lag)),
                                np.zeros(n_frames), np.sin(0.6 * np.sin(2 * np.pi * freq * t + lag))]).T
        out[:, m] = wing @ np.stack([side, view, up]) + np.array([0.0, 0.0, 0.1])
        out[:, m] += (0.05 * t)[:, None] * view
    return out


def merged_pairs(rig: CameraRig, points, radius_px: float) -> np.ndarray:
    """``(C, T)`` number of marker pairs whose images overlap (closer than ``2 * radius_px``)."""
    pixels = rig.project(points)  # (C, T, M, 2)
    d = np.linalg.norm(pixels[:, :, :, None] - pixels[:, :, None], axis=-1)
    M = d.shape[-1]
    upper = np.triu(np.ones((M, M), dtype=bool), 1)
    return ((d < 2 * radius_px) & upper).sum(axis=(-1, -2))


def _background(size, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    width, height = size
    texture = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 6)
    return np.clip(25 + 80 * texture, 0, 60).astype(np.float32)


def render_frame(camera: Camera, points, *, marker_radius: float = 0.008, background=None,
                 hidden=None) -> np.ndarray:
    """A uint8 gray ``(H, W)`` image of white markers at ``points`` ``(M, 3)`` seen by ``camera``.

    ``marker_radius`` is in metres (the image radius follows the depth); ``hidden`` ``(M,)`` marks
    markers not drawn (occluded). NaN points are not drawn."""
    width, height = camera.size
    image = np.zeros((height, width), np.float32) if background is None else np.array(background, np.float32)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pixels = camera.project(points)
    depth = (points @ camera.rotation.T + camera.translation)[:, 2]
    focal = 0.5 * (camera.matrix[0, 0] + camera.matrix[1, 1])
    for m, ((u, v), z) in enumerate(zip(pixels, depth)):
        if (hidden is not None and hidden[m]) or not np.isfinite(u) or not z > 0:
            continue
        r = focal * marker_radius / z
        reach = int(np.ceil(r + 3))
        x0, x1 = max(int(u) - reach, 0), min(int(u) + reach + 2, width)
        y0, y1 = max(int(v) - reach, 0), min(int(v) + reach + 2, height)
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dist = np.hypot(xx - u, yy - v)
        # a flat white disc with a soft (Gaussian) rim, so the centroid is sub-pixel exact
        level = 230.0 * np.exp(-0.5 * (np.maximum(dist - 0.5 * r, 0.0) / (0.5 * r + 0.5)) ** 2)
        np.maximum(image[y0:y1, x0:x1], level, out=image[y0:y1, x0:x1])
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def render_board(board, camera: Camera, rotation, translation, *, pixels_per_square: int = 120) -> np.ndarray:
    """A uint8 gray view by ``camera`` (distortion ignored) of ``board`` (a ``boards.CharucoBoard``)
    posed board -> world ``X = rotation @ X_board + translation``, on white: the board's drawing
    warped by the exact plane-to-image homography ``K [r1 r2 t]``."""
    margin = pixels_per_square // 2
    drawing = board.image(pixels_per_square, margin)
    R = camera.rotation @ np.asarray(rotation, dtype=np.float64)
    t = camera.rotation @ np.asarray(translation, dtype=np.float64) + camera.translation
    metres = board.square / pixels_per_square
    to_board = np.array([[metres, 0, -margin * metres], [0, metres, -margin * metres], [0, 0, 1]])
    H = camera.matrix @ np.column_stack([R[:, 0], R[:, 1], t]) @ to_board
    return cv2.warpPerspective(drawing, H, camera.size, flags=cv2.INTER_AREA, borderValue=255)


def write_board_session(folder, rig: CameraRig, board, poses, *, fps: float = 30.0, codec: str = "FFV1") -> Path:
    """Videos of ``board`` in the ``poses`` ``[(R, t), ...]`` (one frame each) seen by every camera of
    ``rig``, a board file and a manifest with no calibration; returns the manifest's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cameras = []
    for camera in rig:
        path = folder / f"{camera.name}.mkv"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, camera.size, isColor=False)
        if not writer.isOpened():
            raise RuntimeError(f"this OpenCV build cannot write {codec} video to {path}")
        for R, t in poses:
            writer.write(render_board(board, camera, R, t))
        writer.release()
        cameras.append({"name": camera.name, "files": [path.name], "mirror": False})
    write_toml(folder / "board.toml", {"type": "charuco", "columns": board.columns, "rows": board.rows,
                                       "square": board.square, "marker": board.marker,
                                       "dictionary": board.dictionary})
    manifest = {"name": folder.name, "fps": float(fps), "board": "board.toml", "cameras": cameras}
    return write_toml(folder / "session.toml", manifest)


def write_session(folder, rig: CameraRig, points, *, fps: float = 120.0, marker_radius: float = 0.008,
                  occlusions=None, codec: str = "FFV1", seed: int = 0) -> Path:
    """Render ``points`` ``(T, M, 3)`` through ``rig`` into ``folder``: ``<camera>.mkv`` videos, the
    rig as ``calibration.toml`` and a ``session.toml`` manifest; returns the manifest's path.

    ``occlusions``: ``{camera: (T, M) bool}`` markers hidden in that camera's frames."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be (T, M, 3), got {points.shape}")
    occlusions = occlusions or {}
    cameras = []
    for k, camera in enumerate(rig):
        path = folder / f"{camera.name}.mkv"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, camera.size, isColor=False)
        if not writer.isOpened():
            raise RuntimeError(f"this OpenCV build cannot write {codec} video to {path}")
        background = _background(camera.size, seed + k)
        hidden = occlusions.get(camera.name)
        for t in range(points.shape[0]):
            writer.write(render_frame(camera, points[t], marker_radius=marker_radius, background=background,
                                      hidden=None if hidden is None else hidden[t]))
        writer.release()
        cameras.append({"name": camera.name, "files": [path.name]})
    rig.save(folder / "calibration.toml")
    manifest = {"name": folder.name, "fps": float(fps), "calibration": "calibration.toml", "cameras": cameras}
    return write_toml(folder / "session.toml", manifest)
