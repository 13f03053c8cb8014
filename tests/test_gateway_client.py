"""The validating client (gateway.client): what the gateway publishes parses back exactly,
and anything else a peer can put on the keys is refused with a named field, never
raised into a consumer; the watcher keeps going through a real session."""

from __future__ import annotations

import dataclasses
import json
import math
import queue
from typing import Any

import numpy as np
import pytest
from gateway_helpers import (
    endpoint,
    free_port,
    open_test_session,
    until,
    zenoh_runtime,  # noqa: F401 - session fixture, see its docstring
)
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.cli.watcher import Watcher
from gateway.client import Pose, SampleError, Status, parse_pose, parse_status, subscribe
from gateway.messages import Delivery, PoseEncoder
from gateway.result import RoundResult
from gateway.zenoh_io import client_config
from solver.api import Angles, SolveResult
from solver.body import builtin_body
from solver.track import TrackResult


def _result(valid: tuple[bool, bool] = (True, True), nan_wrist: bool = False) -> RoundResult:
    pos = np.array([[0.04, 0.29, -0.07], [0.1, 0.58, -0.09]])
    if nan_wrist:
        pos[1] = np.nan
    cov = np.stack([np.eye(3) * 1e-4, np.eye(3) * 4e-4])
    sol = SolveResult(angles=Angles(np.array([1.4, 1.39]), np.array([1.8, 1.6])),
                      positions_m=pos, offsets_m={"elbow": -0.31, "wrist": math.nan},
                      iterations=4, converged=True, residual_rms_m=0.0015,
                      covariance_m2=cov, valid=np.array(valid), chi2_per_dof=0.9)
    raw = dataclasses.replace(sol, positions_m=pos + 0.001)
    track = TrackResult(solution=sol, raw=raw, raw_residual_m=np.array([0.0004, 0.0006]),
                        coasting=np.array([False, True]), ranges_used=np.array([4, 2]),
                        ranges_rejected=np.array([0, 1]), state=("tracking", "init"),
                        reinitialised=0)
    return RoundResult(seq=65302, hub_time_s=19.02, received_unix_s=1.797e9, solution=sol,
                       warm_start=True, solve_s=96.2e-6, track=track)


def _pose_text(result: RoundResult | None = None) -> str:
    enc = PoseEncoder(builtin_body("paper_arm"), "left")
    return enc.encode(result or _result(), Delivery(skipped=3, latency_us=412.7,
                                                    wait_us=180.4))[0]


def test_the_gateways_own_pose_parses_back_field_for_field() -> None:
    p = parse_pose(_pose_text())
    assert (p.gateway, p.seq, p.hub_time_s, p.time_unix_s) == ("left", 65302, 19.02, 1.797e9)
    assert [a.name for a in p.agents] == ["elbow", "wrist"] and p.agents[1].id == 2
    assert p.agents[0].position_m == pytest.approx((0.04, 0.29, -0.07))
    assert p.agents[1].position_std_m == pytest.approx(math.sqrt(12e-4))
    assert p.agents[0].raw_position_m == pytest.approx((0.041, 0.291, -0.069))
    assert p.agents[0].raw_valid is True
    assert [(a.track, a.coasting) for a in p.agents] == [("tracking", False), ("init", True)]
    assert dict(p.offsets_m) == {"elbow": -0.31, "wrist": None}  # NaN travels as null
    assert (p.iterations, p.converged, p.status, p.warm_start) == (4, True, "ok", True)
    assert (p.skipped, p.wait_us, p.latency_us, p.solve_us) == (3, 180.4, 412.7, 96.2)
    assert p.agent("wrist") is p.agents[1] and p.agent("knee") is None


def test_an_invalid_agent_may_have_no_position_but_a_valid_one_must() -> None:
    p = parse_pose(_pose_text(_result(valid=(True, False), nan_wrist=True)))
    assert p.agents[1].position_m is None and not p.agents[1].valid
    d = json.loads(_pose_text(_result(valid=(True, False), nan_wrist=True)))
    d["agents"][1]["valid"] = True
    with pytest.raises(SampleError, match=r"agents\[1\]: valid without a finite position"):
        parse_pose(json.dumps(d))


@pytest.mark.parametrize(("payload", "where"), [
    ("[]", "expected a JSON object, got an array"),
    ('{"seq":"x"}', "agents: missing"),
    ('{"agents":[{}]}', r"agents\[0\].position: missing"),
    ('{"agents":5}', "agents: expected an array, got a number"),
    ("not json", "pose: not JSON"),
    ('{"seq": NaN}', "pose: not JSON"),
])
def test_the_malformed_samples_that_killed_watch_are_refused_by_name(payload: str,
                                                                   where: str) -> None:
    with pytest.raises(SampleError, match=where):
        parse_pose(payload)


