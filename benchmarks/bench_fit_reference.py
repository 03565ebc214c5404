"""Fit the reference walk from the original initialisation and time it to the original's objective.

The original MATLAB code reaches -3549.27 after 100 x 10 SCG iterations (34 s on the 2-core
machine). We fit the same ``Y`` (3 latent dims, second order, velocity output, linear+RBF,
lambda 1) from the same initialisation with L-BFGS and record when the objective first
reaches that value, and where the full run ends.

The objective also falls, with no change in the model, as the latents shrink (``torch_gpdm.gauge``:
about q Np = 384 per e-fold here), so each round is also scored at the original's latent scale:
the objective of the equivalent model whose latents have the root mean square of the original's
fitted ``X``. Those evaluations are instrumentation: the clock stops during them.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from torch_gpdm import GPDM
from torch_gpdm.gauge import latent_rms, objective_at_rms
from torch_gpdm.training import WEIGHT_MODES, fit, weight_options

from _common import SHARED_DATA, emit, require

ORIGINAL_OBJECTIVE = -3549.27


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--schedule", default="joint")
    parser.add_argument("--weights", choices=tuple(WEIGHT_MODES), default="closed-form",
                        help="how w is fitted (torch_gpdm.training.fit's update_w and learn_w)")
    args = parser.parse_args()
    data = np.load(require(SHARED_DATA / "wang_gpdm_reference" / "example_model.npz"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the reference Y has 4 constant columns
        model = GPDM(data["Y"], 3, center=False)
    original_rms = float(np.sqrt((data["X"] ** 2).mean()))  # the original's fitted latents
    start = time.perf_counter()
    paused = 0.0
    reached, reached_matched, matched = {}, {}, []

    def callback(round_index, objective):
        nonlocal paused
        elapsed = time.perf_counter() - start - paused
        if objective <= ORIGINAL_OBJECTIVE and not reached:
            reached.update(seconds=elapsed, round=round_index + 1)
        stop = time.perf_counter()
        matched.append(objective_at_rms(model, original_rms))
        paused += time.perf_counter() - stop
        if matched[-1] <= ORIGINAL_OBJECTIVE and not reached_matched:
            reached_matched.update(seconds=elapsed, round=round_index + 1)

    _, history = fit(model, schedule=args.schedule, rounds=args.rounds, iterations=args.iterations, callback=callback,
                     **weight_options(args.weights))
    emit(
        "fit_reference_walk",
        schedule=args.schedule,
        weights=args.weights,
        target_objective=ORIGINAL_OBJECTIVE,
        seconds_to_target=reached.get("seconds"),
        rounds_to_target=reached.get("round"),
        seconds_to_target_at_original_scale=reached_matched.get("seconds"),
        rounds_to_target_at_original_scale=reached_matched.get("round"),
        final_objective=history.final_objective,
        final_objective_at_original_scale=matched[-1],
        best_objective_at_original_scale=min(matched),
        original_latent_rms=original_rms,
        final_latent_rms=latent_rms(model),
        rounds=history.rounds,
        evaluations=history.evaluations,
        total_seconds=history.seconds - paused,
    )


if __name__ == "__main__":
    main()
