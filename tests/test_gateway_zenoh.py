"""The gateway's Zenoh layer with real sessions on loopback."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from gateway_helpers import (
    Collector,
    endpoint,
    free_port,
    open_test_session,
    until,
    zenoh_runtime,  # noqa: F401 - session fixture, see its docstring
)

from gateway.cli.watcher import Watcher
from gateway.config import default_config, with_overrides
from gateway.errors import ZenohError
from gateway.zenoh_io import (
    TX_QUEUE_DATA_BATCHES,
    GatewayZenoh,
    agent_key,
    info_key,
    pose_key,
    session_config,
)


def test_session_config_defaults_and_file(tmp_path: Path) -> None:
    cfg = default_config()
    conf = session_config(cfg.zenoh)
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    # A client does not listen unless told to.
    conf = session_config(replace(cfg.zenoh, mode="client", connect=("tcp/127.0.0.1:7999",)))
    assert json.loads(conf.get_json("mode")) == "client"
    # Zenoh's own per-mode default stays, and it has no endpoint for a client
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert listen == json.loads(zenoh.Config().get_json("listen/endpoints"))
    assert "client" not in listen

    zfile = tmp_path / "z.json5"
    zfile.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    file_only = replace(cfg.zenoh, config_file=str(zfile), mode=None, listen=None)
    conf = session_config(file_only)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    # An explicit gateway setting wins over the file.
    conf = session_config(replace(file_only, mode="peer", listen=("tcp/127.0.0.1:7998",)))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]


def test_session_config_raises_the_data_queue_unless_the_file_sizes_it(tmp_path: Path) -> None:
    key = "transport/link/tx/queue/size/data"
    zc = default_config().zenoh
    assert json.loads(session_config(zc).get_json(key)) == TX_QUEUE_DATA_BATCHES
    zfile = tmp_path / "z.json5"
    zfile.write_text('{ mode: "client" }')  # silent about the queue: raised as well
    assert json.loads(session_config(replace(zc, config_file=str(zfile))).get_json(key)) \
        == TX_QUEUE_DATA_BATCHES
    zfile.write_text("{ transport: { link: { tx: { queue: { size: { data: 5 } } } } } }")
    assert json.loads(session_config(replace(zc, config_file=str(zfile))).get_json(key)) == 5


def test_bad_zenoh_file_is_a_gateway_error(tmp_path: Path) -> None:
    zfile = tmp_path / "z.json5"
    zfile.write_text("{ mode: ")
    with pytest.raises(ZenohError, match=r"zenoh\.config_file"):
        session_config(replace(default_config().zenoh, config_file=str(zfile)))


def test_publish_liveliness_and_info() -> None:
    port = free_port()
    cfg = with_overrides(default_config(), gateway_id="t1", listen=[endpoint(port)])
    watcher = open_test_session(connect=[endpoint(port)])
    alive = Collector()
    samples = Collector(validate=False)  # placeholder texts: the plumbing is under test
    try:
        lsub = watcher.liveliness().declare_subscriber("uwb/*", alive)
        sub = watcher.declare_subscriber("uwb/t1/**", samples)
        gz = GatewayZenoh(cfg, info=lambda: json.dumps({"version": "x"}))
        try:
            key, _ = alive.wait_for(lambda k, v: True)
            assert key == "uwb/t1"
            # The subscriber may need a moment to be known to the gateway's session.
            # Both keys are collected in the same loop: a drain may take the pose and the
            # agent sample of one publish together.
            deadline = time.monotonic() + 30
            got: dict[str, object] = {}
            wanted = {pose_key("t1"), agent_key("t1", "elbow")}
            while set(got) != wanted and time.monotonic() < deadline:
                gz.publish_pose('{"seq":1}', {"elbow": '{"seq":1,"name":"elbow"}'})
                for k, v, _ in samples.drain():
                    if k in wanted:
                        got.setdefault(k, v)
                time.sleep(0.1)
            assert got == {pose_key("t1"): {"seq": 1},
                           agent_key("t1", "elbow"): {"seq": 1, "name": "elbow"}}
            replies = list(watcher.get(info_key("t1"), timeout=10.0))
            assert [json.loads(r.ok.payload.to_string()) for r in replies] == [{"version": "x"}]
            assert replies[0].ok.encoding == __import__("zenoh").Encoding.APPLICATION_JSON
        finally:
            gz.close()
        # The token goes with the gateway.
        alive.wait_delete("uwb/t1")
        sub.undeclare()
        lsub.undeclare()
    finally:
        watcher.close()


def test_per_agent_samples_are_wanted_only_while_someone_subscribes() -> None:
    """The gateway encodes and sends uwb/<id>/agent/<name>/position only while a
    subscriber matches it (Zenoh's matching listeners, over a real session): nothing
    is wanted before, the one agent subscribed to is once it is, a wildcard makes every
    agent wanted, and undeclaring the subscribers turns it off again."""
    port = free_port()
    cfg = with_overrides(default_config(), gateway_id="t4", listen=[endpoint(port)])
    gz = GatewayZenoh(cfg, info=lambda: "{}")
    watcher = open_test_session(connect=[endpoint(port)])
    try:
        time.sleep(0.5)  # connected, no subscriber yet
        assert not gz.any_agent_wanted
        assert not gz.agent_wanted("elbow") and not gz.agent_wanted("wrist")
        one = watcher.declare_subscriber(agent_key("t4", "wrist"), lambda s: None)
        assert until(lambda: gz.agent_wanted("wrist"))
        assert gz.any_agent_wanted and not gz.agent_wanted("elbow")
        every = watcher.declare_subscriber("uwb/t4/agent/*/position", lambda s: None)
        assert until(lambda: gz.agent_wanted("elbow"))
        one.undeclare()
        every.undeclare()
        assert until(lambda: not gz.any_agent_wanted)
        assert not gz.agent_wanted("wrist") and not gz.agent_wanted("elbow")
    finally:
        watcher.close()
        gz.close()


def test_listen_port_in_use_is_reported() -> None:
    port = free_port()
    holder = open_test_session(listen=[endpoint(port)])
    try:
        cfg = with_overrides(default_config(), listen=[endpoint(port)])
        with pytest.raises(ZenohError, match="cannot open the Zenoh session"):
            GatewayZenoh(cfg, info=lambda: "{}")
    finally:
        holder.close()


def test_dumps_is_compact_json_with_null_for_non_finite() -> None:
    import math

    import numpy as np

    from gateway.messages import dumps

    text = dumps({"a": [1.5, np.float64(2.25)], 3: True, "s": "µ"})
    assert text == '{"a":[1.5,2.25],"3":true,"s":"µ"}'
    assert json.loads(dumps({"x": math.nan, "y": math.inf})) == {"x": None, "y": None}
    with pytest.raises(TypeError, match="cannot encode as JSON"):
        dumps({"x": object()})


def test_watch_shows_a_loop_that_is_behind() -> None:
    """The watcher over a real session: a gateway's status saying the loop keeps up,
    then that it does not, shows as BEHIND only the second time."""
    port = free_port()
    w = Watcher("g1", listen=[endpoint(port)])
    pub = open_test_session(connect=[endpoint(port)])
    try:
        pose = {"gateway": "g1", "seq": 1, "hub_time": 0.5, "time": 1.0e9, "iterations": 3,
                "converged": True, "status": "ok",
                "agents": [{"id": 1, "name": "elbow", "position": [0.1, 0.2, 0.3],
                            "valid": True}]}
        status = {"gateway": "g1", "time": 1.0e9,
                  "rounds": {"skipped": 7, "deadline_misses": 0, "keeping_up": True}}

        def shown(needle: str) -> bool:
            # republish until the subscription has reached the publisher's session
            pub.put("uwb/g1/pose", json.dumps(pose))
            pub.put("uwb/g1/status", json.dumps(status))
            w.pump(timeout_s=0.1)
            return needle in w.render()

        assert until(lambda: shown("skipped 7"))
        assert "BEHIND" not in w.render()
        status["rounds"]["keeping_up"] = False
        assert until(lambda: shown("BEHIND"))
    finally:
        pub.close()
        w.close()
