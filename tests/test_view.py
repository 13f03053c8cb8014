"""``uwb-gateway view``: the model (coalescing, health, body), the HTTP/SSE server on a
real Zenoh session, the command line, and the page in a real headless Chromium fed by
the real daemon on the simulated hub."""

from __future__ import annotations

import http.client
import io
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from gateway_helpers import (  # noqa: F401 - zenoh_runtime, warm_solver_cache: fixtures
    EVENT_TIMEOUT_S,
    REPO,
    Gateway,
    Proc,
    Sim,
    endpoint,
    free_port,
    gateway_argv,
    open_test_session,
    subprocess_env,
    warm_solver_cache,
    zenoh_runtime,
)

from gateway.client import SampleError, parse_info_body, parse_pose, parse_status
from gateway.config import default_config
from gateway.view.model import ViewModel, health_from_status
from gateway.view.server import ViewError, ViewServer, asset, parse_http_address
from gateway.zenoh_io import client_config

#: Where the browser test keeps its screenshots (ignored by git).
ARTIFACTS = REPO / "tests" / "artifacts"


def pose_json(gid: str, seq: int, wrist_x: float = 0.1, *, valid: bool = True) -> str:
    """A schema-valid pose of the paper arm."""
    return json.dumps({
        "gateway": gid, "seq": seq, "hub_time": seq * 0.01, "time": 1.7e9 + seq * 0.01,
        "agents": [
            {"id": 1, "name": "elbow", "position": [0.0, 0.3, 0.0], "azimuth": 1.57,
             "polar": 1.57, "valid": True, "position_std": 0.01},
            {"id": 2, "name": "wrist", "position": [wrist_x, 0.55, 0.1], "azimuth": 1.4,
             "polar": 1.6, "valid": valid, "position_std": 0.02},
        ],
        "offsets": {}, "iterations": 3, "converged": True, "status": "ok",
        "latency_us": 400.0,
    })


def status_json(gid: str, **extra: Any) -> str:
    """A status with the fields the health panel reads."""
    d: dict[str, Any] = {
        "gateway": gid, "time": 1.7e9, "uptime_s": 12.5, "period_s": 0.01,
        "serial": {"state": "connected", "port": "/dev/ttyACM0", "last_error": None,
                   "bytes_per_s": 12500.0, "line_use": 0.11},
        "rounds": {"skipped": 3, "deadline_misses": 1, "keeping_up": True},
        "ranges": {"rounds": 100, "missing": 4, "implausible": 1, "clock_rejects": 0,
                   "tx_invalid": 0, "unknown_agents": 2, "reboots": 0},
        "range_errors": 1,
        "latency_us": {"p50": 410.0, "p99": 900.5},
        "decoder_errors": {"crc_error": 2, "cobs_error": 0},
        "seq_gaps": 5, "hub_reboots": 0,
        "hub": {"n_anchors": 4, "anchors_healthy": [0, 1, 3], "blinks_lost": 7,
                "temperature_c": 31.5, "age_s": 0.4},
    }
    d.update(extra)
    return json.dumps(d)


def info_json(gid: str = "t1") -> str:
    """The daemon's info reply for the default configuration."""
    return json.dumps({"version": "0", "gateway": gid, "config": default_config().to_dict(),
                       "status": None})


# --- the model -------------------------------------------------------------------------

def test_poses_are_coalesced_into_the_newest() -> None:
    m = ViewModel()
    sent: dict[str, tuple[int, int, int, int]] = {}
    for seq in range(500):
        m.on_pose("uwb/a/pose", parse_pose(pose_json("a", seq, wrist_x=seq / 1000)))
    frame = m.frame_since(sent)
    assert frame is not None
    (item,) = frame["gateways"]
    assert item["id"] == "a" and item["poses"] == 500 and item["alive"] is True
    assert item["pose"]["seq"] == 499
    assert item["pose"]["agents"][1]["position"] == (0.499, 0.55, 0.1)
    assert m.frame_since(sent) is None  # nothing new: nothing pushed
    m.on_status("uwb/a/status", parse_status(status_json("a")))
    frame = m.frame_since(sent)
    assert frame is not None and "pose" not in frame["gateways"][0]
    assert frame["gateways"][0]["health"]["serial_state"] == "connected"
    # A second browser connection starts from nothing and gets everything once.
    other: dict[str, tuple[int, int, int, int]] = {}
    full = m.frame_since(other)
    assert full is not None and {"pose", "health"} <= set(full["gateways"][0])
    assert "body" not in full["gateways"][0]  # not fetched yet: the page says so
    m.set_body("a", parse_info_body(info_json("a")))
    for conn in (sent, other):
        frame = m.frame_since(conn)
        assert frame is not None and frame["gateways"][0]["body"]["name"] == "paper_arm"
        assert "pose" not in frame["gateways"][0]


