"""Audio tracks and container timestamps of video files, through PyAV (FFmpeg's libraries).

OpenCV decodes pictures only: it reads no audio and hides the container's presentation
timestamps behind a millisecond position. PyAV (``pip install 'torch-gpdm[video]'``) is an
optional dependency of ``capture``; it is imported inside the functions below, which raise
``MediaBackendMissing`` (naming the extra) when it is absent.

* ``read_audio_track``: a camera's audio (AAC in MP4/MOV from GoPro cameras, PCM, ...), chapters
  joined, as mono float64 samples aligned to the first video frame.
* ``frame_times``: the presentation time of every video frame, ``pts * time_base``, read from
  the packets (no decoding).
* ``write_media``: H.264 (or FFV1, ...) video with an optional AAC audio track and optional
  per-frame timestamps (variable frame rate), atomically; for tests and benchmarks that need
  GoPro-like files, which OpenCV cannot write.

AAC encoders prepend "priming" samples (1024 at 48 kHz for FFmpeg's and Apple's encoders). The
MP4 edit list records them, and FFmpeg drops them on decoding, so sample 0 here is the first real
sample: measured on files written by ``write_media``, a click comes back within one sample of where
it was rendered. Files whose edit list omits the priming (some recorders) are late by that fixed
amount, the same for every camera of one model, so offsets *between* such cameras are unaffected.
Audio that starts after the first frame is placed by the edit list, whose unit is the file's
movie timescale: often 1 ms (FFmpeg's default), i.e. up to half a millisecond off (0.06 frames at
120 fps); ``write_media`` writes it at the audio rate.
"""

from __future__ import annotations

import logging
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from .errors import CaptureError, VideoError

log = logging.getLogger(__name__)

__all__ = [
    "INSTALL_HINT",
    "MediaBackendMissing",
    "av_available",
    "frame_times",
    "nominal_frame_rate",
    "read_audio_track",
    "write_media",
]

INSTALL_HINT = "pip install 'torch-gpdm[video]'"
_FORMATS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska", ".avi": "avi"}
# full scale of each sample format FFmpeg decodes audio to (planar 'p' variants alike)
_FULL_SCALE = {"u8": 128.0, "s16": 32768.0, "s32": 2147483648.0, "s64": 9223372036854775808.0,
               "flt": 1.0, "dbl": 1.0}


class MediaBackendMissing(CaptureError, ImportError):
    """PyAV, needed to read audio or container timestamps, is not installed."""


def image_frame(path, frame) -> np.ndarray:
    """``frame`` as a uint8 ``(H, W)`` gray or ``(H, W, 3)`` BGR array, or a ``ValueError`` naming ``path``."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] != 3):
        raise ValueError(f"{path}: frames must be uint8 (H, W) or (H, W, 3), got {frame.dtype} {frame.shape}")
    return frame

def _av(what: str):
    try:
        import av
    except ImportError:
        raise MediaBackendMissing(f"{what} needs PyAV, which is not installed: {INSTALL_HINT}") from None
    return av


def av_available() -> bool:
    """Whether PyAV can be imported (the ``video`` extra is installed)."""
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def _open(av, path: Path, what: str):
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    try:
        return av.open(str(path))
    except av.FFmpegError as error:
        raise VideoError(f"cannot open {path} to read its {what}: {error}") from None


def _paths(paths) -> list[Path]:
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise ValueError("no files given")
    return paths


def _video_start_and_length(container, path: Path) -> tuple[float, float]:
    """Start time (s) of the first video frame and the video's length (frames / rate, s)."""
    if not container.streams.video:
        return 0.0, float(container.duration or 0) / 1e6
    stream = container.streams.video[0]
    start = float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0
    rate = stream.average_rate or stream.guessed_rate
    if stream.frames and rate:
        return start, float(stream.frames / rate)
    if stream.duration is not None:
        return start, float(stream.duration * stream.time_base)
    if container.duration is not None:  # Matroska states only the file's duration (microseconds)
        return start, float(container.duration) / 1e6 - start
    raise VideoError(f"{path} states neither its frame count nor its duration")


