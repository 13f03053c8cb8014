"""Shared helpers of the gateway and end-to-end tests: free ports, Zenoh sessions, a notify
socket, and running the real daemon and simulator as subprocesses."""

from __future__ import annotations

import json
import os
import queue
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

from gateway.child import ChildProcess
from gateway.zenoh_io import free_loopback_port as free_port

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent
#: Generous waits: the test machine is a loaded 2-core box.
EVENT_TIMEOUT_S = 60.0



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


def until(pred: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    """Poll ``pred`` every 20 ms until it holds (True) or ``timeout_s`` passes (False):
    for conditions a real session reaches at its own pace (no duration is asserted)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


class Collector:
    """Subscriber callback target: JSON samples into a queue (short callback).

    Pose and status samples are validated as every shipped consumer does
    (:mod:`gateway.client`): one that does not follow the schema is not queued but kept
    in ``malformed`` with the reason, so a test sees exactly what a client would get.
    ``validate=False`` is for tests of the transport itself, which put placeholder text.
    """

    def __init__(self, validate: bool = True) -> None:
        self.q: queue.Queue[tuple[str, Any, float]] = queue.Queue()
        self.deletes: queue.Queue[str] = queue.Queue()
        self.malformed: list[tuple[str, str]] = []
        self._validate = validate

    def __call__(self, sample: Any) -> None:
        from gateway.client import SampleError, parse_pose, parse_status

        t = time.perf_counter()
        key = str(sample.key_expr)
        if str(sample.kind).endswith("DELETE"):
            self.deletes.put(key)
            return
        text = sample.payload.to_string()
        check = {"pose": parse_pose, "status": parse_status}.get(key.rsplit("/", 1)[-1]) \
            if self._validate else None
        if check is not None:
            try:
                check(text)
            except SampleError as exc:
                self.malformed.append((key, str(exc)))
                return
        try:
            value = json.loads(text)
        except ValueError:
            value = None
        self.q.put((key, value, t))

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
    """A datagram socket standing where systemd's NOTIFY_SOCKET would be; a thread reads
    it continuously (as systemd does) into ``messages``."""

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
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._read, name="notify-socket", daemon=True)
        self._t.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def wait_for(self, needle: str, timeout_s: float = EVENT_TIMEOUT_S) -> str:
        """The first message containing the line ``needle`` (e.g. ``READY=1``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                for _, m in self.messages:
                    if needle in m.split("\n"):
                        return m
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        pytest.fail(f"no {needle} on the notify socket within {timeout_s} s; "
                    f"got {[m for _, m in self.messages][-5:]}")

    def close(self) -> None:
        """Stop the reader and close the socket."""
        self._stop.set()
        self._t.join(5)
        self.sock.close()


_compiled_caches: set[str] = set()


def ensure_compiled(env: dict[str, str]) -> None:
    """Compile the daemon's compiled path into ``env``'s numba cache unless its stamp says
    it is there (``python -m gateway.first_start --if-needed``), once per cache and test
    session: a daemon started on it then serves the compiled path from its first round,
    as every test but the first-start ones expects (those use a cache of their own)."""
    cache = env["NUMBA_CACHE_DIR"]
    if cache in _compiled_caches:
        return
    r = subprocess.run([sys.executable, "-m", "gateway.first_start", "--if-needed"],
                       env=env, cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, f"compiling the daemon's compiled path failed:\n{r.stderr}"
    _compiled_caches.add(cache)


def subprocess_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for daemon/simulator subprocesses: the venv's bin first, a shared numba
    cache so JIT compilation happens once per machine (:func:`ensure_compiled`), and
    unbuffered output. ``extra`` is applied last (a test's own ``NUMBA_CACHE_DIR`` is not
    compiled into)."""
    env = dict(os.environ)
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("NUMBA_CACHE_DIR", str(Path(tempfile.gettempdir()) / "uwb-test-numba-cache"))
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    env.pop("WATCHDOG_PID", None)
    ensure_compiled(env)
    if extra:
        env.update(extra)
    return env


class Proc(ChildProcess):
    """The product's :class:`~gateway.child.ChildProcess`, run from the repository, whose
    waits fail the test (with the child's output) instead of returning None."""

    def __init__(self, argv: list[str], env: dict[str, str], name: str) -> None:
        super().__init__(argv, env, name, cwd=REPO)

    def wait_line(self, needle: str, timeout_s: float = EVENT_TIMEOUT_S) -> str:
        """The first output line containing ``needle``."""
        line = super().wait_line(needle, timeout_s)
        if line is None:
            pytest.fail(f"{self.name}: no line with {needle!r}; output:\n{self.output()[-3000:]}")
        return line

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, wait, SIGKILL as a last resort; returns the exit status."""
        return super().stop(timeout_s)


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
    return [sys.executable, "-m", "sim_device", *args]


# --- end-to-end: the real simulator and daemon ------------------------------------------

def read_truth(path: Path) -> list[dict[str, Any]]:
    """The round lines of a simulator truth file (event lines left out)."""
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            d = json.loads(line)
            if "seq" in d and "agents" in d:
                out.append(d)
    return out


@pytest.fixture(scope="session")
def warm_solver_cache() -> None:
    """Compile the daemon's compiled path into the shared numba cache once per test
    session (before the first daemon starts, so no test waits on it mid-way):
    :func:`subprocess_env` runs :func:`ensure_compiled`."""
    subprocess_env()


class Sim:
    """``uwb-sim`` on a pty at ``link`` (a symlink path), with a truth file."""

    def __init__(self, tmp: Path, *args: str, name: str = "hub") -> None:
        self.link = tmp / name
        self.truth = tmp / f"{name}.truth.jsonl"
        self.proc = Proc(sim_argv("--link", f"pty:{self.link}", "--truth", str(self.truth),
                                  *args), subprocess_env(), f"sim-{name}")

    def wait_ready(self) -> None:
        """Until the simulator says ``ready``."""
        self.proc.wait_line("ready")

    def wait_done(self, timeout_s: float = EVENT_TIMEOUT_S) -> None:
        """Until the run is over (``done`` line, process exited)."""
        self.proc.wait_line("done rounds=", timeout_s)
        self.proc.p.wait(timeout_s)

    def rounds(self) -> list[dict[str, Any]]:
        """Truth of every round made."""
        return read_truth(self.truth)

    def stop(self) -> int:
        """Stop and reap."""
        return self.proc.stop()


class Gateway:
    """``uwb-gateway run`` as a subprocess, with its own notify socket."""

    def __init__(self, tmp: Path, port: Path | str, gateway_id: str, *args: str,
                 watchdog_usec: int = 1_000_000, env: dict[str, str] | None = None) -> None:
        self.id = gateway_id
        self.notify = NotifySocket(_mkdir(tmp / f"notify-{gateway_id}"))
        env = subprocess_env({"NOTIFY_SOCKET": self.notify.address,
                              "WATCHDOG_USEC": str(watchdog_usec), **(env or {})})
        self.proc = Proc(gateway_argv("run", "--port", str(port), "--id", gateway_id, *args),
                         env, f"gateway-{gateway_id}")

    def wait_ready(self, timeout_s: float = 3 * EVENT_TIMEOUT_S) -> str:
        """The READY=1 message (start-up may include compiling the solver)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.notify._lock:
                for _, m in self.notify.messages:
                    if "READY=1" in m.split("\n"):
                        return m
            if self.proc.p.poll() is not None:
                break
            time.sleep(0.05)
        pytest.fail(f"{self.proc.name}: no READY=1; output:\n{self.proc.output()[-3000:]}")

    def stop(self) -> tuple[int, float]:
        """SIGTERM; returns (exit status, seconds until exit)."""
        t0 = time.monotonic()
        rc = self.proc.stop()
        dt = time.monotonic() - t0
        self.notify.close()
        return rc, dt


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def pose_errors(poses: list[dict[str, Any]], truth_by_seq: dict[int, dict[str, Any]]
                ) -> dict[str, list[float]]:
    """Position error (m) per agent of every valid pose matched to its truth by seq."""
    import numpy as np

    out: dict[str, list[float]] = {}
    for p in poses:
        t = truth_by_seq.get(p["seq"])
        if t is None:
            continue
        true_pos = {a["name"]: a["position_m"] for a in t["agents"]}
        for a in p["agents"]:
            if a["valid"] and None not in a["position"]:
                err = float(np.linalg.norm(np.subtract(a["position"], true_pos[a["name"]])))
                out.setdefault(a["name"], []).append(err)
    return out


def crlb_rms(body: Any, truths: list[dict[str, Any]], every: int = 5) -> dict[str, float]:
    """RMS over rounds of the per-agent CRLB position bound at the true poses, m."""
    import numpy as np

    from solver.api import Angles
    from solver.crlb import crlb

    acc: dict[str, list[float]] = {n: [] for n in body.agent_names}
    for t in truths[::every]:
        sigma = np.repeat(np.array([a["sigma_m"] for a in t["agents"]])[:, None],
                          body.n_anchors, axis=1)
        r = crlb(body, Angles(np.array(t["azimuth"]), np.array(t["polar"])), sigma)
        for k, n in enumerate(body.agent_names):
            acc[n].append(float(r.rmse_bound_m[k]))
    return {n: float(np.sqrt(np.mean(np.square(v)))) for n, v in acc.items()}
