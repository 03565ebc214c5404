"""``torch-gpdm fit|simulate|demo``: a GPDM fitted to motion data, simulated past it, and the main
job end to end on the built-in synthetic bat flight."""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import torch
import torch.distributed as dist

from torch_gpdm import __version__
from torch_gpdm.datasets import has_marker_header, load_motion
from torch_gpdm.distributed import environment_world_size, init_from_environment, shard_model
from torch_gpdm.files import write_csv, write_json
from torch_gpdm.kernels import DYNAMICS_KERNELS
from torch_gpdm.model import GPDM
from torch_gpdm.sparse import INDUCING_INITS
from torch_gpdm.training import SCHEDULES, WEIGHT_MODES, fit, weight_options
from torch_gpdm.validation import EarlyStopping, RolloutError, alternate_channels_check, split_tails

from .arguments import (
    balance,
    device_name,
    frame_range,
    held_out_fraction,
    nonnegative_float,
    nonnegative_int,
    positive_int,
)
from .outputs import Output, RunLock, check_outputs, is_checkpoint_file, not_binary_output

log = logging.getLogger("torch_gpdm.cli.gpdm")

#: the fraction of each sequence ``fit --early-stopping`` holds out when ``--hold-out`` is not given
DEFAULT_HOLD_OUT = 0.2

def _load_data(args) -> MotionData:  # noqa: F821 - documented type
    options = {}
    suffix = Path(args.data).suffix.lower()
    if suffix == ".amc":
        if args.asf:
            options["asf"] = args.asf
    else:
        options["gaps"] = args.gaps
        if args.frames is not None:
            options["frames"] = args.frames
        if args.markers:
            if suffix != ".c3d" and not (suffix in (".csv", ".tsv", ".txt") and has_marker_header(args.data)):
                raise ValueError(f"--markers picks markers of a marker file (bat CSV or C3D); {args.data} is not one "
                                 "(use --columns for a plain table)")
            options["markers"] = args.markers
        if args.columns:
            if suffix == ".c3d":
                raise ValueError("--columns picks columns of a plain table; choose a C3D file's points with --markers")
            options["columns"] = args.columns
    data = load_motion(args.data, **options)
    if suffix == ".amc" and args.frames is not None:
        start, stop = args.frames
        data.sequences = [seq[start:stop] for seq in data.sequences]
    if args.every > 1:
        data.sequences = [seq[:: args.every] for seq in data.sequences]
    return data


#: what ``fit --check`` scores the held-out pieces with
HELD_OUT_CHECKS = ("reconstruction", "rollout")


def held_out_check(kind: str, pieces, owners):
    """The early-stopping score ``kind`` (:data:`HELD_OUT_CHECKS`) on held-out ``pieces``, the ends of
    the fitted sequences ``owners``: hidden channels reconstructed, or the mean prediction rolled on."""
    if kind == "rollout":
        return RolloutError(pieces, owners)
    return alternate_channels_check(pieces)


def _fit_model(sequences, channels, args, *, progress: bool, distributed: bool = False, early_stopping=None):
    device = args.device
    if distributed and torch.device(device).type == "cuda":  # one GPU per rank
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    model = GPDM(
        sequences,
        latent_dim=args.latent_dim,
        order=args.order,
        output=args.output,
        kernel=args.kernel,
        channels=channels,
        inducing=args.inducing,
        inducing_init=args.inducing_init,
        learn_inducing=not args.fixed_inducing,
        device=device,
    )
    if distributed:
        shard_model(model)
    return fit(
        model,
        schedule=args.schedule,
        balance=args.balance,
        rounds=args.rounds,
        iterations=args.iterations,
        tol=args.tol,
        **weight_options(args.weights),
        progress=progress,
        early_stopping=early_stopping,
    )


def _report(model: GPDM, history, source: str, seconds: float) -> dict:
    report = history.as_dict()
    report.update(
        {
            "source": source,
            "frames": model.n_frames,
            "sequences": model.lengths.numel(),
            "dims": model.data_dim,
            "latent_dim": model.latent_dim,
            "order": model.spec.order,
            "output": model.spec.output,
            "kernel": model.kernel_name,
            "inducing": model.inducing,
            "device": str(model.X.device),
            "seconds": seconds,
            "torch_gpdm_version": __version__,
        }
    )
    return report


#: what ``demo --out DIR`` receives
DEMO_OUTPUTS = ("model.pt", "simulated.csv", "fig2_latent_space.png", "fig3_joint_angles.png", "loss.png",
                "report.json")


