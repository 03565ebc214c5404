"""Figures: what is drawn is what was asked (latents, data, projections), layouts per q,
atomic files readable as images of the expected size, and bad input rejected by name."""

from __future__ import annotations

import functools
import itertools
import os

import numpy as np
import pytest
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.image import imread

from torch_gpdm import GPDM
from torch_gpdm.datasets.synthetic import synthetic_bat_flight
from torch_gpdm.plotting import plot_joint_angles, plot_latent_space, plot_loss
from torch_gpdm.training import FitResult, fit

STEPS, N_SAMPLES = 25, 3


@functools.cache
def fitted(q: int, split: bool = False):
    """A tiny fitted model (60 frames; two sequences of 30 when ``split``) and its history."""
    data = synthetic_bat_flight(n_frames=60, seed=1)
    sequences = [data.sequences[0][:30], data.sequences[0][30:]] if split else data.sequences
    model = GPDM(sequences, latent_dim=q, channels=data.channels)
    return fit(model, rounds=2, iterations=3)


def predictions(model):
    mean = model.mean_trajectory(STEPS)
    draws = model.simulate(STEPS, samples=N_SAMPLES, generator=torch.Generator().manual_seed(0))
    return mean, draws


def artists(figure, gid):
    return [a for axes in figure.axes for a in axes.get_children() if a.get_gid() == gid]


def line_data(line) -> np.ndarray:
    """``(T, k)`` coordinates of a Line2D (k=2) or Line3D (k=3)."""
    if hasattr(line, "get_data_3d"):
        return np.column_stack(line.get_data_3d())
    return np.column_stack(line.get_data())


def check_png(figure, path):
    assert path.is_file() and path.stat().st_size > 0
    image = imread(path)
    width, height = (figure.get_size_inches() * figure.dpi).round().astype(int)
    assert image.shape[:2] == (height, width)
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")], "temp file left behind"


# ---------------------------------------------------------------- latent space
@pytest.mark.parametrize("q, n_axes", [(1, 1), (2, 1), (3, 1), (4, 6)])
def test_latent_space_layout_and_file(q, n_axes, tmp_path):
    model, _ = fitted(q)
    mean, draws = predictions(model)
    path = tmp_path / "figs" / f"latent_q{q}.png"
    figure = plot_latent_space(model, simulated=mean, samples=draws, path=path)
    assert isinstance(figure.canvas, FigureCanvasAgg)
    assert len(figure.axes) == n_axes
    check_png(figure, path)
    if q == 3:
        assert figure.axes[0].name == "3d"
        assert figure.axes[0].get_zlabel() == "x3"
    if q == 4:
        labels = [(a.get_xlabel(), a.get_ylabel()) for a in figure.axes]
        assert labels == [(f"x{i + 1}", f"x{j + 1}") for i, j in itertools.combinations(range(4), 2)]
    elif q > 1:
        assert (figure.axes[0].get_xlabel(), figure.axes[0].get_ylabel()) == ("x1", "x2")
    assert figure.legends or figure.axes[0].get_legend() is not None


@pytest.mark.parametrize("q", [1, 2, 3, 4])
def test_latent_space_draws_the_latents_and_predictions(q):
    model, _ = fitted(q)
    mean, draws = predictions(model)
    latents = model.X.detach().numpy()
    figure = plot_latent_space(model, simulated=mean, samples=draws)
    panels = list(itertools.combinations(range(q), 2))[:6] if q >= 4 else [tuple(range(q))]
    n_frames = latents.shape[0]
    for axes, dims in zip(figure.axes, panels):
        (training,) = [a for a in axes.get_lines() if a.get_gid() == "training"]
        (mean_line,) = [a for a in axes.get_lines() if a.get_gid() == "mean"]
        sample_lines = [a for a in axes.get_lines() if a.get_gid() == "sample"]
        assert len(sample_lines) == N_SAMPLES
        if q == 1:  # latent against frame index, predictions after the data
            np.testing.assert_array_equal(line_data(training), np.column_stack([np.arange(n_frames), latents]))
            np.testing.assert_allclose(line_data(mean_line)[:, 0], np.arange(n_frames, n_frames + STEPS))
            np.testing.assert_allclose(line_data(mean_line)[:, 1], mean[:, 0].numpy())
            np.testing.assert_allclose(line_data(sample_lines[2])[:, 1], draws[2, :, 0].numpy())
        else:
            np.testing.assert_array_equal(line_data(training), latents[:, list(dims)])
            np.testing.assert_allclose(line_data(mean_line), mean[:, list(dims)].numpy())
            np.testing.assert_allclose(line_data(sample_lines[1]), draws[1][:, list(dims)].numpy())


