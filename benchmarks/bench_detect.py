"""Marker detection on one 720 x 1280 camera frame, on one core (target: <= 8.3 ms a frame, i.e.
real time at 120 fps). Frames are rendered: white Gaussian markers on a textured background.

A second line (``--decode``) times decoding from a temporary file plus detection, the work
``capture detect`` does per camera frame. This OpenCV build has no H.264 encoder to make a
GoPro-like file, so ``--codec mp4v`` (MPEG-4 part 2, inter-frame, the default) stands in for it;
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
from _common import emit

from capture.detect import MarkerDetector
from capture.video import VideoSource, write_video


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200, help="frames timed (default 200)")
    parser.add_argument("--markers", type=int, default=40, help="markers per frame (default 40)")
    parser.add_argument("--sigma", type=float, default=2.0)
    parser.add_argument("--decode", action="store_true", help="also time decoding + detection")
    parser.add_argument("--codec", default="mp4v", help="codec of the decoded file (default mp4v)")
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
        with tempfile.TemporaryDirectory() as folder:
            suffix = ".mkv" if args.codec.upper() == "FFV1" else ".mp4"
            path = write_video(Path(folder) / f"cam{suffix}", frames * 4, 120.0, codec=args.codec)
            with VideoSource(path) as source:
                times = []
                for _ in range(max(1, args.frames // len(source))):
                    start = time.perf_counter()
                    for _, frame in source.frames():
                        detector.detect(frame)
                    times.append((time.perf_counter() - start) / len(source))
        emit("decode_and_detect", height=720, width=1280, markers=args.markers, codec=args.codec,
             frames=len(frames) * 4, ms_per_frame_median=1000 * statistics.median(times),
             ms_per_frame_best=1000 * min(times), target_ms=1000 / 120)


if __name__ == "__main__":
    main()
