"""Gateway configuration: one TOML file, validated on load, overridable from the command line.

Sections (each key's type, range, default and meaning: ``docs/config.md``)::

    [gateway]  [body]  [clock_groups]  [serial]  [antenna_delays]  [solver]  [predictor]
    [tracker]  [zenoh]  [record]

Every key is declared once, as a field of the frozen dataclasses below:
``name: type = setting(default, doc, lo=..., hi=..., unit=..., choices=...)`` keeps its TOML
name, documentation, range and choices in the field's metadata. Derived from that one
declaration are

* parsing and the error messages (:func:`config_from_dict`: type from the annotation,
  range and choices from the metadata, a ``parse`` hook where a key needs more),
* the plain-data form :meth:`GatewayConfig.to_dict` (``check-config --print``, the
  ``info`` queryable),
* the key tables of ``docs/config.md`` (:func:`render_docs`), which sit between
  ``<!-- keys of [section] ... -->`` and ``<!-- end of generated keys -->`` markers;
  ``tests/test_gateway_config_docs.py`` fails when they differ. Regenerate them with
  ``python -m gateway.config --write-docs docs/config.md``.

The sections that are not a set of scalars ([body], [clock_groups], [antenna_delays],
which all modify the body) are declared as :class:`Key` lists and parsed by dedicated
code (:func:`_body`) that takes the ranges and choices from those declarations.

Every error is a :class:`~gateway.errors.ConfigError` whose message begins with the
dotted key at fault (``serial.baudrate: ...``), prefixed by the file name when loading.

A dataclass-metadata schema rather than a decoding library (msgspec, pydantic): the TOML
shape is not the attribute shape ([gateway] keys live on :class:`GatewayConfig` itself,
``id`` is ``gateway_id``, three sections fold into the body), the messages must stay in
this dotted-key form, and the CLI imports this module on every command: the schema adds
no dependency, and a few ms of standard-library dataclass set-up to the import.
"""

from __future__ import annotations

import math
import re
import sys
import tomllib
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.transport import BAUD_MAX, BAUD_MIN
from gateway.errors import ConfigError
from solver.body import (
    ANCHOR_CLOCK,
    BUILTIN_BODIES,
    CLOCK_CASES,
    Body,
    body_from_dict,
    builtin_body,
    load_body,
)
from solver.errors import BodyError
from solver.registry import DEFAULT_PREDICTOR, DEFAULT_SOLVER, PREDICTORS, SOLVERS
from solver.track import TrackerSettings

#: Solver names of the registry (``solver.registry.SOLVERS``).
KNOWN_SOLVERS = tuple(SOLVERS)
#: Predictor names of the registry (``solver.registry.PREDICTORS``).
KNOWN_PREDICTORS = tuple(PREDICTORS)
ZENOH_MODES = ("peer", "client", "router")
#: Default Zenoh listen endpoint of a gateway in peer mode.
DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

#: A key's parser: (its declaration, the TOML value or the default when absent, the
#: directory relative paths are resolved against) → the validated value.
Parser = Callable[["Key", Any, Path], Any]

_META = "gateway.config"


@dataclass(frozen=True)
class Key:
    """The declaration of one TOML key: what parsing, errors and the docs need of it.

    ``lo``/``hi`` bound numbers (inclusive, in ``unit``); ``choices`` lists the allowed
    strings; ``shown`` replaces the TOML literal of ``default`` in the docs where the
    default is not a plain value ("unset", "the body's"); ``attr`` is the dataclass
    attribute the value goes to (None for the keys of the special sections).
    """

    section: str
    name: str
    kind: str
    doc: str
    default: Any = None
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    choices: tuple[str, ...] = ()
    shown: str | None = None
    attr: str | None = None
    parse: Parser | None = None

    @property
    def dotted(self) -> str:
        """``section.name``, as error messages name the key."""
        return f"{self.section}.{self.name}"

    def value(self, table: Mapping[str, Any], base: Path) -> Any:
        """This key's validated value in ``table`` (its default when absent).

        Raises:
            ConfigError: the value is invalid; the message starts with the dotted key.
        """
        if self.parse is None:
            raise TypeError(f"{self.dotted}: has no parser (parsed by dedicated code)")
        return self.parse(self, table.get(self.name, self.default), base)


