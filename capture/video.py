"""Video files: probing, GoPro chapter joining, frame access, and frame-timing checks.

A camera's recording is one file or a list of chapters played end to end (GoPro cameras split a
recording into ~4 GB chapters: ``GOPR0001.MP4, GP010001.MP4, GP020001.MP4, ...`` on the HERO3+/4,
``GH010001.MP4, GH020001.MP4, ...`` or ``GX...`` from the HERO5 on). ``VideoSource`` reads such a
recording frame by frame or at random, decoding lazily: it holds one open decoder and one frame.

Every failure names the file: unopenable or empty files, chapters whose frame rate or size differ,
and files that end before the frame count their container promises (truncated).

Frames are decoded with OpenCV. Container timestamps (``VideoSource.timestamps``) are read with
PyAV when it is installed (``capture.media``): the exact ``pts * time_base`` of every frame, so a
variable-frame-rate file shows its dropped and duplicated frames.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import VideoError
from .media import image_frame

log = logging.getLogger(__name__)

__all__ = [
    "VIDEO_SUFFIXES",
    "TimingReport",
    "VideoInfo",
    "VideoSource",
    "check_timing",
    "gopro_recordings",
    "probe",
    "write_video",
]

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".mts", ".webm")
_GOPRO = re.compile(r"^(?:GOPR|GP(\d\d)|G[HX](\d\d))(\d{4})\.(?:MP4|MOV)$", re.IGNORECASE)


@dataclass(frozen=True)
class VideoInfo:
    """What a container says about one file."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)


