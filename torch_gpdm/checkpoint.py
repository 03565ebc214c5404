"""The checkpoint format: ``state_dict`` + the config that rebuilds the model + a format version.

This module knows the file, not the model: :meth:`GPDM.save <torch_gpdm.model.GPDM.save>` and
:meth:`GPDM.load <torch_gpdm.model.GPDM.load>` give it plain config and state dicts.

Files are written atomically (a temporary file in the same folder, then ``os.replace``)
and read with ``torch.load(weights_only=True)``, so loading never runs pickled code.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .errors import CheckpointError
from .files import atomic_write

FORMAT = "torch-gpdm/gpdm"
#: the format tag of VGPDS checkpoints (:class:`torch_gpdm.variational.VGPDS`)
VGPDS_FORMAT = "torch-gpdm/vgpds"
VERSION = 1
#: ``{old_version: function(payload) -> payload of old_version + 1}``
MIGRATIONS: dict = {}


def write(path, config: dict, state: dict, *, metadata: dict | None = None, kind: str = FORMAT) -> Path:
    """Write a checkpoint of ``config`` (plain values) and ``state`` (name -> tensor) to ``path``,
    atomically. ``metadata``: plain JSON-like extras; ``kind``: the model's format tag."""
    payload = {
        "format": kind,
        "version": VERSION,
        "config": dict(config),
        "state": {name: tensor.detach().cpu() for name, tensor in state.items()},
        "metadata": dict(metadata or {}),
    }
    path = Path(path)
    atomic_write(path, lambda stream: torch.save(payload, stream))
    return path


def read(path, *, kind: str = FORMAT) -> dict:
    """The checkpoint at ``path`` as ``{"config", "state", "metadata", ...}``, migrated to the current
    version; :class:`CheckpointError` for a file that is not one of the ``kind`` format tag."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path} is not a readable torch-gpdm checkpoint ({type(error).__name__}: {error})") from error
    if not isinstance(payload, dict) or payload.get("format") != kind:
        found = payload.get("format") if isinstance(payload, dict) else None
        raise CheckpointError(f"{path} is not a torch-gpdm checkpoint of format {kind!r} (format tag {found!r})")
    version = payload.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise CheckpointError(f"{path} has checkpoint version {version!r}; this torch-gpdm reads up to {VERSION}: upgrade it")
    while version < VERSION:
        if version not in MIGRATIONS:
            raise CheckpointError(f"{path}: no migration from checkpoint version {version}")
        payload = MIGRATIONS[version](payload)
        version = payload["version"]
    for key in ("config", "state"):
        if key not in payload:
            raise CheckpointError(f"{path} is missing its {key!r} section")
    return payload
