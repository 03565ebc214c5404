"""A motion prior in the body's own frame: limb markers relative to the torso, stepped by a GPDM.

Why this representation: a prior on joint angles inherits the per-frame kinematic fit's
ill-determined joints (digits, legs), whose values differ from flight to flight by more than a
wingbeat moves them; a GPDM on them gives each training flight its own corner of the latent
space, and an unseen flight lands off the manifold. The markers themselves, expressed in a frame
fixed to the torso, are the same wingbeat on every flight (measured on Cynopterus 01-06 at ~60 fps:
the flights' mean body-frame positions differ by 3.6 cm² in all, against 180 cm² of motion within
a flight; the joint angles' 9.7 rad² against 6.1), so a GPDM trained on them carries over.

The body frame of each frame comes from three torso markers: the origin at the first, the x axis
toward the second, the third in the x-y plane. The limb markers' coordinates in that frame,
``(T, 3L)`` (marker-major: ``x, y, z`` of limb 0, then limb 1, ...), are the GPDM's data, with
(``motion=True``) six more columns: the frame's own motion into each frame from the one before
(:func:`frame_motion`), because the body heaves and pitches with every wingbeat and a
constant-velocity body frame cannot follow that at low frame rates.

:class:`BodyFramePrior` predicts frame t from the frames before it:

1. the latents: those of t-1 and t-2 fitted jointly with the frames before them (a causal
   window, by :func:`~torch_gpdm.reconstruct.reconstruct_missing` under the GPDM's dynamics
   density), then the GPDM's one-step mean latent, mapped back to body-frame data;
2. the predicted change of the data from t-1 to t is added to frame t-1's own data where that
   frame saw it (the flight's own marker placement and speed carry over), the mapped mean is used
   where it did not;
3. the body frame: with motion channels, the predicted motion composed onto frame t-1's frame;
   without, constant velocity (the rotation increment repeated, the origin linear). The torso
   markers move rigidly with it.

:meth:`BodyFramePrior.fill` is the offline counterpart: a whole recording's gaps filled from each
frame's other markers through the same model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..predict import ObservationMap
from ..reconstruct import reconstruct_missing
from .measurement import rotation_matrix, rotation_vector

__all__ = ["MOTION_CHANNELS", "BodyFramePredictor", "BodyFramePrior", "body_coordinates", "body_frame_channels",
           "body_frame_data", "body_frame_runs", "body_frames", "frame_motion"]

#: torso triangles thinner than this (the third marker's distance from the first two's line,
#: relative to their spacing) give no reliable frame
_DEGENERATE = 1e-6


def body_frames(torso: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations ``(..., 3, 3)`` (columns: the body's axes in the world) and origins ``(..., 3)``
    of the frames set by ``torso (..., 3, 3)``: three markers, the origin at the first, x toward
    the second, the third in the x-y plane. NaN where a marker is missing or the three are collinear."""
    origin = torso[..., 0, :]
    x_axis = torso[..., 1, :] - origin
    spacing = x_axis.norm(dim=-1, keepdim=True)
    x_axis = x_axis / spacing
    toward = torso[..., 2, :] - origin
    y_axis = toward - (toward * x_axis).sum(-1, keepdim=True) * x_axis
    height = y_axis.norm(dim=-1, keepdim=True)
    y_axis = y_axis / height
    rotation = torch.stack([x_axis, y_axis, torch.linalg.cross(x_axis, y_axis)], dim=-1)
    framed = (height > _DEGENERATE * spacing)[..., None]  # False for NaN too
    return torch.where(framed, rotation, torch.nan), origin


def body_coordinates(markers: torch.Tensor, torso: Sequence[int], limbs: Sequence[int]):
    """The limb markers in the body frame.

    Args:
        markers: ``(T, M, 3)`` world markers, NaN where missing.
        torso: the three marker indices that set the frame (:func:`body_frames`).
        limbs: the ``L`` marker indices the GPDM models.

    Returns:
        ``(coordinates (T, 3L), rotations (T, 3, 3), origins (T, 3))``; NaN where a limb marker or
        the frame is missing.
    """
    markers = torch.as_tensor(markers)
    if markers.ndim != 3 or markers.shape[-1] != 3:
        raise ValueError(f"markers must be (T, M, 3), got shape {tuple(markers.shape)}")
    torso, limbs = _indices("torso", torso, markers.shape[1], 3), _indices("limbs", limbs, markers.shape[1])
    if set(torso) & set(limbs):
        raise ValueError(f"a marker cannot be both torso and limb: {sorted(set(torso) & set(limbs))}")
    rotation, origin = body_frames(markers[:, torso])
    local = (markers[:, limbs] - origin[:, None]) @ rotation  # world -> body: R^T (p - o), row-wise
    return local.reshape(markers.shape[0], -1), rotation, origin