def _samples(frame) -> np.ndarray:
    """One decoded audio frame as float64 ``(samples,)``, channels averaged."""
    name = frame.format.name.rstrip("p")
    scale = _FULL_SCALE.get(name)
    if scale is None:
        raise CaptureError(f"audio sample format {frame.format.name} is not supported")
    data = frame.to_ndarray().astype(np.float64)
    if name == "u8":
        data -= 128.0
    channels = len(frame.layout.channels)
    # planar frames come as (channels, n); packed ones as (1, n * channels), interleaved
    data = data if frame.format.is_planar else data.reshape(-1, channels).T
    return data.mean(axis=0) / scale


def read_audio_track(paths, *, stop: float | None = None, progress: bool = False) -> tuple[np.ndarray, float]:
    """A camera's audio as mono samples ``(N,)`` in [-1, 1] and their rate (Hz).

    Args:
        paths: one video file or a recording's chapters in order (joined end to end, each
            chapter's audio placed at the start of its video, as ``VideoSource`` joins frames).
        stop: decode only the first ``stop`` seconds (a clap at the start of a long recording).
        progress: show a bar per chapter.

    Sample ``k`` is at time ``k / rate`` after the first video frame's presentation time: audio
    that starts later is preceded by zeros, audio before the first frame is dropped, and gaps in
    the audio timestamps are filled with zeros. Raises ``CaptureError`` naming the file when it has
    no audio stream, ``MediaBackendMissing`` without PyAV."""
    av = _av("reading the audio of a video file")
    paths = _paths(paths)
    pieces: list[np.ndarray] = []
    rate, origin = None, 0.0  # origin: where the chapter's first frame lies on the joined timeline (s)
    for path in paths:
        with _open(av, path, "audio") as container:
            if not container.streams.audio:
                kinds = sorted({s.type for s in container.streams}) or ["none"]
                raise CaptureError(
                    f"{path} has no audio track (OpenCV does not read audio, and PyAV finds only "
                    f"{'/'.join(kinds)} streams): record with sound on, or pass the sound as a WAV file")
            video_start, length = _video_start_and_length(container, path)
            stream = container.streams.audio[0]
            if rate is None:
                rate = float(stream.rate)
            elif stream.rate != rate:
                raise CaptureError(f"chapter {path} has audio at {stream.rate} Hz but {paths[0]} at {rate:g} Hz")
            bar = None
            if progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=length, desc=f"audio {path.name}", unit="s", unit_scale=True)
            at = round(origin * rate)  # next sample index on the joined timeline
            chapter_end = None if path == paths[-1] else round((origin + length) * rate)
            first = True
            try:
                for frame in container.decode(stream):
                    data = _samples(frame)
                    if frame.pts is not None:
                        tick = frame.time_base or stream.time_base
                        begin = round((float(frame.pts * tick) - video_start + origin) * rate)
                        # after the first frame, trust timestamps only to their resolution
                        # (Matroska keeps milliseconds: 48 samples at 48 kHz)
                        slack = 0 if first else max(1, int(np.ceil(rate * tick)))
                        if begin > at + slack:  # a gap, or audio that starts after the first frame
                            pieces.append(np.zeros(begin - at))
                            at = begin
                        elif begin < at - slack:  # overlap, or audio before the first frame
                            data = data[at - begin:]
                    first = False
                    if chapter_end is not None:
                        data = data[: max(chapter_end - at, 0)]
                    pieces.append(data)
                    at += data.size
                    if bar is not None:
                        bar.update(data.size / rate)
                    if stop is not None and at >= stop * rate:
                        break
            except av.FFmpegError as error:
                raise VideoError(f"the audio of {path} cannot be decoded: {error}") from None
            finally:
                if bar is not None:
                    bar.close()
            if chapter_end is not None and at < chapter_end:  # audio shorter than the chapter's video
                pieces.append(np.zeros(chapter_end - at))
            origin += length
        if stop is not None and origin >= stop:
            break
    samples = np.concatenate(pieces) if pieces else np.zeros(0)
    if stop is not None:
        samples = samples[: round(stop * rate)]
    log.info("read %.2f s of audio at %g Hz from %s", samples.size / rate, rate,
             ", ".join(p.name for p in paths))
    return samples, rate


