"""A recording session: per-camera videos, a manifest, and synchronized frame sets.

Manifest (``session.toml`` or ``session.json`` in the session folder; paths relative to it)::

    name = "flight01"
    fps = 120.0                       # optional: checked against every video
    calibration = "calibration.toml"  # optional: a CameraRig file
    board = "charuco.toml"            # optional: a board file, or an inline [board] table
    sync_log = "sync_log.json"        # optional: the dongle's command log (found by default)

    [[cameras]]
    name = "cam01"
    files = ["cam01/GOPR0001.MP4", "cam01/GP010001.MP4"]   # chapters in order; or
    # folder = "cam01"  (GoPro chapters found and joined), recording = 1
    offset = 0       # integer: camera frame = session frame + offset
    subframe = 0.0   # fraction of a frame by which this camera lags, applied to its 2-D detections
    mirror = "auto"  # board detection in mirrored views: true, false or "auto"

Session frame ``i`` shows camera frame ``i + offset`` of every camera; ``subframe = d`` says that the
event seen at session time ``i`` lies ``d`` of the way from that frame to the next, so detections are
interpolated as ``(1 - d) x[i + offset] + d x[i + offset + 1]`` (``shift_tracks``). Offsets come from
``capture.offsets`` (a flash, or audio).

The sync dongle's command log (``sync_log.json``, written by ``Session.save_sync_log`` or
``torch-gpdm capture sync --session``) gives the host times of ``SY1`` / ``SY0``; the frame count
each camera should hold follows, and ``check_frame_counts`` reports the cameras that fall short
(dropped frames) or run over (duplicated frames).

A folder without a manifest is read as one video per camera (``cam_0.mp4``, ``cam_1.mp4``, ... or
sub-folders of GoPro chapters), with ``camera_array.toml`` / ``calibration.toml`` and
``charuco.toml`` / ``board.toml`` picked up when present.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import VideoError
from .files import load_manifest_file, text_stream, write_json, write_toml
from .sync import SYNC_LOG_NAME, CommandLog
from .video import VIDEO_SUFFIXES, TimingReport, VideoSource, check_timing, gopro_recordings

log = logging.getLogger(__name__)

__all__ = [
    "MANIFEST_NAMES",
    "CameraSpec",
    "FrameCountCheck",
    "Session",
    "read_timestamps_csv",
    "shift_tracks",
    "split_offset",
]

MANIFEST_NAMES = ("session.toml", "session.json", "manifest.toml", "manifest.json")


def split_offset(offset: float) -> tuple[int, float]:
    """A fractional offset (frames) -> ``(integer offset, subframe in [0, 1))``."""
    whole = math.floor(offset)
    return int(whole), float(offset - whole)


def shift_tracks(points, subframe: float) -> np.ndarray:
    """Resample labelled 2-D tracks ``(T, ..., 2)`` by a fractional delay: row ``i`` becomes
    ``(1 - d) * points[i] + d * points[i + 1]`` with ``d = subframe`` (negative ``d`` interpolates
    towards ``i - 1``). NaN propagates; the last (first) row becomes NaN."""
    points = np.asarray(points, dtype=np.float64)
    d = float(subframe)
    if not -1 < d < 1:
        raise ValueError(f"subframe must be in (-1, 1) frames; put whole frames into the offset, got {d}")
    if d == 0:
        return points.copy()
    out = np.full_like(points, np.nan)
    if d > 0:
        out[:-1] = (1 - d) * points[:-1] + d * points[1:]
    else:
        out[1:] = (1 + d) * points[1:] - d * points[:-1]
    return out


@dataclass(frozen=True)
class FrameCountCheck:
    """One camera's frame count against the count its recording time implies.

    ``missing > 0``: frames were dropped; ``missing < 0``: frames were duplicated (or the camera
    kept recording); ``ok`` when ``|missing| <= tolerance``."""

    camera: str
    frames: int
    expected: int
    tolerance: int

    @property
    def missing(self) -> int:
        return self.expected - self.frames

    @property
    def ok(self) -> bool:
        return abs(self.missing) <= self.tolerance

    def as_dict(self) -> dict:
        return {"frames": self.frames, "expected": self.expected, "missing": self.missing, "ok": self.ok}


@dataclass
class CameraSpec:
    """One camera of a session (see the module docstring)."""

    name: str
    files: list[Path]
    offset: int = 0
    subframe: float = 0.0
    mirror: bool | str = "auto"

    def __post_init__(self):
        self.files = [Path(f) for f in self.files]
        if int(self.offset) != self.offset:
            raise ValueError(f"camera {self.name}: offset must be a whole number of frames, got {self.offset}; "
                             "put the fraction in 'subframe'")
        self.offset = int(self.offset)
        self.subframe = float(self.subframe)
        if not -1 < self.subframe < 1:
            raise ValueError(f"camera {self.name}: subframe must be in (-1, 1), got {self.subframe}")
        if self.mirror not in (True, False, "auto"):
            raise ValueError(f"camera {self.name}: mirror must be true, false or \"auto\", got {self.mirror!r}")


class Session:
    """A recording session.

    Args:
        root: the session folder (relative paths are resolved against it).
        cameras: the ``CameraSpec`` list.
        fps: nominal frame rate (checked against the videos); ``None``: from the videos.
        name: session name.
        calibration: path of the rig TOML, if any.
        board: path of the board file or a board dict, if any.
        mixed_sizes: allow cameras of different image sizes.
    """

    def __init__(self, root, cameras, *, fps: float | None = None, name: str | None = None, calibration=None,
                 board=None, mixed_sizes: bool = False, meta: dict | None = None, sync_log=None):
        self.root = Path(root)
        self.cameras = list(cameras)
        if not self.cameras:
            raise ValueError(f"session {self.root} has no cameras")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"session {self.root}: camera names must be unique, got {names}")
        self.fps = None if fps is None else float(fps)
        self.name = name or self.root.name
        self.calibration = None if calibration is None else self._resolve(calibration)
        self.board = self._resolve(board) if isinstance(board, (str, Path)) else board
        self.mixed_sizes = mixed_sizes
        self.meta = dict(meta or {})
        default_log = self.root / SYNC_LOG_NAME
        self.sync_log_path = self._resolve(sync_log) if sync_log is not None else \
            (default_log if default_log.is_file() else None)
        self._sources: dict[str, VideoSource] | None = None
        self.manifest_path: Path | None = None  # the manifest it was loaded from, if any

    def input_files(self) -> list[Path]:
        """Every file the session reads: its manifest, videos, calibration, board and sync log
        (what a command must never write over)."""
        files = [self.manifest_path] + [f for c in self.cameras for f in c.files]
        files += [self.calibration, self.board if isinstance(self.board, Path) else None, self.sync_log_path]
        return [f for f in files if f is not None]

    def _resolve(self, path) -> Path:
        path = Path(path)
        return path if path.is_absolute() else self.root / path

    # ------------------------------------------------------------------ manifest
    @classmethod
    def load(cls, path) -> Session:
        """A session from a manifest file, or a folder holding one (or just videos)."""
        path = Path(path)
        if path.is_dir():
            for candidate in MANIFEST_NAMES:
                if (path / candidate).is_file():
                    return cls.from_manifest(path / candidate)
            return cls.discover(path)
        if not path.exists():
            raise FileNotFoundError(f"no such session folder or manifest: {path}")
        return cls.from_manifest(path)

    @classmethod
    def from_manifest(cls, path) -> Session:
        path = Path(path)
        data = load_manifest_file(path)
        root = path.parent
        entries = data.get("cameras")
        if not isinstance(entries, list) or not entries:
            raise ValueError(f"{path}: the manifest needs a non-empty 'cameras' list")
        cameras = []
        for k, entry in enumerate(entries):
            if not isinstance(entry, dict) or "name" not in entry:
                raise ValueError(f"{path}: cameras[{k}] needs a 'name'")
            name = str(entry["name"])
            if "files" in entry:
                listed = [entry["files"]] if isinstance(entry["files"], str) else entry["files"]
                if not isinstance(listed, list) or not listed or not all(isinstance(f, str) and f for f in listed):
                    raise ValueError(f"{path}: camera {name}: 'files' must be a file name or a list of file names, "
                                     f"got {entry['files']!r}")
                files = [Path(f) for f in listed]
            elif "folder" in entry:
                folder = root / entry["folder"]
                recordings = gopro_recordings(folder)
                if not recordings:
                    raise VideoError(f"{path}: camera {name}: no GoPro files (GOPRnnnn.MP4, GPccnnnn.MP4, ...) in {folder}")
                number = int(entry.get("recording", min(recordings)))
                if number not in recordings:
                    raise VideoError(f"{path}: camera {name}: no recording {number:04d} in {folder} "
                                     f"(found {', '.join(f'{n:04d}' for n in recordings)})")
                files = recordings[number]
            else:
                raise ValueError(f"{path}: camera {name} needs 'files' or 'folder'")
            files = [f if f.is_absolute() else root / f for f in files]
            try:
                cameras.append(CameraSpec(name, files, entry.get("offset", 0), entry.get("subframe", 0.0),
                                          entry.get("mirror", "auto")))
            except ValueError as error:
                raise ValueError(f"{path}: {error}") from None
        fps = data.get("fps")
        if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 1e6):
            raise ValueError(f"{path}: 'fps' must be a positive number of frames per second, got {fps!r}")
        for key in ("calibration", "board", "sync_log", "name"):
            value = data.get(key)
            if value is not None and not (isinstance(value, str) or (key == "board" and isinstance(value, dict))):
                raise ValueError(f"{path}: '{key}' must be a {'file name' if key != 'name' else 'string'}, got {value!r}")
        known = {"name", "fps", "calibration", "board", "cameras", "mixed_sizes", "sync_log"}
        session = cls(root, cameras, fps=fps, name=data.get("name"), calibration=data.get("calibration"),
                      board=data.get("board"), mixed_sizes=bool(data.get("mixed_sizes", False)),
                      meta={k: v for k, v in data.items() if k not in known}, sync_log=data.get("sync_log"))
        session.manifest_path = path
        return session

    @classmethod
    def discover(cls, folder) -> Session:
        """A session from a folder with no manifest (see the module docstring)."""
        folder = Path(folder)
        cameras = []
        videos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES
                        and not p.name.startswith("."))
        for video in videos:
            cameras.append(CameraSpec(video.stem, [video]))
        for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
            recordings = gopro_recordings(sub)
            if recordings:
                cameras.append(CameraSpec(sub.name, recordings[min(recordings)]))
        if not cameras:
            raise VideoError(f"{folder}: no session manifest ({', '.join(MANIFEST_NAMES)}) and no videos")
        # relative names: the constructor resolves them against the folder
        calibration = next((n for n in ("calibration.toml", "camera_array.toml") if (folder / n).is_file()), None)
        board = next((n for n in ("board.toml", "charuco.toml") if (folder / n).is_file()), None)
        return cls(folder, cameras, calibration=calibration, board=board)

    def to_dict(self) -> dict:
        def rel(path):
            path = Path(path)
            try:
                return str(path.relative_to(self.root))
            except ValueError:
                return str(path)

        data = {"name": self.name}
        if self.fps is not None:
            data["fps"] = self.fps
        if self.calibration is not None:
            data["calibration"] = rel(self.calibration)
        if self.board is not None:
            data["board"] = rel(self.board) if isinstance(self.board, Path) else dict(self.board)
        if self.mixed_sizes:
            data["mixed_sizes"] = True
        if self.sync_log_path is not None:
            data["sync_log"] = rel(self.sync_log_path)
        data.update(self.meta)
        data["cameras"] = [{"name": c.name, "files": [rel(f) for f in c.files], "offset": c.offset,
                            "subframe": c.subframe, "mirror": c.mirror} for c in self.cameras]
        return data

    def save(self, path=None) -> Path:
        """Write the manifest (default ``root/session.toml``; ``.json`` writes JSON)."""
        path = self.root / "session.toml" if path is None else Path(path)
        if path.suffix.lower() == ".json":
            return write_json(path, self.to_dict())
        return write_toml(path, self.to_dict())

    # ------------------------------------------------------------------ videos
    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> CameraSpec:
        for spec in self.cameras:
            if spec.name == name:
                return spec
        raise KeyError(f"no camera {name!r} in session {self.name}; cameras: {', '.join(self.names)}")

    @property
    def sources(self) -> dict[str, VideoSource]:
        """The cameras' ``VideoSource`` (opened and checked on first use)."""
        if self._sources is None:
            sources = {spec.name: VideoSource(spec.files, name=spec.name) for spec in self.cameras}
            self._check(sources)
            self._sources = sources
        return self._sources

    def _check(self, sources: dict[str, VideoSource]) -> None:
        first = next(iter(sources.values()))
        fps = self.fps or first.fps
        for src in sources.values():
            if abs(src.fps - fps) > 1e-3 * fps:
                what = "the manifest says" if self.fps else f"{first.paths[0]} runs at"
                raise VideoError(f"video {src.paths[0]} (camera {src.name}) runs at {src.fps:g} fps but {what} {fps:g} fps")
            if not self.mixed_sizes and src.size != first.size:
                raise VideoError(f"video {src.paths[0]} (camera {src.name}) is {src.size[0]}x{src.size[1]} but "
                                 f"{first.paths[0]} is {first.size[0]}x{first.size[1]} (set mixed_sizes = true if intended)")
        if self.fps is None:
            self.fps = fps

    @property
    def frame_range(self) -> range:
        """Session frame indices at which every camera has a frame.

        Raises:
            ValueError: a camera's offset lies past the end of its video (or before its start by
                more than the video is long): no session frame has that camera.
        Warns once when the cameras' spans differ, naming the frames that only some cameras cover.
        """
        lengths = {c.name: len(self.sources[c.name]) for c in self.cameras}
        for c in self.cameras:
            if c.offset >= lengths[c.name] or c.offset <= -lengths[c.name]:
                raise ValueError(f"session {self.name}: camera {c.name}'s offset {c.offset} lies outside its "
                                 f"{lengths[c.name]} frames; fix the offset in the manifest (capture offsets)")
        start = max(-c.offset for c in self.cameras)
        stop = min(lengths[c.name] - c.offset for c in self.cameras)
        spans = {c.name: (-c.offset, lengths[c.name] - c.offset) for c in self.cameras}
        if len(set(spans.values())) > 1 and not getattr(self, "_warned_spans", False):
            self._warned_spans = True
            shown = ", ".join(f"{n}: {b - a} frames" for n, (a, b) in spans.items())
            warnings.warn(f"session {self.name}: the cameras' recordings differ in length ({shown}); only the "
                          f"{max(stop - max(start, 0), 0)} frames that every camera has are used", UserWarning,
                          stacklevel=2)
        return range(max(start, 0), max(stop, max(start, 0)))

    def __len__(self) -> int:
        return len(self.frame_range)

    def frame_set(self, index: int, cameras=None) -> dict[str, np.ndarray]:
        """``{camera: frame}`` at session frame ``index`` (random access)."""
        if index not in self.frame_range:
            raise IndexError(f"session frame {index} is outside {self.frame_range.start}..{self.frame_range.stop - 1}")
        names = self.names if cameras is None else list(cameras)
        return {n: self.sources[n].read(index + self.camera(n).offset) for n in names}

    __getitem__ = frame_set

    def frame_sets(self, start: int | None = None, stop: int | None = None, step: int = 1, cameras=None):
        """Iterate ``(index, {camera: frame})`` lazily; one frame per camera is held at a time."""
        span = self.frame_range
        start = span.start if start is None else max(start, span.start)
        stop = span.stop if stop is None else min(stop, span.stop)
        for index in range(start, stop, step):
            yield index, self.frame_set(index, cameras)

    def timing(self, timestamps: dict | None = None, tolerance: float = 0.5,
               progress: bool = False) -> dict[str, TimingReport]:
        """Per camera: dropped and duplicated frames, from ``timestamps`` ``{camera: (N,) seconds}``
        (e.g. host capture times) or else from the containers' presentation times (read from the
        packets with PyAV when installed; otherwise every frame is decoded by OpenCV, and
        ``progress`` shows a bar per camera)."""
        out = {}
        for spec in self.cameras:
            if timestamps is not None and spec.name not in timestamps:
                raise KeyError(f"no timestamps for camera {spec.name}; given: {', '.join(timestamps)}")
            times = timestamps[spec.name] if timestamps is not None else \
                self.sources[spec.name].timestamps(progress=progress)
            out[spec.name] = check_timing(times, None if timestamps is not None else self.fps, tolerance)
        return out

    def frame_counts(self) -> dict[str, int]:
        return {n: len(s) for n, s in self.sources.items()}

    # ------------------------------------------------------------------ sync log
    def save_sync_log(self, log: CommandLog) -> Path:
        """Write the dongle's command log into the session folder (``sync_log.json``)."""
        self.sync_log_path = log.save(self.root / SYNC_LOG_NAME)
        return self.sync_log_path

    @property
    def sync_log(self) -> CommandLog | None:
        """The dongle's command log, or ``None`` when the session has none."""
        return None if self.sync_log_path is None else CommandLog.load(self.sync_log_path)

    def check_frame_counts(self, expected: int | None = None, tolerance: int = 1) -> dict[str, FrameCountCheck]:
        """Per camera: frames in its videos against ``expected`` (default: the last ``SY1`` ...
        ``SY0`` span of the sync log times the frame rate, rounded). ``tolerance`` frames absorb
        the latency between the command and the cameras' first frame."""
        if expected is None:
            log = self.sync_log
            spans = [] if log is None else [span for span in log.recordings() if span[1] is not None]
            if not spans:
                where = "no sync log" if log is None else f"no completed SY1 ... SY0 recording in {self.sync_log_path}"
                raise ValueError(f"session {self.name}: {where}; pass the expected frame count")
            start, stop = spans[-1]
            fps = self.fps or next(iter(self.sources.values())).fps
            expected = int(np.rint((stop - start) * fps))
        if expected < 0 or tolerance < 0:
            raise ValueError(f"expected and tolerance must be >= 0, got {expected}, {tolerance}")
        return {name: FrameCountCheck(name, len(source), int(expected), int(tolerance))
                for name, source in self.sources.items()}

    def report(self) -> dict:
        """A JSON-ready summary: per camera its files, frame count, rate, size and offsets."""
        cameras = {}
        for spec in self.cameras:
            source = self.sources[spec.name]
            cameras[spec.name] = {"files": [str(f) for f in spec.files], "frames": len(source), "fps": source.fps,
                                  "size": list(source.size), "offset": spec.offset, "subframe": spec.subframe}
        out = {"session": self.name, "root": str(self.root), "fps": self.fps, "frames": len(self),
               "cameras": cameras}
        if self.sync_log_path is not None:
            try:
                out["frame_counts"] = {n: c.as_dict() for n, c in self.check_frame_counts().items()}
            except ValueError as error:
                out["frame_counts"] = str(error)
        return out

    def close(self) -> None:
        if self._sources:
            for src in self._sources.values():
                src.close()


def read_timestamps_csv(path, camera_names: list[str] | None = None) -> dict[str, np.ndarray]:
    """Per-camera frame times from a CSV with ``cam_id`` (or ``camera``) and ``frame_time`` columns
    (caliscope's ``timestamps.csv``), ordered by ``sync_index`` / ``frame`` when present."""
    import csv

    rows: dict[str, list[tuple[float, float]]] = {}
    with text_stream(path) as stream:
        reader = csv.DictReader(stream)
        fields = reader.fieldnames or []
        cam_key = "cam_id" if "cam_id" in fields else "camera"
        order_key = next((k for k in ("sync_index", "frame", "frame_index") if k in fields), None)
        if cam_key not in fields or "frame_time" not in fields:
            raise ValueError(f"{path}: expected cam_id (or camera) and frame_time columns, got {fields}")
        for k, row in enumerate(reader):
            cam = row[cam_key]
            if camera_names is not None and cam.isdigit() and int(cam) < len(camera_names):
                cam = camera_names[int(cam)]
            rows.setdefault(cam, []).append((float(row[order_key]) if order_key else k, float(row["frame_time"])))
    return {cam: np.array([t for _, t in sorted(v)]) for cam, v in rows.items()}
