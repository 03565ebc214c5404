"""One rank of the two-process runs in ``test_distributed.py`` (``RANK``, ``WORLD_SIZE``, ``MASTER_*`` set).

    python distributed_worker.py MODE DATA.npy OUT.pt    MODE: gradient | fit | die
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch

from torch_gpdm import GPDM
from torch_gpdm.distributed import DistributedError, init_from_environment, shard_model, sync_gradients
from torch_gpdm.training import fit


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
