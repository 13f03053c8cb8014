"""Serial transport of the hub byte stream, with transparent reconnection.

:class:`Transport` owns what every backend shares (the pattern of python-can's
``BusABC``): the timeout of :meth:`Transport.read`, the state machine
(``connected`` / ``absent`` / ``closed``), state callbacks and logging, and the
reconnect loop with bounded exponential backoff. Backends only open, read and close:

* :class:`SerialDeviceTransport`: a device path, including stable symlinks such as
  ``/dev/serial/by-id/usb-...``, reopened through the path on every reconnect so a
  replugged adapter that got a new ``/dev/ttyUSBn`` is found again.
* :class:`SerialUrlTransport`: any pyserial URL (``socket://``, ``rfc2217://``,
  ``loop://``, ``spy://``...).

Reading never busy-waits: a connected read blocks in ``poll`` on the descriptor up to
the timeout, and an absent device is retried from an ``Event.wait`` sleep. When the
device goes away (unplugged, pty closed, EIO, path removed, a read that keeps
returning nothing) the transport closes it, reports ``absent`` and retries after
``backoff_min_s``, doubling up to ``backoff_max_s``, until it comes back. A device path
that was missing is also looked for every :data:`PRESENCE_POLL_S` (one ``stat``), so a
replugged adapter is reopened within that time of its node reappearing, not after the
backoff.

Opening never flushes the input: bytes the hub sent before the port was (re)opened are
data, not junk (pyserial's ``open`` discards them; a partial first frame is the
decoder's to resynchronise on).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import termios
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Final

import serial

from drivers.errors import PortSettingsError, TransportError

_log = logging.getLogger(__name__)

CONNECTED: Final = "connected"
ABSENT: Final = "absent"
CLOSED: Final = "closed"

#: Called with the new state ("connected", "absent" or "closed") on every change.
StateCallback = Callable[[str], None]

#: Largest chunk one read returns, bytes.
MAX_READ = 65536
#: Serial line rates a configuration may ask for, bit/s (inclusive): what termios and
#: USB serial adapters can be set to, give or take.
BAUD_MIN, BAUD_MAX = 50, 20_000_000
#: While a device path is missing, how often to look for it, s: a replugged adapter is
#: reopened within this of udev creating its node (a stat per look: no CPU to speak of).
PRESENCE_POLL_S = 0.05
#: A read that returns nothing this many times in a row, each well before its timeout,
#: is a device that reports "readable" but is gone: treated as a disconnect.
_EMPTY_READS_LIMIT = 3

_PORT_ERRORS = (serial.SerialException, OSError, termios.error)


class Transport(ABC):
    """Base of the serial transports: timeout loop, state, reconnect with backoff.

    Args:
        port: what to open (a path or URL, per backend).
        baudrate: line rate, bit/s.
        on_state: called with the new state on every change (from the reading thread,
            or the constructor for the first one); exceptions from it are logged.
        backoff_min_s: delay before the first reconnect attempt, seconds.
        backoff_max_s: largest delay between attempts while the device is absent.

    The constructor tries to open the port once; a port that is absent then is
    retried by :meth:`read` like one that went away later.

    Raises:
        ValueError: bad baudrate or backoff values.
        TransportError: the port can never be opened (e.g. an unknown URL scheme).
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 921600,
        *,
        on_state: StateCallback | None = None,
        backoff_min_s: float = 0.1,
        backoff_max_s: float = 2.0,
    ) -> None:
        if baudrate <= 0:
            raise ValueError(f"baudrate must be positive, got {baudrate}")
        if not 0 < backoff_min_s <= backoff_max_s:
            raise ValueError(
                f"need 0 < backoff_min_s <= backoff_max_s, got {backoff_min_s}, {backoff_max_s}"
            )
        self.port = port
        self.baudrate = baudrate
        self._on_state = on_state
        self._backoff_min_s = backoff_min_s
        self._backoff_max_s = backoff_max_s
        self._delay_s = backoff_min_s
        self._next_attempt = 0.0
        # whether the device's node existed at the last failed open (None: unknown)
        self._was_present: bool | None = None
        self._state: str = ABSENT
        self._closed = threading.Event()
        self._io_lock = threading.Lock()
        self._empty_reads = 0
        #: The error that made the port absent last (None while connected).
        self.last_error: TransportError | None = None
        #: Times the port was (re)opened successfully.
        self.connects = 0
        #: Times opening was tried (successfully or not).
        self.open_attempts = 0
        self._try_open(initial=True)

    # --- public ----------------------------------------------------------------------
    @property
    def state(self) -> str:
        """``"connected"``, ``"absent"`` (retrying) or ``"closed"``."""
        return self._state

    def read(self, timeout_s: float) -> bytes:
        """Bytes received, waiting at most ``timeout_s`` seconds; b"" on timeout.

        While the device is absent this sleeps (no busy-waiting) and retries opening it
        with backoff; the caller just sees b"" until data flows again.

        Raises:
            TransportError: the transport was closed with :meth:`close`, or the port
                can never be opened with these settings (a permanent error).
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            if self._closed.is_set():
                raise TransportError(f"{self.port}: transport is closed")
            now = time.monotonic()
            if self._state == CONNECTED:
                remaining = max(0.0, deadline - now)
                try:
                    with self._io_lock:
                        if self._closed.is_set():
                            continue
                        data = self._recv(remaining)
                except TransportError as exc:
                    self._lost(exc)
                    continue
                if data:
                    self._empty_reads = 0
                    return data
                if remaining > 0.01 and time.monotonic() - now < 0.5 * remaining:
                    self._empty_reads += 1
                    if self._empty_reads >= _EMPTY_READS_LIMIT:
                        self._lost(TransportError(f"{self.port}: reads return no data"))
                        continue
                else:
                    self._empty_reads = 0
                    gone = self._gone()
                    if gone is not None:
                        self._lost(gone)
                        continue
                if time.monotonic() >= deadline:
                    return b""
                continue
            if (now >= self._next_attempt or self._appeared()) and self._try_open():
                continue
            if now >= deadline:
                return b""
            wake = min(self._next_attempt, deadline)
            if self._sees_presence:
                wake = min(wake, now + PRESENCE_POLL_S)
            self._closed.wait(max(0.0, wake - now))

    def close(self) -> None:
        """Close the port and stop retrying; wakes a reader sleeping in :meth:`read`."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._cancel()
        with self._io_lock:
            self._close_port()
        self._set_state(CLOSED, "closed by the caller")

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- backend interface -----------------------------------------------------------
    @abstractmethod
    def _open(self) -> None:
        """Open the port.

        Raises:
            TransportError: it cannot be opened now (absent, busy...).
        """

    @abstractmethod
    def _recv(self, timeout_s: float) -> bytes:
        """Up to :data:`MAX_READ` bytes, blocking at most ``timeout_s``; b"" on timeout.

        Raises:
            TransportError: the device went away.
        """

    @abstractmethod
    def _close_port(self) -> None:
        """Close the port if open; never raises."""

    def _cancel(self) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Wake a blocked :meth:`_recv` from another thread, if the backend can."""

    def _gone(self) -> TransportError | None:
        """Called after a read timed out: an error if the device has visibly gone."""
        return None

    def _present(self) -> bool | None:
        """Whether the device can be seen without opening it (None: cannot tell)."""
        return None

    @property
    def _sees_presence(self) -> bool:
        return type(self)._present is not Transport._present

    def _appeared(self) -> bool:
        """The device was seen missing since the last open attempt and is there now."""
        present = self._present()
        if present is None:
            return False
        if not present:
            self._was_present = False
            return False
        return self._was_present is False

    # --- state machine ---------------------------------------------------------------
    def _try_open(self, initial: bool = False) -> bool:
        self.open_attempts += 1
        try:
            # under the lock: a close() from another thread either runs before (and the
            # port is not opened) or after (and closes what was opened)
            with self._io_lock:
                if self._closed.is_set():
                    return False
                self._open()
        except PortSettingsError:
            self._closed.set()
            self._state = CLOSED
            raise
        except TransportError as exc:
            self._close_port()
            self.last_error = exc
            self._was_present = self._present()
            now = time.monotonic()
            self._next_attempt = now + self._delay_s
            self._delay_s = min(self._delay_s * 2.0, self._backoff_max_s)
            if initial:
                self._set_state(ABSENT, str(exc))
            else:
                _log.debug("%s still absent (%s); next try in %.2f s",
                           self.port, exc, self._next_attempt - now)
            return False
        self._delay_s = self._backoff_min_s
        self._empty_reads = 0
        self._was_present = None
        self.last_error = None
        self.connects += 1
        self._set_state(CONNECTED, "opened")
        return True

    def _lost(self, exc: TransportError) -> None:
        with self._io_lock:
            self._close_port()
        self.last_error = exc
        self._delay_s = self._backoff_min_s
        self._next_attempt = time.monotonic() + self._delay_s
        if not self._closed.is_set():
            self._set_state(ABSENT, str(exc))

    def _set_state(self, state: str, reason: str) -> None:
        if state == self._state and state != ABSENT:
            return
        if state != CLOSED and self._closed.is_set():
            return  # a reader thread racing with close(): closed is final
        old, self._state = self._state, state
        if state == ABSENT:
            _log.warning("%s absent: %s; retrying every %.1f..%.1f s",
                         self.port, reason, self._backoff_min_s, self._backoff_max_s)
        else:
            _log.info("%s %s (%s)", self.port, state, reason)
        if self._on_state is not None and (old != state or self.connects == 0):
            try:
                self._on_state(state)
            except Exception:
                _log.exception("on_state callback failed for %s -> %s", self.port, state)


class _PyserialTransport(Transport):
    """Shared pyserial handling of the two backends."""

    _ser: serial.Serial | None = None

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS as exc:
                _log.debug("closing %s: %s", self.port, exc)

    def _cancel(self) -> None:
        ser = self._ser
        cancel = getattr(ser, "cancel_read", None)
        if cancel is not None:
            with contextlib.suppress(*_PORT_ERRORS):  # already closed: nothing to wake
                cancel()

    def _port(self) -> serial.Serial:
        ser = self._ser
        if ser is None:
            raise TransportError(f"{self.port}: not open")
        return ser


class _KeepInputSerial(serial.Serial):
    """pyserial's ``Serial`` without the input flush its ``open`` does (``tcflush``):
    what the hub sent before the port was (re)opened is kept (see the module doc)."""

    def _reset_input_buffer(self) -> None:
        return None


class SerialDeviceTransport(_PyserialTransport):
    """A serial device by path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty).

    Args:
        exclusive: take an advisory lock so a second reader cannot share the port.
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 921600,
        *,
        exclusive: bool = True,
        on_state: StateCallback | None = None,
        backoff_min_s: float = 0.1,
        backoff_max_s: float = 2.0,
    ) -> None:
        self._exclusive = exclusive
        self._rbuf = bytearray(MAX_READ)
        self._rview = memoryview(self._rbuf)
        self._fd = -1
        self._abort: int | None = None
        self._poller = select.poll()
        super().__init__(port, baudrate, on_state=on_state,
                         backoff_min_s=backoff_min_s, backoff_max_s=backoff_max_s)

    def _open(self) -> None:
        try:
            self._ser = ser = _KeepInputSerial(
                self.port, self.baudrate, timeout=0.1, exclusive=self._exclusive
            )
        except (ValueError, OverflowError) as exc:  # a baud rate the port cannot express
            raise PortSettingsError(f"bad serial settings for {self.port}: {exc}") from exc
        except _PORT_ERRORS as exc:
            raise TransportError(f"cannot open {self.port}: {exc}") from exc
        # Reads wait on the descriptor ourselves instead of through ``Serial.read``: its
        # timeout is a termios setting, so a timeout that changes per call (the remaining
        # time) cost a tcsetattr on almost every read. pyserial's abort pipe stays the
        # wake-up of ``cancel_read`` (close() from another thread).
        fd = ser.fileno()
        abort = getattr(ser, "pipe_abort_read_r", None)
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        if abort is not None:
            poller.register(abort, select.POLLIN)
        self._fd, self._abort, self._poller = fd, abort, poller

    def _recv(self, timeout_s: float) -> bytes:
        self._port()
        fd = self._fd
        try:
            # poll takes milliseconds and rounds up, so a short timeout still waits
            ready = self._poller.poll(timeout_s * 1e3)
            if not ready:
                return b""
            for rfd, _ in ready:
                if rfd == self._abort:
                    os.read(rfd, 1000)  # drain the wake-up: close() follows
                    return b""
            # everything available in one call (the descriptor is non-blocking), into
            # one reused buffer: os.read's fresh 64 KiB object per call, shrunk to the
            # few hundred bytes read, fragmented the reader thread's malloc arena
            # (+4.5 MB resident over a 30-minute soak); a copy of n bytes does not
            n = os.readv(fd, (self._rbuf,))
            data = bytes(self._rview[:n])
        except BlockingIOError:
            return b""
        except InterruptedError:
            return b""
        except _PORT_ERRORS as exc:
            raise TransportError(f"{self.port}: read failed: {exc}") from exc
        if not data:
            # Readable but empty: a disconnected device (as pyserial reports it).
            raise TransportError(f"{self.port}: device reports readiness to read but "
                                 "returned no data (disconnected?)")
        return data

    def _gone(self) -> TransportError | None:
        # A removed USB adapter (or a removed by-id link) may not error on a quiet line.
        if not os.path.exists(self.port):
            return TransportError(f"{self.port}: path no longer exists")
        return None

    def _present(self) -> bool:
        return os.path.exists(self.port)


