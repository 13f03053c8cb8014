"""The gateway's Zenoh interface (documented in ``docs/zenoh-api.md``).

One session per process. Everything is declared once when the session opens: the pose
publisher (an advanced one: history for late joiners, miss detection), the status and
per-agent publishers, the liveliness token ``uwb/<id>`` and the queryable
``uwb/<id>/info``. Publishing never blocks the real-time loop (congestion control DROP:
a slow or absent subscriber loses samples, the loop does not wait). The queryable's
callback only replies with a JSON text prepared beforehand by the daemon, so it holds
Zenoh's thread for microseconds.

Session configuration is built key by key with ``zenoh.Config.insert_json5``: start from
the user's Zenoh config file if given (routers, TLS, access control live there), then set
only what the gateway configuration states, with the defaults mode peer, listening on
``tcp/127.0.0.1:7447``, multicast scouting off. The transmit queue of the data priority
is raised from Zenoh's default to its maximum (:data:`TX_QUEUE_DATA_BATCHES`) unless the
file sets another size: with congestion control *drop*, the default of a couple of
batches lost bursts of poses whenever Zenoh's transmit thread was descheduled for a
millisecond at 1 kHz.
"""

from __future__ import annotations

import json
import math
import re
import socket
import threading
from collections.abc import Callable, Sequence
from typing import Any

import zenoh
import zenoh.ext

from gateway.config import DEFAULT_LISTEN, GatewayConfig, ZenohConfig
from gateway.errors import ZenohError

#: Key prefix of everything the gateway publishes.
PREFIX = "uwb"

#: Batches in the data priority's transmit queue of each link (Zenoh allows 1..16; its
#: default is 2 in zenoh 1.10). Each holds up to one batch (64 KiB) of samples; with
#: express publication one sample each, so this many poses can wait for the transmit
#: thread before the next is dropped.
TX_QUEUE_DATA_BATCHES = 16
_TX_QUEUE_DATA_KEY = "transport/link/tx/queue/size/data"


#: Seconds of poses the pose publisher keeps for late joiners (``docs/zenoh-api.md``).
POSE_HISTORY_S = 1.0
#: Fewest poses kept, whatever the configured rate: a slow hub still gives a late joiner
#: a few recent rounds.
POSE_CACHE_MIN = 10
#: Period of the pose publisher's sporadic heartbeat, s: it carries the latest sequence
#: number while poses flow, so a subscriber also learns of a miss of the last poses
#: before a stop (sporadic: nothing is sent while nothing is published).
POSE_HEARTBEAT_S = 1.0


def pose_cache_size(period_s: float) -> int:
    """Poses in :data:`POSE_HISTORY_S` at the configured round period (``[solver]
    initial_period_s``, the hub's nominal rate), at least :data:`POSE_CACHE_MIN`.

    The cache is declared when the session opens, before the period is measured; a hub
    running faster than configured gives a shorter history, one running slower a longer
    one (subscribers ask for at most one second: ``HistoryConfig(max_age=…)``)."""
    return max(POSE_CACHE_MIN, math.ceil(POSE_HISTORY_S / period_s))


def pose_key(gateway_id: str) -> str:
    """``uwb/<id>/pose``."""
    return f"{PREFIX}/{gateway_id}/pose"


def agent_key(gateway_id: str, agent: str) -> str:
    """``uwb/<id>/agent/<name>/position``."""
    return f"{PREFIX}/{gateway_id}/agent/{agent}/position"


def status_key(gateway_id: str) -> str:
    """``uwb/<id>/status``."""
    return f"{PREFIX}/{gateway_id}/status"


def info_key(gateway_id: str) -> str:
    """``uwb/<id>/info`` (queryable)."""
    return f"{PREFIX}/{gateway_id}/info"


def liveliness_key(gateway_id: str) -> str:
    """``uwb/<id>`` (liveliness token while the daemon runs)."""
    return f"{PREFIX}/{gateway_id}"


