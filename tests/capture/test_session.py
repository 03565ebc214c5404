"""Recording sessions: manifests, GoPro chapters, synchronized frame sets, bad videos, frame timing.

The videos are written here with FFV1 (lossless in this OpenCV build), and every frame carries
its own number as its grey level, so what a reader returns is checked against what was written.
"""

from __future__ import annotations

import inspect
import json
import shutil

import numpy as np
import pytest

from capture.errors import VideoError
from capture.session import CameraSpec, Session, read_timestamps_csv, shift_tracks, split_offset
from capture.sync import CommandLog, CommandRecord, GenlockDongle
from capture.video import VideoSource, check_timing, gopro_recordings, probe, write_video

H, W = 24, 32


def numbered(start: int, count: int, tag: int = 0, size=(H, W)) -> list[np.ndarray]:
    """Frames whose every pixel is ``(number + tag) % 256``; frame ``number`` runs from ``start``."""
    return [np.full(size, (start + k + tag) % 256, np.uint8) for k in range(count)]


def grey_levels(frames) -> list[int]:
    return [int(np.median(f)) for f in frames]


def test_write_video_round_trips_exactly_and_never_leaves_a_partial_file(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (H, W), dtype=np.uint8) for _ in range(5)]
    path = write_video(tmp_path / "noise.mkv", frames, 120.0)
    info = probe(path)
    assert (info.frames, info.fps, info.width, info.height) == (5, 120.0, W, H)
    with VideoSource(path) as source:
        for k in (4, 0, 3):  # random access
            np.testing.assert_array_equal(source[k], frames[k])

    def failing():
        yield frames[0]
        raise RuntimeError("camera unplugged")

    with pytest.raises(RuntimeError):
        write_video(tmp_path / "broken.mkv", failing(), 120.0)
    assert list(tmp_path.iterdir()) == [path]
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "float.mkv", [np.zeros((H, W))], 120.0)


def test_random_access_lands_on_the_right_frame_in_an_inter_frame_codec(tmp_path):
    # mp4v predicts frames from keyframes: a seek must still return the frame asked for
    path = write_video(tmp_path / "lossy.mp4", [np.full((H, W), 5 * k, np.uint8) for k in range(50)], 120.0,
                       codec="mp4v")
    with VideoSource(path) as source:
        for k in (37, 3, 25, 49, 12, 13, 0, 26, 48, 11):
            assert round(float(np.median(source[k])) / 5) == k


def make_gopro_folder(folder, chapters, recording=1, start_value=0, hero5=False):
    """GoPro chapter files of one recording: ``chapters`` frame counts, numbered continuously."""
    paths, value = [], start_value
    for chapter, count in enumerate(chapters):
        if hero5:
            name = f"GH{chapter + 1:02d}{recording:04d}.MP4"
        else:
            name = f"GOPR{recording:04d}.MP4" if chapter == 0 else f"GP{chapter:02d}{recording:04d}.MP4"
        paths.append(write_video(folder / name, numbered(value, count), 120.0))
        value += count
    return paths


def test_gopro_chapters_are_found_in_order_and_joined(tmp_path):
    chapters = make_gopro_folder(tmp_path / "cam01", [5, 4, 3])
    other = make_gopro_folder(tmp_path / "cam01", [2], recording=2, start_value=100)
    found = gopro_recordings(tmp_path / "cam01")
    assert found == {1: chapters, 2: other}
    assert [p.name for p in found[1]] == ["GOPR0001.MP4", "GP010001.MP4", "GP020001.MP4"]
    hero5 = make_gopro_folder(tmp_path / "cam02", [3, 2], recording=7, hero5=True)
    assert gopro_recordings(tmp_path / "cam02") == {7: hero5}
    with VideoSource(found[1]) as source:
        assert len(source) == 12
        assert grey_levels(f for _, f in source.frames()) == list(range(12))
        assert grey_levels([source[11], source[2], source[7], source[5]]) == [11, 2, 7, 5]
        with pytest.raises(IndexError, match="outside 0..11"):
            source[12]
        # chapters are played end to end: one clock over the whole recording
        times = source.timestamps(progress=True)
        np.testing.assert_allclose(times, np.arange(12) / 120.0, atol=1.5e-3)  # containers keep ms
        assert check_timing(times, fps=120.0).ok and source.verify() == [5, 4, 3]


