"""Atomic file output: a crash never leaves a half-written file behind."""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import tempfile
from pathlib import Path


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (someone else's counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove what killed writes of ``path`` left beside it (``.<name>.<pid>.<random>.tmp`` of a
    process that no longer runs); the files removed. (``capture.files`` has the same rule for
    its files; the core imports no ``capture``.)"""
    path = Path(path)
    removed = []
    for candidate in path.parent.glob(f".{glob.escape(path.name)}.*.tmp*"):
        pid = candidate.name[len(path.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and not process_alive(int(pid)):
            candidate.unlink(missing_ok=True)
            removed.append(candidate)
    return removed


def atomic_write(path, write, *, binary: bool = True) -> Path:
    """Call ``write(stream)`` on a temporary file beside ``path``, then rename it into place; a
    dead writer's leftover temporaries of ``path`` are removed first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    # the pid in the name lets a later write tell a dead writer's leftover from a live one's file
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb" if binary else "w", **({} if binary else {"newline": ""})) as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(temporary, 0o666 & ~_current_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_json(path, payload: dict) -> Path:
    """Pretty JSON, atomically."""
    text = json.dumps(payload, indent=2, sort_keys=False, default=float)
    return atomic_write(path, lambda stream: stream.write(text + "\n"), binary=False)


def write_csv(path, header: list[str], rows) -> Path:
    """A CSV with one header row, atomically; ``rows`` is any iterable of sequences."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return atomic_write(path, lambda stream: stream.write(buffer.getvalue()), binary=False)
