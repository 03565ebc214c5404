"""Shared helpers for the benchmark scripts: JSON-line output and the shared data folder."""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def emit(name: str, **fields) -> None:
    """Print one JSON line describing a measurement."""
    record = {"benchmark": name, **fields, "torch": torch.__version__, "threads": torch.get_num_threads(),
              "machine": platform.machine(), "python": platform.python_version()}
    print(json.dumps(record), flush=True)


def best_of(function, repeats: int = 5, warmup: int = 2) -> float:
    """Best wall-clock seconds of ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        function()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def require(path: Path) -> Path:
    if not path.exists():
        sys.exit(f"benchmark data missing: {path} (needs ../shared/data beside the checkout)")
    return path


def spread(values: list) -> dict:
    """Median, min and max of the values that are not None, and how many there are."""
    found = [v for v in values if v is not None]
    if not found:
        return {"count": 0}
    return {"count": len(found), "median": statistics.median(found), "min": min(found), "max": max(found)}


@torch.no_grad()
def perturb_latents(model, seed: int, scale: float) -> None:
    """Multiply each of ``model.X``'s coordinates by ``1 + scale * N(0, 1)`` (seeded): another start
    for a fit whose path is chaotic at round-off."""
    generator = torch.Generator().manual_seed(seed)
    model.X.mul_(1.0 + scale * torch.randn(model.X.shape, generator=generator, dtype=model.X.dtype))