def frame_times(path) -> np.ndarray:
    """``(N,)`` presentation times (s) of the video frames of one file, ``pts * time_base`` of its
    packets in presentation order (read without decoding).

    Raises ``VideoError`` naming the file when it has no video stream or holds fewer frames than
    its header states (truncated), ``MediaBackendMissing`` without PyAV."""
    av = _av("reading container timestamps")
    path = Path(path)
    with _open(av, path, "timestamps") as container:
        if not container.streams.video:
            raise VideoError(f"{path} has no video stream")
        stream = container.streams.video[0]
        ticks, undated = [], 0
        try:
            for packet in container.demux(stream):
                if packet.size == 0:  # the flush packet at the end
                    continue
                if packet.pts is None:
                    undated += 1
                else:
                    ticks.append(packet.pts)
        except av.FFmpegError as error:
            raise VideoError(f"video {path} is damaged: {error}") from None
        if undated:
            raise VideoError(f"video {path}: {undated} frames carry no presentation timestamp")
        if not ticks:
            raise VideoError(f"video {path} holds no frame (empty or truncated)")
        times = np.sort(np.asarray(ticks, dtype=np.int64)).astype(np.float64) * float(stream.time_base)
        if stream.frames and len(ticks) < stream.frames:
            raise VideoError(f"video {path} is truncated: {len(ticks)} frames found, the container "
                             f"promises {stream.frames}")
        # Matroska states no frame count but its duration: frames ending well before it are lost
        rate = stream.average_rate or stream.guessed_rate
        if not stream.frames and rate and container.duration is not None:
            interval = 1.0 / float(rate)
            span = times[-1] + interval - float(container.start_time or 0) / 1e6
            if float(container.duration) / 1e6 - span > 1.5 * interval:
                raise VideoError(f"video {path} is truncated: its frames end at {span:.3f} s, the container "
                                 f"states {float(container.duration) / 1e6:.3f} s")
        return times


def nominal_frame_rate(path) -> float | None:
    """The container's base frame rate (FFmpeg's ``r_frame_rate``) of a file's video, or ``None``.

    The mean rate (frames / duration, what OpenCV reports) of a variable-frame-rate file falls
    with every dropped frame; the base rate stays the camera's."""
    av = _av("reading the base frame rate")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                return None
            rate = container.streams.video[0].base_rate
            return float(rate) if rate else None
    except av.FFmpegError:
        return None


def _time_base(fps: float) -> Fraction:
    """A tick of 1/100 frame: NTSC rates (120000/1001) stay exact."""
    rate = Fraction(fps).limit_denominator(1001)
    return 1 / (rate * 100)