def write_session(root, counts=(40, 40, 40), offsets=(0, 3, -2), fps=(120.0, 120.0, 120.0), fmt="toml"):
    """Three cameras; camera ``c`` frame ``j`` has grey level ``j + 50 c``."""
    cameras = []
    for c, (count, offset, rate) in enumerate(zip(counts, offsets, fps)):
        write_video(root / f"cam{c}.mkv", numbered(0, count, tag=50 * c), rate)
        cameras.append({"name": f"cam{c}", "files": [f"cam{c}.mkv"], "offset": offset, "subframe": 0.25 * c})
    manifest = {"name": "flight01", "fps": 120.0, "cameras": cameras}
    if fmt == "json":
        (root / "session.json").write_text(json.dumps(manifest))
    else:
        lines = ['name = "flight01"', "fps = 120.0"]
        for cam in cameras:
            lines += ["", "[[cameras]]", f'name = "{cam["name"]}"', f'files = ["{cam["files"][0]}"]',
                      f"offset = {cam['offset']}", f"subframe = {cam['subframe']}"]
        (root / "session.toml").write_text("\n".join(lines) + "\n")
    return root


@pytest.mark.parametrize("fmt", ["toml", "json"])
def test_synchronized_frame_sets_apply_the_integer_offsets(tmp_path, fmt):
    session = Session.load(write_session(tmp_path, fmt=fmt))
    assert session.names == ["cam0", "cam1", "cam2"]
    # session frame i shows camera frame i + offset: i >= 2 (cam2 has offset -2), i + 3 < 40 (cam1)
    assert session.frame_range == range(2, 37)
    assert len(session) == 35
    frame_sets = session.frame_sets()
    assert inspect.isgenerator(frame_sets)  # lazy
    seen = []
    for index, images in frame_sets:
        assert set(images) == {"cam0", "cam1", "cam2"}
        seen.append(index)
        assert grey_levels(images.values()) == [index, index + 3 + 50, index - 2 + 100]
    assert seen == list(range(2, 37))
    # random access, in any order
    assert grey_levels(session[30].values()) == [30, 83, 128]
    assert grey_levels(session.frame_set(5, cameras=["cam2"]).values()) == [103]
    with pytest.raises(IndexError, match="outside 2..36"):
        session[1]
    assert [c.subframe for c in session.cameras] == [0.0, 0.25, 0.5]
    session.close()


def test_frame_sets_hold_no_frames_behind_the_caller(tmp_path):
    import gc
    import weakref

    session = Session.load(write_session(tmp_path))
    frame_sets = session.frame_sets()
    _, images = next(frame_sets)
    refs = [weakref.ref(image) for image in images.values()]
    del images
    for _ in range(5):
        next(frame_sets)
    gc.collect()
    assert all(ref() is None for ref in refs)  # nothing cached: memory stays bounded
    session.close()


def test_manifest_saves_and_loads_back(tmp_path):
    session = Session.load(write_session(tmp_path))
    session.save(tmp_path / "copy.json")
    again = Session.load(tmp_path / "copy.json")
    assert again.to_dict() == session.to_dict()
    assert [c.files for c in again.cameras] == [c.files for c in session.cameras]


def test_manifest_with_gopro_folders(tmp_path):
    make_gopro_folder(tmp_path / "camA", [6, 4])
    make_gopro_folder(tmp_path / "camB", [10], start_value=0)
    (tmp_path / "session.toml").write_text(
        'fps = 120\n[[cameras]]\nname = "A"\nfolder = "camA"\n\n[[cameras]]\nname = "B"\nfolder = "camB"\n'
        "recording = 1\noffset = 1\n")
    session = Session.load(tmp_path)
    assert session.frame_counts() == {"A": 10, "B": 10}
    assert grey_levels(session[7].values()) == [7, 8]
    (tmp_path / "session.toml").write_text('[[cameras]]\nname = "A"\nfolder = "camA"\nrecording = 3\n')
    with pytest.raises(VideoError, match="no recording 0003"):
        Session.load(tmp_path)


