"""Links with real ptys, sockets and files; the uwb-sim CLI as a subprocess."""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from sim_helpers import REPO, decode_stream, sim_command, sim_env, stop_process, wait_for

from drivers.decoder import StreamDecoder, decode_all
from drivers.protocol import RangingRound
from drivers.transport import open_transport
from sim_device.errors import LinkError
from sim_device.faults import FaultConfig
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.links import FileLink, PtyLink, TcpLink, open_link
from solver.body import builtin_body
from solver.kinematics import positions


def _read_fd(fd: int, want: int, timeout_s: float = 10.0) -> bytes:
    """Read from a (non-blocking) fd until ``want`` bytes arrived or the timeout passes."""
    out = bytearray()
    end = time.monotonic() + timeout_s
    while len(out) < want:
        left = end - time.monotonic()
        if left <= 0:
            break
        r, _, _ = select.select([fd], [], [], min(left, 0.2))
        if r:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                continue
            if not chunk:
                break
            out += chunk
    return bytes(out)


def _open_reader(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)


# --- pty -------------------------------------------------------------------------------

def test_pty_link_carries_the_stream_to_a_reader(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    hub = SimulatedHub(SimConfig(seed=50))
    data, truths = hub.stream(40)
    with PtyLink(path) as link:
        assert path.is_symlink() and os.readlink(path) == link.tty_name
        assert link.tty_name.startswith("/dev/pts/")
        fd = _open_reader(path)
        try:
            link.write(data)
            got = _read_fd(fd, len(data))
        finally:
            os.close(fd)
    assert got == data
    assert not path.exists() and not path.is_symlink()  # close removes the symlink
    d = decode_stream(got, hub, truths)
    assert len(d.ranges) == 40


def test_pty_unplug_removes_the_path_and_replug_brings_it_back(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    with PtyLink(path) as link:
        fd = _open_reader(path)
        try:
            link.write(b"\x01\x02\x00")
            assert _read_fd(fd, 3) == b"\x01\x02\x00"
            link.unplug()
            assert not path.is_symlink() and not link.plugged
            # the reader's descriptor is hung up: EOF or EIO, as for a pulled adapter
            r, _, _ = select.select([fd], [], [], 5.0)
            assert r
            with contextlib.suppress(OSError):
                assert os.read(fd, 10) == b""
            link.write(b"lost while unplugged\x00")
            assert link.bytes_dropped == 21
        finally:
            os.close(fd)
        link.replug()
        assert path.is_symlink() and os.readlink(path) == link.tty_name
        fd = _open_reader(path)
        try:
            link.write(b"\x05\x00")
            assert _read_fd(fd, 2) == b"\x05\x00"
        finally:
            os.close(fd)


def test_pty_never_blocks_when_nobody_reads(tmp_path: Path) -> None:
    with PtyLink(tmp_path / "hub0") as link:
        for _ in range(64):
            link.write(b"\x11" * 16384)
        assert link.bytes_dropped > 0 and link.bytes_written > 0
        assert link.bytes_written + link.bytes_dropped == 64 * 16384


def test_pty_reader_may_close_and_reopen(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    with PtyLink(path) as link:
        for k in range(3):
            fd = _open_reader(path)
            try:
                msg = bytes([k + 1]) * 10 + b"\x00"
                link.write(msg)
                assert _read_fd(fd, len(msg)) == msg
            finally:
                os.close(fd)


def test_pty_refuses_to_replace_a_real_file(tmp_path: Path) -> None:
    p = tmp_path / "precious"
    p.write_text("keep me")
    with pytest.raises(LinkError, match="exists and is not a symlink"):
        PtyLink(p)
    assert p.read_text() == "keep me"
    with pytest.raises(LinkError, match="does not exist"):
        PtyLink(tmp_path / "no" / "such" / "dir" / "hub0")
    stale = tmp_path / "stale"
    stale.symlink_to("/dev/pts/does-not-exist")
    with PtyLink(stale) as link:  # a stale symlink of a crashed run is replaced
        assert os.readlink(stale) == link.tty_name


def test_driver_transport_follows_unplug_and_replug(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    states: list[str] = []
    hub = SimulatedHub(SimConfig(seed=51))
    data, _ = hub.stream(30)
    with PtyLink(path) as link:
        tr = open_transport(str(path), on_state=states.append, backoff_min_s=0.05,
                            backoff_max_s=0.2)
        try:
            dec = StreamDecoder()
            link.write(data)
            frames = []
            assert wait_for(lambda: frames.extend(dec.feed(tr.read(0.2))) or len(frames) >= 31)
            link.unplug()
            assert wait_for(lambda: tr.read(0.1) == b"" and tr.state == "absent")
            link.replug()
            assert wait_for(lambda: tr.read(0.1) == b"" and tr.state == "connected")
            link.write(data[:200])
            got = bytearray()
            assert wait_for(lambda: got.extend(tr.read(0.1)) or len(got) >= 200)
        finally:
            tr.close()
    assert states[:3] == ["connected", "absent", "connected"]


# --- tcp and file ----------------------------------------------------------------------

def test_tcp_link_serves_socket_urls_on_loopback() -> None:
    hub = SimulatedHub(SimConfig(seed=52))
    data, truths = hub.stream(30)
    with TcpLink(0) as link:
        assert link.description == f"tcp: 127.0.0.1:{link.port}" and link.port > 0
        link.write(b"nobody hears this\x00")
        assert link.bytes_dropped == 18
        port = serial.serial_for_url(f"socket://127.0.0.1:{link.port}", timeout=0.5)
        try:
            link.wait_reader(lambda: False)
            assert link.n_clients == 1
            link.write(data)
            got = bytearray()
            assert wait_for(lambda: got.extend(port.read(65536)) or len(got) >= len(data))
        finally:
            port.close()
    assert bytes(got) == data
    assert len(decode_stream(bytes(got), hub, truths).ranges) == 30


def test_tcp_listens_only_on_loopback() -> None:
    with TcpLink(0) as link:
        assert link._server is not None
        assert link._server.getsockname()[0] == "127.0.0.1"
        with socket.create_connection(("127.0.0.1", link.port), timeout=2):
            pass


def test_file_link_and_bad_specs(tmp_path: Path) -> None:
    with open_link(f"file:{tmp_path / 'cap.bin'}") as link:
        assert isinstance(link, FileLink) and not link.realtime_default
        link.write(b"abc")
    assert (tmp_path / "cap.bin").read_bytes() == b"abc"
    for spec, match in (("usb:/dev/x", "expected one of pty:"), ("pty:", "nothing after"),
                        ("tcp:http", "not a number"), ("tcp:70000", "0..65535"),
                        (f"file:{tmp_path}/no/x", "cannot create")):
        with pytest.raises(LinkError, match=match):
            open_link(spec)


def test_serial_link_errors_name_the_device(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="serial:/nonexistent/tty: cannot open"):
        open_link("serial:/nonexistent/tty")


# --- the CLI ---------------------------------------------------------------------------

def test_cli_capture_equals_the_python_api_and_writes_truth(tmp_path: Path) -> None:
    cap, truth = tmp_path / "cap.bin", tmp_path / "truth.jsonl"
    out = subprocess.run(
        sim_command("--link", f"file:{cap}", "--rounds", "150", "--seed", "3", "--truth",
                    str(truth), "--reboot-at", "0.8", "--body", "paper_arm"),
        env=sim_env(), cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[:3] == [f"file: {cap}", f"truth: {truth}", "ready"]
    assert lines[-1].startswith("done rounds=150 ")
    api, _ = SimulatedHub(SimConfig(seed=3, faults=FaultConfig(reboot_at=(0.8,)))).stream(150)
    assert cap.read_bytes() == api
    recs = [json.loads(x) for x in truth.read_text().splitlines()]
    assert recs[0]["event"] == "start" and recs[0]["agent_names"] == ["elbow", "wrist"]
    events = [r["event"] for r in recs if "event" in r]
    assert events == ["start", "reboot_start", "reboot"]
    rounds = [r for r in recs if "event" not in r]
    assert len(rounds) == 150
    frames, counters = decode_all(cap.read_bytes())
    assert counters["hub_reboots"] == 1
    by_seq = {(r["boot"], r["seq"]): r for r in rounds}
    body = builtin_body("paper_arm")
    boot = 0
    for f in frames:
        boot += f.reboot
        if isinstance(f.frame, RangingRound):
            r = by_seq[(boot, f.frame.seq)]
            assert r["hub_time"] == f.frame.hub_time
            assert [a["radio_id"] for a in r["agents"]] == [1, 2]
            assert [a["name"] for a in r["agents"]] == ["elbow", "wrist"]
            assert [a["quality"] for a in r["agents"]] == [list(b.qualities)
                                                            for b in f.frame.agents]
            assert [a["tx_time"] for a in r["agents"]] == [b.tx_time for b in f.frame.agents]
    r = rounds[10]
    assert set(r) == {"round", "boot", "seq", "hub_time", "hub_time_s", "t_s", "azimuth",
                      "polar", "agents", "clocks", "faults", "delivered", "lost"}
    assert set(r["agents"][0]) == {"name", "radio_id", "group", "azimuth", "polar",
                                   "position_m", "blink_t_s", "tx_time", "range_offset_m",
                                   "sigma_m", "distances_m", "quality", "nlos", "missed",
                                   "shadowed", "nlos_bias_m"}
    assert set(r["clocks"]) == {"elbow", "wrist"}
    assert [a["group"] for a in r["agents"]] == ["elbow", "wrist"]
    assert set(r["clocks"]["elbow"]) == {"offset_s", "rate_ppm"}
    assert r["azimuth"] == [a["azimuth"] for a in r["agents"]]
    # the wrist position is the chain at the wrist's blink instant; the elbow's row is
    # the chain at the elbow's (1 ms earlier), so mixing them is off by ≤ 1 ms of motion
    pos = np.array([a["position_m"] for a in r["agents"]])
    p = positions(body, np.array(r["azimuth"]), np.array(r["polar"]))
    assert np.linalg.norm(p[0] - pos[0]) < 1e-7
    assert np.linalg.norm(p[1] - pos[1]) < 0.01
    d = np.linalg.norm(pos[:, None] - body.anchor_positions[None], axis=-1)
    np.testing.assert_allclose(d, [a["distances_m"] for a in r["agents"]], atol=1e-7)
    # a truth file replays as a motion file
    replay = subprocess.run(
        sim_command("--link", f"file:{tmp_path / 'replay.bin'}", "--rounds", "20",
                    "--motion-file", str(truth), "--truth", str(tmp_path / "t2.jsonl")),
        env=sim_env(), cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert replay.returncode == 0, replay.stderr
    t2 = [json.loads(x) for x in (tmp_path / "t2.jsonl").read_text().splitlines()[1:]]
    assert abs(t2[5]["azimuth"][0] - rounds[5]["azimuth"][0]) < 0.01


def test_cli_pty_ready_protocol_unplug_replug_and_sigterm(tmp_path: Path) -> None:
    path, truth = tmp_path / "hub0", tmp_path / "truth.jsonl"
    proc = subprocess.Popen(
        sim_command("--link", f"pty:{path}", "--truth", str(truth), "--unplug-at", "0.6",
                    "--unplug-for", "0.6", "--seed", "4"),
        env=sim_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == f"pty: {path}\n"
        assert proc.stdout.readline() == f"truth: {truth}\n"
        assert proc.stdout.readline() == "ready\n"
        assert path.is_symlink()
        fd = _open_reader(path)
        try:
            got = _read_fd(fd, 2000, timeout_s=20)
        finally:
            os.close(fd)
        assert len(got) >= 2000
        assert proc.stdout.readline() == "event: unplug\n"
        assert not path.is_symlink()
        assert proc.stdout.readline() == "event: replug\n"
        assert proc.stdout.readline() == f"pty: {path}\n"
        assert path.is_symlink()
        fd = _open_reader(path)
        try:
            again = _read_fd(fd, 500, timeout_s=20)
        finally:
            os.close(fd)
        frames, _ = decode_all(again[again.index(b"\x00") + 1:])
        assert any(isinstance(f.frame, RangingRound) for f in frames)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        assert proc.stdout.readline().startswith("done rounds=")
        assert not path.exists() and not path.is_symlink()
        events = [json.loads(x).get("event") for x in truth.read_text().splitlines()]
        assert [e for e in events if e] == ["start", "unplug", "replug"]
    finally:
        stop_process(proc)


def test_cli_sigint_exits_cleanly(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    proc = subprocess.Popen(sim_command("--link", f"pty:{path}"), env=sim_env(), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == f"pty: {path}\n"
        assert proc.stdout.readline() == "ready\n"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
        assert not path.is_symlink()
    finally:
        stop_process(proc)


@pytest.mark.parametrize(("args", "message"), [
    (["--link", "usb:x"], "expected one of pty:"),
    (["--link", "file:/tmp/x.bin", "--body", "torso"], "no built-in body 'torso'"),
    (["--link", "file:/tmp/x.bin", "--rate", "0"], "rate_hz"),
    (["--link", "file:/tmp/x.bin", "--nlos-prob", "2"], "nlos_prob"),
    (["--link", "file:/tmp/x.bin", "--motion-file", "/nonexistent.csv"], "cannot read motion"),
    (["--link", "file:/tmp/x.bin", "--fault-at", "gremlin@1"], "unknown fault"),
])
def test_cli_errors_exit_2_with_a_clear_message(args: list[str], message: str) -> None:
    out = subprocess.run(sim_command(*args, "--rounds", "1"), env=sim_env(), cwd=REPO,
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2
    assert message in out.stderr


def test_cli_help_explains_the_options() -> None:
    out = subprocess.run(sim_command("--help"), env=sim_env(), cwd=REPO, capture_output=True,
                         text=True, timeout=60, check=False)
    assert out.returncode == 0
    for word in ("--link", "pty:PATH", "--truth", "--clock-case", "--flip-bits", "--reboot-at",
                 "--unplug-at", "examples:"):
        assert word in out.stdout


def test_cli_survives_a_parent_that_stops_reading_stdout(tmp_path: Path) -> None:
    path = tmp_path / "hub0"
    proc = subprocess.Popen(sim_command("--link", f"pty:{path}", "--unplug-at", "0.5",
                                        "--unplug-for", "0.5"),
                            env=sim_env(), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == f"pty: {path}\n"
        proc.stdout.close()  # the event lines that follow hit a broken pipe
        # the unplug and the replug happen; their stdout lines go nowhere
        assert wait_for(lambda: not path.is_symlink(), timeout_s=20, step_s=0.005)
        assert wait_for(lambda: path.is_symlink() or proc.poll() is not None, timeout_s=20)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        assert not path.is_symlink()
    finally:
        stop_process(proc)
