"""``torch-gpdm pipeline SESSION_OR_MARKERS --out DIR``: see :mod:`torch_gpdm.app.pipeline`."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .arguments import balance, frame_range, nonnegative_float, positive_float, positive_int
from .outputs import Output, RunLock, check_outputs

log = logging.getLogger("torch_gpdm.cli.pipeline")


def _session_files(source: Path) -> list[Path]:
    """The files of a capture session (folder or manifest), or the source itself if it loads as none."""
    from capture.session import Session

    try:
        return Session.load(source).input_files() + [source]
    except (OSError, ValueError):
        return [source]  # the pipeline's own check names the problem


def cmd_pipeline(args) -> int:
    from kinematics.markers import load_marker_map
    from torch_gpdm.app.pipeline.stages import RUN_FILES, PipelineOptions, run_pipeline

    source = None if args.source == "synthetic" else Path(args.source)
    sources = [source] if source is None or not (source.is_dir() or source.suffix.lower() in (".toml", ".json")) \
        else _session_files(source)
    skeleton = Path(args.skeleton) if Path(args.skeleton).suffix else None
    check_outputs([Output("--out", Path(args.out), names=RUN_FILES)], sources + [args.prior, args.mapping, skeleton])
    mapping = load_marker_map(args.mapping) if args.mapping else None
    options = PipelineOptions(
        frames=args.frames, every=args.every, frame_rate=args.frame_rate, synthetic_frames=args.synthetic_frames,
        seed=args.seed, skeleton=args.skeleton, mapping=mapping, calibration=args.calibration,
        prior=str(args.prior) if args.prior else None, session_scale=args.session_scale,
        smoothness=args.smoothness, joints=args.joints, length_unit=args.length_unit, latent_dim=args.latent_dim,
        order=args.order, kernel=args.kernel,
        balance=args.balance, rounds=args.rounds, iterations=args.iterations, keep_round=args.keep_round,
        check_every=args.check_every, phase_smoothing=args.phase_smoothing,
        phase_min_length=args.phase_min_length, quick=args.quick or bool(os.environ.get("CI")),
        progress=args.progress)
    with RunLock(Path(args.out)):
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
    from torch_gpdm.app.pipeline.stages import JOINT_SELECTIONS, KEEP_ROUNDS, PipelineOptions
    from torch_gpdm.kernels import DYNAMICS_KERNELS

    default = PipelineOptions()  # one source of the defaults, shown in --help

    parser = commands.add_parser(
        "pipeline", help="capture session or marker CSV -> markers, joint angles, GPDM, flight phases, figures "
        "(cached per stage)")
    parser.add_argument("source", metavar="SESSION_OR_MARKERS",
                        help="a capture session folder/manifest, a marker CSV (AEML layout) or 'synthetic'")
    parser.add_argument("--out", type=Path, required=True, help="output folder; finished stages there are reused")
    parser.add_argument("--frames", type=frame_range, help="marker rows START:STOP (0-based)")
    parser.add_argument("--every", type=positive_int, default=default.every, help="model every n-th frame; the joints are "
                        f"fitted at the full rate first (default {default.every})")
    parser.add_argument("--frame-rate", type=positive_float, help="Hz of the markers (default: the session's; a CSV has none, "
                        "and speeds are then per frame)")
    parser.add_argument("--synthetic-frames", type=positive_int, default=240, help="frames of the 'synthetic' flight")
    parser.add_argument("--seed", type=int, default=0, help="seed of the 'synthetic' flight")
    parser.add_argument("--skeleton", default="bat", help="built-in skeleton or skeleton file (default bat)")
    parser.add_argument("--mapping", type=Path, help="JSON/TOML marker -> skeleton point map (session tracks "
                        "are named marker01...; default: AEML bat names)")
    parser.add_argument("--prior", type=Path, help="GPDM checkpoint (e.g. an earlier run's model.pt) that names a "
                        "capture session's unnamed tracks by tracking them (instead of --mapping)")
    parser.add_argument("--session-scale", type=positive_float, default=100.0, help="session (calibration) units to the "
                        "skeleton's (default 100: metres to cm)")
    parser.add_argument("--calibration", choices=("none", "lengths", "constants"), default="constants",
                        help="skeleton calibration on the trial (default constants)")
    parser.add_argument("--length-unit", help="unit of the markers, for the report and figures (default: the "
                        "file's, as a C3D file states it, else cm)")
    parser.add_argument("--smoothness", type=nonnegative_float, default=default.smoothness,
                        help=f"joint-angle smoothness weight (default {default.smoothness:g})")
    parser.add_argument("--joints", choices=JOINT_SELECTIONS, default=default.joints,
                        help="the GPDM's joints: 'paper' (the body's rotation and the wing joints the markers "
                        "determine) or 'observed' (every joint a marker moves but the torso displacement; "
                        f"default {default.joints})")
    parser.add_argument("--latent-dim", type=positive_int, default=default.latent_dim,
                        help=f"latent dimension q (default {default.latent_dim})")
    parser.add_argument("--order", type=int, choices=(1, 2), default=default.order,
                        help=f"dynamics order (default {default.order})")
    parser.add_argument("--kernel", choices=sorted(DYNAMICS_KERNELS), default=default.kernel,
                        help=f"dynamics kernel (default {default.kernel})")
    parser.add_argument("--balance", type=balance, default=default.balance,
                        help=f"dynamics weight: a number or 'auto' (D/q; default {default.balance})")
    parser.add_argument("--rounds", type=positive_int, default=default.rounds,
                        help=f"GPDM fit rounds (default {default.rounds})")
    parser.add_argument("--iterations", type=positive_int, default=default.iterations,
                        help=f"L-BFGS iterations per round (default {default.iterations})")
    parser.add_argument("--keep-round", choices=KEEP_ROUNDS, default=default.keep_round,
                        help="which round's GPDM to keep: rollout, of checks every --check-every rounds the one whose "
                        "mean prediction best follows each run's last two wingbeats (torch_gpdm.RolloutError); last, "
                        f"the last round's (default {default.keep_round})")
    parser.add_argument("--check-every", type=positive_int, default=default.check_every,
                        help=f"with --keep-round rollout: rounds between checks (default {default.check_every})")
    parser.add_argument("--phase-smoothing", type=positive_float, help="Gaussian sigma of the speed, frames "
                        "(default half a wingbeat, found from the speed)")
    parser.add_argument("--phase-min-length", type=positive_int, help="shortest flight phase, frames "
                        "(default one wingbeat)")
    parser.add_argument("--quick", action="store_true", help="a small fit (tests, CI; also when CI is set)")
    parser.add_argument("--progress", action="store_true", help="show progress bars")
    parser.set_defaults(run=cmd_pipeline)
