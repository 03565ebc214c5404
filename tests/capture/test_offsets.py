"""Camera offsets from a flash seen by every camera and from audio cross-correlation.

The flash videos are rendered here with a known flash time per camera and an exposure that
integrates light over each frame (frame ``k`` exposes ``[k, k + 1)``); the audio is a known noise
signal delayed by a known number of samples. Those known delays are the truth.
"""

from __future__ import annotations

import wave

import numpy as np
import pytest

from capture.errors import CaptureError
from capture.offsets import audio_delay, flash_time, offsets_from_audio, offsets_from_flash, read_audio
from capture.session import CameraSpec, Session, split_offset
from capture.video import write_video

FPS = 120.0


def flash_frames(n_frames: int, start: float, duration: float, rng, size=(96, 128)) -> list[np.ndarray]:
    """Grey 30 plus a flash of +150 lit over ``[start, start + duration)`` frames, noise sd 2."""
    frames = []
    for k in range(n_frames):
        lit = max(0.0, min(k + 1, start + duration) - max(k, start))  # exposure overlap, frames
        image = 30.0 + 150.0 * lit + rng.normal(0.0, 2.0, size)
        frames.append(np.clip(np.rint(image), 0, 255).astype(np.uint8))
    return frames


def flash_session(tmp_path, starts, duration):
    rng = np.random.default_rng(7)
    cameras = []
    for c, start in enumerate(starts):
        path = write_video(tmp_path / f"cam{c}.mkv", flash_frames(40, start, duration, rng), FPS)
        cameras.append(CameraSpec(f"cam{c}", [path]))
    return Session(tmp_path, cameras)


@pytest.mark.parametrize("duration", [1.0, 2.0])
def test_flash_gives_subframe_offsets_for_a_flash_of_whole_frames(tmp_path, duration):
    starts = [12.0, 15.3, 9.75]
    session = flash_session(tmp_path, starts, duration)
    offsets = offsets_from_flash(session)
    for name, start in zip(session.names, starts):
        assert offsets[name] == pytest.approx(start - starts[0], abs=0.02)
    # the manifest's integer offset and subframe: camera frame = session frame + offset (+ subframe)
    assert split_offset(offsets["cam1"])[0] == 3 and split_offset(offsets["cam1"])[1] == pytest.approx(0.3, abs=0.02)
    assert split_offset(offsets["cam2"])[0] == -3 and split_offset(offsets["cam2"])[1] == pytest.approx(0.75, abs=0.02)
    session.close()


def test_a_short_flash_gives_the_offset_to_within_a_frame(tmp_path):
    starts = [12.2, 20.6]
    session = flash_session(tmp_path, starts, 0.1)
    offsets = offsets_from_flash(session, reference="cam0")
    assert abs(offsets["cam1"] - (starts[1] - starts[0])) < 1.0
    session.close()


def test_no_flash_is_a_clear_error(tmp_path):
    rng = np.random.default_rng(0)
    path = write_video(tmp_path / "dark.mkv", [np.clip(rng.normal(30, 2, (48, 64)), 0, 255).astype(np.uint8)
                                               for _ in range(30)], FPS)
    session = Session(tmp_path, [CameraSpec("dark", [path])])
    with pytest.raises(CaptureError, match=r"camera dark .*dark\.mkv.*no flash"):
        offsets_from_flash(session)
    with pytest.raises(ValueError, match="at least 3"):
        flash_time([1.0, 2.0])


