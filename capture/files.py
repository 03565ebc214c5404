"""Atomic file output for `capture`: a crash never leaves a half-written file behind.

`capture` sits upstream of the other packages and imports neither (ARCHITECTURE.md), so it
keeps its own copy of these few lines rather than importing `torch_gpdm.files` (and torch).
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from pathlib import Path


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path, write, *, binary: bool = True) -> Path:
    """Call ``write(stream)`` on a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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
