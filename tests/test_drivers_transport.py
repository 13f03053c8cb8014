"""Serial transport over real pseudo-terminals and real loopback sockets: read, unplug, replug."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from drivers_helpers import PtyHub, SocketHub

from drivers.errors import TransportError
from drivers.transport import (
    SerialDeviceTransport,
    SerialUrlTransport,
    Transport,
    open_transport,
)

Hub = PtyHub | SocketHub
#: Upper bound for waiting on the transport in a test (never asserted as a duration).
PATIENCE_S = 10.0


@pytest.fixture(params=["pty", "socket"])
def hub(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Hub]:
    h: Hub = PtyHub(str(tmp_path / "usb-hub-if00")) if request.param == "pty" else SocketHub()
    yield h
    h.close()


def _open(hub: Hub, states: list[str]) -> Transport:
    return open_transport(hub.link, 921600, on_state=states.append,
                          backoff_min_s=0.05, backoff_max_s=0.2)


def _read_until(t: Transport, done: Callable[[bytes], bool], hub: Hub | None = None,
                payload: bytes = b"") -> bytes:
    """Read until ``done(data)``; once connected, ``payload`` is written (again) by the hub."""
    got = b""
    deadline = time.monotonic() + PATIENCE_S
    while not done(got):
        assert time.monotonic() < deadline, f"gave up waiting; state {t.state}, got {got!r}"
        if hub is not None and payload and t.state == "connected" and not got:
            hub.write(payload)
            payload = b""
        got += t.read(0.1)
    return got


def test_reads_what_the_hub_writes(hub: Hub) -> None:
    states: list[str] = []
    with _open(hub, states) as t:
        assert t.state == "connected"
        backend = SerialDeviceTransport if isinstance(hub, PtyHub) else SerialUrlTransport
        assert isinstance(t, backend)
        # more than a pty buffers: the writer blocks until the transport reads
        data = bytes(range(256)) * 256
        writer = threading.Thread(target=hub.write, args=(data,), name="hub-writer")
        writer.start()
        try:
            got = _read_until(t, lambda g: len(g) >= len(data))
        finally:
            writer.join(PATIENCE_S)
        assert got == data
        assert t.read(0.05) == b""  # timeout: nothing more
    assert states == ["connected", "closed"]


def test_unplug_and_replug_resumes_without_spinning(hub: Hub) -> None:
    states: list[str] = []
    with _open(hub, states) as t:
        assert _read_until(t, lambda g: g == b"before", hub, b"before") == b"before"
        hub.unplug()
        _read_until(t, lambda g: t.state == "absent")
        attempts = t.open_attempts
        cpu0, wall0 = time.process_time(), time.monotonic()
        assert t.read(1.5) == b""  # absent the whole time: sleeps between retries
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        assert cpu < 0.1 * wall, f"{cpu:.3f} s CPU in {wall:.3f} s while absent"
        assert t.open_attempts > attempts  # it kept retrying
        assert t.state == "absent" and t.last_error is not None
        hub.plug()  # a NEW pty (or listener) under the same path
        assert _read_until(t, lambda g: g == b"after", hub, b"after") == b"after"
        assert t.connects == 2
    assert states == ["connected", "absent", "connected", "closed"]


def test_retries_are_bounded_by_the_backoff(tmp_path: Path) -> None:
    states: list[str] = []
    t = open_transport(str(tmp_path / "nothing-here"), on_state=states.append,
                       backoff_min_s=0.01, backoff_max_s=0.2)
    try:
        assert states == ["absent"]
        while t.open_attempts < 8:
            assert t.read(0.5) == b""
        # 0.01, 0.02, 0.04, 0.08, 0.16 then 0.2 each: the cap holds, attempts stay few
        t0 = time.monotonic()
        before = t.open_attempts
        t.read(1.0)
        elapsed = time.monotonic() - t0
        assert t.open_attempts - before <= elapsed / 0.2 + 2
    finally:
        t.close()


def test_device_absent_at_start_is_picked_up_when_plugged(tmp_path: Path) -> None:
    hub = PtyHub(str(tmp_path / "later"), plugged=False)
    states: list[str] = []
    try:
        with _open(hub, states) as t:
            assert t.state == "absent"
            hub.plug()
            assert _read_until(t, lambda g: g == b"hi", hub, b"hi") == b"hi"
        assert states == ["absent", "connected", "closed"]
    finally:
        hub.close()


def test_close_wakes_a_reader_sleeping_while_absent(tmp_path: Path) -> None:
    t = open_transport(str(tmp_path / "gone"), backoff_min_s=0.5, backoff_max_s=2.0)
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            while True:
                t.read(30.0)
        except TransportError as exc:
            errors.append(exc)

    th = threading.Thread(target=reader, name="reader")
    th.start()
    time.sleep(0.2)
    t.close()
    th.join(PATIENCE_S)
    assert not th.is_alive()
    assert len(errors) == 1 and "closed" in str(errors[0])
    assert t.state == "closed"


def test_close_wakes_a_reader_blocked_on_a_quiet_device(tmp_path: Path) -> None:
    hub = PtyHub(str(tmp_path / "quiet"))
    try:
        t = open_transport(hub.link)
        outcome: list[object] = []

        def reader() -> None:
            try:
                outcome.append(t.read(30.0))
            except TransportError as exc:
                outcome.append(exc)

        th = threading.Thread(target=reader, name="reader")
        th.start()
        time.sleep(0.2)
        t.close()
        th.join(PATIENCE_S)
        assert not th.is_alive()
        # woken by the close: either the read returned empty or the next one saw "closed"
        assert outcome and (outcome[0] == b"" or isinstance(outcome[0], TransportError))
    finally:
        hub.close()


def test_unknown_url_scheme_fails_at_once() -> None:
    with pytest.raises(TransportError, match="bad serial URL"):
        open_transport("nosuchscheme://x")


def test_loop_url_is_accepted() -> None:
    with open_transport("loop://") as t:
        assert t.state == "connected"
        assert t.read(0.05) == b""


def test_bad_arguments_are_value_errors() -> None:
    with pytest.raises(ValueError):
        open_transport("loop://", 0)
    with pytest.raises(ValueError):
        open_transport("loop://", backoff_min_s=2.0, backoff_max_s=1.0)


def test_a_baud_rate_the_port_cannot_do_fails_at_once(tmp_path: Path) -> None:
    hub = PtyHub(str(tmp_path / "odd"))
    try:
        with pytest.raises(TransportError, match="bad serial settings"):
            open_transport(hub.link, 10**12)  # no termios can express it
    finally:
        hub.close()


def test_bytes_the_hub_sent_before_the_port_opened_are_kept(tmp_path: Path) -> None:
    """pyserial's open flushes the input queue; the hub's bytes written before the
    transport opened the pty (a daemon starting after the hub, a replug) are data and
    must be read, at the first open and at a reopen alike."""
    hub = PtyHub(str(tmp_path / "early"))
    try:
        hub.write(b"sent-before-open")
        with open_transport(hub.link) as t:
            assert _read_until(t, lambda g: len(g) >= 16) == b"sent-before-open"
    finally:
        hub.close()


def test_a_replugged_device_is_found_by_its_node_not_after_the_backoff(
        tmp_path: Path) -> None:
    """With a 30 s backoff the retry alone would come far later than the test's patience:
    reconnecting within it shows the transport looked for the device's node."""
    hub = PtyHub(str(tmp_path / "replug"))
    states: list[str] = []
    try:
        t = open_transport(hub.link, on_state=states.append, backoff_min_s=30.0,
                           backoff_max_s=30.0)
        with t:
            assert _read_until(t, lambda g: g == b"one", hub, b"one") == b"one"
            hub.unplug()
            _read_until(t, lambda g: t.state == "absent")
            # the first retry, 30 s after the loss, has not come yet: it is the look for
            # the node that must open it, and with the bytes sent meanwhile kept
            hub.plug()
            hub.write(b"two")
            assert _read_until(t, lambda g: g == b"two") == b"two"
            assert t.connects == 2
        assert states == ["connected", "absent", "connected", "closed"]
    finally:
        hub.close()
