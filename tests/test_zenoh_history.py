"""Poses for late joiners and miss detection (the advanced pose publisher), with real
sessions on loopback: a late subscriber gets the cached recent poses, a plain subscriber
still gets the live ones, and a subscriber that is held up is told how many it missed."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest
from gateway_helpers import (
    EVENT_TIMEOUT_S,
    endpoint,
    free_port,
    open_test_session,
    zenoh_runtime,  # noqa: F401 - session fixture, see its docstring
)

from gateway.client import Pose, Subscription, subscribe
from gateway.config import default_config, with_overrides
from gateway.messages import dumps
from gateway.zenoh_io import GatewayZenoh, client_config, pose_cache_size, pose_key

GID = "hist"


def _pose(seq: int) -> str:
    """A pose text the client accepts (no agents: only the sequence matters here)."""
    return dumps({"gateway": GID, "seq": seq % 65536, "hub_time": seq * 0.01,
                  "time": time.time(), "agents": [], "iterations": 1, "converged": True,
                  "status": "ok"})


def _wait(cond: Callable[[], bool], what: str, timeout_s: float = EVENT_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def gateway() -> Iterator[tuple[GatewayZenoh, str]]:
    """A gateway's Zenoh side on a loopback endpoint, and that endpoint."""
    ep = endpoint(free_port())
    cfg = with_overrides(default_config(), gateway_id=GID, listen=[ep])
    gz = GatewayZenoh(cfg, info=lambda: "{}")
    try:
        yield gz, ep
    finally:
        gz.close()


def _subscribe(ep: str, on_pose: Callable[[str, Pose], None]) -> Subscription:
    return subscribe(GID, on_pose, config=client_config(connect=[ep], shared_memory=False),
                     history=True)


def test_cache_holds_about_a_second_of_rounds() -> None:
    assert pose_cache_size(0.01) == 100
    assert pose_cache_size(0.001) == 1000
    assert pose_cache_size(0.5) == 10  # a slow hub: still a few rounds


def test_a_late_joiner_gets_the_last_second_and_plain_subscribers_still_work(
        gateway: tuple[GatewayZenoh, str]) -> None:
    gz, ep = gateway
    cached = gz.pose_cache
    assert cached == pose_cache_size(default_config().solver.initial_period_s)
    plain_seqs: list[int] = []
    plain_session = open_test_session(connect=[ep])
    import orjson

    plain = plain_session.declare_subscriber(
        pose_key(GID), lambda s: plain_seqs.append(orjson.loads(s.payload.to_bytes())["seq"]))
    seqs: list[int] = []
    sub = None
    try:
        time.sleep(0.5)  # the plain subscription reaches the gateway's session
        n = cached + 50
        for k in range(n):
            gz.publish_pose(_pose(k), {})
        _wait(lambda: len(plain_seqs) == n, "the plain subscriber's poses")
        # Joining after n poses: the last `cached` of them arrive, oldest first.
        sub = _subscribe(ep, lambda _k, p: seqs.append(p.seq))
        _wait(lambda: len(seqs) >= cached, "the history")
        time.sleep(0.3)  # nothing more than the cache comes
        assert seqs == list(range(n - cached, n))
        # New poses reach both, and the plain subscriber got no history.
        for k in range(n, n + 5):
            gz.publish_pose(_pose(k), {})
        _wait(lambda: len(seqs) == cached + 5 and len(plain_seqs) == n + 5, "live poses")
        assert seqs[-5:] == plain_seqs[-5:] == list(range(n, n + 5))
        assert plain_seqs == list(range(n + 5))
        assert sub.counts.missed == 0 and sub.counts.poses == cached + 5
    finally:
        if sub is not None:
            sub.close()
        plain.undeclare()
        plain_session.close()


def test_a_subscriber_held_up_is_told_how_many_poses_it_missed(
        gateway: tuple[GatewayZenoh, str]) -> None:
    """The subscriber's callback blocks Zenoh's receive thread for its session, as a slow
    consumer does; the socket backs up and the gateway's publisher drops poses
    (congestion control *drop*: the loop never waits). The poses that arrive afterwards
    carry sequence numbers with a gap, which the subscriber reports."""
    gz, ep = gateway
    gate = threading.Event()
    seqs: list[int] = []

    def slow(_key: str, p: Pose) -> None:
        gate.wait(EVENT_TIMEOUT_S)
        seqs.append(p.seq)

    sub = _subscribe(ep, slow)
    try:
        time.sleep(0.5)  # the subscription reaches the gateway's session
        published = 0
        # Far more than the socket buffers and the transmit queue hold (~1 KB each).
        while published < 40_000:
            gz.publish_pose(_pose(published), {})
            published += 1
        gate.set()
        time.sleep(1.0)
        # A last pose after the backlog: a gap at the very end shows only when another
        # sample (or the heartbeat) arrives.
        gz.publish_pose(_pose(published), {})
        published += 1
        _wait(lambda: sub.counts.poses + sub.counts.missed == published,
              f"received + missed = {published} (received {sub.counts.poses}, "
              f"missed {sub.counts.missed})")
        assert sub.counts.missed > 0, "nothing was dropped: the test proved nothing"
        assert seqs == sorted(seqs, key=lambda s: (s < seqs[0], s))  # in order (seq wraps)
        assert gz.publish_errors == 0  # dropping is not an error for the publisher
    finally:
        gate.set()
        sub.close()


def test_history_off_is_a_plain_subscriber(gateway: tuple[GatewayZenoh, str]) -> None:
    gz, ep = gateway
    for k in range(5):
        gz.publish_pose(_pose(k), {})
    seqs: list[int] = []
    sub = subscribe(GID, lambda _k, p: seqs.append(p.seq),
                    config=client_config(connect=[ep], shared_memory=False))
    try:
        time.sleep(0.5)
        assert seqs == []  # no history
        gz.publish_pose(_pose(5), {})
        _wait(lambda: seqs == [5], "the live pose")
    finally:
        sub.close()


