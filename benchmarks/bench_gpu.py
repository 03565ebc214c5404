"""The same fits on a CUDA GPU and on this CPU: seconds per objective + gradient, a short fit, peak memory.

Runs the exact GPDM (N = 2000, 5000) and the sparse one (M = 200; N = 5000, 20000, 40000) on synthetic
bat flights (as ``bench_scaling.py``), in float64 and float32, then a motion-prior query and a
trajectory sample on the GPU model, checking that every result stays on the device. Without a GPU it
prints one line saying so and exits 0, so it can sit in any benchmark run.

    python benchmarks/bench_gpu.py [--frames 5000 20000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch

from torch_gpdm import GPDM, fit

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
    args = parser.parse_args()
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
    from torch_gpdm.sampling import sample_trajectories

    samples = sample_trajectories(model, 20, samples=8, chains=4, warmup=10, n_steps=6, precondition="innovations")
    emit(NAME, check="sampling on the GPU", latents_device=str(samples.latents.device))


if __name__ == "__main__":
    main()
