"""The three ways of fitting ``w`` (``--weights``: closed-form, lbfgs, both) on several data sets, over
several fit paths each: which one ends lower, and how often.

A fit's path is chaotic at round-off (``bench_fit_reference.py``), so one fit per mode says little.
Each data set is fitted from its default initialisation and from ``--paths - 1`` copies whose latent
coordinates differ from it by a relative 1e-13 (the same copies for every mode). Each fit runs
``--rounds`` rounds (joint schedule, 10 L-BFGS iterations per round) and is scored twice: its own
objective, and the objective at the starting latents' root mean square (``torch_gpdm.gauge``: the
objective also falls as the latents shrink, with no change in the model, so modes that shrink the
latents by different amounts are compared at one scale; ``None`` where the rescaled model would take
a kernel parameter past its box, so that no equivalent model exists).

Data sets (``--data``):
- ``walk``: the reference walk (``../shared/data/wang_gpdm_reference``), q = 3, as
  ``bench_fit_reference.py`` fits it; ``walk-q2``: the same with q = 2; ``walk-bgpdm``: q = 3,
  balance D/q;
- ``synthetic``: the built-in synthetic flight, 300 frames, q = 3;
- ``cynopterus01``: Cynopterus trial 01 at its full rate, the arm chain and the back (shdR, elbR, wstR,
  t5R, lmb) relative to the sternum, divided by their overall standard deviation, q = 3.

    python benchmarks/bench_weight_modes.py [--data walk synthetic ...] [--paths 6] [--rounds 100]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from torch_gpdm import GPDM
from torch_gpdm.datasets import synthetic_bat_flight
from torch_gpdm.gauge import latent_rms, objective_at_rms
from torch_gpdm.training import WEIGHT_MODES, fit, weight_options

from _common import SHARED_DATA, emit, perturb_latents, require, spread
from bench_scaling import sternum_relative_runs

NAME = "weight_modes"
DATA_SETS = ("walk", "walk-q2", "walk-bgpdm", "synthetic", "cynopterus01")


def model_for(name: str) -> tuple[GPDM, dict]:
    """A fresh model of data set ``name`` and the options its fit takes besides the weight mode."""
    if name.startswith("walk"):
        data = np.load(require(SHARED_DATA / "wang_gpdm_reference" / "example_model.npz"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the reference Y has 4 constant columns
            model = GPDM(data["Y"], 2 if name == "walk-q2" else 3, center=False)
        return model, {"balance": "auto" if name == "walk-bgpdm" else 1.0}
    if name == "synthetic":
        return GPDM(synthetic_bat_flight(300).sequences, latent_dim=3), {}
    path = require(SHARED_DATA / "bat_brown_aeml_kinematics" / "BatData_Riskin_Cynopterus_01.csv")
    sequences = sternum_relative_runs(path)
    scale = np.vstack(sequences).std()
    return GPDM([s / scale for s in sequences], latent_dim=3), {}


def fit_path(name: str, mode: str, seed: int | None, rounds: int) -> dict:
    """One fit of data set ``name`` in weight mode ``mode`` from its initialisation (``seed`` None)
    or a copy perturbed by a relative 1e-13 (seeded)."""
    model, options = model_for(name)
    if seed is not None:
        perturb_latents(model, seed, 1e-13)
    start_rms = latent_rms(model)
    start = time.perf_counter()
    _, history = fit(model, rounds=rounds, **options, **weight_options(mode))
    seconds = time.perf_counter() - start
    try:
        at_start_scale = objective_at_rms(model, start_rms)
    except ValueError:  # the rescaled model would put a kernel parameter past its box: no equivalent model
        at_start_scale = None
    return dict(seed=seed, final_objective=history.final_objective, final_objective_at_start_scale=at_start_scale,
                start_latent_rms=start_rms, final_latent_rms=latent_rms(model), rounds=history.rounds,
                seconds=seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", choices=DATA_SETS, default=list(DATA_SETS))
    parser.add_argument("--modes", nargs="+", choices=tuple(WEIGHT_MODES), default=list(WEIGHT_MODES))
    parser.add_argument("--paths", type=int, default=6, help="fits per data set and mode (the first unperturbed)")
    parser.add_argument("--rounds", type=int, default=100)
    args = parser.parse_args()
    if args.paths < 1 or args.rounds < 1:
        parser.error("--paths and --rounds must be >= 1")
    seeds = [None] + list(range(1, args.paths))
    for name in args.data:
        for mode in args.modes:
            runs = []
            for seed in seeds:
                runs.append(fit_path(name, mode, seed, args.rounds))
                emit(NAME, data=name, weights=mode, **runs[-1])
            emit(NAME, summary="paths", data=name, weights=mode, paths=len(runs),
                 **{key: spread([run[key] for run in runs])
                    for key in ("final_objective", "final_objective_at_start_scale", "rounds", "seconds")})


if __name__ == "__main__":
    main()
