"""``torch-gpdm pipeline SESSION_OR_MARKERS --out DIR``: see :mod:`torch_gpdm.app.pipeline`."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .arguments import frame_range

log = logging.getLogger("torch_gpdm.cli.pipeline")


def _balance(text: str):
    return "auto" if text == "auto" else float(text)


def cmd_pipeline(args) -> int:
    from kinematics.markers import load_marker_map
    from torch_gpdm.app.pipeline.stages import PipelineOptions, run_pipeline

    mapping = load_marker_map(args.mapping) if args.mapping else None
    options = PipelineOptions(
        frames=args.frames, every=args.every, frame_rate=args.frame_rate, synthetic_frames=args.synthetic_frames,
        seed=args.seed, skeleton=args.skeleton, mapping=mapping, calibration=args.calibration,
        prior=str(args.prior) if args.prior else None, session_scale=args.session_scale,
        smoothness=args.smoothness, latent_dim=args.latent_dim, order=args.order, kernel=args.kernel,
        balance=args.balance, rounds=args.rounds, iterations=args.iterations, phase_smoothing=args.phase_smoothing,
        phase_min_length=args.phase_min_length, quick=args.quick or bool(os.environ.get("CI")),
        progress=args.progress)
    report = run_pipeline(args.source, args.out, options)
    stages = ", ".join(f"{name} {stage['status']} ({stage['seconds']:.1f} s)" for name, stage in report["stages"].items())
    phases = report["stages"]["phases"]
    manifold = phases["manifold"]
    separation = manifold["separation"]
    print(f"pipeline {args.source}: {stages}; phases change at frames {phases['change_points']}, latent centroid "
          f"separation {'n/a' if separation is None else f'{separation:.2f}'}; wrote {args.out}/report.json")
    return 0


def register(commands) -> None:
    """Add ``pipeline`` to the ``torch-gpdm`` subcommands."""
    from torch_gpdm.kernels import DYNAMICS_KERNELS

    parser = commands.add_parser(
        "pipeline", help="capture session or marker CSV -> markers, joint angles, GPDM, flight phases, figures "
        "(cached per stage)")
    parser.add_argument("source", metavar="SESSION_OR_MARKERS",
                        help="a capture session folder/manifest, a marker CSV (AEML layout) or 'synthetic'")
    parser.add_argument("--out", type=Path, required=True, help="output folder; finished stages there are reused")
    parser.add_argument("--frames", type=frame_range, help="marker rows START:STOP (0-based)")
    parser.add_argument("--every", type=int, default=1, help="keep every n-th marker frame (default 1)")
    parser.add_argument("--frame-rate", type=float, help="Hz of the markers (default: the session's; a CSV has none, "
                        "and speeds are then per frame)")
    parser.add_argument("--synthetic-frames", type=int, default=240, help="frames of the 'synthetic' flight")
    parser.add_argument("--seed", type=int, default=0, help="seed of the 'synthetic' flight")
    parser.add_argument("--skeleton", default="bat", help="built-in skeleton or skeleton file (default bat)")
    parser.add_argument("--mapping", type=Path, help="JSON/TOML marker -> skeleton point map (session tracks "
                        "are named marker01...; default: AEML bat names)")
    parser.add_argument("--prior", type=Path, help="GPDM checkpoint (e.g. an earlier run's model.pt) that names a "
                        "capture session's unnamed tracks by tracking them (instead of --mapping)")
    parser.add_argument("--session-scale", type=float, default=100.0, help="session (calibration) units to the "
                        "skeleton's (default 100: metres to cm)")
    parser.add_argument("--calibration", choices=("none", "lengths", "constants"), default="constants",
                        help="skeleton calibration on the trial (default constants)")
    parser.add_argument("--smoothness", type=float, default=0.0, help="joint-angle smoothness weight")
    parser.add_argument("--latent-dim", type=int, default=3, help="latent dimension q (default 3)")
    parser.add_argument("--order", type=int, choices=(1, 2), default=2, help="dynamics order (default 2)")
    parser.add_argument("--kernel", choices=sorted(DYNAMICS_KERNELS), default="linear+rbf",
                        help="dynamics kernel (default linear+rbf)")
    parser.add_argument("--balance", type=_balance, default=1.0, help="dynamics weight: a number or 'auto'")
    parser.add_argument("--rounds", type=int, default=100, help="GPDM fit rounds (default 100)")
    parser.add_argument("--iterations", type=int, default=10, help="L-BFGS iterations per round (default 10)")
    parser.add_argument("--phase-smoothing", type=float, help="Gaussian sigma of the speed, frames "
                        "(default half a wingbeat, found from the speed)")
    parser.add_argument("--phase-min-length", type=int, help="shortest flight phase, frames "
                        "(default one wingbeat)")
    parser.add_argument("--quick", action="store_true", help="a small fit (tests, CI; also when CI is set)")
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    parser.set_defaults(run=cmd_pipeline)
