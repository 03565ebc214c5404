"""The pipeline's GPDM over fit paths: which round it keeps (``--keep-round last|rollout``).

Reads the runs of ``bench_pipeline_manifold.py --out DIR`` (each trial's ``model.pt`` holds the GPDM
stage's runs) and refits them with the pipeline's GPDM options from the original start and from
``--paths - 1`` starts perturbed by 1e-13 (the fit's path is chaotic at round-off, as another
machine's rounding would make it), once per way of choosing the round to keep, exactly as the
pipeline's GPDM stage does. Prints the manifold measures of :mod:`torch_gpdm.app.pipeline.cycles`
per trial, mode and path, then per trial and mode how many paths meet every target.

    python benchmarks/bench_pipeline_manifold.py --out runs/
    python benchmarks/bench_pipeline_paths.py runs/ [--trials 01 04] [--paths 8]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import replace
from pathlib import Path

import torch

from torch_gpdm import GPDM, fit
from torch_gpdm.app.pipeline.cycles import manifold_report
from torch_gpdm.app.pipeline.stages import KEEP_ROUNDS, PipelineOptions, round_check

from _common import emit, perturb_latents

NAME = "pipeline_paths"


def _runs(folder: Path) -> tuple[GPDM, list[torch.Tensor], float]:
    model = GPDM.load(folder / "model.pt")
    wingbeat = json.loads((folder / "report.json").read_text())["stages"]["gpdm"]["wingbeat_frames"]
    return model, list(torch.split((model.Y + model.mean).detach(), model.lengths.tolist())), wingbeat


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, help="the --out folder of bench_pipeline_manifold.py (c01, c02, ...)")
    parser.add_argument("--trials", nargs="+", default=["01", "02", "03", "04", "05", "06"])
    parser.add_argument("--paths", type=int, default=8)
    parser.add_argument("--modes", nargs="+", choices=KEEP_ROUNDS, default=list(KEEP_ROUNDS))
    args = parser.parse_args()
    if args.paths < 1:
        parser.error("--paths must be >= 1")
    default = PipelineOptions()
    for trial in args.trials:
        base, runs, wingbeat = _runs(args.runs / f"c{trial}")
        for mode in args.modes:
            options, cyclic = replace(default, keep_round=mode), 0
            for path in range(args.paths):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    model = GPDM(runs, latent_dim=options.latent_dim, order=options.order, kernel=options.kernel,
                                 channels=base.channels)
                    if path:
                        perturb_latents(model, path, 1e-13)
                    started = time.perf_counter()
                    history = fit(model, balance=options.balance, rounds=options.rounds,
                                  iterations=options.iterations,
                                  early_stopping=round_check(runs, wingbeat, options)).history
                    seconds = time.perf_counter() - started
                    report = manifold_report(model, [r.numpy() for r in runs], wingbeat)
                cyclic += report["cyclic"]
                cycle = report["cycle"]
                emit(NAME, trial=trial, keep_round=mode, path=path, kept_round=history.best_round or history.rounds,
                     seconds=round(seconds, 1), objective=history.final_objective,
                     cycle_survival=cycle["ratio"], prediction_over_data=cycle.get("last_over_data"),
                     diverged=cycle.get("diverged"), return_distance=report["return"]["distance"],
                     cyclic=report["cyclic"], targets_met=report["targets_met"])
            emit(NAME, trial=trial, keep_round=mode, summary="paths meeting every target", cyclic=cyclic,
                 paths=args.paths)


if __name__ == "__main__":
    main()
