"""Early stopping on held-out data: a fit that keeps the model that predicts new frames best.

The GPDM objective keeps falling long after the model stops improving: on synthetic flights with
known noise the fit goes on by shrinking both noises below the data's, and a new flight's hidden
channels are reconstructed worse after about 10-25 rounds (README, "What the tail buys"); on the
demo's flight the mean prediction stops continuing the wingbeat after 70-80 rounds. Two scores:

* :class:`ReconstructionError`: held-out sequences with entries hidden, reconstructed under the model;
* :class:`RolloutError`: the model's mean prediction rolled on from the end of a fitted sequence,
  against that sequence's held-out continuation (what a simulation or a motion prior relies on).

An :class:`EarlyStopping` passed to :func:`torch_gpdm.training.fit` scores the model every few rounds,
stops once the score has not improved for ``patience`` checks, and leaves the model at its best
check.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch

from .errors import GPDMNumericalError
from .reconstruct import reconstruct_missing

if TYPE_CHECKING:  # annotations only
    from .model import GPDM

log = logging.getLogger(__name__)

__all__ = ["EarlyStopping", "ReconstructionError", "RolloutError", "alternate_channels_check", "hide_channels",
           "split_tails"]


def hide_channels(sequence, channels: Sequence[int], start: int):
    """A copy of ``sequence (T, D)`` (array or tensor) with ``channels`` set to NaN from frame ``start``:
    a held-out sequence whose hidden entries the model must reconstruct from the rest."""
    hidden = torch.as_tensor(sequence).clone()
    if hidden.ndim != 2:
        raise ValueError(f"sequence must be (T, D), got shape {tuple(hidden.shape)}")
    if not 0 <= start < hidden.shape[0]:
        raise ValueError(f"start must be a frame of the sequence (0..{hidden.shape[0] - 1}), got {start}")
    if not channels or any(not 0 <= c < hidden.shape[1] for c in channels):
        raise ValueError(f"channels must be some of 0..{hidden.shape[1] - 1}, got {list(channels)}")
    hidden[start:, list(channels)] = math.nan
    return hidden


def split_tails(sequences: Sequence, fraction: float, *, keep: int = 4, with_index: bool = False):
    """Each sequence ``(T_i, D)`` split into its first frames, to fit, and its last ``fraction`` of frames,
    held out: ``(fitted, held_out)``. A sequence too short to leave both parts ``keep`` frames stays whole
    in the fit. ``with_index=True`` adds a third list: for each held-out piece, the index of the fitted
    sequence it continues (what :class:`RolloutError` needs).

    Raises:
        ValueError: ``fraction`` outside (0, 0.5], or no sequence long enough to give a held-out part.
    """
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"the held-out fraction must be in (0, 0.5], got {fraction}")
    fitted, held_out, owners = [], [], []
    for index, sequence in enumerate(sequences):
        tail = int(round(fraction * len(sequence)))
        if tail >= keep and len(sequence) - tail >= keep:
            fitted.append(sequence[:-tail])
            held_out.append(sequence[-tail:])
            owners.append(index)
        else:
            fitted.append(sequence)
    if not held_out:
        longest = max((len(s) for s in sequences), default=0)
        raise ValueError(f"no sequence is long enough to hold out {fraction:g} of it with {keep} frames on each side "
                         f"(the longest has {longest} frames)")
    return (fitted, held_out, owners) if with_index else (fitted, held_out)


def alternate_channels_check(pieces: Sequence, **options) -> ReconstructionError:
    """A :class:`ReconstructionError` on held-out ``pieces (T_i, D)`` with every other channel
    (the 2nd, 4th, ...) hidden over each piece's second half: the command line's ``--hold-out``."""
    pieces = [torch.as_tensor(piece) for piece in pieces]
    if any(piece.ndim != 2 or piece.shape[1] < 2 for piece in pieces):
        raise ValueError("held-out pieces must be (T, D) with at least 2 channels (one seen, one hidden)")
    observed = [hide_channels(piece, list(range(1, piece.shape[1], 2)), len(piece) // 2) for piece in pieces]
    return ReconstructionError(observed, pieces, **options)


class ReconstructionError:
    """``score(model)``: RMS error of ``model``'s reconstruction (:func:`~torch_gpdm.reconstruct.reconstruct_missing`,
    under the dynamics) of the held-out entries, in the data's units.

    Args:
        observed: held-out sequences ``(T_i, D)``, NaN where hidden (e.g. :func:`hide_channels`).
        truth: the same sequences complete ``(T_i, D)``; the error is taken over the entries that are
            NaN in ``observed`` and finite here.
        rounds, iterations: the reconstruction's L-BFGS budget.
    """

    def __init__(self, observed: Sequence, truth: Sequence, *, rounds: int = 20, iterations: int = 50):
        if len(observed) != len(truth) or not len(observed):
            raise ValueError(f"need one truth per held-out sequence, got {len(observed)} and {len(truth)}")
        self.observed, self.truth, self.hidden = [], [], []
        for i, (seen, full) in enumerate(zip(observed, truth)):
            seen, full = torch.as_tensor(seen, dtype=torch.float64), torch.as_tensor(full, dtype=torch.float64)
            if seen.shape != full.shape:
                raise ValueError(f"held-out sequence {i}: observed {tuple(seen.shape)} but truth {tuple(full.shape)}")
            hidden = torch.isnan(seen) & torch.isfinite(full)
            self.observed.append(seen)
            self.truth.append(full)
            self.hidden.append(hidden)
        if not any(bool(h.any()) for h in self.hidden):
            raise ValueError("the held-out sequences hide no entry that the truth has: nothing to score")
        self.rounds, self.iterations = rounds, iterations

    def check(self, model: GPDM) -> None:
        """Raise ``ValueError`` if the held-out sequences do not have ``model``'s channels."""
        for i, seen in enumerate(self.observed):
            if seen.ndim != 2 or seen.shape[1] != model.data_dim:
                raise ValueError(f"held-out sequence {i} must be (T, D={model.data_dim}), "
                                 f"got shape {tuple(seen.shape)}")

    def __call__(self, model: GPDM) -> float:
        squared, count = 0.0, 0
        for seen, full, hidden in zip(self.observed, self.truth, self.hidden):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # jitter in a model mid-fit is the fit's to report
                filled = reconstruct_missing(model, seen, rounds=self.rounds, iterations=self.iterations).filled
            error = (filled.detach().cpu().to(torch.float64) - full)[hidden]
            squared += float((error * error).sum())
            count += int(hidden.sum())
        return math.sqrt(squared / count)


