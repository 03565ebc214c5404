"""Figures of a fitted GPDM: latent trajectories, joint angles and the fit's objective.

Every function builds a :class:`matplotlib.figure.Figure` on the non-interactive Agg canvas
(no pyplot, no global figure registry, never ``show``), returns it, and when ``path`` is given
also writes it atomically (a temporary file in the same folder, then ``os.replace``), in the
format named by the file's suffix (PNG when there is none).

Colours follow Figs. 2-3 of the bat-flight GPDM paper: training latents / data blue (data
black), mean prediction red, sampled trajectories green. Artists carry a ``gid`` so that
callers and tests can find them: ``"training"``, ``"direction"``, ``"mean"``, ``"sample"``
(latent space); ``"data"``, ``"reconstruction"``, ``"extrapolation"`` and their
``"*-band"`` fills (joint angles); ``"objective"`` (loss).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .files import atomic_write

TRAINING_COLOR, MEAN_COLOR, SAMPLE_COLOR, DATA_COLOR = "tab:blue", "tab:red", "tab:green", "black"
HELD_OUT_COLOR = "tab:gray"
#: the most pair panels drawn for q >= 4
MAX_PAIR_PANELS = 6
LATENT_LEGEND = ("training latents", "mean prediction", "samples")
JOINT_LEGEND = ("data", "reconstruction", "reconstruction ± 2 sd", "held-out data", "extrapolation",
                "extrapolation ± 2 sd")
#: about this many direction arrows along the training trajectory by default
N_ARROWS = 30


# ------------------------------------------------------------------ helpers
def _numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().to(torch.float64).numpy()
    return np.asarray(value, dtype=np.float64)


def _trajectory(name: str, value, ndim: int, latent_dim: int, width: str = "q") -> np.ndarray:
    """``value`` as a float array with ``ndim`` dimensions and last dimension ``latent_dim`` (called ``width``)."""
    array = _numpy(value)
    expected = f"(T, {width})" if ndim == 2 else f"(S, T, {width})"
    if array.ndim != ndim or array.shape[-1] != latent_dim or array.shape[-2] == 0:
        raise ValueError(
            f"{name} must have shape {expected} with {width}={latent_dim} and T >= 1, got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _sequence_slices(model) -> list[slice]:
    """Row ranges of the model's sequences in the stacked ``(N, ...)`` arrays."""
    lengths = [int(n) for n in model.lengths]
    return [slice(start, start + n) for start, n in zip(model.segments, lengths)]


def new_figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path) -> None:
    """Write ``figure`` to ``path`` atomically (temp file in the same folder, then ``os.replace``)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    supported = figure.canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ValueError(f"cannot save a figure as {fmt!r} ({path}); supported formats: {sorted(supported)}")
    atomic_write(path, lambda stream: figure.savefig(stream, format=fmt, dpi=figure.dpi))


def _legend(owner, axes, order=None, **options):
    """A legend of ``axes``'s labelled artists (in ``order`` when given) on ``owner`` (the axes
    or the figure); faint artists get opaque legend keys so they stay readable."""
    handles, labels = axes.get_legend_handles_labels()
    if order is not None:
        pairs = dict(zip(labels, handles))
        labels = [label for label in order if label in pairs]
        handles = [pairs[label] for label in labels]
    legend = owner.legend(handles, labels, fontsize="small", **options)
    for handle in legend.legend_handles:
        if handle is not None and handle.get_alpha() is not None and handle.get_alpha() < 0.5:
            handle.set_alpha(0.6)
            if hasattr(handle, "set_linewidth"):
                handle.set_linewidth(max(handle.get_linewidth(), 1.5))
    return legend


def finish_figure(figure: Figure, path) -> Figure:
    if path is not None:
        _save(figure, path)
    return figure


def _unit_steps(points: np.ndarray, spans: np.ndarray, length: float) -> np.ndarray:
    """Steps ``points[t+1] - points[t]`` ``(T-1, k)`` rescaled to ``length`` of each axis's span,
    so arrows look the same size whatever the axes' scales."""
    steps = np.diff(points, axis=0) / spans
    norms = np.linalg.norm(steps, axis=1, keepdims=True)
    return np.where(norms > 0, steps / np.where(norms > 0, norms, 1.0), 0.0) * length * spans


