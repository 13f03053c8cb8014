"""Foxglove output: ``replay --output x.mcap`` read back with the independent ``mcap``
reader (and protobuf decoding from the schemas the file carries), the messages of a round
with an unusable agent, and ``run --foxglove`` seen by a WebSocket client."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gateway_helpers import gateway_argv, subprocess_env
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from gateway.client import parse_pose, parse_status
from gateway.config import default_config

GID = "hub0"
PER_ROUND = ("scene", "transforms", "pose")


def _run(*args: str, env: dict[str, str] | None = None, timeout: float = 600
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(gateway_argv(*args), env=env or subprocess_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated capture of 60 rounds at 100 Hz with a corrupted frame (a seq gap)."""
    d = tmp_path_factory.mktemp("cap")
    cap = d / "cap.bin"
    sim = subprocess.run([sys.executable, "-m", "sim_device", "--link", f"file:{cap}",
                          "--truth", str(d / "truth.jsonl"), "--rounds", "60",
                          "--flip-bits", "0.05", "--seed", "5"], env=subprocess_env(),
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    return cap


def _rotate(q: Any, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q (x, y, z, w)."""
    u = np.array([q.x, q.y, q.z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + q.w * v)


def _xyz(p: Any) -> list[float]:
    return [p.x, p.y, p.z]


def test_replay_to_mcap_has_every_round_on_every_channel(capture: Path, tmp_path: Path
                                                         ) -> None:
    out = tmp_path / "poses.mcap"
    r = _run("replay", str(capture), "--output", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stderr.strip().splitlines()[-1])
    n = summary["rounds"]
    assert n >= 55  # 60 rounds less the corrupted one (and a resync)
    jl = tmp_path / "poses.jsonl"
    assert _run("replay", str(capture), "--output", str(jl)).returncode == 0
    json_poses = [json.loads(line) for line in jl.read_text().splitlines()]

    body = default_config().body
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        s = reader.get_summary()
        assert s is not None and s.statistics is not None
        by_topic = {c.topic: c for c in s.channels.values()}
        topic = {k: f"/uwb/{GID}/{k}" for k in (*PER_ROUND, "status")}
        assert set(by_topic) == set(topic.values())
        names = {k: (s.schemas[by_topic[t].schema_id].name, by_topic[t].message_encoding)
                 for k, t in topic.items()}
        assert names == {"scene": ("foxglove.SceneUpdate", "protobuf"),
                         "transforms": ("foxglove.FrameTransforms", "protobuf"),
                         "pose": ("uwb.Pose", "json"), "status": ("uwb.Status", "json")}
        counts = s.statistics.channel_message_counts
        for k in PER_ROUND:
            assert counts[by_topic[topic[k]].id] == n, k

        rounds: dict[int, dict[str, Any]] = {}  # log time -> messages of that round
        statuses = []
        for _, ch, msg in reader.iter_messages(log_time_order=True):
            kind = ch.topic.rsplit("/", 1)[-1]
            if kind == "status":
                statuses.append((msg.log_time, parse_status(msg.data)))
            else:
                rounds.setdefault(msg.log_time, {})[kind] = msg
        f.seek(0)
        decoded = {(m.log_time, c.topic.rsplit("/", 1)[-1]): d
                   for _, c, m, d in make_reader(f, decoder_factories=[DecoderFactory()])
                   .iter_decoded_messages(topics=[topic["scene"], topic["transforms"]])}

    # One message per round on each per-round channel, all at the round's log time.
    assert len(rounds) == n and all(set(v) == set(PER_ROUND) for v in rounds.values())
    times = sorted(rounds)
    poses = [parse_pose(rounds[t]["pose"].data) for t in times]
    raw = [json.loads(rounds[t]["pose"].data) for t in times]
    # The same poses as the JSON replay, seq for seq, in order.
    assert [p.seq for p in poses] == [p["seq"] for p in json_poses]
    for a, b in zip(raw, json_poses, strict=True):
        assert [x["position"] for x in a["agents"]] == [x["position"] for x in b["agents"]]
    # Log times follow the hub's clock (100 Hz, the gap included), not the replay's speed.
    for k in range(1, n):
        dt_hub = poses[k].hub_time_s - poses[k - 1].hub_time_s
        assert abs((times[k] - times[k - 1]) / 1e9 - dt_hub) < 1e-6

    n_fixed = body.n_anchors + len(body.joints)
    lengths = body.lengths.tolist()
    parents = body.parent_index.tolist()
    bases = body.base_points.tolist()
    for t, pose, pj in zip(times, poses, raw, strict=True):
        scene, tf = decoded[(t, "scene")], decoded[(t, "transforms")]
        (entity,) = scene.entities
        assert entity.frame_id == f"{GID}/body" and entity.id == "skeleton"
        assert entity.timestamp.seconds * 10**9 + entity.timestamp.nanos == t
        fixed = np.array([_xyz(sp.pose.position) for sp in entity.spheres[:n_fixed]])
        want = np.array([*body.anchor_positions.tolist(),
                         *[list(j.position_m) for j in body.joints]])
        np.testing.assert_allclose(fixed, want, atol=1e-12)
        agents = entity.spheres[n_fixed:]
        assert len(agents) == len(pose.agents)  # every agent has a finite position here
        pos = [list(a.position_m or ()) for a in pose.agents]
        for sp, a, aj in zip(agents, pose.agents, pj["agents"], strict=True):
            assert _xyz(sp.pose.position) == pytest.approx(list(a.position_m or ()), abs=1e-12)
            std = aj["position_std"]
            assert sp.size.x == pytest.approx(max(2 * std, 0.01), rel=1e-9)
        limb = [_xyz(p) for p in entity.lines[0].points]
        for k, p in enumerate(pos):
            start = bases[k] if parents[k] < 0 else pos[parents[k]]
            assert limb[2 * k] == pytest.approx(start, abs=1e-12)
            assert limb[2 * k + 1] == pytest.approx(p, abs=1e-12)
        # body -> limb frame: the agent sits at (0, 0, length) in its limb's frame.
        by_child = {x.child_frame_id: x for x in tf.transforms}
        assert set(by_child) == {f"{GID}/{a.name}" for a in pose.agents if a.valid}
        for k, a in enumerate(pose.agents):
            x = by_child.get(f"{GID}/{a.name}")
            if x is None:
                continue
            assert x.parent_frame_id == f"{GID}/body"
            q = x.rotation
            assert q.x**2 + q.y**2 + q.z**2 + q.w**2 == pytest.approx(1.0, abs=1e-12)
            tip = np.array(_xyz(x.translation)) + _rotate(q, np.array([0.0, 0.0, lengths[k]]))
            assert tip.tolist() == pytest.approx(pos[k], abs=1e-9)

    # A status about once a hub second, and a last one with the replay's summary.
    assert statuses and all(st.gateway == GID for _, st in statuses)
    assert [t for t, _ in statuses] == sorted(t for t, _ in statuses)
    assert statuses[-1][0] > times[-1]
    last = statuses[-1][1].fields
    assert last["summary"]["rounds"] == n and last["rounds"]["rounds"] == n


def test_replay_to_mcap_without_the_extra_says_how_to_install_it(capture: Path,
                                                                 tmp_path: Path) -> None:
    # A package named foxglove that cannot be imported shadows the installed SDK, as if
    # the extra were not installed.
    shadow = tmp_path / "shadow" / "foxglove"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'foxglove'\", name='foxglove')\n")
    env = subprocess_env({"PYTHONPATH": str(shadow.parent)})
    out = tmp_path / "x.mcap"
    r = _run("replay", str(capture), "--output", str(out), env=env)
    assert r.returncode == 2
    assert ("--output .mcap needs the foxglove extra: pip install 'uwb-gateway[foxglove]'"
            in r.stderr), r.stderr
    assert not out.exists()
    # JSON lines need no extra.
    r = _run("replay", str(capture), "--output", str(tmp_path / "x.jsonl"), env=env)
    assert r.returncode == 0, r.stderr
    # The live server neither; both refuse before opening anything.
    r = _run("run", "--port", str(tmp_path / "nohub"), "--foxglove", env=env, timeout=60)
    assert r.returncode == 2
    assert ("--foxglove needs the foxglove extra: pip install 'uwb-gateway[foxglove]'"
            in r.stderr), r.stderr
    r = _run("run", "--port", str(tmp_path / "nohub"), "--foxglove", "localhost:http",
             timeout=60)
    assert r.returncode == 2 and "expected HOST:PORT" in r.stderr, r.stderr


def test_round_messages_leave_out_what_is_not_usable() -> None:
    """An agent with NaN angles and position gets no sphere, limb or frame; an invalid one
    with a finite position is drawn (faint), but gets no frame."""
    import foxglove

    from gateway.foxglove_out import MIN_AGENT_SIZE_M, FoxgloveOut, HubClock
    from gateway.result import RoundResult
    from solver.api import Angles, SolveResult
    from solver.body import builtin_body

    body = builtin_body("paper_arm")
    n = body.n_agents
    assert n == 2
    pos = np.array([[0.1, 0.2, 0.0], [math.nan] * 3])
    cov = np.zeros((n, 3, 3))
    cov[0] = np.eye(3) * 0.05**2 / 3  # √trace = 5 cm
    sol = SolveResult(angles=Angles(np.array([0.3, math.nan]), np.array([1.2, math.nan])),
                      positions_m=pos, offsets_m={}, iterations=3, converged=True,
                      residual_rms_m=0.0, covariance_m2=cov,
                      valid=np.array([False, False]), chi2_per_dof=1.0)
    result = RoundResult(seq=7, hub_time_s=1.5, received_unix_s=1e9, solution=sol,
                         warm_start=False, solve_s=1e-4)
    out = FoxgloveOut(body, "g", foxglove.Context())
    try:
        buf = io.BytesIO()
        with foxglove.open_mcap(buf, context=out.context):
            out.log_round(result, None, 10**18)
        scene = out.scene(result, 10**18)
        tf = out.transforms(result, 10**18)
    finally:
        out.close()
    assert tf.encode() == b""  # no transform at all: an empty FrameTransforms
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[DecoderFactory()])
    msgs = {c.topic: d for _, c, _, d in reader.iter_decoded_messages()}
    # No pose text given: no pose message; the scene matches what scene() builds.
    assert set(msgs) == {"/uwb/g/scene", "/uwb/g/transforms"}
    assert msgs["/uwb/g/scene"].SerializeToString() == scene.encode()
    (entity,) = msgs["/uwb/g/scene"].entities
    agent_spheres = entity.spheres[body.n_anchors + len(body.joints):]
    assert len(agent_spheres) == 1
    assert agent_spheres[0].size.x == pytest.approx(0.1)
    assert agent_spheres[0].color.a < 0.5  # invalid: faint
    assert len(entity.lines[0].points) == 2  # the first limb only
    assert MIN_AGENT_SIZE_M < 0.1

    # Replay log times: hub time from the start; a hub reboot (time going back) continues
    # one period after the previous round.
    c = HubClock(100.0)
    assert [c.time_ns(t) for t in (5.0, 5.01, 5.02, 0.0, 0.01)] == [
        100_000_000_000, 100_010_000_000, 100_020_000_000, 100_030_000_000,
        100_040_000_000]


# --- run --foxglove ------------------------------------------------------------------

def _message_class(channel: dict[str, Any]) -> Any:
    """The protobuf class of an advertised channel, from the FileDescriptorSet it carries."""
    import base64

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_run_foxglove_serves_the_channels_to_a_websocket_client(tmp_path: Path) -> None:
    """A Foxglove client sees the four channels advertised, subscribes and receives a
    SceneUpdate matching the pose of the same round, and a status."""
    import struct

    from gateway_helpers import Gateway, Sim, endpoint, free_port
    from websockets.sync.client import connect

    gid = "fox"
    port = free_port()
    gw = Gateway(tmp_path, tmp_path / "hub", gid, "--listen", endpoint(free_port()),
                 "--foxglove", f"127.0.0.1:{port}")
    sim = None
    try:
        gw.wait_ready()
        sim = Sim(tmp_path, "--rate", "100", "--duration", "60", "--seed", "3")
        sim.wait_ready()
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                     open_timeout=30) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict[str, Any]] = {}
            while len(channels) < 4:
                m = json.loads(ws.recv(timeout=30))
                if m["op"] == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
            t = {k: f"/uwb/{gid}/{k}" for k in ("scene", "transforms", "pose", "status")}
            assert set(channels) == set(t.values())
            assert {k: channels[v]["schemaName"] for k, v in t.items()} == {
                "scene": "foxglove.SceneUpdate", "transforms": "foxglove.FrameTransforms",
                "pose": "uwb.Pose", "status": "uwb.Status"}
            subs = {1: "scene", 2: "pose", 3: "status"}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[t[k]]["id"]} for i, k in subs.items()]}))
            scene_cls = _message_class(channels[t["scene"]])
            got: dict[str, dict[int, Any]] = {k: {} for k in subs.values()}
            # Until a scene and a pose of one round (same log time) and a status arrived.
            while not (set(got["scene"]) & set(got["pose"]) and got["status"]):
                data = ws.recv(timeout=30)
                if isinstance(data, str):
                    continue  # control messages (e.g. a later advertise)
                op, sub, log_time = struct.unpack_from("<BIQ", data)
                assert op == 1  # message data
                payload = data[13:]
                kind = subs[sub]
                got[kind][log_time] = (scene_cls.FromString(payload) if kind == "scene"
                                       else json.loads(payload))
    finally:
        if sim is not None:
            sim.stop()
        rc, _ = gw.stop()
    assert rc == 0, gw.proc.output()[-3000:]
    log_time = min(set(got["scene"]) & set(got["pose"]))
    pose, scene = parse_pose(json.dumps(got["pose"][log_time])), got["scene"][log_time]
    (entity,) = scene.entities
    assert entity.frame_id == f"{gid}/body"
    body = default_config().body
    spheres = entity.spheres[body.n_anchors + len(body.joints):]
    assert [_xyz(s.pose.position) for s in spheres] == [list(a.position_m or ())
                                                         for a in pose.agents]
    assert round(pose.time_unix_s * 1e9) == log_time
    status = parse_status(json.dumps(next(iter(got["status"].values()))))
    assert status.gateway == gid