def _open(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoError(f"cannot open video {path}: not a video OpenCV can decode, or a damaged file")
    return capture


def probe(path) -> VideoInfo:
    """Frame count, frame rate and size of a video; ``VideoError`` naming the file if it is unusable."""
    path = Path(path)
    capture = _open(path)
    try:
        frames = int(np.rint(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if frames <= 0 or width <= 0 or height <= 0:
            ok, _ = capture.read()
            if not ok:
                raise VideoError(f"video {path} holds no decodable frame (empty or truncated)")
            raise VideoError(f"video {path} does not state its frame count or size; re-mux it (e.g. to .mkv)")
        if not fps > 0:
            raise VideoError(f"video {path} does not state its frame rate")
        return VideoInfo(path, frames, _nominal_fps(path, fps), width, height)
    finally:
        capture.release()


def _nominal_fps(path: Path, mean_fps: float) -> float:
    """The camera's frame rate: the container's base rate where PyAV reads it and it lies within
    2 % of the mean rate OpenCV reports (which dropped or duplicated frames of a variable-rate
    file pull off the nominal value); else the mean rate."""
    from .media import av_available, nominal_frame_rate

    if not av_available():
        return mean_fps
    base = nominal_frame_rate(path)
    return base if base and abs(base - mean_fps) <= 0.02 * base else mean_fps


def write_video(path, frames, fps: float, *, codec: str = "FFV1") -> Path:
    """Write uint8 frames (all ``(H, W)`` gray or all ``(H, W, 3)`` BGR) as a video, atomically.

    FFV1 (the default) is lossless in this OpenCV build, in ``.mkv``, ``.avi`` and ``.mp4``
    containers alike, so a frame written is the frame read back. The container follows the
    suffix of ``path``; the file appears only once every frame is written."""
    path = Path(path)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if len(codec) != 4:
        raise ValueError(f"codec must be a four-character code such as 'FFV1', got {codec!r}")
    # OpenCV picks the container from the suffix, so the partial file keeps it
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    path.parent.mkdir(parents=True, exist_ok=True)
    writer, shape, count = None, None, 0
    try:
        for frame in frames:
            frame = image_frame(path, frame)
            if writer is None:
                shape = frame.shape
                writer = cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*codec), float(fps),
                                         (shape[1], shape[0]), frame.ndim == 3)
                if not writer.isOpened():
                    raise VideoError(f"cannot write {path}: OpenCV has no {codec} encoder for {path.suffix}")
            elif frame.shape != shape:
                raise ValueError(f"{path}: frame {count} is {frame.shape}, the first was {shape}")
            writer.write(frame)
            count += 1
        if writer is None:
            raise ValueError(f"{path}: no frames to write")
        writer.release()
        writer = None
        os.replace(partial, path)
    finally:
        if writer is not None:
            writer.release()
        partial.unlink(missing_ok=True)
    log.info("wrote %d frames to %s (%s, %g fps)", count, path, codec, fps)
    return path


def gopro_recordings(folder) -> dict[int, list[Path]]:
    """``{recording number: [chapter paths in order]}`` of the GoPro files in ``folder``.

    ``GOPR0001.MP4`` is chapter 0 of recording 1 and ``GP010001.MP4`` its chapter 1 (HERO3+/4);
    ``GH010001.MP4`` / ``GX010001.MP4`` is chapter 1 of recording 1 (HERO5 and later)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise VideoError(f"not a folder: {folder}")
    recordings: dict[int, list[tuple[int, Path]]] = {}
    for path in folder.iterdir():
        match = _GOPRO.match(path.name)
        if match:
            chapter = int(match.group(1) or match.group(2) or 0)
            recordings.setdefault(int(match.group(3)), []).append((chapter, path))
    out = {}
    for number, chapters in sorted(recordings.items()):
        chapters.sort()
        numbers = [c for c, _ in chapters]
        if len(set(numbers)) != len(numbers):
            raise VideoError(f"{folder}: recording {number:04d} has two files for one chapter: "
                             f"{[p.name for _, p in chapters]}")
        out[number] = [p for _, p in chapters]
    return out


class VideoSource:
    """One camera's recording, chapters joined, as a sequence of frames.

    Args:
        paths: one path or the chapters in order.
        gray: return uint8 ``(H, W)`` frames (default) instead of BGR ``(H, W, 3)``.
        name: for messages.

    ``len(source)`` is the total frame count the containers state; ``source[k]`` decodes frame
    ``k`` (sequential reads do not seek); ``source.frames(start, stop, step)`` iterates.
    """

    def __init__(self, paths, *, gray: bool = True, name: str | None = None):
        paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        if not paths:
            raise VideoError(f"camera {name or '?'}: no video files given")
        self.paths = paths
        self.gray = gray
        self.name = name or paths[0].stem
        self.infos = [probe(p) for p in paths]
        first = self.infos[0]
        for info in self.infos[1:]:
            if abs(info.fps - first.fps) > 1e-3 * first.fps:
                raise VideoError(f"chapter {info.path} runs at {info.fps:g} fps but {first.path} at {first.fps:g} fps")
            if info.size != first.size:
                raise VideoError(f"chapter {info.path} is {info.width}x{info.height} but {first.path} is "
                                 f"{first.width}x{first.height}")
        self.fps = first.fps
        self.size = first.size
        self._starts = np.cumsum([0] + [i.frames for i in self.infos])
        self._capture = None
        self._chapter = -1
        self._next = -1  # next local frame the open decoder will return

    def __len__(self) -> int:
        return int(self._starts[-1])

    @property
    def n_frames(self) -> int:
        return len(self)

    def _locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.name}: frame {index} is outside 0..{len(self) - 1}")
        chapter = int(np.searchsorted(self._starts, index, side="right") - 1)
        return chapter, index - int(self._starts[chapter])

    def _decoder(self, chapter: int):
        if chapter != self._chapter:
            self.close()
            self._capture = _open(self.paths[chapter])
            self._chapter, self._next = chapter, 0
        return self._capture

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` (0-based over all chapters)."""
        chapter, local = self._locate(int(index))
        capture = self._decoder(chapter)
        if local != self._next:
            capture.set(cv2.CAP_PROP_POS_FRAMES, local)
        ok, frame = capture.read()
        if not ok or frame is None:
            self.close()
            info = self.infos[chapter]
            raise VideoError(f"video {info.path} is truncated or damaged: frame {local} cannot be decoded, "
                             f"though the container promises {info.frames} frames")
        self._next = local + 1
        if self.gray and frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        return frame

    __getitem__ = read

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1):
        """Iterate ``(index, frame)`` lazily."""
        stop = len(self) if stop is None else min(stop, len(self))
        for index in range(start, stop, step):
            yield index, self.read(index)

    def _decode_times(self, progress: bool, what: str) -> list[np.ndarray]:
        """Grab every frame of every chapter: per chapter the ``(n,)`` container times (s).

        Raises ``VideoError`` naming the chapter that ends before its promised frame count."""
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(self), desc=f"{what} {self.name}", unit="frame")
        out = []
        try:
            for info in self.infos:
                capture = _open(info.path)
                local = []
                while capture.grab():
                    local.append(capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
                    if bar is not None:
                        bar.update()
                capture.release()
                if len(local) < info.frames:
                    raise VideoError(f"video {info.path} is truncated: {len(local)} frames decode, "
                                     f"the container promises {info.frames}")
                out.append(np.asarray(local, dtype=np.float64))
        finally:
            if bar is not None:
                bar.close()
        return out

    def verify(self, progress: bool = False) -> list[int]:
        """Decode (grab) every frame; return the frame count actually found in each chapter.

        Raises ``VideoError`` naming the chapter that ends early."""
        return [len(times) for times in self._decode_times(progress, "checking")]

    def timestamps(self, progress: bool = False, backend: str = "auto") -> np.ndarray:
        """``(N,)`` presentation times in seconds from the start of the first chapter (container
        timestamps; chapters are placed end to end, one frame interval apart).

        ``backend``: ``"av"`` reads each packet's ``pts * time_base`` with PyAV (exact, no
        decoding; the ``video`` extra), ``"opencv"`` decodes every frame and reads OpenCV's
        millisecond position, ``"auto"`` (default) uses PyAV when it is installed."""
        if backend not in ("auto", "av", "opencv"):
            raise ValueError(f"backend must be 'auto', 'av' or 'opencv', got {backend!r}")
        from .media import av_available, frame_times

        if backend == "av" or (backend == "auto" and av_available()):
            chapters = []
            for info in self.infos:
                chapters.append(frame_times(info.path))
                log.debug("%s: %d container timestamps", info.path, chapters[-1].size)
        else:
            chapters = self._decode_times(progress, "timestamps")
        times, offset = [], 0.0
        for info, local in zip(self.infos, chapters):
            if not local.size:
                continue
            times.append(offset + local - local[0])
            offset = times[-1][-1] + 1.0 / info.fps
        return np.concatenate(times) if times else np.zeros(0)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
        self._capture, self._chapter, self._next = None, -1, -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class TimingReport:
    """Frame timing of one camera: frames missing between samples and samples that repeat.

    ``dropped`` lists ``(index, n)``: ``n`` frames are missing just before frame ``index``;
    ``duplicated`` lists the indices whose time equals the previous frame's."""

    n_frames: int
    interval: float
    dropped: list[tuple[int, int]]
    duplicated: list[int]

    @property
    def n_dropped(self) -> int:
        return sum(n for _, n in self.dropped)

    @property
    def ok(self) -> bool:
        return not self.dropped and not self.duplicated

    def as_dict(self) -> dict:
        return {"frames": self.n_frames, "interval_s": self.interval, "dropped": self.n_dropped,
                "dropped_at": [list(d) for d in self.dropped], "duplicated": len(self.duplicated),
                "duplicated_at": list(self.duplicated)}


def check_timing(timestamps, fps: float | None = None, tolerance: float = 0.5) -> TimingReport:
    """Dropped and duplicated frames from per-frame timestamps ``(N,)`` in seconds.

    Args:
        timestamps: capture or presentation times of consecutive frames.
        fps: nominal frame rate; default: from the median interval.
        tolerance: fraction of an interval by which a gap may deviate before it counts.
    """
    t = np.asarray(timestamps, dtype=np.float64).ravel()
    if t.size < 2:
        return TimingReport(int(t.size), float("nan"), [], [])
    if not np.all(np.isfinite(t)):
        raise ValueError("timestamps contain NaN or inf")
    gaps = np.diff(t)
    interval = 1.0 / fps if fps else float(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else float("nan")
    steps = gaps / interval
    dropped = [(int(i + 1), int(np.rint(s)) - 1) for i, s in enumerate(steps) if s > 1 + tolerance]
    duplicated = [int(i + 1) for i, s in enumerate(steps) if s < 1 - tolerance]
    return TimingReport(int(t.size), float(interval), dropped, duplicated)