# -------------------------------------------------------------- latent space
def plot_latent_space(
    model,
    *,
    simulated=None,
    samples=None,
    path=None,
    title: str | None = None,
    arrow_every: int | None = None,
) -> Figure:
    """Latent trajectories, like Fig. 2 of the bat-flight GPDM paper.

    Args:
        model: a fitted :class:`~torch_gpdm.GPDM`; its training latents ``X (N, q)`` are drawn
            in blue (line and points), one line per sequence, with small arrows every
            ``arrow_every``-th frame showing the direction of motion.
        simulated: a mean prediction ``(T, q)`` (e.g. ``model.mean_trajectory(T)``), red.
        samples: sampled trajectories ``(S, T, q)`` (e.g. ``model.simulate(T, samples=S)``),
            thin semi-transparent green.
        path: if given, also write the figure there (atomically).
        title: figure title; default names the latent dimension.
        arrow_every: frames between arrows; default gives about 30 arrows in all.

    Layout: q=1 latent against frame index (predictions placed after the data); q=2 one 2-D
    axes; q=3 one 3-D axes; q>=4 a grid of 2-D panels for the pairs (x1, x2), (x1, x3), ...,
    at most 6.

    Raises:
        ValueError: ``simulated`` or ``samples`` of the wrong shape, or a bad ``arrow_every``.
    """
    latents = _numpy(model.X)
    n_frames, q = latents.shape
    mean = None if simulated is None else _trajectory("simulated", simulated, 2, q)
    draws = None if samples is None else _trajectory("samples", samples, 3, q)
    if arrow_every is None:
        arrow_every = max(1, n_frames // N_ARROWS)
    if int(arrow_every) != arrow_every or arrow_every < 1:
        raise ValueError(f"arrow_every must be a positive integer, got {arrow_every!r}")
    slices = _sequence_slices(model)
    title = title if title is not None else f"GPDM latent space (q = {q})"

    if q == 1:
        figure = new_figure(8.0, 4.0)
        axes = figure.add_subplot()
        _latent_against_time(axes, latents, slices, mean, draws)
        _legend(axes, axes, LATENT_LEGEND, loc="best")
    elif q <= 3:
        figure = new_figure(7.0, 6.0)
        axes = figure.add_subplot(projection="3d" if q == 3 else None)
        _latent_panel(axes, latents, slices, mean, draws, tuple(range(q)), arrow_every)
        _legend(axes, axes, LATENT_LEGEND, loc="best")
    else:
        pairs = list(itertools.combinations(range(q), 2))[:MAX_PAIR_PANELS]
        n_cols = min(3, len(pairs))
        n_rows = math.ceil(len(pairs) / n_cols)
        figure = new_figure(4.2 * n_cols, 3.8 * n_rows + 0.5)
        for i, pair in enumerate(pairs):
            axes = figure.add_subplot(n_rows, n_cols, i + 1)
            _latent_panel(axes, latents, slices, mean, draws, pair, arrow_every)
        _legend(figure, figure.axes[0], LATENT_LEGEND, loc="outside lower center", ncols=3)
    figure.suptitle(title)
    return finish_figure(figure, path)


def _latent_panel(axes, latents, slices, mean, draws, dims: tuple[int, ...], arrow_every: int) -> None:
    """Training latents, arrows, samples and mean on the axes ``dims`` (2 or 3 of them)."""
    columns = list(dims)
    shown = [latents[:, columns]] + ([] if mean is None else [mean[:, columns]])
    shown += [] if draws is None else [draws[..., columns].reshape(-1, len(columns))]
    every_point = np.concatenate(shown, axis=0)
    spans = np.ptp(every_point, axis=0)
    spans = np.where(spans > 0, spans, 1.0)

    if draws is not None:
        for s, draw in enumerate(draws):
            axes.plot(*draw[:, columns].T, color=SAMPLE_COLOR, lw=0.8, alpha=0.4, gid="sample",
                      label="samples" if s == 0 else "_nolegend_", zorder=1)
    for i, rows in enumerate(slices):
        axes.plot(*latents[rows][:, columns].T, "-o", color=TRAINING_COLOR, lw=1.0, ms=2.5,
                  gid="training", label="training latents" if i == 0 else "_nolegend_", zorder=2)
    starts, steps = [], []
    for rows in slices:
        sequence = latents[rows][:, columns]
        if len(sequence) < 2:
            continue
        frames = np.arange(0, len(sequence) - 1, arrow_every)
        starts.append(sequence[frames])
        steps.append(_unit_steps(sequence, spans, 0.05)[frames])
    if starts:
        starts, steps = np.concatenate(starts), np.concatenate(steps)
        if len(columns) == 3:
            axes.quiver(*starts.T, *steps.T, color="navy", lw=0.9, arrow_length_ratio=0.5, gid="direction")
        else:
            axes.quiver(*starts.T, *steps.T, color="navy", angles="xy", scale_units="xy", scale=1.0,
                        width=0.004, headwidth=4, headlength=5, gid="direction", zorder=3)
    if mean is not None:
        axes.plot(*mean[:, columns].T, color=MEAN_COLOR, lw=1.6, gid="mean", label="mean prediction", zorder=4)
    axes.set_xlabel(f"x{columns[0] + 1}")
    axes.set_ylabel(f"x{columns[1] + 1}")
    if len(columns) == 3:
        axes.set_zlabel(f"x{columns[2] + 1}")
    else:
        axes.grid(alpha=0.3)


def _latent_against_time(axes, latents, slices, mean, draws) -> None:
    """q = 1: the latent coordinate over frame index; predictions continue after the data."""
    n_frames = latents.shape[0]
    if draws is not None:
        after = np.arange(n_frames, n_frames + draws.shape[1])
        for s, draw in enumerate(draws):
            axes.plot(after, draw[:, 0], color=SAMPLE_COLOR, lw=0.8, alpha=0.4, gid="sample",
                      label="samples" if s == 0 else "_nolegend_", zorder=1)
    for i, rows in enumerate(slices):
        frames = np.arange(rows.start, rows.stop)
        axes.plot(frames, latents[rows, 0], "-o", color=TRAINING_COLOR, lw=1.0, ms=2.5, gid="training",
                  label="training latents" if i == 0 else "_nolegend_", zorder=2)
    if mean is not None:
        after = np.arange(n_frames, n_frames + mean.shape[0])
        axes.plot(after, mean[:, 0], color=MEAN_COLOR, lw=1.6, gid="mean", label="mean prediction", zorder=4)
    axes.axvline(n_frames - 0.5, color="grey", lw=0.8, ls=":")
    axes.set_xlabel("frame")
    axes.set_ylabel("x1")
    axes.grid(alpha=0.3)


# -------------------------------------------------------------- joint angles
def _resolve_channels(model, channels, max_channels, spread: np.ndarray) -> list[int]:
    """Column indices to draw: the named/indexed ``channels``, or the ``max_channels`` columns
    with the largest variance (largest first)."""
    data_dim = spread.shape[0]
    if channels is None:
        if isinstance(max_channels, bool) or int(max_channels) != max_channels or max_channels < 1:
            raise ValueError(f"max_channels must be a positive integer, got {max_channels!r}")
        return [int(i) for i in np.argsort(-spread, kind="stable")[: int(max_channels)]]
    if isinstance(channels, (str, int, np.integer)):
        channels = [channels]
    channels = list(channels)
    if not channels:
        raise ValueError("channels is empty: name at least one channel, or pass None for the highest-variance ones")
    names = model.channels
    chosen, unknown = [], []
    for channel in channels:
        if isinstance(channel, str):
            if names is None:
                raise ValueError(
                    f"channel {channel!r} named but the model has no channel names; give column indices "
                    f"0..{data_dim - 1}"
                )
            if channel in names:
                chosen.append(names.index(channel))
            else:
                unknown.append(channel)
        elif isinstance(channel, (int, np.integer)) and not isinstance(channel, bool):
            if not -data_dim <= channel < data_dim:
                raise ValueError(f"channel index {channel} out of range for D={data_dim} columns")
            chosen.append(int(channel) % data_dim)
        else:
            raise ValueError(f"channels must be names or column indices, got {channel!r}")
    if unknown:
        raise ValueError(f"unknown channel(s) {unknown}; available: {names}")
    return chosen


def plot_joint_angles(model, *, extrapolated=None, held_out=None, channels=None, max_channels: int = 6,
                      path=None) -> Figure:
    """Data, reconstruction and extrapolation per channel over frame index, like Fig. 3 of the
    bat-flight GPDM paper.

    Args:
        model: a fitted :class:`~torch_gpdm.GPDM`. Each panel shows one data column in its
            original units: the training data (black), the reconstruction
            ``model.project(model.X)`` (blue, with a +-2 sd band), one line per sequence.
        extrapolated: a latent trajectory ``(T, q)`` (e.g. ``model.mean_trajectory(T)``); its
            projection is drawn in red with a +-2 sd band at frames ``N .. N+T-1``, after the data.
        held_out: the data's true continuation ``(T_h, D)`` in its original units (frames held out
            of the fit), drawn in grey at frames ``N .. N+T_h-1``, under the extrapolation.
        channels: column names (from ``model.channels``) or indices to draw, all of them, in
            the order given; default the ``max_channels`` highest-variance columns.
        max_channels: how many columns the default choice draws.
        path: if given, also write the figure there (atomically).

    Raises:
        ValueError: ``extrapolated`` or ``held_out`` of the wrong shape; unknown channel names (the message lists
            the available ones) or indices out of range.
    """
    n_frames, q = model.X.shape
    future = None if extrapolated is None else _trajectory("extrapolated", extrapolated, 2, q)
    data = _numpy(model.Y + model.mean)
    truth = None if held_out is None else _trajectory("held_out", held_out, 2, data.shape[1], "D")
    chosen = _resolve_channels(model, channels, max_channels, data.var(axis=0))
    recon_mean, recon_var = (_numpy(a) for a in model.project(model.X.detach()))
    if future is not None:
        future_mean, future_var = (_numpy(a) for a in model.project(torch.as_tensor(future)))
        future_frames = np.arange(n_frames, n_frames + future.shape[0])
    slices = _sequence_slices(model)

    n_cols = 1 if len(chosen) <= 3 else 2
    n_rows = math.ceil(len(chosen) / n_cols)
    figure = new_figure(7.0 * n_cols, 2.3 * n_rows + 0.9)
    panels = figure.subplots(n_rows, n_cols, sharex=True, squeeze=False)
    for k, (axes, column) in enumerate(zip(panels.flat, chosen)):
        first = k == 0
        for i, rows in enumerate(slices):
            frames = np.arange(rows.start, rows.stop)
            label = i == 0 and first
            sd = np.sqrt(recon_var[rows, column])
            axes.fill_between(frames, recon_mean[rows, column] - 2 * sd, recon_mean[rows, column] + 2 * sd,
                              color=TRAINING_COLOR, alpha=0.2, lw=0, gid="reconstruction-band",
                              label="reconstruction ± 2 sd" if label else "_nolegend_")
            axes.plot(frames, data[rows, column], color=DATA_COLOR, lw=1.0, gid="data",
                      label="data" if label else "_nolegend_")
            axes.plot(frames, recon_mean[rows, column], color=TRAINING_COLOR, lw=1.2, ls="--",
                      gid="reconstruction", label="reconstruction" if label else "_nolegend_")
            if i > 0:
                axes.axvline(rows.start - 0.5, color="grey", lw=0.6, ls=":")
        if truth is not None:
            axes.plot(np.arange(n_frames, n_frames + truth.shape[0]), truth[:, column], color=HELD_OUT_COLOR,
                      lw=1.0, gid="held-out", label="held-out data" if first else "_nolegend_")
        if future is not None:
            sd = np.sqrt(future_var[:, column])
            axes.fill_between(future_frames, future_mean[:, column] - 2 * sd, future_mean[:, column] + 2 * sd,
                              color=MEAN_COLOR, alpha=0.2, lw=0, gid="extrapolation-band",
                              label="extrapolation ± 2 sd" if first else "_nolegend_")
            axes.plot(future_frames, future_mean[:, column], color=MEAN_COLOR, lw=1.2, gid="extrapolation",
                      label="extrapolation" if first else "_nolegend_")
        if truth is not None or future is not None:  # where the fitted frames end
            axes.axvline(n_frames - 0.5, color="grey", lw=0.8, ls=":")
        axes.set_title(model.channels[column] if model.channels is not None else f"channel {column}",
                       fontsize="medium")
        axes.grid(alpha=0.3)
    for axes in panels.flat[len(chosen):]:
        axes.remove()
    for axes in panels[-1]:
        axes.set_xlabel("frame")
    if n_cols == 2 and len(chosen) % 2:
        panels[-2, -1].xaxis.set_tick_params(labelbottom=True)
        panels[-2, -1].set_xlabel("frame")
    _legend(figure, panels.flat[0], JOINT_LEGEND, loc="outside lower center", ncols=6)
    figure.suptitle("GPDM reconstruction" + (" and extrapolation" if future is not None else ""))
    return finish_figure(figure, path)


# --------------------------------------------------------------------- loss
def plot_loss(history, path=None) -> Figure:
    """The objective (negative log posterior) after each round of a fit.

    Args:
        history: a :class:`~torch_gpdm.training.FitHistory` (anything with ``.objective``, a list of
            floats with the start value first), a ``FitResult``, or the list itself.
        path: if given, also write the figure there (atomically).

    Raises:
        ValueError: no objective values, or not a 1-D list of numbers.
    """
    if hasattr(history, "history") and not hasattr(history, "objective"):
        history = history.history
    values = getattr(history, "objective", history)
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"history.objective must be a list of floats, got {type(values).__name__}") from error
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"history.objective must be a non-empty 1-D list of floats, got shape {values.shape}")
    figure = new_figure(6.5, 4.0)
    axes = figure.add_subplot()
    axes.plot(np.arange(values.size), values, "-o", color=TRAINING_COLOR, ms=3.5, gid="objective")
    axes.set_xlabel("round (0 = start)")
    axes.set_ylabel("objective (negative log posterior)")
    axes.xaxis.get_major_locator().set_params(integer=True)
    axes.ticklabel_format(axis="y", useOffset=False, style="plain")
    axes.grid(alpha=0.3)
    finite = values[np.isfinite(values)]
    if finite.size:
        axes.set_title(f"objective {values[0]:.6g} → {values[-1]:.6g} in {values.size - 1} rounds",
                       fontsize="medium")
    return finish_figure(figure, path)


