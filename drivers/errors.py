"""Exception tree of the ``drivers`` package.

Everything the hub driver raises on purpose derives from :class:`DriverError`,
so callers can catch one type at the package boundary. Argument errors made by
the programmer stay ``ValueError``/``TypeError``.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by the hub driver."""


class FrameError(DriverError):
    """A frame on the wire is malformed; ``reason`` is the counter it is filed under."""

    reason: str = "frame_error"

    def __init__(self, message: str) -> None:
        super().__init__(message)


class CobsError(FrameError):
    """The bytes between two 0x00 delimiters are not a valid COBS encoding."""

    reason = "cobs_error"


class CrcError(FrameError):
    """The CRC-32 appended to the payload does not match it."""

    reason = "crc_error"


class LengthError(FrameError):
    """The payload length breaks the length rule of its frame type (or is too short)."""

    reason = "bad_length"


class VersionError(FrameError):
    """The frame carries a protocol version other than 1."""

    reason = "bad_version"


class FieldError(FrameError):
    """A field is outside the range the protocol allows (e.g. n_anchors = 0)."""

    reason = "bad_field"


class OversizeError(FrameError):
    """A run of non-zero bytes longer than any legal frame encoding: junk, dropped."""

    reason = "oversize"


class RangeError(DriverError):
    """A ranging round does not fit the range configuration (e.g. its anchor count)."""


class TransportError(DriverError):
    """The serial device or URL could not be opened or read."""


class PortSettingsError(TransportError):
    """The port can never be opened as configured (an unknown URL scheme, a baud rate
    it cannot express): retrying cannot help, so it is raised, not retried."""
