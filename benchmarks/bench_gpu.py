"""The same fits on a CUDA GPU and on this CPU: seconds per objective + gradient, a short fit, peak memory.

Runs the exact GPDM (N = 2000, 5000) and the sparse one (M = 200; N = 5000, 20000, 40000) on synthetic
bat flights (as ``bench_scaling.py``), in float64 and float32. Then every other operation on a small
exact and a small sparse GPU model (mean prediction, stochastic simulation, a motion-prior step,
missing-data reconstruction, a fit with early stopping, trajectory and hyperparameter sampling by HMC
and emcee, a checkpoint round trip), one line each: the device its result is on, or the error it
raised. Without a GPU it prints one line saying so and exits 0, so it can sit in any benchmark run.

    python benchmarks/bench_gpu.py [--frames 5000 20000] [--rounds 5]
    python benchmarks/bench_gpu.py --checks-on-cpu      # the per-operation checks alone, on the CPU
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch

from torch_gpdm import GPDM, EarlyStopping, ReconstructionError, fit, mean_trajectory, reconstruct_missing, simulate
from torch_gpdm.validation import hide_channels

from _common import emit
from bench_scaling import flights

NAME = "gpu"


def _seconds_per_evaluation(model) -> float:
    times = []
    for _ in range(4):
        model.zero_grad()
        torch.cuda.synchronize()
        start = time.perf_counter()
        model.neg_log_posterior().backward()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[2000, 5000, 20000, 40000])
    parser.add_argument("--inducing", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--checks-on-cpu", action="store_true",
                        help="only the per-operation checks, on this CPU (a dry run of the script's checks)")
    args = parser.parse_args()
    if args.checks_on_cpu:
        for inducing in (None, 50):
            device_checks(torch.device("cpu"), inducing)
        return
    if not torch.cuda.is_available():
        emit(NAME, skipped="no CUDA device on this machine (torch.cuda.is_available() is False)")
        return
    device = torch.device("cuda")
    for n_frames in args.frames:
        data = [torch.as_tensor(seq) for seq in flights(n_frames)]
        for inducing in ([None] if n_frames <= 5000 else []) + [args.inducing]:
            for dtype in (torch.float64, torch.float32):
                torch.cuda.reset_peak_memory_stats()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    model = GPDM([seq.to(dtype) for seq in data], 3, inducing=inducing, device=device, dtype=dtype)
                    per_eval = _seconds_per_evaluation(model)
                    start = time.perf_counter()
                    history = fit(model, rounds=args.rounds).history
                    torch.cuda.synchronize()
                    seconds = time.perf_counter() - start
                on_device = model.X.device.type == "cuda" and model.project(model.X[:5])[0].device.type == "cuda"
                emit(NAME, frames=n_frames, inducing=inducing, dtype=str(dtype).removeprefix("torch."),
                     device=torch.cuda.get_device_name(), seconds_per_evaluation=round(per_eval, 4),
                     fit_seconds=round(seconds, 2), rounds=history.rounds, evaluations=history.evaluations,
                     final_objective=history.final_objective, peak_gpu_mb=round(torch.cuda.max_memory_allocated()
                                                                               / 2**20, 1), results_on_gpu=on_device)
    for inducing in (None, 50):
        device_checks(device, inducing)


def device_checks(device: torch.device, inducing: int | None) -> None:
    """Every operation but the fit on a small model on ``device`` (600 frames; ``inducing`` M or exact),
    one line each: the device of its result, or the error it raised (the checks go on)."""
    from torch_gpdm.sampling import sample_hyperparameters, sample_trajectories

    flight = torch.as_tensor(flights(1000)[0]).to(device)
    train, new = flight[:600], flight[600:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(train, 3, inducing=inducing, device=device)
        fit(model, rounds=3)
    observed = hide_channels(new, [1, 3, 5], 200)
    latents = model.X.detach()
    with tempfile.TemporaryDirectory() as folder:
        checks = {
            "mean prediction": lambda: mean_trajectory(model, 20),
            "stochastic simulation": lambda: simulate(model, 20, samples=4),
            "motion-prior step": lambda: model.motion_prior().one_step(latents[-1:], latents[-2:-1])[0],
            "missing-data reconstruction": lambda: reconstruct_missing(model, observed, rounds=2).filled,
            "fit with early stopping": lambda: fit(model, rounds=2, early_stopping=EarlyStopping(
                ReconstructionError([observed], [new], rounds=2), every=1, patience=1)).model.X,
            "trajectory sampling (HMC)": lambda: sample_trajectories(model, 20, samples=4, chains=2, warmup=5,
                                                                     n_steps=4, precondition="innovations").latents,
            "hyperparameter sampling (HMC)": lambda: sample_hyperparameters(model, 4, chains=2, warmup=4,
                                                                            n_steps=3)[1].samples,
            "hyperparameter sampling (emcee)": lambda: sample_hyperparameters(model, 4, method="emcee",
                                                                              warmup=4)[1].samples,
            "checkpoint round trip": lambda: _reloaded(model, Path(folder) / "model.pt", device).X,
        }
        for check, run in checks.items():
            try:
                result = run()
                emit(NAME, check=check, inducing=inducing, result_device=str(result.device),
                     on_device=result.device.type == device.type)
            except Exception as error:  # a benchmark reports each failure and goes on to the next check
                emit(NAME, check=check, inducing=inducing, error=f"{type(error).__name__}: {error}"[:300])


def _reloaded(model: GPDM, path: Path, device: torch.device) -> GPDM:
    model.save(path)
    return GPDM.load(path, map_location=device)


if __name__ == "__main__":
    main()
