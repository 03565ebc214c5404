"""Argument types shared by the subcommands."""

from __future__ import annotations

import argparse


def frame_range(text: str | None) -> tuple[int | None, int | None] | None:
    """``"100:400"`` -> ``(100, 400)``, ``":400"`` -> ``(None, 400)``; ``None`` stays ``None``."""
    if text is None:
        return None
    try:
        start, stop = (int(part) if part else None for part in text.split(":"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--frames takes START:STOP, got {text!r}") from error
    return (start, stop)
