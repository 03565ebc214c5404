"""The published CMU-35 missing-data benchmark (``../shared/docs/cmu35-missing-data.md``).

Protocol check: the two nearest-neighbour rows, which a correct representation and error code
reproduce to the printed digits. Then the GPDM: trained (sparse with ``--inducing M`` points, or exact
for M = 0; q=3, second order, linear+RBF, ``--rounds``) on the 31 training sequences, standardised;
the hidden columns of test rows 63-124 reconstructed by fitting the test sequence's latents to what
is observed under the dynamics (:func:`torch_gpdm.reconstruct.reconstruct_missing`), and scored like
every row (SC, RA). Prints one JSON line per (method, part) with the published values beside, and
``--save DIR`` writes the
GPDM's reconstructed hidden entries as ``leg.npy`` (62 x 7) and ``body.npy`` (62 x 30), radians,
in the benchmark's column order. ``--vgpds`` adds VGPDS (:mod:`torch_gpdm.variational`: the
latents integrated out under a temporal GP prior) with the test frames' latents inferred per frame
and then under the temporal prior, for each of ``--vgpds-seeds`` and their ensemble; with ``--save``
each model's entries (the second's) go to ``vgpds_seed{S}_leg.npy`` and ``vgpds_seed{S}_body.npy``,
and the trained model to ``vgpds_seed{S}.pt``; ``--vgpds-load DIR`` scores the models saved there
instead of training them. Every reconstruction is also scored with the test sequence's offset from
the model added (``offset``: :func:`torch_gpdm.reconstruct.sequence_offset`, from the residuals on
the observed entries, so for a hidden column from its 62 context frames); with ``--save`` those
entries go to ``{name}_offset.npy`` beside the others. With several seeds and ``--vgpds-validate``,
each model is also scored on a validation the task allows (its columns hidden from test row 32 on,
scored on rows 32-62, which are observed), and two more rows choose by it: the seed with the best
validation SC, and the seeds weighted by 1 / validation SC.

    python benchmarks/bench_cmu35_missing.py [--rounds 50] [--inducing 200 0] [--save DIR]
        [--vgpds [--vgpds-latent-dim 6] [--vgpds-inducing 100] [--vgpds-iterations 1000] [--vgpds-seeds 0 2]
         [--vgpds-load DIR] [--vgpds-validate]]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from torch_gpdm import GPDM, fit
from torch_gpdm.datasets.cmu35 import (
    FIRST_HIDDEN_ROW,
    HIDDEN,
    NEAREST_NEIGHBOUR_DIGITS,
    PUBLISHED,
    angle_errors,
    load_cmu35,
    nearest_neighbour,
)
from torch_gpdm.files import atomic_write
from torch_gpdm.reconstruct import reconstruct_missing
from torch_gpdm.variational import VGPDS
from torch_gpdm.variational import reconstruct_missing as vgpds_reconstruct

from _common import SHARED_DATA, emit, require

NAME = "cmu35_missing"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=50, help="training rounds of the GPDM (10 L-BFGS steps each)")
    parser.add_argument("--latent-dim", type=int, default=3)
    parser.add_argument("--inducing", type=int, nargs="*", default=[200],
                        help="inducing points of the sparse GPDMs to run; 0 is the exact GPDM (slow here: ~1.7 s "
                             "per objective evaluation at N=2613); none: no GPDM")
    parser.add_argument("--balance", default="1", help="dynamics weight (a number or 'auto')")
    parser.add_argument("--save", type=Path, help="folder for leg.npy and body.npy (the first model's hidden entries)")
    parser.add_argument("--vgpds", action="store_true", help="also train and score VGPDS")
    parser.add_argument("--vgpds-latent-dim", type=int, default=6)
    parser.add_argument("--vgpds-inducing", type=int, default=100)
    parser.add_argument("--vgpds-iterations", type=int, default=1000)
    parser.add_argument("--vgpds-temporal-lengthscale", type=float, default=5.0, help="initial, in frames")
    parser.add_argument("--vgpds-fixed-noise", type=int, default=200, help="iterations with the noise fixed first")
    parser.add_argument("--vgpds-seeds", type=int, nargs="+", default=[0],
                        help="seeds of the inducing inputs' subsets: one model each, and with several, the rows of "
                             "their ensemble (the hidden entries averaged over the models)")
    parser.add_argument("--vgpds-validate", action="store_true",
                        help="with several seeds, also the rows that choose among them by a validation on the test "
                             "sequence's observed rows")
    parser.add_argument("--vgpds-load", type=Path,
                        help="score the models vgpds_seed{S}.pt saved in this folder (by --save) instead of training")
    args = parser.parse_args()
    if min(args.vgpds_latent_dim, args.vgpds_inducing, args.vgpds_iterations) < 1:
        parser.error("--vgpds-latent-dim, --vgpds-inducing and --vgpds-iterations must be >= 1")
    if args.vgpds_validate and len(args.vgpds_seeds) < 2:
        parser.error("--vgpds-validate chooses among models: give several --vgpds-seeds")
    if args.vgpds_load is not None:
        missing = [str(_vgpds_path(args.vgpds_load, seed)) for seed in args.vgpds_seeds
                   if not _vgpds_path(args.vgpds_load, seed).is_file()]
        if missing:
            parser.error(f"--vgpds-load: no saved model {', '.join(missing)}")
        if args.save is not None and args.save.resolve() == args.vgpds_load.resolve():
            parser.error("--save must not be the --vgpds-load folder (it would write over the models it reads)")
    torch.set_default_dtype(torch.float64)
    bench = load_cmu35(require(SHARED_DATA / "cmu_mocap_walk" / "cmu35WalkJog.mat").parent)
    truth = bench.test[FIRST_HIDDEN_ROW:]
    for space, method in (("standardised", "nearest neighbour, standardised space"),
                          ("angle", "nearest neighbour, angle space")):
        for part, hidden in HIDDEN.items():
            errors = angle_errors(truth[:, hidden], nearest_neighbour(bench, part, space), hidden, bench.scale)
            digits = NEAREST_NEIGHBOUR_DIGITS[space][part]
            emit(NAME, method=method, part=part, SC=round(errors["SC"], 3), RA=round(errors["RA"], 3),
                 published={"SC": digits[0], "RA": digits[1]},
                 reproduced=bool((round(errors["SC"], 3), round(errors["RA"], 3)) == digits))

    mean, sd = bench.mean, bench.sd
    balance = args.balance if args.balance == "auto" else float(args.balance)
    for index, inducing in enumerate(args.inducing):
        label = f"GPDM q={args.latent_dim} " + ("(exact)" if inducing == 0 else f"(sparse, M={inducing})")
        began = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            model = GPDM([torch.as_tensor((s - mean) / sd) for s in bench.train], latent_dim=args.latent_dim,
                         order=2, kernel="linear+rbf", inducing=inducing or None)
            result = fit(model, balance=balance, rounds=args.rounds, iterations=10)
        emit(NAME, stage="train", method=label, frames=model.n_frames, dims=model.data_dim,
             rounds=result.history.rounds, evaluations=result.history.evaluations,
             seconds=round(time.perf_counter() - began, 1))
        standardised = (bench.test - mean) / sd
        # The bound on what inferring latents from part of the columns can give: latents fitted
        # to every column of the test frames, the hidden ones then read off the observation map.
        every_column = reconstruct_missing(result.model, standardised, dynamics=False).mean.numpy()
        for part, hidden in HIDDEN.items():
            predicted = every_column[FIRST_HIDDEN_ROW:][:, hidden] * sd[hidden] + mean[hidden]
            errors = angle_errors(truth[:, hidden], predicted, hidden, bench.scale)
            emit(NAME, method=label, latents="fitted to every column (a bound, not a result)", part=part,
                 SC=round(errors["SC"], 3), RA=round(errors["RA"], 3))
        for part, hidden in HIDDEN.items():
            observed = standardised.copy()
            observed[FIRST_HIDDEN_ROW:, hidden] = np.nan
            began = time.perf_counter()
            # each frame's latent fitted on its own, then (from there) under the dynamics as well
            per_frame = reconstruct_missing(result.model, observed, dynamics=False, offset=True)
            with_dynamics = reconstruct_missing(result.model, observed, start=per_frame.latents, offset=True)
            seconds = round(time.perf_counter() - began, 1)
            for how, reconstruction in (("per frame", per_frame), ("with dynamics", with_dynamics)):
                for offset, predicted in _hidden_entries(reconstruction, hidden, mean, sd):
                    _emit_scores(bench, truth, part, predicted, method=label, latents=how, offset=offset,
                                 balance=balance, objective=round(reconstruction.objective, 2), seconds=seconds)
                    if args.save and index == 0 and how == "with dynamics":
                        _save(args.save / (f"{part}_offset.npy" if offset else f"{part}.npy"), predicted)

    if args.vgpds:
        runs = {seed: run_vgpds(args, bench, truth, seed) for seed in args.vgpds_seeds}
        if len(runs) > 1:
            settings = ("loaded" if args.vgpds_load is not None
                        else f"q={args.vgpds_latent_dim}, M={args.vgpds_inducing}")
            label = f"VGPDS ({settings}), ensemble of seeds {args.vgpds_seeds}"
            for key in next(iter(runs.values()))[0]:
                part, how, offset = key
                predicted = np.mean([entries[key] for entries, _ in runs.values()], axis=0)
                _emit_scores(bench, truth, part, predicted, method=label, latents=how, offset=offset)
            if args.vgpds_validate:
                _emit_validated(bench, truth, runs, settings)


def _save(path: Path, values: np.ndarray) -> None:
    atomic_write(path, lambda stream: np.save(stream, values))


def _vgpds_path(folder: Path, seed: int) -> Path:
    return folder / f"vgpds_seed{seed}.pt"


def _hidden_entries(reconstruction, hidden, mean, sd, rows=slice(FIRST_HIDDEN_ROW, None)):
    """``(offset, entries)``: the hidden entries of the test ``rows`` (radians) of a reconstruction made
    with ``offset=True``, without and with the sequence's offset (it leaves the latents as they are)."""
    model_mean = reconstruction.mean
    for offset, values in ((False, model_mean), (True, model_mean + reconstruction.offset)):
        yield offset, values.numpy()[rows][:, hidden] * sd[hidden] + mean[hidden]


