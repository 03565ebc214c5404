"""The sync controller: drive an Orangkucing Labs Genlock Dongle over its serial line.

The dongle (MewPro Genlock Dongle firmware) listens at 57600 baud, 8N1, to ASCII commands that end
in a newline and relays them to one MewPro board per camera:

==========  ===========================================================
``@``       power the cameras on
``SY1``     start recording (all cameras on the same genlock edge)
``SY0``     stop recording
``PW0``     power the cameras off
``/``       firmware version (the one command that always answers)
``TM<hex>`` set the cameras' clock: six two-digit hex bytes, year-2000, month, day,
            hour, minute, second (``TM0e080a0b2d03`` is 2014-08-10 11:45:03)
==========  ===========================================================

Outside its debug mode (``&``) the dongle sends no acknowledgements, so the driver is
write-mostly with timeouts: every command is written, flushed and logged with a host timestamp
(``CommandLog``, saved into the recording session), and only ``/`` waits for a reply. A missing
port, a port that vanishes mid-session and a dongle that does not answer ``/`` raise
``PortNotFoundError``, ``PortDisconnectedError`` and ``NoReplyError``.

``port`` may be a device (``/dev/ttyUSB0``, ``COM3``) or any pyserial URL; ``genlock://`` is a
simulated dongle in this process (see ``capture.simulated``).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import serial

try:  # pyserial's POSIX backend lets termios.error (not an OSError) escape from tcflush
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - Windows
    class _TermiosError(Exception):
        pass

from .errors import NoReplyError, PortDisconnectedError, PortNotFoundError, SyncError
from .files import read_text, write_json

log = logging.getLogger(__name__)

#: what a serial operation raises when the port has gone away under it
_PORT_FAILURES = (serial.SerialException, OSError, _TermiosError)

# ``serial_for_url("genlock://")`` finds ``capture.protocol_genlock``.
if "capture" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("capture")

BAUDRATE = 57600
COMMANDS = {"@": "power on", "SY1": "start recording", "SY0": "stop recording", "PW0": "power off",
            "/": "firmware version", "TM": "set clock"}


def clock_command(when: _dt.datetime) -> str:
    """``TM`` + six hex bytes (year - 2000, month, day, hour, minute, second) for ``when``."""
    if not 2000 <= when.year <= 2255:
        raise ValueError(f"the dongle's clock holds years 2000-2255, got {when.year}")
    fields = (when.year - 2000, when.month, when.day, when.hour, when.minute, when.second)
    return "TM" + "".join(f"{v:02X}" for v in fields)


def parse_clock_command(command: str) -> _dt.datetime:
    """Inverse of ``clock_command``."""
    digits = command[2:]
    if not command.startswith("TM") or len(digits) != 12:
        raise ValueError(f"not a TM command with six hex bytes: {command!r}")
    year, month, day, hour, minute, second = (int(digits[i:i + 2], 16) for i in range(0, 12, 2))
    return _dt.datetime(2000 + year, month, day, hour, minute, second)


@dataclass
class CommandRecord:
    """One command sent to the dongle: host wall-clock time (Unix seconds and ISO 8601, taken
    just before writing), a monotonic time, the port, and the reply if one was read."""

    command: str
    host_time: float
    host_time_iso: str
    monotonic: float
    port: str
    reply: str | None = None
    error: str | None = None


#: the file name of the command log inside a recording session's folder
SYNC_LOG_NAME = "sync_log.json"


class CommandLog(list):
    """The session's list of ``CommandRecord``; ``save`` writes it as JSON."""

    def recordings(self) -> list[tuple[float, float | None]]:
        """``(start, stop)`` host times (Unix seconds) of each delivered ``SY1`` ... ``SY0`` span;
        ``stop`` is ``None`` for a recording that was never stopped."""
        spans: list[tuple[float, float | None]] = []
        for record in self:
            if record.error is not None:
                continue
            if record.command == "SY1" and (not spans or spans[-1][1] is not None):
                spans.append((record.host_time, None))
            elif record.command == "SY0" and spans and spans[-1][1] is None:
                spans[-1] = (spans[-1][0], record.host_time)
        return spans

    def as_dicts(self) -> list[dict]:
        return [asdict(record) for record in self]

    def save(self, path) -> Path:
        return write_json(path, {"format": "capture.sync_log", "version": 1, "commands": self.as_dicts()})

    @classmethod
    def load(cls, path) -> CommandLog:
        import json

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no sync command log at {path}")
        try:
            payload = json.loads(read_text(path))
            return cls(CommandRecord(**entry) for entry in payload["commands"])
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path} is not a sync command log ({error})") from None


def _port_is_path(port: str) -> bool:
    return "://" not in port and port.startswith("/")


def _available_ports() -> str:
    try:
        from serial.tools import list_ports

        names = [info.device for info in list_ports.comports()]
    except (ImportError, OSError):  # pragma: no cover - platform specific
        names = []
    return ", ".join(names) if names else "none found"


