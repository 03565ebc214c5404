"""``torch-gpdm capture sync`` (dry run with the simulated dongle) and ``capture detect``."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from capture.sync import CommandLog
from capture.video import write_video
from torch_gpdm.app.cli.main import main

needs_pty = pytest.mark.skipif(not hasattr(os, "openpty"), reason="the dry run's pseudo-terminal needs POSIX")


@needs_pty
def test_sync_dry_run_records_and_logs_into_the_session(tmp_path, capsys):
    report_path = tmp_path / "sync.json"
    code = main(["capture", "sync", "--port", "/dev/ttyUSB_NOT_USED", "--dry-run", "--seconds", "0.2",
                 "--warmup", "0", "--power-off", "--session", str(tmp_path), "--report", str(report_path)])
    assert code == 0
    assert "simulated dongle" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    sent = [c["command"] for c in report["commands"]]
    assert sent[0] == "/" and sent[1].startswith("TM") and sent[2:] == ["@", "SY1", "SY0", "PW0"]
    assert report["firmware"] == "2015042600"
    assert report["simulated_device"]["received"] == sent  # the device got every logged command
    assert report["simulated_device"]["powered"] is False
    (recording,) = report["recordings"]
    assert 0.19 <= recording["seconds"] < 5.0  # the host clock saw the wait between SY1 and SY0
    log = CommandLog.load(tmp_path / "sync_log.json")
    assert [r.command for r in log] == sent


def test_sync_needs_a_port_and_names_a_missing_one(tmp_path, capsys):
    assert main(["capture", "sync", "--seconds", "0"]) == 2
    assert "--port is required" in capsys.readouterr().err
    assert main(["capture", "sync", "--port", str(tmp_path / "ttyACM9"), "--seconds", "0"]) == 2
    assert "ttyACM9 does not exist" in capsys.readouterr().err
    assert not (tmp_path / "sync_log.json").exists()


def test_sync_reports_a_dongle_that_does_not_answer(tmp_path, capsys):
    code = main(["capture", "sync", "--port", "genlock://?mute=1", "--timeout", "0.2", "--action", "version",
                 "--log", str(tmp_path / "log.json")])
    assert code == 2
    assert "no reply to '/'" in capsys.readouterr().err
    # the failed exchange is still logged
    assert [(r.command, r.error) for r in CommandLog.load(tmp_path / "log.json")] == [("/", "no reply")]


def marker_session(root, n_frames=12, size=(96, 128)):
    """Two cameras of one moving Gaussian marker each (known centres) on a flat background."""
    yy, xx = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    rng = np.random.default_rng(0)
    truth = {}
    cameras = []
    for c, name in enumerate(["left", "right"]):
        centres = np.column_stack([20.3 + 6.1 * np.arange(n_frames), 30.7 + 2.2 * np.arange(n_frames) + 15 * c])
        frames = [np.clip(np.rint(35 + 170 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0)
                                  + rng.normal(0, 1.5, size)), 0, 255).astype(np.uint8) for cx, cy in centres]
        write_video(root / f"{name}.mkv", frames, 120.0)
        truth[name] = centres
        cameras.append(f'[[cameras]]\nname = "{name}"\nfiles = ["{name}.mkv"]\n')
    (root / "session.toml").write_text('name = "markers"\nfps = 120.0\n\n' + "\n".join(cameras))
    return truth


def test_detect_writes_a_table_matching_the_rendered_markers_and_a_report(tmp_path, capsys):
    truth = marker_session(tmp_path)
    code = main(["capture", "detect", str(tmp_path), "--progress", "--background-frames", "12", "--timing"])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    with open(tmp_path / "detections.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 24  # one marker per camera and frame: the moving marker leaves the median background
    for row in rows:
        x, y = truth[row["camera"]][int(row["frame"])]
        assert abs(float(row["x"]) - x) < 0.15 and abs(float(row["y"]) - y) < 0.15
    report = json.loads((tmp_path / "detections.report.json").read_text())
    assert report["detections"] == {"left": 12, "right": 12}
    assert report["frames"]["processed"] == 12 and report["merged"] == 0
    assert report["ms_per_camera_frame"] > 0
    assert report["timing"]["left"]["dropped"] == 0 and report["timing"]["right"]["frames"] == 12


def test_detect_range_cameras_and_errors(tmp_path, capsys):
    marker_session(tmp_path)
    out = tmp_path / "some.csv"
    assert main(["capture", "detect", str(tmp_path), "--frames", "2:8", "--every", "2", "--cameras", "right",
                 "--out", str(out)]) == 0
    report = json.loads((tmp_path / "some.report.json").read_text())
    assert report["detections"] == {"right": 3} and report["frames"]["processed"] == 3
    assert main(["capture", "detect", str(tmp_path), "--cameras", "middle"]) == 2
    assert "no camera 'middle'" in capsys.readouterr().err
    # a truncated video: a clear error naming the file, and no table written
    video = tmp_path / "left.mkv"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    (tmp_path / "detections.csv").unlink(missing_ok=True)
    assert main(["capture", "detect", str(tmp_path)]) == 2
    assert "left.mkv" in capsys.readouterr().err
    assert not (tmp_path / "detections.csv").exists()
    assert main(["capture", "detect", str(tmp_path / "nowhere")]) == 2


def test_capture_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit):
        main(["capture", "--help"])
    text = capsys.readouterr().out
    assert "sync" in text and "detect" in text


def test_offsets_from_a_flash_are_written_into_the_manifest(tmp_path, capsys):
    from capture.session import Session

    rng = np.random.default_rng(2)
    lags = {"a": 0.0, "b": 3.25, "c": -1.5}  # known: where each camera sees the flash
    lines = ['name = "flash"', "fps = 120.0"]
    for name, lag in lags.items():
        frames = []
        for k in range(30):
            lit = max(0.0, min(k + 1, 11 + lag) - max(k, 10 + lag))  # a one-frame flash at frame 10 + lag
            frames.append(np.clip(np.rint(30 + 150 * lit + rng.normal(0, 2, (48, 64))), 0, 255).astype(np.uint8))
        write_video(tmp_path / f"{name}.mkv", frames, 120.0)
        lines += ["", "[[cameras]]", f'name = "{name}"', f'files = ["{name}.mkv"]']
    (tmp_path / "session.toml").write_text("\n".join(lines) + "\n")
    assert main(["capture", "offsets", str(tmp_path), "--write", "--report", str(tmp_path / "off.json")]) == 0
    assert "wrote" in capsys.readouterr().out
    session = Session.load(tmp_path)
    placed = {c.name: c.offset + c.subframe for c in session.cameras}
    for name, lag in lags.items():
        assert placed[name] == pytest.approx(lag, abs=0.02)
    assert [c.offset for c in session.cameras] == [0, 3, -2]  # -1.5 = -2 frames + 0.5
    report = json.loads((tmp_path / "off.json").read_text())
    assert report["offsets"]["b"]["offset"] == 3
    assert main(["capture", "offsets", str(tmp_path), "--method", "audio", "--audio", "a"]) == 2
    assert "CAMERA=FILE" in capsys.readouterr().err
