"""White-marker detection (threshold + LoG after Lin et al., WACV 2017) against rendered truth.

Frames are rendered here: Gaussian spots at known sub-pixel centres on a textured background,
with sensor noise. The centres used to render are the truth the detections are checked against.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.detect import DetectionTable, MarkerDetector, iterative_threshold, median_background


def grid(shape):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    return xx.astype(np.float64), yy.astype(np.float64)


def textured_background(shape, rng) -> np.ndarray:
    xx, yy = grid(shape)
    return np.clip(60 + 35 * np.sin(xx / 40.0) * np.cos(yy / 30.0) + rng.normal(0, 6, shape), 0, 255)


def render(background, centres, rng, amplitude=170.0, spot_sigma=2.0, noise=2.0) -> np.ndarray:
    """uint8 frame: ``background`` plus one Gaussian spot per ``(x, y)`` centre, plus noise."""
    xx, yy = grid(background.shape)
    image = background.astype(np.float64).copy()
    for cx, cy in centres:
        image += amplitude * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * spot_sigma ** 2))
    return np.clip(np.rint(image + rng.normal(0, noise, image.shape)), 0, 255).astype(np.uint8)


def nearest_errors(found, truth):
    """Distance from each true centre to its nearest detection, and the detections' owners."""
    d = np.linalg.norm(np.asarray(truth)[:, None, :] - np.asarray(found)[None, :, :], axis=2)
    return d.min(axis=1), d.argmin(axis=1)


def separated_centres(n, shape, rng, margin=15, spacing=20.0):
    centres = []
    while len(centres) < n:
        c = rng.uniform([margin, margin], [shape[1] - margin, shape[0] - margin])
        if all(np.hypot(*(c - other)) > spacing for other in centres):
            centres.append(c)
    return np.array(centres)


def test_iterative_threshold_matches_the_fixed_point_worked_by_hand():
    # two levels 0 and 100: T = 0.6 * 0 + 0.4 * 100 = 40 once they are split
    hist = np.zeros(256)
    hist[0], hist[100] = 5000, 40
    assert iterative_threshold(hist) == pytest.approx(40.0, abs=0.25)
    # 10 (1000 px), 50 (100 px), 200 (10 px): below {10}, above {50, 200} -> 6 + 0.4 * 7000 / 110
    hist = np.zeros(256)
    hist[10], hist[50], hist[200] = 1000, 100, 10
    assert iterative_threshold(hist) == pytest.approx(6 + 0.4 * 7000 / 110, abs=0.25)
    # the weight is the paper's 0.6 below / 0.4 above; another weight moves T as the formula says
    assert iterative_threshold(hist, below_weight=0.5) == pytest.approx(5 + 0.5 * 7000 / 110, abs=0.25)
    assert iterative_threshold(np.zeros(256)) == float("inf")


def test_known_marker_centres_are_found_to_a_tenth_of_a_pixel():
    rng = np.random.default_rng(0)
    shape = (360, 480)
    background = textured_background(shape, rng)
    truth = separated_centres(25, shape, rng)
    frame = render(background, truth, rng)
    detector = MarkerDetector(sigma=2.0, background=np.rint(background).astype(np.uint8))
    blobs = detector.detect(frame)
    assert len(blobs) == len(truth)  # every marker, no false positive from the texture
    errors, owners = nearest_errors(blobs.xy, truth)
    assert len(set(owners)) == len(truth)
    assert errors.max() < 0.15 and np.median(errors) < 0.08
    assert not blobs.merged.any()
    assert blobs.xy.dtype == np.float64 and blobs.area.min() >= detector.min_area


def test_background_subtraction_removes_static_bright_things():
    rng = np.random.default_rng(1)
    shape = (120, 160)
    lamp = [(40.0, 40.0)]  # a bright static spot: part of the background
    background = render(textured_background(shape, rng), lamp, rng, noise=0.0)
    frame = render(background, [(110.3, 80.6)], rng)
    with_background = MarkerDetector(background=background).detect(frame)
    assert len(with_background) == 1
    assert np.hypot(*(with_background.xy[0] - (110.3, 80.6))) < 0.15
    without = MarkerDetector().detect(frame)
    assert len(without) >= 2  # the lamp is found too when nothing is subtracted
    # a median over frames with a moving marker recovers the background
    frames = [render(background, [(20.0 + 12 * k, 100.0)], rng, noise=0.0) for k in range(9)]
    np.testing.assert_array_equal(median_background(frames), background)


def test_touching_markers_are_split_and_flagged():
    rng = np.random.default_rng(2)
    background = np.full((120, 160), 40.0)
    truth = np.array([(60.0, 60.0), (66.0, 61.0)])  # 3 spot sigmas apart: their blobs touch
    frame = render(background, truth, rng, noise=1.5)
    detector = MarkerDetector(background=background.astype(np.uint8))
    blobs = detector.detect(frame)
    assert len(blobs) == 2 and blobs.merged.all()
    errors, owners = nearest_errors(blobs.xy, truth)
    assert sorted(owners) == [0, 1] and errors.max() < 0.5
    single = MarkerDetector(background=background.astype(np.uint8), split_merged=False).detect(frame)
    assert len(single) == 1 and single.merged[0]  # elongated: flagged even when not split
    assert np.hypot(*(single.xy[0] - truth.mean(axis=0))) < 0.3
    # far apart: two ordinary markers
    apart = MarkerDetector(background=background.astype(np.uint8)).detect(
        render(background, [(40.0, 60.0), (100.0, 60.0)], rng, noise=1.5))
    assert len(apart) == 2 and not apart.merged.any()