def test_folder_without_manifest_is_discovered(tmp_path):
    for c in range(2):
        write_video(tmp_path / f"cam_{c}.mkv", numbered(0, 6), 120.0)
    make_gopro_folder(tmp_path / "cam_gopro", [3, 3])
    session = Session.load(tmp_path)
    assert session.names == ["cam_0", "cam_1", "cam_gopro"]
    assert len(session) == 6 and session.fps == 120.0  # the rate comes from the videos
    assert session.frame_counts() == {"cam_0": 6, "cam_1": 6, "cam_gopro": 6}


def test_mismatched_frame_rate_names_the_file(tmp_path):
    session = Session.load(write_session(tmp_path, fps=(120.0, 120.0, 60.0)))
    with pytest.raises(VideoError, match=r"cam2\.mkv.*60 fps.*120 fps"):
        session.sources  # noqa: B018 - opening the videos is the test


def test_mismatched_frame_size_names_the_file(tmp_path):
    write_session(tmp_path)
    write_video(tmp_path / "cam1.mkv", numbered(0, 40, size=(H, W + 8)), 120.0)
    with pytest.raises(VideoError, match=rf"cam1\.mkv.*{W + 8}x{H}"):
        Session.load(tmp_path).sources  # noqa: B018
    mixed = Session.load(tmp_path)
    mixed.mixed_sizes = True
    assert mixed.frame_counts()["cam1"] == 40


def test_chapters_with_different_rates_name_the_chapter(tmp_path):
    write_video(tmp_path / "GOPR0001.MP4", numbered(0, 3), 120.0)
    write_video(tmp_path / "GP010001.MP4", numbered(3, 3), 240.0)
    with pytest.raises(VideoError, match=r"GP010001\.MP4 runs at 240 fps"):
        VideoSource(gopro_recordings(tmp_path)[1])


