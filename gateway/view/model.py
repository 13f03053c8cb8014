"""What the live view knows about each gateway, and the JSON frames the page draws.

Zenoh callbacks (:class:`ViewModel` ``on_pose`` / ``on_status`` / ``on_liveliness`` /
``set_body``) only overwrite the newest value under a lock and bump a version number:
nothing queues, so a 1 kHz pose rate costs one dictionary store per pose. Each browser
connection remembers the versions it has sent and asks :meth:`ViewModel.frame_since` for
what changed, at most at display rate: every pose in between is coalesced into the newest
one, and a slow browser sees fresh poses late-free instead of an ever-growing backlog.

The pose and status arrive already validated by :mod:`gateway.client`, and so does the
body of the ``info`` reply (:func:`gateway.client.parse_info_body`, which raises
:class:`~gateway.client.SampleError` naming the field at fault).
:func:`health_from_status` picks the health figures out of a status, keeping only
numbers and strings of the expected type: the rest of a status is free-form and
untrusted.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gateway.client import Pose, Status, key_gateway
from gateway.stats import RateMeter

#: Range-conversion counters that mean a range was refused (``drivers.ranges``).
REJECTED_RANGE_KEYS: tuple[str, ...] = ("unknown_agents", "tx_invalid", "missing",
                                        "implausible", "clock_rejects")


#: Seconds without a pose after which a gateway's pose rate shows as 0.
STALE_S = 2.0


def _get(d: Mapping[str, Any], *path: str) -> Any:
    for key in path:
        if not isinstance(d, Mapping):
            return None
        d = d.get(key)  # type: ignore[assignment]
    return d


def _number(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


def _count(v: object) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else None


def health_from_status(st: Status) -> dict[str, Any]:
    """The figures the page's health panel shows, from a validated status.

    Rates in Hz, latencies in µs, temperature in °C, ages in s; a figure the status does
    not carry (or carries with the wrong type) is None.
    """
    f = st.fields
    ranges = {k: _count(_get(f, "ranges", k)) for k in REJECTED_RANGE_KEYS}
    counted = [v for v in ranges.values() if v is not None]
    range_errors = _count(f.get("range_errors"))
    known = [*counted, *([] if range_errors is None else [range_errors])]
    rejected = sum(known) if known else None
    hub = _get(f, "hub")
    hub_out = None
    if isinstance(hub, Mapping):
        healthy = hub.get("anchors_healthy")
        hub_out = {
            "n_anchors": _count(hub.get("n_anchors")),
            "anchors_healthy": [x for x in healthy if _count(x) is not None]
            if isinstance(healthy, list) else None,
            "blinks_lost": _count(hub.get("blinks_lost")),
            "temperature_c": _number(hub.get("temperature_c")),
            "age_s": _number(hub.get("age_s")),
        }
    period = _number(f.get("period_s"))
    port = _get(f, "serial", "port")
    last_error = _get(f, "serial", "last_error")
    return {
        "serial_state": st.serial_state,
        "serial_port": port if isinstance(port, str) else None,
        "serial_error": last_error if isinstance(last_error, str) else None,
        "serial_bytes_per_s": _number(_get(f, "serial", "bytes_per_s")),
        "serial_line_use": _number(_get(f, "serial", "line_use")),
        "round_rate_hz": 1.0 / period if period else None,
        "latency_p50_us": _number(_get(f, "latency_us", "p50")),
        "latency_p99_us": _number(_get(f, "latency_us", "p99")),
        "skipped": st.skipped,
        "deadline_misses": st.deadline_misses,
        "keeping_up": st.keeping_up,
        "rejected_ranges": rejected,
        "ranges": {**ranges, "range_errors": range_errors},
        "frame_errors": st.frame_errors,
        "seq_gaps": st.seq_gaps,
        "hub_reboots": st.hub_reboots,
        "hub": hub_out,
        "uptime_s": _number(f.get("uptime_s")),
    }


def pose_to_page(pose: Pose) -> dict[str, Any]:
    """A validated pose in the page's form (positions and ``std`` in m)."""
    return {
        "seq": pose.seq,
        "time": pose.time_unix_s,
        "hub_time": pose.hub_time_s,
        "converged": pose.converged,
        "status": pose.status,
        "latency_us": pose.latency_us,
        "agents": [{"name": a.name, "position": a.position_m, "valid": a.valid,
                    "std": a.position_std_m, "raw": a.raw_position_m}
                   for a in pose.agents],
    }


@dataclass
class GatewayState:
    """The newest of everything about one gateway; ``*_v`` are version numbers."""

    gateway: str
    alive: bool | None = None
    poses: int = 0
    pose: dict[str, Any] | None = None
    pose_v: int = 0
    health: dict[str, Any] | None = None
    health_v: int = 0
    body: dict[str, Any] | None = None
    body_v: int = 0
    info_error: str | None = None
    meta_v: int = 0
    rate: RateMeter = field(default_factory=lambda: RateMeter(1.0))
    last_pose_s: float | None = None  # monotonic

    def rate_hz(self, now_s: float) -> float | None:
        """The pose rate, Hz; 0 once no pose came for :data:`STALE_S` (the meter itself
        only moves when a pose arrives)."""
        if self.last_pose_s is not None and now_s - self.last_pose_s > STALE_S:
            return 0.0
        return self.rate.rate


