"""The synthetic rig end to end: render lossless videos of markers on known 3-D paths through known
cameras, read them as a session, detect (``capture.detect``), match, link and triangulate, and compare
with the known paths. Occlusions and merged blobs are part of the scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.cameras import CameraRig
from capture.detect import DetectionTable, MarkerDetector
from capture.files import MarkerTrajectories
from capture.markers3d import reconstruct_markers
from capture.session import Session
from capture.synthetic_rig import flapping_markers, merged_pairs, render_frame, ring_rig, write_session

T, M = 48, 6
RADIUS = 0.008


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    rig = ring_rig(4)
    truth = flapping_markers(T, M, rig=rig)
    occlusions = {rig[2].name: np.zeros((T, M), bool), rig[1].name: np.zeros((T, M), bool)}
    occlusions[rig[2].name][8:20, 3] = True
    occlusions[rig[1].name][25:35, 4] = True
    occlusions[rig[1].name][25:35, 5] = True
    folder = tmp_path_factory.mktemp("rig")
    manifest = write_session(folder, rig, truth, marker_radius=RADIUS, occlusions=occlusions)
    session = Session.load(manifest)
    detector = MarkerDetector(sigma=2.0)
    table = DetectionTable(session.names)
    for index, images in session.frame_sets():
        for name, image in images.items():
            table.add(name, index, detector.detect(image))
    session.close()
    table.save_csv(folder / "detections.csv")
    return rig, truth, occlusions, manifest, table


def _match_tracks(result: MarkerTrajectories, truth):
    """For every true marker, the track closest to it on average, and the per-frame 3-D error."""
    errors = {}
    for m in range(truth.shape[1]):
        d = np.linalg.norm(result.points - truth[:, m:m + 1], axis=-1)  # (T, K)
        k = int(np.nanargmin(np.nanmean(d, axis=0)))
        errors[m] = d[:, k]
    return errors


def test_videos_round_trip_losslessly(scene):
    rig, truth, occlusions, manifest, _ = scene
    session = Session.load(manifest)
    try:
        assert len(session) == T
        frame = session.frame_set(17)[rig[2].name]
    finally:
        session.close()
    from capture.synthetic_rig import _background

    expected = render_frame(rig[2], truth[17], marker_radius=RADIUS, background=_background(rig[2].size, 2),
                            hidden=occlusions[rig[2].name][17])
    np.testing.assert_array_equal(frame, expected)


def test_scene_has_merged_blobs_and_occlusions(scene):
    rig, truth, _, _, table = scene
    focal = rig[0].matrix[0, 0]
    merges = merged_pairs(rig, truth, radius_px=focal * RADIUS / 2.0)
    assert merges[0].sum() >= 3  # markers 0 and 1 pass over each other in camera 1's view
    counts = table.counts()
    assert min(counts.values()) < T * M  # merged and hidden markers are missing from some views


def test_reconstruction_matches_the_known_paths(scene):
    _, truth, _, manifest, table = scene
    calibration = CameraRig.load(manifest.parent / "calibration.toml")
    result, report = reconstruct_markers(calibration, table, max_step=0.06)
    assert result.points.shape[1] >= M
    errors = _match_tracks(result, truth)
    all_errors = np.concatenate([e[np.isfinite(e)] for e in errors.values()])
    for m, e in errors.items():
        assert np.isfinite(e).mean() >= 0.9, f"marker {m} covered in {np.isfinite(e).mean():.0%} of frames"
    assert np.sqrt(np.mean(all_errors ** 2)) < 0.00075  # RMS below 0.75 mm (markers 8 mm, rig 2 m across)
    assert all_errors.max() < 0.005
    assert report["reprojection_px"]["median"] < 0.5


def test_cli_triangulate_writes_csv_npz_and_report(scene, tmp_path):
    from torch_gpdm.app.cli.capture_rig import build_parser
    from torch_gpdm.datasets import load_bat_csv

    _, _, _, manifest, _ = scene
    out = tmp_path / "markers.csv"
    args = build_parser().parse_args(["triangulate", str(manifest), "--out", str(out), "--npz", str(tmp_path / "m.npz")])
    assert args.run(args) == 0
    report = json.loads((tmp_path / "markers.report.json").read_text())
    assert report["route"] == "automatic" and report["frames"] == T
    assert report["markers"] == M  # the default linking gate keeps each marker in one track
    written = MarkerTrajectories.load_npz(tmp_path / "m.npz")
    from_csv = MarkerTrajectories.load_csv(out)
    np.testing.assert_allclose(from_csv.points, written.points, atol=1e-8, equal_nan=True)
    # the AEML reader takes it as it takes the bat files: the complete frames, in runs
    data = load_bat_csv(out, gaps="split", min_length=1)
    assert data.meta["markers"] == written.names
    complete = np.isfinite(written.points).all(axis=(1, 2))
    np.testing.assert_allclose(np.concatenate([np.asarray(seq) for seq in data.sequences]),
                               written.points[complete].reshape(int(complete.sum()), -1), atol=1e-8)