def test_malformed_samples_alone_are_pushed() -> None:
    m = ViewModel()
    sent: dict[str, tuple[int, int, int, int]] = {}
    assert m.frame_since(sent) is None
    v = m.version
    m.set_malformed(3, "uwb/x/pose: agents: missing")
    assert m.wait(v, 0.0) != v  # wakes the pushers
    frame = m.frame_since(sent)
    assert frame == {"gateways": [], "malformed": 3,
                     "last_malformed": "uwb/x/pose: agents: missing"}
    assert m.frame_since(sent) is None


def test_gateways_are_kept_apart_and_a_restart_refetches_the_body() -> None:
    m = ViewModel()
    m.on_pose("uwb/left/pose", parse_pose(pose_json("left", 1)))
    m.on_pose("uwb/right/pose", parse_pose(pose_json("right", 7)))
    m.set_body("left", {"name": "b", "anchors": [], "joints": [], "agents": []})
    assert m.gateways_without_body() == ["right"]
    frame = m.frame_since({})
    assert frame is not None
    assert [(g["id"], g["pose"]["seq"]) for g in frame["gateways"]] == [("left", 1), ("right", 7)]
    m.on_liveliness("uwb/left", False)
    assert m.gateways_without_body() == ["right"]  # gone: nobody to ask
    m.on_liveliness("uwb/left", True)
    assert m.gateways_without_body() == ["left", "right"]  # back: maybe another body


def test_health_picks_the_panel_figures_from_a_status() -> None:
    h = health_from_status(parse_status(status_json("a")))
    assert h["serial_state"] == "connected" and h["serial_port"] == "/dev/ttyACM0"
    assert h["round_rate_hz"] == pytest.approx(100.0)
    assert (h["serial_bytes_per_s"], h["serial_line_use"]) == (12500.0, 0.11)
    assert (h["latency_p50_us"], h["latency_p99_us"]) == (410.0, 900.5)
    assert (h["skipped"], h["deadline_misses"], h["keeping_up"]) == (3, 1, True)
    assert h["rejected_ranges"] == 4 + 1 + 2 + 1  # missing, implausible, unknown, refused
    assert h["frame_errors"] == 2 and h["seq_gaps"] == 5
    assert h["hub"] == {"n_anchors": 4, "anchors_healthy": [0, 1, 3], "blinks_lost": 7,
                        "temperature_c": 31.5, "age_s": 0.4}


def test_health_ignores_free_form_fields_of_the_wrong_type() -> None:
    h = health_from_status(parse_status(status_json(
        "a", period_s="fast", latency_us=[1, 2], ranges="none", range_errors=True,
        hub={"n_anchors": -1, "anchors_healthy": [0, "x", 2], "temperature_c": "hot"})))
    assert h["round_rate_hz"] is None and h["latency_p50_us"] is None
    assert h["rejected_ranges"] is None
    assert h["hub"]["n_anchors"] is None and h["hub"]["anchors_healthy"] == [0, 2]
    assert h["hub"]["temperature_c"] is None
    bare = health_from_status(parse_status('{"gateway": "a", "time": 1}'))
    assert bare["serial_state"] is None and bare["hub"] is None and bare["skipped"] is None


