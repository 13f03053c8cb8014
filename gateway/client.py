"""A typed, validating client of the gateway's Zenoh interface (``docs/zenoh-api.md``).

Anything on the Zenoh network can put a sample on ``uwb/<id>/pose``: a buggy tool, an
old gateway, a hostile peer. Consumers must not trust it. :func:`parse_pose` and
:func:`parse_status` turn a payload into frozen dataclasses or raise
:class:`SampleError` saying what was wrong and where (``agents[1].position: …``);
:func:`subscribe` does that for every sample it receives, hands the good ones to the
caller's callbacks and counts and skips the malformed ones, so nothing a peer sends is
ever raised into the caller's code.

Units are SI (metres, radians, seconds) as on the wire; ``*_us`` fields stay in µs.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import orjson

from gateway.errors import GatewayError

_log = logging.getLogger(__name__)

#: The version of the pose and status schemas this client reads (``docs/zenoh-api.md``).
SCHEMA_VERSION = 1

#: Track states an agent may carry (``agents[].track``, tracker on).
TRACK_STATES = ("tracking", "init", "none")

#: Largest 16-bit sequence number.
_SEQ_MAX = 0xFFFF

Vec3 = tuple[float, float, float]


class SampleError(GatewayError):
    """A sample that does not follow the schema; the message names the field at fault."""


@dataclass(frozen=True)
class AgentPose:
    """One agent of a pose (``agents[]``).

    Attributes:
        id: the agent's radio id.
        name: its name in the body definition.
        position_m: ``(x, y, z)`` in the body frame, m; None where not finite.
        azimuth_rad, polar_rad: the limb's orientation, rad; None where not finite.
        valid: the estimate is usable (then ``position_m`` is not None).
        position_std_m: √trace of the position covariance, m (None: unknown).
        track: the tracker's state of the agent ("tracking", "init", "none"); None with
            the tracker off.
        coasting: the tracker carried the agent on its motion model this round.
        raw_position_m, raw_valid: the round's single-frame solve (tracker on only).
    """

    id: int
    name: str
    position_m: Vec3 | None
    azimuth_rad: float | None
    polar_rad: float | None
    valid: bool
    position_std_m: float | None = None
    track: str | None = None
    coasting: bool | None = None
    raw_position_m: Vec3 | None = None
    raw_valid: bool | None = None


@dataclass(frozen=True)
class Pose:
    """One ``uwb/<id>/pose`` sample (field meanings in ``docs/zenoh-api.md``)."""

    gateway: str
    seq: int
    hub_time_s: float
    time_unix_s: float
    agents: tuple[AgentPose, ...]
    offsets_m: Mapping[str, float | None]
    iterations: int
    converged: bool
    status: str
    residual_rms_m: float | None = None
    chi2_per_dof: float | None = None
    warm_start: bool | None = None
    solve_us: float | None = None
    skipped: int | None = None
    wait_us: float | None = None
    latency_us: float | None = None

    def agent(self, name: str) -> AgentPose | None:
        """The agent called ``name``, or None."""
        return next((a for a in self.agents if a.name == name), None)


@dataclass(frozen=True)
class Status:
    """One ``uwb/<id>/status`` sample: the fields clients use most, typed, and the whole
    message read-only in ``fields`` (new fields may appear there at any time)."""

    gateway: str
    time_unix_s: float
    serial_state: str | None
    skipped: int | None
    deadline_misses: int | None
    keeping_up: bool | None
    seq_gaps: int | None
    hub_reboots: int | None
    frame_errors: int | None
    fields: Mapping[str, Any] = field(repr=False)


# --- validation -----------------------------------------------------------------------

def _loads(payload: bytes | str, what: str) -> dict[str, Any]:
    try:
        obj = orjson.loads(payload)  # strict JSON: no NaN, no trailing garbage
    except orjson.JSONDecodeError as exc:
        raise SampleError(f"{what}: not JSON ({exc})") from exc
    if not isinstance(obj, dict):
        raise SampleError(f"{what}: expected a JSON object, got {_kind(obj)}")
    return obj


def _kind(v: object) -> str:
    if v is None:
        return "null"
    return {bool: "a boolean", int: "a number", float: "a number", str: "a string",
            list: "an array", dict: "an object"}.get(type(v), type(v).__name__)


def _require(obj: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise SampleError(f"{where}{key}: missing")
    return obj[key]


def _str(v: object, where: str) -> str:
    if not isinstance(v, str):
        raise SampleError(f"{where}: expected a string, got {_kind(v)}")
    return v


def _bool(v: object, where: str) -> bool:
    if not isinstance(v, bool):
        raise SampleError(f"{where}: expected true or false, got {_kind(v)}")
    return v


def _int(v: object, where: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise SampleError(f"{where}: expected an integer, got {_kind(v)}")
    if v < lo or (hi is not None and v > hi):
        raise SampleError(f"{where}: {v} outside {lo}..{'' if hi is None else hi}")
    return v


def _num(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SampleError(f"{where}: expected a number, got {_kind(v)}")
    x = float(v)
    if not math.isfinite(x):  # orjson never yields one; a caller's dict might
        raise SampleError(f"{where}: {x} is not finite")
    return x


def _opt_num(v: object, where: str) -> float | None:
    return None if v is None else _num(v, where)


def _opt_int(v: object, where: str) -> int | None:
    return None if v is None else _int(v, where)


def _vec3(v: object, where: str) -> Vec3 | None:
    if not isinstance(v, list) or len(v) != 3:
        raise SampleError(f"{where}: expected [x, y, z], got {_kind(v)}"
                          + (f" of {len(v)}" if isinstance(v, list) else ""))
    xs = [_opt_num(x, f"{where}[{k}]") for k, x in enumerate(v)]
    if any(x is None for x in xs):
        return None
    return (xs[0], xs[1], xs[2])  # type: ignore[return-value]


def _agent(a: object, where: str) -> AgentPose:
    if not isinstance(a, dict):
        raise SampleError(f"{where}: expected an object, got {_kind(a)}")
    pos = _vec3(_require(a, "position", f"{where}."), f"{where}.position")
    valid = _bool(_require(a, "valid", f"{where}."), f"{where}.valid")
    if valid and pos is None:
        raise SampleError(f"{where}: valid without a finite position")
    track = a.get("track")
    if track is not None and track not in TRACK_STATES:
        raise SampleError(f"{where}.track: {track!r} is not one of {', '.join(TRACK_STATES)}")
    coasting = a.get("coasting")
    if coasting is not None:
        coasting = _bool(coasting, f"{where}.coasting")
    raw_pos = raw_valid = None
    raw = a.get("raw")
    if raw is not None:
        if not isinstance(raw, dict):
            raise SampleError(f"{where}.raw: expected an object, got {_kind(raw)}")
        raw_pos = _vec3(_require(raw, "position", f"{where}.raw."), f"{where}.raw.position")
        raw_valid = _bool(_require(raw, "valid", f"{where}.raw."), f"{where}.raw.valid")
    return AgentPose(
        id=_int(_require(a, "id", f"{where}."), f"{where}.id"),
        name=_str(_require(a, "name", f"{where}."), f"{where}.name"),
        position_m=pos,
        azimuth_rad=_opt_num(a.get("azimuth"), f"{where}.azimuth"),
        polar_rad=_opt_num(a.get("polar"), f"{where}.polar"),
        valid=valid,
        position_std_m=_opt_num(a.get("position_std"), f"{where}.position_std"),
        track=track,
        coasting=coasting,
        raw_position_m=raw_pos,
        raw_valid=raw_valid,
    )


def pose_from_dict(d: Mapping[str, Any]) -> Pose:
    """Validate an already decoded pose message.

    Raises:
        SampleError: a required field is missing or a field has the wrong type or range.
    """
    agents = _require(d, "agents", "")
    if not isinstance(agents, list):
        raise SampleError(f"agents: expected an array, got {_kind(agents)}")
    offsets = d.get("offsets", {})
    if not isinstance(offsets, dict):
        raise SampleError(f"offsets: expected an object, got {_kind(offsets)}")
    parsed = tuple(_agent(a, f"agents[{k}]") for k, a in enumerate(agents))
    names = [a.name for a in parsed]
    if len(set(names)) != len(names):
        raise SampleError(f"agents: names repeat ({', '.join(names)})")
    return Pose(
        gateway=_str(_require(d, "gateway", ""), "gateway"),
        seq=_int(_require(d, "seq", ""), "seq", 0, _SEQ_MAX),
        hub_time_s=_num(_require(d, "hub_time", ""), "hub_time"),
        time_unix_s=_num(_require(d, "time", ""), "time"),
        agents=parsed,
        offsets_m=MappingProxyType({_str(g, "offsets key"): _opt_num(v, f"offsets.{g}")
                                    for g, v in offsets.items()}),
        iterations=_int(_require(d, "iterations", ""), "iterations"),
        converged=_bool(_require(d, "converged", ""), "converged"),
        status=_str(_require(d, "status", ""), "status"),
        residual_rms_m=_opt_num(d.get("residual_rms"), "residual_rms"),
        chi2_per_dof=_opt_num(d.get("chi2_per_dof"), "chi2_per_dof"),
        warm_start=None if d.get("warm_start") is None
        else _bool(d["warm_start"], "warm_start"),
        solve_us=_opt_num(d.get("solve_us"), "solve_us"),
        skipped=_opt_int(d.get("skipped"), "skipped"),
        wait_us=_opt_num(d.get("wait_us"), "wait_us"),
        latency_us=_opt_num(d.get("latency_us"), "latency_us"),
    )


def parse_pose(payload: bytes | str) -> Pose:
    """Decode and validate one ``uwb/<id>/pose`` payload.

    Raises:
        SampleError: not JSON, not an object, or not the pose schema (the message
            names the field, e.g. ``agents[0].position[2]: expected a number``).
    """
    return pose_from_dict(_loads(payload, "pose"))


def _section(d: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    v = d.get(key)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise SampleError(f"{key}: expected an object, got {_kind(v)}")
    return v


def status_from_dict(d: Mapping[str, Any]) -> Status:
    """Validate an already decoded status message.

    Raises:
        SampleError: a field clients rely on is missing or of the wrong type.
    """
    serial = _section(d, "serial")
    rounds = _section(d, "rounds")
    errors = _section(d, "decoder_errors")
    state = serial.get("state")
    keeping = rounds.get("keeping_up")
    return Status(
        gateway=_str(_require(d, "gateway", ""), "gateway"),
        time_unix_s=_num(_require(d, "time", ""), "time"),
        serial_state=None if state is None else _str(state, "serial.state"),
        skipped=_opt_int(rounds.get("skipped"), "rounds.skipped"),
        deadline_misses=_opt_int(rounds.get("deadline_misses"), "rounds.deadline_misses"),
        keeping_up=None if keeping is None else _bool(keeping, "rounds.keeping_up"),
        seq_gaps=_opt_int(d.get("seq_gaps"), "seq_gaps"),
        hub_reboots=_opt_int(d.get("hub_reboots"), "hub_reboots"),
        frame_errors=sum(_int(v, f"decoder_errors.{k}") for k, v in errors.items())
        if "decoder_errors" in d else None,
        fields=MappingProxyType(dict(d)),
    )


def _point(v: object, where: str) -> list[float]:
    """A position that must be finite: ``[x, y, z]`` in metres."""
    xyz = _vec3(v, where)
    if xyz is None:
        raise SampleError(f"{where}: expected [x, y, z] in metres, got a null coordinate")
    return list(xyz)


def _name(v: object, where: str) -> str:
    if not _str(v, where):
        raise SampleError(f"{where}: expected a non-empty string")
    return str(v)


def _array(d: Mapping[str, Any], key: str, where: str) -> list[Any]:
    v = d.get(key, [])
    if not isinstance(v, list):
        raise SampleError(f"{where}{key}: expected an array, got {_kind(v)}")
    return v


def parse_info_body(payload: bytes | str) -> dict[str, Any]:
    """The body geometry of an ``uwb/<id>/info`` reply (``config.body``), checked.

    Returns ``{"name", "anchors": [{"name", "position"}], "joints": [...],
    "agents": [{"name", "parent", "length_m"}]}``, positions in metres, body frame.

    Raises:
        SampleError: not JSON, no ``config.body``, or a field of the geometry missing or
            of the wrong type (named, e.g. ``body.anchors[2].position_m``).
    """
    d = _loads(payload, "info")
    config = d.get("config")
    body = config.get("body") if isinstance(config, dict) else None
    if not isinstance(body, dict):
        raise SampleError("info: no config.body object")
    points = {}
    for kind in ("anchors", "joints"):
        points[kind] = [
            {"name": _name(p.get("name") if isinstance(p, dict) else None,
                           f"body.{kind}[{k}].name"),
             "position": _point(p.get("position_m") if isinstance(p, dict) else None,
                                f"body.{kind}[{k}].position_m")}
            for k, p in enumerate(_array(body, kind, "body."))
        ]
    agents = []
    for k, a in enumerate(_array(body, "agents", "body.")):
        if not isinstance(a, dict):
            raise SampleError(f"body.agents[{k}]: expected an object, got {_kind(a)}")
        length = _num(a.get("length_m"), f"body.agents[{k}].length_m")
        if length <= 0:
            raise SampleError(f"body.agents[{k}].length_m: {length} must be positive (m)")
        agents.append({"name": _name(a.get("name"), f"body.agents[{k}].name"),
                       "parent": _name(a.get("parent"), f"body.agents[{k}].parent"),
                       "length_m": length})
    name = body.get("name")
    return {"name": name if isinstance(name, str) else "", **points, "agents": agents}


def parse_status(payload: bytes | str) -> Status:
    """Decode and validate one ``uwb/<id>/status`` payload.

    Raises:
        SampleError: not JSON, not an object, or not the status schema.
    """
    return status_from_dict(_loads(payload, "status"))


# --- subscribing ----------------------------------------------------------------------

def key_gateway(key: str) -> str:
    """The gateway id in a key ``uwb/<id>/…`` (the key itself when it has no id)."""
    parts = key.split("/")
    return parts[1] if len(parts) > 1 else key


@dataclass
class SampleCounts:
    """What a subscription received: good samples by kind, malformed ones, callback
    errors, the latest reason a sample was refused (with its key), and — with
    ``subscribe(history=True)`` — the poses the gateway published that never arrived."""

    poses: int = 0
    statuses: int = 0
    malformed: int = 0
    callback_errors: int = 0
    last_error: str | None = None
    missed: int = 0


class Subscription:
    """The subscribers :func:`subscribe` declared; :meth:`close` undeclares them.

    ``counts`` is updated from Zenoh's threads (plain integers under a lock).
    """

    def __init__(self, session: Any, owns_session: bool) -> None:
        self.session = session
        self._owns = owns_session
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self.counts = SampleCounts()

    def _missed(self, miss: Any) -> None:
        # Zenoh's thread: a gap of miss.nb poses in one publisher's sequence numbers.
        with self._lock:
            self.counts.missed += int(miss.nb)

    def _deliver(self, kind: str, parse: Callable[[bytes], Any],
                 callback: Callable[[str, Any], None] | None) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                value = parse(sample.payload.to_bytes())
            except SampleError as exc:
                with self._lock:
                    self.counts.malformed += 1
                    self.counts.last_error = f"{key}: {exc}"
                return
            with self._lock:
                if kind == "pose":
                    self.counts.poses += 1
                else:
                    self.counts.statuses += 1
            if callback is None:
                return
            try:
                callback(key, value)
            except Exception:  # the caller's bug must not take Zenoh's thread down
                with self._lock:
                    self.counts.callback_errors += 1
                _log.exception("%s callback failed on %s", kind, key)
        return cb

    def close(self) -> None:
        """Undeclare the subscribers (and close the session if :func:`subscribe` opened
        it)."""
        for s in reversed(self._subs):  # a miss listener before its subscriber
            try:
                s.undeclare()
            except Exception as exc:  # already closed with the session
                _log.debug("undeclare: %s", exc)
        self._subs.clear()
        if self._owns:
            self.session.close()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe(gateway: str = "*", on_pose: Callable[[str, Pose], None] | None = None, *,
              on_status: Callable[[str, Status], None] | None = None,
              on_liveliness: Callable[[str, bool], None] | None = None,
              config: Any = None, session: Any = None, history: bool = False
              ) -> Subscription:
    """Subscribe to one gateway's (or, with a glob such as ``*``, every gateway's) poses,
    status and liveliness.

    Callbacks run on Zenoh's threads with the sample's key; keep them short (put into a
    queue). Malformed samples are counted in ``Subscription.counts`` and skipped; an
    exception in a callback is logged and counted, never propagated.

    Args:
        gateway: the gateway id or a Zenoh glob over ids.
        on_pose, on_status: receive ``(key, Pose)`` / ``(key, Status)``.
        on_liveliness: receives ``(key, alive)`` for the gateways' liveliness tokens
            (existing ones first).
        config: a ``zenoh.Config`` for a session this call opens (and ``close`` closes);
            by default :func:`gateway.zenoh_io.client_config` with no endpoint.
        session: an open ``zenoh.Session`` to use instead (left open by ``close``).
        history: subscribe to poses with an advanced subscriber: first the poses of the
            last second each gateway still holds (so a late joiner starts with recent
            ones; they arrive as ``on_pose`` calls like any other), and every gap in a
            gateway's pose sequence counted in ``counts.missed``. Plain subscribers
            (the default) receive the same live poses and learn of neither.

    Raises:
        gateway.errors.ZenohError: the session cannot be opened.
    """
    from gateway.zenoh_io import PREFIX, client_config, open_session

    owns = session is None
    if session is None:
        session = open_session(config if config is not None
                               else client_config(shared_memory=False), "client")
    sub = Subscription(session, owns)
    try:
        if on_pose is not None:
            key, deliver = f"{PREFIX}/{gateway}/pose", sub._deliver("pose", parse_pose, on_pose)
            if history:
                import zenoh.ext

                from gateway.zenoh_io import POSE_HISTORY_S

                adv = zenoh.ext.declare_advanced_subscriber(
                    session, key, deliver, history=zenoh.ext.HistoryConfig(
                        detect_late_publishers=True, max_age=POSE_HISTORY_S))
                sub._subs.append(adv)
                sub._subs.append(adv.sample_miss_listener(sub._missed))
            else:
                sub._subs.append(session.declare_subscriber(key, deliver))
        if on_status is not None:
            sub._subs.append(session.declare_subscriber(
                f"{PREFIX}/{gateway}/status", sub._deliver("status", parse_status, on_status)))
        if on_liveliness is not None:
            def alive(sample: Any) -> None:
                try:
                    on_liveliness(str(sample.key_expr), not str(sample.kind).endswith("DELETE"))
                except Exception:
                    with sub._lock:
                        sub.counts.callback_errors += 1
                    _log.exception("liveliness callback failed")

            sub._subs.append(session.liveliness().declare_subscriber(
                f"{PREFIX}/{gateway}", alive, history=True))
    except Exception:
        sub.close()
        raise
    return sub
