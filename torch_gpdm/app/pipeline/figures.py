"""Figures of the pipeline that need more than a GPDM: the paper's Fig. 4 (flight phases), and the
joints its Fig. 3 shows.

Built on the Agg canvas like :mod:`torch_gpdm.plotting` (no display needed) and written
atomically through its helpers.
"""

from __future__ import annotations

import re

import numpy as np
from matplotlib.figure import Figure

from torch_gpdm.plotting import finish_figure, new_figure

from .phases import PHASE_NAMES

__all__ = ["PHASE_COLOURS", "paper_channels", "plot_flight_phases"]

#: the joints of the paper's Fig. 3: the shoulder's and elbow's rotations and the phalanges
_PAPER_JOINTS = re.compile(r"^(shoulder_|elbow_|mcp\d|ip\d)")

#: coasting, accelerating
PHASE_COLOURS = ("tab:blue", "tab:red")


def paper_channels(channels) -> list[str] | None:
    """The channels of the paper's Fig. 3 among ``channels`` (the shoulder and elbow rotations and
    the phalanges, in the model's order); ``None`` (the plot's own choice) when there are none."""
    chosen = [c for c in channels or [] if _PAPER_JOINTS.match(c)]
    return chosen or None


def _phase_spans(axes, time, labels) -> None:
    edges = np.flatnonzero(np.diff(labels)) + 1
    starts, stops = np.concatenate([[0], edges]), np.concatenate([edges, [len(labels)]])
    seen = set()
    for a, b in zip(starts, stops):
        k = int(labels[a])
        right = time[b] if b < len(time) else time[-1]
        axes.axvspan(time[a], right, color=PHASE_COLOURS[k], alpha=0.15,
                     label=None if k in seen else PHASE_NAMES[k])
        seen.add(k)


def plot_flight_phases(time, speed, smoothed, labels, latents, latent_labels, *, time_label: str = "time (s)",
                       speed_label: str = "speed", path=None) -> Figure:
    """Body speed over time split into phases, and the latent manifold coloured by phase (Fig. 4).

    Args:
        time: ``(T,)`` time of each speed sample; speed, smoothed: ``(T,)`` raw and smoothed speed.
        labels: ``(T,)`` phase per sample (0 coasting, 1 accelerating).
        latents: ``(N, q)`` latent points, q >= 1; latent_labels: ``(N,)`` their phases (-1: none).
        path: if given, also write the figure there (atomically).
    Raises:
        ValueError: mismatched shapes.
    """
    time, speed, smoothed, labels = (np.asarray(v) for v in (time, speed, smoothed, labels))
    latents, latent_labels = np.asarray(latents, dtype=np.float64), np.asarray(latent_labels)
    if not (time.shape == speed.shape == smoothed.shape == labels.shape) or time.ndim != 1:
        raise ValueError(f"time, speed, smoothed and labels must be (T,) alike, got {time.shape}, {speed.shape}, "
                         f"{smoothed.shape}, {labels.shape}")
    if latents.ndim != 2 or latent_labels.shape != (latents.shape[0],):
        raise ValueError(f"latents must be (N, q) and latent_labels (N,), got {latents.shape}, {latent_labels.shape}")
    figure = new_figure(11.0, 4.2)
    left = figure.add_subplot(1, 2, 1)
    _phase_spans(left, time, labels)
    left.plot(time, speed, color="0.6", lw=0.8, label="speed")
    left.plot(time, smoothed, color="k", lw=1.5, label="smoothed")
    left.set_xlabel(time_label)
    left.set_ylabel(speed_label)
    left.set_title("body speed and flight phases")
    left.legend(fontsize="small")
    three_d = latents.shape[1] >= 3
    right = figure.add_subplot(1, 2, 2, projection="3d" if three_d else None)
    dims = latents[:, :3] if three_d else np.column_stack([latents[:, 0], latents[:, 1] if latents.shape[1] > 1
                                                          else np.arange(len(latents))])
    right.plot(*dims.T, color="0.8", lw=0.6)
    for k, name in enumerate(PHASE_NAMES):
        chosen = latent_labels == k
        if chosen.any():
            right.scatter(*dims[chosen].T, s=8, color=PHASE_COLOURS[k], label=name)
    right.set_title("latent manifold by phase")
    right.set_xlabel("x1")
    right.set_ylabel("x2" if latents.shape[1] > 1 else "frame")
    if three_d:
        right.set_zlabel("x3")
    right.legend(fontsize="small")
    return finish_figure(figure, path)
