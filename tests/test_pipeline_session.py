"""``torch-gpdm pipeline`` on a capture session folder: detection and triangulation as stage one."""

from __future__ import annotations

import numpy as np
import pytest

from capture.synthetic_rig import flapping_markers, ring_rig, write_session
from kinematics.markers import read_marker_csv
from torch_gpdm.app.pipeline import PipelineOptions, run_pipeline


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
    markers = read_marker_csv(out / "markers.csv")
    assert markers.n_frames == truth.shape[0]
    # every rendered marker is found: its nearest track stays within 5 mm of the truth
    for m in range(truth.shape[1]):
        errors = [np.nanmedian(np.linalg.norm(markers.positions[:, k] - truth[:, m], axis=1))
                  for k in range(len(markers.names))]
        assert min(errors) < 0.005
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

    monkeypatch.setattr("torch_gpdm.app.pipeline.detect_and_triangulate", refuse)
    with pytest.raises(ValueError, match="marker map"):
        run_pipeline(folder, out, PipelineOptions(quick=True))
