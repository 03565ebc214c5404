"""Fit the reference walk from the original initialisation and time it to the original's objective.

The original MATLAB code reaches -3549.27 after 100 x 10 SCG iterations (34 s on the 2-core
machine). We fit the same ``Y`` (3 latent dims, second order, velocity output, linear+RBF,
lambda 1) from the same initialisation with L-BFGS and record when the objective first
reaches that value, and where the full run ends.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from torch_gpdm import GPDM
from torch_gpdm.training import fit

from _common import SHARED_DATA, emit, require

ORIGINAL_OBJECTIVE = -3549.27


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--schedule", default="joint")
    args = parser.parse_args()
    data = np.load(require(SHARED_DATA / "wang_gpdm_reference" / "example_model.npz"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the reference Y has 4 constant columns
        model = GPDM(data["Y"], 3, center=False)
    start = time.perf_counter()
    reached = {}

    def callback(round_index, objective):
        if objective <= ORIGINAL_OBJECTIVE and "seconds" not in reached:
            reached.update(seconds=time.perf_counter() - start, round=round_index + 1)

    _, history = fit(model, schedule=args.schedule, rounds=args.rounds, iterations=args.iterations, callback=callback)
    emit(
        "fit_reference_walk",
        schedule=args.schedule,
        target_objective=ORIGINAL_OBJECTIVE,
        seconds_to_target=reached.get("seconds"),
        rounds_to_target=reached.get("round"),
        final_objective=history.final_objective,
        rounds=history.rounds,
        evaluations=history.evaluations,
        total_seconds=history.seconds,
    )


if __name__ == "__main__":
    main()
