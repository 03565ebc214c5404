"""The pipeline's flight manifold on real flights: the README's command, default options, each trial.

Runs ``torch-gpdm pipeline BatData_Riskin_Cynopterus_NN.csv --every 8 --frame-rate 1000`` (as
``run_pipeline``) on Cynopterus 01-06 and prints, per trial, the measures of
:mod:`torch_gpdm.app.pipeline.cycles` that its ``report.json`` holds: the largest frame-to-frame
step and the range of every GPDM channel, how closely the latent trajectory returns to itself
after one wingbeat, the largest latent step relative to the median, and how much of the simulated
cycle survives five wingbeats; then one line of the targets met. ``--figures DIR`` also copies each
trial's Fig. 2 / 3 / 4 there (for the README). Options the pipeline has (``--balance`` ...) can be
given to measure other settings; nothing here is tuned to a trial.

    python benchmarks/bench_pipeline_manifold.py [--trials 01 02 ...] [--out runs/] [--figures docs/figures]
    python benchmarks/bench_pipeline_manifold.py --file BatData_Breuer_1_Glossophaga.csv --frames 106:600 \
        --every 4 --length-unit m        # another flight, out of sample
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
import warnings
from pathlib import Path

from torch_gpdm.app.cli.arguments import frame_range
from torch_gpdm.app.pipeline.cycles import TARGETS
from torch_gpdm.app.pipeline.stages import PipelineOptions, run_pipeline

from _common import SHARED_DATA, emit, require

NAME = "pipeline_manifold"
DATA = SHARED_DATA / "bat_brown_aeml_kinematics"


def _balance(text: str):
    return "auto" if text == "auto" else float(text)


#: the README's figures: each kind of a trial's figures, all trials side by side
MONTAGES = {"manifold": "fig2_latent_space.png", "joints": "fig3_joint_angles.png", "phases": "fig4_flight_phases.png"}


def _montage(root: Path, trials: list[str], folder: Path) -> None:
    import matplotlib.image as image

    from torch_gpdm.plotting import finish_figure, new_figure

    folder.mkdir(parents=True, exist_ok=True)
    for kind, name in MONTAGES.items():
        panels = [image.imread(root / f"c{trial}" / name) for trial in trials]
        columns = 3 if len(panels) > 2 else len(panels)
        rows = -(-len(panels) // columns)
        height, width = panels[0].shape[:2]
        figure = new_figure(columns * width / 100 * 0.66, rows * (height / 100 * 0.66 + 0.3))
        for axes, trial, panel in zip(figure.subplots(rows, columns, squeeze=False).flat, trials, panels):
            axes.imshow(panel)
            axes.set_title(f"Cynopterus {trial}")
            axes.axis("off")
        finish_figure(figure, folder / f"{kind}_cynopterus_{trials[0]}-{trials[-1]}.png")


def main() -> None:
    default = PipelineOptions()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", nargs="+", default=["01", "02", "03", "04", "05", "06"])
    parser.add_argument("--file", type=Path, help="measure this marker CSV instead of the Cynopterus trials")
    parser.add_argument("--frames", type=frame_range, help="its rows START:STOP")
    parser.add_argument("--every", type=int, default=8, help="model every n-th frame (default 8)")
    parser.add_argument("--length-unit", default=default.length_unit)
    parser.add_argument("--out", type=Path, help="keep the runs here (default: a temporary folder)")
    parser.add_argument("--figures", type=Path, help="copy each trial's figures here")
    parser.add_argument("--montage", type=Path, help="write the README's figures here: each kind of figure of "
                        "every trial side by side (manifold_, joints_ and phases_cynopterus_01-06.png)")
    parser.add_argument("--balance", type=_balance, default=default.balance)
    parser.add_argument("--latent-dim", type=int, default=default.latent_dim)
    parser.add_argument("--kernel", default=default.kernel)
    parser.add_argument("--rounds", type=int, default=default.rounds)
    parser.add_argument("--smoothness", type=float, default=default.smoothness)
    parser.add_argument("--keep-round", default=default.keep_round)
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_manifold_"))
    met_all = {}
    sources = ({args.file.stem: require(args.file)} if args.file else
               {trial: require(DATA / f"BatData_Riskin_Cynopterus_{trial}.csv") for trial in args.trials})
    for trial, source in sources.items():
        options = PipelineOptions(frames=args.frames, every=args.every, frame_rate=1000.0,
                                  length_unit=args.length_unit, balance=args.balance, latent_dim=args.latent_dim,
                                  kernel=args.kernel, rounds=args.rounds, smoothness=args.smoothness,
                                  keep_round=args.keep_round)
        started = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            report = run_pipeline(source, root / f"c{trial}", options)
        seconds = time.perf_counter() - started
        gpdm = report["stages"]["gpdm"]
        m = gpdm["manifold"]
        worst = max(m["channels"], key=lambda c: m["channels"][c]["max_step"])
        emit(NAME, trial=trial, seconds=round(seconds, 1), channels=len(gpdm["channels"]),
             frames=gpdm["frames"], wingbeat_frames=gpdm["wingbeat_frames"],
             max_channel_step=round(m["max_channel_step"], 3), max_step_channel=worst,
             max_channel_range=round(m["max_channel_range"], 3),
             return_distance=m["return"]["distance"],
             return_single_lag=m["return"]["single_lag"]["distance"], single_lag=m["return"]["single_lag"]["lag"],
             step_ratio=round(m["steps"]["ratio"], 2), cycle_survival=m["cycle"]["ratio"],
             kept_round=gpdm.get("kept_round"),
             prediction_over_data=m["cycle"].get("last_over_data"),
             diverged=m["cycle"].get("diverged"), targets_met=m["targets_met"], cyclic=m["cyclic"],
             beat_relative=gpdm["beat_relative_channels"], drifting=gpdm["drifting_channels"],
             poorly_determined=report["stages"]["joints"]["poorly_determined_joints"])
        met_all[trial] = m["cyclic"]
        if args.figures:
            args.figures.mkdir(parents=True, exist_ok=True)
            for figure in ("fig2_latent_space.png", "fig3_joint_angles.png", "fig4_flight_phases.png"):
                shutil.copyfile(root / f"c{trial}" / figure, args.figures / f"c{trial}_{figure}")
    if args.montage and not args.file:
        _montage(root, args.trials, args.montage)
    emit(NAME, summary="targets", targets=TARGETS, cyclic=met_all, all_cyclic=all(met_all.values()),
         options={"balance": args.balance, "latent_dim": args.latent_dim, "kernel": args.kernel,
                  "rounds": args.rounds, "smoothness": args.smoothness, "keep_round": args.keep_round})


if __name__ == "__main__":
    main()
