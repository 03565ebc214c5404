"""Offsets between cameras from an event they all record: a flash, or a sound.

Both give, per camera, the time at which the event appears in that camera's own frame count;
``offset = t_camera - t_reference`` (frames, fractional) then says which camera frame shows what
the reference shows at its frame ``i``: ``i + offset``. ``capture.session.split_offset`` turns it
into the manifest's integer ``offset`` and ``subframe``.

* Flash: mean brightness per frame; the event time is the frame-index centroid of the excess
  over the baseline around the brightest frame. A camera integrates light over each frame, so for
  a flash lasting a whole number of frames the centroid is the flash's mid-time (frame ``k``
  centred at ``k``) exactly, and sub-frame offsets follow up to noise. A flash much shorter than a
  frame lands in one frame (or two): the offset is then good to that frame, not below it (a
  rolling shutter would give more; it is not modelled).
* Audio: cross-correlation (FFT, optional PHAT weighting), peak refined by a parabola.
  ``read_audio`` reads WAV files with the standard library. OpenCV's video reader does not
  expose audio; the audio inside MP4/MOV (AAC from GoPro cameras) is read with PyAV
  (``capture.media.read_audio_track``, the ``video`` extra: chapters joined, sample 0 at the
  first video frame), or else by an ``ffmpeg`` executable on ``PATH`` (first chapter only, the
  audio stream's own start). Without either, extract the tracks to WAV and pass them as
  ``audio={camera: path}``.
"""

from __future__ import annotations

import shutil
import subprocess
import warnings
import wave
from pathlib import Path

import cv2
import numpy as np

from .errors import CaptureError
from .media import INSTALL_HINT, av_available, read_audio_track

LONG_AUDIO_S = 600.0  # longer tracks make the FFT cross-correlation heavy: warn

__all__ = [
    "audio_delay",
    "brightness_series",
    "flash_time",
    "offsets_from_audio",
    "offsets_from_flash",
    "read_audio",
]


