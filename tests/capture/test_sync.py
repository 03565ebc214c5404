"""The Genlock Dongle driver against the simulated dongle, on both transports.

Known values come from the protocol as the issue states it (57600 8N1, newline-terminated ASCII,
``TM`` + six hex bytes year-2000 .. second), never from the driver's own encoder.
"""

from __future__ import annotations

import datetime as dt
import os
import sys
import time

import pytest
import serial

from capture.errors import NoReplyError, PortDisconnectedError, PortNotFoundError, SyncError
from capture.simulated import FIRMWARE_VERSION, PtyGenlock, SimulatedGenlock
from capture.sync import BAUDRATE, CommandLog, GenlockDongle, clock_command, parse_clock_command

needs_pty = pytest.mark.skipif(not hasattr(os, "openpty") or sys.platform == "win32",
                               reason="pseudo-terminals need a POSIX system")


def test_clock_command_matches_the_hand_encoded_protocol():
    # 2014-08-10 11:45:03 -> bytes 14, 8, 10, 11, 45, 3 -> 0e 08 0a 0b 2d 03 (encoded by hand)
    assert clock_command(dt.datetime(2014, 8, 10, 11, 45, 3)).upper() == "TM0E080A0B2D03"
    assert parse_clock_command("TM0e080a0b2d03") == dt.datetime(2014, 8, 10, 11, 45, 3)
    with pytest.raises(ValueError, match="2000-2255"):
        clock_command(dt.datetime(1999, 1, 1))
    with pytest.raises(ValueError, match="six hex bytes"):
        parse_clock_command("TM0e08")


def test_simulated_device_parses_the_serial_line_like_the_firmware():
    device = SimulatedGenlock()
    # no acknowledgement outside debug mode: the commands are silent except '/' and '@' (echo)
    assert device.feed(b"SY1\n") == b""
    assert device.recording
    assert device.feed(b"S Y 0\r\n") == b""  # spaces are skipped, \r\n ends a line
    assert not device.recording
    assert device.feed(b"/\n") == (FIRMWARE_VERSION + "\r\n").encode()
    assert device.feed(b"TM0e080a0b2d03\n") == b""
    assert device.clock == dt.datetime(2014, 8, 10, 11, 45, 3)
    device.feed(b"&\n")  # debug mode on: commands are now acknowledged
    assert b"shutter 1" in device.feed(b"SY1\n")
    assert device.commands == ["SY1", "SY0", "/", "TM0e080a0b2d03", "&", "SY1"]


def test_driver_over_url_records_and_logs_every_command_with_a_host_time():
    before = time.time()
    with GenlockDongle("genlock://", timeout=0.5) as dongle:
        assert dongle.serial.baudrate == BAUDRATE
        assert (dongle.serial.bytesize, dongle.serial.parity, dongle.serial.stopbits) == (8, "N", 1)
        slept = []
        log = dongle.record(0.25, warmup=1.5, power_off=True, sleep=slept.append)
        device = dongle.serial.device
    assert slept == [1.5, 0.25]
    sent = [record.command for record in log]
    assert sent[0] == "/" and sent[2:] == ["@", "SY1", "SY0", "PW0"]
    assert parse_clock_command(sent[1])  # a valid clock command
    assert device.commands == sent  # the device received exactly what was logged
    assert not device.powered and not device.recording and len(device.recordings) == 1
    assert log[0].reply == FIRMWARE_VERSION
    times = [record.host_time for record in log]
    assert before <= times[0] and times == sorted(times) and times[-1] <= time.time()
    assert all(dt.datetime.fromisoformat(r.host_time_iso).timestamp() == pytest.approx(r.host_time, abs=1e-3)
               for r in log)
    (start, stop), = log.recordings()
    assert start == log[3].host_time and stop == log[4].host_time


def test_command_log_round_trips_through_json(tmp_path):
    with GenlockDongle("genlock://") as dongle:
        dongle.version()
        dongle.start_recording()
        dongle.stop_recording()
    path = dongle.log.save(tmp_path / "sync_log.json")
    again = CommandLog.load(path)
    assert again.as_dicts() == dongle.log.as_dicts()
    assert again.recordings() == dongle.log.recordings()
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a sync command log"):
        CommandLog.load(tmp_path / "bad.json")


def test_missing_port_is_named():
    with pytest.raises(PortNotFoundError, match="/dev/ttyDOES_NOT_EXIST"):
        GenlockDongle("/dev/ttyDOES_NOT_EXIST").open()