def test_a_round_cluster_of_three_touching_markers_is_split():
    rng = np.random.default_rng(6)
    background = np.full((120, 200), 40.0)
    cluster = np.array([(60.0, 60.0), (66.5, 60.0), (63.25, 65.6)])  # a triangle: the blob is round
    singles = [(20.0, 20.0), (150.0, 30.0), (170.0, 100.0), (30.0, 100.0)]
    blobs = MarkerDetector(background=background.astype(np.uint8)).detect(
        render(background, list(cluster) + singles, rng, noise=1.5))
    assert len(blobs) == 7
    errors, owners = nearest_errors(blobs.xy, cluster)
    assert len(set(owners)) == 3 and errors.max() < 0.5 and blobs.merged[owners].all()
    assert nearest_errors(blobs.xy, singles)[0].max() < 0.15


def test_a_marker_larger_than_sigma_is_not_split():
    background = np.full((120, 160), 40, np.uint8)
    frame = background.copy()
    cv2.circle(frame, (80, 60), 8, 230, -1)
    frame = cv2.GaussianBlur(frame, (0, 0), 1.0)
    blobs = MarkerDetector(sigma=2.0, background=background).detect(frame)
    assert len(blobs) == 1 and not blobs.merged[0]
    np.testing.assert_allclose(blobs.xy[0], (80.0, 60.0), atol=0.05)  # a symmetric disc


def test_small_area_removal_drops_specks_and_keeps_markers():
    rng = np.random.default_rng(3)
    background = np.full((120, 160), 40.0)
    markers = [(30.0, 30.0), (120.0, 90.0)]
    specks = [(100.0, 30.0), (40.0, 95.0)]
    frame = render(background, markers, rng, noise=1.5)
    frame = np.maximum(frame, render(background, specks, rng, amplitude=200.0, spot_sigma=0.7, noise=0.0))
    bg = background.astype(np.uint8)
    everything = MarkerDetector(background=bg, min_area=1).detect(frame)
    assert len(everything) == 4
    speck_area = everything.area[nearest_errors(everything.xy, specks)[1]]
    marker_area = everything.area[nearest_errors(everything.xy, markers)[1]]
    assert speck_area.max() < marker_area.min()
    cut = int(speck_area.max()) + 1
    kept = MarkerDetector(background=bg, min_area=cut).detect(frame)
    assert len(kept) == 2
    assert nearest_errors(kept.xy, markers)[0].max() < 0.15


def test_empty_frame_has_no_detections_and_bad_input_is_named():
    rng = np.random.default_rng(4)
    background = textured_background((90, 120), rng)
    frame = render(background, [], rng)
    detector = MarkerDetector(background=np.rint(background).astype(np.uint8))
    assert len(detector.detect(frame)) == 0
    with pytest.raises(TypeError, match="uint8"):
        detector.detect(frame.astype(np.float64))
    with pytest.raises(ValueError, match="shape"):
        detector.detect(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(ValueError, match="background"):
        detector.detect(np.zeros((50, 60), np.uint8))
    with pytest.raises(ValueError, match="sigma"):
        MarkerDetector(sigma=0)
    # colour frames are converted to grey
    colour = cv2.cvtColor(render(background, [(60.0, 45.0)], rng), cv2.COLOR_GRAY2BGR)
    assert len(detector.detect(colour)) == 1


def test_detection_table_per_frame_and_camera_round_trips_csv(tmp_path):
    rng = np.random.default_rng(5)
    background = np.full((80, 100), 30.0)
    detector = MarkerDetector(background=background.astype(np.uint8))
    table = DetectionTable(["left", "right"])
    truth = {}
    for frame in range(3):
        for k, camera in enumerate(table.cameras):
            centres = [(20.0 + 5 * frame + 0.37, 30.0 + 10 * k + 0.61), (70.0, 60.0 - frame)]
            truth[frame, camera] = np.array(centres)
            table.add(camera, frame, detector.detect(render(background, centres, rng, noise=1.0)))
    assert table.frames == [0, 1, 2] and len(table) == 12
    assert table.counts() == {"left": 6, "right": 6}
    for (frame, camera), centres in truth.items():
        assert nearest_errors(table.points(frame, camera), centres)[0].max() < 0.15
    path = table.save_csv(tmp_path / "detections.csv")
    again = DetectionTable.load_csv(path)
    assert again.cameras == table.cameras and again.frames == table.frames
    for (frame, camera) in truth:
        np.testing.assert_allclose(again.points(frame, camera), table.points(frame, camera), atol=1e-4)
    assert set(again.frame(1)) == {"left", "right"}
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="missing columns"):
        DetectionTable.load_csv(tmp_path / "other.csv")


def test_detection_table_keeps_only_frames_with_detections_in_memory_and_on_disk(tmp_path):
    from capture.detect import Blobs

    table = DetectionTable(["a"])
    table.add("a", 0, Blobs.empty())
    table.add("a", 1, Blobs(np.array([[1.5, 2.5]]), np.array([7]), np.array([30.0]), np.array([True])))
    table.add("a", 1, Blobs(np.array([[4.0, 5.0]]), np.array([9]), np.array([40.0]), np.array([False])))
    assert table.frames == [1] and len(table) == 2
    np.testing.assert_array_equal(table.points(1, "a"), [[1.5, 2.5], [4.0, 5.0]])
    assert table.merged(1, "a").tolist() == [True, False]
    assert table.points(0, "a").shape == (0, 2) and table.points(5, "zzz").shape == (0, 2)
    again = DetectionTable.load_csv(table.save_csv(tmp_path / "t.csv"))
    assert again.frames == table.frames and again.merged(1, "a").tolist() == [True, False]
    (tmp_path / "bad.csv").write_text("frame,camera,x,y,area,peak,merged\n0,a,1.0,oops,3,4,0\n")
    with pytest.raises(ValueError, match="line 2"):
        DetectionTable.load_csv(tmp_path / "bad.csv")
