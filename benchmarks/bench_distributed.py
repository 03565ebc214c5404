"""Data-parallel training on this machine: one process against several, on the same sparse GPDM.

Synthetic bat flights concatenated to N frames (as ``bench_scaling.py``), sparse (M = 200), q = 3. For each
layout (processes x threads per process) it measures the median seconds per objective + gradient (the
gradients summed across ranks, as a fit does) and, with ``--fit``, a fit with early stopping: every
``EVERY`` rounds rank 0 scores the model on a held-out flight (``bench_scaling``'s check flight) and the
fit keeps its best check; the kept model is then scored on another new flight (the test flight), with
the clock stopped. The ranks run as torchrun would start them (``RANK``, ``WORLD_SIZE``, ``MASTER_*``).

    python benchmarks/bench_distributed.py                          # per evaluation, N = 20,000: 1x2, 1x1, 2x1
    python benchmarks/bench_distributed.py --fit --early-stopping 5 2   # ... and a fit that stops on held-out data
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
import warnings

import torch

from torch_gpdm import GPDM, EarlyStopping, ReconstructionError, fit
from torch_gpdm.distributed import init_from_environment, shard_model, sync_gradients

from _common import emit
from bench_scaling import CHECK_SEED, flights, held_out_errors, held_out_flight, peak_mb

NAME = "distributed"
#: (processes, threads per process): the machine's two cores used by one process, by one thread, and by two ranks
LAYOUTS = ((1, 2), (1, 1), (2, 1))


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _rank(args) -> None:
    """One rank (or the only process): build, shard, time, optionally fit; rank 0 prints one JSON line."""
    torch.set_num_threads(args.threads)
    rank, world = init_from_environment(timeout_s=600)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(flights(args.frames), 3, inducing=args.inducing)
    if world > 1:
        shard_model(model)
    params = list(model.parameters())
    times = []
    for _ in range(args.evaluations):
        model.zero_grad()
        start = time.perf_counter()
        model.neg_log_posterior().backward()
        sync_gradients(params)
        times.append(time.perf_counter() - start)
    record = {"frames": model.n_frames, "inducing": args.inducing, "processes": world,
              "threads_per_process": args.threads, "seconds_per_evaluation": round(statistics.median(times[1:]), 4)}
    if args.fit:
        observed, noisy, _ = held_out_flight(CHECK_SEED)
        every, patience = args.early_stopping
        stopper = EarlyStopping(ReconstructionError([observed], [noisy]), every=every, patience=patience)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            start = time.perf_counter()
            history = fit(model, rounds=args.rounds, early_stopping=stopper).history
            record.update(fit_seconds=round(time.perf_counter() - start, 1), rounds=history.rounds,
                          evaluations=history.evaluations, kept_round=history.best_round,
                          checks=[[r, round(v, 4)] for r, v in history.validation])
            if rank == 0:
                record["kept_model"] = held_out_errors(model, held_out_flight())
    record["peak_rss_mb_this_rank"] = round(peak_mb(), 1)
    if world > 1:
        torch.distributed.destroy_process_group()
    if rank == 0:
        print(json.dumps(record), flush=True)


def _launch(args, processes: int, threads: int) -> dict | None:
    command = [sys.executable, __file__, "--rank", "--threads", str(threads), "--frames", str(args.frames),
               "--inducing", str(args.inducing), "--evaluations", str(args.evaluations), "--rounds", str(args.rounds)]
    if args.fit:
        command += ["--fit", "--early-stopping", *map(str, args.early_stopping)]
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()), "WORLD_SIZE": str(processes),
           "OMP_NUM_THREADS": str(threads)}
    procs = [subprocess.Popen(command, env={**env, "RANK": str(rank), "LOCAL_RANK": str(rank)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for rank in range(processes)]
    outputs = [proc.communicate() for proc in procs]
    if any(proc.returncode for proc in procs):
        emit(NAME, failed=f"{processes} x {threads}", error=[err.strip().splitlines()[-1:] for _, err in outputs])
        return None
    return json.loads(outputs[0][0].strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--inducing", type=int, default=200)
    parser.add_argument("--evaluations", type=int, default=6, help="timed evaluations (the first is not counted)")
    parser.add_argument("--fit", action="store_true", help="also a fit with early stopping (--early-stopping)")
    parser.add_argument("--early-stopping", type=int, nargs=2, default=[5, 2], metavar=("EVERY", "PATIENCE"))
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--rank", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.frames < 2 or args.inducing < 1 or args.evaluations < 2 or args.rounds < 1 or min(args.early_stopping) < 1:
        parser.error("need --frames >= 2, --inducing >= 1, --evaluations >= 2, --rounds >= 1, --early-stopping >= 1")
    if args.rank:
        _rank(args)
        return
    for processes, threads in LAYOUTS:
        record = _launch(args, processes, threads)
        if record is not None:
            emit(NAME, **record)


if __name__ == "__main__":
    main()
