"""Exact vs sparse GPDM as the data grow: seconds per objective + gradient, peak memory, time to converge.

Data: synthetic bat flights (``synthetic_bat_flight``, 1000 frames each, a new seed per flight)
concatenated to N frames, or with ``--real`` the real data in ``../shared/data``:

* ``cynopterus``: every Cynopterus trial at its full rate (about 1000 fps), the markers all six trials
  have on the wing's arm chain and the back (shoulder, elbow, wrist, fifth digit tip, lumbar),
  relative to the sternum marker and divided by their overall standard deviation; gaps of up to 10
  frames interpolated, the complete runs of at least 20 frames kept;
* ``cmu35``: the CMU-35 benchmark's 31 training sequences (2613 x 59), standardised as the benchmark
  does (``docs/cmu35-missing-data.md``).

Each configuration runs in its own process, so that its peak resident memory (``ru_maxrss``) is its
own. Prints one JSON line per configuration.

    python benchmarks/bench_scaling.py                          # per-evaluation table, N = 2k..40k
    python benchmarks/bench_scaling.py --converge 20000 --inducing 200   # a fit to convergence
    python benchmarks/bench_scaling.py --converge 20000 --score-rounds 10 50 100   # ... scored on a new flight
    python benchmarks/bench_scaling.py --converge 20000 --early-stopping 5 2       # ... stopped on another one
    python benchmarks/bench_scaling.py --converge 2000 --hold-dynamics --observation-noise 0.5   # ... some held
    python benchmarks/bench_scaling.py --held-out 2000 --inducing 200    # sparse vs exact on unseen frames
    python benchmarks/bench_scaling.py --real cmu35             # real data: per evaluation, exact and sparse
    python benchmarks/bench_scaling.py --real cmu35 --fit [--exact]      # real data: a fit to convergence
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np
import torch

from torch_gpdm import GPDM, EarlyStopping, ReconstructionError, fit
from torch_gpdm.datasets import load_bat_csv, load_cmu35, synthetic_bat_flight
from torch_gpdm.gauge import latent_rms
from torch_gpdm.validation import hide_channels

from _common import SHARED_DATA, emit, require

NAME = "scaling"
FLIGHT = 1000
EXACT_LIMIT = 5000  # beyond it the exact model's (N, N) matrices take several GB here
REAL = ("cynopterus", "cmu35")
#: the markers every Cynopterus trial has on the arm chain and the back, and the sternum they are taken from
CYNOPTERUS_MARKERS, CYNOPTERUS_ORIGIN = ["shdR", "elbR", "wstR", "t5R", "lmb"], "str"


def flights(n_frames: int, seed: int = 0) -> list[np.ndarray]:
    """Synthetic flights of ``FLIGHT`` frames (the last one shorter) totalling ``n_frames``."""
    sizes = [FLIGHT] * (n_frames // FLIGHT) + ([n_frames % FLIGHT] if n_frames % FLIGHT else [])
    return [np.asarray(synthetic_bat_flight(size, seed=seed + i).sequences[0]) for i, size in enumerate(sizes)]


def real_sequences(name: str) -> list[np.ndarray]:
    """The real data set ``name`` (one of ``REAL``, see the module docstring) as ``(T_i, D)`` sequences."""
    if name == "cmu35":
        bench = load_cmu35(require(SHARED_DATA / "cmu_mocap_walk" / "cmu35WalkJog.mat").parent)
        mean, sd = bench.mean, bench.sd
        return [(s - mean) / sd for s in bench.train]
    folder = require(SHARED_DATA / "bat_brown_aeml_kinematics")
    sequences = [run for path in sorted(folder.glob("BatData_Riskin_Cynopterus_*.csv"))
                 for run in sternum_relative_runs(path)]
    scale = np.vstack(sequences).std()
    return [s / scale for s in sequences]


def sternum_relative_runs(path) -> list[np.ndarray]:
    """One Cynopterus trial's ``CYNOPTERUS_MARKERS`` relative to the sternum, ``(T_i, 15)`` per run
    (gaps of up to 10 frames interpolated; the file's units)."""
    motion = load_bat_csv(path, markers=CYNOPTERUS_MARKERS + [CYNOPTERUS_ORIGIN], gaps="interpolate")
    runs = []
    for run in motion.sequences:
        xyz = np.asarray(run).reshape(len(run), -1, 3)
        runs.append((xyz[:, :-1] - xyz[:, -1:]).reshape(len(run), -1))
    return runs


def data_for(args) -> tuple[str, list[np.ndarray]]:
    """``(label, sequences)``: the real data set of ``--real``, else synthetic flights of ``frames`` frames."""
    if args.real:
        return args.real, real_sequences(args.real)
    n_frames = args.converge or args.frames[0]
    return "synthetic", flights(n_frames)


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def one_evaluation(label: str, sequences: list[np.ndarray], inducing: int | None) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(sequences, 3, inducing=inducing)
    times = []
    for _ in range(3):
        model.zero_grad()
        start = time.perf_counter()
        model.neg_log_posterior().backward()
        times.append(time.perf_counter() - start)
    return {"data": label, "frames": model.n_frames, "sequences": len(sequences), "channels": model.data_dim,
            "inducing": inducing, "seconds_per_evaluation": round(statistics.median(times), 4),
            "peak_rss_mb": round(peak_mb(), 1)}


#: seeds of the scored held-out flight and of the early-stopping check's flight (no fit trains on either)
TEST_SEED, CHECK_SEED = 999, 998


def held_out_flight(seed: int = TEST_SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A new synthetic flight (400 frames, a seed no fit uses) with its odd channels hidden over the second
    half: ``(observed (400, D) with NaN, noisy (400, D), clean (400, D))``; ``clean`` is the same flight
    without its 0.5 degree noise, the truth a model should recover."""
    noisy = np.asarray(synthetic_bat_flight(400, seed=seed).sequences[0])
    clean = np.asarray(synthetic_bat_flight(400, seed=seed, noise=0.0).sequences[0])
    observed = hide_channels(noisy, list(range(1, noisy.shape[1], 2)), 200).numpy()
    return observed, noisy, clean


def held_out_errors(model: GPDM, flight) -> dict:
    """RMS errors of ``model``'s reconstruction of the hidden entries of ``held_out_flight()``, against
    the noisy flight and against its noise-free truth."""
    from torch_gpdm.reconstruct import reconstruct_missing

    observed, noisy, clean = flight
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        filled = reconstruct_missing(model, observed).filled.numpy()
    hidden = np.isnan(observed)
    return {"rms": round(float(np.sqrt(((filled[hidden] - noisy[hidden]) ** 2).mean())), 4),
            "rms_to_noise_free": round(float(np.sqrt(((filled[hidden] - clean[hidden]) ** 2).mean())), 4)}


def noise_sd(kernel) -> float:
    """A kernel's noise standard deviation ``beta^-1/2``."""
    return float(f"{math.exp(-0.5 * float(kernel.log_params.detach()[kernel.names.index('beta')])):.4g}")


def hold(kernel, values: dict[str, float | None]) -> None:
    """Set ``kernel``'s parameters ``values`` (name -> value, ``None``: where it starts) and keep them there
    during a fit (``Kernel.fix``)."""
    with torch.no_grad():
        for name, value in values.items():
            if value is not None:
                kernel.log_params[kernel.names.index(name)] = math.log(value)
    kernel.fix(*values)


def converge(label: str, sequences: list[np.ndarray], inducing: int | None, rounds: int, tol: float,
             score_rounds: set[int] = frozenset(), early: tuple[int, int] | None = None,
             hold_dynamics: bool = False, observation_noise: float | None = None) -> dict:
    """A fit to convergence; in the rounds ``score_rounds`` (synthetic flights only) the held-out flight's
    errors and both kernels' noise standard deviations are recorded, with the clock stopped. ``early``
    ``(every, patience)``: early stopping on another held-out flight (its time counts), and the kept model
    scored on the first. ``hold_dynamics``: the dynamics kernel's hyperparameters stay at their initial
    values; ``observation_noise``: the observation noise is held at this standard deviation."""
    flight = held_out_flight() if score_rounds or early else None
    stopper = None
    if early:
        observed, noisy, _ = held_out_flight(CHECK_SEED)
        stopper = EarlyStopping(ReconstructionError([observed], [noisy]), every=early[0], patience=early[1])
    scores = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(sequences, 3, inducing=inducing)
        if hold_dynamics:
            hold(model.dyn_kernel, dict.fromkeys(model.dyn_kernel.names))
        if observation_noise is not None:
            hold(model.obs_kernel, {"beta": observation_noise ** -2})
        start = time.perf_counter()
        paused = 0.0

        def progress(round_index, objective):  # to stderr, so that a long run shows where it is
            nonlocal paused
            elapsed = time.perf_counter() - start - paused
            print(f"round {round_index + 1}: {objective:.4f} at {elapsed:.0f} s", file=sys.stderr, flush=True)
            if round_index + 1 in score_rounds:
                stop = time.perf_counter()
                scores.append({"round": round_index + 1, "fit_seconds": round(elapsed, 1),
                               "objective": round(objective, 1), "observation_noise_sd": noise_sd(model.obs_kernel),
                               "dynamics_noise_sd": noise_sd(model.dyn_kernel),
                               "latent_rms": round(latent_rms(model), 3),
                               **held_out_errors(model, flight)})
                paused += time.perf_counter() - stop

        history = fit(model, rounds=rounds, tol=tol, callback=progress, early_stopping=stopper).history
    record = {"data": label, "frames": model.n_frames, "inducing": inducing,
              "fit_seconds": round(time.perf_counter() - start - paused, 1),
              "rounds": history.rounds, "evaluations": history.evaluations, "converged": history.converged,
              "tol": tol, "objective": [round(history.objective[0], 2), round(history.final_objective, 2)],
              "peak_rss_mb": round(peak_mb(), 1)}
    if scores:
        record["held_out_by_round"] = scores
    if hold_dynamics or observation_noise is not None:
        record["held"] = {"dynamics": hold_dynamics, "observation_noise_sd": observation_noise}
    if stopper is not None:
        record.update(early_stopping={"every": early[0], "patience": early[1], "checks": history.validation,
                                      "kept_round": history.best_round, "stopped_early": history.stopped_early},
                      kept_model=held_out_errors(model, flight))
    return record


def held_out(n_frames: int, inducing: int, rounds: int) -> dict:
    """Both models fitted on ``n_frames`` frames; a new flight's second half of channels predicted from
    its first half (latents fitted under the dynamics, ``reconstruct_missing``), RMS error."""
    train = flights(n_frames)
    flight = held_out_flight()
    out = {"frames": n_frames, "inducing": inducing}
    for label, count in (("exact", None), ("sparse", inducing)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            model = GPDM(train, 3, inducing=count)
            start = time.perf_counter()
            fit(model, rounds=rounds)
            seconds = time.perf_counter() - start
        out[f"{label}_rms"] = held_out_errors(model, flight)["rms"]
        out[f"{label}_fit_seconds"] = round(seconds, 1)
    out["sparse_over_exact"] = round(out["sparse_rms"] / out["exact_rms"], 3)
    return out


def _child(args) -> None:
    torch.set_default_dtype(torch.float64)
    inducing = None if args.exact else args.inducing
    if args.held_out:
        record = held_out(args.held_out, args.inducing, args.rounds)
    elif args.converge or args.fit:
        record = converge(*data_for(args), inducing, args.rounds, args.tol, set(args.score_rounds),
                          tuple(args.early_stopping) if args.early_stopping else None, args.hold_dynamics,
                          args.observation_noise)
    else:
        record = one_evaluation(*data_for(args), inducing)
    print(json.dumps(record), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[2000, 5000, 10000, 20000, 40000])
    parser.add_argument("--inducing", type=int, default=200)
    parser.add_argument("--exact", action="store_true", help="with --converge or --fit: the exact model")
    parser.add_argument("--converge", type=int, help="fit this many frames to convergence instead")
    parser.add_argument("--real", choices=REAL, help="the real data set instead of synthetic flights")
    parser.add_argument("--fit", action="store_true", help="with --real: fit to convergence instead")
    parser.add_argument("--held-out", type=int, help="compare sparse and exact on a new flight after fitting this many")
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument("--score-rounds", type=int, nargs="+", default=[],
                        help="with --converge: after these rounds, reconstruct a held-out flight's hidden channels "
                             "(clock stopped) and record its errors, also against the noise-free flight")
    parser.add_argument("--early-stopping", type=int, nargs=2, metavar=("EVERY", "PATIENCE"),
                        help="with --converge: check the model on another held-out flight every EVERY rounds and "
                             "stop after PATIENCE checks without a better one (torch_gpdm.EarlyStopping)")
    parser.add_argument("--hold-dynamics", action="store_true",
                        help="with --converge: hold the dynamics kernel's hyperparameters where they start")
    parser.add_argument("--observation-noise", type=float, metavar="SD",
                        help="with --converge: hold the observation noise at this standard deviation")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.fit and not args.real:
        parser.error("--fit goes with --real (synthetic flights: --converge N)")
    if args.real and (args.converge or args.held_out):
        parser.error("--real takes --fit, not --converge or --held-out")
    if args.score_rounds and not args.converge:
        parser.error("--score-rounds goes with --converge (a held-out synthetic flight)")
    if args.early_stopping and (not args.converge or min(args.early_stopping) < 1):
        parser.error("--early-stopping EVERY PATIENCE goes with --converge, both >= 1")
    if (args.hold_dynamics or args.observation_noise is not None) and not args.converge:
        parser.error("--hold-dynamics and --observation-noise go with --converge")
    if args.observation_noise is not None and not args.observation_noise > 0:
        parser.error(f"--observation-noise must be > 0, got {args.observation_noise}")
    if any(r < 1 for r in args.score_rounds):
        parser.error(f"--score-rounds must be rounds >= 1, got {args.score_rounds}")
    if args.child:
        _child(args)
        return
    common = ["--inducing", str(args.inducing), "--rounds", str(args.rounds), "--tol", str(args.tol)]
    if args.real:
        common += ["--real", args.real]
    if args.score_rounds:
        common += ["--score-rounds", *map(str, args.score_rounds)]
    if args.early_stopping:
        common += ["--early-stopping", *map(str, args.early_stopping)]
    if args.hold_dynamics:
        common += ["--hold-dynamics"]
    if args.observation_noise is not None:
        common += ["--observation-noise", str(args.observation_noise)]
    if args.converge or args.fit:
        jobs = [(["--converge", str(args.converge)] if args.converge else ["--fit"]) + (["--exact"] if args.exact else [])]
    elif args.real:
        jobs = [["--exact"], []]
    elif args.held_out:
        jobs = [["--held-out", str(args.held_out)]]
    else:
        jobs = []
        for n_frames in args.frames:
            if n_frames <= EXACT_LIMIT:
                jobs.append(["--frames", str(n_frames), "--exact"])
            jobs.append(["--frames", str(n_frames)])
    for extra in jobs:
        done = subprocess.run([sys.executable, __file__, "--child", *common, *extra], stdout=subprocess.PIPE,
                              stderr=None if args.converge or args.fit else subprocess.PIPE, text=True)
        if done.returncode != 0:
            emit(NAME, failed=" ".join(extra), error=(done.stderr or "").strip().splitlines()[-1:])
            continue
        record = json.loads(done.stdout.strip().splitlines()[-1])
        model = "exact" if record.get("inducing") is None else "sparse"
        emit(NAME, model=model if not args.held_out else "exact vs sparse", **record)


if __name__ == "__main__":
    main()
