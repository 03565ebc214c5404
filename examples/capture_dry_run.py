"""A capture session without hardware: drive a simulated sync dongle, ingest synchronized videos,
find the cameras' offsets from a flash, and detect the markers in every frame set.

The three "cameras" are rendered here (FFV1, lossless): a flash at a known sub-frame time per
camera, then a white marker moving across the view. Runs in seconds (fewer frames when CI is set).
"""

import os
import tempfile
from pathlib import Path

import numpy as np

from capture.detect import DetectionTable, MarkerDetector, median_background
from capture.offsets import offsets_from_flash
from capture.session import CameraSpec, Session, shift_tracks, split_offset
from capture.sync import GenlockDongle
from capture.video import write_video

FPS = 120.0


def render_camera(path: Path, flash_at: float, n_frames: int, lag: float, seed: int) -> Path:
    """A 1-frame flash starting at camera frame ``flash_at``; a marker crossing the view after it;
    the marker follows the same world clock in every camera (``lag`` frames behind camera 0)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    frames = []
    for k in range(n_frames):
        lit = max(0.0, min(k + 1, flash_at + 1) - max(k, flash_at))  # exposure overlap with the flash
        t = k - lag  # world time of this camera's frame k
        cx, cy = 20 + 3.0 * t, 60 + 25 * np.sin(t / 8)
        image = 40 + 150 * lit + 170 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0) * (t > 15)
        frames.append(np.clip(np.rint(image + rng.normal(0, 1.5, image.shape)), 0, 255).astype(np.uint8))
    return write_video(path, frames, FPS)


def main() -> None:
    quick = bool(os.environ.get("CI"))
    root = Path(tempfile.mkdtemp(prefix="capture_dry_run_"))
    n_frames = 40 if quick else 60

    # 1. the sync controller: the same commands a real dongle gets, logged with host timestamps
    with GenlockDongle("genlock://") as dongle:
        dongle.record(n_frames / FPS, warmup=0.0)
    print(f"dongle firmware {dongle.log[0].reply}: sent {[r.command for r in dongle.log]}")

    # 2. the cameras' videos, each started a little off the genlock edge
    lags = {"cam0": 0.0, "cam1": 2.4, "cam2": -1.7}
    cameras = [CameraSpec(name, [render_camera(root / f"{name}.mkv", 5 + lag, n_frames, lag, seed)])
               for seed, (name, lag) in enumerate(lags.items())]
    session = Session(root, cameras, fps=FPS, name="dry_run")
    session.save_sync_log(dongle.log)

    # 3. offsets from the flash, written into the manifest as integer offset + sub-frame
    offsets = offsets_from_flash(session, stop=15)
    for spec in session.cameras:
        spec.offset, spec.subframe = split_offset(offsets[spec.name])
        print(f"{spec.name}: offset {offsets[spec.name]:+.3f} frames (true {lags[spec.name]:+.3f})")
    session.save()
    session = Session.load(root)  # the manifest round trip a lab would do
    counts = session.check_frame_counts()
    print("frame counts vs the sync log:", {n: c.as_dict() for n, c in counts.items()})

    # 4. marker detection in every synchronized frame set
    detectors = {name: MarkerDetector(background=median_background(f for _, f in source.frames(0, None, 4)))
                 for name, source in session.sources.items()}
    table = DetectionTable(session.names)
    for index, images in session.frame_sets():
        for name, image in images.items():
            table.add(name, index, detectors[name].detect(image))
    path = table.save_csv(root / "detections.csv")
    print(f"{len(table)} detections over {len(session)} frame sets: {table.counts()}; wrote {path}")

    # 5. sub-frame alignment: every camera sees the same scene, so once each camera's track is
    #    resampled by its sub-frame delay, the tracks agree (one marker per frame here)
    frames = [i for i in table.frames if all(len(table.points(i, n)) == 1 for n in session.names)]
    tracks = {n: shift_tracks(np.stack([table.points(i, n) for i in frames]), session.camera(n).subframe)
              for n in session.names}
    for name in session.names[1:]:
        gap = np.linalg.norm(tracks[name] - tracks["cam0"], axis=-1)
        print(f"{name} vs cam0 after sub-frame alignment: median {np.nanmedian(gap):.3f} px, "
              f"max {np.nanmax(gap):.3f} px")
    session.close()


if __name__ == "__main__":
    main()