class ViewModel:
    """Thread-safe newest-wins state of every gateway seen, with change versions.

    Callbacks may come from any thread; :meth:`wait` lets a pusher sleep until something
    changed. ``malformed`` is filled in by the server from the subscription's counts.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._gw: dict[str, GatewayState] = {}
        self._version = 0
        self.malformed = 0
        self.last_malformed: str | None = None
        self.client_errors: list[str] = []

    # --- writers (Zenoh threads) --------------------------------------------------------
    def _state(self, gid: str) -> GatewayState:
        s = self._gw.get(gid)
        if s is None:
            s = self._gw[gid] = GatewayState(gid)
        return s

    def _bump(self) -> int:
        self._version += 1
        self._changed.notify_all()
        return self._version

    def on_pose(self, key: str, pose: Pose) -> None:
        """Keep ``pose`` as its gateway's newest (the key names the gateway)."""
        page = pose_to_page(pose)  # outside the lock: the only per-pose work
        with self._lock:
            s = self._state(key_gateway(key))
            s.pose = page
            s.poses += 1
            s.last_pose_s = time.monotonic()
            s.rate.update(s.poses, s.last_pose_s)
            if s.alive is not True:
                s.alive = True
                s.meta_v = self._version + 1
            s.pose_v = self._bump()

    def on_status(self, key: str, status: Status) -> None:
        """Keep the health figures of ``status``."""
        health = health_from_status(status)
        with self._lock:
            s = self._state(key_gateway(key))
            s.health = health
            s.health_v = self._bump()

    def on_liveliness(self, key: str, alive: bool) -> None:
        """Note a gateway's liveliness token appearing or going away. A gateway that
        comes back may run another configuration: its body is fetched again."""
        with self._lock:
            s = self._state(key_gateway(key))
            if alive and s.alive is False:
                s.body = None
                s.body_v = self._version + 1
            s.alive = alive
            s.meta_v = self._bump()

    def set_body(self, gid: str, body: dict[str, Any] | None, error: str | None = None) -> None:
        """Store the body fetched from ``uwb/<gid>/info`` (or why it could not be)."""
        with self._lock:
            s = self._state(gid)
            s.body, s.info_error = body, error
            s.body_v = self._bump()

    def set_malformed(self, count: int, last: str | None) -> None:
        """Note the subscription's count of refused samples (and the latest reason); a
        change is pushed like any other, so a peer sending only garbage is seen."""
        with self._lock:
            if count != self.malformed:
                self.malformed, self.last_malformed = count, last
                self._bump()

    def note_client_error(self, text: str, keep: int = 50) -> None:
        """Keep an error the page reported (shown in the log, read by the tests)."""
        with self._lock:
            self.client_errors.append(text[:2000])
            del self.client_errors[:-keep]

    # --- readers --------------------------------------------------------------------------
    @property
    def version(self) -> int:
        """Increases on every change."""
        with self._lock:
            return self._version

    def wait(self, seen: int, timeout_s: float) -> int:
        """Until the version is past ``seen`` or ``timeout_s`` elapsed; the version."""
        with self._changed:
            self._changed.wait_for(lambda: self._version != seen, timeout_s)
            return self._version

    def gateways_without_body(self) -> list[str]:
        """Gateways seen whose body is not known yet (the info fetcher's work list)."""
        with self._lock:
            return [g for g, s in self._gw.items() if s.body is None and s.alive is not False]

    def frame_since(self, sent: dict[str, tuple[int, int, int, int]]) -> dict[str, Any] | None:
        """What changed since the versions in ``sent`` (updated in place), or None.

        ``sent`` maps a gateway to the (pose, health, body, meta) versions a connection
        has already pushed (and ``""`` to the malformed count it showed); only newer parts
        go into the frame, and only the newest pose.
        """
        out = []
        now = time.monotonic()
        with self._lock:
            for gid, s in sorted(self._gw.items()):
                last = sent.get(gid, (0, 0, 0, 0))
                versions = (s.pose_v, s.health_v, s.body_v, s.meta_v)
                if versions == last:
                    continue
                item: dict[str, Any] = {"id": gid, "alive": s.alive, "poses": s.poses,
                                        "rate_hz": s.rate_hz(now)}
                if s.pose_v != last[0]:
                    item["pose"] = s.pose
                if s.health_v != last[1]:
                    item["health"] = s.health
                if s.body_v != last[2]:
                    item["body"] = s.body
                    item["info_error"] = s.info_error
                sent[gid] = versions
                out.append(item)
            malformed, last_malformed = self.malformed, self.last_malformed
            shown = sent.get("", (0, 0, 0, 0))[0]
            sent[""] = (malformed, 0, 0, 0)
        if not out and malformed == shown:
            return None
        return {"gateways": out, "malformed": malformed, "last_malformed": last_malformed}

    def snapshot(self) -> dict[str, Any]:
        """Everything, for ``/api/state`` (counts per gateway; no pose history)."""
        now = time.monotonic()
        with self._lock:
            return {
                "gateways": {g: {"alive": s.alive, "poses": s.poses, "rate_hz": s.rate_hz(now),
                                 "body": s.body is not None, "info_error": s.info_error,
                                 "seq": None if s.pose is None else s.pose["seq"]}
                             for g, s in sorted(self._gw.items())},
                "malformed": self.malformed,
                "last_malformed": self.last_malformed,
                "client_errors": list(self.client_errors),
            }
