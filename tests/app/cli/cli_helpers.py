"""File helpers for the command-line tests (their fixtures, ``cli`` and ``tiny_checkpoint``, live in
``tests/conftest.py``)."""

from __future__ import annotations

import hashlib
from pathlib import Path


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def links_to(target: Path, folder: Path) -> dict[str, Path]:
    """The same file under other names: ``{"path": target, "symlink": ..., "hardlink": ...}``."""
    symlink, hardlink = folder / f"sym_{target.name}", folder / f"hard_{target.name}"
    symlink.symlink_to(target)
    hardlink.hardlink_to(target)
    return {"path": target, "symlink": symlink, "hardlink": hardlink}