#: how many (point, segment, channel) entries one block of :func:`distance_to_polyline` holds at once
_POLYLINE_BLOCK = 1 << 22


def distance_to_polyline(points: torch.Tensor, line: torch.Tensor) -> torch.Tensor:
    """Euclidean distance ``(P,)`` from each of ``points (P, D)`` to the polyline through the frames of
    ``line (L, D)`` (``L >= 2``, consecutive frames joined by straight segments). Phase-free: it asks
    whether a pose lies on the path, not at which frame. Runs in blocks of points, so no
    ``(P, L, D)`` array is formed at once."""
    if points.ndim != 2 or line.ndim != 2 or points.shape[1] != line.shape[1] or line.shape[0] < 2:
        raise ValueError(f"need points (P, D) and a line (L >= 2, D), got {tuple(points.shape)} and "
                         f"{tuple(line.shape)}")
    start, step = line[:-1], line[1:] - line[:-1]  # (L - 1, D) each
    length_sq = (step * step).sum(-1).clamp_min(torch.finfo(line.dtype).tiny)  # a repeated frame: a point
    block = max(1, _POLYLINE_BLOCK // (start.shape[0] * start.shape[1]))
    nearest = []
    for chunk in points.split(block):
        offset = chunk[:, None, :] - start  # (B, L - 1, D)
        along = ((offset * step).sum(-1) / length_sq).clamp(0.0, 1.0)  # (B, L - 1): where on each segment
        gap = offset - along[..., None] * step
        nearest.append(torch.linalg.vector_norm(gap, dim=-1).amin(dim=1))
    return torch.cat(nearest)


class RolloutError:
    """``score(model)``: how far ``model``'s mean prediction, rolled on from the end of a fitted sequence,
    strays from a piece of the motion it should go on with, in the data's units. The piece is the
    sequence's held-out continuation (a validation, as the demo uses it) or its own last frames (a choice
    among rounds that checks nothing held out, as the pipeline's ``keep_round="rollout"``).

    For each piece ``(T_i, D)``, the mean prediction runs ``horizon * T_i`` steps from the last
    latent states of the sequence it continues and is mapped to observations. The score is
    ``(a + b) / 2`` per channel (divided by ``sqrt(D)``), averaged over pieces by their frames: ``a`` is
    the mean distance of the predicted frames from the piece's path, ``b`` the mean distance of the
    piece's frames from the prediction's path (:func:`distance_to_polyline`). So a prediction that goes
    round the right cycle at another phase scores as well as one in phase, while one that leaves the
    motion (``a``) or settles at a point of it (``b``) scores badly. Beyond the piece's own ``T_i`` frames
    the comparison assumes that the motion goes on as in the piece: a steady wingbeat or gait. A rollout
    that diverges raises :class:`GPDMNumericalError`, which :class:`EarlyStopping` counts as no
    improvement.

    Args:
        pieces: the motion each sequence should go on with ``(T_i, D)``, ``T_i >= 2``, complete (no NaN).
        sequences: for each piece, the index of the fitted sequence it continues
            (``split_tails(..., with_index=True)``).
        horizon: how many times each piece's length to roll out (``>= 1``).
    """

    def __init__(self, pieces: Sequence, sequences: Sequence[int], *, horizon: float = 3.0):
        if len(pieces) != len(sequences) or not len(pieces):
            raise ValueError(f"need one fitted sequence index per held-out piece, got {len(pieces)} pieces and "
                             f"{len(sequences)} indices")
        if not horizon >= 1.0:
            raise ValueError(f"horizon must be >= 1 (times each piece's length), got {horizon!r}")
        self.pieces = []
        for i, piece in enumerate(pieces):
            piece = torch.as_tensor(piece, dtype=torch.float64)
            if piece.ndim != 2 or piece.shape[0] < 2:
                raise ValueError(f"held-out piece {i} must be (T >= 2, D), got shape {tuple(piece.shape)}")
            if not bool(torch.isfinite(piece).all()):
                raise ValueError(f"held-out piece {i} has NaN or infinite entries: a rollout needs the whole "
                                 "continuation")
            self.pieces.append(piece)
        self.sequences = [int(index) for index in sequences]
        self.horizon = float(horizon)

    def check(self, model: GPDM) -> None:
        """Raise ``ValueError`` if a piece lacks ``model``'s channels or names a sequence it does not have."""
        for i, (piece, index) in enumerate(zip(self.pieces, self.sequences)):
            if piece.shape[1] != model.data_dim:
                raise ValueError(f"held-out piece {i} must be (T, D={model.data_dim}), got shape {tuple(piece.shape)}")
            if not 0 <= index < model.lengths.numel():
                raise ValueError(f"held-out piece {i} continues sequence {index}, but the model has "
                                 f"{model.lengths.numel()} sequences")

    def __call__(self, model: GPDM) -> float:
        ends = torch.cumsum(model.lengths, 0).tolist()
        order, latents = model.spec.order, model.X.detach()
        total, frames = 0.0, 0
        for piece, index in zip(self.pieces, self.sequences):
            end = ends[index]
            steps = int(math.ceil(self.horizon * piece.shape[0]))
            predicted, _ = model.project(model.mean_trajectory(steps, start=latents[end - order:end]),
                                         with_variance=False)
            predicted = predicted.detach().cpu().to(torch.float64)
            away = distance_to_polyline(predicted, piece).mean()
            missed = distance_to_polyline(piece, predicted).mean()
            total += 0.5 * float(away + missed) / math.sqrt(piece.shape[1]) * piece.shape[0]
            frames += piece.shape[0]
        return total / frames


class EarlyStopping:
    """Score a fit every ``every`` rounds with ``score(model) -> float`` (lower is better, e.g. a
    :class:`ReconstructionError`), stop it once ``patience`` checks in a row have not beaten the
    best; :func:`torch_gpdm.training.fit` stops there and leaves the model at its best check.

    After the fit, ``checks`` holds ``(round, score)`` and ``best_round`` the round kept."""

    def __init__(self, score: Callable[[GPDM], float], *, every: int = 5, patience: int = 2):
        if every < 1 or patience < 1:
            raise ValueError(f"every and patience must be >= 1, got {every} and {patience}")
        self.score, self.every, self.patience = score, every, patience
        self.reset()

    def reset(self, model: GPDM | None = None) -> None:
        """Forget every check, and check that the score fits ``model`` (a fit starts with this, so that
        held-out data of the wrong shape is an error before the first round, not after it)."""
        if model is not None and hasattr(self.score, "check"):
            self.score.check(model)
        self.checks: list[tuple[int, float]] = []
        self.best_round: int | None = None
        self.best_score = math.inf
        self._worse = 0

    def after_round(self, rounds_done: int, model: GPDM, last: bool = False) -> bool:
        """Check the model after ``rounds_done`` rounds (every ``every``-th, and the ``last``); whether to stop."""
        if rounds_done % self.every and not last:
            return False
        try:
            value = float(self.score(model))
        except (GPDMNumericalError, torch.linalg.LinAlgError) as error:  # the fit goes on; this check cannot win
            # a rollout that diverges is a verdict on that round's dynamics, not a fault: logged, not warned
            level = logging.INFO if isinstance(error, GPDMNumericalError) else logging.WARNING
            log.log(level, "early stopping: the check after round %d failed (%s); it counts as no improvement",
                    rounds_done, error)
            value = math.nan
        self.checks.append((rounds_done, value))
        if value < self.best_score:  # a NaN score never wins
            self.best_score, self.best_round, self._worse = value, rounds_done, 0
            return False
        self._worse += 1
        return self._worse >= self.patience