class SerialUrlTransport(_PyserialTransport):
    """A pyserial URL: ``socket://host:port``, ``rfc2217://``, ``loop://``, ``spy://``.

    Raises:
        TransportError: the URL's scheme is not one pyserial knows (retrying cannot help).
    """

    def _open(self) -> None:
        try:
            self._ser = serial.serial_for_url(self.port, self.baudrate, timeout=0.1)
        except ValueError as exc:
            raise PortSettingsError(f"bad serial URL {self.port!r}: {exc}") from exc
        except _PORT_ERRORS as exc:
            raise TransportError(f"cannot open {self.port}: {exc}") from exc

    def _recv(self, timeout_s: float) -> bytes:
        ser = self._port()
        try:
            ser.timeout = timeout_s
            data = bytes(ser.read(1))
            if data:
                # drain what else arrived without waiting (cheap for URL handlers)
                ser.timeout = 0
                data += ser.read(MAX_READ - 1)
            return data
        except _PORT_ERRORS as exc:
            raise TransportError(f"{self.port}: read failed: {exc}") from exc


#: Backends by name, for configuration files and tests that run over all of them.
BACKENDS: dict[str, type[Transport]] = {
    "device": SerialDeviceTransport,
    "url": SerialUrlTransport,
}


def is_url(port: str) -> bool:
    """True when ``port`` is a pyserial URL rather than a device path."""
    return "://" in port


def open_transport(
    port: str,
    baudrate: int = 921600,
    on_state: StateCallback | None = None,
    *,
    backoff_min_s: float = 0.1,
    backoff_max_s: float = 2.0,
) -> Transport:
    """Open a device path or pyserial URL; absent devices are retried by ``read``.

    Raises:
        TransportError: a URL with an unknown scheme.
        ValueError: bad baudrate or backoff values.
    """
    cls = BACKENDS["url" if is_url(port) else "device"]
    return cls(port, baudrate, on_state=on_state,
               backoff_min_s=backoff_min_s, backoff_max_s=backoff_max_s)
