"""Shared helpers of the gateway and end-to-end tests: free ports, Zenoh sessions, a notify
socket, and running the real daemon and simulator as subprocesses."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent
#: Generous waits: the test machine is a loaded 2-core box.
EVENT_TIMEOUT_S = 60.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture(scope="session", autouse=True)
def zenoh_runtime() -> Iterator[None]:
    """Start Zenoh's process-wide runtime once, before the per-test leak check looks.

    The runtime's own event-loop descriptors live for the whole process; opening a first
    session here keeps them out of every test's before/after comparison.
    """
    import zenoh

    from gateway.zenoh_io import client_config

    ep = endpoint(free_port())
    a = zenoh.open(client_config(listen=[ep], shared_memory=False))
    b = zenoh.open(client_config(connect=[ep], shared_memory=False))
    # Exercise every kind of entity once: Zenoh creates some pools lazily.
    q = a.declare_queryable("warmup/q", lambda query: query.reply("warmup/q", "x"))
    tok = a.liveliness().declare_token("warmup/t")
    sub = b.declare_subscriber("warmup/**", lambda s: None)
    lsub = b.liveliness().declare_subscriber("warmup/*", lambda s: None, history=True)
    a.put("warmup/p", "x")
    list(b.get("warmup/q", timeout=5.0))
    for obj in (lsub, sub, tok, q):
        obj.undeclare()
    b.close()
    a.close()
    yield


def open_test_session(*, listen: list[str] | None = None, connect: list[str] | None = None,
                      mode: str = "peer") -> Any:
    """A real Zenoh session on loopback (multicast scouting and shared memory off)."""
    import zenoh

    from gateway.zenoh_io import client_config

    return zenoh.open(client_config(mode=mode, listen=listen or [], connect=connect or [],
                                    shared_memory=False))


class Collector:
    """Subscriber callback target: JSON samples into a queue (short callback)."""

    def __init__(self) -> None:
        self.q: queue.Queue[tuple[str, Any, float]] = queue.Queue()
        self.deletes: queue.Queue[str] = queue.Queue()

    def __call__(self, sample: Any) -> None:
        t = time.perf_counter()
        if str(sample.kind).endswith("DELETE"):
            self.deletes.put(str(sample.key_expr))
            return
        try:
            value = json.loads(sample.payload.to_string())
        except ValueError:
            value = None
        self.q.put((str(sample.key_expr), value, t))

    def wait_delete(self, key: str, timeout_s: float = EVENT_TIMEOUT_S) -> None:
        """Wait for a DELETE sample (e.g. a liveliness token going away) on ``key``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if self.deletes.get(timeout=0.5) == key:
                    return
            except queue.Empty:
                continue
        pytest.fail(f"no DELETE of {key} within {timeout_s} s")

    def wait_for(self, pred: Callable[[str, Any], bool], timeout_s: float = EVENT_TIMEOUT_S
                 ) -> tuple[str, Any]:
        """First sample satisfying ``pred``; fails the test after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                pytest.fail(f"no matching sample within {timeout_s} s")
            try:
                key, value, _ = self.q.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if pred(key, value):
                return key, value

    def drain(self) -> list[tuple[str, Any, float]]:
        """Everything received so far."""
        out = []
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out


class NotifySocket:
    """A datagram socket standing where systemd's NOTIFY_SOCKET would be."""

    def __init__(self, directory: Path, abstract: bool = False) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract:
            name = f"uwb-test-{os.getpid()}-{time.monotonic_ns()}"
            self.sock.bind(b"\0" + name.encode())
            self.address = "@" + name
        else:
            path = directory / "notify.sock"
            self.sock.bind(str(path))
            self.address = str(path)
        self.sock.settimeout(0.5)
        self.messages: list[tuple[float, str]] = []

    def wait_for(self, needle: str, timeout_s: float = EVENT_TIMEOUT_S) -> str:
        """The first message containing the line ``needle`` (e.g. ``READY=1``)."""
        for _, m in self.messages:
            if needle in m.split("\n"):
                return m
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            msg = data.decode()
            self.messages.append((time.monotonic(), msg))
            if needle in msg.split("\n"):
                return msg
        pytest.fail(f"no {needle} on the notify socket within {timeout_s} s; "
                    f"got {[m for _, m in self.messages][-5:]}")

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


def subprocess_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for daemon/simulator subprocesses: the venv's bin first, a shared numba
    cache so JIT compilation happens once per machine, and unbuffered output."""
    env = dict(os.environ)
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("NUMBA_CACHE_DIR", str(Path(tempfile.gettempdir()) / "uwb-test-numba-cache"))
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    env.pop("WATCHDOG_PID", None)
    if extra:
        env.update(extra)
    return env


class Proc:
    """A subprocess whose output is collected by a thread (so pipes never fill up)."""

    def __init__(self, argv: list[str], env: dict[str, str], name: str) -> None:
        self.name = name
        self.argv = argv
        self.p = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, cwd=str(REPO))
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._pump, name=f"pump-{name}", daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for raw in self.p.stdout:
            self.lines.append(raw.decode("utf-8", "replace").rstrip("\n"))

    def output(self) -> str:
        """Output so far."""
        return "\n".join(self.lines)

    def wait_line(self, needle: str, timeout_s: float = EVENT_TIMEOUT_S) -> str:
        """The first output line containing ``needle``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if needle in line:
                    return line
            if self.p.poll() is not None and not self._t.is_alive():
                break
            time.sleep(0.05)
        pytest.fail(f"{self.name}: no line with {needle!r}; output:\n{self.output()[-3000:]}")

    def signal(self, sig: int = signal.SIGTERM) -> None:
        """Send a signal if still running."""
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, wait, SIGKILL as a last resort; returns the exit status."""
        self.signal(signal.SIGTERM)
        try:
            rc = self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.p.kill()
            rc = self.p.wait()
        self._t.join(5)
        if self.p.stdout is not None:
            self.p.stdout.close()
        return rc


def gateway_argv(*args: str) -> list[str]:
    """Command line of the real ``uwb-gateway`` console script (falls back to -m)."""
    exe = VENV_BIN / "uwb-gateway"
    if exe.exists():
        return [str(exe), *args]
    return [sys.executable, "-m", "gateway.cli", *args]


def sim_argv(*args: str) -> list[str]:
    """Command line of the real ``uwb-sim`` console script (falls back to -m)."""
    exe = VENV_BIN / "uwb-sim"
    if exe.exists():
        return [str(exe), *args]
    return [sys.executable, "-m", "sim_device.cli", *args]