def test_no_reply_to_version_query_is_reported():
    with GenlockDongle("genlock://?mute=1", timeout=0.2) as dongle:
        start = time.monotonic()
        with pytest.raises(NoReplyError, match="no reply to '/'"):
            dongle.version()
        assert time.monotonic() - start >= 0.2  # it waited the whole timeout
        assert dongle.log[-1].error == "no reply"


def test_send_needs_an_open_port_and_a_printable_command():
    dongle = GenlockDongle("genlock://")
    with pytest.raises(SyncError, match="not open"):
        dongle.start_recording()
    with dongle, pytest.raises(ValueError, match="printable ASCII"):
        dongle.send("SY1\nPW0")
    with pytest.raises(ValueError, match="timeouts"):
        GenlockDongle("genlock://", timeout=0)


def test_port_unplugged_mid_session_over_url():
    with GenlockDongle("genlock://") as dongle:
        dongle.start_recording()
        dongle.serial.device_unplugged = True
        with pytest.raises(PortDisconnectedError, match="stopped working while sending 'SY0'"):
            dongle.stop_recording()
        assert dongle.log[-1].error is not None


@needs_pty
def test_driver_over_a_pseudo_terminal_like_hardware():
    with PtyGenlock() as simulated:
        assert simulated.port.startswith("/dev/")
        with GenlockDongle(simulated.port, timeout=1.0) as dongle:
            assert dongle.version() == FIRMWARE_VERSION
            dongle.power_on()
            dongle.start_recording()
            deadline = time.monotonic() + 2.0
            while not simulated.device.recording and time.monotonic() < deadline:
                time.sleep(0.01)
            assert simulated.device.powered and simulated.device.recording
            assert simulated.device.commands == ["/", "@", "SY1"]


@needs_pty
def test_pseudo_terminal_vanishing_mid_session_is_reported():
    with PtyGenlock() as simulated:
        dongle = GenlockDongle(simulated.port, timeout=0.3).open()
        dongle.start_recording()
        simulated.unplug()
        with pytest.raises(PortDisconnectedError, match=simulated.port):
            # the first write after the unplug may still land in the kernel's buffer
            for _ in range(3):
                dongle.stop_recording()
                time.sleep(0.05)
        with pytest.raises(PortDisconnectedError):
            dongle.version()
        dongle.close()


@needs_pty
def test_mute_device_behind_a_pseudo_terminal():
    with PtyGenlock(SimulatedGenlock(mute=True)) as simulated, \
            GenlockDongle(simulated.port, timeout=0.2) as dongle, \
            pytest.raises(NoReplyError, match=simulated.port):
        dongle.version()


def test_unknown_url_scheme_is_a_clear_error():
    with pytest.raises((PortNotFoundError, SyncError), match="nosuch://"):
        GenlockDongle("nosuch://x").open()
    with pytest.raises(SyncError, match="unknown genlock"):
        GenlockDongle("genlock://?speed=9").open()
    assert issubclass(serial.SerialException, OSError)  # why SyncError derives from OSError too


def test_simulated_dongle_understands_only_57600_8n1_over_url():
    port = serial.serial_for_url("genlock://", baudrate=9600, timeout=0.2)
    port.write(b"/\n")
    assert port.readline() == b""  # garbage at the wrong baud rate: no reply
    assert port.device.garbled == 2 and port.device.commands == []
    port.close()
    port = serial.serial_for_url("genlock://", baudrate=57600, parity=serial.PARITY_EVEN, timeout=0.2)
    port.write(b"/\n")
    assert port.readline() == b""
    port.close()
    port = serial.serial_for_url("genlock://", baudrate=57600, timeout=0.2)
    port.write(b"/\n")
    assert port.readline() == (FIRMWARE_VERSION + "\r\n").encode()
    port.close()


@needs_pty
def test_simulated_dongle_understands_only_57600_8n1_over_a_pty():
    with PtyGenlock() as simulated:
        port = serial.Serial(simulated.port, baudrate=19200, timeout=0.3)
        port.write(b"/\n")
        assert port.readline() == b""
        port.close()
        assert simulated.device.garbled == 2
        port = serial.Serial(simulated.port, baudrate=57600, timeout=1.0)
        port.write(b"/\n")
        assert port.readline() == (FIRMWARE_VERSION + "\r\n").encode()
        port.close()
