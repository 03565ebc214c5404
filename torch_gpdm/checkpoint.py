"""Checkpoints: ``state_dict`` + the config that rebuilds the model + a format version.

Files are written atomically (a temporary file in the same folder, then ``os.replace``)
and read with ``torch.load(weights_only=True)``, so loading never runs pickled code.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from .errors import CheckpointError
from .files import atomic_write
from .model import GPDM

FORMAT = "torch-gpdm/gpdm"
VERSION = 1
#: ``{old_version: function(payload) -> payload of old_version + 1}``
MIGRATIONS: dict = {}


def model_config(model: GPDM) -> dict:
    return {
        "latent_dim": model.latent_dim,
        "order": model.spec.order,
        "output": model.spec.output,
        "inputs": model.spec.inputs,
        "kernel": model.kernel_name,
        "lengths": model.lengths.tolist(),
        "channels": model.channels,
        "dtype": str(model.X.dtype).removeprefix("torch."),
    }


def save(model: GPDM, path, *, metadata: dict | None = None) -> Path:
    """Write ``model`` to ``path`` (atomically). ``metadata``: plain JSON-like extras."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": model_config(model),
        "state": {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()},
        "metadata": dict(metadata or {}),
    }
    path = Path(path)
    atomic_write(path, lambda stream: torch.save(payload, stream))
    return path


def _read(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path} is not a readable torch-gpdm checkpoint ({type(error).__name__}: {error})") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torch-gpdm checkpoint (format tag {payload.get('format') if isinstance(payload, dict) else None!r})")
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


def _rebuild(config: dict, state: dict) -> GPDM:
    Y, X = state["Y"], state["X"]
    if X.ndim != 2 or X.shape[1] != config["latent_dim"]:
        raise ValueError(f"stored latents have shape {tuple(X.shape)} but the config says q={config['latent_dim']}")
    with warnings.catch_warnings():
        # Warnings about the data (constant columns) were given when the model was first built.
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(
            list(torch.split(Y, list(config["lengths"]))),
            order=config["order"],
            output=config["output"],
            kernel=config["kernel"],
            inputs=config["inputs"],
            X=X,
            center=False,
            mean=state["mean"].to(torch.float64).numpy(),
            channels=config["channels"],
            dtype=getattr(torch, config["dtype"]),
        )
    model.load_state_dict(state, strict=True)
    return model


def load(path, *, map_location=None) -> GPDM:
    """Rebuild a model saved by :func:`save`; parameters and buffers are restored bit for bit."""
    path = Path(path)
    payload = _read(path)
    try:
        model = _rebuild(payload["config"], payload["state"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as error:
        raise CheckpointError(f"{path}: checkpoint contents do not rebuild a GPDM ({error})") from error
    model.metadata = dict(payload.get("metadata", {}))
    return model.to(map_location) if map_location is not None else model
