"""``torch-gpdm track``: a marker file tracked, labelled and gap-filled with a GPDM prior;
``torch-gpdm body-prior``: the body-frame prior that carries over to flights it has not seen,
trained on named marker files.

The prior decides the method: a body-frame prior (``body-prior``'s checkpoint, its metadata names
its torso and limb markers) labels and fills by :mod:`torch_gpdm.app.body_tracking`; a prior on
the skeleton's joints (``fit`` or the pipeline's ``model.pt``) tracks by
:mod:`torch_gpdm.app.marker_tracking`.

``track`` writes into ``--out DIR``: ``markers.csv`` (the tracked markers, in the input's layout; a C3D
input gives ``markers.c3d``, with its rate and unit),
``flags.csv`` (per frame and marker: observed / filled / relabelled / missing), ``report.json``
and ``fig_tracked_markers.png``. Every file is written atomically, and none may be one of the
inputs.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .arguments import balance, frame_range, positive_float, positive_int
from .outputs import Output, RunLock, check_outputs, is_checkpoint_file, not_binary_output

log = logging.getLogger("torch_gpdm.cli.track")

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
    from torch_gpdm.model import GPDM
    from torch_gpdm.plotting import plot_tracked_markers

    from ..body_prior import body_frame_metadata
    from ..body_tracking import track_body_frame
    from ..marker_tracking import FLAGS, track_marker_trajectories
    from ..measurement import check_prior

    checkpoint = GPDM.load(prior)
    body = body_frame_metadata(checkpoint)
    if body is None:  # a prior on the skeleton's joints: checked against it before the markers are read
        tree = resolve_skeleton(args.skeleton)
        model = check_prior(checkpoint, tree, prior)
    markers = read_markers(source)  # CSV, NPZ or C3D
    if args.frames:
        markers = markers.rows(*args.frames)
    if args.every > 1:
        markers = markers.rows(None, None, args.every)
    if body is not None:
        if body.get("unit") and markers.unit and body["unit"] != markers.unit:
            raise ValueError(f"{source} is in {markers.unit}, the prior {prior} in {body['unit']}: convert the "
                             "markers to the prior's unit")
        if body.get("step") and int(body["step"]) != args.every:
            log.warning("the prior was trained at every %d-th frame of its training files and %s is tracked at every "
                        "%d-th: its dynamics expect the trained rate (if the file is not already at that rate, pass "
                        "--every %d for a file at the training files' rate)", int(body["step"]), source, args.every,
                        int(body["step"]))
        tracked = track_body_frame(markers, checkpoint, unlabeled=args.unlabeled, gate=args.gate)
    else:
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
              "marker_noise": args.marker_noise if body is None else None, "markers_output": output,
              "torch_gpdm_version": __version__,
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
    parser.add_argument("--prior", required=True, help="GPDM checkpoint: a body-frame prior ('body-prior') or a "
                        "prior whose channels are joints of the skeleton ('fit', the pipeline's model.pt)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--skeleton", default="bat", help="built-in skeleton or skeleton file (e.g. a pipeline "
                        "run's skeleton.json, calibrated to the flight); default: bat")
    parser.add_argument("--unlabeled", action="store_true", help="ignore the marker names: label every frame's "
                        "points with the prior")
    parser.add_argument("--frames", type=frame_range, help="marker rows START:STOP (0-based)")
    parser.add_argument("--every", type=positive_int, default=1, help="track every n-th frame (the prior's rate)")
    parser.add_argument("--marker-noise", type=positive_float, default=0.3, help="marker noise sd (skeleton "
                        "units, cm for the bat); default 0.3")
    parser.add_argument("--gate", type=positive_float, help="body-frame prior, --unlabeled: the farthest a point "
                        "may lie from a marker's prediction to be labelled as it (data units); default half the "
                        "median spacing between neighbouring points (or training markers, if smaller)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.set_defaults(run=cmd_track)

    prior_parser = commands.add_parser("body-prior", help="train a body-frame motion prior on named marker files",
                                       description="Train a GPDM on the limb markers in the torso's frame "
                                       "(torch_gpdm.app.body_prior): the prior 'track' uses on flights it has not "
                                       "seen.")
    prior_parser.add_argument("markers", nargs="+", type=Path, help="named marker files (CSV in the bat layout, "
                              "NPZ or C3D), one unit")
    prior_parser.add_argument("--out", type=Path, required=True, help="checkpoint to write (prior.pt)")
    prior_parser.add_argument("--every", type=positive_int, default=1, help="train at every n-th frame: the rate "
                              "'track --every' will track at (default 1)")
    prior_parser.add_argument("--torso", nargs=3, default=None, metavar="MARKER", help="the three torso markers "
                              "that set the body frame (default: str lmb shdR)")
    prior_parser.add_argument("--limbs", nargs="+", metavar="MARKER", help="markers to model (default: every marker "
                              "all files have, less the torso)")
    prior_parser.add_argument("--latent-dim", type=positive_int, default=3, help="latent dimension q (default 3)")
    prior_parser.add_argument("--balance", type=balance, default="auto", help="dynamics weight (default auto: "
                              "B-GPDM's D/q)")
    prior_parser.add_argument("--rounds", type=positive_int, default=50, help="outer fitting rounds (default 50)")
    prior_parser.add_argument("--offsets", type=positive_int, help="starting frames per step, each its own "
                              "sequences (default every // 8)")
    prior_parser.add_argument("--report", type=Path, help="JSON report to write")
    prior_parser.add_argument("--progress", action="store_true", help="show a progress bar")
    prior_parser.set_defaults(run=cmd_body_prior)


def cmd_body_prior(args) -> int:
    if args.offsets is not None and args.offsets > args.every:
        raise ValueError(f"--offsets {args.offsets} must be at most --every {args.every}")
    check_outputs([Output("--out", args.out, owned=is_checkpoint_file, kind="a checkpoint"),
                   Output("--report", args.report, owned=not_binary_output, kind="a text file")], args.markers)
    from capture.files import read_markers, write_json

    from ..body_prior import DEFAULT_TORSO, train_body_frame_prior

    flights = [read_markers(path) for path in args.markers]
    units = {flight.unit for flight in flights if flight.unit}
    if len(units) > 1:
        raise ValueError(f"the marker files come in different units ({', '.join(sorted(units))}); give one unit")
    model = train_body_frame_prior(flights, args.every, torso=args.torso or DEFAULT_TORSO, limbs=args.limbs,
                                   latent_dim=args.latent_dim, balance=args.balance, rounds=args.rounds,
                                   offsets=args.offsets, progress=args.progress)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out, metadata=model.metadata)
    entry = model.metadata["body_frame"]
    if args.report:
        write_json(args.report, {"checkpoint": str(args.out), "frames": model.n_frames,
                                 "sequences": int(len(model.lengths)), **entry})
    print(f"body-prior: {len(flights)} files, torso {' '.join(entry['torso'])}, {len(entry['limbs'])} limb markers, "
          f"{model.n_frames} frames at every {args.every}th; wrote {args.out}")
    return 0
