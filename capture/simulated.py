"""A simulated Genlock Dongle, for tests and dry runs, on two transports.

``SimulatedGenlock`` is the device: at 57600 baud 8N1 only (other line settings give it garbage,
as a UART would, and it stays silent), it parses the serial line the way the MewPro Genlock Dongle
firmware does (``checkCommands`` in ``d_BacpacCommands.ino``): spaces are skipped, ``\\r`` or
``\\n`` ends a command, ``@`` powers on and echoes ``@`` to the MewPros on the line, ``/`` prints
the version, ``&`` toggles debug messages; ``SY1``/``SY0``/``PW0``/``TM...`` are relayed without
acknowledgement. It keeps the state a test can check (powered, recording, clock) and every line it
received with the host time.

Transports:

* ``PtyGenlock``: a pseudo-terminal pair (POSIX). ``port`` is a real tty path (``/dev/pts/N``) that
  ``GenlockDongle`` opens like hardware; ``unplug()`` closes it under the driver.
* ``genlock://`` pyserial URL (``capture.protocol_genlock``): in-process and cross-platform.
  Options ``?version=2015042600&mute=1&debug=1``; the device is ``dongle.serial.device``.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import select
import threading
import time

log = logging.getLogger(__name__)

FIRMWARE_VERSION = "2015042600"
#: the dongle's serial line: baud rate, data bits, parity, stop bits (57600 8N1)
LINE_SETTINGS = (57600, 8, "N", 1)


class SimulatedGenlock:
    """The dongle's behaviour on its serial line.

    Args:
        version: what ``/`` answers.
        mute: never answer (a dongle at the wrong baud rate, or another device on the port).
        debug: start in debug mode (debug lines are printed for every command).
    """

    def __init__(self, version: str = FIRMWARE_VERSION, *, mute: bool = False, debug: bool = False):
        self.version = version
        self.mute = mute
        self.debug = debug
        self.powered = False
        self.recording = False
        self.clock: _dt.datetime | None = None
        self.received: list[tuple[float, str]] = []
        self.recordings: list[tuple[float, float | None]] = []  # (start, stop) host times
        self.garbled = 0  # bytes that arrived at the wrong line settings
        self._line = bytearray()
        self._discard_line = False
        self._lock = threading.Lock()

    def _say(self, text: str) -> bytes:
        return b"" if self.mute else (text + "\r\n").encode("ascii")

    def _debug(self, text: str) -> bytes:
        return self._say(text) if self.debug else b""

    def receive(self, data: bytes, line: tuple) -> bytes:
        """Bytes arriving with the host's line settings ``(baudrate, bytesize, parity, stopbits)``:
        at anything but 57600 8N1 the UART reads garbage, so nothing is understood or answered."""
        if tuple(line) != LINE_SETTINGS:
            self.garbled += len(data)
            log.debug("simulated dongle: %d byte(s) at %s instead of %s are garbage", len(data), line, LINE_SETTINGS)
            return b""
        return self.feed(data)

    def feed(self, data: bytes) -> bytes:
        """Process bytes written to the dongle at the right line settings; return its reply bytes."""
        out = bytearray()
        with self._lock:
            for byte in data:
                char = chr(byte)
                if self._discard_line:  # '@' and '&' swallow the rest of their line
                    self._discard_line = char != "\n"
                    continue
                if char == " ":
                    continue
                if char in "\r\n":
                    if self._line:
                        out += self._execute(self._line.decode("ascii", errors="replace"))
                        self._line.clear()
                    continue
                if not self._line and char in "@/&":
                    self.received.append((time.time(), char))
                    if char == "@":
                        self.powered = True
                        out += self._debug("camera power on") + self._say("") + self._say("@")
                        self._discard_line = True
                    elif char == "&":
                        self.debug = not self.debug
                        out += self._debug("debug messages on")
                        self._discard_line = True
                    else:
                        out += self._say(self.version)
                    continue
                self._line.append(byte)
        return bytes(out)

    def _execute(self, line: str) -> bytes:
        now = time.time()
        self.received.append((now, line))
        command = line.upper()
        if command in ("SY1", "SY01", "SH1", "SH01"):
            if not self.recording:
                self.recordings.append((now, None))
            self.recording = True
            return self._debug("shutter 1")
        if command in ("SY0", "SY00", "SH0", "SH00"):
            if self.recording:
                self.recordings[-1] = (self.recordings[-1][0], now)
            self.recording = False
            return self._debug("shutter 0")
        if command in ("PW0", "PW00"):
            self.powered = self.recording = False
            return self._debug("power off")
        if command.startswith("TM") and len(command) == 14:
            from .sync import parse_clock_command

            try:
                self.clock = parse_clock_command(command)
            except ValueError:
                return self._debug(f"bad time {line}")
            return self._debug(f"time set {self.clock.isoformat()}")
        return self._debug(f"unknown command {line}")

    @property
    def commands(self) -> list[str]:
        """The command lines received so far."""
        return [line for _, line in self.received]


class PtyGenlock:
    """A ``SimulatedGenlock`` behind a pseudo-terminal; ``port`` is the tty to open.

    Use as a context manager. ``unplug()`` closes the terminal, as pulling the USB cable would.
    """

    def __init__(self, device: SimulatedGenlock | None = None):
        if not hasattr(os, "openpty"):
            raise OSError("pseudo-terminals need a POSIX system; use the 'genlock://' URL instead")
        self.device = device or SimulatedGenlock()
        self._master = self._slave = None
        self._thread = None
        self._stop = threading.Event()
        self.port: str | None = None

    def start(self) -> PtyGenlock:
        import tty

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name="simulated-genlock", daemon=True)
        self._thread.start()
        log.info("simulated Genlock Dongle on %s", self.port)
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.02)
                if not ready:
                    continue
                data = os.read(self._master, 1024)
            except (OSError, ValueError):
                return
            if not data:
                return
            reply = self.device.receive(data, self._line_settings())
            if reply:
                try:
                    os.write(self._master, reply)
                except OSError:
                    return

    def _line_settings(self) -> tuple:
        """The terminal's settings as the host set them: ``(baudrate, bytesize, parity, stopbits)``."""
        import termios

        try:
            _, _, cflag, _, _, ospeed, _ = termios.tcgetattr(self._slave)
        except termios.error:
            return (None, None, None, None)
        speeds = {getattr(termios, f"B{rate}"): rate for rate in (9600, 19200, 38400, 57600, 115200)
                  if hasattr(termios, f"B{rate}")}
        sizes = {termios.CS5: 5, termios.CS6: 6, termios.CS7: 7, termios.CS8: 8}
        parity = "N" if not cflag & termios.PARENB else ("O" if cflag & termios.PARODD else "E")
        return (speeds.get(ospeed, ospeed), sizes[cflag & termios.CSIZE], parity, 2 if cflag & termios.CSTOPB else 1)

    def unplug(self) -> None:
        """Close the pseudo-terminal under whoever has it open."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    close = unplug

    def __enter__(self) -> PtyGenlock:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
