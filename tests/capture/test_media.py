"""The videos' own audio tracks and container timestamps, through PyAV (the ``video`` extra).

Every file here is written with PyAV as a GoPro-like MP4 (H.264 video, AAC audio) from a
rendered scene, and the truth is what was rendered:

* audio: one world sound (a clap and a chirp) recorded by cameras that started at known, different
  sample times; camera ``c``'s audio is the world sound from its start on, plus its own noise;
* timestamps: per-frame presentation times with a step left out (a dropped frame) or an extra
  frame a quarter interval after its predecessor (a duplicated frame).
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

pytest.importorskip("av", reason="PyAV (the 'video' extra: pip install 'torch-gpdm[video]') is not installed")

from capture.errors import CaptureError, VideoError
from capture.media import MediaBackendMissing, frame_times, read_audio_track, write_media
from capture.offsets import audio_delay, offsets_from_audio, read_audio
from capture.session import CameraSpec, Session
from capture.video import VideoSource, check_timing

FPS = 120.0
RATE = 48000
SIZE = (32, 32)  # H.264 needs even sizes; small keeps the encoding fast


def world_sound(seconds: float, rng) -> np.ndarray:
    """A clap (10 ms noise burst) at 0.45 s and a 1-3 kHz chirp at 0.7 s over faint room noise."""
    n = round(seconds * RATE)
    sound = rng.normal(0.0, 0.002, n)
    clap = round(0.45 * RATE)
    sound[clap:clap + 480] += rng.normal(0.0, 0.4, 480) * np.hanning(480)
    t = np.arange(round(0.05 * RATE)) / RATE
    chirp = round(0.7 * RATE)
    sound[chirp:chirp + t.size] += 0.3 * np.sin(2 * np.pi * (1000 * t + 20000 * t**2)) * np.hanning(t.size)
    return sound


def camera_frames(n: int) -> list[np.ndarray]:
    """A texture panning one pixel a frame: H.264 then codes B-frames, so packets come out of
    presentation order, as in camera files."""
    texture = np.random.default_rng(5).integers(0, 256, (SIZE[0], 2 * SIZE[1]), dtype=np.uint8)
    return [np.ascontiguousarray(np.roll(texture, k, axis=1)[:, : SIZE[1]]) for k in range(n)]


def record(path, sound, start: int, n_frames: int, rng, audio_start: float = 0.0):
    """A camera that starts at world sample ``start``: ``n_frames`` frames, and its audio from
    ``audio_start`` seconds after its first frame on (world samples from ``start + audio_start``)."""
    first = start + round(audio_start * RATE)
    heard = sound[first:first + round(n_frames / FPS * RATE) - round(audio_start * RATE)]
    heard = heard + rng.normal(0.0, 0.002, heard.size)  # the camera's own microphone noise
    return write_media(path, camera_frames(n_frames), FPS, audio=heard, audio_start=audio_start)


# camera start times in world samples: cam1 starts 600 samples (1.5 frames) before cam0, so the
# clap lies 1.5 frames later in its frame count; cam2 starts 250 samples (0.625 frames) after
STARTS = {"cam0": 4800, "cam1": 4200, "cam2": 5050}


def truth(name: str, reference: str = "cam0") -> float:
    """The offset (frames) rendered: camera frame = reference frame + offset, for one event."""
    return (STARTS[reference] - STARTS[name]) / RATE * FPS


# Tolerance: half a sample at 48 kHz (10 us, 0.00125 frames at 120 fps). AAC is lossy and
# band-limited, but the parabola-refined correlation peak of a broadband clap + chirp moved by at
# most 0.03 samples over four seeds; FFmpeg drops the AAC priming samples (edit list), and any
# residual shift is common to cameras encoded alike. A whole-sample error would fail.
TOLERANCE = 0.5 / RATE * FPS


def test_aac_track_comes_back_where_it_was_rendered(tmp_path):
    """Absolute alignment: the decoded AAC track against the rendered samples (priming removed)."""
    rng = np.random.default_rng(0)
    sound = world_sound(1.0, rng)
    path = record(tmp_path / "GOPR0001.MP4", sound, 0, 120, rng)
    samples, rate = read_audio_track(path)
    assert rate == RATE and samples.dtype == np.float64 and samples.ndim == 1
    assert abs(samples.size - sound.size) <= 1024  # the last AAC frame is padded
    assert abs(audio_delay(sound, samples, RATE, max_lag=0.05)) * RATE < 1.0  # within a sample
    # one priming block (1024 samples) left in would show here as a 21 ms lag
    np.testing.assert_allclose(read_audio(path)[0], samples)
    # stereo tracks come back as the channels' mean
    stereo = write_media(tmp_path / "stereo.mp4", camera_frames(120), FPS, audio=np.stack([sound, 0 * sound], 1))
    mono, _ = read_audio_track(stereo)
    assert abs(audio_delay(sound, mono, RATE, max_lag=0.05)) * RATE < 1.0
    assert np.std(mono) == pytest.approx(0.5 * np.std(samples), rel=0.05)
    # QuickTime (GoPro HERO3+ .MOV, phones) alike
    mov = record(tmp_path / "GOPR0002.MOV", sound, 0, 120, rng)
    assert abs(audio_delay(sound, read_audio_track(mov)[0], RATE, max_lag=0.05)) * RATE < 1.0
    # PCM in Matroska (millisecond timestamps, 48 samples at 48 kHz): the samples themselves
    pcm = write_media(tmp_path / "pcm.mkv", camera_frames(120), FPS, audio=sound, codec="ffv1",
                      audio_codec="pcm_s16le")
    decoded, _ = read_audio_track(pcm)
    np.testing.assert_allclose(decoded[: sound.size], sound, atol=1.0 / 32768)


def test_audio_offsets_from_the_cameras_own_tracks(tmp_path):
    rng = np.random.default_rng(1)
    sound = world_sound(1.5, rng)
    cameras = [CameraSpec(name, [record(tmp_path / f"{name}.mp4", sound, start, 120, rng)])
               for name, start in STARTS.items()]
    session = Session(tmp_path, cameras)
    offsets = offsets_from_audio(session, max_lag=0.1)
    for name in STARTS:
        assert offsets[name] == pytest.approx(truth(name), abs=TOLERANCE)
    # another reference, and only the first 0.6 s (the clap, not the chirp)
    offsets = offsets_from_audio(session, reference="cam2", max_lag=0.1, seconds=0.6, phat=False)
    for name in STARTS:
        assert offsets[name] == pytest.approx(truth(name, "cam2"), abs=TOLERANCE)
    session.close()


def test_gopro_chapters_are_joined_and_late_audio_is_placed_on_the_frame_clock(tmp_path):
    """camB's clap and chirp lie in its second chapter; camC's audio starts 40 ms after its
    first frame. Both offsets still count the cameras' own frames."""
    rng = np.random.default_rng(2)
    sound = world_sound(1.5, rng)
    starts = {"camA": 4800, "camB": 4800 + 1800, "camC": 4800 - 900}
    a = record(tmp_path / "camA.mp4", sound, starts["camA"], 120, rng)
    folder = tmp_path / "camB"
    chapters = [record(folder / "GOPR0007.MP4", sound, starts["camB"], 36, rng),  # 0.3 s
                record(folder / "GP010007.MP4", sound, starts["camB"] + round(36 / FPS * RATE), 84, rng)]
    c = record(tmp_path / "camC.mp4", sound, starts["camC"], 120, rng, audio_start=0.04)
    joined, _ = read_audio_track(chapters)
    direct = sound[starts["camB"]:starts["camB"] + joined.size]
    assert abs(audio_delay(direct, joined, RATE, max_lag=0.05)) * RATE < 1.0
    late, _ = read_audio_track(c)  # zeros, then the track from 40 ms on (MP4 edit list)
    placed = np.concatenate([np.zeros(round(0.04 * RATE)), sound[starts["camC"] + round(0.04 * RATE):]])
    assert abs(audio_delay(placed[: late.size], late, RATE, max_lag=0.05)) * RATE < 1.0
    session = Session(tmp_path, [CameraSpec("camA", [a]), CameraSpec("camB", chapters), CameraSpec("camC", [c])])
    offsets = offsets_from_audio(session, max_lag=0.1)
    for name, start in starts.items():
        assert offsets[name] == pytest.approx((starts["camA"] - start) / RATE * FPS, abs=TOLERANCE)
    session.close()


