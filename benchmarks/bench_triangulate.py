"""Calibration and triangulation: speed, and accuracy against known truth.

JSON lines:
* ``triangulate``: N-view DLT of many points (plain, and with leave-one-out outlier rejection);
* ``match_frame``: automatic cross-view matching of one frame of unlabelled detections;
* ``bundle_adjustment``: extrinsics of the real 4-camera caliscope recording (needs ../shared/data);
* ``synthetic_rig``: render -> detect -> match -> link -> triangulate, 3-D error against the truth.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from capture.correspond import match_frame
from capture.synthetic_rig import flapping_markers, ring_rig, write_session
from capture.triangulate import triangulate

from _common import SHARED_DATA, best_of, emit


def bench_triangulate(cameras: int, points: int, repeats: int) -> None:
    rng = np.random.default_rng(0)
    rig = ring_rig(cameras)
    X = rng.uniform(-0.3, 0.3, (points, 3))
    pixels = rig.project(X) + rng.normal(0, 0.3, (cameras, points, 2))
    pixels[rng.random((cameras, points)) < 0.2] = np.nan  # occluded views
    wrong = rng.random((cameras, points)) < 0.02
    pixels[wrong] += 30.0  # wrong detections
    plain = best_of(lambda: triangulate(rig, pixels), repeats=repeats, warmup=1)
    robust = best_of(lambda: triangulate(rig, pixels, threshold=3.0), repeats=repeats, warmup=1)
    result = triangulate(rig, pixels, threshold=3.0)
    error = np.linalg.norm(result.points - X, axis=1)
    emit("triangulate", cameras=cameras, points=points, seconds=plain, seconds_with_rejection=robust,
         points_per_second=points / plain, median_error_mm=float(1000 * np.nanmedian(error)),
         p99_error_mm=float(1000 * np.nanpercentile(error, 99)))


def bench_match(cameras: int, markers: int, repeats: int) -> None:
    rng = np.random.default_rng(1)
    rig = ring_rig(cameras)
    X = rng.uniform(-0.3, 0.3, (markers, 3))
    views = [c.project(X)[rng.permutation(markers)] + rng.normal(0, 0.2, (markers, 2)) for c in rig]
    seconds = best_of(lambda: match_frame(rig, views), repeats=repeats, warmup=1)
    found = match_frame(rig, views)
    emit("match_frame", cameras=cameras, markers=markers, seconds_per_frame=seconds, points_found=len(found))


def bench_bundle_adjustment() -> None:
    folder = SHARED_DATA / "caliscope_4cam_charuco"
    if not (folder / "cam_0.mp4").is_file():
        emit("bundle_adjustment", skipped=f"no data at {folder}")
        return
    from capture.boards import load_board
    from capture.calibrate import calibrate_extrinsics, compare_rigs
    from capture.calibrate_session import board_check, detect_board_corners
    from capture.cameras import CameraRig
    from capture.session import Session

    board = load_board(folder / "charuco.toml")
    reference = CameraRig.load(folder / "camera_array.toml")
    session = Session.load(folder)
    start = time.perf_counter()
    detections = detect_board_corners(session, board)
    detect_seconds = time.perf_counter() - start
    session.close()
    start = time.perf_counter()
    calibration = calibrate_extrinsics(reference, detections, board)
    ba_seconds = time.perf_counter() - start
    check = board_check(calibration.rig, detections, board, threshold=10.0)
    comparison = compare_rigs(calibration.rig, reference)
    emit("bundle_adjustment", frames=48, cameras=4, corners=detections.counts(), detect_seconds=detect_seconds,
         seconds=ba_seconds, median_px=calibration.report["median_px"],
         triangulated_median_px=check["reprojection_median_px"], square_cm=100 * check["square_median"],
         square_error_pct=check["square_error_pct"], scale_vs_caliscope=comparison["scale"],
         rotation_deg_vs_caliscope={k: v["rotation_deg"] for k, v in comparison["cameras"].items()},
         center_mm_vs_caliscope={k: 1000 * v["center_m"] for k, v in comparison["cameras"].items()})


def bench_synthetic_rig(frames: int) -> None:
    from capture.cameras import CameraRig
    from capture.detect import DetectionTable, MarkerDetector
    from capture.markers3d import reconstruct_markers
    from capture.session import Session

    rig = ring_rig(4)
    truth = flapping_markers(frames, 6, rig=rig)
    hidden = np.zeros((frames, 6), bool)
    hidden[frames // 5: frames // 2, 3] = True
    with tempfile.TemporaryDirectory() as folder:
        manifest = write_session(Path(folder), rig, truth, occlusions={rig[2].name: hidden})
        session = Session.load(manifest)
        detector = MarkerDetector(sigma=2.0)
        table = DetectionTable(session.names)
        start = time.perf_counter()
        for index, images in session.frame_sets():
            for name, image in images.items():
                table.add(name, index, detector.detect(image))
        detect_seconds = time.perf_counter() - start
        session.close()
        start = time.perf_counter()
        result, report = reconstruct_markers(CameraRig.load(manifest.parent / "calibration.toml"), table)
        seconds = time.perf_counter() - start
    errors = []
    for m in range(truth.shape[1]):
        d = np.linalg.norm(result.points - truth[:, m:m + 1], axis=-1)
        errors.append(d[:, int(np.nanargmin(np.nanmean(d, axis=0)))])
    errors = np.concatenate(errors)
    coverage = float(np.isfinite(errors).mean())
    errors = errors[np.isfinite(errors)]
    emit("synthetic_rig", frames=frames, cameras=4, markers=6, tracks=len(result.names), coverage=coverage,
         rms_error_mm=float(1000 * np.sqrt(np.mean(errors ** 2))), max_error_mm=float(1000 * errors.max()),
         detect_seconds=detect_seconds, reconstruct_seconds=seconds,
         ambiguous_points=report["ambiguous_points"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    args = parser.parse_args()
    for cameras, points in ((4, 10_000), (21, 10_000)) if not args.quick else ((4, 1000),):
        bench_triangulate(cameras, points, args.repeats)
    for cameras, markers in ((4, 6), (8, 20), (21, 30)) if not args.quick else ((4, 6),):
        bench_match(cameras, markers, args.repeats)
    bench_bundle_adjustment()
    bench_synthetic_rig(48 if args.quick else 120)


if __name__ == "__main__":
    main()
