"""pyserial URL handler ``genlock://``: a ``SimulatedGenlock`` in this process.

``serial.serial_for_url("genlock://?version=2015042600&mute=1&debug=1")``; ``capture.sync``
registers the package with pyserial. The device is ``port.device``; ``port.device_unplugged =
True`` makes further reads and writes fail as an unplugged port does.
"""

from __future__ import annotations

import threading
import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from .simulated import SimulatedGenlock


class Serial(SerialBase):
    """A serial port wired to a simulated dongle."""

    def __init__(self, *args, **kwargs):
        self.device: SimulatedGenlock | None = None
        self.device_unplugged = False
        self._incoming = bytearray()
        self._ready = threading.Condition()
        super().__init__(*args, **kwargs)

    def open(self):
        if self.is_open:
            raise SerialException("port is already open")
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        parts = urllib.parse.urlsplit(self._port)
        if parts.scheme != "genlock":
            raise SerialException(f"expected a genlock:// URL, got {self._port!r}")
        options = {key: values[-1] for key, values in urllib.parse.parse_qs(parts.query).items()}
        unknown = set(options) - {"version", "mute", "debug"}
        if unknown:
            raise SerialException(f"unknown genlock:// option(s): {sorted(unknown)}")
        def flag(key: str) -> bool:
            return options.get(key, "0").lower() in ("1", "true", "yes")

        self.device = SimulatedGenlock(options.get("version", "2015042600"), mute=flag("mute"),
                                       debug=flag("debug"))
        self.is_open = True

    def close(self):
        self.is_open = False
        with self._ready:
            self._ready.notify_all()
        super().close()

    def _reconfigure_port(self, *args, **kwargs):
        pass

    def _check(self):
        if not self.is_open:
            raise PortNotOpenError()
        if self.device_unplugged:
            raise SerialException(5, "device disconnected (simulated unplug)")

    @property
    def in_waiting(self):
        self._check()
        return len(self._incoming)

    def write(self, data):
        self._check()
        data = bytes(data)
        line = (self._baudrate, self._bytesize, self._parity, self._stopbits)
        reply = self.device.receive(data, line)
        if reply:
            with self._ready:
                self._incoming += reply
                self._ready.notify_all()
        return len(data)

    def read(self, size=1):
        self._check()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._ready:
            while len(self._incoming) < size:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._ready.wait(remaining)
                self._check()
            data = bytes(self._incoming[:size])
            del self._incoming[:size]
        return data

    def reset_input_buffer(self):
        self._check()
        with self._ready:
            self._incoming.clear()

    def reset_output_buffer(self):
        self._check()

    def flush(self):
        if self.is_open:  # io's close() flushes too; a closed (or unplugged-then-closed) port has nothing to send
            self._check()

    def _update_rts_state(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_break_state(self):
        pass