def test_each_field_is_checked_for_its_type_and_range() -> None:
    base = json.loads(_pose_text())
    cases: list[tuple[str, Any, str]] = [
        ("seq", "x", "seq: expected an integer, got a string"),
        ("seq", 70000, "seq: 70000 outside 0..65535"),
        ("seq", True, "seq: expected an integer, got a boolean"),
        ("hub_time", None, "hub_time: expected a number, got null"),
        ("converged", 1, "converged: expected true or false, got a number"),
        ("offsets", [], "offsets: expected an object, got an array"),
        ("latency_us", "fast", "latency_us: expected a number, got a string"),
    ]
    for key, value, message in cases:
        d = dict(base, **{key: value})
        with pytest.raises(SampleError, match=message):
            parse_pose(json.dumps(d))
    d = json.loads(_pose_text())
    d["agents"][0]["position"] = [0.1, "y", 0.3]
    with pytest.raises(SampleError, match=r"agents\[0\].position\[1\]: expected a number"):
        parse_pose(json.dumps(d))
    d["agents"][0]["position"] = [0.1, 0.2]
    with pytest.raises(SampleError, match=r"agents\[0\].position: expected \[x, y, z\], "
                                          r"got an array of 2"):
        parse_pose(json.dumps(d))
    d = json.loads(_pose_text())
    d["agents"][1]["name"] = "elbow"
    with pytest.raises(SampleError, match="agents: names repeat"):
        parse_pose(json.dumps(d))


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=4),
    max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(_json)
def test_any_json_value_parses_or_is_refused_never_anything_else(value: Any) -> None:
    text = json.dumps(value)
    for parse in (parse_pose, parse_status):
        try:
            out = parse(text)
        except SampleError:
            continue
        assert isinstance(out, Pose | Status)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for k, v in enumerate(obj):
            out += _paths(v, (*prefix, k))
    return out


_VALID = json.loads(_pose_text())
_PATHS = _paths(_VALID)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(_PATHS), _json)
def test_a_real_pose_with_any_field_replaced_parses_or_is_refused(path: tuple[Any, ...],
                                                                  value: Any) -> None:
    d = json.loads(json.dumps(_VALID))
    target = d
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = value
    try:
        p = parse_pose(json.dumps(d))
    except SampleError as exc:
        assert str(exc)  # says what was wrong
        return
    assert all(a.position_m is not None for a in p.agents if a.valid)


def test_status_fields_clients_use_are_typed_and_the_rest_kept() -> None:
    msg = {"gateway": "g", "time": 5.0, "serial": {"state": "connected"}, "seq_gaps": 2,
           "rounds": {"skipped": 1, "deadline_misses": 0, "keeping_up": False},
           "decoder_errors": {"crc_error": 2, "cobs_error": 1}, "hub_reboots": 0,
           "new_field": [1, 2]}
    s = parse_status(json.dumps(msg))
    assert (s.serial_state, s.skipped, s.keeping_up, s.frame_errors, s.seq_gaps) == \
        ("connected", 1, False, 3, 2)
    assert s.fields["new_field"] == [1, 2]
    with pytest.raises(TypeError):
        s.fields["x"] = 1  # type: ignore[index]
    with pytest.raises(SampleError, match=r"decoder_errors\.crc_error: expected an integer"):
        parse_status(json.dumps({**msg, "decoder_errors": {"crc_error": "many"}}))
    with pytest.raises(SampleError, match="serial: expected an object"):
        parse_status(json.dumps({**msg, "serial": "up"}))


FORGED = ["[]", '{"seq":"x"}', '{"agents":[{}]}', '{"agents":5}']


@pytest.mark.usefixtures("zenoh_runtime")
def test_the_watcher_counts_and_skips_forged_samples_and_keeps_going() -> None:
    """Over a real session: the four samples from the hardening report, then a good one;
    the watcher neither raises nor loses the good pose, and says how many it refused."""
    port = free_port()
    w = Watcher("g1", listen=[endpoint(port)])
    pub = open_test_session(connect=[endpoint(port)])
    good = json.loads(_pose_text())
    good["gateway"] = "g1"
    try:
        def seen() -> bool:
            for text in FORGED:
                pub.put("uwb/g1/pose", text)
            pub.put("uwb/g1/pose", json.dumps(good))
            w.pump(timeout_s=0.1)
            return "g1" in w.views and w.views["g1"].poses > 0
        assert until(seen)
        w.pump(timeout_s=0.2)
        v = w.views["g1"]
        assert w.malformed >= len(FORGED) and w.malformed % len(FORGED) == 0
        assert w.malformed // len(FORGED) >= v.poses - 1  # every good one was taken
        assert v.agents["wrist"].position == pytest.approx((0.1, 0.58, -0.09))
        assert "malformed samples skipped" in w.render()
        assert w.summary()["g1"]["malformed"] == w.malformed
    finally:
        pub.close()
        w.close()


@pytest.mark.usefixtures("zenoh_runtime")
def test_a_raising_callback_is_counted_and_later_samples_still_arrive() -> None:
    port = free_port()
    got: queue.Queue[int] = queue.Queue()

    def on_pose(key: str, pose: Pose) -> None:
        if pose.seq == 1:
            raise RuntimeError("a bug in the caller")
        got.put(pose.seq)

    sub = subscribe("g1", on_pose, config=client_config(listen=[endpoint(port)],
                                                        shared_memory=False))
    pub = open_test_session(connect=[endpoint(port)])
    try:
        d = json.loads(_pose_text())

        def delivered() -> bool:
            for seq in (1, 2):
                d["seq"] = seq
                pub.put("uwb/g1/pose", json.dumps(d))
            try:
                return got.get(timeout=0.1) == 2
            except queue.Empty:
                return False
        assert until(delivered)
        assert sub.counts.callback_errors >= 1 and sub.counts.malformed == 0
    finally:
        pub.close()
        sub.close()