def write_wav(path, samples, rate=48000):
    data = np.clip(np.rint(samples * 32767), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as stream:
        stream.setnchannels(1)
        stream.setsampwidth(2)
        stream.setframerate(rate)
        stream.writeframes(data.tobytes())
    return path


def test_audio_cross_correlation_recovers_known_delays(tmp_path):
    rate = 48000
    rng = np.random.default_rng(3)
    sound = rng.normal(0, 0.2, 2 * rate) * (rng.random(2 * rate) < 0.05)  # sparse clicks over 2 s
    delays = {"cam0": 0, "cam1": 600, "cam2": -250}  # samples: 600 = 12.5 ms = 1.5 frames at 120 fps
    audio, cameras = {}, []
    for name, delay in delays.items():
        shifted = np.roll(sound, delay) + rng.normal(0, 0.01, sound.size)
        audio[name] = write_wav(tmp_path / f"{name}.wav", shifted, rate)
        video = write_video(tmp_path / f"{name}.mkv", [np.zeros((16, 16), np.uint8)] * 3, FPS)
        cameras.append(CameraSpec(name, [video]))
    samples, fs = read_audio(audio["cam1"])
    assert fs == rate and samples.shape == (2 * rate,)
    session = Session(tmp_path, cameras)
    offsets = offsets_from_audio(session, audio=audio, max_lag=0.1)
    for name, delay in delays.items():
        assert offsets[name] == pytest.approx(delay / rate * FPS, abs=0.01)
    with pytest.raises(ValueError, match="no audio file for camera.*cam2"):
        offsets_from_audio(session, audio={"cam0": audio["cam0"], "cam1": audio["cam1"]})
    # without PHAT weighting too, straight on arrays
    assert audio_delay(sound, np.roll(sound, 600), rate) == pytest.approx(600 / rate, abs=1 / rate)
    session.close()


def test_audio_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.wav"):
        read_audio(tmp_path / "missing.wav")
    with pytest.raises(ValueError, match="2 samples"):
        audio_delay([1.0], [1.0, 2.0], 48000)


def test_audio_inside_a_video_needs_ffmpeg_and_says_so(tmp_path, monkeypatch):
    video = write_video(tmp_path / "GOPR0001.MP4", [np.zeros((16, 16), np.uint8)] * 3, FPS)
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(CaptureError, match=r"GOPR0001\.MP4.*OpenCV does not read audio.*WAV"):
        read_audio(video)


def test_flash_offsets_then_subframe_shift_align_detections_across_cameras(tmp_path):
    """End to end: every camera films the same scene with its own delay (known), so after the
    flash offsets (integer frames through the frame sets, the fraction through ``shift_tracks``)
    the marker tracks of all cameras must coincide."""
    from capture.detect import MarkerDetector, median_background
    from capture.session import shift_tracks

    lags = {"cam0": 0.0, "cam1": 2.4, "cam2": -1.7}
    yy, xx = np.mgrid[0:96, 0:128].astype(np.float64)
    rng = np.random.default_rng(11)
    cameras = []
    for name, lag in lags.items():
        frames = []
        for k in range(50):
            lit = max(0.0, min(k + 1, 6 + lag) - max(k, 5 + lag))  # a one-frame flash at world time 5
            t = k - lag
            cx, cy = 10 + 2.5 * t, 48 + 0.8 * t
            marker = 170 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0) * (t > 14)
            image = 40 + 150 * lit + marker + rng.normal(0, 1.5, xx.shape)
            frames.append(np.clip(np.rint(image), 0, 255).astype(np.uint8))
        cameras.append(CameraSpec(name, [write_video(tmp_path / f"{name}.mkv", frames, FPS)]))
    session = Session(tmp_path, cameras)
    offsets = offsets_from_flash(session, stop=12)
    for spec in session.cameras:
        assert offsets[spec.name] == pytest.approx(lags[spec.name], abs=0.02)
        spec.offset, spec.subframe = split_offset(offsets[spec.name])
    detectors = {n: MarkerDetector(background=median_background(f for _, f in s.frames(0, None, 3)))
                 for n, s in session.sources.items()}
    tracks = {n: [] for n in session.names}
    for index, images in session.frame_sets():
        found = {n: detectors[n].detect(image).xy for n, image in images.items()}
        if index > 20 and all(len(xy) == 1 for xy in found.values()):
            for n in session.names:
                tracks[n].append(found[n])
    assert len(tracks["cam0"]) > 15
    aligned = {n: shift_tracks(np.stack(t), session.camera(n).subframe) for n, t in tracks.items()}
    for name in ("cam1", "cam2"):
        gap = np.linalg.norm(aligned[name] - aligned["cam0"], axis=-1)
        raw = np.linalg.norm(np.stack(tracks[name]) - np.stack(tracks["cam0"]), axis=-1)
        assert np.nanmedian(gap) < 0.15  # aligned to well under a pixel
        assert np.median(raw) > 0.7  # without the sub-frame shift they are visibly apart
    session.close()
