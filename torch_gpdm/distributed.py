"""Data-parallel training of a sparse GPDM on ``torch.distributed`` (gloo on CPU, NCCL on GPU).

The collapsed bound (:mod:`torch_gpdm.sparse`) is a function of sums over frames (and over dynamics
pairs): each rank computes those sums over its own contiguous share of the frames and pairs, one
``all_reduce`` adds them, and every rank finishes the same objective. The latents ``(N, q)`` and the
hyperparameters are small and replicated; what is split is the cost, the ``(M, N)`` cross-kernels
and their products, O(N M^2 / world) per rank. Gradients are summed across ranks (:func:`sync_gradients`),
so every rank's L-BFGS takes the same step and the ranks stay identical, and the fitted model is the
one a single process fits, to round-off.

Backward of the summing ``all_reduce`` is another ``all_reduce`` of the gradient (every rank holds the
same objective), which makes each rank's gradient ``world`` times its share; :func:`sync_gradients`
sums and divides by ``world``.

Early stopping works across ranks too: every rank holds the whole model, so rank 0 alone scores it on
the held-out data and broadcasts the score (:class:`RankZeroScore`), and every rank makes the same
decision and keeps the same round.

Launch with torchrun: ``torchrun --nproc-per-node 2 -m torch_gpdm.app fit DATA --inducing 256 --out m.pt``.
"""

from __future__ import annotations

import datetime
import math
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from .errors import GPDMNumericalError

#: how long a collective waits for a rank before it fails (a rank that died, or never started)
DEFAULT_TIMEOUT_S = 120.0


class DistributedError(RuntimeError):
    """Another rank failed, left, or could not be reached; the message says which and what to try."""


def environment_world_size() -> int:
    """``WORLD_SIZE`` as torchrun sets it (1 when not launched by it)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise DistributedError(f"WORLD_SIZE is {os.environ['WORLD_SIZE']!r}, not a number of processes") from None


def init_from_environment(*, backend: str | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
                          device: torch.device | str = "cpu") -> tuple[int, int]:
    """Join the process group that torchrun (or ``RANK``/``WORLD_SIZE``/``MASTER_ADDR``/``MASTER_PORT``)
    describes; ``(rank, world)``. gloo for CPU tensors, NCCL for CUDA ones unless ``backend`` says."""
    world = environment_world_size()
    if world <= 1:
        return 0, 1
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    missing = [name for name in ("RANK", "MASTER_ADDR", "MASTER_PORT") if name not in os.environ]
    if missing:
        raise DistributedError(f"WORLD_SIZE={world} but {', '.join(missing)} unset: launch with torchrun "
                               "(torchrun --nproc-per-node N -m torch_gpdm.app fit ...)")
    backend = backend or ("nccl" if torch.device(device).type == "cuda" else "gloo")
    try:
        dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    except Exception as error:  # the store raises several types for a rank that cannot connect
        raise DistributedError(
            f"rank {os.environ.get('RANK')} of {world} could not join the process group at "
            f"{os.environ.get('MASTER_ADDR')}:{os.environ.get('MASTER_PORT')} within {timeout_s:g} s "
            f"({type(error).__name__}: {error}); check that every rank was started and the address is reachable"
        ) from None
    return dist.get_rank(), dist.get_world_size()


def _share(count: int, rank: int, world: int) -> slice:
    """Rank ``rank``'s contiguous share of ``count`` rows (sizes differ by at most one)."""
    base, extra = divmod(count, world)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (1 if rank < extra else 0))


class _SumAcrossRanks(torch.autograd.Function):
    @staticmethod
    def forward(ctx, flat):
        total = flat.clone()
        _collective(dist.all_reduce, total)
        return total

    @staticmethod
    def backward(ctx, grad):
        total = grad.clone()
        _collective(dist.all_reduce, total)
        return total


