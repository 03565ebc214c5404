"""Cross-view matching, track linking and hand labels, on points whose truth is chosen here."""

from __future__ import annotations

import numpy as np
import pytest

from capture.correspond import epipolar_distances, match_frame
from capture.labels import read_labels, write_labels
from capture.markers3d import triangulate_labels
from capture.synthetic_rig import ring_rig
from capture.tracks import link_tracks


@pytest.fixture
def rig():
    return ring_rig(4)


def _views(rig, points, rng, noise=0.2):
    """Shuffled, noisy pixels per camera and the true index of each."""
    out, order = [], []
    for camera in rig:
        pixels = camera.project(points) + rng.normal(0, noise, (len(points), 2))
        perm = rng.permutation(len(points))
        out.append(pixels[perm])
        order.append(perm)
    return out, order


def _nearest_errors(found, truth):
    d = np.linalg.norm(found[:, None] - truth[None], axis=-1)
    return d.min(axis=0), d.argmin(axis=0)


def test_epipolar_distance_is_zero_for_true_pairs_and_large_otherwise(rig):
    points = np.random.default_rng(0).uniform(-0.2, 0.2, (10, 3))
    a, b = rig[0], rig[1]
    d = epipolar_distances(rig, 0, 1, a.normalize(a.project(points)), b.normalize(b.project(points)))
    assert np.abs(np.diag(d)).max() < 1e-6
    assert np.median(d[~np.eye(10, dtype=bool)]) > 5


def test_matches_shuffled_detections(rig):
    rng = np.random.default_rng(1)
    truth = rng.uniform(-0.25, 0.25, (12, 3))
    views, order = _views(rig, truth, rng)
    found = match_frame(rig, views)
    assert len(found) == 12
    errors, _ = _nearest_errors(found.points, truth)
    assert errors.max() < 0.002  # 2 mm for 0.2 px noise at 2 m
    assert (found.views >= 0).all()
    # each matched detection really is the same marker in every camera
    for p in range(12):
        markers = {int(order[c][found.views[c, p]]) for c in range(4)}
        assert len(markers) == 1


def test_occluded_views_and_spurious_blobs(rig):
    rng = np.random.default_rng(2)
    truth = rng.uniform(-0.25, 0.25, (8, 3))
    views, order = _views(rig, truth, rng)
    hidden = int(np.flatnonzero(order[0] == 3)[0])
    views[0] = np.delete(views[0], hidden, axis=0)  # marker 3 occluded in camera 0
    views[2] = np.vstack([views[2], [[5.0, 5.0], [600.0, 20.0]]])  # glints
    found = match_frame(rig, views)
    errors, which = _nearest_errors(found.points, truth)
    assert len(found) == 8 and errors.max() < 0.002
    assert (found.views[:, which[3]] >= 0).sum() == 3
    assert set(found.unmatched[2]) >= {len(views[2]) - 2, len(views[2]) - 1}


def test_merged_blob_serves_two_markers(rig):
    camera = rig[0]
    a = np.array([0.05, 0.02, 0.1])
    ray = a - camera.center
    b = a + 0.05 * ray / np.linalg.norm(ray)  # 5 cm behind a on camera 0's line of sight
    truth = np.stack([a, b, [-0.1, 0.1, 0.0]])
    views = [c.project(truth) for c in rig]
    assert np.linalg.norm(views[0][0] - views[0][1]) < 1e-9
    views[0] = views[0][1:]  # one blob for both
    found = match_frame(rig, views)
    errors, which = _nearest_errors(found.points, truth)
    assert len(found) == 3 and errors.max() < 1e-6
    shared = found.views[0, which[:2]]
    assert sorted(shared.tolist()) == [-1, 0]  # one of them took the blob, the other did without


def test_two_view_ambiguity_is_reported():
    rig = ring_rig(2)
    a, b = rig[0], rig[1]
    # two points on one epipolar plane: both cameras' centres and the two points coplanar
    base = b.center - a.center
    p = np.array([0.0, 0.0, 0.05])
    q = p + 0.2 * base / np.linalg.norm(base) + 0.05 * (p - a.center) / np.linalg.norm(p - a.center)
    views = [a.project(np.stack([p, q])), b.project(np.stack([p, q]))]
    found = match_frame(rig, views)
    assert found.ambiguous.any()
    clear = match_frame(ring_rig(4), [c.project(np.stack([p, q])) for c in ring_rig(4)])
    assert not clear.ambiguous.any()


def test_match_frame_rejects_bad_input(rig):
    with pytest.raises(ValueError, match="all 4 cameras"):
        match_frame(rig, [np.zeros((1, 2))] * 3)
    with pytest.raises(ValueError, match="finite"):
        match_frame(rig, [np.full((1, 2), np.nan)] * 4)


