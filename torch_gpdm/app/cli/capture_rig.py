"""``torch-gpdm capture calibrate`` and ``torch-gpdm capture triangulate``.

``add_subcommands(capture_subparsers)`` adds both to the ``capture`` command's sub-parsers (the
``capture`` command itself lives in :mod:`.capture`). Each writes its result atomically, a JSON
report beside it (or at ``--report``), and shows a progress bar with ``--progress``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from .arguments import positive_float, positive_int
from .outputs import Output, check_outputs, not_binary_output

log = logging.getLogger("torch_gpdm.capture")


def _report_path(args, output: Path) -> Path:
    return args.report if args.report is not None else output.with_name(output.stem + ".report.json")


def cmd_calibrate(args) -> int:
    from capture.calibrate_session import calibrate_session
    from capture.files import write_json
    from capture.session import Session

    start = time.perf_counter()
    session = Session.load(args.session)
    out = args.out if args.out is not None else session.root / "calibration.toml"
    check_outputs([Output("--out", out, owned=not_binary_output, kind="a text file"),
                   Output("--dlt", args.dlt, owned=not_binary_output, kind="a text file"),
                   Output("--corners", args.corners, owned=not_binary_output, kind="a text file"),
                   Output("--report", _report_path(args, Path(out)), owned=not_binary_output, kind="a text file")],
                  # the session's own calibration is the one output it may replace: that is calibrate's job
                  [f for f in session.input_files() if f != session.calibration] + [args.board, args.intrinsics])
    try:
        calibration, detections, report = calibrate_session(
            session, board=args.board, intrinsics=args.intrinsics, calibrate_intrinsics_too=args.recalibrate,
            step=args.every, progress=args.progress, reference=args.reference)
    finally:
        session.close()
    rig = calibration.rig
    if args.world == "board":
        rig = calibration.rig_in_board_frame()
    rig.save(out, layout=args.layout)
    if args.dlt is not None:
        # DLT coefficients are normalised by P[2, 3]: the origin must not be a camera centre.
        (rig if args.world == "board" else calibration.rig_in_board_frame()).save_dlt(args.dlt, origin=args.dlt_origin)
    if args.corners is not None:
        detections.save_csv(args.corners)
    report.update(session=str(args.session), output=str(out), seconds=time.perf_counter() - start)
    report_path = _report_path(args, Path(out))
    write_json(report_path, report)
    check = report["board_check"]
    print(f"calibrated {len(calibration.rig)} cameras from {sum(report['corners'].values())} board corners: "
          f"bundle adjustment median {report['bundle_adjustment']['median_px']:.3f} px, triangulated corners "
          f"median {check['reprojection_median_px']:.3f} px, square {100 * check['square_median']:.3f} cm "
          f"({check['square_error_pct']:+.2f} %); wrote {out} and {report_path}")
    return 0


def _detections(args, session):
    import numpy as np

    from capture.detect import DetectionTable, MarkerDetector, median_background

    path = args.detections if args.detections is not None else session.root / "detections.csv"
    if path.is_file():
        return DetectionTable.load_csv(path)
    if args.detections is not None:
        raise FileNotFoundError(f"no such detection table: {path}")
    log.info("no detections.csv in %s: detecting markers now (as 'capture detect' does)", session.root)
    detectors = {}
    for spec in session.cameras:
        source = session.sources[spec.name]
        # the median of frames spread over the video: the static scene without the moving markers
        picks = np.unique(np.linspace(0, len(source) - 1, min(25, len(source))).round().astype(int))
        detectors[spec.name] = MarkerDetector(sigma=args.sigma, background=median_background(
            source.read(int(k)) for k in picks))
    table = DetectionTable(session.names)
    iterator = session.frame_sets()
    if args.progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, total=len(session), desc="detecting", unit="frame set")
    for index, images in iterator:
        for name, image in images.items():
            table.add(name, index, detectors[name].detect(image))
    return table


def cmd_triangulate(args) -> int:
    from capture.cameras import CameraRig
    from capture.files import write_json
    from capture.markers3d import reconstruct_markers, triangulate_labels
    from capture.session import Session

    start = time.perf_counter()
    session = Session.load(args.session)
    text = args.out.suffix.lower() not in (".npz", ".c3d")
    check_outputs([Output("--out", args.out, owned=not_binary_output if text else None, kind="a text file"),
                   Output("--npz", args.npz), Output("--report", _report_path(args, args.out),
                                                      owned=not_binary_output, kind="a text file")],
                  session.input_files() + [args.calibration, args.labels, args.detections,
                                           session.root / "detections.csv"])
    try:
        calibration = args.calibration or session.calibration
        if calibration is None:
            raise ValueError(f"session {args.session} names no calibration; run 'capture calibrate' or give "
                             "--calibration")
        rig = CameraRig.load(calibration)
        missing = [n for n in session.names if n not in rig.names]
        if missing:
            raise ValueError(f"{calibration} has no camera {', '.join(missing)} of session {session.name} (it has "
                             f"{', '.join(rig.names)}); calibrate the session's cameras together")
        rig = rig.subset(session.names)
        if args.labels is not None:
            subframes = {spec.name: spec.subframe for spec in session.cameras}
            result, report = triangulate_labels(rig, args.labels, threshold=args.threshold,
                                                frame_rate=session.fps, subframes=subframes)
        else:
            table = _detections(args, session)
            result, report = reconstruct_markers(rig, table, epipolar_px=args.epipolar_px,
                                                 reprojection_px=args.threshold, max_step=args.max_step,
                                                 frame_rate=session.fps,
                                                 subframes={spec.name: spec.subframe for spec in session.cameras},
                                                 progress=args.progress)
    finally:
        session.close()
    if args.out.suffix.lower() == ".c3d":
        # a calibration from a board is in the board's unit, metres; C3D states it
        result.unit = result.unit or "m"
        result.save_c3d(args.out, frame_rate=result.frame_rate or session.fps)
    elif args.out.suffix.lower() == ".npz":
        result.save_npz(args.out)
    else:
        result.save_csv(args.out)
    if args.npz is not None:
        result.save_npz(args.npz)
    report.update(session=str(args.session), calibration=str(calibration), output=str(args.out),
                  seconds=time.perf_counter() - start)
    report_path = _report_path(args, args.out)
    write_json(report_path, report)
    print(f"triangulated {len(result.names)} markers over {result.n_frames} frames ({report['route']}); "
          f"wrote {args.out} and {report_path}")
    return 0


def add_subcommands(capture_subparsers) -> None:
    """Add ``calibrate`` and ``triangulate`` to the ``capture`` command's sub-parsers."""
    cal = capture_subparsers.add_parser(
        "calibrate", help="calibrate the rig from board views (intrinsics, extrinsics by bundle adjustment)")
    cal.add_argument("session", type=Path, help="session folder or manifest")
    cal.add_argument("--board", type=Path, help="board file (default: the session's board)")
    cal.add_argument("--intrinsics", type=Path,
                     help="rig TOML with the cameras' intrinsics (default: the session's calibration file)")
    cal.add_argument("--recalibrate", action="store_true", help="calibrate the intrinsics from the board too")
    cal.add_argument("--reference", help="camera whose frame becomes the world (default: best connected)")
    cal.add_argument("--every", type=positive_int, default=1, help="use every n-th frame set (default 1)")
    cal.add_argument("--out", type=Path, help="rig TOML to write (default SESSION/calibration.toml)")
    cal.add_argument("--world", choices=("camera", "board"), default="camera",
                     help="world frame: the reference camera's, or the board's in its best-seen frame")
    cal.add_argument("--layout", choices=("aniposelib", "caliscope"), default="aniposelib",
                     help="TOML layout (default aniposelib)")
    cal.add_argument("--dlt", type=Path, help="also write 11 DLT coefficients per camera (DLTdv / Argus)")
    cal.add_argument("--dlt-origin", choices=("top-left", "bottom-left"), default="bottom-left",
                     help="image origin of the DLT coefficients (DLTdv and Argus: bottom-left)")
    cal.add_argument("--corners", type=Path, help="also write the detected board corners as CSV")
    cal.add_argument("--report", type=Path, help="JSON report (default beside --out)")
    cal.add_argument("--progress", action="store_true", help="show a progress bar")
    cal.set_defaults(run=cmd_calibrate)

    tri = capture_subparsers.add_parser(
        "triangulate", help="3-D marker trajectories from detections (or hand labels) and a calibration")
    tri.add_argument("session", type=Path, help="session folder or manifest")
    tri.add_argument("--out", type=Path, required=True, help="markers to write: CSV (AEML layout), .npz or .c3d")
    tri.add_argument("--calibration", type=Path, help="rig TOML (default: the session's calibration)")
    tri.add_argument("--detections", type=Path,
                     help="detection table CSV from 'capture detect' (default SESSION/detections.csv, "
                          "else markers are detected now)")
    tri.add_argument("--labels", type=Path, help="hand-labelled correspondences (frame,camera,marker,x,y); "
                                                 "skips automatic matching")
    tri.add_argument("--threshold", type=positive_float, default=3.0,
                     help="largest reprojection error kept, px (default 3)")
    tri.add_argument("--epipolar-px", type=positive_float, default=3.0, help="largest epipolar distance of a match, px")
    tri.add_argument("--max-step", type=positive_float,
                     help="largest move of a marker between frames, calibration units (default: from the "
                          "points' frame-to-frame nearest-neighbour distances)")
    tri.add_argument("--sigma", type=positive_float, default=2.0, help="marker detector scale when detecting now, px")
    tri.add_argument("--npz", type=Path, help="also write the trajectories (with errors) as NPZ")
    tri.add_argument("--report", type=Path, help="JSON report (default beside --out)")
    tri.add_argument("--progress", action="store_true", help="show a progress bar")
    tri.set_defaults(run=cmd_triangulate)


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser with just these subcommands (for tests and ``python -m``)."""
    parser = argparse.ArgumentParser(prog="torch-gpdm capture")
    add_subcommands(parser.add_subparsers(dest="capture_command", required=True))
    return parser
