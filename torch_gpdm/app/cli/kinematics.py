"""``torch-gpdm kinematics fit|skeleton``: joint angles from a marker file, and skeleton files.

``fit`` reads a marker file (an AEML-style CSV, NPZ, or C3D with its units), pairs markers with
the points of a skeleton (built-in or a TOML / JSON / DH-CSV file), calibrates it on the recording
and writes the joint-angle trajectory (CSV) and a JSON report with residuals in the data's units.
``skeleton`` writes a built-in skeleton as TOML, JSON or URDF, as a starting point for one's own.
"""

from __future__ import annotations

import logging
from pathlib import Path

from .arguments import frame_range, nonnegative_float
from .outputs import Output, check_outputs, not_binary_output

log = logging.getLogger("torch_gpdm.cli.kinematics")


def cmd_fit(args) -> int:
    from capture.files import read_markers
    from kinematics import resolve_skeleton, save_skeleton
    from kinematics.markers import load_marker_map
    from kinematics.trial import fit_trial
    from torch_gpdm.files import write_json

    skeleton_file = Path(args.skeleton) if Path(args.skeleton).suffix else None
    check_outputs([Output("--out", args.out, owned=not_binary_output, kind="a text file"),
                   Output("--report", args.report, owned=not_binary_output, kind="a text file"),
                   Output("--residuals", args.residuals, owned=not_binary_output, kind="a text file"),
                   Output("--save-skeleton", args.save_skeleton, owned=not_binary_output, kind="a text file")],
                  [args.markers_csv, skeleton_file, args.mapping])
    tree = resolve_skeleton(args.skeleton)
    trajectory = read_markers(args.markers_csv)  # CSV, NPZ or C3D
    if args.frames is not None:
        trajectory = trajectory.rows(*args.frames)
        if trajectory.n_frames == 0:
            raise ValueError(f"--frames {args.frames[0]}:{args.frames[1]} selects no frames")
    mapping = load_marker_map(args.mapping) if args.mapping else None
    result = fit_trial(tree, trajectory, markers=args.markers, mapping=mapping, calibration=args.calibration,
                       smoothness=args.smoothness, progress=args.progress)
    report = result.report()
    report["source"] = str(args.markers_csv)
    report["units"] = args.units or trajectory.unit or report["units"] or "the marker file's unit"
    report["joints_csv"] = str(args.out)
    revolute = [bool(result.tree.is_revolute[result.tree.frame_index(j)]) for j in result.tree.joint_names]
    result.fit.write_csv(args.out, degrees=args.degrees, revolute=revolute)
    report["angle_unit"] = "deg" if args.degrees else "rad"
    if args.residuals:
        result.fit.write_residuals_csv(args.residuals)
        report["residuals_csv"] = str(args.residuals)
    if args.save_skeleton:
        save_skeleton(result.tree, args.save_skeleton)
        report["skeleton_file"] = str(args.save_skeleton)
    if args.report:
        write_json(args.report, report)
    log.info("%d frames, median residual %.4g, p95 %.4g %s, %.2f s", report["frames"], report["median_residual"],
             report["p95_residual"], report["units"] or "", report["seconds"])
    return 0


def cmd_skeleton(args) -> int:
    from kinematics import builtin_skeleton, save_skeleton, to_urdf
    from torch_gpdm.files import atomic_write

    check_outputs([Output("--out", args.out, owned=not_binary_output, kind="a text file")], [])
    tree = builtin_skeleton(args.name)
    if args.out.suffix.lower() == ".urdf":
        text = to_urdf(tree)
        atomic_write(args.out, lambda stream: stream.write(text), binary=False)
    else:
        save_skeleton(tree, args.out)
    return 0


def register(commands) -> None:
    """Add ``kinematics`` (with ``fit`` and ``skeleton``) to the ``torch-gpdm`` subcommands."""
    parser = commands.add_parser("kinematics", help="DH skeletons: fit joint angles to 3-D markers")
    sub = parser.add_subparsers(dest="kinematics_command", required=True)

    fit = sub.add_parser("fit", help="joint angles from a marker CSV (<marker>_X,_Y,_Z columns, NaN gaps)")
    fit.add_argument("markers_csv", type=Path, metavar="MARKERS",
                     help="marker file: .csv (AEML layout), .npz or .c3d")
    fit.add_argument("--skeleton", default="bat", help="built-in name (bat, bat-right, bat-wing-R, bat-wing-L) "
                     "or a .toml/.json/.csv skeleton file (default bat)")
    fit.add_argument("--out", type=Path, required=True, help="joint-angle CSV to write")
    fit.add_argument("--report", type=Path, help="JSON report to write (frames, markers_used, residuals, seconds)")
    fit.add_argument("--residuals", type=Path, help="CSV of per-frame, per-marker residuals to write")
    fit.add_argument("--markers", nargs="+", help="markers to use (default: all that map to the skeleton)")
    fit.add_argument("--mapping", type=Path, help="JSON/TOML marker -> skeleton point map (default: AEML bat names)")
    fit.add_argument("--calibration", choices=("none", "lengths", "constants"), default="constants",
                     help="calibrate segment lengths, or lengths then twists and marker offsets (default)")
    fit.add_argument("--smoothness", type=nonnegative_float, default=0.0, help="weight of the temporal smoothness pass")
    fit.add_argument("--frames", type=frame_range, help="frame range START:STOP (0-based rows)")
    fit.add_argument("--degrees", action="store_true", help="write revolute joints in degrees")
    fit.add_argument("--units", help="the marker file's length unit, for the report (e.g. cm; a CSV does not say, "
                     "a C3D does)")
    fit.add_argument("--save-skeleton", type=Path, help="write the calibrated skeleton (.toml or .json)")
    fit.add_argument("--progress", action="store_true", help="show a progress bar")
    fit.set_defaults(run=cmd_fit)

    skel = sub.add_parser("skeleton", help="write a built-in skeleton as TOML, JSON or URDF")
    skel.add_argument("name", help="bat, bat-right, bat-wing-R or bat-wing-L")
    skel.add_argument("--out", type=Path, required=True, help=".toml, .json or .urdf file")
    skel.set_defaults(run=cmd_skeleton)