def test_direction_arrows_follow_the_trajectory():
    model, _ = fitted(2)
    latents = model.X.detach().numpy()
    figure = plot_latent_space(model, arrow_every=4)
    (quiver,) = artists(figure, "direction")
    np.testing.assert_allclose(quiver.get_offsets(), latents[0:-1:4])
    steps = np.diff(latents, axis=0)[0::4]
    arrows = np.column_stack([quiver.U, quiver.V])
    cosine = (arrows * steps).sum(1) / np.linalg.norm(arrows, axis=1) / np.linalg.norm(steps, axis=1)
    assert (cosine > 0).all()  # same direction as the motion (axes rescaling keeps the sign)
    assert len(artists(plot_latent_space(fitted(3)[0]), "direction")) == 1


@pytest.mark.parametrize("q", [1, 2, 3])
def test_sequences_are_not_joined(q):
    model, _ = fitted(q, split=True)
    latents = model.X.detach().numpy()
    lines = artists(plot_latent_space(model), "training")
    assert len(lines) == 2
    for line, rows in zip(lines, (slice(0, 30), slice(30, 60))):
        drawn = line_data(line)
        expected = latents[rows] if q > 1 else np.column_stack([np.arange(60)[rows], latents[rows]])
        np.testing.assert_array_equal(drawn, expected)


def test_latent_space_rejects_bad_shapes():
    model, _ = fitted(3)
    mean, draws = predictions(model)
    with pytest.raises(ValueError, match=r"simulated must have shape \(T, q\).*\(25, 2\)"):
        plot_latent_space(model, simulated=mean[:, :2])
    with pytest.raises(ValueError, match=r"simulated .*\(3, 25, 3\)"):
        plot_latent_space(model, simulated=draws)
    with pytest.raises(ValueError, match=r"samples must have shape \(S, T, q\).*\(25, 3\)"):
        plot_latent_space(model, samples=mean)
    with pytest.raises(ValueError, match=r"samples .*\(3, 25, 4\)"):
        plot_latent_space(model, samples=torch.cat([draws, draws[..., :1]], dim=-1))
    with pytest.raises(ValueError, match="NaN"):
        plot_latent_space(model, simulated=torch.full((4, 3), float("nan")))
    with pytest.raises(ValueError, match="arrow_every"):
        plot_latent_space(model, arrow_every=0)


# ---------------------------------------------------------------- joint angles
def test_joint_angles_draw_data_reconstruction_and_extrapolation(tmp_path):
    model, _ = fitted(3)
    future = model.mean_trajectory(STEPS)
    path = tmp_path / "joints.png"
    figure = plot_joint_angles(model, extrapolated=future, path=path)
    check_png(figure, path)
    data = (model.Y + model.mean).numpy()
    top = np.argsort(-data.var(axis=0), kind="stable")[:6]
    assert len(figure.axes) == 6
    assert [a.get_title() for a in figure.axes] == [model.channels[j] for j in top]
    recon, _ = model.project(model.X.detach())
    extrap, extrap_var = model.project(future)
    n_frames = data.shape[0]
    for axes, column in zip(figure.axes, top):
        lines = {line.get_gid(): line for line in axes.get_lines()}
        np.testing.assert_array_equal(lines["data"].get_ydata(), data[:, column])
        np.testing.assert_allclose(lines["reconstruction"].get_ydata(), recon[:, column].numpy())
        np.testing.assert_array_equal(lines["extrapolation"].get_xdata(), np.arange(n_frames, n_frames + STEPS))
        np.testing.assert_allclose(lines["extrapolation"].get_ydata(), extrap[:, column].numpy())
        (band,) = [c for c in axes.collections if c.get_gid() == "extrapolation-band"]
        low, high = band.get_paths()[0].vertices[:, 1].min(), band.get_paths()[0].vertices[:, 1].max()
        sd = extrap_var[:, column].sqrt().numpy()
        np.testing.assert_allclose([low, high], [(extrap[:, column].numpy() - 2 * sd).min(),
                                                 (extrap[:, column].numpy() + 2 * sd).max()])
    assert [c.get_gid() for c in figure.axes[0].collections].count("reconstruction-band") == 1


def test_joint_angles_draw_the_held_out_data_after_the_fitted_frames():
    model, _ = fitted(3)
    n_frames, dims = model.Y.shape
    truth = np.arange(7.0 * dims).reshape(7, dims)
    figure = plot_joint_angles(model, held_out=truth, channels=[0, 4])
    for axes, column in zip(figure.axes, [0, 4]):
        (line,) = [a for a in axes.get_lines() if a.get_gid() == "held-out"]
        np.testing.assert_array_equal(line.get_xdata(), np.arange(n_frames, n_frames + 7))
        np.testing.assert_array_equal(line.get_ydata(), truth[:, column])
    labels = [t.get_text() for legend in figure.legends for t in legend.get_texts()]
    assert "held-out data" in labels
    with pytest.raises(ValueError, match=r"held_out must have shape \(T, D\) with D=15"):
        plot_joint_angles(model, held_out=np.zeros((5, 3)))