#: the body frame's motion channels: its displacement over the last frame, in the frame before
#: (``dx, dy, dz``), and its rotation over the last frame as a rotation vector (``rx, ry, rz``)
MOTION_CHANNELS = ("frame_dx", "frame_dy", "frame_dz", "frame_rx", "frame_ry", "frame_rz")


def frame_motion(rotation: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """``(T, 6)`` the body frame's motion into each frame from the one before: displacement
    ``R_{t-1}^T (o_t - o_{t-1})`` and rotation vector of ``R_{t-1}^T R_t`` (row 0 NaN), so that
    ``R_t = R_{t-1} exp(r_t)`` and ``o_t = o_{t-1} + R_{t-1} d_t``."""
    out = torch.full((rotation.shape[0], 6), torch.nan, dtype=rotation.dtype, device=rotation.device)
    if rotation.shape[0] > 1:
        before = rotation[:-1].transpose(-1, -2)
        out[1:, :3] = (before @ (origin[1:] - origin[:-1])[..., None])[..., 0]
        out[1:, 3:] = rotation_vector(before @ rotation[1:])
    return out


def body_frame_data(markers: torch.Tensor, torso: Sequence[int], limbs: Sequence[int], *, motion: bool = False):
    """:func:`body_coordinates`, with the frame's motion (:func:`frame_motion`) appended as six
    more columns when ``motion``: ``(data (T, 3L [+ 6]), rotations (T, 3, 3), origins (T, 3))``."""
    coordinates, rotation, origin = body_coordinates(markers, torso, limbs)
    if motion:
        coordinates = torch.cat([coordinates, frame_motion(rotation, origin)], 1)
    return coordinates, rotation, origin


def body_frame_channels(names: Sequence[str], *, motion: bool = False) -> list[str]:
    """Channel names ``name_x, name_y, name_z`` per limb marker (the data's column order), then
    :data:`MOTION_CHANNELS` when ``motion``."""
    return [f"{name}_{axis}" for name in names for axis in "xyz"] + (list(MOTION_CHANNELS) if motion else [])


def body_frame_runs(markers: torch.Tensor, torso: Sequence[int], limbs: Sequence[int], step: int, *,
                    offsets: int = 1, min_length: int = 5, fill=None, motion: bool = False) -> list[torch.Tensor]:
    """Training sequences ``(T_i, 3L [+ 6])`` at every ``step``-th frame: the body-frame coordinates
    (and with ``motion`` the frame's motion between the sampled frames) of the frames where every
    limb marker and the frame are seen, split at the gaps, runs shorter than ``min_length``
    dropped. ``offsets`` evenly spaced starting frames within a step each give their own sequences
    at the same rate (more wingbeats' phases from one recording). ``fill``: a gap filler
    ``(T, L, 3) -> (T, L, 3)`` applied to the body-frame coordinates of the frames that have a body
    frame, before sampling (e.g. :func:`capture.gapfill.pca_fill`: fewer runs cut short by one
    missing marker)."""
    if step < 1 or offsets < 1 or offsets > step:
        raise ValueError(f"need 1 <= offsets <= step, got step={step}, offsets={offsets}")
    coordinates, rotation, origin = body_coordinates(markers, torso, limbs)
    if fill is not None:
        framed = torch.isfinite(rotation).all(-1).all(-1)
        block = coordinates[framed].reshape(-1, len(limbs), 3)
        filled = torch.as_tensor(fill(block.cpu().numpy()), dtype=coordinates.dtype, device=coordinates.device)
        if filled.shape != block.shape:
            raise ValueError(f"fill returned shape {tuple(filled.shape)} for {tuple(block.shape)}")
        coordinates = coordinates.clone()
        coordinates[framed] = filled.reshape(-1, coordinates.shape[1])
    runs = []
    for start in sorted({round(k * step / offsets) for k in range(offsets)}):
        block = coordinates[start::step]
        if motion:
            block = torch.cat([block, frame_motion(rotation[start::step], origin[start::step])], 1)
        good = torch.isfinite(block).all(1).to(torch.int8)
        edges = torch.diff(torch.cat([good.new_zeros(1), good, good.new_zeros(1)])).nonzero().flatten().tolist()
        runs += [block[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_length]
    return runs


def _indices(what: str, indices: Sequence[int], count: int, exactly: int | None = None) -> list[int]:
    indices = [int(i) for i in indices]
    if exactly is not None and len(indices) != exactly:
        raise ValueError(f"{what} needs exactly {exactly} marker indices, got {len(indices)}")
    if not indices or len(set(indices)) != len(indices) or any(not 0 <= i < count for i in indices):
        raise ValueError(f"{what} must be distinct marker indices in [0, {count}), got {indices}")
    return indices


class BodyFramePredictor:
    """One-step marker prediction in the body frame (module docstring, steps 1-3) with any model
    of the body-frame data: a subclass gives :meth:`step`.

    Args:
        torso: the three marker indices that set the body frame.
        limbs: the ``L`` marker indices of the model's coordinates, in column order.
        motion: the model's data end with the frame's motion (:data:`MOTION_CHANNELS`): the body
            frame is then stepped by the model too, its predicted change applied to the last
            frame's motion (no change: constant velocity), instead of at constant velocity.
    """

    def __init__(self, torso: Sequence[int], limbs: Sequence[int], *, motion: bool = False):
        self.torso, self.limbs, self.motion = [int(i) for i in torso], [int(i) for i in limbs], bool(motion)
        if len(self.torso) != 3 or set(self.torso) & set(self.limbs):
            raise ValueError(f"need three torso markers apart from the limbs, got torso {self.torso}, "
                             f"limbs {self.limbs}")

    def step(self, data: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's body-frame data ``(R, D)`` at frames ``rows`` (predicted from ``rows - 1``
        and ``rows - 2``) and at ``rows - 1`` (its own reading of that frame), from the flight's
        ``data (T, D)`` (:func:`body_frame_data`; NaN where unseen)."""
        raise NotImplementedError

    def predict(self, markers: torch.Tensor, frames: Sequence[int] | None = None) -> torch.Tensor:
        """Frame t's markers ``(T, M, 3)`` (torso and limbs; NaN for the other markers, the first
        two frames and where the body frame of t-1 or t-2 is missing) from frames t-1 and t-2;
        ``frames``: predict only these (the rest NaN; e.g. the last, for a labeller)."""
        markers = torch.as_tensor(markers)
        data, rotation, origin = body_frame_data(markers, self.torso, self.limbs, motion=self.motion)
        out = torch.full_like(markers, torch.nan)
        if markers.shape[0] < 3:
            return out
        framed = torch.isfinite(rotation).all(-1).all(-1)
        seen = torch.isfinite(data)
        usable = torch.zeros(markers.shape[0], dtype=torch.bool, device=markers.device)
        usable[2:] = framed[1:-1] & framed[:-2] & seen[1:-1].any(1) & seen[:-2].any(1)
        if frames is not None:
            wanted = torch.zeros_like(usable)
            wanted[torch.as_tensor(list(frames), dtype=torch.long, device=markers.device)] = True
            usable &= wanted
        rows = usable.nonzero().flatten()
        if len(rows) == 0:
            return out
        model_next, model_now = self.step(data, rows)
        last = data[rows - 1]
        stepped = torch.where(torch.isfinite(last), last + model_next - model_now, model_next)
        r1, o1 = rotation[rows - 1], origin[rows - 1]
        count = 3 * len(self.limbs)
        if self.motion:  # the frame's own predicted motion, composed onto the last frame
            predicted_rotation = r1 @ rotation_matrix(stepped[:, count + 3:])
            predicted_origin = o1 + (r1 @ stepped[:, count:count + 3, None])[..., 0]
        else:  # the last increment, once more
            predicted_rotation = r1 @ (rotation[rows - 2].transpose(-1, -2) @ r1)
            predicted_origin = 2 * o1 - origin[rows - 2]
        torso_local = (markers[rows - 1][:, self.torso] - o1[:, None]) @ r1
        local = torch.cat([torso_local, stepped[:, :count].reshape(len(rows), len(self.limbs), 3)], 1)
        world = local @ predicted_rotation.transpose(-1, -2) + predicted_origin[:, None]
        out[rows[:, None], torch.tensor(self.torso + self.limbs, device=out.device)[None]] = world
        return out


class BodyFramePrior(BodyFramePredictor):
    """:class:`BodyFramePredictor` with a GPDM (module docstring, step 1).

    Args:
        model: a trained order-2 GPDM on :func:`body_frame_runs`: ``3L`` columns of the limbs'
            body-frame coordinates in the data's length unit, or ``3L + 6`` with the frame's
            motion (``motion=True`` there), which then steps the body frame too.
        torso, limbs: as :class:`BodyFramePredictor`.
        window: the latents of t-1 and t-2 are fitted jointly with the frames before them, up to
            ``window`` frames ending at t-1, under the GPDM's dynamics density (a causal
            sliding-window MAP: one frame's markers alone leave the latent ambiguous where the map
            is many-to-one, the frames before pin it down); below 3: each frame on its own.
    """

    def __init__(self, model, torso: Sequence[int], limbs: Sequence[int], *, window: int = 5):
        count = 3 * len(list(limbs))
        if model.data_dim not in (count, count + len(MOTION_CHANNELS)):
            raise ValueError(f"the GPDM has D={model.data_dim} columns, the {count // 3} limb markers need {count} "
                             f"(or {count + len(MOTION_CHANNELS)} with the frame's motion)")
        super().__init__(torso, limbs, motion=model.data_dim > count)
        if isinstance(window, bool) or int(window) != window or window < 0:
            raise ValueError(f"window must be a whole number of frames >= 0, got {window!r}")
        self.window = int(window)
        if model.spec.order != 2:
            raise ValueError("the body-frame prior steps an order-2 GPDM (its one-step mean needs t-1 and t-2)")
        self.model = model
        self.observe = ObservationMap(model)
        self.prior = model.motion_prior()
        # a channel constant over the training frames (e.g. a synthetic flight's roll) carries no
        # information, and its learned scale is so large that any value off the constant throws
        # a latent fitted to it off the manifold: such channels are not used to place latents
        spread = model.Y.std(0) if model.Y.shape[0] > 1 else torch.zeros_like(model.mean)
        self.informative = spread > 1e-9 * float(spread.max().clamp(min=1e-300))

    def latents(self, data: torch.Tensor, *, sequence_noise: bool = False) -> torch.Tensor:
        """Each frame's latent ``(T, q)`` fitted to its visible body-frame data ``(T, D)`` on its
        own (frames with none seen stay NaN; channels constant in training are not used).
        ``sequence_noise``: with the frames' own noise about the model, estimated over all of them
        (:func:`~torch_gpdm.reconstruct.excess_noise`; for a whole recording, not a few frames)."""
        data = self._placing(data)
        out = torch.full((data.shape[0], self.model.latent_dim), torch.nan, dtype=data.dtype, device=data.device)
        rows = torch.isfinite(data).any(1).nonzero().flatten()
        if len(rows):
            out[rows] = reconstruct_missing(self.model, data[rows], dynamics=False,
                                            sequence_noise=sequence_noise).latents
        return out

    def _placing(self, data: torch.Tensor) -> torch.Tensor:
        """``data (T, D)`` in the model's dtype and device with the channels constant in training
        set missing: what places latents, per frame and in the window alike."""
        data = torch.as_tensor(data, dtype=self.model.X.dtype, device=self.model.X.device)
        return torch.where(self.informative, data, torch.nan)

    def step(self, data: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        data = self._placing(data)
        reach = max(self.window, 2)
        used = torch.unique(torch.cat([rows - k for k in range(1, reach + 1)]).clamp(min=0))
        latents = torch.full((data.shape[0], self.model.latent_dim), torch.nan, dtype=data.dtype, device=data.device)
        latents[used] = self.latents(data[used])
        previous, before = latents[rows - 1], latents[rows - 2]
        if self.window > 2:
            previous, before = previous.clone(), before.clone()
            for k, t in enumerate(rows.tolist()):
                first = max(0, t - self.window)
                while not bool(torch.isfinite(data[first:t]).any(1).all()):
                    first += 1  # the window starts after the last frame that shows nothing
                if t - first < 3:
                    continue  # too short for the dynamics to add anything: the frames' own fits stand
                fitted = reconstruct_missing(self.model, data[first:t], dynamics=True, start=latents[first:t]).latents
                previous[k], before[k] = fitted[-1], fitted[-2]
        stepped = self.prior.one_step(previous, before, with_variance=False)[0]
        return self.observe(stepped, with_variance=False)[0], self.observe(previous, with_variance=False)[0]

    def fill(self, markers: torch.Tensor, *, offset_frames: int = 6, filled_frames=None) -> torch.Tensor:
        """The missing limb markers of a whole recording ``(T, M, 3)`` filled offline (a copy;
        markers it does not model, and frames without a body frame, stay as they are).

        Each frame's latent is fitted to what that frame shows (its other limb markers and the
        frame's motion), with the recording's own noise about the model added to the training
        noise (:func:`~torch_gpdm.reconstruct.excess_noise`: a prior whose noise is on its bound
        would otherwise place a flight that sits off the training loop far off the manifold), and
        the GPDM's map gives the hidden markers there; the model's coordinates
        are then shifted by the recording's own offset from the model, which carries the flight's
        own marker placement into the gap: its residual on the frames that see the marker, averaged
        over the ``offset_frames`` frames either side (the offset changes slowly, one frame's
        residual also holds that frame's model error), interpolated linearly across the gap.
        (Measured on Cynopterus at ~120 fps, the three wingtips hidden for a wingbeat: 1.07 cm
        median with each frame's own residual, 1.03 averaged over 2 frames either side, 0.99 over 6.)
        The frames are fitted on their own, not under the dynamics: over a whole unseen flight the
        learned dynamics pull the latents off what the markers show (measured on Cynopterus 02 at
        ~120 fps, a wingtip hidden for a wingbeat: 0.6 cm median model error in the gap frame by
        frame, 1.2-3.7 cm under the dynamics).

        ``filled_frames``: ``(T,)`` frames whose torso was itself filled (e.g. by PCA): their body
        frame places the markers, but the frame's motion into and out of them is not used to fit
        latents (it is not an observation, and a small error there moves the latent far).
        """
        markers = torch.as_tensor(markers, dtype=self.model.X.dtype, device=self.model.X.device)
        data, rotation, origin = body_frame_data(markers, self.torso, self.limbs, motion=self.motion)
        count = 3 * len(self.limbs)
        if filled_frames is not None and self.motion:
            filled = torch.as_tensor(filled_frames, dtype=torch.bool, device=data.device)
            if filled.shape != (data.shape[0],):
                raise ValueError(f"filled_frames must be ({data.shape[0]},) flags, got shape {tuple(filled.shape)}")
            touched = filled.clone()
            touched[1:] |= filled[:-1]  # the motion into the frame after one that was filled
            data = data.clone()
            data[touched, count:] = torch.nan
        out = markers.clone()
        rows = (torch.isfinite(rotation).all(-1).all(-1) & torch.isfinite(data).any(1)).nonzero().flatten()
        if len(rows) == 0:
            return out
        if isinstance(offset_frames, bool) or int(offset_frames) != offset_frames or offset_frames < 0:
            raise ValueError(f"offset_frames must be a whole number of frames >= 0, got {offset_frames!r}")
        mean = self.observe(self.latents(data[rows], sequence_noise=True), with_variance=False)[0][:, :count]
        coordinates = data[rows, :count]
        residual = _interpolate_over_gaps(_local_mean(coordinates - mean, int(offset_frames)), rows)
        filled = torch.where(torch.isfinite(coordinates), coordinates, mean + residual)
        world = filled.reshape(len(rows), len(self.limbs), 3) @ rotation[rows].transpose(-1, -2) + origin[rows, None]
        where = (rows[:, None], torch.tensor(self.limbs, device=out.device)[None])
        out[where] = torch.where(torch.isfinite(out[where]), out[where], world)
        return out


def _local_mean(values: torch.Tensor, reach: int) -> torch.Tensor:
    """``values (T, D)`` averaged over the finite entries within ``reach`` rows either side, at
    each finite entry (NaN entries stay NaN)."""
    if reach == 0:
        return values
    known = torch.isfinite(values)
    padded = torch.nn.functional.pad(torch.nan_to_num(values).T[None], (reach, reach))[0]
    counts = torch.nn.functional.pad(known.to(values.dtype).T[None], (reach, reach))[0]
    window = torch.ones(1, 1, 2 * reach + 1, dtype=values.dtype, device=values.device)
    sums = torch.nn.functional.conv1d(padded[:, None], window)[:, 0].T
    seen = torch.nn.functional.conv1d(counts[:, None], window)[:, 0].T
    return torch.where(known, sums / seen.clamp(min=1), torch.nan)


def _interpolate_over_gaps(values: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """``values (T, D)`` at ``frames (T,)`` with each column's NaN entries filled linearly in time
    between its nearest finite neighbours (held flat past the ends; zero for a column with none)."""
    out = torch.zeros_like(values)
    frames = frames.to(values.dtype)
    for column in range(values.shape[1]):
        known = torch.isfinite(values[:, column])
        if bool(known.any()):
            out[:, column] = torch.as_tensor(np.interp(frames.cpu().numpy(), frames[known].cpu().numpy(),
                                                       values[known, column].cpu().numpy()),
                                             dtype=values.dtype, device=values.device)
    return out
