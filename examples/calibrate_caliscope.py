"""Calibrate a real 4-camera rig from a ChArUco recording and check it, then triangulate markers on a
synthetic rig end to end.

Part 1 uses caliscope's test session (``../shared/data/caliscope_4cam_charuco``: an inverted board,
one mirrored camera): board corners in every frame set, the cameras' extrinsics by bundle
adjustment with caliscope's intrinsics, the corners triangulated with the new rig (reprojection
error, square size), and the poses compared with caliscope's own ``camera_array.toml``.

Part 2 renders lossless videos of six markers on known paths through four known cameras (with
occlusions and merged blobs), detects, matches, links and triangulates them, and states the 3-D error.

Runs in seconds; with CI set it uses every fourth frame set and fewer synthetic frames.
"""

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from capture.boards import load_board
from capture.calibrate import compare_rigs
from capture.calibrate_session import calibrate_session
from capture.cameras import CameraRig
from capture.detect import DetectionTable, MarkerDetector
from capture.markers3d import reconstruct_markers
from capture.session import Session
from capture.synthetic_rig import flapping_markers, ring_rig, write_session

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "caliscope_4cam_charuco"


def calibrate_real(out: Path, step: int) -> None:
    session = Session.load(DATA)  # cam_0..3.mp4, camera_array.toml (intrinsics), charuco.toml
    calibration, detections, report = calibrate_session(session, board=load_board(DATA / "charuco.toml"), step=step)
    session.close()
    calibration.rig.save(out / "calibration.toml")
    detections.save_csv(out / "board_corners.csv")
    calibration.rig_in_board_frame().save_dlt(out / "dlt_coefficients.csv", origin="bottom-left")
    check = report["board_check"]
    comparison = compare_rigs(calibration.rig, CameraRig.load(DATA / "camera_array.toml"))
    print(f"corners per camera: {report['corners']}")
    print(f"bundle adjustment: median reprojection {report['bundle_adjustment']['median_px']:.3f} px")
    print(f"triangulated corners: median reprojection {check['reprojection_median_px']:.3f} px, "
          f"square {100 * check['square_median']:.3f} cm ({check['square_error_pct']:+.2f} % of 5.4 cm)")
    print(f"against caliscope (after a similarity alignment, scale {comparison['scale']:.4f}):")
    for name, c in comparison["cameras"].items():
        print(f"  {name}: rotation {c['rotation_deg']:.3f} deg, centre {1000 * c['center_m']:.2f} mm")


def triangulate_synthetic(out: Path, frames: int) -> None:
    rig = ring_rig(4)
    truth = flapping_markers(frames, 6, rig=rig)
    hidden = np.zeros((frames, 6), bool)
    hidden[frames // 5: frames // 2, 3] = True  # marker 3 hidden from one camera for a while
    manifest = write_session(out / "synthetic", rig, truth, occlusions={rig[2].name: hidden})
    session = Session.load(manifest)
    detector, table = MarkerDetector(sigma=2.0), DetectionTable(session.names)
    for index, images in session.frame_sets():
        for name, image in images.items():
            table.add(name, index, detector.detect(image))
    session.close()
    result, report = reconstruct_markers(CameraRig.load(manifest.parent / "calibration.toml"), table)
    result.save_csv(out / "markers.csv")
    errors = np.concatenate([np.linalg.norm(result.points - truth[:, m:m + 1], axis=-1).min(axis=1)
                             for m in range(truth.shape[1])])
    errors = errors[np.isfinite(errors)]
    print(f"synthetic rig: {len(result.names)} tracks for 6 markers over {frames} frames; 3-D error "
          f"RMS {1000 * np.sqrt(np.mean(errors ** 2)):.2f} mm, max {1000 * errors.max():.2f} mm "
          f"(markers 8 mm, cameras 2 m away); {report['ambiguous_points']} ambiguous matches")


def main() -> None:
    quick = bool(os.environ.get("CI"))
    out = Path(tempfile.mkdtemp(prefix="calibrate_caliscope_"))
    if (DATA / "cam_0.mp4").is_file():
        calibrate_real(out, step=4 if quick else 1)
    else:
        print(f"real data not found at {DATA}; skipping the caliscope part", file=sys.stderr)
    triangulate_synthetic(out, frames=40 if quick else 120)
    print(f"wrote {out}/")


if __name__ == "__main__":
    main()
