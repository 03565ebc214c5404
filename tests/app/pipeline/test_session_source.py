"""``torch-gpdm pipeline`` on a capture session folder: detection and triangulation as stage one."""

from __future__ import annotations

import numpy as np
import pytest

from capture.files import read_markers_csv
from capture.synthetic_rig import flapping_markers, ring_rig, write_session
from torch_gpdm.app.pipeline.stages import PipelineOptions, run_pipeline


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    rig = ring_rig(3)
    truth = flapping_markers(16, 4, rig=rig)
    manifest = write_session(tmp_path_factory.mktemp("session") / "flight", rig, truth)
    return truth, manifest.parent


def test_session_markers_are_triangulated_then_need_a_marker_map(session, tmp_path):
    truth, folder = session
    out = tmp_path / "out"
    # the tracks of a session are unlabelled (marker01 ...): the kinematics stage says what it needs
    with pytest.raises(ValueError, match="marker map"):
        run_pipeline(folder, out, PipelineOptions(quick=True))
    markers = read_markers_csv(out / "markers.csv")
    assert markers.n_frames == truth.shape[0]
    # every rendered marker is found: its nearest track stays within 5 mm of the truth (the
    # session's metres are written as the skeleton's centimetres)
    for m in range(truth.shape[1]):
        errors = [np.nanmedian(np.linalg.norm(markers.points[:, k] - 100.0 * truth[:, m], axis=1))
                  for k in range(len(markers.names))]
        assert min(errors) < 0.5
    # the finished markers stage is reused when the run is retried with a map
    with pytest.raises(ValueError):
        run_pipeline(folder, out, PipelineOptions(quick=True, mapping={"marker01": "sternum"}))
    assert (out / ".manifests" / "markers.json").is_file()


def test_a_session_without_calibration_is_named(session, tmp_path):
    _, folder = session
    bare = tmp_path / "bare"
    bare.mkdir()
    for video in folder.glob("*.mkv"):
        (bare / video.name).write_bytes(video.read_bytes())
    with pytest.raises(ValueError, match="calibration"):
        run_pipeline(bare, tmp_path / "out", PipelineOptions(quick=True))


def test_an_output_folder_inside_the_session_does_not_defeat_the_cache(session, monkeypatch):
    _, folder = session
    out = folder / "pipeline_out"
    with pytest.raises(ValueError, match="marker map"):
        run_pipeline(folder, out, PipelineOptions(quick=True))

    def refuse(*args, **kwargs):
        raise AssertionError("the markers stage ran again")

    monkeypatch.setattr("torch_gpdm.app.pipeline.stages.detect_and_triangulate", refuse)
    with pytest.raises(ValueError, match="marker map"):
        run_pipeline(folder, out, PipelineOptions(quick=True))


def _unnamed_tracks(positions_cm: np.ndarray, seed: int, segment: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Session-like tracks in metres from named markers ``(T, M, 3)`` (cm): every ``segment``
    frames each track is handed another marker at random (track linking swaps identities where
    markers cross), and one track is clutter; ``marker_of (T, K)``: the marker each track holds
    (-1: clutter)."""
    rng = np.random.default_rng(seed)
    frames, m, _ = positions_cm.shape
    tracks = np.full((frames, m + 1, 3), np.nan)
    marker_of = np.full((frames, m + 1), -1)
    for start in range(0, frames, segment):
        order = rng.permutation(m + 1)
        for track, marker in enumerate(order):
            rows = slice(start, start + segment)
            if marker < m:
                tracks[rows, track] = positions_cm[rows, marker] / 100.0
                marker_of[rows, track] = marker
            else:
                tracks[rows, track] = np.nanmean(positions_cm[rows], axis=1) / 100.0 + rng.normal(0, 0.05, 3)
    return tracks, marker_of


def test_a_prior_names_the_unnamed_tracks_of_a_session(session, tmp_path, monkeypatch):
    """A prior (the model.pt of a pipeline run on the synthetic flight, seed 0) names the tracks
    of another flight (seed 1) as a session would give them: track identities swap every 8
    frames, a stray track, 0.5 mm noise. Every named marker sits on its true position, and the
    stages after run on the named markers."""
    from capture.files import MarkerTrajectories
    from torch_gpdm.app.pipeline.sources import synthetic_markers

    _, folder = session
    # a prior that names markers models every joint a marker moves (the paper's manifold leaves
    # out the body's displacement and the legs, whose markers it must also place), with the
    # linear + RBF dynamics at balance 1 that labelling was measured with
    prior_options = PipelineOptions(synthetic_frames=100, rounds=20, joints="observed", kernel="linear+rbf",
                                    balance=1.0)
    trained = run_pipeline("synthetic", tmp_path / "prior", prior_options)
    assert trained["stages"]["gpdm"]["status"] == "ran"
    truth, _ = synthetic_markers(48, seed=1)
    tracks, _ = _unnamed_tracks(truth.points, seed=3)
    noisy = tracks + np.random.default_rng(4).normal(0, 0.0005, tracks.shape)  # 0.5 mm

    def triangulated(*args, **kwargs):
        return (MarkerTrajectories([f"marker{k + 1:02d}" for k in range(tracks.shape[1])], noisy),
                {"frame_rate": 120.0, "seconds": 0.0})

    monkeypatch.setattr("torch_gpdm.app.pipeline.stages.detect_and_triangulate", triangulated)
    out = tmp_path / "named"
    report = run_pipeline(folder, out, PipelineOptions(quick=True, prior=str(tmp_path / "prior" / "model.pt")))
    assert all(stage["status"] == "ran" for stage in report["stages"].values())
    labels = report["stages"]["markers"]["labels"]
    named = read_markers_csv(out / "markers.csv")
    assert named.names == truth.names
    given = np.isfinite(named.points).all(-1)
    error = np.linalg.norm(named.points - truth.points, axis=-1)[given]
    assert given.mean() >= 0.95 and labels["labelled_fraction"] >= 0.95
    assert error.max() < 1.0  # cm: no marker took another's point (the closest pair is farther apart)
    assert (out / "tracks.csv").is_file()


def test_prior_options_are_checked(session, tmp_path):
    _, folder = session
    with pytest.raises(FileNotFoundError, match="no GPDM checkpoint"):
        run_pipeline(folder, tmp_path / "out", PipelineOptions(quick=True, prior=str(tmp_path / "none.pt")))
    with pytest.raises(ValueError, match="not both"):
        run_pipeline(folder, tmp_path / "out", PipelineOptions(quick=True, prior=str(tmp_path / "none.pt"),
                                                                mapping={"marker01": "sternum"}))
    with pytest.raises(ValueError, match="names already"):
        run_pipeline("synthetic", tmp_path / "out", PipelineOptions(quick=True, prior=str(tmp_path / "none.pt")))