def cmd_fit(args) -> int:
    check_outputs([Output("--out", args.out, owned=is_checkpoint_file, kind="a checkpoint"),
                   Output("--report", args.report, owned=not_binary_output, kind="a text file")],
                  [args.data, getattr(args, "asf", None)])
    world = environment_world_size()
    if world > 1 and args.inducing is None:
        raise ValueError(f"a data-parallel fit over {world} processes needs --inducing M (the sparse GPDM): the exact "
                         "objective does not split over frames")
    if world > 1 and args.weights != "closed-form":
        raise ValueError(f"--weights {args.weights} is for fits on one process: a data-parallel fit sets w in "
                         "closed form only")
    if args.hold_out is not None and args.early_stopping is None:
        raise ValueError("--hold-out sets what --early-stopping checks on: give --early-stopping EVERY PATIENCE too")
    if args.check is not None and args.early_stopping is None:
        raise ValueError("--check says what --early-stopping scores: give --early-stopping EVERY PATIENCE too")
    data = _load_data(args)
    sequences, stopper, held_out = data.sequences, None, 0
    if args.early_stopping is not None:
        sequences, pieces, owners = split_tails(data.sequences, args.hold_out or DEFAULT_HOLD_OUT, with_index=True)
        every, patience = args.early_stopping
        stopper = EarlyStopping(held_out_check(args.check or "reconstruction", pieces, owners), every=every,
                                patience=patience)
        held_out = sum(len(piece) for piece in pieces)
    rank, world = init_from_environment(device=args.device)
    try:
        start = time.perf_counter()
        model, history = _fit_model(sequences, data.channels, args, progress=args.progress and rank == 0,
                                    distributed=world > 1, early_stopping=stopper)
        seconds = time.perf_counter() - start
        if rank == 0:  # every rank holds the same model: one writes it
            report = _report(model, history, str(args.data), seconds)
            report["processes"] = world
            if stopper is not None:
                report["held_out_frames"] = held_out
            model.save(args.out, metadata={"source": str(args.data), "frame_rate": data.frame_rate, "fit": report})
            if args.report:
                write_json(args.report, report)
    finally:
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    if rank != 0:
        return 0
    kept = ""
    if history.best_round is not None:  # the best check's score (a failed check is NaN and never the best)
        kept = (f"; kept round {history.best_round} (held-out error {dict(history.validation)[history.best_round]:.4g}"
                f"{', stopped early' if history.stopped_early else ''})")
    elif history.validation:
        failed = ", ".join(str(r) for r, _ in history.validation)
        kept = f"; every held-out check failed (rounds {failed}): last round kept"
    print(
        f"fitted {model.n_frames} frames x {model.data_dim} dims -> q={model.latent_dim}: objective "
        f"{history.final_objective:.6f} (balance {history.balance:g}) in {history.rounds} rounds, "
        f"{seconds:.2f} s" + (f" on {world} processes" if world > 1 else "") + kept + f"; wrote {args.out}"
    )
    return 0


def _trajectory_rows(model: GPDM, latents: torch.Tensor, sample: int | None):
    mean, variance = model.project(latents)
    rows = []
    for t in range(latents.shape[0]):
        row = [t] + ([sample] if sample is not None else [])
        row += latents[t].tolist() + mean[t].tolist() + variance[t].sqrt().tolist()
        rows.append(row)
    return rows


def _channel_names(model: GPDM) -> list[str]:
    return model.channels or [f"y{d + 1}" for d in range(model.data_dim)]


def write_trajectory(path, model: GPDM, latents: torch.Tensor) -> Path:
    """CSV of latent states ``(T, q)`` or samples ``(S, T, q)`` with their projections: columns
    ``step[, sample], x1..xq, <channel>..., <channel>_sd...`` in the data's units."""
    channels = _channel_names(model)
    header = ["step"] + (["sample"] if latents.ndim == 3 else [])
    header += [f"x{i + 1}" for i in range(model.latent_dim)] + channels + [f"{c}_sd" for c in channels]
    if latents.ndim == 2:
        rows = _trajectory_rows(model, latents, None)
    else:
        rows = [row for s in range(latents.shape[0]) for row in _trajectory_rows(model, latents[s], s)]
    return write_csv(path, header, rows)


