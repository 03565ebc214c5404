"""Fit the reference walk from the original initialisation and time it to the original's objective.

The original MATLAB code reaches -3549.27 after 100 x 10 SCG iterations (34 s on the 2-core
machine). We fit the same ``Y`` (3 latent dims, second order, velocity output, linear+RBF,
lambda 1) from the same initialisation with L-BFGS and record when the objective first
reaches that value, and where the full run ends.

The objective also falls, with no change in the model, as the latents shrink (``torch_gpdm.gauge``:
about q Np = 384 per e-fold here), so each round is also scored at the original's latent scale:
the objective of the equivalent model whose latents have the root mean square of the original's
fitted ``X``. Those evaluations are instrumentation: the clock stops during them.

The fit's path is chaotic at round-off: another CPU, or a change that only reorders floating-point
sums, sends it elsewhere. ``--perturb K`` therefore also fits from ``K`` starts that differ from the
original initialisation by a relative ``--perturb-scale`` (default 1e-13) of noise in each latent
coordinate, and ends with a summary line: how many of the ``K + 1`` paths reach the target, in how
many rounds and seconds, and where they end.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from torch_gpdm import GPDM
from torch_gpdm.gauge import latent_rms, objective_at_rms
from torch_gpdm.training import WEIGHT_MODES, fit, weight_options

from _common import SHARED_DATA, emit, perturb_latents, require, spread

ORIGINAL_OBJECTIVE = -3549.27


def fit_once(data, args, perturbation_seed: int | None) -> dict:
    """One fit from the original initialisation (``perturbation_seed`` None) or a perturbed copy of it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the reference Y has 4 constant columns
        model = GPDM(data["Y"], 3, center=False)
    if perturbation_seed is not None:
        perturb_latents(model, perturbation_seed, args.perturb_scale)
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
    return dict(
        perturbation_seed=perturbation_seed,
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--schedule", default="joint")
    parser.add_argument("--weights", choices=tuple(WEIGHT_MODES), default="closed-form",
                        help="how w is fitted (torch_gpdm.training.fit's update_w and learn_w)")
    parser.add_argument("--perturb", type=int, default=0, metavar="K",
                        help="also fit from K perturbed starts (seeds 1..K) and print a summary line")
    parser.add_argument("--perturb-scale", type=float, default=1e-13,
                        help="relative size of the perturbation of each initial latent coordinate")
    args = parser.parse_args()
    if args.perturb < 0 or not args.perturb_scale > 0:
        parser.error("--perturb must be >= 0 and --perturb-scale > 0")
    data = np.load(require(SHARED_DATA / "wang_gpdm_reference" / "example_model.npz"))
    runs = []
    for seed in [None] + list(range(1, args.perturb + 1)):
        runs.append(fit_once(data, args, seed))
        emit("fit_reference_walk", schedule=args.schedule, weights=args.weights, target_objective=ORIGINAL_OBJECTIVE,
             **runs[-1])
    if args.perturb:
        emit("fit_reference_walk_paths", schedule=args.schedule, weights=args.weights, paths=len(runs),
             perturb_scale=args.perturb_scale,
             **{key: spread([run[key] for run in runs]) for key in (
                 "rounds_to_target", "seconds_to_target", "rounds_to_target_at_original_scale",
                 "seconds_to_target_at_original_scale", "final_objective", "final_objective_at_original_scale")})


if __name__ == "__main__":
    main()