class GenlockDongle:
    """Driver for the Genlock Dongle's serial protocol (write-mostly, with timeouts).

    Args:
        port: serial device or pyserial URL (``genlock://`` for the simulated dongle).
        timeout: seconds to wait for the reply to ``/`` (and for each read).
        write_timeout: seconds a write may block before it is reported.
        log: a ``CommandLog`` to append to (a new one by default); also ``self.log``.

    Use as a context manager, or call ``open()`` and ``close()``.
    """

    def __init__(self, port: str, *, timeout: float = 1.0, write_timeout: float = 1.0,
                 log: CommandLog | None = None):
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a device name or pyserial URL, got {port!r}")
        if timeout <= 0 or write_timeout <= 0:
            raise ValueError(f"timeouts must be > 0, got timeout={timeout}, write_timeout={write_timeout}")
        self.port = port
        self.timeout = float(timeout)
        self.write_timeout = float(write_timeout)
        self.log = CommandLog() if log is None else log
        self.serial = None

    # ------------------------------------------------------------------ connection
    def open(self) -> GenlockDongle:
        if self.serial is not None:
            return self
        if _port_is_path(self.port) and not os.path.exists(self.port):
            raise PortNotFoundError(f"serial port {self.port} does not exist (is the dongle plugged in?); "
                                    f"available ports: {_available_ports()}")
        try:
            self.serial = serial.serial_for_url(
                self.port, baudrate=BAUDRATE, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE, timeout=self.timeout, write_timeout=self.write_timeout)
        except serial.SerialException as error:
            if getattr(error, "errno", None) in (errno.ENOENT, errno.ENODEV, errno.ENXIO) or \
                    "FileNotFoundError" in str(error) or "No such file" in str(error):
                raise PortNotFoundError(f"serial port {self.port} not found ({error}); "
                                        f"available ports: {_available_ports()}") from None
            raise SyncError(f"could not open serial port {self.port}: {error}") from None
        except ValueError as error:  # an unknown URL scheme
            raise PortNotFoundError(f"serial port {self.port}: {error}") from None
        log.info("opened %s at %d baud 8N1", self.port, BAUDRATE)
        return self

    def close(self) -> None:
        if self.serial is not None:
            try:
                self.serial.close()
            except _PORT_FAILURES:  # a vanished port cannot be closed cleanly
                pass
            self.serial = None

    def __enter__(self) -> GenlockDongle:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def _vanished(self, action: str, error: Exception) -> PortDisconnectedError:
        gone = _port_is_path(self.port) and not os.path.exists(self.port)
        where = "no longer exists" if gone else "stopped working"
        delivered = sum(1 for record in self.log if record.error is None)
        return PortDisconnectedError(
            f"serial port {self.port} {where} while {action} ({error}); {delivered} command(s) were sent "
            f"before it went away. Check the USB cable, then reconnect.")

    # ------------------------------------------------------------------ commands
    def send(self, command: str) -> CommandRecord:
        """Write ``command`` + newline, flush, and log it; no reply is expected."""
        if self.serial is None:
            raise SyncError(f"serial port {self.port} is not open; use 'with GenlockDongle(port) as dongle:'")
        if not isinstance(command, str) or not command or not command.isascii() or not command.isprintable():
            raise ValueError(f"a dongle command is printable ASCII without newline, got {command!r}")
        now = time.time()
        record = CommandRecord(command=command, host_time=now,
                               host_time_iso=_dt.datetime.fromtimestamp(now).astimezone().isoformat(),
                               monotonic=time.monotonic(), port=self.port)
        self.log.append(record)
        try:
            self.serial.write((command + "\n").encode("ascii"))
            self.serial.flush()
        except serial.SerialTimeoutException as error:
            record.error = f"write timeout: {error}"
            raise SyncError(f"writing {command!r} to {self.port} timed out after {self.write_timeout} s: "
                            "the port does not drain (flow control, or the wrong device)") from None
        except _PORT_FAILURES as error:
            record.error = str(error) or type(error).__name__
            raise self._vanished(f"sending {command!r}", error) from None
        log.info("sent %r to %s", command, self.port)
        return record

    def _read_line(self, action: str) -> str:
        try:
            return self.serial.readline().decode("ascii", errors="replace").strip()
        except _PORT_FAILURES as error:
            raise self._vanished(action, error) from None

    def version(self) -> str:
        """Send ``/`` and return the firmware version line (``NoReplyError`` after ``timeout``)."""
        if self.serial is not None:
            try:
                self.serial.reset_input_buffer()  # drop echoes of earlier commands
            except _PORT_FAILURES as error:
                raise self._vanished("clearing its input", error) from None
        record = self.send("/")
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            line = self._read_line("waiting for the reply to '/'")
            if line and line != "@":
                record.reply = line
                return line
        record.error = "no reply"
        raise NoReplyError(
            f"no reply to '/' from {self.port} within {self.timeout} s: is this the Genlock Dongle, powered, "
            f"at {BAUDRATE} baud 8N1, with TX and RX not swapped?")

    def power_on(self) -> CommandRecord:
        return self.send("@")

    def power_off(self) -> CommandRecord:
        return self.send("PW0")

    def start_recording(self) -> CommandRecord:
        return self.send("SY1")

    def stop_recording(self) -> CommandRecord:
        return self.send("SY0")

    def set_clock(self, when: _dt.datetime | None = None) -> CommandRecord:
        """Set the cameras' clock (default: the host's local time now)."""
        return self.send(clock_command(when or _dt.datetime.now()))

    def record(self, seconds: float, *, power_on: bool = True, set_clock: bool = True,
               power_off: bool = False, warmup: float = 3.0, sleep=time.sleep) -> CommandLog:
        """Check the version, set the clock, power on, wait ``warmup`` s, record ``seconds``, stop.

        Returns the log. Stops recording (best effort) if interrupted while recording."""
        if seconds < 0 or warmup < 0:
            raise ValueError(f"seconds and warmup must be >= 0, got {seconds}, {warmup}")
        self.version()
        if set_clock:
            self.set_clock()
        if power_on:
            self.power_on()
            sleep(warmup)
        self.start_recording()
        try:
            sleep(seconds)
        except BaseException:
            with contextlib.suppress(SyncError):
                self.stop_recording()
            raise
        self.stop_recording()
        if power_off:
            self.power_off()
        return self.log
