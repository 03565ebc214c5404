"""Stage caching for ``torch-gpdm pipeline``: a stage is done when its manifest matches.

Every stage writes its outputs atomically (:mod:`torch_gpdm.files`) and only then a manifest
``DIR/.manifests/<stage>.json`` holding a key: the SHA-256 of the stage's options, the hashes of
its input files and the key of the stage before it. A rerun skips a stage whose manifest key
matches and whose outputs all exist with the recorded hashes; anything else (a changed option or
input, an earlier stage redone, an output deleted or edited, a crash before the manifest) reruns
it, and the pipeline then reruns every later stage too. Because the manifest comes last, a stage
killed midway is simply redone.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from torch_gpdm.files import write_json

__all__ = ["StageCache", "file_digest", "stage_key"]

_CHUNK = 1 << 20


def file_digest(path, *, exclude=None) -> str:
    """SHA-256 of a file's bytes, or of a folder's files (names and bytes, sorted by name),
    leaving out the folder ``exclude`` (the pipeline's own output when it lies inside)."""
    path = Path(path)
    digest = hashlib.sha256()
    skip = None if exclude is None else Path(exclude).resolve()
    files = [path] if path.is_file() else sorted(
        p for p in path.rglob("*") if p.is_file() and (skip is None or skip not in p.resolve().parents))
    for item in files:
        if path.is_dir():
            digest.update(str(item.relative_to(path)).encode() + b"\0")
        with item.open("rb") as stream:
            while chunk := stream.read(_CHUNK):
                digest.update(chunk)
    return digest.hexdigest()


def stage_key(stage: str, options: dict, inputs: dict[str, str], upstream: str | None) -> str:
    """The key a stage's manifest must hold for its outputs to be reused."""
    from torch_gpdm import __version__

    text = json.dumps({"stage": stage, "options": options, "inputs": inputs, "upstream": upstream,
                       "version": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


class StageCache:
    """The manifests of the stages run in ``folder``."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.manifests = self.folder / ".manifests"

    def _path(self, stage: str) -> Path:
        return self.manifests / f"{stage}.json"

    def lookup(self, stage: str, key: str) -> dict | None:
        """The manifest of ``stage`` if its key is ``key`` and its outputs are intact, else None."""
        path = self._path(stage)
        if not path.is_file():
            return None
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if manifest.get("key") != key:
            return None
        for name, digest in manifest.get("outputs", {}).items():
            output = self.folder / name
            if not output.exists() or file_digest(output) != digest:
                return None
        return manifest

    def record(self, stage: str, key: str, outputs: list[str], summary: dict, seconds: float) -> dict:
        """Write the manifest of a finished stage (outputs are paths relative to the folder)."""
        manifest = {"stage": stage, "key": key, "seconds": seconds, "summary": summary,
                    "outputs": {name: file_digest(self.folder / name) for name in outputs}}
        write_json(self._path(stage), manifest)
        return manifest

    def forget(self, stage: str) -> None:
        """Drop a stage's manifest before rerunning it (a crash then leaves it undone)."""
        self._path(stage).unlink(missing_ok=True)