def setting(default: Any = MISSING, doc: str = "", *, toml: str | None = None,
            lo: float | None = None, hi: float | None = None, unit: str = "",
            choices: Sequence[str] = (), shown: str | None = None,
            parse: Parser | None = None, kind: str | None = None,
            factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field that is a TOML key: its default and its declaration.

    ``toml``: the TOML name when it is not the attribute's; ``parse``/``kind``: a parser
    and its docs type name for values that the annotation alone does not describe;
    ``factory``: a default factory for mutable defaults. The other arguments are those
    of :class:`Key`. The metadata is a :class:`Key` that :func:`_keys_of` completes with
    the section, the attribute, the default and (from the annotation) parser and kind.
    """
    meta = {_META: Key(section="", name=toml or "", kind=kind or "", doc=doc, lo=lo, hi=hi,
                       unit=unit, choices=tuple(choices), shown=shown, parse=parse)}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# --- parsers: the annotation's type, then the declared range and choices -------------------

def _choice(k: Key, v: str) -> str:
    if k.choices and v not in k.choices:
        raise ConfigError(f"{k.dotted}: {v!r} is not one of {', '.join(k.choices)}")
    return v


def _parse_str(k: Key, v: Any, base: Path) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{k.dotted}: {v!r} must be a non-empty string")
    return _choice(k, v)


def _parse_opt_str(k: Key, v: Any, base: Path) -> str | None:
    if v is None:  # absent (TOML has no null)
        return None
    if not isinstance(v, str):
        raise ConfigError(f"{k.dotted}: {v!r} must be a string")
    return _choice(k, v)


def _parse_bool(k: Key, v: Any, base: Path) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{k.dotted}: {v!r} must be true or false")
    return v


def _parse_int(k: Key, v: Any, base: Path) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{k.dotted}: {v!r} must be an integer")
    if k.lo is not None and k.hi is not None and not k.lo <= v <= k.hi:
        raise ConfigError(f"{k.dotted}: {v} outside {k.lo}..{k.hi}")
    return v


def _parse_float(k: Key, v: Any, base: Path) -> float:
    return _number(v, k.dotted, k.lo, k.hi)


def _number(v: Any, dotted: str, lo: float | None, hi: float | None) -> float:
    """A finite TOML number (an integer is accepted) within [lo, hi], as a float."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{dotted}: {v!r} must be a finite number")
    if lo is not None and hi is not None and not lo <= v <= hi:
        raise ConfigError(f"{dotted}: {v} outside {float(lo)}..{float(hi)}")
    return float(v)


#: Parser and docs type name of each annotation a plain key may have.
_BY_TYPE: dict[object, tuple[Parser, str]] = {
    str: (_parse_str, "string"),
    str | None: (_parse_opt_str, "string"),
    bool: (_parse_bool, "boolean"),
    int: (_parse_int, "integer"),
    float: (_parse_float, "number"),
}


def _parse_gateway_id(k: Key, v: Any, base: Path) -> str:
    v = _parse_str(k, v, base)
    if not _ID_RE.match(v):
        raise ConfigError(
            f"{k.dotted}: {v!r} must be letters, digits, '_', '-' or '.' "
            "(it is a Zenoh key segment)"
        )
    return v


def _resolve(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def _parse_path(k: Key, v: Any, base: Path) -> str | None:
    """A path relative to the configuration file's directory; None when absent."""
    s = _parse_opt_str(k, v, base)
    return None if s is None else str(_resolve(base, s))


def _parse_dir_or_off(k: Key, v: Any, base: Path) -> str | None:
    """Like :func:`_parse_path`, and an empty string also means "off"."""
    s = _parse_opt_str(k, v, base)
    return None if not s else str(_resolve(base, s))


def _parse_endpoints(k: Key, v: Any, base: Path) -> tuple[str, ...] | None:
    if v is None:
        return None
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list):
        raise ConfigError(f"{k.dotted}: must be a list of endpoints like 'tcp/127.0.0.1:7447'")
    return tuple(_check_endpoint(e, f"{k.dotted}[{i}]") for i, e in enumerate(v))


#: Zenoh link protocols whose address is host:port.
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def _check_endpoint(e: Any, key: str) -> str:
    """A Zenoh endpoint, ``protocol/address[?metadata][#config]``, checked as far as it
    can be without opening it: for the IP protocols the address must be host:port with a
    port in 0..65535, so a typo is a configuration error instead of a failed session
    (listen) or a silently unreachable router (connect)."""
    example = "protocol/address, e.g. tcp/127.0.0.1:7447"
    if not isinstance(e, str) or "/" not in e or e.startswith("/") or e.endswith("/"):
        raise ConfigError(f"{key}: {e!r} is not a Zenoh endpoint ({example})")
    proto, _, rest = e.partition("/")
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    if proto in _HOST_PORT_PROTOCOLS:
        host, sep, port = addr.rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ConfigError(f"{key}: {e!r}: a {proto} address is host:port with a port in "
                              f"0..65535 ({example})")
    return e


def _parse_solver_options(k: Key, v: Any, base: Path) -> dict[str, Any]:
    """The solver's keyword options. A [solver] key is refused here: the daemon passes
    ``solver.max_iterations`` to every solve, which overrides a constructor value, so a
    second place to set it would be silently ignored."""
    if not isinstance(v, Mapping):
        raise ConfigError(f"{k.dotted}: must be a table of keyword options for the solver")
    for name in v:
        if name in _SOLVER_KEY_NAMES:
            raise ConfigError(f"{k.dotted}.{name}: not a solver option here; set "
                              f"{k.section}.{name} (the one place for it)")
    return dict(v)


# --- the declaration: one field per key -------------------------------------------------------