def brightness_series(frames, scale: int = 8) -> np.ndarray:
    """Mean brightness of each frame of an iterable of images, on a ``1/scale`` thumbnail."""
    values = []
    for frame in frames:
        frame = np.asarray(frame)
        if scale > 1:
            frame = cv2.resize(frame, (max(1, frame.shape[1] // scale), max(1, frame.shape[0] // scale)),
                               interpolation=cv2.INTER_AREA)
        values.append(float(cv2.mean(frame)[0] if frame.ndim == 2 else np.mean(frame)))
    return np.asarray(values)


def flash_time(series, *, half_width: int = 3, baseline: int = 5) -> float:
    """Frame time (fractional index) of a brightness spike in ``series`` ``(T,)``.

    The excess over the median of ``baseline`` frames on either side of a window of
    ``half_width`` frames around the brightest frame is averaged over the window, weighted by
    frame index. Raises ``ValueError`` when no frame stands out from the noise."""
    s = np.asarray(series, dtype=np.float64).ravel()
    if s.size < 3:
        raise ValueError(f"need at least 3 brightness samples, got {s.size}")
    peak = int(np.argmax(s))
    lo, hi = max(0, peak - half_width), min(s.size, peak + half_width + 1)
    around = np.concatenate([s[max(0, lo - baseline):lo], s[hi:hi + baseline]])
    base = float(np.median(around)) if around.size else float(np.min(s))
    noise = float(np.median(np.abs(around - base))) * 1.4826 if around.size > 2 else 0.0
    excess = np.clip(s[lo:hi] - base, 0, None)
    if excess.sum() <= 0 or s[peak] - base < max(6 * noise, 1e-9):
        raise ValueError(f"no flash: the brightest frame ({peak}) is {s[peak] - base:.3g} above the baseline, "
                         f"noise {noise:.3g}")
    return float(np.sum(np.arange(lo, hi) * excess) / excess.sum())


def offsets_from_flash(session, start: int = 0, stop: int | None = None, reference: str | None = None,
                       scale: int = 8, progress: bool = False) -> dict[str, float]:
    """``{camera: offset in frames}`` from a flash between camera frames ``start`` and ``stop``
    (each camera's own frames; default the whole video). The reference camera gets 0.

    ``split_offset(offset)`` gives the manifest's ``offset`` and ``subframe``."""
    times = {}
    for name, source in session.sources.items():
        end = len(source) if stop is None else min(stop, len(source))
        frames = (f for _, f in source.frames(start, end))
        if progress:
            from tqdm.auto import tqdm

            frames = tqdm(frames, total=max(end - start, 0), desc=f"flash {name}", unit="frame")
        series = brightness_series(frames, scale)
        try:
            times[name] = start + flash_time(series)
        except ValueError as error:
            raise CaptureError(f"camera {name} ({source.paths[0]}): {error}") from None
    reference = reference or session.names[0]
    return {name: t - times[reference] for name, t in times.items()}


def audio_delay(reference, other, rate: float, *, max_lag: float | None = None, phat: bool = False) -> float:
    """Seconds by which ``other`` lags ``reference``: a sound at time ``t`` in ``reference`` is at
    ``t + delay`` in ``other``. Both are 1-D sample arrays at ``rate`` Hz."""
    a = np.asarray(reference, dtype=np.float64).ravel()
    b = np.asarray(other, dtype=np.float64).ravel()
    if a.size < 2 or b.size < 2:
        raise ValueError("audio signals need at least 2 samples")
    a, b = a - a.mean(), b - b.mean()
    n = 1 << int(np.ceil(np.log2(a.size + b.size)))
    spectrum = np.fft.rfft(b, n) * np.conj(np.fft.rfft(a, n))
    if phat:
        spectrum /= np.maximum(np.abs(spectrum), 1e-12)
    corr = np.fft.irfft(spectrum, n)
    lags = np.concatenate([np.arange(0, b.size), np.arange(-a.size + 1, 0)])
    values = np.concatenate([corr[: b.size], corr[n - a.size + 1:]])
    if max_lag is not None:
        keep = np.abs(lags) <= max_lag * rate
        lags, values = lags[keep], values[keep]
    k = int(np.argmax(values))
    shift = 0.0
    if 0 < k < len(values) - 1 and lags[k - 1] == lags[k] - 1 and lags[k + 1] == lags[k] + 1:
        y0, y1, y2 = values[k - 1], values[k], values[k + 1]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            shift = 0.5 * (y0 - y2) / denom
    return float((lags[k] + shift) / rate)


def read_audio(path, rate: int = 48000) -> tuple[np.ndarray, float]:
    """Mono samples ``(N,)`` in [-1, 1] and the sample rate of an audio track.

    WAV is read with the standard library; other files (the audio of a video) with PyAV at
    their own rate, aligned to the first video frame, or else with ``ffmpeg`` on ``PATH``,
    resampled to ``rate``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    if path.suffix.lower() == ".wav":
        with wave.open(str(path), "rb") as stream:
            width, channels, fs = stream.getsampwidth(), stream.getnchannels(), stream.getframerate()
            raw = stream.readframes(stream.getnframes())
        if width == 3:
            b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
            data = (b[:, 0].astype(np.int32) | (b[:, 1].astype(np.int32) << 8) | (b[:, 2].astype(np.int32) << 16))
            data = np.where(data >= 1 << 23, data - (1 << 24), data) / float(1 << 23)
        else:
            dtype = {1: np.uint8, 2: np.int16, 4: np.int32}.get(width)
            if dtype is None:
                raise CaptureError(f"{path}: {8 * width}-bit WAV samples are not supported")
            data = np.frombuffer(raw, dtype).astype(np.float64)
            data = (data - 128) / 128 if width == 1 else data / float(np.iinfo(dtype).max)
        return data.reshape(-1, channels).mean(axis=1), float(fs)
    if av_available():
        return read_audio_track(path)
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise CaptureError(
            f"cannot decode the audio of {path}: OpenCV does not read audio, PyAV is not installed "
            f"({INSTALL_HINT}) and no 'ffmpeg' executable is on PATH. Install either, or extract the track "
            "to WAV (ffmpeg -i IN.MP4 -vn -ac 1 OUT.wav) and pass that.")
    result = subprocess.run([ffmpeg, "-v", "error", "-i", str(path), "-vn", "-ac", "1", "-ar", str(rate),
                             "-f", "s16le", "-"], capture_output=True, check=False)
    if result.returncode != 0 or not result.stdout:
        raise CaptureError(f"ffmpeg could not decode the audio of {path}: {result.stderr.decode(errors='replace').strip()}")
    return np.frombuffer(result.stdout, np.int16) / 32767.0, float(rate)


def offsets_from_audio(session, reference: str | None = None, max_lag: float = 10.0, audio=None,
                       phat: bool = True, seconds: float | None = None,
                       progress: bool = False) -> dict[str, float]:
    """``{camera: offset in frames}`` from the cameras' own audio tracks (or from
    ``audio = {camera: path}``, e.g. WAV files extracted beforehand).

    With PyAV each camera's chapters are joined and its audio is placed on its own frame clock
    (sample 0 at its first frame), so the offset holds for the frames even when a camera starts
    its audio late. ``seconds``: use only the first ``seconds`` of each track (the clap at the
    start of a long recording); ``max_lag``: largest delay searched (s)."""
    if audio:
        missing = [name for name in session.names if name not in audio]
        if missing:
            raise ValueError(f"no audio file for camera(s) {', '.join(missing)}")
    reference = reference or session.names[0]
    if reference not in session.names:
        raise ValueError(f"reference camera {reference!r} is not in the session ({', '.join(session.names)})")
    tracks = {}
    for spec in session.cameras:
        source = Path(audio[spec.name]) if audio else spec.files[0]
        if source.suffix.lower() != ".wav" and av_available():
            samples, fs = read_audio_track(spec.files if not audio else source, stop=seconds, progress=progress)
        else:
            samples, fs = read_audio(source)
            if seconds is not None:
                samples = samples[: round(seconds * fs)]
        if not np.any(samples):
            raise CaptureError(f"camera {spec.name} ({source}): the audio track is silent")
        if samples.size > LONG_AUDIO_S * fs:
            warnings.warn(f"camera {spec.name}: cross-correlating {samples.size / fs:.0f} s of audio "
                          f"(memory ~ {48 * samples.size / 2**30:.1f} GiB); pass seconds= (--audio-seconds) "
                          "to use only the part with the sync sound", stacklevel=2)
        tracks[spec.name] = samples, fs
    ref, rate = tracks[reference]
    fps = session.fps or next(iter(session.sources.values())).fps
    out = {}
    for name, (samples, fs) in tracks.items():
        if fs != rate:
            raise CaptureError(f"camera {name}: audio at {fs:g} Hz but the reference's at {rate:g} Hz")
        out[name] = 0.0 if name == reference else audio_delay(ref, samples, rate, max_lag=max_lag, phat=phat) * fps
    return out