@pytest.mark.parametrize("q", [1, 2, 4])
def test_joint_angles_for_each_latent_dimension(q):
    model, _ = fitted(q)
    figure = plot_joint_angles(model, extrapolated=model.mean_trajectory(10), max_channels=3)
    assert len(figure.axes) == 3
    assert all(len(artists(figure, gid)) == 3 for gid in ("data", "reconstruction", "extrapolation"))


def test_joint_angles_named_channels_in_order_and_sequences_apart():
    model, _ = fitted(2, split=True)
    names = ["elbow_flexion", "body_pitch", "shoulder_elevation", "wrist_flexion", "d3_mcp_flexion"]
    figure = plot_joint_angles(model, channels=names)
    assert [a.get_title() for a in figure.axes] == names  # the empty sixth panel is removed
    assert not artists(figure, "extrapolation")
    for axes in figure.axes:
        data_lines = [line for line in axes.get_lines() if line.get_gid() == "data"]
        assert [tuple(line.get_xdata()[[0, -1]]) for line in data_lines] == [(0, 29), (30, 59)]
    assert [a.get_title() for a in plot_joint_angles(model, channels="body_pitch").axes] == ["body_pitch"]
    assert [a.get_title() for a in plot_joint_angles(model, channels=[0, -1]).axes] == [
        model.channels[0], model.channels[-1]]


def test_joint_angles_reject_bad_input():
    model, _ = fitted(3)
    with pytest.raises(ValueError, match=r"unknown channel\(s\) \['knee'\]; available: .*shoulder_elevation"):
        plot_joint_angles(model, channels=["elbow_flexion", "knee"])
    with pytest.raises(ValueError, match="out of range for D=15"):
        plot_joint_angles(model, channels=[15])
    with pytest.raises(ValueError, match="channels is empty"):
        plot_joint_angles(model, channels=[])
    with pytest.raises(ValueError, match="max_channels"):
        plot_joint_angles(model, max_channels=0)
    with pytest.raises(ValueError, match=r"extrapolated must have shape \(T, q\).*\(5, 2\)"):
        plot_joint_angles(model, extrapolated=torch.zeros(5, 2))
    unnamed = GPDM(model.Y.numpy(), latent_dim=2)
    with pytest.raises(ValueError, match="no channel names"):
        plot_joint_angles(unnamed, channels=["elbow_flexion"])


# ------------------------------------------------------------------------ loss
def test_loss_plots_the_objective(tmp_path):
    model, history = fitted(2)
    path = tmp_path / "loss.png"
    figure = plot_loss(history, path=path)
    check_png(figure, path)
    assert len(figure.axes) == 1
    (line,) = artists(figure, "objective")
    np.testing.assert_array_equal(line.get_ydata(), history.objective)
    np.testing.assert_array_equal(line.get_xdata(), np.arange(len(history.objective)))
    np.testing.assert_array_equal(artists(plot_loss(FitResult(model, history)), "objective")[0].get_ydata(),
                                  history.objective)  # a FitResult
    np.testing.assert_array_equal(artists(plot_loss([3.0, 2.0, 1.5]), "objective")[0].get_ydata(), [3, 2, 1.5])


def test_loss_rejects_empty_history():
    with pytest.raises(ValueError, match="non-empty"):
        plot_loss([])
    with pytest.raises(ValueError, match="list of floats"):
        plot_loss(["a", "b"])


# ---------------------------------------------------------------------- saving
def test_save_is_atomic_and_keeps_normal_permissions(tmp_path, monkeypatch):
    path = tmp_path / "loss.png"
    figure = plot_loss([3.0, 2.0], path=path)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(type(figure), "savefig", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_loss([5.0, 1.0], path=path)
    assert path.read_bytes() == before  # the old file is untouched, no temp file remains
    assert [p.name for p in tmp_path.iterdir()] == ["loss.png"]


def test_save_rejects_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="cannot save a figure as 'xyz'"):
        plot_loss([1.0], path=tmp_path / "loss.xyz")
    assert not list(tmp_path.iterdir())
    plot_loss([1.0], path=tmp_path / "loss.pdf")
    assert (tmp_path / "loss.pdf").read_bytes().startswith(b"%PDF")