def test_link_tracks_keeps_identities_through_a_crossing_and_a_gap():
    t = np.linspace(0, 1, 30)[:, None]
    a = np.hstack([t, t, 0 * t])
    b = np.hstack([t, 1 - t, 0 * t])  # crosses a at t = 0.5, 0.035 per frame apart in y there
    frames = []
    for k in range(30):
        pts = [a[k], b[k]] if not 10 <= k < 12 else [b[k]]  # a unseen for two frames
        frames.append(np.array(pts)[::-1] if k % 2 else np.array(pts))
    tracks = link_tracks(frames, max_step=0.05, max_gap=2)
    assert tracks.shape == (30, 2, 3)
    ia = int(np.argmin(np.linalg.norm(tracks[0] - a[0], axis=1)))
    np.testing.assert_allclose(np.delete(tracks[:, ia], [10, 11], axis=0), np.delete(a, [10, 11], axis=0))
    assert np.isnan(tracks[10:12, ia]).all()
    np.testing.assert_allclose(tracks[:, 1 - ia], b)


def test_labels_round_trip_and_triangulation(tmp_path, rig):
    rng = np.random.default_rng(4)
    truth = rng.uniform(-0.2, 0.2, (5, 3, 3))  # (T, M, 3)
    pixels = rig.project(truth)  # (C, T, M, 2)
    pixels[1, 2, 0] = np.nan  # not labelled there
    names = ["shdR", "elbR", "wstR"]
    frames = np.arange(10, 15)
    path = write_labels(tmp_path / "labels.csv", rig.names, names, frames, pixels)
    back_names, back_frames, back_pixels = read_labels(path, rig.names)
    assert back_names == names and back_frames.tolist() == frames.tolist()
    np.testing.assert_allclose(back_pixels, pixels, atol=1e-4, equal_nan=True)
    result, report = triangulate_labels(rig, path)
    np.testing.assert_allclose(result.points, truth, atol=1e-4)
    assert result.names == names and result.frames.tolist() == frames.tolist()
    assert report["reprojection_px"]["max"] < 0.01
    assert np.isnan(result.errors[2, 0, 1])


def test_bad_label_files_are_named(tmp_path, rig):
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,camera,x,y\n0,cam01,1,2\n")
    with pytest.raises(ValueError, match="missing \\['marker'\\]"):
        read_labels(bad, rig.names)
    bad.write_text("frame,camera,marker,x,y\n0,camXX,m,1,2\n")
    with pytest.raises(ValueError, match="unknown camera 'camXX'"):
        read_labels(bad, rig.names)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_labels(tmp_path / "nope.csv", rig.names)


def test_flagged_merged_blob_is_left_out_when_other_views_suffice(rig):
    truth = np.array([[0.05, 0.02, 0.1], [0.05, 0.02, 0.1 + 0.004], [-0.1, 0.1, 0.0]])
    views = [c.project(truth) for c in rig]
    # camera 0 sees markers 0 and 1 as one blob whose centroid lies between them (~1 px from each)
    views[0] = np.vstack([views[0][:2].mean(axis=0), views[0][2]])
    flags = [np.array([True, False])] + [np.zeros(3, bool)] * 3
    plain = match_frame(rig, views)
    flagged = match_frame(rig, views, merged=flags)
    plain_errors, _ = _nearest_errors(plain.points, truth)
    flagged_errors, which = _nearest_errors(flagged.points, truth)
    assert plain_errors[:2].max() > 2e-4  # the blob's centroid pulls a point off
    assert flagged_errors.max() < 1e-6
    assert (flagged.views[0, which[:2]] == -1).all()
    with pytest.raises(ValueError, match="merged flags"):
        match_frame(rig, views, merged=[np.zeros(1, bool)] * 4)


def test_reconstruct_applies_subframe_delays(rig):
    from capture.detect import Blobs, DetectionTable
    from capture.markers3d import reconstruct_markers

    T = 20
    start = np.array([[-0.1, 0.0, 0.0], [0.1, 0.05, 0.1]])
    velocity = np.array([[0.01, 0.0, 0.005], [-0.005, 0.01, 0.0]])  # m per frame, straight lines
    lag = {rig[2].name: 0.5}  # camera 2's frame i shows the world at time i - 0.5
    table = DetectionTable(rig.names)
    for i in range(T):
        for camera in rig:
            xy = camera.project(start + velocity * (i - lag.get(camera.name, 0.0)))
            table.add(camera.name, i, Blobs(xy, np.full(2, 9), np.full(2, 100.0), np.zeros(2, bool)))
    truth = start[None] + velocity[None] * np.arange(T)[:, None, None]
    ignored, _ = reconstruct_markers(rig, table, reprojection_px=10.0, max_step=0.05)
    aligned, _ = reconstruct_markers(rig, table, reprojection_px=10.0, max_step=0.05, subframes=lag)

    def worst(result):
        d = np.linalg.norm(result.points[:, :, None] - truth[:, None], axis=-1)  # (T, K, M)
        return np.nanmin(d, axis=1).max()

    assert worst(ignored) > 5e-4
    # what is left is the curvature of the projection across half a frame, a few micrometres
    assert worst(aligned) < 2e-5