def session_config(zc: ZenohConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for a gateway configuration's ``[zenoh]`` section.

    Raises:
        ZenohError: the Zenoh config file cannot be loaded or a key is rejected.
    """
    try:
        conf = zenoh.Config.from_file(zc.config_file) if zc.config_file else zenoh.Config()
    except Exception as exc:  # zenoh raises ZError (an Exception) with its own message
        raise ZenohError(f"zenoh.config_file {zc.config_file}: {zenoh_message(exc)}") from exc
    from_file = zc.config_file is not None
    mode = zc.mode if zc.mode is not None or from_file else "peer"
    listen: Sequence[str] | None = zc.listen
    if listen is None and not from_file and (mode or "peer") != "client":
        listen = DEFAULT_LISTEN
    settings: list[tuple[str, Any]] = []
    if mode is not None:
        settings.append(("mode", mode))
    if listen is not None:
        settings.append(("listen/endpoints", list(listen)))
    if zc.connect is not None:
        settings.append(("connect/endpoints", list(zc.connect)))
    settings.append(("scouting/multicast/enabled", zc.multicast_scouting))
    if conf.get_json(_TX_QUEUE_DATA_KEY) == zenoh.Config().get_json(_TX_QUEUE_DATA_KEY):
        settings.append((_TX_QUEUE_DATA_KEY, TX_QUEUE_DATA_BATCHES))  # the file kept Zenoh's
    for key, value in settings:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ZenohError(f"zenoh: cannot set {key} = {value!r}: {zenoh_message(exc)}") from exc
    return conf


#: Where in Zenoh's Rust sources an error was raised ("... at /root/.cargo/.../lib.rs:62."):
#: noise for a user, left out of our messages.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, for an explicit loopback
    endpoint (the demo, benchmarks and tests never use a fixed or non-loopback port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_message(exc: BaseException) -> str:
    """A Zenoh error's text without the Rust source locations it carries."""
    return _RUST_LOCATION.sub("", str(exc)).strip()


def client_config(*, mode: str = "peer", listen: Sequence[str] = (),
                  connect: Sequence[str] = (), shared_memory: bool = True) -> zenoh.Config:
    """A plain session configuration for watchers and tests: explicit endpoints only,
    multicast scouting off. ``shared_memory=False`` avoids Zenoh's per-session /dev/shm
    segment (which outlives ``close()`` in-process)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not shared_memory:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def open_session(conf: zenoh.Config, what: str = "zenoh") -> zenoh.Session:
    """Open a session, re-typing Zenoh's error.

    Raises:
        ZenohError: e.g. the listen endpoint is in use or a router is unreachable in
            client mode.
    """
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise ZenohError(f"{what}: cannot open the Zenoh session: {zenoh_message(exc)}") from exc


class GatewayZenoh:
    """The daemon's Zenoh side: open once, publish from the real-time loop, close at exit.

    Args:
        cfg: the gateway configuration (id, agents, Zenoh settings).
        info: called from Zenoh's thread for each ``info`` query; must return quickly
            (the daemon returns a JSON text it prepared earlier).

    Raises:
        ZenohError: the session cannot be opened or an entity declared.
    """

    def __init__(self, cfg: GatewayConfig, info: Callable[[], str]) -> None:
        self._cfg = cfg
        self._info = info
        self._lock = threading.Lock()
        self.publish_errors = 0
        self.queries = 0
        gid = cfg.gateway_id
        zenoh.try_init_log_from_env()
        self.session = open_session(session_config(cfg.zenoh), f"gateway {gid}")
        try:
            enc = zenoh.Encoding.APPLICATION_JSON
            drop = zenoh.CongestionControl.DROP
            # An advanced publisher: a cache of the last second of poses answers a late
            # joiner's history query, and sequence numbers (with a sporadic heartbeat)
            # tell an advanced subscriber how many poses it missed. Plain subscribers
            # receive the same samples as from a plain publisher.
            #: Poses kept for late joiners (see pose_cache_size).
            self.pose_cache = pose_cache_size(cfg.solver.initial_period_s)
            self._pose = zenoh.ext.declare_advanced_publisher(
                self.session, pose_key(gid), encoding=enc, congestion_control=drop,
                express=True, cache=zenoh.ext.CacheConfig(self.pose_cache),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=POSE_HEARTBEAT_S),
                publisher_detection=True)
            self._agents = {
                name: self.session.declare_publisher(
                    agent_key(gid, name), encoding=enc, congestion_control=drop, express=True)
                for name in cfg.body.agent_names
            }
            # Per-agent samples cost a JSON encoding and a put each: only made while someone
            # subscribes (Zenoh tells us through matching listeners; callbacks set a flag).
            self._agent_wanted = dict.fromkeys(self._agents, False)
            #: True while any per-agent key has a subscriber (the loop's cheap check).
            self.any_agent_wanted = False
            self._listeners = [
                pub.declare_matching_listener(self._matching(name))
                for name, pub in self._agents.items()
            ]
            self._status = self.session.declare_publisher(
                status_key(gid), encoding=enc, congestion_control=drop)
            self._token = self.session.liveliness().declare_token(liveliness_key(gid))
            self._queryable = self.session.declare_queryable(info_key(gid), self._on_query)
        except Exception as exc:
            self.session.close()
            raise ZenohError(f"gateway {gid}: cannot declare Zenoh entities: "
                             f"{zenoh_message(exc)}") from exc
        self._closed = False

    def _matching(self, name: str) -> Callable[[Any], None]:
        def cb(status: Any) -> None:
            self._agent_wanted[name] = bool(status.matching)
            self.any_agent_wanted = any(self._agent_wanted.values())
        return cb

    def agent_wanted(self, name: str) -> bool:
        """True while some subscriber matches ``uwb/<id>/agent/<name>/position``."""
        return self._agent_wanted.get(name, False)

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: reply with prepared text, nothing else.
        try:
            query.reply(info_key(self._cfg.gateway_id), self._info(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
            self.queries += 1
        except Exception:
            self.publish_errors += 1

    def _put(self, pub: zenoh.Publisher | zenoh.ext.AdvancedPublisher, text: str) -> None:
        try:
            pub.put(text)
        except Exception:
            # A closed session during shutdown, or a transient transport error: count it;
            # the loop must go on.
            self.publish_errors += 1

    def publish_pose(self, pose_json: str, agents_json: dict[str, str]) -> None:
        """Publish one round: the pose sample and one position sample per agent."""
        if self._closed:
            return
        self._put(self._pose, pose_json)
        for name, text in agents_json.items():
            pub = self._agents.get(name)
            if pub is not None:
                self._put(pub, text)

    def publish_status(self, status_json: str) -> None:
        """Publish a status sample."""
        if not self._closed:
            self._put(self._status, status_json)

    def close(self) -> None:
        """Undeclare the token (subscribers see it go) and close the session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        entities: list[Any] = [self._queryable, self._token, self._status, *self._listeners,
                               *self._agents.values(), self._pose]
        for obj in entities:
            try:
                obj.undeclare()
            except Exception:
                self.publish_errors += 1
        try:
            self.session.close()
        except Exception:
            self.publish_errors += 1
