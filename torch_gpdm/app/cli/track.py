"""``torch-gpdm track``: a marker file tracked, labelled and gap-filled with a GPDM prior.

Writes into ``--out DIR``: ``markers.csv`` (the tracked markers, in the input's layout; a C3D
input gives ``markers.c3d``, with its rate and unit),
``flags.csv`` (per frame and marker: observed / filled / relabelled / missing), ``report.json``
and ``fig_tracked_markers.png``. Every file is written atomically, and none may be one of the
inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .arguments import frame_range, positive_float, positive_int
from .outputs import Output, RunLock, check_outputs

#: what ``--out DIR`` receives (``markers.c3d`` instead of ``markers.csv`` for a C3D input)
OUTPUTS = ("markers.csv", "flags.csv", "report.json", "fig_tracked_markers.png")


def _markers_output(source: Path) -> str:
    """The tracked markers' file name: in the input's format (C3D stays C3D, the rest CSV)."""
    return "markers.c3d" if source.suffix.lower() == ".c3d" else "markers.csv"


def cmd_track(args) -> int:
    source, prior, out = Path(args.markers), Path(args.prior), Path(args.out)
    inputs = [source, prior] + ([Path(args.skeleton)] if Path(args.skeleton).suffix else [])
    check_outputs([Output("--out", out, names=OUTPUTS + ("markers.c3d",))], inputs)
    with RunLock(out):
        return _track(args, source, prior, out)


def _track(args, source: Path, prior: Path, out: Path) -> int:
    from capture.files import MarkerTrajectories, read_markers, write_csv, write_json, write_markers
    from kinematics import resolve_skeleton
    from torch_gpdm import __version__
    from torch_gpdm.plotting import plot_tracked_markers

    from ..marker_tracking import FLAGS, track_marker_trajectories
    from ..measurement import load_prior

    tree = resolve_skeleton(args.skeleton)
    model = load_prior(prior, tree)
    markers = read_markers(source)  # CSV, NPZ or C3D
    if args.frames:
        markers = markers.rows(*args.frames)
    if args.every > 1:
        markers = markers.rows(None, None, args.every)
    tracked = track_marker_trajectories(markers, model, tree, unlabeled=args.unlabeled,
                                        marker_noise=args.marker_noise, progress=args.progress)
    out.mkdir(parents=True, exist_ok=True)
    frames = markers.frames if markers.frames is not None else np.arange(len(tracked.points))
    output = _markers_output(source)
    rate = None if markers.frame_rate is None else markers.frame_rate / args.every
    write_markers(out / output, MarkerTrajectories(tracked.names, tracked.points, frames, rate, source=str(source),
                                                   unit=markers.unit))
    write_csv(out / "flags.csv", ["frame"] + tracked.names,
              ([int(f)] + [FLAGS[c] for c in row] for f, row in zip(frames, tracked.flags)))
    plot_tracked_markers(tracked.names, tracked.points, tracked.flags, time=frames,
                         path=out / "fig_tracked_markers.png")
    report = {"markers_file": str(source), "prior": str(prior), "skeleton": args.skeleton,
              "every": args.every, "frame_range": [int(frames[0]), int(frames[-1])] if len(frames) else [],
              "marker_noise": args.marker_noise, "markers_output": output, "torch_gpdm_version": __version__,
              **tracked.summary}
    write_json(out / "report.json", report)
    counts = tracked.summary["values"]
    print(f"track {source}: {len(frames)} frames, {tracked.summary['markers']} markers: "
          + ", ".join(f"{v} {k}" for k, v in counts.items()) + f"; wrote {out}")
    return 0


def register(commands) -> None:
    parser = commands.add_parser("track", help="track, label and gap-fill a marker file with a GPDM prior",
                                 description=__doc__.splitlines()[0])
    parser.add_argument("markers", help="marker file: CSV (AEML layout, or what the capture stage writes), NPZ "
                        "or C3D")
    parser.add_argument("--prior", required=True, help="GPDM checkpoint whose channels are joints of the skeleton")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--skeleton", default="bat", help="built-in skeleton or skeleton file (e.g. a pipeline "
                        "run's skeleton.json, calibrated to the flight); default: bat")
    parser.add_argument("--unlabeled", action="store_true", help="ignore the marker names: label every frame's "
                        "points with the prior")
    parser.add_argument("--frames", type=frame_range, help="marker rows START:STOP (0-based)")
    parser.add_argument("--every", type=positive_int, default=1, help="track every n-th frame (the prior's rate)")
    parser.add_argument("--marker-noise", type=positive_float, default=0.3, help="marker noise sd (skeleton "
                        "units, cm for the bat); default 0.3")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.set_defaults(run=cmd_track)