@dataclass(frozen=True)
class SerialConfig:
    """Serial link ([serial])."""

    port: str = setting(
        "/dev/uwb-hub0",
        "device path, `/dev/serial/by-id/...` link, or pyserial URL "
        "(`socket://127.0.0.1:9000`, `spy://...`)")
    baudrate: int = setting(
        921600,
        "a rate the port supports; the hub's must match. The status reports the share of it "
        "in use (`serial.line_use`); the full body (16 agents, 8 anchors, ≈ 900 bytes per "
        "round) fills 98 % of 921,600 baud at 100 Hz, so it needs a faster link for more",
        lo=BAUD_MIN, hi=BAUD_MAX, unit="baud")
    read_timeout_s: float = setting(
        0.5,
        "longest wait of one serial read: how often a quiet line is checked for a removed "
        "device; the reader wakes only for data or this timeout (shutdown closes the port, "
        "so it does not wait for it)",
        lo=0.001, hi=1.0, unit="s")


@dataclass(frozen=True)
class SolverConfig:
    """Solver choice and the real-time budget ([solver]).

    The deadline of one solve is ``deadline_fraction`` × the measured update period,
    clamped to [``deadline_min_s``, ``deadline_max_s``]; ``initial_period_s`` is used
    until the period has been measured.
    """

    name: str = setting(DEFAULT_SOLVER, "the solver (`solver.registry`)",
                        choices=KNOWN_SOLVERS)
    max_iterations: int = setting(
        20,
        "LM iteration cap per round and solver component (a clock group with the agents "
        "that depend on it); a round's reported `iterations` is its largest component's, "
        "and includes the global search's iterations (`init_iterations`, 30 per candidate) "
        "on a cold start or lost track, so it can exceed this cap. The only place to set "
        "it: `options.max_iterations` is refused",
        lo=1, hi=10_000)
    deadline_fraction: float = setting(
        0.5, "a round's solve budget is this fraction of the measured round period ...",
        lo=0.01, hi=10.0)
    deadline_min_s: float = setting(0.0002, "... clamped to at least this ...",
                                    lo=0.0, hi=10.0, unit="s")
    deadline_max_s: float = setting(0.05, "... and at most this (not below `deadline_min_s`)",
                                    lo=1e-5, hi=10.0, unit="s")
    initial_period_s: float = setting(
        0.01,
        "period assumed until it has been measured (the first 3 rounds; the 4th has a "
        "measured period)",
        lo=1e-5, hi=10.0, unit="s")
    interim: bool = setting(
        True,
        "on a first start (the compiled path not yet in numba's cache), serve at once with "
        "the interim path (numpy/scipy solver, Python driver, no tracker) while a child "
        "process compiles, then swap the compiled path in; false: publish nothing until "
        "it is compiled (a minute or more). docs/daemon.md, \"First start\"")
    options: Mapping[str, Any] = setting(
        doc="keyword options passed to the solver's constructor, e.g. `{ robust = \"huber\" }`; "
            "an unknown option or bad value is an error. Keys of `[solver]` itself "
            "(`max_iterations`) are refused here",
        factory=dict, kind="table", parse=_parse_solver_options)


@dataclass(frozen=True)
class PredictorConfig:
    """Warm-start predictor ([predictor]) of the single-round solve when the tracker is
    off. The resets apply to the tracker too: after a hub reboot, after a gap in hub time
    longer than ``reset_gap_s`` and after ``reset_after_invalid`` consecutive rounds
    without a valid agent; shorter gaps (lost frames) are coasted through by
    prediction."""

    name: str = setting(DEFAULT_PREDICTOR, "warm start of the single-round solve with "
                        "`[tracker] enabled = false` (`solver.predict`)",
                        choices=KNOWN_PREDICTORS)
    reset_gap_s: float = setting(0.5, "a gap in hub time longer than this restarts cold",
                                 lo=0.0, hi=3600.0, unit="s")
    reset_after_invalid: int = setting(
        5, "this many rounds in a row without a valid agent restart cold",
        lo=1, hi=1_000_000, unit="rounds")