def _collective(operation, tensor) -> None:
    try:
        operation(tensor)
    except Exception as error:  # gloo/NCCL raise RuntimeError subclasses that name sockets, not ranks
        raise DistributedError(
            f"a collective across the {dist.get_world_size()} ranks failed on rank {dist.get_rank()}: another rank "
            f"died, was stopped, or timed out ({type(error).__name__}: {str(error).splitlines()[0][:200]}); "
            "nothing was written. See that rank's own error") from None


@dataclass
class FrameShard:
    """One rank's share of a model's frames and dynamics pairs, and the sum across ranks."""

    rank: int
    world: int
    frames: slice
    pairs: slice

    def reduce(self, stats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Sum the bound's statistics across ranks in one ``all_reduce``, differentiably."""
        if self.world == 1:
            return stats
        names = list(stats)
        flat = torch.cat([stats[name].reshape(-1) for name in names])
        total = _SumAcrossRanks.apply(flat)
        out, offset = {}, 0
        for name in names:
            size = stats[name].numel()
            out[name] = total[offset:offset + size].reshape(stats[name].shape)
            offset += size
        return out


def shard_model(model, rank: int | None = None, world: int | None = None) -> FrameShard:
    """Give a sparse ``model`` its rank's share of frames and pairs (``model.shard``); defaults: the
    initialised process group's rank and size. Every rank must build the same model (same data and
    initial values: the inducing points' k-means is deterministic)."""
    if model.inducing is None:
        raise ValueError("data-parallel training needs a sparse GPDM (inducing=M): the exact objective does not "
                         "split over frames")
    if rank is None or world is None:
        rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is not in a world of {world}")
    pairs = model.index.current.numel()
    if model.n_frames < world or pairs < world:
        raise ValueError(f"{model.n_frames} frames and {pairs} dynamics pairs cannot be shared by {world} ranks")
    model.shard = FrameShard(rank, world, _share(model.n_frames, rank, world), _share(pairs, rank, world))
    return model.shard


def sync_gradients(params) -> None:
    """Average the ``.grad`` of ``params`` across ranks in one ``all_reduce`` (see the module docstring)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    _collective(dist.all_reduce, flat)
    flat /= dist.get_world_size()
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].reshape(g.shape))
        offset += g.numel()


class RankZeroScore:
    """An early-stopping score ``score(model) -> float`` that rank 0 of ``shard``'s process group computes
    and broadcasts, so that every rank of a data-parallel fit stops at, and keeps, the same round.

    A check that fails numerically on rank 0 (a diverged rollout) fails on every rank, and counts as no
    improvement there as it does on one process; any other error on rank 0 is raised there and becomes a
    :class:`DistributedError` on the others, at once rather than at the collective's timeout."""

    _SCORED, _CHECK_FAILED, _RANK_ZERO_FAILED = 0.0, 1.0, 2.0

    def __init__(self, score, shard: FrameShard):
        self.score, self.shard = score, shard

    def check(self, model) -> None:
        """The wrapped score's own check of the held-out data against ``model`` (every rank: it is cheap)."""
        if hasattr(self.score, "check"):
            self.score.check(model)

    def __call__(self, model) -> float:
        # (score, status) in one broadcast, on the model's device (gloo: CPU, NCCL: the rank's GPU)
        message = torch.tensor([math.nan, self._SCORED], dtype=torch.float64, device=model.X.device)
        error = None
        if self.shard.rank == 0:
            try:
                message[0] = float(self.score(model))
            except (GPDMNumericalError, torch.linalg.LinAlgError) as caught:
                message[1], error = self._CHECK_FAILED, caught
            except BaseException as caught:  # told to the other ranks first, so that they do not wait for it
                message[1], error = self._RANK_ZERO_FAILED, caught
        _collective(lambda tensor: dist.broadcast(tensor, src=0), message)
        if error is not None:
            raise error
        status = float(message[1])
        if status == self._CHECK_FAILED:
            raise GPDMNumericalError("rank 0's early-stopping check failed numerically (its log says why)")
        if status == self._RANK_ZERO_FAILED:
            raise DistributedError(f"rank 0's early-stopping check raised an error, so rank {self.shard.rank} stops "
                                   "too; see rank 0's own error")
        return float(message[0])
