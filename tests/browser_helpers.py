"""A real headless Chromium driven through the DevTools protocol, for the view's tests.

The protocol runs over a pipe (``--remote-debugging-pipe``: Chromium reads commands on
its fd 3 and writes replies and events on fd 4, each a JSON text ended by a NUL byte),
so no debugging port is opened and no websocket client is needed: nothing beyond the
standard library. A reader thread files replies by id and keeps every event; console
errors, uncaught exceptions and failed loads come in as events and are collected.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

#: Flags that keep Chromium off the network (no Google services, updates, QUIC) and
#: working without a GPU or a sandbox (as root in a container).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync",
                  "--disable-default-apps", "--disable-extensions", "--mute-audio",
                  "--hide-scrollbars")
CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")


def find_or_install_chromium() -> str:
    """The Chromium executable; installed with apt-get when missing and running as root.

    Skips the calling test (with the reason) when there is none and it cannot be had.
    """
    for c in (*CANDIDATES, shutil.which("chromium") or ""):
        if c and os.access(c, os.X_OK):
            return c
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.skip("no Chromium (/usr/bin/chromium) and not root with apt-get to install it: "
                    "apt-get install chromium")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for argv in (["apt-get", "install", "-y", "--no-install-recommends", "chromium"],
                 ["apt-get", "update"],
                 ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]):
        r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=1200)
        if argv[1] == "install" and r.returncode == 0:
            break
    for c in CANDIDATES:
        if os.access(c, os.X_OK):
            return c
    pytest.skip(f"Chromium could not be installed with apt-get: {r.stderr.strip()[-500:]}")


def skip_unless_it_runs(exe: str) -> None:
    """Skip the calling test, with Chromium's own words, if it cannot render a page."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="uwb-chromium-") as profile:
        try:
            r = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                                "--dump-dom", "data:text/html,<p>ok</p>"],
                               capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as exc:
            pytest.skip(f"{exe} cannot run headless here: {exc}")
    if "<p>ok</p>" not in r.stdout:
        pytest.skip(f"{exe} cannot run headless here (exit {r.returncode}): "
                    f"{r.stderr.strip()[-500:]}")


def _high_pipe() -> tuple[int, int]:
    """A pipe whose ends are numbered 10 or more, so that moving them to fds 3 and 4 in
    the child cannot overwrite one with the other."""
    ends = []
    for fd in os.pipe():
        ends.append(fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10))
        os.close(fd)
    return ends[0], ends[1]


class Browser:
    """One headless Chromium with one page, driven over the DevTools pipe.

    Args:
        exe: the Chromium executable.
        profile: a fresh, empty directory for ``--user-data-dir``.
        width, height: the viewport, CSS pixels (device scale 1).
    """

    def __init__(self, exe: str, profile: Path, width: int = 1400, height: int = 1000) -> None:
        cmd_r, self._cmd_w = _high_pipe()   # we write commands; Chromium reads them (fd 3)
        self._evt_r, evt_w = _high_pipe()   # Chromium writes (fd 4); we read
        self.log_path = profile.parent / f"{profile.name}.stderr.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in close()
        argv = [exe, *CHROMIUM_FLAGS, "--remote-debugging-pipe",
                f"--user-data-dir={profile}", f"--window-size={width},{height}",
                "about:blank"]
        # bash (dash only knows fds 0-9) moves our pipe ends to fds 3 and 4, where
        # Chromium expects them.
        self.proc = subprocess.Popen(
            ["/bin/bash", "-c", f'exec "$0" "$@" 3<&{cmd_r} 4>&{evt_w} {cmd_r}<&- {evt_w}>&-',
             *argv], pass_fds=(cmd_r, evt_w), stdin=subprocess.DEVNULL,
            stdout=self._log, stderr=self._log)
        os.close(cmd_r)
        os.close(evt_w)
        self._next_id = 0
        self._replies: dict[int, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, name="cdp-reader", daemon=True)
        self._reader.start()
        self.session = ""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget",
                                 {"targetId": target, "flatten": True})["sessionId"]
        for method in ("Runtime.enable", "Log.enable", "Page.enable"):
            self.call(method)
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._evt_r, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self._cv:
                    self._cv.notify_all()
                return
            buf += chunk
            *messages, buf = buf.split(b"\0")
            with self._cv:
                for m in messages:
                    d = json.loads(m)
                    if "id" in d:
                        self._replies[d["id"]] = d
                    else:
                        self.events.append(d)
                self._cv.notify_all()

    def call(self, method: str, params: dict[str, Any] | None = None,
             timeout_s: float = 60.0) -> dict[str, Any]:
        """Send a command (to the page once attached) and return its result.

        Raises:
            AssertionError: Chromium answered with an error or not in time.
        """
        with self._cv:
            self._next_id += 1
            n = self._next_id
        msg: dict[str, Any] = {"id": n, "method": method, "params": params or {}}
        if self.session and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while n not in self._replies:
                left = deadline - time.monotonic()
                assert left > 0 and self.proc.poll() is None, (
                    f"no reply to {method}; Chromium's log:\n{self.stderr()[-2000:]}")
                self._cv.wait(min(left, 0.5))
            reply = self._replies.pop(n)
        assert "error" not in reply, f"{method}: {reply['error']}"
        return dict(reply.get("result", {}))

    def evaluate(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression in the page.

        Raises:
            AssertionError: the expression threw.
        """
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": True})
        assert "exceptionDetails" not in r, f"{expression}: {r['exceptionDetails']}"
        return r["result"].get("value")

    def navigate(self, url: str) -> None:
        """Open ``url`` in the page and wait for its load event."""
        self.call("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", 30.0)

    def wait_for(self, expression: str, timeout_s: float) -> Any:
        """Poll ``expression`` until it is truthy; its value.

        Raises:
            AssertionError: still falsy after ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            v = self.evaluate(expression)
            if v:
                return v
            assert time.monotonic() < deadline, f"still false after {timeout_s} s: {expression}"
            time.sleep(0.2)

    def screenshot(self, path: Path) -> bytes:
        """A PNG of the viewport, also written to ``path``."""
        png = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(png)
        return png

    def console_errors(self) -> list[str]:
        """Console errors, uncaught exceptions and failed loads reported so far."""
        out = []
        with self._cv:
            events = list(self.events)
        for e in events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(f"exception: {d.get('exception', {}).get('description') or d}")
            elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in (
                    "error", "assert"):
                out.append("console." + p["type"] + ": " + " ".join(
                    str(a.get("value", a.get("description"))) for a in p.get("args", [])))
            elif e.get("method") == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        return out

    def stderr(self) -> str:
        """Chromium's own output so far."""
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self) -> None:
        """Close the browser, reap it, join the reader, close every descriptor."""
        try:
            if self.proc.poll() is None:
                self.call("Browser.close", timeout_s=10.0)
        except (AssertionError, OSError):
            pass  # it went away by itself: killed below
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(15)
        os.close(self._cmd_w)
        self._reader.join(15)
        os.close(self._evt_r)
        self._log.close()
