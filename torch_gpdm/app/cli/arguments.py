"""Argument types shared by the subcommands."""

from __future__ import annotations

import argparse
import math


def frame_range(text: str | None) -> tuple[int | None, int | None] | None:
    """``"100:400"`` -> ``(100, 400)``, ``":400"`` -> ``(None, 400)``; ``None`` stays ``None``."""
    if text is None:
        return None
    try:
        start, stop = (int(part) if part else None for part in text.split(":"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--frames takes START:STOP, got {text!r}") from error
    return (start, stop)


#: the largest count an option takes (frames, steps, samples): beyond it a run would not fit in memory
MAX_COUNT = 10_000_000


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None


def _count(text: str, lowest: int) -> int:
    value = _integer(text)
    if not lowest <= value <= MAX_COUNT:
        raise argparse.ArgumentTypeError(f"must be a whole number from {lowest} to {MAX_COUNT:,}, got {text}")
    return value


def positive_int(text: str) -> int:
    """An integer ``>= 1`` (and at most :data:`MAX_COUNT`)."""
    return _count(text, 1)


def nonnegative_int(text: str) -> int:
    """An integer ``>= 0`` (and at most :data:`MAX_COUNT`)."""
    return _count(text, 0)


def nonnegative_float(text: str) -> float:
    """A finite number ``>= 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def positive_float(text: str) -> float:
    """A finite number ``> 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def held_out_fraction(text: str) -> float:
    """A fraction of each sequence to hold out: in (0, 0.5]."""
    value = positive_float(text)
    if value > 0.5:
        raise argparse.ArgumentTypeError(f"must be at most 0.5 (half of each sequence), got {text}")
    return value


#: the longest duration an option takes, seconds (a day)
MAX_SECONDS = 86_400.0


def duration(text: str) -> float:
    """Seconds: a finite number from 0 to :data:`MAX_SECONDS`."""
    value = nonnegative_float(text)
    if value > MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SECONDS:g} s (a day), got {text}")
    return value


def balance(text: str):
    """The dynamics weight: ``"auto"`` (D/q) or a finite number > 0."""
    return "auto" if text == "auto" else positive_float(text)


def device_name(text: str) -> str:
    """A torch device that this machine has (``cpu``, ``cuda``, ``cuda:1``, ``mps``), checked before any work."""
    import torch  # only this option needs torch at parse time

    try:
        device = torch.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"is not a torch device name (cpu, cuda, cuda:1, mps), got {text!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text}: this torch build or machine has no CUDA GPU "
                                             "(torch.cuda.is_available() is False)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise argparse.ArgumentTypeError(f"{text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise argparse.ArgumentTypeError(f"{text}: no MPS device here")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise argparse.ArgumentTypeError(f"unsupported device {text!r}; use cpu, cuda[:N] or mps")
    return str(device)
