"""``uwb-gateway decode`` on a live serial device (a real pty behind a stable symlink)."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from drivers_helpers import PtyHub

DATA = Path(__file__).resolve().parent / "data"
ROOT = DATA.parents[1]
PATIENCE_S = 20.0


def _start(*args: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", "decode", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT,
    )


def _wait_for_stderr(proc: subprocess.Popen[bytes], text: bytes) -> bytes:
    assert proc.stderr is not None
    seen = b""
    deadline = time.monotonic() + PATIENCE_S
    fd = proc.stderr.fileno()
    while text not in seen:
        left = deadline - time.monotonic()
        assert left > 0 and proc.poll() is None, f"no {text!r} on stderr: {seen!r}"
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            seen += os.read(fd, 4096)
    return seen


def test_decode_a_serial_device_until_idle(tmp_path: Path) -> None:
    hub = PtyHub(str(tmp_path / "usb-UWB_hub-if00"))
    proc = _start(hub.link, "--baud", "115200", "--max-idle", "1.0")
    try:
        _wait_for_stderr(proc, b"connected")
        capture = (DATA / "capture.bin").read_bytes()
        # a leading 0x00 (a hub's flush): the decoder resynchronises on it after opening
        hub.write(b"\x00" + capture)
        out, err = proc.communicate(timeout=PATIENCE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        hub.close()
    assert proc.returncode == 0, err
    expected = (DATA / "capture.jsonl").read_text().splitlines()
    lines = out.decode().splitlines()
    assert lines[:-1] == expected[:-1]  # every intact frame, in order
    got = json.loads(lines[-1])["counters"]
    want = json.loads(expected[-1])["counters"]
    assert got == dict(want, bytes=want["bytes"] + 1)


def test_decode_stops_on_ctrl_c_and_prints_counters(tmp_path: Path) -> None:
    hub = PtyHub(str(tmp_path / "hub"))
    proc = _start(hub.link)
    try:
        _wait_for_stderr(proc, b"connected")
        hub.write(b"\x00" + (DATA / "valid_status.bin").read_bytes())
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout.fileno()], [], [], PATIENCE_S)
        assert ready  # the frame line is flushed at once on a live source
        first = proc.stdout.readline()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=PATIENCE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        hub.close()
    assert proc.returncode == 0
    assert json.loads(first)["type_name"] == "HUB_STATUS"
    counters = json.loads(out.decode().splitlines()[-1])["counters"]
    assert counters["hub_status"] == 1 and counters["frames"] == 1