def test_body_from_the_info_reply() -> None:
    body = parse_info_body(info_json())
    assert body["name"] == "paper_arm"
    assert [a["name"] for a in body["anchors"]] == ["R1", "R2", "R3", "R4"]
    assert body["joints"] == [{"name": "left_shoulder", "position": [0.0, 0.0, 0.0]}]
    assert [(a["name"], a["parent"]) for a in body["agents"]] == [
        ("elbow", "left_shoulder"), ("wrist", "elbow")]
    assert body["agents"][0]["length_m"] == pytest.approx(0.30)


@pytest.mark.parametrize(("payload", "message"), [
    ("nope", "info: not JSON"),
    ('{"config": {}}', "no config.body"),
    ('{"config": {"body": {"anchors": [{"name": "R1", "position_m": [0, 1]}]}}}',
     "body.anchors[0].position_m"),
    ('{"config": {"body": {"agents": [{"name": "e", "parent": "s", "length_m": -1}]}}}',
     "body.agents[0].length_m"),
    ('{"config": {"body": {"joints": [{"position_m": [0, 0, 0]}]}}}', "body.joints[0].name"),
])
def test_a_bad_info_reply_names_the_field(payload: str, message: str) -> None:
    with pytest.raises(SampleError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_info_body(payload)


def test_http_address_and_assets() -> None:
    assert parse_http_address("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http_address("[::1]:0") == ("::1", 0)
    for bad in ("8080", "127.0.0.1", "host:port", "127.0.0.1:70000", ":80"):
        with pytest.raises(ViewError, match="expected HOST:PORT"):
            parse_http_address(bad)
    assert b"/static/view.js" in asset("index.html")
    for name in ("view.js", "view.css"):
        assert asset(name)
    for bad in ("../server.py", ".hidden", "nope.js"):
        with pytest.raises(FileNotFoundError):
            asset(bad)


# --- the server on a real Zenoh session -------------------------------------------------

@pytest.fixture
def fake_gateway() -> Iterator[tuple[str, Any]]:
    """A Zenoh peer acting as gateway ``t1``: answers ``info``; the test puts samples."""
    ep = endpoint(free_port())
    s = open_test_session(listen=[ep])
    q = s.declare_queryable("uwb/t1/info", lambda query: query.reply("uwb/t1/info", info_json()))
    try:
        yield ep, s
    finally:
        q.undeclare()
        s.close()


def _get(port: int, path: str) -> tuple[int, str, bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return r.status, r.getheader("Content-Type") or "", r.read()
    finally:
        c.close()


def _wait_state(port: int, pred: Any) -> dict[str, Any]:
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while True:
        state = json.loads(_get(port, "/api/state")[2])
        if pred(state):
            return state
        assert time.monotonic() < deadline, f"state never matched: {state}"
        time.sleep(0.1)


def test_server_serves_the_page_and_pushes_validated_samples(
        fake_gateway: tuple[str, Any]) -> None:
    ep, peer = fake_gateway
    conf = client_config(connect=[ep], shared_memory=False)
    with ViewServer("127.0.0.1", 0, ["t1"], conf, max_hz=50) as view:
        view.start()
        status, ctype, body = _get(view.port, "/")
        assert status == 200 and ctype.startswith("text/html") and b"view.js" in body
        assert _get(view.port, "/static/view.js")[:2] == (200, "text/javascript; charset=utf-8")
        assert _get(view.port, "/static/../server.py")[0] == 404
        assert _get(view.port, "/nothing")[0] == 404
        # Poses from the peer, one of them malformed: counted and skipped, not shown.
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while not json.loads(_get(view.port, "/api/state")[2])["gateways"]:
            peer.put("uwb/t1/pose", pose_json("t1", 1))
            assert time.monotonic() < deadline, "the view never saw the peer's pose"
            time.sleep(0.1)
        peer.put("uwb/t1/pose", '{"gateway": "t1", "seq": "one"}')
        peer.put("uwb/t1/status", status_json("t1"))
        for seq in range(2, 40):
            peer.put("uwb/t1/pose", pose_json("t1", seq))
        state = _wait_state(view.port, lambda s: s["gateways"]["t1"]["seq"] == 39
                            and s["gateways"]["t1"]["body"] and s["malformed"] == 1)
        assert state["last_malformed"] == "uwb/t1/pose: agents: missing"
        assert state["client_errors"] == []
        # The SSE stream: the first frame carries everything, newest pose only.
        c = http.client.HTTPConnection("127.0.0.1", view.port, timeout=10)
        c.request("GET", "/events")
        r = c.getresponse()
        assert r.getheader("Content-Type") == "text/event-stream"
        line = b""
        while not line.startswith(b"data: "):
            line = r.fp.readline()
        frame = json.loads(line[len(b"data: "):])
        (gw,) = frame["gateways"]
        assert gw["pose"]["seq"] == 39 and gw["body"]["name"] == "paper_arm"
        assert gw["health"]["skipped"] == 3 and frame["malformed"] == 1
        peer.put("uwb/t1/pose", pose_json("t1", 40))
        line = b""
        while not line.startswith(b"data: "):
            line = r.fp.readline()
        frame = json.loads(line[len(b"data: "):])
        assert frame["gateways"][0]["pose"]["seq"] == 40 and "body" not in frame["gateways"][0]
        # close() with the stream still open: it must end it and join every thread.
    r.close()
    c.close()


def test_a_foreign_host_header_is_refused_on_loopback(fake_gateway: tuple[str, Any]) -> None:
    conf = client_config(connect=[fake_gateway[0]], shared_memory=False)
    with ViewServer("127.0.0.1", 0, ["*"], conf) as view:
        view.start()
        for host, status in ((f"localhost:{view.port}", 200), (f"127.0.0.1:{view.port}", 200),
                             (f"evil.example:{view.port}", 403), ("127.0.0.1:1", 403)):
            c = http.client.HTTPConnection("127.0.0.1", view.port, timeout=10)
            c.request("GET", "/api/state", headers={"Host": host})
            r = c.getresponse()
            r.read()
            c.close()
            assert r.status == status, host


def test_the_page_reports_its_errors_to_the_server(fake_gateway: tuple[str, Any]) -> None:
    conf = client_config(connect=[fake_gateway[0]], shared_memory=False)
    with ViewServer("127.0.0.1", 0, ["*"], conf) as view:
        view.start()
        c = http.client.HTTPConnection("127.0.0.1", view.port, timeout=10)
        c.request("POST", "/api/client-error", body=b"error: boom at view.js:1")
        assert c.getresponse().status == 204
        c.close()
        assert view.state()["client_errors"] == ["error: boom at view.js:1"]


def test_an_address_in_use_is_a_clear_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ViewError, match=f"127.0.0.1:{port}/ is in use"):
            ViewServer("127.0.0.1", port, ["*"], client_config(shared_memory=False))


def test_zenoh_session_of_the_view(tmp_path: Path) -> None:
    from gateway.cli.view import view_zenoh_config

    default = view_zenoh_config(None, None, None, None)
    assert json.loads(default.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(default.get_json("listen/endpoints")) == []
    assert json.loads(default.get_json("scouting/multicast/enabled")) is False
    assert json.loads(default.get_json("transport/shared_memory/enabled")) is False
    f = tmp_path / "z.json5"
    f.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:9"]},'
                 ' scouting: {multicast: {enabled: true}}}')
    conf = view_zenoh_config(str(f), None, None, None)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False  # never on
    conf = view_zenoh_config(str(f), "peer", None, ["tcp/127.0.0.1:10"])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:10"]


def test_cli_refuses_a_busy_port_and_a_bad_address() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(gateway_argv("view", "--http", f"127.0.0.1:{port}", "--connect",
                                        endpoint(free_port())),
                           capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert r.returncode == 2 and "is in use" in r.stderr, r.stderr
    r = subprocess.run(gateway_argv("view", "--http", "localhost"), capture_output=True,
                       text=True, timeout=60, env=subprocess_env())
    assert r.returncode == 2 and "expected HOST:PORT" in r.stderr, r.stderr


def test_demo_view_on_a_busy_port_fails_before_starting_anything() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(gateway_argv("demo", "--view", f"127.0.0.1:{port}"),
                           capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert r.returncode == 2 and f"127.0.0.1:{port}/ is in use" in r.stderr, r.stderr
    assert "simulated hub" not in r.stdout


def test_cli_stops_cleanly_on_sigterm() -> None:
    port = free_port()
    p = Proc(gateway_argv("view", "--http", f"127.0.0.1:{port}", "--connect",
                          endpoint(free_port())), subprocess_env(), "view")
    p.wait_line("serving http://127.0.0.1:")
    assert _get(port, "/")[0] == 200
    assert p.stop() == 0
    assert "view: stopped" in p.output()


# --- the page in a real browser, fed by the real daemon on the simulated hub -------------

#: The colours the page draws limbs and agents in (view.js LIMB, AGENT), RGB.
LIMB_RGB = (0xFF, 0x8C, 0x1A)
AGENT_RGB = (0x26, 0xC6, 0xDA)


@pytest.fixture(scope="session")
def chromium() -> str:
    """Debian's Chromium (installed with apt-get when missing and running as root)."""
    from browser_helpers import find_or_install_chromium, skip_unless_it_runs

    exe = find_or_install_chromium()
    skip_unless_it_runs(exe)
    return exe


def _colour_mask(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> Any:
    import numpy as np

    # Pillow comes with matplotlib (the "plots" extra that make test installs).
    pil_image = pytest.importorskip("PIL.Image", reason="reading the screenshot needs "
                                    "Pillow (pip install -e '.[dev,plots]')")

    img = np.asarray(pil_image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return (np.abs(img - np.array(rgb)) <= tol).all(axis=2)


@pytest.mark.slow
@pytest.mark.usefixtures("warm_solver_cache")
def test_browser_shows_the_live_skeleton(tmp_path: Path, chromium: str) -> None:
    from browser_helpers import Browser

    gid = "arm"
    gw_port, http_port = free_port(), free_port()
    sim = Sim(tmp_path, "--rate", "100", "--duration", "300", "--seed", "4", "--motion", "walk")
    gw: Gateway | None = None
    view: Proc | None = None
    browser: Browser | None = None
    try:
        sim.wait_ready()
        gw = Gateway(tmp_path, sim.link, gid, "--listen", endpoint(gw_port))
        gw.wait_ready()
        # 10 Hz pushes against 100 Hz poses: the page must see far fewer frames than poses.
        view = Proc(gateway_argv("view", "--connect", endpoint(gw_port), "--id", gid,
                                 "--http", f"127.0.0.1:{http_port}", "--max-hz", "10"),
                    subprocess_env(), "view")
        view.wait_line(f"serving http://127.0.0.1:{http_port}/")
        browser = Browser(chromium, tmp_path / "profile")
        browser.navigate(f"http://127.0.0.1:{http_port}/")
        sel = f'document.querySelector(\'section[data-gateway="{gid}"]\')'
        browser.wait_for(f"Number({sel}?.dataset.poses || 0) >= 30", EVENT_TIMEOUT_S)
        assert browser.evaluate(f"{sel}.querySelector('.bodyname').textContent") == "paper_arm"
        assert browser.evaluate(f"{sel}.querySelector('.alive').textContent") == "alive"
        health = browser.evaluate(f"{sel}.querySelector('table.health').innerText")
        assert "connected" in health and "latency p50 / p99" in health, health
        png = browser.screenshot(ARTIFACTS / "view-live.png")
        print(f"screenshot: {ARTIFACTS / 'view-live.png'}")
        rect = browser.evaluate(f"(() => {{ const r = {sel}.querySelector('canvas.scene')"
                                ".getBoundingClientRect(); return [r.left, r.top, r.right, "
                                "r.bottom]; })()")
        x0, y0, x1, y1 = (int(v) for v in rect)
        limb = _colour_mask(png, LIMB_RGB)
        agent = _colour_mask(png, AGENT_RGB)
        in_scene = limb[y0:y1, x0:x1].sum()
        assert in_scene >= 300, f"limb colour in the 3D view: {in_scene} pixels"
        assert limb.sum() - in_scene < 20, "the limb colour is used outside the 3D view"
        assert agent[y0:y1, x0:x1].sum() >= 60
        # Orbit and zoom with real input events on the 3D view.
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        before = browser.evaluate(f"gateways.get('{gid}').view")
        browser.call("Input.dispatchMouseEvent", {"type": "mouseWheel", "x": cx, "y": cy,
                                                  "deltaX": 0, "deltaY": -400})
        for kind, dx, buttons in (("mousePressed", 0, 1), ("mouseMoved", 60, 1),
                                  ("mouseMoved", 120, 1), ("mouseReleased", 120, 0)):
            browser.call("Input.dispatchMouseEvent", {
                "type": kind, "x": cx + dx, "y": cy, "button": "left", "buttons": buttons,
                "clickCount": 1})
        after = browser.wait_for(f"(() => {{ const v = gateways.get('{gid}').view; "
                                 f"return v.zoom > {before['zoom']} && v.yaw > "
                                 f"{before['yaw']} ? v : null; }})()", 10.0)
        assert after["yaw"] == pytest.approx(before["yaw"] + 1.2)  # 0.01 rad per pixel
        received = browser.evaluate(f"Number({sel}.dataset.poses)")
        served = json.loads(_get(http_port, "/api/state")[2])["gateways"][gid]["poses"]
        assert received * 2 < served, (received, served)  # coalesced, not queued

        # Stop the hub: the last pose stays on screen, so the drawing can be checked
        # against the positions the page holds (projected with its own camera).
        sim.stop()
        browser.wait_for(f"{sel}.querySelector('table.health').innerText"
                         ".includes('s ago') && performance.now() - gateways.get('"
                         f"{gid}').lastPoseAt > 1500", EVENT_TIMEOUT_S)
        png = browser.screenshot(ARTIFACTS / "view-stopped.png")
        limb = _colour_mask(png, LIMB_RGB)
        points = browser.evaluate(f"""(() => {{
            const g = gateways.get('{gid}'), c = g.scene, r = c.getBoundingClientRect();
            const P = camera(g, c.clientWidth, c.clientHeight), at = positions(g);
            return g.body.agents.map((a) => [P(at.get(a.parent)), P(at.get(a.name))]
                .map((p) => [r.left + p.x, r.top + p.y]));
        }})()""")
        assert len(points) == 2
        for (ax, ay), (bx, by) in points:
            # The middle of each limb is drawn in the limb colour (5 px wide line).
            mx, my = int((ax + bx) / 2), int((ay + by) / 2)
            assert limb[my - 4:my + 5, mx - 4:mx + 5].sum() > 0, ((ax, ay), (bx, by))
        # The gateway goes away: its liveliness token with it, and the page says so.
        gw.stop()
        gw = None
        browser.wait_for(f"{sel}.querySelector('.alive').textContent === 'gone'",
                         EVENT_TIMEOUT_S)
        errors = browser.console_errors()
        assert errors == [], errors
        assert browser.evaluate("document.getElementById('errors').hidden") is True
        assert json.loads(_get(http_port, "/api/state")[2])["client_errors"] == []
    finally:
        if browser is not None:
            browser.close()
        if view is not None:
            rc = view.stop()
            assert rc == 0, view.output()[-2000:]
        if gw is not None:
            gw.stop()
        sim.stop()


@pytest.mark.slow
@pytest.mark.usefixtures("warm_solver_cache")
def test_demo_serves_the_view_and_keeps_its_summary() -> None:
    import re

    demo = Proc(gateway_argv("demo", "--view", "127.0.0.1:0", "--duration", "4"),
                subprocess_env(), "demo")
    try:
        line = demo.wait_line("demo: live view at http://127.0.0.1:")
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert m, line
        # The view shows the demo's gateway, poses and body (fetched from its info).
        _wait_state(int(m[1]), lambda s: s["gateways"].get("demo", {}).get("poses")
                    and s["gateways"]["demo"]["body"])
        assert demo.p.wait(EVENT_TIMEOUT_S * 3) == 0, demo.output()[-3000:]
    finally:
        demo.stop()
    out = demo.output()
    assert "RMSE" in out[out.index("summary"):] and "gateway exit 0" in out


def test_view_command_is_registered() -> None:
    r = subprocess.run([sys.executable, "-m", "gateway.cli", "view", "--help"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0 and "--http" in r.stdout and "--zenoh-config" in r.stdout
