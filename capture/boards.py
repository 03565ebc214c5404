"""Calibration boards (ChArUco, checkerboard) and their corner detection.

A detection is ``(ids, corners)``: ``(n,)`` integer corner ids and ``(n, 2)`` pixels; the board's
``object_points(ids)`` are the corners' ``(n, 3)`` coordinates on the board (z = 0), in metres.

Two quirks of real recordings are handled:

* ``inverted=True``: the board is printed white on black; detection runs on ``255 - image``.
* ``mirror``: a view in which the pattern reads mirrored (a mirrored video, or a board seen
  through its back) is detected on the horizontally flipped image and mapped back with
  ``x = W - 1 - x'``, so that the corners are in the raw image's pixels. ``"auto"`` tries the
  flipped image when the plain one finds nothing. (caliscope maps back with ``x = W - x'``, so its
  corners of a mirrored camera lie one pixel to the right of ours; either rig fits its own.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .files import load_manifest_file, text_stream

__all__ = ["Board", "BoardDetections", "CharucoBoard", "Checkerboard", "load_board"]


def _gray(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise ValueError(f"expected a (H, W) or (H, W, 3) image, got shape {image.shape}")
    return image


class Board:
    inverted: bool = False

    def _detect_plain(self, gray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @property
    def corners3d(self) -> np.ndarray:
        raise NotImplementedError

    def object_points(self, ids) -> np.ndarray:
        """``(n, 3)`` board coordinates (metres) of corner ids ``(n,)``."""
        return self.corners3d[np.asarray(ids, dtype=np.int64)]

    @property
    def n_corners(self) -> int:
        return len(self.corners3d)

    def adjacent_pairs(self) -> np.ndarray:
        """``(P, 2)`` id pairs of corners one square apart (for checking a reconstruction's scale)."""
        c = self.corners3d
        d = np.linalg.norm(c[:, None] - c[None], axis=-1)
        i, j = np.nonzero(np.isclose(d, self.square, rtol=1e-6))
        keep = i < j
        return np.stack([i[keep], j[keep]], axis=1)

    def detect(self, image, mirror="auto", min_corners: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Corner ids ``(n,)`` (sorted) and pixels ``(n, 2)`` in ``image``; ``n = 0`` when fewer than
        ``min_corners`` are found.

        ``mirror``: ``False``, ``True`` or ``"auto"`` (the flipped image is tried when the plain one
        yields fewer than 4 corners; see the module docstring)."""
        if mirror not in (True, False, "auto"):
            raise ValueError(f"mirror must be True, False or 'auto', got {mirror!r}")
        gray = _gray(image)
        if self.inverted:
            gray = 255 - gray
        ids, corners = (np.zeros(0, np.int64), np.zeros((0, 2))) if mirror is True else self._detect_plain(gray)
        if mirror is True or (mirror == "auto" and len(ids) < 4):
            f_ids, f_corners = self._detect_plain(np.ascontiguousarray(gray[:, ::-1]))
            if len(f_ids) > len(ids):
                f_corners[:, 0] = gray.shape[1] - 1 - f_corners[:, 0]
                ids, corners = f_ids, f_corners
        if len(ids) < min_corners:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        order = np.argsort(ids)
        return ids[order], corners[order]


@dataclass
class CharucoBoard(Board):
    """A ChArUco board: ``columns x rows`` squares of side ``square`` (m), ArUco markers of side
    ``marker`` (m) from ``dictionary``; corners are the ``(columns-1) x (rows-1)`` inner corners."""

    columns: int
    rows: int
    square: float
    marker: float
    dictionary: str = "DICT_4X4_1000"
    inverted: bool = False
    legacy: bool = False

    def __post_init__(self):
        if self.columns < 2 or self.rows < 2:
            raise ValueError(f"a ChArUco board needs >= 2 x 2 squares, got {self.columns} x {self.rows}")
        if not 0 < self.marker < self.square:
            raise ValueError(f"marker size must be in (0, square={self.square}), got {self.marker}")
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        self._board = cv2.aruco.CharucoBoard((self.columns, self.rows), self.square, self.marker, dictionary)
        self._board.setLegacyPattern(bool(self.legacy))
        self._detector = cv2.aruco.CharucoDetector(self._board)
        self._corners3d = np.asarray(self._board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def corners3d(self) -> np.ndarray:
        return self._corners3d

    @property
    def cv_board(self):
        return self._board

    def _detect_plain(self, gray):
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return ids.reshape(-1).astype(np.int64), corners.reshape(-1, 2).astype(np.float64)

    def image(self, pixels_per_square: int = 100, margin: int = 0) -> np.ndarray:
        """The board as a (printable, not inverted) grayscale image."""
        size = (self.columns * pixels_per_square + 2 * margin, self.rows * pixels_per_square + 2 * margin)
        return self._board.generateImage(size, marginSize=margin)


@dataclass
class Checkerboard(Board):
    """A plain checkerboard with ``columns x rows`` *inner* corners, squares of side ``square`` (m).

    It has no orientation marks: corner ids follow OpenCV's detection order."""

    columns: int
    rows: int
    square: float
    inverted: bool = False

    def __post_init__(self):
        if self.columns < 2 or self.rows < 2:
            raise ValueError(f"a checkerboard needs >= 2 x 2 inner corners, got {self.columns} x {self.rows}")
        grid = np.mgrid[0:self.columns, 0:self.rows].T.reshape(-1, 2) * self.square
        self._corners3d = np.hstack([grid, np.zeros((len(grid), 1))])

    @property
    def corners3d(self) -> np.ndarray:
        return self._corners3d

    def _detect_plain(self, gray):
        found, corners = cv2.findChessboardCornersSB(gray, (self.columns, self.rows),
                                                    flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return np.arange(self.n_corners), corners.reshape(-1, 2).astype(np.float64)

    def detect(self, image, mirror=False, min_corners: int = 1):
        # A mirrored checkerboard is still a checkerboard, so there is nothing to try flipped.
        return super().detect(image, mirror=False, min_corners=min_corners)


def load_board(source) -> Board:
    """A board from a dict or a TOML/JSON file.

    Accepts caliscope's ``charuco.toml`` (``columns``, ``rows``, ``dictionary``,
    ``square_size_override_cm``, ``aruco_scale``, ``inverted``, ``legacy_pattern``) and this
    package's own ``{"type": "charuco"|"checkerboard", "columns", "rows", "square" (m),
    "marker" (m), "dictionary", "inverted"}``."""
    data = load_manifest_file(source) if isinstance(source, (str, Path)) else dict(source)
    where = str(source) if isinstance(source, (str, Path)) else "board"
    if "charuco" in data and isinstance(data["charuco"], dict):
        data = data["charuco"]
    kind = str(data.get("type", "charuco")).lower()
    try:
        if "square_size_override_cm" in data:  # caliscope
            square = float(data["square_size_override_cm"]) / 100.0
        elif "square" in data:
            square = float(data["square"])
        else:
            raise ValueError("the square size is missing ('square' in metres)")
        columns, rows = int(data["columns"]), int(data["rows"])
        inverted = bool(data.get("inverted", False))
        if kind == "checkerboard":
            return Checkerboard(columns, rows, square, inverted=inverted)
        if kind != "charuco":
            raise ValueError(f"unknown board type {kind!r} (charuco or checkerboard)")
        marker = float(data["marker"]) if "marker" in data else square * float(data.get("aruco_scale", 0.75))
        return CharucoBoard(columns, rows, square, marker, dictionary=str(data.get("dictionary", "DICT_4X4_1000")),
                            inverted=inverted, legacy=bool(data.get("legacy_pattern", data.get("legacy", False))))
    except KeyError as error:
        raise ValueError(f"{where}: board description lacks {error}") from None
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


class BoardDetections:
    """Board corners per camera and frame: ``self[camera][frame] = (ids (n,), pixels (n, 2))``."""

    def __init__(self, data: dict | None = None):
        self.data: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {k: dict(v) for k, v in (data or {}).items()}

    def __getitem__(self, camera: str) -> dict:
        return self.data[camera]

    def __contains__(self, camera: str) -> bool:
        return camera in self.data

    @property
    def cameras(self) -> list[str]:
        return list(self.data)

    def add(self, camera: str, frame: int, ids, corners) -> None:
        if len(ids):
            self.data.setdefault(camera, {})[int(frame)] = (np.asarray(ids, np.int64), np.asarray(corners, float))
        else:
            self.data.setdefault(camera, {})

    def counts(self) -> dict[str, int]:
        """Number of corners detected per camera."""
        return {cam: int(sum(len(ids) for ids, _ in frames.values())) for cam, frames in self.data.items()}

    def save_csv(self, path) -> Path:
        from .files import write_csv

        rows = [(frame, cam, int(i), float(x), float(y)) for cam, frames in self.data.items()
                for frame, (ids, xy) in sorted(frames.items()) for i, (x, y) in zip(ids, xy)]
        return write_csv(path, ["frame", "camera", "corner_id", "x", "y"], rows)

    @classmethod
    def load_csv(cls, path) -> BoardDetections:
        import csv

        out: dict[str, dict[int, list]] = {}
        with text_stream(path) as stream:
            for row in csv.DictReader(stream):
                entry = out.setdefault(row["camera"], {}).setdefault(int(row["frame"]), ([], []))
                entry[0].append(int(row["corner_id"]))
                entry[1].append((float(row["x"]), float(row["y"])))
        return cls({cam: {f: (np.array(i, np.int64), np.array(p, float).reshape(-1, 2)) for f, (i, p) in fr.items()}
                    for cam, fr in out.items()})