def test_capture_offsets_cli_reads_the_audio_tracks(tmp_path, capsys):
    from torch_gpdm.app.cli.main import main

    rng = np.random.default_rng(3)
    sound = world_sound(1.5, rng)
    for name, start in STARTS.items():
        record(tmp_path / f"{name}.mp4", sound, start, 120, rng)
    report = tmp_path / "offsets.json"
    assert main(["capture", "offsets", str(tmp_path), "--method", "audio", "--max-lag", "0.1",
                 "--audio-seconds", "1.0", "--write", "--report", str(report)]) == 0
    assert "offsets (audio)" in capsys.readouterr().out
    found = json.loads(report.read_text())["offsets"]
    for name in STARTS:
        assert found[name]["frames"] == pytest.approx(truth(name), abs=TOLERANCE)
    written = {c.name: (c.offset, c.subframe) for c in Session.load(tmp_path).cameras}
    assert written["cam1"][0] == 1 and written["cam1"][1] == pytest.approx(0.5, abs=TOLERANCE)
    assert written["cam2"][0] == -1 and written["cam2"][1] == pytest.approx(0.375, abs=TOLERANCE)


def test_videos_without_sound_and_silent_tracks_are_clear_errors(tmp_path, capsys):
    from torch_gpdm.app.cli.main import main

    mute = write_media(tmp_path / "cam0.mp4", camera_frames(12), FPS)
    with pytest.raises(CaptureError, match=r"cam0\.mp4 has no audio track"):
        read_audio_track(mute)
    with pytest.raises(VideoError, match=r"not found: .*absent\.mp4"):
        read_audio_track(tmp_path / "absent.mp4")
    silent = write_media(tmp_path / "cam1.mp4", camera_frames(12), FPS, audio=np.zeros(4800))
    session = Session(tmp_path, [CameraSpec("cam1", [silent])])
    with pytest.raises(CaptureError, match=r"camera cam1 .*cam1\.mp4.*silent"):
        offsets_from_audio(session)
    assert main(["capture", "offsets", str(tmp_path), "--method", "audio"]) == 2
    assert "cam0.mp4 has no audio track" in capsys.readouterr().err