def _emit_scores(bench, truth, part: str, predicted: np.ndarray, **fields) -> None:
    """One JSON row: SC and RA of ``predicted`` (the hidden entries of ``part``, radians) against
    ``truth``, and whether SC meets the best published row."""
    hidden = HIDDEN[part]
    errors = angle_errors(truth[:, hidden], predicted, hidden, bench.scale)
    best = min(v[part][0] for v in PUBLISHED.values())
    emit(NAME, **fields, part=part, SC=round(errors["SC"], 3), RA=round(errors["RA"], 3), target_SC=best,
         met=bool(errors["SC"] <= best))


def _emit_validated(bench, truth, runs: dict, settings: str) -> None:
    """The rows of the models chosen by their validation SC (:func:`_validation_sc`), per part: the single
    best model, and all of them averaged with weights 1 / validation SC."""
    for part in HIDDEN:
        key = (part, "under the temporal prior", True)
        scores = {seed: validation[part] for seed, (_, validation) in runs.items()}
        best = min(scores, key=scores.get)
        weights = {seed: 1.0 / score for seed, score in scores.items()}
        weighted = sum(weights[seed] * entries[key] for seed, (entries, _) in runs.items()) / sum(weights.values())
        rounded = {str(seed): round(score, 3) for seed, score in scores.items()}
        for label, predicted in ((f"the seed with the best validation SC ({best})", runs[best][0][key]),
                                 ("seeds weighted by 1 / validation SC", weighted)):
            _emit_scores(bench, truth, part, predicted, method=f"VGPDS ({settings}), {label}", latents=key[1],
                         offset=True, validation_SC=rounded)


