"""The systemd notify protocol, implemented directly (no library needed).

A service of ``Type=notify`` tells systemd it is ready, alive and how it is doing by
sending datagrams like ``READY=1`` to the AF_UNIX socket named in ``$NOTIFY_SOCKET``
(a path, or an abstract socket when it starts with ``@``). ``$WATCHDOG_USEC`` asks for
``WATCHDOG=1`` at least that often (we send at half the interval, as sd_watchdog_enabled(3)
recommends); ``$WATCHDOG_PID``, when set, names the process meant.
``EXTEND_TIMEOUT_USEC=`` (systemd ≥ 236) asks for more time in the current phase: the daemon
sends it while its first start compiles the solver (:class:`StartupExtension`), which can
outlast ``TimeoutStartSec=`` on a small box.

Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op, so the daemon runs the same
from a terminal.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType


class Notifier:
    """Sends notify messages; thread-safe (one datagram per call), never raises.

    Args:
        environ: the environment to read (``os.environ`` by default).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._address = _address(env.get("NOTIFY_SOCKET", ""))
        self._sock: socket.socket | None = None
        self.errors = 0
        self.watchdog_interval_s = watchdog_interval_s(env)
        self._last_watchdog = 0.0
        if self._address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # Never block the real-time loop: a reader that does not keep up (the
                # datagram queue holds only a few messages) costs a message, not a stall.
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
                self.errors += 1

    @property
    def enabled(self) -> bool:
        """True when running under a notify socket."""
        return self._sock is not None

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (e.g. ``send(READY=1, STATUS="ok")``); False if not sent."""
        if self._sock is None or self._address is None:
            return False
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode("utf-8")
        try:
            self._sock.sendto(msg, self._address)
        except OSError:
            # systemd gone or its queue full: the service must keep running regardless.
            self.errors += 1
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (optionally with a STATUS line)."""
        return self.send(READY=1) if status is None else self.send(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        """STATUS=<one line>."""
        return self.send(STATUS=text.replace("\n", " "))

    def extend_timeout(self, seconds: float, status: str | None = None) -> bool:
        """EXTEND_TIMEOUT_USEC: the current phase (start-up here) may take ``seconds`` more
        from now; resend before they run out to keep extending."""
        usec = max(1, int(seconds * 1e6))
        if status is None:
            return self.send(EXTEND_TIMEOUT_USEC=usec)
        return self.send(EXTEND_TIMEOUT_USEC=usec, STATUS=status.replace("\n", " "))

    def stopping(self) -> bool:
        """STOPPING=1, at the start of shutdown."""
        return self.send(STOPPING=1)

    def watchdog_due(self, now: float | None = None) -> bool:
        """True when a WATCHDOG=1 should be sent now (half the requested interval elapsed)."""
        if self.watchdog_interval_s is None:
            return False
        t = time.monotonic() if now is None else now
        return t - self._last_watchdog >= self.watchdog_interval_s / 2

    def watchdog(self, now: float | None = None) -> bool:
        """WATCHDOG=1 if due (call it from the loop whose liveness it vouches for)."""
        t = time.monotonic() if now is None else now
        if not self.watchdog_due(t):
            return False
        self._last_watchdog = t
        return self.send(WATCHDOG=1)

    def close(self) -> None:
        """Close the socket; later calls are no-ops."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


@dataclass(frozen=True)
class ExtensionTiming:
    """How :class:`StartupExtension` asks for time, seconds: every ``every_s`` it asks for
    ``extend_s`` more, for at most ``limit_s`` in all.

    Raises:
        ValueError: ``extend_s`` not above ``every_s`` (the timeout would lapse between
            two extensions), or a non-positive interval or limit.
    """

    every_s: float = 10.0
    extend_s: float = 30.0
    limit_s: float = 900.0

    def __post_init__(self) -> None:
        if not (self.every_s > 0 and self.limit_s > 0):
            raise ValueError(f"every_s {self.every_s} and limit_s {self.limit_s} must be > 0")
        if self.extend_s <= self.every_s:
            raise ValueError(f"extend_s {self.extend_s} must exceed every_s {self.every_s}")


class StartupExtension:
    """A context manager for a start-up step of unknown length (the solver's first
    compilation: a minute on an x86 VM, several on a Raspberry Pi): while the step runs,
    a thread asks systemd for more time (:class:`ExtensionTiming`), with a STATUS line
    saying why. A step that ends within ``every_s`` sends nothing, so a normal (cached)
    start looks as before. After ``limit_s`` the extensions stop, so a step that hangs
    still meets TimeoutStartSec and systemd's restart policy.

    Does nothing outside systemd (no notify socket).
    """

    def __init__(self, notifier: Notifier, status: str,
                 timing: ExtensionTiming = ExtensionTiming()) -> None:
        self.notifier = notifier
        self.status = status
        self.timing = timing
        #: EXTEND_TIMEOUT_USEC messages sent so far.
        self.sent = 0
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> StartupExtension:
        if self.notifier.enabled:
            self._thread = threading.Thread(target=self._run, name="uwb-startup", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()

    def _run(self) -> None:
        t = self.timing
        end = time.monotonic() + t.limit_s
        while not self._done.wait(t.every_s):
            if time.monotonic() >= end:
                return
            if self.notifier.extend_timeout(t.extend_s, self.status):
                self.sent += 1


def _address(value: str) -> str | bytes | None:
    if not value:
        return None
    if value.startswith("@"):
        # Abstract namespace: a leading NUL byte instead of the '@'.
        return b"\0" + value[1:].encode("utf-8")
    if value.startswith("/"):
        return value
    return None  # vsock and other forms are not supported here


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog interval systemd asks for, seconds, or None when not asked of this process.

    ``WATCHDOG_USEC`` must be a positive integer; when ``WATCHDOG_PID`` is set it must be
    this process's pid (the variable may have been inherited from a parent).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return value / 1e6