_TRACK = TrackerSettings()


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker ([tracker], ``solver.track``): the published pose is the robust MAP
    estimate of a motion model combined with each round's ranges; the single-round solve
    stays in each agent's ``raw``. Off, the pose is the single-round solve, warm-started
    by ``[predictor]``. Model and defaults: ``docs/tracking.md``."""

    enabled: bool = setting(True, "publish the tracked estimate (off: the single-round "
                            "solve, as before the tracker)")
    angle_accel_psd: float = setting(
        _TRACK.angle_accel_psd, "white angular-acceleration density of the limb model at "
        "adaptive scale 1", lo=1e-6, hi=1e6, unit="rad²/s³")
    adapt_min: float = setting(_TRACK.adapt_min, "lowest adaptive scale of that density "
                               "(calm motion)", lo=1e-4, hi=1.0)
    adapt_max: float = setting(_TRACK.adapt_max, "highest adaptive scale (brisk motion)",
                               lo=1.0, hi=1e6)
    adapt_gain: float = setting(_TRACK.adapt_gain, "step of the scale's logarithm per "
                                "round and unit of excess normalised correction; 0 = fixed",
                                lo=0.0, hi=1.0)
    offset_accel_psd: float = setting(
        _TRACK.offset_accel_psd, "white acceleration density of each clock group's range "
        "offset", lo=1e-9, hi=1e6, unit="m²/s³")
    offset_phase_std_m: float = setting(
        _TRACK.offset_phase_std_m, "white phase noise of each offset per round", lo=0.0, hi=1.0,
        unit="m")
    nlos_mean_m: float = setting(_TRACK.nlos_mean_m, "mean extra length of an NLOS range "
                                 "(exponential)", lo=1e-4, hi=10.0, unit="m")
    nlos_prior_good: float = setting(
        _TRACK.nlos_prior_good, "prior probability that a range with a high quality byte "
        "is NLOS", lo=0.0, hi=0.999)
    nlos_prior_bad: float = setting(
        _TRACK.nlos_prior_bad, "prior probability that a range with a low quality byte is "
        "NLOS", lo=0.0, hi=0.999)
    quality_mid: float = setting(_TRACK.quality_mid, "quality byte half-way between the two "
                                 "(logistic map)", lo=1.0, hi=255.0)
    quality_width: float = setting(_TRACK.quality_width, "width of that logistic step",
                                   lo=0.1, hi=255.0, unit="quality bytes")
    max_position_std_m: float = setting(
        _TRACK.max_position_std_m, "an agent is `valid` while its position σ (√ trace of "
        "its covariance) is at most this", lo=1e-4, hi=10.0, unit="m")
    reinit_after: int = setting(
        _TRACK.reinit_after, "rounds in a row of disagreement between a track and its data "
        "(or a well-fitting single-round solve) before it restarts from that solve",
        lo=1, hi=10_000, unit="rounds")

    def settings(self) -> TrackerSettings:
        """The tracker's settings of this section.

        Raises:
            solver.errors.OptionError: an inconsistent combination (e.g. adapt bounds).
        """
        from dataclasses import fields as _fields

        return TrackerSettings(**{f.name: getattr(self, f.name)
                                  for f in _fields(TrackerSettings)}).validated()


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings ([zenoh]). ``None`` means "not set here": the user's Zenoh
    config file decides, or without one the gateway default (peer, listening on
    tcp/127.0.0.1:7447). Multicast scouting is off unless enabled here."""

    config_file: str | None = setting(
        None, "Zenoh's own configuration (JSON5): routers, TLS, access control",
        kind="path", parse=_parse_path)
    mode: str | None = setting(None, "the session's mode", choices=ZENOH_MODES,
                               shown="unset → `peer`")
    listen: tuple[str, ...] | None = setting(
        None, "listen endpoints (a single string is one endpoint)",
        kind="endpoint list", parse=_parse_endpoints,
        shown="unset → `[" + ", ".join(f'"{e}"' for e in DEFAULT_LISTEN) + "]` in peer/router mode")
    connect: tuple[str, ...] | None = setting(
        None, "endpoints to connect to (routers, other peers)",
        kind="endpoint list", parse=_parse_endpoints)
    multicast_scouting: bool = setting(
        False,
        "multicast discovery; off so nothing leaves the machine uninvited. Applied over the "
        "Zenoh config file too (the one key that is: Zenoh's own default is on)")

    def effective_mode(self) -> str:
        """The mode the session is opened in when no config file overrides it."""
        return self.mode or "peer"


@dataclass(frozen=True)
class RecordConfig:
    """Raw-byte recording ([record]). ``dir`` None = off. Files rotate at
    ``max_file_bytes``; the oldest are deleted beyond ``max_files`` (0 = keep all)."""

    dir: str | None = setting(
        None,
        "keep the raw bytes received, in rotating files `<id>-<UTC time>-<n>.bin` "
        "(`\"\"` = off too)",
        kind="path", parse=_parse_dir_or_off, shown="unset (off)")
    max_file_bytes: int = setting(64 * 1024 * 1024, "rotate at this size",
                                  lo=4096, hi=1 << 40, unit="bytes")
    max_files: int = setting(
        100, "keep at most this many files (oldest deleted; `0` = keep all)",
        lo=0, hi=1_000_000)