def _validation_sc(model, standardised: np.ndarray, part: str, bench) -> float:
    """SC of ``model`` on the test sequence's own observed rows: the part's columns hidden from row
    ``FIRST_HIDDEN_ROW // 2`` on, reconstructed by the benchmark's inference (temporal prior, offset), and
    scored on the context rows among them, whose truth is observed. Uses nothing the task hides."""
    hidden, first = HIDDEN[part], FIRST_HIDDEN_ROW // 2
    observed = standardised.copy()
    observed[first:, hidden] = np.nan
    reconstruction = vgpds_reconstruct(model, observed, temporal=True, offset=True)
    rows = slice(first, FIRST_HIDDEN_ROW)
    predicted = dict(_hidden_entries(reconstruction, hidden, bench.mean, bench.sd, rows))[True]
    return angle_errors(bench.test[first:FIRST_HIDDEN_ROW][:, hidden], predicted, hidden, bench.scale)["SC"]


def run_vgpds(args, bench, truth, seed: int) -> tuple[dict, dict]:
    """Train VGPDS on the standardised training sequences (or load it) and score both test-time inferences;
    returns the hidden entries ``{(part, how, offset): (62, |hidden|)}``, radians, and the
    validation SC of each part with ``--vgpds-validate`` (:func:`_validation_sc`; else empty)."""
    mean, sd = bench.mean, bench.sd
    began = time.perf_counter()
    if args.vgpds_load is not None:
        model = VGPDS.load(_vgpds_path(args.vgpds_load, seed))
        label = f"VGPDS q={model.latent_dim} (M={model.inducing_inputs.shape[0]}, seed {seed}, loaded)"
        with torch.no_grad():
            bound = float(model.bound())
        emit(NAME, stage="load", method=label, path=str(_vgpds_path(args.vgpds_load, seed)), bound=round(bound, 1))
    else:
        label = f"VGPDS q={args.vgpds_latent_dim} (M={args.vgpds_inducing}, seed {seed})"
        model = VGPDS([torch.as_tensor((s - mean) / sd) for s in bench.train], latent_dim=args.vgpds_latent_dim,
                      inducing=args.vgpds_inducing, temporal_lengthscale=args.vgpds_temporal_lengthscale,
                      seed=seed)
        history = model.fit(args.vgpds_iterations, fixed_noise_iterations=args.vgpds_fixed_noise)
        emit(NAME, stage="train", method=label, frames=model.n_frames, evaluations=history.evaluations,
             bound=round(history.bound[-1], 1), seconds=round(time.perf_counter() - began, 1),
             lengthscales=[round(v, 2) for v in torch.exp(model.log_lengthscales).tolist()],
             temporal_lengthscale=round(float(torch.exp(model.log_temporal_lengthscale.detach())), 2))
        if args.save:
            model.save(_vgpds_path(args.save, seed))
    standardised = (bench.test - mean) / sd
    entries = {}
    for part, hidden in HIDDEN.items():
        observed = standardised.copy()
        observed[FIRST_HIDDEN_ROW:, hidden] = np.nan
        for temporal, how in ((False, "per frame"), (True, "under the temporal prior")):
            began = time.perf_counter()
            reconstruction = vgpds_reconstruct(model, observed, temporal=temporal, offset=True)
            seconds = round(time.perf_counter() - began, 1)
            for offset, predicted in _hidden_entries(reconstruction, hidden, mean, sd):
                entries[part, how, offset] = predicted
                _emit_scores(bench, truth, part, predicted, method=label, latents=how, offset=offset, seconds=seconds)
                if args.save and temporal:
                    _save(args.save / f"vgpds_seed{seed}_{part}{'_offset' if offset else ''}.npy", predicted)
    validation = {}
    if args.vgpds_validate:
        for part in HIDDEN:
            validation[part] = _validation_sc(model, standardised, part, bench)
            emit(NAME, stage="validation", method=label, part=part, validation_SC=round(validation[part], 3))
    return entries, validation


if __name__ == "__main__":
    main()
