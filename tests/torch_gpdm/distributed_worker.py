"""One rank of the two-process runs in ``test_distributed.py`` (``RANK``, ``WORLD_SIZE``, ``MASTER_*`` set).

    python distributed_worker.py MODE DATA.npy OUT.pt    MODE: gradient | fit | die | early | early-dies

``early``: fit the first ``EARLY_FRAMES`` frames with early stopping on the rest (``RolloutError``).
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch

from torch_gpdm import GPDM, EarlyStopping, RolloutError
from torch_gpdm.distributed import DistributedError, init_from_environment, shard_model, sync_gradients
from torch_gpdm.training import fit

#: frames the early-stopping runs fit; the rest are the held-out piece their rollout check scores
EARLY_FRAMES = 120


def early_stopping_fit(data: np.ndarray, model_options: dict, distributed: bool):
    """The ``early`` run (also the single-process reference in the tests): ``(model, history)``."""
    model = GPDM(data[:EARLY_FRAMES], 2, **model_options)
    if distributed:
        shard_model(model)
    stopper = EarlyStopping(RolloutError([data[EARLY_FRAMES:]], [0]), every=2, patience=2)
    return fit(model, rounds=10, tol=0.0, early_stopping=stopper)


def _broken_score(model) -> float:
    raise RuntimeError("the scorer broke")


def main() -> int:
    mode, data, out = sys.argv[1:4]
    torch.set_num_threads(1)
    rank, _ = init_from_environment(timeout_s=30)
    model = GPDM(np.load(data), 2, inducing=12)
    shard_model(model)
    if mode == "gradient":
        model.update_w()
        value = model.neg_log_posterior()
        value.backward()
        sync_gradients(list(model.parameters()))
        if rank == 0:
            torch.save({"value": value.detach(), "w": model.w.detach(),
                        "grads": {n: p.grad for n, p in model.named_parameters()}}, out)
    elif mode == "fit":
        fit(model, rounds=4)
        if rank == 0:
            torch.save(model.state_dict(), out)
    elif mode == "early":
        model, history = early_stopping_fit(np.load(data), {"inducing": 12}, distributed=True)
        if rank == 0:
            torch.save({"state": model.state_dict(), "checks": history.validation, "best_round": history.best_round,
                        "stopped_early": history.stopped_early, "rounds": history.rounds}, out)
    elif mode == "early-dies":
        try:
            fit(model, rounds=4, early_stopping=EarlyStopping(_broken_score, every=1))
        except DistributedError as error:  # (a RuntimeError too: first)
            print(f"clear error: {error}", file=sys.stderr)
            torch.distributed.destroy_process_group()
            return 6
        except RuntimeError as error:
            print(f"rank {rank}: {error}", file=sys.stderr)
            torch.distributed.destroy_process_group()
            return 7
    elif mode == "die":
        if rank == 1:
            os._exit(3)  # gone before the first collective, as a crashed or killed rank is
        try:
            fit(model, rounds=4)
        except DistributedError as error:
            print(f"clear error: {error}", file=sys.stderr)
            # as the fit command does: leaving gloo's threads up at exit can abort the process
            torch.distributed.destroy_process_group()
            return 5
    torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
