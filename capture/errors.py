"""Typed errors of ``capture``; every message names the file, port or camera at fault."""

from __future__ import annotations


class CaptureError(Exception):
    """Base class of the errors raised by ``capture``."""


class SyncError(CaptureError, OSError):
    """The sync dongle could not be driven."""


class PortNotFoundError(SyncError, FileNotFoundError):
    """The serial port does not exist (unplugged, or a typo in its name)."""


class PortDisconnectedError(SyncError):
    """The serial port vanished while the session was using it."""


class NoReplyError(SyncError, TimeoutError):
    """The dongle did not answer a query (``/``) within the timeout."""


class VideoError(CaptureError, ValueError):
    """A video is missing, unreadable, truncated, or does not match the other cameras."""


class CalibrationError(CaptureError, ValueError):
    """Calibration could not be computed from the data given (too few views, a camera not linked)."""