def write_media(path, frames, fps: float, *, times=None, audio=None, audio_rate: int = 48000,
                audio_start: float = 0.0, codec: str = "libx264", audio_codec: str = "aac",
                options: dict | None = None) -> Path:
    """Write uint8 frames (all ``(H, W)`` gray or all ``(H, W, 3)`` BGR) as a video with PyAV,
    atomically (the file appears once complete).

    Args:
        frames: iterable of frames; H.264 needs even ``H`` and ``W``.
        fps: nominal frame rate (stated in the container).
        times: ``(N,)`` presentation times (s) of the frames, increasing; default ``k / fps``.
            Irregular times make a variable-frame-rate file (a dropped frame: a missing step).
        audio: ``(S,)`` or ``(S, channels)`` samples in [-1, 1].
        audio_rate: its rate (Hz).
        audio_start: seconds (>= 0) after frame 0 at which audio sample 0 plays.
        codec: ``libx264`` (H.264, GoPro-like, default), ``ffv1`` (lossless), ...
        audio_codec: ``aac`` (default, as GoPro), ``pcm_s16le`` (MOV/MKV), ...
        options: encoder options, e.g. ``{"crf": "18", "preset": "veryfast"}``.
    """
    av = _av("writing H.264 / audio video files")
    path = Path(path)
    container_format = _FORMATS.get(path.suffix.lower())
    if container_format is None:
        raise ValueError(f"{path}: unknown container suffix; use one of {', '.join(_FORMATS)}")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    time_base = _time_base(fps)
    ticks = None
    if times is not None:
        ticks = np.rint(np.asarray(times, dtype=np.float64) / float(time_base)).astype(np.int64)
        if ticks.ndim != 1 or np.any(np.diff(ticks) <= 0):
            raise ValueError(f"{path}: times must be a 1-D increasing sequence (distinct at 1/100 frame)")
    if not audio_start >= 0:
        raise ValueError(f"{path}: audio_start must be >= 0 s, got {audio_start}")
    if audio is not None:
        audio = np.asarray(audio, dtype=np.float32)
        audio = audio[:, None] if audio.ndim == 1 else audio
        if audio.ndim != 2 or audio.shape[1] not in (1, 2) or not np.all(np.isfinite(audio)):
            raise ValueError(f"{path}: audio must be finite (S,) or (S, 1 | 2) samples, got {audio.shape}")
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    try:
        # MP4 edit lists (where a late audio start is written) count in the movie timescale,
        # 1 ms by default: at the audio rate they place the audio to the sample
        muxer = {"movie_timescale": str(int(audio_rate))} if audio is not None and container_format in ("mp4", "mov") else {}
        with av.open(str(partial), "w", format=container_format, options=muxer) as container:
            video, shape = None, None
            sound = None
            if audio is not None:
                sound = container.add_stream(audio_codec, rate=int(audio_rate))
                sound.layout = "mono" if audio.shape[1] == 1 else "stereo"
            for frame in frames:
                frame = image_frame(path, frame)
                if video is None:
                    shape = frame.shape
                    video = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001),
                                                 options=dict(options or {}))
                    video.width, video.height = shape[1], shape[0]
                    if codec == "ffv1":
                        video.pix_fmt = "gray" if frame.ndim == 2 else "bgr0"
                    video.time_base = video.codec_context.time_base = time_base
                elif frame.shape != shape:
                    raise ValueError(f"{path}: frame {count} is {frame.shape}, the first was {shape}")
                if ticks is not None and count >= ticks.size:
                    raise ValueError(f"{path}: more frames than times ({ticks.size})")
                picture = av.VideoFrame.from_ndarray(frame, format="gray" if frame.ndim == 2 else "bgr24")
                picture = picture.reformat(format=video.pix_fmt)
                picture.pts = int(ticks[count]) if ticks is not None else 100 * count
                picture.time_base = time_base
                container.mux(video.encode(picture))
                count += 1
            if video is None:
                raise ValueError(f"{path}: no frames to write")
            if ticks is not None and count != ticks.size:
                raise ValueError(f"{path}: {count} frames but {ticks.size} times")
            container.mux(video.encode(None))
            if sound is not None:
                layout = "mono" if audio.shape[1] == 1 else "stereo"
                first = round(audio_start * audio_rate)
                for begin in range(0, audio.shape[0], 1024):
                    chunk = np.ascontiguousarray(audio[begin:begin + 1024].T)  # planar (channels, n)
                    piece = av.AudioFrame.from_ndarray(chunk, format="fltp", layout=layout)
                    piece.sample_rate, piece.pts, piece.time_base = int(audio_rate), first + begin, Fraction(1, int(audio_rate))
                    container.mux(sound.encode(piece))
                container.mux(sound.encode(None))
        os.replace(partial, path)
    except av.FFmpegError as error:
        raise VideoError(f"cannot write {path}: {error}") from None
    finally:
        partial.unlink(missing_ok=True)
    log.info("wrote %d frames to %s (%s, %g fps%s)", count, path, codec, fps,
             f", {audio_codec} audio" if audio is not None else "")
    return path
