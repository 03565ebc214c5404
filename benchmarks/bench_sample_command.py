"""The README's sampling command, as a user runs it, on the reference walk's model: does it mix?

Saves the original code's MAP model (``wang_gpdm_reference``: q=3, second order, linear+RBF) as a
checkpoint and runs ``torch-gpdm sample model.pt --steps 100 --samples S --out DIR`` with the
command's own defaults, in a subprocess (wall time includes start-up). Prints one JSON line per
``--samples`` value with the diagnostics the command wrote (split R-hat, the smallest ESS over
every coordinate, acceptance, draws) and the targets: R-hat <= 1.05 and ESS >= S within a minute.

    python benchmarks/bench_sample_command.py [--samples 20 40 100] [--steps 100]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import emit
from bench_hmc_vs_emcee import reference_model

NAME = "sample_command"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[20, 40, 100])
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="bench_sample_"))
    reference_model().save(folder / "model.pt")
    for samples in args.samples:
        out = folder / f"samples_{samples}"
        command = [sys.executable, "-m", "torch_gpdm.app", "sample", str(folder / "model.pt"), "--steps",
                   str(args.steps), "--samples", str(samples), "--out", str(out)]
        began = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True)
        seconds = time.perf_counter() - began
        if done.returncode != 0:
            sys.exit(f"the command failed ({done.returncode}): {done.stderr.strip()}")
        report = json.loads((out / "diagnostics.json").read_text())
        emit(NAME, command=" ".join(["torch-gpdm"] + command[3:4] + ["model.pt"] + command[5:-2] + ["--out", "DIR"]),
             samples=samples, wall_seconds=round(seconds, 1), sampler_seconds=round(report["seconds"], 1),
             rhat_max=round(report["rhat_max"], 3), ess_min=round(report["ess_min"], 1),
             ess_median=round(report["ess_median"], 1), acceptance=round(report["acceptance"], 3),
             divergences=report["divergences"], chains=report["chains"], draws=report["draws"],
             targets={"rhat_max": 1.05, "ess_min": samples, "wall_seconds": 60},
             met=bool(report["rhat_max"] <= 1.05 and report["ess_min"] >= samples and seconds <= 60), contended=True)


if __name__ == "__main__":
    main()