def test_truncated_video_names_the_file(tmp_path):
    path = write_video(tmp_path / "cam0.mkv", [np.random.default_rng(1).integers(0, 256, (H, W), dtype=np.uint8)
                                               for _ in range(30)], 120.0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    source = VideoSource(path)
    assert len(source) == 30  # the container still promises 30 frames
    with pytest.raises(VideoError, match=r"cam0\.mkv is truncated"):
        source.verify()
    with pytest.raises(VideoError, match=r"cam0\.mkv is truncated or damaged"):
        for _ in source.frames():
            pass


def test_unreadable_and_missing_videos_name_the_file(tmp_path):
    (tmp_path / "junk.mp4").write_bytes(b"not a video at all" * 50)
    with pytest.raises(VideoError, match=r"junk\.mp4"):
        probe(tmp_path / "junk.mp4")
    with pytest.raises(VideoError, match=r"not found: .*nothing\.mp4"):
        VideoSource(tmp_path / "nothing.mp4")
    with pytest.raises(FileNotFoundError, match="no such session"):
        Session.load(tmp_path / "absent")
    (tmp_path / "session.toml").write_text("cameras = 3\n")
    with pytest.raises(ValueError, match="non-empty 'cameras' list"):
        Session.load(tmp_path)


def test_frame_counts_against_the_sync_log_find_dropped_and_extra_frames(tmp_path):
    session = Session.load(write_session(tmp_path, counts=(60, 57, 62), offsets=(0, 0, 0)))
    with pytest.raises(ValueError, match="no sync log"):
        session.check_frame_counts()

    def record(command, t):
        return CommandRecord(command, t, "", t, "genlock://")

    # SY1 ... SY0 half a second apart at 120 fps: 60 frames each
    session.save_sync_log(CommandLog([record("/", 99.0), record("SY1", 100.0), record("SY0", 100.5)]))
    reloaded = Session.load(tmp_path)  # the log is found beside the manifest
    checks = reloaded.check_frame_counts()
    assert {n: c.missing for n, c in checks.items()} == {"cam0": 0, "cam1": 3, "cam2": -2}
    assert [c.ok for c in checks.values()] == [True, False, False]
    report = json.loads(json.dumps(reloaded.report()))
    assert report["frame_counts"]["cam1"] == {"frames": 57, "expected": 60, "missing": 3, "ok": False}


def test_sync_log_from_the_simulated_dongle_lands_in_the_session(tmp_path):
    session = Session.load(write_session(tmp_path))
    with GenlockDongle("genlock://") as dongle:
        dongle.record(0.0, warmup=0.0)
    path = session.save_sync_log(dongle.log)
    assert path == tmp_path / "sync_log.json"
    assert [r.command for r in session.sync_log][-3:] == ["@", "SY1", "SY0"]
    assert session.check_frame_counts()["cam0"].expected == 0  # no time passed between SY1 and SY0


def test_timing_finds_dropped_and_duplicated_frames():
    times = np.arange(100) / 120.0
    times = np.delete(times, [10, 11, 50])  # frames 10, 11 and 50 lost
    times = np.insert(times, 30, times[29])  # frame 29 delivered twice
    report = check_timing(times, fps=120.0)
    assert report.dropped == [(10, 2), (49, 1)]
    assert report.duplicated == [30]
    assert report.n_dropped == 3 and not report.ok
    assert check_timing(np.arange(10) / 120.0).ok
    with pytest.raises(ValueError, match="NaN"):
        check_timing([0.0, float("nan"), 1.0])


def test_session_timing_from_container_timestamps(tmp_path):
    session = Session.load(write_session(tmp_path))
    timing = session.timing()
    assert all(t.ok and t.n_frames == 40 for t in timing.values())


def test_real_caliscope_timestamps_and_videos(shared_data, tmp_path):
    folder = shared_data / "caliscope_4cam_charuco"
    if not (folder / "timestamps.csv").is_file():
        pytest.skip(f"{folder} is incomplete")
    names = [f"cam_{k}" for k in range(4)]
    times = read_timestamps_csv(folder / "timestamps.csv", names)
    # PROVENANCE: 48 frames per camera, sync_index 416..463 without gaps, interval about 0.167 s
    assert sorted(times) == names and all(len(t) == 48 for t in times.values())
    for t in times.values():
        report = check_timing(t)
        assert report.ok and report.interval == pytest.approx(1 / 6, rel=0.02)
    # the same real (jittery) clock with one frame removed: the drop is found where it was made
    report = check_timing(np.delete(times["cam_2"], 20))
    assert report.dropped == [(20, 1)] and report.duplicated == []
    session = Session.load(folder)
    assert session.names == names
    assert session.frame_counts() == dict.fromkeys(names, 48)
    assert session.calibration == folder / "camera_array.toml" and session.board == folder / "charuco.toml"
    assert {tuple(s.size) for s in session.sources.values()} == {(1280, 720)}
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(folder / "cam_0.mp4", copy / "cam_0.mp4")  # a temporary copy, deleted with tmp_path
    assert len(Session.load(copy)) == 48


def test_subframe_interpolation_of_2d_points_is_exact_on_linear_motion():
    t = np.arange(10, dtype=np.float64)
    points = np.stack([3.0 + 2.0 * t, 5.0 - 0.5 * t], axis=-1)[:, None, :]  # (T, 1, 2)
    points[4] = np.nan
    shifted = shift_tracks(points, 0.3)
    expected = np.stack([3.0 + 2.0 * (t + 0.3), 5.0 - 0.5 * (t + 0.3)], axis=-1)[:, None, :]
    good = [0, 1, 2, 5, 6, 7, 8]  # rows 3 and 4 touch the NaN, row 9 has no successor
    np.testing.assert_allclose(shifted[good], expected[good], atol=1e-12)
    assert np.isnan(shifted[[3, 4, 9]]).all()
    back = shift_tracks(points, -0.25)
    np.testing.assert_allclose(back[6], [[3.0 + 2.0 * 5.75, 5.0 - 0.5 * 5.75]], atol=1e-12)
    assert split_offset(-2.25) == (-3, 0.75) and split_offset(4.5) == (4, 0.5)
    with pytest.raises(ValueError, match="subframe"):
        shift_tracks(points, 1.5)
    with pytest.raises(ValueError, match="whole number"):
        CameraSpec("c", ["x.mkv"], offset=1.5)
