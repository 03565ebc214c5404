"""A body-frame motion prior (:class:`torch_gpdm.tracking.BodyFramePrior`) trained on named marker
files, saved as a GPDM checkpoint that names its markers, and loaded back for tracking.

Training (:func:`train_body_frame_prior`): the limb markers every training file has (less the
three torso markers that set the body frame) in the torso's frame, each file's gaps first filled
in that frame by PCA (Gløersen & Federolf 2016, :func:`capture.gapfill.pca_fill`: a training run
needs every limb marker, and one missing tip would cut it), at every ``step``-th frame from
several starting frames, with the frame's own motion as six more channels; a GPDM (second order,
linear + RBF dynamics, B-GPDM balance) on them. The checkpoint's ``metadata["body_frame"]`` holds
what tracking needs besides the model: the torso and limb names, the step it was trained at, the
torso's median shape in its own frame and the training markers' median spacing (the labeller's
start search and gate, :func:`torch_gpdm.tracking.label_body_frame`).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from torch_gpdm.model import GPDM
from torch_gpdm.tracking import BodyFramePrior, body_frame_channels, body_frame_runs, body_frames
from torch_gpdm.training import fit

log = logging.getLogger("torch_gpdm.body_prior")

__all__ = ["DEFAULT_TORSO", "METADATA_KEY", "SEEN_SHARE", "body_frame_metadata", "load_body_frame_prior",
           "marker_spacing", "shared_limbs", "train_body_frame_prior", "training_runs"]

#: the bat layout's torso markers that set the body frame: sternum, lumbar, right shoulder
DEFAULT_TORSO = ("str", "lmb", "shdR")
#: the checkpoint metadata entry of a body-frame prior
METADATA_KEY = "body_frame"


#: a flight "has" a marker seen in at least this share of its frames (a name with no values, or a
#: marker lost most of the time, would cut every training run)
SEEN_SHARE = 0.25


def shared_limbs(flights: Sequence, torso: Sequence[str]) -> list[str]:
    """The markers every flight (:class:`capture.files.MarkerTrajectories`) has, seen in at least
    :data:`SEEN_SHARE` of its frames, less the ``torso``, in the first flight's order.

    Raises:
        ValueError: a flight lacks a torso marker, or no limb marker is shared.
    """
    for flight in flights:
        missing = [name for name in torso if name not in flight.names]
        if missing:
            raise ValueError(f"{flight.source or 'a flight'} lacks the torso marker(s) {', '.join(missing)} "
                             f"(the body frame needs {', '.join(torso)})")

    def has(flight, name: str) -> bool:
        if name not in flight.names:
            return False
        return float(np.isfinite(np.asarray(flight.select([name]).points)).all(-1).mean()) >= SEEN_SHARE

    shared = [name for name in flights[0].names if name not in torso and all(has(f, name) for f in flights)]
    if not shared:
        raise ValueError(f"the flights share no marker besides the torso that each sees in {SEEN_SHARE:.0%} of its "
                         "frames or more: nothing for the prior to model")
    return shared


def _pca_fill_where_possible(block: np.ndarray) -> np.ndarray:
    """:func:`capture.gapfill.pca_fill` of body-frame limbs ``(T, L, 3)``; where no frame sees every
    limb, of the limbs seen in 90 % of the frames or more (the rest keep their gaps)."""
    from capture.gapfill import pca_fill

    try:
        return pca_fill(block)
    except ValueError:
        frequent = np.isfinite(block).all(-1).mean(0) >= 0.9
        out = block.copy()
        if frequent.any():
            try:
                out[:, frequent] = pca_fill(block[:, frequent])
            except ValueError:
                pass
        return out


def marker_spacing(points: np.ndarray) -> float:
    """The median over frames of the median distance from each marker to its nearest neighbour,
    for ``points (T, M, 3)`` (NaN: missing)."""
    points = np.asarray(points, dtype=np.float64)
    gaps = np.linalg.norm(points[:, :, None] - points[:, None], axis=-1)
    index = np.arange(points.shape[1])
    gaps[:, index, index] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: markers a frame does not see
        return float(np.nanmedian(np.nanmedian(np.nanmin(gaps, axis=2), axis=1)))


def training_runs(flights: Sequence, step: int, *, torso: Sequence[str], limbs: Sequence[str],
                  offsets: int | None = None) -> list[torch.Tensor]:
    """The body-frame training sequences ``(T_i, 3L + 6)`` of ``flights`` at every ``step``-th
    frame (module docstring; ``offsets`` as :func:`train_body_frame_prior`)."""
    offsets = max(1, step // 8) if offsets is None else int(offsets)
    layout = list(torso) + list(limbs)
    runs = []
    for flight in flights:
        markers = torch.as_tensor(np.asarray(flight.select(layout).points, dtype=np.float64))
        runs += body_frame_runs(markers, [0, 1, 2], range(3, len(layout)), step, offsets=offsets,
                                fill=_pca_fill_where_possible, motion=True)
    return runs


def train_body_frame_prior(flights: Sequence, step: int, *, torso: Sequence[str] = DEFAULT_TORSO,
                           limbs: Sequence[str] | None = None, latent_dim: int = 3, balance="auto",
                           rounds: int = 50, offsets: int | None = None, progress: bool = False) -> GPDM:
    """A body-frame GPDM (module docstring) on ``flights`` (:class:`capture.files.MarkerTrajectories`,
    one unit) at every ``step``-th frame.

    Args:
        torso: the three markers that set the body frame (origin, x toward the second, the
            third in the x-y plane).
        limbs: the markers the GPDM models; default :func:`shared_limbs`.
        offsets: starting frames per step (each gives its own sequences at the same rate);
            default ``step // 8`` (at least 1): about an eighth of the recordings' frames.
        latent_dim, balance, rounds: as :func:`torch_gpdm.training.fit` and :class:`GPDM`.

    Returns:
        The fitted model, its ``metadata[METADATA_KEY]`` set (module docstring).

    Raises:
        ValueError: no flights, a bad step or torso, a torso or limb marker a flight lacks, no
            training run of 5 or more frames.
    """
    flights = list(flights)
    if not flights:
        raise ValueError("no flights to train the body-frame prior on")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    torso = [str(name) for name in torso]
    if len(torso) != 3 or len(set(torso)) != 3:
        raise ValueError(f"the torso needs three distinct markers, got {torso}")
    limbs = shared_limbs(flights, torso) if limbs is None else [str(name) for name in limbs]
    for flight in flights:
        lacking = [name for name in torso + limbs if name not in flight.names]
        if lacking:
            raise ValueError(f"{flight.source or 'a flight'} lacks marker(s) {', '.join(lacking)}")
    runs = training_runs(flights, step, torso=torso, limbs=limbs, offsets=offsets)
    if not runs:
        raise ValueError(f"no run of 5 or more frames at every {step}-th frame sees the body frame and every limb "
                         "marker: nothing to train on")
    log.info("training a body-frame prior on %d runs (%d frames) of %d flights: torso %s, %d limbs",
             len(runs), sum(len(r) for r in runs), len(flights), ", ".join(torso), len(limbs))
    model = GPDM(runs, latent_dim=latent_dim, order=2, kernel="linear+rbf",
                 channels=body_frame_channels(limbs, motion=True))
    model = fit(model, balance=balance, rounds=rounds, iterations=10, progress=progress).model
    layouts = [np.asarray(flight.select(torso + limbs).points, dtype=np.float64) for flight in flights]
    units = {flight.unit for flight in flights}
    model.metadata = {METADATA_KEY: {
        "torso": torso, "limbs": limbs, "motion": True, "step": int(step),
        "torso_shape": np.nanmedian(np.stack([_torso_shape(torch.as_tensor(m)) for m in layouts]), axis=0).tolist(),
        "spacing": float(np.nanmedian([marker_spacing(m) for m in layouts])),
        "unit": units.pop() if len(units) == 1 else None,
        "training_files": [str(flight.source) for flight in flights if flight.source],
    }}
    return model


def _torso_shape(markers: torch.Tensor) -> np.ndarray:
    """The median ``(3, 3)`` torso markers (layout indices 0-2) in their own body frame."""
    rotation, origin = body_frames(markers[:, :3])
    torso_local = (markers[:, :3] - origin[:, None]) @ rotation
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames without a body frame
        return np.nanmedian(torso_local.numpy(), axis=0)


def body_frame_metadata(model: GPDM) -> dict | None:
    """The body-frame entry of a loaded model's metadata, or None for another prior."""
    entry = (getattr(model, "metadata", None) or {}).get(METADATA_KEY)
    return entry if isinstance(entry, dict) else None


def load_body_frame_prior(source, *, window: int = 5) -> tuple[BodyFramePrior, list[str], dict]:
    """A body-frame prior from a checkpoint path (or a loaded :class:`GPDM`): ``(prior, layout,
    metadata)``, the prior working on markers in ``layout`` order (the torso, then the limbs).

    Raises:
        FileNotFoundError: no file at ``source``.
        ValueError: the checkpoint is not a body-frame prior (its metadata names no torso and limbs).
    """
    if isinstance(source, GPDM):
        model, where = source, "the model"
    else:
        where = Path(source)
        if not where.is_file():
            raise FileNotFoundError(f"no GPDM checkpoint at {where}")
        model = GPDM.load(where)
    entry = body_frame_metadata(model)
    if entry is None or not entry.get("torso") or not entry.get("limbs"):
        raise ValueError(f"{where} is not a body-frame prior (its metadata names no torso and limb markers; train "
                         "one with 'torch-gpdm body-prior')")
    torso, limbs = list(entry["torso"]), list(entry["limbs"])
    prior = BodyFramePrior(model, [0, 1, 2], range(3, 3 + len(limbs)), window=window)
    return prior, torso + limbs, entry