def test_without_pyav_the_error_names_the_extra(tmp_path, monkeypatch):
    path = write_media(tmp_path / "GOPR0001.MP4", camera_frames(12), FPS, audio=np.zeros(4800))
    monkeypatch.setitem(sys.modules, "av", None)  # import av now fails
    monkeypatch.setattr("shutil.which", lambda name: None)  # and no ffmpeg executable
    with pytest.raises(CaptureError, match=r"GOPR0001\.MP4.*pip install 'torch-gpdm\[video\]'"):
        read_audio(path)
    with pytest.raises(MediaBackendMissing, match=r"torch-gpdm\[video\]"):
        frame_times(path)
    with VideoSource(path) as source:
        with pytest.raises(MediaBackendMissing):
            source.timestamps(backend="av")
        # the default falls back to OpenCV's decoded positions
        np.testing.assert_allclose(source.timestamps(), np.arange(12) / FPS, atol=1e-6)


# ---------------------------------------------------------------------------------- timestamps
N = 1200  # long enough that one lost frame moves the container's mean rate by < 0.1 %


def frame_clock(drop=(), duplicate_after=()) -> np.ndarray:
    """Presentation times of ``N`` slots at 1/FPS, without the slots in ``drop`` and with an
    extra frame a quarter interval after each slot in ``duplicate_after``."""
    slots = np.arange(N + len(drop))
    times = np.delete(slots, list(drop)) / FPS
    extra = np.asarray(duplicate_after, dtype=np.float64)
    return np.sort(np.concatenate([times, (extra + 0.25) / FPS]))


