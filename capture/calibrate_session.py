"""Calibrating a recording session: board corners in every camera, intrinsics, extrinsics, checks.

``detect_board_corners`` runs the board detector over a session's synchronized frame sets (each
camera with its manifest ``mirror`` setting); ``calibrate_session`` takes the intrinsics from a rig
file when there is one (else calibrates them per camera), then the extrinsics by bundle adjustment
(``calibrate.calibrate_extrinsics``), and checks the result by triangulating the board's corners
with the new rig (``board_check``: reprojection errors and the recovered square size).
"""

from __future__ import annotations

import logging

import numpy as np

from .boards import Board, BoardDetections, load_board
from .calibrate import ExtrinsicCalibration, calibrate_extrinsics, calibrate_intrinsics
from .cameras import CameraRig
from .errors import CalibrationError
from .triangulate import triangulate

log = logging.getLogger(__name__)

__all__ = ["board_check", "calibrate_session", "detect_board_corners"]


def detect_board_corners(session, board: Board, *, start: int | None = None, stop: int | None = None,
                         step: int = 1, progress: bool = False) -> BoardDetections:
    """Board corners in every camera of ``session`` for session frames ``start:stop:step``."""
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    detections = BoardDetections({name: {} for name in session.names})
    span = session.frame_range
    first = span.start if start is None else max(start, span.start)
    last = span.stop if stop is None else min(stop, span.stop)
    iterator = session.frame_sets(first, last, step)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, total=len(range(first, last, step)), desc="board corners", unit="frame set")
    for index, images in iterator:
        for name, image in images.items():
            ids, corners = board.detect(image, mirror=session.camera(name).mirror)
            detections.add(name, index, ids, corners)
    log.info("board corners per camera: %s", detections.counts())
    return detections


def board_check(rig: CameraRig, detections: BoardDetections, board: Board, *,
                threshold: float | None = None) -> dict:
    """Triangulate every board corner seen by >= 2 cameras with ``rig`` and report the reprojection
    errors (px) and the distances between corners one square apart (the recovered square size).

    This uses no board pose: the square size comes from the rig's geometry alone."""
    frames = sorted(set().union(*(detections[n].keys() for n in rig.names if n in detections)))
    C, N = len(rig), board.n_corners
    pixels = np.full((C, len(frames), N, 2), np.nan)
    for c, name in enumerate(rig.names):
        for t, frame in enumerate(frames):
            if name in detections and frame in detections[name]:
                ids, xy = detections[name][frame]
                pixels[c, t, ids] = xy
    result = triangulate(rig, pixels, threshold=threshold)
    errors = result.used_errors()
    pairs = board.adjacent_pairs()
    a, b = result.points[:, pairs[:, 0]], result.points[:, pairs[:, 1]]
    spacing = np.linalg.norm(a - b, axis=-1)
    spacing = spacing[np.isfinite(spacing)]
    if errors.size == 0 or spacing.size == 0:
        raise CalibrationError("no board corner was seen by two cameras at once; nothing to check")
    return {"corners_triangulated": int(np.isfinite(result.points).all(-1).sum()),
            "reprojection_median_px": float(np.median(errors)), "reprojection_p95_px": float(np.percentile(errors, 95)),
            "square_median": float(np.median(spacing)), "square_nominal": float(board.square),
            "square_error_pct": float(100 * (np.median(spacing) / board.square - 1)),
            "square_pairs": int(spacing.size),
            "per_camera_median_px": {n: float(np.median(result.errors[c][result.used[c]]))
                                     if result.used[c].any() else None for c, n in enumerate(rig.names)}}


def calibrate_session(session, *, board=None, intrinsics=None, calibrate_intrinsics_too: bool = False,
                      detections: BoardDetections | None = None, step: int = 1, progress: bool = False,
                      **options) -> tuple[ExtrinsicCalibration, BoardDetections, dict]:
    """Calibrate the rig of ``session``.

    Args:
        session: a ``capture.session.Session``.
        board: a board, a board file, or ``None`` for the session's.
        intrinsics: a ``CameraRig``, a rig file, or ``None`` for the session's calibration file; when
            there is none (or ``calibrate_intrinsics_too``), intrinsics are calibrated from the board.
        detections: board detections already made (skips detection).
        step: use every ``step``-th frame set.
        options: passed to ``calibrate_extrinsics``.
    Returns:
        ``(calibration, detections, report)``; the report holds the corner counts, the bundle
        adjustment's statistics and ``board_check``.
    """
    if not isinstance(board, Board):
        board = load_board(board if board is not None else _need(session.board, "board"))
    if detections is None:
        detections = detect_board_corners(session, board, step=step, progress=progress)
    source = intrinsics if intrinsics is not None else session.calibration
    rig = source if isinstance(source, CameraRig) or source is None else CameraRig.load(source)
    report: dict = {"corners": detections.counts()}
    if rig is not None:
        missing = [n for n in session.names if n not in rig.names]
        if missing:
            raise CalibrationError(f"the intrinsics file has no camera(s) {missing}; it has {rig.names}")
        rig = rig.subset(session.names)
    if rig is None or calibrate_intrinsics_too:
        sizes = {name: session.sources[name].size for name in session.names}
        cameras, rms = [], {}
        for name in session.names:
            camera, rms[name] = calibrate_intrinsics(detections[name], board, sizes[name], name=name)
            cameras.append(camera)
        rig = CameraRig(cameras)
        report["intrinsics_rms_px"] = rms
    calibration = calibrate_extrinsics(rig, detections, board, **options)
    report["bundle_adjustment"] = calibration.report
    report["board_check"] = board_check(calibration.rig, detections, board, threshold=10.0)
    return calibration, detections, report


def _need(value, what: str):
    if value is None:
        raise ValueError(f"the session names no {what}; give one (e.g. --{what} charuco.toml)")
    return value