def plot_trajectory_samples(model, samples, *, max_samples: int = 30, path=None, title: str | None = None) -> Figure:
    """The paper's Fig. 2 for HMC trajectory samples: training latents (blue, arrows for the
    direction of motion), the mean prediction (red) and up to ``max_samples`` sampled
    trajectories (green), 2-D, 3-D, or pairs of axes for q >= 4 (see :func:`plot_latent_space`).

    Args:
        model: the fitted :class:`~torch_gpdm.GPDM` the samples came from.
        samples: a :class:`~torch_gpdm.sampling.TrajectorySamples` (``latents (S, T, q)``,
            ``mean_prediction (T, q)``, ``start (order, q)``); each drawn line begins at the fixed
            start states, so it visibly continues the training trajectory.
        max_samples: draw at most this many samples, evenly spaced through the draws.
        path: if given, also write the figure there (atomically).
        title: figure title; default names q and the number of samples.
    """
    if isinstance(max_samples, bool) or int(max_samples) != max_samples or max_samples < 1:
        raise ValueError(f"max_samples must be a positive integer, got {max_samples!r}")
    latents = torch.as_tensor(samples.latents).detach()
    total = latents.shape[0]
    if total > max_samples:
        latents = latents[torch.linspace(0, total - 1, int(max_samples)).round().long()]
    start = torch.as_tensor(samples.start).detach()
    drawn = torch.cat([start.expand(latents.shape[0], *start.shape), latents], dim=1)
    mean = torch.cat([start, torch.as_tensor(samples.mean_prediction).detach()])
    if title is None:
        title = f"GPDM latent space (q = {model.latent_dim}): {total} HMC trajectory samples"
    return plot_latent_space(model, simulated=mean, samples=drawn, path=path, title=title)