def test_container_timestamps_show_dropped_and_duplicated_frames(tmp_path):
    clocks = {"steady": frame_clock(), "dropping": frame_clock(drop=(300, 700, 701)),
              "doubling": frame_clock(duplicate_after=(500,))}
    cameras = []
    for name, times in clocks.items():
        path = write_media(tmp_path / f"{name}.mp4", camera_frames(times.size), FPS, times=times)
        np.testing.assert_allclose(frame_times(path), times, atol=1e-9)  # the exact pts written
        cameras.append(CameraSpec(name, [path]))
    session = Session(tmp_path, cameras, fps=FPS)
    timing = session.timing()
    assert timing["steady"].ok and timing["steady"].n_frames == N
    # slot 300 lost: file frame 300 follows the gap; slots 700-701 lost: file frame 699 follows
    assert timing["dropping"].dropped == [(300, 1), (699, 2)] and timing["dropping"].duplicated == []
    assert timing["dropping"].n_dropped == 3
    # the extra frame is file frame 501
    assert timing["doubling"].duplicated == [501] and timing["doubling"].dropped == []
    # OpenCV's decoded positions (milliseconds, another code path) agree
    opencv = session.sources["dropping"].timestamps(backend="opencv")
    np.testing.assert_allclose(opencv, clocks["dropping"], atol=1e-3)
    session.close()


def test_timestamps_of_joined_chapters_name_frames_over_the_whole_recording(tmp_path):
    folder = tmp_path / "cam"
    first = write_media(folder / "GH010003.MP4", camera_frames(50), FPS)
    times = np.delete(np.arange(201), 10) / FPS  # slot 10 of the second chapter lost
    second = write_media(folder / "GH020003.MP4", camera_frames(200), FPS, times=times)
    with VideoSource([first, second]) as source:
        assert source.fps == FPS  # the base rate, not the mean (200 frames in 201 slots)
        stamps = source.timestamps()
        assert stamps.size == 250
        report = check_timing(stamps, fps=FPS)
        assert report.dropped == [(60, 1)] and report.duplicated == []


def test_truncated_and_bad_media_name_the_file(tmp_path):
    from capture.video import write_video

    path = write_video(tmp_path / "cam0.mkv", [np.random.default_rng(1).integers(0, 256, SIZE, dtype=np.uint8)
                                               for _ in range(30)], FPS)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError, match=r"cam0\.mkv is truncated"):
        frame_times(path)
    (tmp_path / "junk.mp4").write_bytes(b"not a video" * 100)
    with pytest.raises(VideoError, match=r"junk\.mp4"):
        frame_times(tmp_path / "junk.mp4")
    with pytest.raises(ValueError, match="increasing"):
        write_media(tmp_path / "bad.mp4", camera_frames(3), FPS, times=[0.0, 0.02, 0.01])
    with pytest.raises(ValueError, match="uint8"):
        write_media(tmp_path / "bad.mp4", [np.zeros(SIZE)], FPS)
    with pytest.raises(ValueError, match="suffix"):
        write_media(tmp_path / "bad.xyz", camera_frames(3), FPS)

    def failing():
        yield camera_frames(1)[0]
        raise RuntimeError("camera unplugged")

    with pytest.raises(RuntimeError):
        write_media(tmp_path / "broken.mp4", failing(), FPS)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam0.mkv", "junk.mp4"]  # nothing half-written


def test_real_caliscope_videos_container_timestamps(shared_file):
    """Real MPEG-4 files (caliscope's rig; PROVENANCE: 48 frames each, the container says 6 fps):
    the packets' pts agree with OpenCV's decoded positions, and no frame is dropped."""
    for k in range(4):
        path = shared_file(f"caliscope_4cam_charuco/cam_{k}.mp4")
        times = frame_times(path)
        assert times.size == 48
        np.testing.assert_allclose(np.diff(times), 1 / 6, atol=1e-9)
        with VideoSource(path) as source:
            assert source.fps == 6.0
            np.testing.assert_allclose(source.timestamps(backend="opencv"), times - times[0], atol=1e-3)
            assert check_timing(source.timestamps(), fps=source.fps).ok
