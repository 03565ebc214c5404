"""The loaders' common return type: NaN-free sequences sharing named channels."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .gaps import apply_gaps, as_2d


@dataclass
class MotionData:
    """Contiguous, NaN-free motion sequences that share named channels.

    Attributes:
        sequences: one ``(T_i, D)`` float64 array per contiguous sequence, all finite.
        channels: the ``D`` channel names.
        source: file path, or a tag such as ``"synthetic:bat"``.
        frame_rate: frames per second, ``None`` where unknown.
        frame_index: per sequence, ``(T_i,)`` int original frame number (0-based) of each row.
        meta: anything else (units, markers, phase labels, dropped runs, ...).
    """

    sequences: list[np.ndarray]
    channels: list[str]
    source: str
    frame_rate: float | None = None
    frame_index: list[np.ndarray] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.channels = [str(c) for c in self.channels]
        if not isinstance(self.sequences, (list, tuple)) or len(self.sequences) == 0:
            raise ValueError(f"{self.source}: MotionData needs at least one sequence")
        seqs = []
        for i, s in enumerate(self.sequences):
            s = np.asarray(s, dtype=np.float64)
            if s.ndim != 2 or s.shape[0] == 0 or s.shape[1] != len(self.channels):
                raise ValueError(
                    f"{self.source}: sequence {i} has shape {s.shape}, expected (T>0, "
                    f"{len(self.channels)}) to match the channels"
                )
            if not np.isfinite(s).all():
                raise ValueError(f"{self.source}: sequence {i} contains NaN or inf values")
            seqs.append(s)
        self.sequences = seqs
        if self.frame_index is None:
            starts = np.cumsum([0] + [len(s) for s in seqs[:-1]])
            self.frame_index = [np.arange(a, a + len(s)) for a, s in zip(starts, seqs)]
        if len(self.frame_index) != len(seqs):
            raise ValueError(
                f"{self.source}: {len(self.frame_index)} frame_index arrays for "
                f"{len(seqs)} sequences"
            )
        fidx = []
        for i, (f, s) in enumerate(zip(self.frame_index, seqs)):
            f = np.asarray(f, dtype=np.int64)
            if f.shape != (len(s),):
                raise ValueError(
                    f"{self.source}: frame_index[{i}] has shape {f.shape}, expected ({len(s)},)"
                )
            fidx.append(f)
        self.frame_index = fidx
        if self.frame_rate is not None:
            self.frame_rate = float(self.frame_rate)
            if not self.frame_rate > 0:
                raise ValueError(f"{self.source}: frame_rate must be > 0, got {self.frame_rate}")

    @property
    def n_frames(self) -> int:
        """Total number of frames over all sequences."""
        return int(sum(len(s) for s in self.sequences))

    @property
    def dim(self) -> int:
        """Number of channels ``D``."""
        return len(self.channels)

    @property
    def segments(self) -> list[int]:
        """0-based start row of each sequence in :meth:`stacked`."""
        return [int(a) for a in np.cumsum([0] + [len(s) for s in self.sequences[:-1]])]

    def stacked(self) -> np.ndarray:
        """All sequences stacked in order, ``(N, D)`` with ``N = n_frames``."""
        return np.concatenate(self.sequences, axis=0)

    @classmethod
    def from_array(
        cls,
        y,
        channels: list[str] | None = None,
        *,
        gaps: str = "raise",
        max_gap: int = 10,
        min_length: int = 20,
        source: str = "array",
        frame_rate: float | None = None,
        frame_index=None,
        meta: dict | None = None,
    ) -> MotionData:
        """Build from one ``(T, D)`` array with NaN/inf marking missing values.

        ``frame_index`` (``(T,)`` int, default ``0..T-1``) is the original frame number of each
        row; runs are contiguous in row order. ``min_length`` only applies when the data is split.
        """
        y = as_2d(y, source)
        if channels is None:
            channels = [f"c{j}" for j in range(y.shape[1])]
        channels = [str(c) for c in channels]
        if len(channels) != y.shape[1]:
            raise ValueError(
                f"{source}: {len(channels)} channel names for an array of shape {y.shape}"
            )
        if frame_index is None:
            frame_index = np.arange(y.shape[0])
        frame_index = np.asarray(frame_index, dtype=np.int64)
        if frame_index.shape != (y.shape[0],):
            raise ValueError(
                f"{source}: frame_index has shape {frame_index.shape}, expected ({y.shape[0]},)"
            )
        y, runs, info = apply_gaps(y, channels, gaps, max_gap, min_length, source)
        info["dropped_runs"] = [
            (int(frame_index[a]), int(frame_index[b - 1]) + 1) for a, b in info["dropped_runs"]
        ]
        meta = {**(meta or {}), **info}
        return cls(
            sequences=[y[a:b] for a, b in runs],
            channels=channels,
            source=source,
            frame_rate=frame_rate,
            frame_index=[frame_index[a:b] for a, b in runs],
            meta=meta,
        )