@dataclass(frozen=True)
class GatewayConfig:
    """The whole validated configuration of one gateway instance.

    Its own keys are those of [gateway]; the other sections are its dataclass
    attributes, except [body], [clock_groups] and [antenna_delays], which make ``body``.
    """

    body: Body
    gateway_id: str = setting(
        "hub0",
        "gateway id, the Zenoh key segment `uwb/<id>/...` (letters, digits, `_ - .`)",
        toml="id", parse=_parse_gateway_id)
    status_period_s: float = setting(1.0, "period of `uwb/<id>/status`",
                                     lo=0.05, hi=3600.0, unit="s")
    stats_window: int = setting(
        2000, "rounds in the sliding window of the latency / solve-time / iteration percentiles",
        lo=10, hi=10_000_000, unit="rounds")
    handoff_depth: int = setting(
        8,
        "rounds the reader may queue for the solver at least (the queue grows to hold every "
        "round within the wait below); when full the oldest is skipped (`1` = newest only, "
        "no queue)",
        lo=1, hi=1000, unit="rounds")
    handoff_max_wait: float = setting(
        3.0,
        "a queued round that has waited longer than this many round periods is skipped when "
        "a newer one is waiting ...",
        lo=0.0, hi=1000.0, unit="periods")
    handoff_min_wait_s: float = setting(
        0.01, "... but not before it has waited this long (`0` = periods only)",
        lo=0.0, hi=10.0, unit="s")
    handoff_catch_up_s: float = setting(
        0.05,
        "while the loop keeps up, a queued round may wait this long instead (`0` = never "
        "longer than the two above)",
        lo=0.0, hi=10.0, unit="s")
    serial: SerialConfig = field(default_factory=SerialConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (as published by the ``info`` queryable and printed by
        ``check-config --print``): every declared key of every section, by TOML name."""
        out: dict[str, Any] = {"source": self.source}
        for sec in SECTIONS:
            if sec.name == "body":
                out["body"] = self.body.to_dict()
            elif sec.cls is not None:
                obj = self if sec.attr is None else getattr(self, sec.attr)
                out[sec.name] = {k.name: _plain(getattr(obj, str(k.attr))) for k in sec.keys}
        return out


def _plain(v: Any) -> Any:
    """JSON-able form of a value: tuples as lists, tables as dicts."""
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, Mapping):
        return dict(v)
    return v


# --- sections ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Section:
    """One TOML table: its declared keys and where its values go.

    ``cls``: the dataclass built from the keys (None: a special section, parsed by
    :func:`_body`); ``attr``: the :class:`GatewayConfig` attribute holding it (None:
    GatewayConfig itself); ``closed``: a key not declared is an error (the body's own
    schema and the agent names of [clock_groups] are checked by their parsers instead).
    """

    name: str
    keys: tuple[Key, ...]
    cls: type[Any] | None = None
    attr: str | None = None
    closed: bool = True


def _keys_of(section: str, cls: type[Any]) -> tuple[Key, ...]:
    """The :class:`Key` of every :func:`setting` field of ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    keys = []
    for f in fields(cls):
        meta = f.metadata.get(_META)
        if meta is None:
            continue  # not a TOML key (a sub-section, the body, the source)
        default = f.default
        if f.default_factory is not MISSING:
            default = f.default_factory()
        elif default is MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: a key needs a default (absent = default)")
        parse, kind = meta.parse, meta.kind
        if parse is None or not kind:
            by_type = _BY_TYPE.get(hints[f.name])
            if by_type is None:
                raise TypeError(f"{cls.__name__}.{f.name}: no parser for {hints[f.name]}")
            parse, kind = parse or by_type[0], kind or by_type[1]
        keys.append(replace(meta, section=section, name=meta.name or f.name, kind=kind,
                            default=default, attr=f.name, parse=parse))
    return tuple(keys)


#: [body]: where the body comes from (parsed by :func:`_body`).
_BODY = Section("body", (
    Key("body", "builtin", "string", "a body shipped with the package",
        default="paper_arm", choices=BUILTIN_BODIES,
        shown='`"paper_arm"` when `[body]` is absent'),
    Key("body", "file", "path", "a body file in the schema of `docs/body.md`"),
    Key("body", "clock_case", "string",
        "regroups the agents' clocks as in the paper (`partial` = as the body defines them)",
        choices=CLOCK_CASES, shown="the body's"),
), closed=False)
#: [clock_groups]: per-agent clock group (parsed by :func:`_body`).
_CLOCK_GROUPS = Section("clock_groups", (
    Key("clock_groups", "<agent>", "string",
        f"the agent's clock group, e.g. `wrist = \"left_arm\"`; `\"{ANCHOR_CLOCK}\"` = "
        "synchronised with the anchors (no offset)",
        shown="the body's"),
), closed=False)
#: [antenna_delays]: calibration overriding the body's (parsed by :func:`_body`).
_ANTENNA_DELAYS = Section("antenna_delays", (
    Key("antenna_delays", "rx_ticks", "list of numbers",
        "one per anchor, in the hub's anchor order", lo=-1e6, hi=1e6, unit="ticks",
        shown="the body's"),
    Key("antenna_delays", "tx_ticks", "table agent = number",
        "per agent, e.g. `{ elbow = 12.0 }`", lo=-1e6, hi=1e6, unit="ticks",
        shown="the body's"),
))

def _plain_section(name: str, cls: type[Any], attr: str | None) -> Section:
    """A section whose keys are the :func:`setting` fields of ``cls``."""
    return Section(name, _keys_of(name, cls), cls, attr)


#: Every section, in the order of the shipped file (and of errors and ``to_dict``).
SECTIONS: tuple[Section, ...] = (
    _plain_section("gateway", GatewayConfig, None),
    _BODY,
    _CLOCK_GROUPS,
    _plain_section("serial", SerialConfig, "serial"),
    _ANTENNA_DELAYS,
    _plain_section("solver", SolverConfig, "solver"),
    _plain_section("predictor", PredictorConfig, "predictor"),
    _plain_section("tracker", TrackerConfig, "tracker"),
    _plain_section("zenoh", ZenohConfig, "zenoh"),
    _plain_section("record", RecordConfig, "record"),
)
#: Every declared key by its dotted name (``"serial.baudrate"``).
KEYS: dict[str, Key] = {k.dotted: k for s in SECTIONS for k in s.keys}
_SOLVER_KEY_NAMES = frozenset(k.name for k in KEYS.values()
                              if k.section == "solver" and k.name != "options")


# --- loading ----------------------------------------------------------------------------------

def default_config_text() -> str:
    """The TOML text of the configuration shipped for the paper's arm."""
    return resources.files("gateway").joinpath("data", "default.toml").read_text("utf-8")


def default_config() -> GatewayConfig:
    """The shipped configuration for the paper's arm (``gateway/data/default.toml``)."""
    return config_from_dict(tomllib.loads(default_config_text()), where="default.toml")


def load_config(path: str | Path) -> GatewayConfig:
    """Load and validate a configuration file.

    Relative paths inside it (body file, Zenoh config file, record dir) are resolved
    against the file's directory.

    Raises:
        ConfigError: the file is missing, not TOML, or invalid; the message names the key.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read configuration: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a UTF-8 text file (byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    return config_from_dict(data, where=str(p), base_dir=p.parent)


def config_from_dict(data: Mapping[str, Any], where: str = "config",
                     base_dir: Path | None = None) -> GatewayConfig:
    """Validate plain data (the TOML schema) into a :class:`GatewayConfig`.

    Sections are checked in the order of :data:`SECTIONS`, after the section and key
    names of the whole file.

    Raises:
        ConfigError: ``"<where>: <key>: <problem>"`` for the first problem found.
    """
    try:
        return _build(data, base_dir or Path.cwd(), where)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _build(data: Mapping[str, Any], base: Path, where: str) -> GatewayConfig:
    names = [s.name for s in SECTIONS]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(names)})")
    tables = {s.name: _table(data, s.name) for s in SECTIONS}
    for s in SECTIONS:
        if s.closed:
            _check_keys(tables[s.name], {k.name for k in s.keys}, s.name)

    values: dict[str, Any] = {}
    for s in SECTIONS:
        if s.name == "body":
            values["body"] = _body(tables["body"], tables["clock_groups"],
                                   tables["antenna_delays"], base)
        elif s.cls is not None:
            kw = {str(k.attr): k.value(tables[s.name], base) for k in s.keys}
            if s.attr is None:
                values.update(kw)  # [gateway]: GatewayConfig's own keys
            else:
                values[s.attr] = s.cls(**kw)
                if s.attr == "solver":
                    _check_solver(values["solver"], values["body"])
                elif s.attr == "tracker":
                    _check_tracker(values["tracker"])
    return GatewayConfig(**values, source=where)


def _check_tracker(tracker: TrackerConfig) -> None:
    """The checks across [tracker] keys (each key's own range is checked on parsing)."""
    from solver.errors import OptionError

    try:
        tracker.settings()
    except OptionError as exc:
        raise ConfigError(f"tracker.{exc}") from exc


def _check_solver(solver: SolverConfig, body: Body) -> None:
    """The checks across [solver] keys, and building the solver once, so that a bad
    ``[solver] options`` entry (an unknown option or a bad value) is a configuration
    error, not a failure at start-up. Cheap: building compiles nothing (the production
    solver compiles on first use)."""
    if solver.deadline_min_s > solver.deadline_max_s:
        raise ConfigError(
            f"solver.deadline_min_s: {solver.deadline_min_s} exceeds solver.deadline_max_s "
            f"{solver.deadline_max_s}"
        )
    from solver.errors import SolverError
    from solver.registry import make_solver

    try:
        make_solver(solver.name, body, **solver.options)
    except (ValueError, SolverError) as exc:  # solvers check their options either way
        raise ConfigError(f"solver.options: {exc}") from exc


def _body(b: Mapping[str, Any], groups: Mapping[str, Any], delays: Mapping[str, Any],
          base: Path) -> Body:
    """The body of [body], regrouped by [clock_groups], calibrated by [antenna_delays]."""
    spec = dict(b)
    clock_case = spec.pop("clock_case", None)
    if not spec:
        spec = {"builtin": KEYS["body.builtin"].default}  # the paper's arm unless told otherwise
    builtin = spec.pop("builtin", None)
    file = spec.pop("file", None)
    given = [k for k, v in (("builtin", builtin), ("file", file)) if v is not None]
    if spec and given:
        raise ConfigError(
            f"body: {', '.join(sorted(spec))}: not allowed next to {given[0]} (keys of an "
            "inline body definition, or misspelt)")
    if spec:
        given.append("inline definition")
    if len(given) != 1:
        raise ConfigError(
            "body: give exactly one of builtin = NAME, file = PATH or an inline body "
            f"definition (got {', '.join(given) or 'none'})"
        )
    try:
        if builtin is not None:
            if not isinstance(builtin, str):
                raise ConfigError(f"body.builtin: {builtin!r} must be a string")
            body = builtin_body(builtin)  # its error lists the names, as the docs do
        elif file is not None:
            if not isinstance(file, str):
                raise ConfigError(f"body.file: {file!r} must be a string")
            body = load_body(_resolve(base, file))
        else:
            body = body_from_dict(spec, where="body")
    except BodyError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith("body") else f"body: {msg}") from exc
    if clock_case is not None:
        body = body.with_clock_case(_choice(KEYS["body.clock_case"], clock_case))
    names = {a.name: k for k, a in enumerate(body.agents)}
    agents = list(body.agents)
    for agent, group in groups.items():
        if agent not in names:
            raise ConfigError(
                f"clock_groups.{agent}: no such agent (agents: {', '.join(names)})"
            )
        if not isinstance(group, str) or not group:
            raise ConfigError(
                f"clock_groups.{agent}: {group!r} must be a group name "
                f"({ANCHOR_CLOCK!r} = synchronised with the anchors)"
            )
        agents[names[agent]] = replace(agents[names[agent]], clock_group=group)
    anchors = list(body.anchors)
    rx_key, tx_key = KEYS["antenna_delays.rx_ticks"], KEYS["antenna_delays.tx_ticks"]
    if "rx_ticks" in delays:
        rx = delays["rx_ticks"]
        if not isinstance(rx, list) or len(rx) != len(anchors):
            raise ConfigError(
                f"{rx_key.dotted}: must be a list of {len(anchors)} numbers "
                "(one per anchor, ticks)"
            )
        for i, value in enumerate(rx):
            anchors[i] = replace(anchors[i], rx_delay_ticks=_number(
                value, f"{rx_key.dotted}[{i}]", rx_key.lo, rx_key.hi))
    tx = delays.get("tx_ticks", {})
    if not isinstance(tx, Mapping):
        raise ConfigError(f"{tx_key.dotted}: must be a table {{agent name = ticks}}")
    for agent, value in tx.items():
        if agent not in names:
            raise ConfigError(
                f"{tx_key.dotted}.{agent}: no such agent (agents: {', '.join(names)})"
            )
        agents[names[agent]] = replace(agents[names[agent]], tx_delay_ticks=_number(
            value, f"{tx_key.dotted}.{agent}", tx_key.lo, tx_key.hi))
    try:
        body = replace(body, anchors=tuple(anchors), agents=tuple(agents))
    except BodyError as exc:
        raise ConfigError(f"body: {exc}") from exc
    _check_geometry(body)
    return body


def _check_geometry(body: Body) -> None:
    """Refuse a body no solver can track (coinciding anchors, agents unobservable in
    most of their poses: :func:`solver.observability.analyse_geometry`); its warnings
    are for check-config and the daemon's start to show."""
    from solver.observability import body_geometry  # scipy: not at import

    errors = body_geometry(body).errors
    if errors:
        raise ConfigError("body: cannot be tracked: " + "; ".join(e.message for e in errors))


def with_overrides(cfg: GatewayConfig, *, port: str | None = None, gateway_id: str | None = None,
                   zenoh_config: str | None = None, mode: str | None = None,
                   listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                   record_dir: str | None = None, baudrate: int | None = None) -> GatewayConfig:
    """Apply command-line overrides (None = keep the file's value), validated alike.

    Raises:
        ConfigError: an override is invalid; the message names the option.
    """
    out = cfg
    if port is not None:
        if not port:
            raise ConfigError("--port: must not be empty")
        out = replace(out, serial=replace(out.serial, port=port))
    if baudrate is not None:
        if not BAUD_MIN <= baudrate <= BAUD_MAX:
            raise ConfigError(f"--baud: {baudrate} outside {BAUD_MIN}..{BAUD_MAX}")
        out = replace(out, serial=replace(out.serial, baudrate=baudrate))
    if gateway_id is not None:
        if not _ID_RE.match(gateway_id):
            raise ConfigError(
                f"--id: {gateway_id!r} must be letters, digits, '_', '-' or '.'"
            )
        out = replace(out, gateway_id=gateway_id)
    z = out.zenoh
    if zenoh_config is not None:
        z = replace(z, config_file=str(Path(zenoh_config).resolve()))
    if mode is not None:
        if mode not in ZENOH_MODES:
            raise ConfigError(f"--mode: {mode!r} is not one of {', '.join(ZENOH_MODES)}")
        z = replace(z, mode=mode)
    if listen is not None:
        z = replace(z, listen=tuple(_check_endpoint(e, "--listen") for e in listen))
    if connect is not None:
        z = replace(z, connect=tuple(_check_endpoint(e, "--connect") for e in connect))
    out = replace(out, zenoh=z)
    if record_dir is not None:
        out = replace(out, record=replace(out.record, dir=str(Path(record_dir).resolve())))
    return out


def _table(data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    t = data.get(name, {})
    if not isinstance(t, Mapping):
        raise ConfigError(f"{name}: must be a table ([{name}])")
    return t


def _check_keys(t: Mapping[str, Any], allowed: set[str], section: str) -> None:
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ConfigError(
            f"{section}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})"
        )


# --- the key tables of docs/config.md, derived from the declaration ---------------------------

_DOCS_BEGIN = ("<!-- keys of [{name}]: generated from gateway/config.py; regenerate with "
               "`python -m gateway.config --write-docs docs/config.md` -->")
_DOCS_END = "<!-- end of generated keys -->"
#: One generated table: the markers exactly as above, the table between them.
_DOCS_BLOCK = re.compile(
    re.escape(_DOCS_BEGIN).replace(re.escape("{name}"), r"(?P<section>\w+)")
    + r"\n(?P<table>.*?)" + re.escape(_DOCS_END),
    re.DOTALL,
)
_SUPERSCRIPT = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")


def _number_text(v: float) -> str:
    """A range bound as the docs write it: 10⁶, 2⁴⁰, 20,000,000, 0.001, 1e-5."""
    if isinstance(v, int):
        if v >= 10**6 and str(v).rstrip("0") == "1":
            return "10" + str(len(str(v)) - 1).translate(_SUPERSCRIPT)
        if v >= 1 << 20 and v & (v - 1) == 0:
            return "2" + str(v.bit_length() - 1).translate(_SUPERSCRIPT)
        return f"{v:,}"
    if v.is_integer() and abs(v) < 1e6:
        return f"{int(v):,}"
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + m[1].replace("+", "") + m[2], f"{v:g}")


def _literal(v: Any) -> str:
    """A default as TOML writes it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        import json  # a TOML basic string is a JSON string; only the docs tool needs it

        return json.dumps(v)
    if isinstance(v, Mapping):
        items = ", ".join(f"{k} = {_literal(x)}" for k, x in v.items())
        return f"{{ {items} }}" if items else "{}"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_literal(x) for x in v) + "]"
    return repr(v)


def _type_text(k: Key) -> str:
    text = k.kind
    if k.choices:
        text += ": " + ", ".join(f"`{c}`" for c in k.choices)
    if k.lo is not None and k.hi is not None:
        text += f", {_number_text(k.lo)}..{_number_text(k.hi)}"
    if k.unit:
        text += f" {k.unit}" if k.lo is not None else f", {k.unit}"
    return text


def _default_text(k: Key) -> str:
    if k.shown is not None:
        return k.shown
    return "unset" if k.default is None else f"`{_literal(k.default)}`"


def render_table(section: Section) -> str:
    """The Markdown table of ``section``'s keys: type (with range, choices, unit),
    default and meaning, each from the key's declaration."""
    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for k in section.keys:
        cells = (f"`{k.name}`", _type_text(k), _default_text(k), k.doc)
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"


def render_docs(text: str) -> str:
    """``text`` (docs/config.md) with every generated key table rendered anew.

    Raises:
        ConfigError: a section has no generated table in ``text``, or a table names a
            section that is not declared.
    """
    by_name = {s.name: s for s in SECTIONS}
    seen: set[str] = set()

    def table(m: re.Match[str]) -> str:
        name = m["section"]
        if name not in by_name:
            raise ConfigError(f"a generated table for [{name}], which is not a section")
        seen.add(name)
        return _DOCS_BEGIN.format(name=name) + "\n" + render_table(by_name[name]) + _DOCS_END

    out = _DOCS_BLOCK.sub(table, text)
    missing = [n for n in by_name if n not in seen]
    if missing:
        raise ConfigError(f"no generated key table for [{missing[0]}]; add "
                          f"{_DOCS_BEGIN.format(name=missing[0])} ... {_DOCS_END}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gateway.config --write-docs|--check-docs docs/config.md``: rewrite (or
    check, exit 1 when stale) the generated key tables of the configuration docs."""
    import argparse  # here, not at the top: the CLI imports this module on every command

    p = argparse.ArgumentParser(prog="python -m gateway.config", description=main.__doc__)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write-docs", metavar="MD", help="rewrite the tables in this file")
    g.add_argument("--check-docs", metavar="MD", help="exit 1 when its tables are stale")
    args = p.parse_args(argv)
    path = Path(args.write_docs or args.check_docs)
    text = path.read_text(encoding="utf-8")
    try:
        new = render_docs(text)
    except ConfigError as exc:
        print(f"{path}: {exc}", file=sys.stderr)
        return 2
    if args.write_docs:
        if new != text:
            path.write_text(new, encoding="utf-8")
        return 0
    if new != text:
        print(f"{path}: generated key tables are stale; run python -m gateway.config "
              f"--write-docs {path}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