def plot_tracked_markers(names, points, flags, *, markers: int = 4, time=None, time_label: str = "frame",
                         path=None) -> Figure:
    """The tracked markers with the most filled or relabelled values: ``points (T, M, 3)`` as
    three coordinates over time, the input's own values as dots, the filled ones as crosses and
    the relabelled ones as rings (``flags (T, M)``: codes of
    :data:`torch_gpdm.app.marker_tracking.FLAGS`: 0 missing, 1 observed, 2 filled, 3 relabelled)."""
    points, flags = _numpy(points), np.asarray(flags)
    if points.ndim != 3 or points.shape[2] != 3 or flags.shape != points.shape[:2]:
        raise ValueError(f"points must be (T, M, 3) and flags (T, M), got {points.shape} and {flags.shape}")
    t = np.arange(points.shape[0]) if time is None else np.asarray(time)
    changed = ((flags == 2) | (flags == 3)).sum(0)
    shown = [int(m) for m in np.argsort(-changed, kind="stable")[:markers]]
    figure = new_figure(10, 2.2 * len(shown) + 0.6)
    axes = figure.subplots(len(shown), 1, sharex=True, squeeze=False)[:, 0]
    styles = {1: ("observed", ".", 3), 2: ("filled", "x", 5), 3: ("relabelled", "o", 5)}
    for ax, m in zip(axes, shown):
        for k, colour in zip(range(3), ("C0", "C1", "C2")):
            ax.plot(t, points[:, m, k], color=colour, lw=0.6, alpha=0.5)
            for code, (label, marker, size) in styles.items():
                at = flags[:, m] == code
                if at.any():
                    ax.plot(t[at], points[at, m, k], marker, color=colour, ms=size, mfc="none" if code == 3 else None,
                            label=f"{label}" if k == 0 else None, linestyle="none")
        ax.set_title(f"{names[m]}: {int((flags[:, m] == 2).sum())} filled, {int((flags[:, m] == 3).sum())} relabelled",
                     fontsize="small")
        ax.set_ylabel("x, y, z")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(time_label)
    _legend(figure, axes[0], order=["observed", "filled", "relabelled"], loc="outside lower center", ncols=3)
    return finish_figure(figure, path)
