"""``torch-gpdm capture``: drive the sync dongle and detect markers in a recording session.

* ``capture sync --port PORT``: check the Genlock Dongle (``/``), set the cameras' clock, power
  them on, record for ``--seconds``, stop; every command is logged with a host timestamp into the
  session (``--session DIR`` writes ``DIR/sync_log.json``). ``--dry-run`` runs the same sequence
  against a simulated dongle behind a pseudo-terminal instead of ``PORT``.
* ``capture offsets SESSION``: the cameras' offsets from a flash (or ``--method audio``: from the
  videos' own audio tracks, read with PyAV, or from ``--audio CAMERA=FILE.wav``), written into the
  manifest with ``--write`` as integer ``offset`` + ``subframe``.
* ``capture detect SESSION``: threshold + LoG marker detection in every frame set, written as a
  detection table (CSV) with a JSON report.

``capture calibrate`` and ``capture triangulate`` come from :mod:`.capture_rig`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from . import capture_rig
from .arguments import duration, frame_range, nonnegative_int, positive_float, positive_int
from .outputs import Output, check_outputs, not_binary_output

log = logging.getLogger("torch_gpdm.capture")

ACTIONS = ("record", "version", "power-on", "power-off", "start", "stop", "set-clock")


def _error(args, error: Exception) -> int:
    print(f"torch-gpdm capture {args.capture_command}: error: {error}", file=sys.stderr)
    return 2


def _simulated_port(stack):
    """A simulated dongle for ``--dry-run``: a pseudo-terminal where there are some, else a URL."""
    from capture.simulated import PtyGenlock

    if hasattr(os, "openpty"):
        simulated = stack.enter_context(PtyGenlock())
        return simulated.port, simulated.device
    return "genlock://", None


def _run_action(dongle, args) -> None:
    if args.action == "record":
        dongle.record(args.seconds, warmup=args.warmup, set_clock=not args.no_clock, power_off=args.power_off)
        return
    if args.action == "version":
        dongle.version()
        return
    {"power-on": dongle.power_on, "power-off": dongle.power_off, "start": dongle.start_recording,
     "stop": dongle.stop_recording, "set-clock": dongle.set_clock}[args.action]()


def cmd_sync(args) -> int:
    import contextlib

    from capture.errors import CaptureError
    from capture.files import write_json
    from capture.sync import SYNC_LOG_NAME, GenlockDongle

    if args.port is None and not args.dry_run:
        return _error(args, ValueError("--port is required (or --dry-run for a simulated dongle)"))
    if args.seconds < 0 or args.warmup < 0:
        return _error(args, ValueError(f"--seconds and --warmup must be >= 0, got {args.seconds}, {args.warmup}"))
    device = None
    try:
        with contextlib.ExitStack() as stack:
            port = args.port
            if args.dry_run:
                port, device = _simulated_port(stack)
                log.info("dry run: simulated Genlock Dongle on %s instead of %s", port, args.port)
            dongle = stack.enter_context(GenlockDongle(port, timeout=args.timeout))
            try:
                _run_action(dongle, args)
            finally:  # the log is kept even when the port failed part way
                commands = dongle.log
                log_path = None
                if args.session is not None:
                    folder = args.session.parent if args.session.is_file() else args.session  # a manifest
                    log_path = commands.save(folder / SYNC_LOG_NAME)
                elif args.log is not None:
                    log_path = commands.save(args.log)
            if device is None and args.dry_run:
                device = dongle.serial.device
    except CaptureError as error:
        return _error(args, error)
    version = next((r.reply for r in commands if r.command == "/" and r.reply), None)
    report = {"port": args.port, "dry_run": args.dry_run, "simulated_port": port if args.dry_run else None,
              "action": args.action, "firmware": version, "commands": commands.as_dicts(),
              "recordings": [{"start": a, "stop": b, "seconds": None if b is None else b - a}
                             for a, b in commands.recordings()],
              "log": None if log_path is None else str(log_path)}
    if device is not None:
        report["simulated_device"] = {"powered": device.powered, "recording": device.recording,
                                      "received": device.commands}
    if args.report is not None:
        write_json(args.report, report)
    where = f"simulated dongle ({port})" if args.dry_run else port
    print(f"sync {args.action}: sent {len(commands)} command(s) to {where}"
          + (f", firmware {version}" if version else "") + (f"; wrote {log_path}" if log_path else ""))
    return 0




def _background(source, count: int):
    """Median of ``count`` frames spread over the whole recording (bounded memory)."""
    import numpy as np

    from capture.detect import median_background

    indices = np.unique(np.linspace(0, len(source) - 1, min(count, len(source))).round().astype(int))
    return median_background(source.read(int(k)) for k in indices)


def cmd_detect(args) -> int:
    from capture.detect import DetectionTable, MarkerDetector
    from capture.errors import CaptureError
    from capture.files import write_json
    from capture.session import Session

    if args.every < 1 or args.background_frames < 1:
        return _error(args, ValueError(f"--every and --background-frames must be >= 1, got {args.every}, "
                                       f"{args.background_frames}"))
    start_time = time.perf_counter()
    try:
        session = Session.load(args.session)
        out = args.out if args.out is not None else session.root / "detections.csv"
        report_path = args.report if args.report is not None else out.with_name(out.stem + ".report.json")
        check_outputs([Output("--out", out, owned=not_binary_output, kind="a text file"),
                       Output("--report", report_path, owned=not_binary_output, kind="a text file")],
                      session.input_files())
        try:
            names = args.cameras or session.names
            for name in names:
                session.camera(name)  # a KeyError naming the cameras there are
            span = session.frame_range
            first, last = args.frames if args.frames is not None else (None, None)
            first = span.start if first is None else max(first, span.start)
            last = span.stop if last is None else min(last, span.stop)
            if last <= first:
                raise ValueError(f"session {session.name}: no frames in {first}..{last - 1} "
                                 f"(the session spans {span.start}..{span.stop - 1})")
            detectors = {}
            for name in names:
                background = _background(session.sources[name], args.background_frames) \
                    if args.background == "median" else None
                detectors[name] = MarkerDetector(sigma=args.sigma, min_area=args.min_area, max_area=args.max_area,
                                                 background=background)
            table = DetectionTable(list(names))
            iterator = session.frame_sets(first, last, args.every, cameras=names)
            if args.progress:
                from tqdm.auto import tqdm

                iterator = tqdm(iterator, total=len(range(first, last, args.every)), desc="detecting",
                                unit="frame set")
            frames = merged = 0
            detect_seconds = 0.0
            for index, images in iterator:
                for name, image in images.items():
                    tick = time.perf_counter()
                    blobs = detectors[name].detect(image)
                    detect_seconds += time.perf_counter() - tick
                    merged += int(blobs.merged.sum())
                    table.add(name, index, blobs)
                frames += 1
            frame_counts = None
            if session.sync_log_path is not None:
                frame_counts = {n: c.as_dict() for n, c in session.check_frame_counts().items()}
            timing = {n: t.as_dict() for n, t in session.timing(progress=args.progress).items()
                      if n in names} if args.timing else None
        finally:
            session.close()
    except (CaptureError, KeyError, ValueError) as error:
        return _error(args, error)
    table.save_csv(out)
    counts = table.counts()
    report = {"session": str(args.session), "output": str(out), "cameras": list(names),
              "frames": {"first": first, "stop": last, "step": args.every, "processed": frames},
              "detections": counts, "per_frame": {n: counts[n] / max(frames, 1) for n in names},
              "merged": merged, "detector": {"sigma": args.sigma, "min_area": args.min_area,
                                             "max_area": args.max_area, "background": args.background},
              "ms_per_camera_frame": 1000 * detect_seconds / max(frames * len(names), 1),
              "seconds": time.perf_counter() - start_time}
    if frame_counts is not None:
        report["frame_counts"] = frame_counts
    if timing is not None:
        report["timing"] = timing
    write_json(report_path, report)
    print(f"detected {len(table)} markers in {frames} frame sets x {len(names)} cameras "
          f"({', '.join(f'{n}: {counts[n] / max(frames, 1):.1f}/frame' for n in names)}); "
          f"wrote {out} and {report_path}")
    return 0


def _audio_files(items):
    out = {}
    for item in items or []:
        camera, sep, path = item.partition("=")
        if not sep or not camera or not path:
            raise argparse.ArgumentTypeError(f"--audio takes CAMERA=FILE.wav, got {item!r}")
        out[camera] = Path(path)
    return out


def _manifest_to_write(session) -> Path:
    """Where ``offsets --write`` puts the offsets: the manifest the session came from, in its own
    format (TOML or JSON); a folder of videos without one gets ``session.toml``."""
    return session.manifest_path if session.manifest_path is not None else session.root / "session.toml"


def cmd_offsets(args) -> int:
    from capture.errors import CaptureError
    from capture.files import write_json
    from capture.offsets import offsets_from_audio, offsets_from_flash
    from capture.session import Session, split_offset

    try:
        audio = _audio_files(args.audio)
        session = Session.load(args.session)
        manifest = _manifest_to_write(session) if args.write else None
        inputs = [f for f in session.input_files() if manifest is None or f != manifest] + list(audio.values())
        check_outputs([Output("--report", args.report, owned=not_binary_output, kind="a text file")]
                      + ([Output("--write", manifest)] if manifest is not None else []), inputs)
        try:
            if args.method == "audio":
                offsets = offsets_from_audio(session, reference=args.reference, audio=audio or None,
                                             max_lag=args.max_lag, seconds=args.audio_seconds,
                                             progress=args.progress)
            else:
                start, stop = args.flash if args.flash is not None else (None, None)
                offsets = offsets_from_flash(session, start=start or 0, stop=stop, reference=args.reference,
                                             progress=args.progress)
        finally:
            session.close()
    except (CaptureError, argparse.ArgumentTypeError, ValueError) as error:
        return _error(args, error)
    split = {name: split_offset(value) for name, value in offsets.items()}
    if manifest is not None:
        for spec in session.cameras:
            spec.offset, spec.subframe = split[spec.name]
        manifest = session.save(manifest)
    report = {"session": str(args.session), "method": args.method, "reference": args.reference or session.names[0],
              "offsets": {n: {"frames": v, "offset": split[n][0], "subframe": split[n][1]} for n, v in offsets.items()},
              "manifest": None if manifest is None else str(manifest)}
    if args.report is not None:
        write_json(args.report, report)
    print(f"offsets ({args.method}): " + ", ".join(f"{n} {v:+.3f}" for n, v in offsets.items()) + " frames"
          + (f"; wrote {manifest}" if manifest else " (--write puts them into the manifest)"))
    return 0


def register(commands) -> None:
    """Add the ``capture`` command and its subcommands to the top-level sub-parsers."""
    capture = commands.add_parser("capture", help="synchronized multi-camera capture: sync, detect, "
                                                  "calibrate, triangulate")
    sub = capture.add_subparsers(dest="capture_command", required=True)

    sync = sub.add_parser("sync", help="drive the Genlock Dongle (57600 8N1): record, power, clock")
    sync.add_argument("--port", help="serial port of the dongle (/dev/ttyUSB0, COM3) or a pyserial URL")
    sync.add_argument("--dry-run", action="store_true",
                      help="run against a simulated dongle (pseudo-terminal) instead of PORT")
    sync.add_argument("--action", choices=ACTIONS, default="record",
                      help="what to do (default record: version, clock, power on, warm-up, SY1, wait, SY0)")
    sync.add_argument("--seconds", type=duration, default=10.0, help="recording length (default 10 s)")
    sync.add_argument("--warmup", type=duration, default=3.0, help="wait after power-on (default 3 s)")
    sync.add_argument("--no-clock", action="store_true", help="do not set the cameras' clock")
    sync.add_argument("--power-off", action="store_true", help="power the cameras off at the end")
    sync.add_argument("--timeout", type=positive_float, default=1.0, help="seconds to wait for the reply to '/'")
    sync.add_argument("--session", type=Path, help="session folder: write the command log there (sync_log.json)")
    sync.add_argument("--log", type=Path, help="command log JSON to write (without --session)")
    sync.add_argument("--report", type=Path, help="JSON report to write")
    sync.set_defaults(run=cmd_sync)

    offsets = sub.add_parser("offsets", help="camera offsets from a flash seen by all cameras, or from audio")
    offsets.add_argument("session", type=Path, help="session folder or manifest")
    offsets.add_argument("--method", choices=("flash", "audio"), default="flash", help="default flash")
    offsets.add_argument("--flash", type=frame_range, help="camera frames START:STOP to look for the flash in")
    offsets.add_argument("--audio", nargs="+", metavar="CAMERA=FILE",
                         help="audio per camera (WAV); default the videos' own tracks (PyAV: "
                              "pip install 'torch-gpdm[video]'; or an ffmpeg executable)")
    offsets.add_argument("--max-lag", type=positive_float, default=10.0, help="largest audio delay searched, s")
    offsets.add_argument("--audio-seconds", type=positive_float, metavar="S",
                         help="use only the first S seconds of each camera's audio (default: all)")
    offsets.add_argument("--reference", help="camera whose offset is 0 (default: the first)")
    offsets.add_argument("--write", action="store_true", help="write offset and subframe into the manifest")
    offsets.add_argument("--report", type=Path, help="JSON report to write")
    offsets.add_argument("--progress", action="store_true", help="show a progress bar")
    offsets.set_defaults(run=cmd_offsets)

    detect = sub.add_parser("detect", help="white-marker detection (threshold + LoG) in every frame set")
    detect.add_argument("session", type=Path, help="session folder or manifest")
    detect.add_argument("--out", type=Path, help="detection table CSV (default SESSION/detections.csv)")
    detect.add_argument("--report", type=Path, help="JSON report (default beside --out)")
    detect.add_argument("--sigma", type=positive_float, default=2.0, help="LoG scale, about the marker radius (px)")
    detect.add_argument("--min-area", type=nonnegative_int, default=3, help="drop blobs with fewer pixels (default 3)")
    detect.add_argument("--max-area", type=positive_int, help="drop blobs with more pixels (glare)")
    detect.add_argument("--background", choices=("median", "none"), default="median",
                        help="subtract the LoG of a per-camera median background (default) or nothing")
    detect.add_argument("--background-frames", type=positive_int, default=25,
                        help="frames spread over the video for the median background (default 25)")
    detect.add_argument("--frames", type=frame_range, help="session frame range START:STOP")
    detect.add_argument("--every", type=positive_int, default=1, help="every n-th frame set (default 1)")
    detect.add_argument("--cameras", nargs="+", help="only these cameras")
    detect.add_argument("--timing", action="store_true",
                        help="also report dropped / duplicated frames from the videos' timestamps")
    detect.add_argument("--progress", action="store_true", help="show a progress bar")
    detect.set_defaults(run=cmd_detect)

    capture_rig.add_subcommands(sub)
