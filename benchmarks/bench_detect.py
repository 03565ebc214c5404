"""Marker detection on one 720 x 1280 camera frame, on one core (target: <= 8.3 ms a frame, i.e.
real time at 120 fps). Frames are rendered: white Gaussian markers on a textured background.

``--decode`` also times decoding a temporary video plus detection, the work ``capture detect``
does per camera frame, on one thread. With PyAV installed (the ``video`` extra) the file is H.264
(libx264, High profile, CRF 18, B-frames: GoPro-like) written by ``capture.media.write_media``, and
it is decoded twice: by OpenCV (its FFmpeg backend reads H.264; the path ``VideoSource`` takes),
and by PyAV. Without PyAV, OpenCV writes ``--codec mp4v`` (MPEG-4 part 2, inter-frame) as a stand-in;
``--codec FFV1`` (lossless, used by the tests) decodes far more slowly."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from capture.detect import MarkerDetector
from capture.media import av_available, write_media
from capture.video import write_video

from _common import emit


def render_frames(count: int, markers: int, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """A textured background and ``count`` frames of ``markers`` moving Gaussian markers."""
    rng = np.random.default_rng(seed)
    height, width = 720, 1280
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    background = np.clip(60 + 35 * np.sin(xx / 40.0) * np.cos(yy / 30.0) + rng.normal(0, 6, (height, width)), 0, 255)
    start = rng.uniform([20, 20], [width - 20, height - 20], (markers, 2))
    velocity = rng.normal(0, 3, (markers, 2))
    frames = []
    for k in range(count):
        image = background.copy()
        for cx, cy in np.clip(start + k * velocity, 20, [width - 20, height - 20]):
            x0, y0 = int(cx) - 8, int(cy) - 8  # render each spot in its own window: fast and exact enough
            wx, wy = xx[y0:y0 + 17, x0:x0 + 17], yy[y0:y0 + 17, x0:x0 + 17]
            image[y0:y0 + 17, x0:x0 + 17] += 170 * np.exp(-((wx - cx) ** 2 + (wy - cy) ** 2) / 8.0)
        frames.append(np.clip(np.rint(image + rng.normal(0, 2, image.shape)), 0, 255).astype(np.uint8))
    return np.rint(background).astype(np.uint8), frames


def opencv_frames(path: Path):
    """Gray frames decoded by OpenCV's FFmpeg backend on one decoder thread."""
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
    if not capture.isOpened():
        raise SystemExit(f"OpenCV cannot open {path}")
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                return
            yield cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    finally:
        capture.release()


def pyav_frames(path: Path):
    """Gray frames decoded by PyAV on one decoder thread."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = 1
        for frame in container.decode(stream):
            yield frame.to_ndarray(format="gray")


def opencv_reads(path: Path) -> bool:
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    ok = capture.isOpened() and capture.read()[0]
    capture.release()
    return bool(ok)


def time_decoding(decode, path: Path, detector: MarkerDetector, repeats: int) -> dict:
    """Median and best ms per frame of decoding alone and of decoding + detection."""
    decode_only, with_detection, count = [], [], 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = sum(1 for _ in decode(path))
        decode_only.append((time.perf_counter() - start) / count)
        start = time.perf_counter()
        for frame in decode(path):
            detector.detect(frame)
        with_detection.append((time.perf_counter() - start) / count)
    return {"frames": count, "decode_ms_per_frame_median": 1000 * statistics.median(decode_only),
            "decode_ms_per_frame_best": 1000 * min(decode_only),
            "ms_per_frame_median": 1000 * statistics.median(with_detection),
            "ms_per_frame_best": 1000 * min(with_detection)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200, help="frames timed (default 200)")
    parser.add_argument("--markers", type=int, default=40, help="markers per frame (default 40)")
    parser.add_argument("--sigma", type=float, default=2.0)
    parser.add_argument("--decode", action="store_true", help="also time decoding + detection")
    parser.add_argument("--codec", default=None,
                        help="codec of the decoded file: h264 (default with PyAV), mp4v (default without), FFV1")
    parser.add_argument("--decode-frames", type=int, default=120, help="frames in the decoded file (default 120)")
    parser.add_argument("--crf", type=int, default=18,
                        help="H.264 quality (default 18; lower: more bits, slower decoding, e.g. 10 ~ 30 Mb/s)")
    parser.add_argument("--mbps", type=float, help="H.264 target bit rate in Mb/s instead of --crf (e.g. 30)")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the decoded file (default 3)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    background, frames = render_frames(16, args.markers)
    detector = MarkerDetector(sigma=args.sigma, background=background)
    for frame in frames[:4]:  # warm-up: buffers, caches
        detector.detect(frame)
    times, found = [], []
    for k in range(args.frames):
        frame = frames[k % len(frames)]
        start = time.perf_counter()
        blobs = detector.detect(frame)
        times.append(time.perf_counter() - start)
        found.append(len(blobs))
    emit("detect_markers", height=720, width=1280, markers=args.markers, sigma=args.sigma, frames=args.frames,
         cv2_threads=cv2.getNumThreads(), ms_per_frame_median=1000 * statistics.median(times),
         ms_per_frame_best=1000 * min(times), ms_per_frame_p95=1000 * float(np.percentile(times, 95)),
         markers_found_median=statistics.median(found), target_ms=1000 / 120)
    if args.decode:
        codec = args.codec or ("h264" if av_available() else "mp4v")
        _, clip = render_frames(args.decode_frames, args.markers)  # same scene and background
        with tempfile.TemporaryDirectory() as folder:
            if codec.lower() == "h264":
                path = write_media(Path(folder) / "cam.mp4", clip, 120.0, codec="libx264",
                                   options={"preset": "medium", "profile": "high",
                                            **({"b": f"{args.mbps}M"} if args.mbps else {"crf": str(args.crf)})})
                decoders = [("opencv", opencv_frames)] if opencv_reads(path) else []
                decoders.append(("pyav", pyav_frames))
                label = f"h264 (libx264 High, {f'{args.mbps:g} Mb/s' if args.mbps else f'CRF {args.crf}'})"
            else:
                suffix = ".mkv" if codec.upper() == "FFV1" else ".mp4"
                path = write_video(Path(folder) / f"cam{suffix}", clip, 120.0, codec=codec)
                decoders, label = [("opencv", opencv_frames)], codec
            megabits = path.stat().st_size * 8 / 1e6 / (len(clip) / 120.0)
            for name, decode in decoders:
                emit("decode_and_detect", height=720, width=1280, markers=args.markers, codec=label,
                     decoder=name, decoder_threads=1, bitrate_mbps_at_120fps=round(megabits, 1),
                     **time_decoding(decode, path, detector, args.repeats), target_ms=1000 / 120)

if __name__ == "__main__":
    main()