def cmd_simulate(args) -> int:
    check_outputs([Output("--out", args.out, owned=not_binary_output, kind="a text file")], [args.model])
    model = GPDM.load(args.model)
    if args.samples:
        generator = torch.Generator(device=model.X.device).manual_seed(args.seed)
        latents = model.simulate(args.steps, samples=args.samples, generator=generator)
    else:
        latents = model.mean_trajectory(args.steps)
    write_trajectory(args.out, model, latents)
    kind = f"{args.samples} sampled" if args.samples else "the mean"
    print(f"simulated {args.steps} steps ({kind} trajectory) past the training data; wrote {args.out}")
    return 0


def cmd_demo(args) -> int:
    check_outputs([Output("--out", Path(args.out), names=DEMO_OUTPUTS)], [])
    with RunLock(Path(args.out)):
        return _demo(args)


#: the demo holds out this fraction of its flight and checks its mean prediction against it every
#: DEMO_CHECK_EVERY rounds: with its 100 rounds run out, the mean prediction of a fit to the whole
#: flight leaves the wingbeat after about 60 frames (README, "The demo's extrapolation")
DEMO_HOLD_OUT, DEMO_CHECK_EVERY = 0.2, 10


def _demo(args) -> int:
    from torch_gpdm.datasets.synthetic import synthetic_bat_flight
    from torch_gpdm.plotting import plot_joint_angles, plot_latent_space, plot_loss

    quick = bool(os.environ.get("CI")) or args.quick
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = synthetic_bat_flight(n_frames=240 if quick else 400, seed=args.seed)
    args.rounds = min(args.rounds, 15) if quick else args.rounds
    fitted, pieces, owners = split_tails(data.sequences, DEMO_HOLD_OUT, with_index=True)
    stopper = EarlyStopping(RolloutError(pieces, owners), every=min(DEMO_CHECK_EVERY, args.rounds), patience=2)
    start = time.perf_counter()
    model, history = _fit_model(fitted, data.channels, args, progress=args.progress, early_stopping=stopper)
    seconds = time.perf_counter() - start
    steps = 2 * len(data.sequences[0]) // 3
    simulated = model.mean_trajectory(steps)
    generator = torch.Generator(device=model.X.device).manual_seed(args.seed)
    samples = model.simulate(steps // 2, samples=5, generator=generator)
    report = _report(model, history, "synthetic:bat", seconds)
    report["simulated_steps"] = steps
    report["held_out_frames"] = len(pieces[0])
    model.save(out / "model.pt", metadata={"source": "synthetic:bat", "frame_rate": data.frame_rate, "fit": report})
    write_trajectory(out / "simulated.csv", model, simulated)
    plot_latent_space(model, simulated=simulated, samples=samples, path=out / "fig2_latent_space.png",
                      title="Synthetic bat flight: latent space")
    plot_joint_angles(model, extrapolated=simulated, held_out=pieces[0], path=out / "fig3_joint_angles.png")
    plot_loss(history, path=out / "loss.png")
    write_json(out / "report.json", report)
    print(
        f"demo: fitted {model.n_frames} frames of synthetic bat flight ({model.data_dim} joint angles) "
        f"to a {model.latent_dim}-D GPDM in {seconds:.1f} s (objective {history.final_objective:.3f}; kept round "
        f"{stopper.best_round}, whose mean prediction best continues the {len(pieces[0])} held-out frames: "
        f"{stopper.best_score:.3f} from them per channel), simulated {steps} steps past the fitted frames; "
        f"wrote {out}/"
    )
    return 0


def _add_model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--latent-dim", type=positive_int, default=3, help="latent dimension q (default 3)")
    parser.add_argument("--order", type=int, choices=(1, 2), default=2, help="dynamics order (default 2)")
    parser.add_argument("--output", choices=("velocity", "position"), default="velocity",
                        help="what the dynamics predict (default velocity)")
    parser.add_argument("--kernel", choices=sorted(DYNAMICS_KERNELS), default="linear+rbf",
                        help="dynamics kernel (default linear+rbf)")
    parser.add_argument("--balance", type=balance, default=1.0,
                        help="dynamics weight lambda: a number, or 'auto' for D/q (B-GPDM); default 1")
    parser.add_argument("--schedule", choices=SCHEDULES, default="joint", help="optimiser schedule (default joint)")
    parser.add_argument("--weights", choices=tuple(WEIGHT_MODES), default="closed-form",
                        help="how w is fitted: in closed form each round (the original's scheme, default), by L-BFGS "
                        "with the hyperparameters, or both")
    parser.add_argument("--rounds", type=positive_int, default=100, help="outer rounds (default 100)")
    parser.add_argument("--iterations", type=positive_int, default=10, help="L-BFGS iterations per round (default 10)")
    parser.add_argument("--tol", type=nonnegative_float, default=1e-9, help="relative improvement per round to stop at")
    parser.add_argument("--inducing", type=positive_int, metavar="M",
                        help="sparse GPDM with M inducing points (Titsias' bound; O(N M^2) per step); default exact")
    parser.add_argument("--inducing-init", choices=INDUCING_INITS, default="kmeans",
                        help="where the inducing points start (default kmeans)")
    parser.add_argument("--fixed-inducing", action="store_true", help="keep the inducing points where they start")
    parser.add_argument("--device", type=device_name, default="cpu", help="torch device to fit on: cpu (default), cuda, "
                        "cuda:1, mps")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")


def register(commands) -> None:
    """Add ``fit``, ``simulate`` and ``demo`` to the ``torch-gpdm`` sub-parsers ``commands``."""
    fit_parser = commands.add_parser("fit", help="fit a GPDM to motion data (AMC, bat CSV, CSV, NPY/NPZ)")
    fit_parser.add_argument("data", type=Path, help="motion file: .amc, .c3d, .csv (bat markers or plain), .npy, .npz")
    _add_model_options(fit_parser)
    fit_parser.add_argument("--out", type=Path, required=True, help="checkpoint to write (model.pt)")
    fit_parser.add_argument("--report", type=Path, help="JSON report to write")
    fit_parser.add_argument("--gaps", choices=("raise", "split", "interpolate"), default="raise",
                            help="what to do with NaN gaps (CSV/NPY; default raise)")
    fit_parser.add_argument("--frames", type=frame_range, help="frame range START:STOP (0-based)")
    fit_parser.add_argument("--every", type=positive_int, default=1, help="keep every n-th frame (default 1)")
    fit_parser.add_argument("--markers", nargs="+", help="bat CSV or C3D: markers to use (e.g. shdR elbR wstR)")
    fit_parser.add_argument("--columns", nargs="+", help="plain CSV: columns to use")
    fit_parser.add_argument("--asf", type=Path, help="AMC: the skeleton's ASF file, for channel names")
    fit_parser.add_argument("--early-stopping", type=positive_int, nargs=2, metavar=("EVERY", "PATIENCE"),
                            help="hold out the end of each sequence (--hold-out), check the model's reconstruction of "
                            "its hidden channels every EVERY rounds, stop after PATIENCE checks without a better "
                            "one and keep the best (torch_gpdm.EarlyStopping)")
    fit_parser.add_argument("--hold-out", type=held_out_fraction, metavar="FRACTION",
                            help=f"with --early-stopping: the fraction of each sequence held out from the fit "
                            f"(default {DEFAULT_HOLD_OUT:g}); every other channel is hidden over its second half")
    fit_parser.add_argument("--check", choices=HELD_OUT_CHECKS,
                            help="with --early-stopping: what is scored on the held-out ends. reconstruction "
                            "(default): every other channel hidden over each end's second half and reconstructed; "
                            "rollout: the mean prediction from the end of each fitted part, against the held-out "
                            "frames, phase-free (torch_gpdm.RolloutError; for steady cyclic motion)")
    fit_parser.set_defaults(run=cmd_fit)

    sim_parser = commands.add_parser("simulate", help="simulate a trained model past its training data")
    sim_parser.add_argument("model", type=Path, help="checkpoint written by 'fit' or 'demo'")
    sim_parser.add_argument("--steps", type=positive_int, default=200, help="number of new frames (default 200)")
    sim_parser.add_argument("--samples", type=nonnegative_int, default=0, help="draw this many stochastic trajectories "
                            "instead of the mean prediction")
    sim_parser.add_argument("--seed", type=int, default=0, help="seed for --samples")
    sim_parser.add_argument("--out", type=Path, required=True, help="CSV to write")
    sim_parser.set_defaults(run=cmd_simulate)

    demo_parser = commands.add_parser("demo", help="the main job end to end on built-in synthetic bat flight")
    _add_model_options(demo_parser)
    demo_parser.add_argument("--out", type=Path, default=Path("demo_out"), help="folder to write (default demo_out)")
    demo_parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic flight")
    demo_parser.add_argument("--quick", action="store_true", help="a short run (also when CI is set)")
    demo_parser.set_defaults(run=cmd_demo)
