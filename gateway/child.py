"""A child process whose output lines are collected by a thread.

Used by the daemon for its background compile (:mod:`gateway.first_start`), by the demo
to run the simulator and the daemon, and by the end-to-end tests for the same job. A
thread drains the combined stdout/stderr so the child never blocks on a full pipe, and
the lines stay available for readiness checks and error reports.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path


class ChildProcess:
    """Run ``argv`` with ``env`` (and ``cwd``), keeping every output line in :attr:`lines`."""

    def __init__(self, argv: list[str], env: dict[str, str], name: str, *,
                 cwd: str | Path | None = None) -> None:
        self.name = name
        self.argv = argv
        self.p = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                  cwd=None if cwd is None else str(cwd))
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._pump, name=f"pump-{name}", daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for raw in self.p.stdout:
            self.lines.append(raw.decode("utf-8", "replace").rstrip("\n"))

    def output(self) -> str:
        """All output so far."""
        return "\n".join(self.lines)

    def tail(self, n: int = 15) -> str:
        """The last ``n`` output lines."""
        return "\n".join(self.lines[-n:])

    def wait_line(self, needle: str, timeout_s: float) -> str | None:
        """The first output line containing ``needle``; None after ``timeout_s`` seconds
        or once the child has exited and all its output has been read."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if needle in line:
                    return line
            if self.p.poll() is not None and not self._t.is_alive():
                return None
            time.sleep(0.05)
        return None

    def signal(self, sig: int = signal.SIGTERM) -> None:
        """Send ``sig`` if the child is still running."""
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, wait up to ``timeout_s`` seconds, SIGKILL as a last resort.

        Returns:
            The child's exit status.
        """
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
