"""Gateway configuration: one TOML file, validated on load, overridable from the command line.

The schema (documented in ``docs/config.md``)::

    [gateway]    id, status_period_s, stats_window, handoff_depth, handoff_max_wait,
                 handoff_min_wait_s, handoff_catch_up_s
    [body]       builtin = "paper_arm" (the default) | file = "arm.toml" | the body
                 schema inline; clock_case (optional)
    [clock_groups]   agent name -> clock group (overrides the body's grouping)
    [serial]     port, baudrate, read_timeout_s
    [antenna_delays] rx_ticks = [per anchor], tx_ticks = {agent name = ticks}
    [solver]     name, max_iterations, deadline_fraction, deadline_min_s, deadline_max_s,
                 initial_period_s, options = {...}
    [predictor]  name, reset_gap_s, reset_after_invalid
    [zenoh]      config_file, mode, listen, connect, multicast_scouting
    [record]     dir, max_file_bytes, max_files

Every error is a :class:`~gateway.errors.ConfigError` whose message begins with the
dotted key at fault (``serial.baudrate: ...``), prefixed by the file name when loading.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.transport import BAUD_MAX, BAUD_MIN
from gateway.errors import ConfigError
from solver.body import ANCHOR_CLOCK, CLOCK_CASES, Body, body_from_dict, builtin_body, load_body
from solver.errors import BodyError

#: Solver names the registry is expected to provide (checked again when the solver is built).
KNOWN_SOLVERS = ("production", "paper", "ml")
#: Predictor names of ``solver.predict.make_predictor``.
KNOWN_PREDICTORS = ("previous", "constant_velocity", "alpha_beta", "kalman")
ZENOH_MODES = ("peer", "client", "router")
#: Default Zenoh listen endpoint of a gateway in peer mode.
DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class SerialConfig:
    """Serial link. ``port``: device path, /dev/serial/by-id link or pyserial URL."""

    port: str = "/dev/uwb-hub0"
    baudrate: int = 921600
    read_timeout_s: float = 0.5


@dataclass(frozen=True)
class SolverConfig:
    """Solver choice and the real-time budget.

    The deadline of one solve is ``deadline_fraction`` × the measured update period,
    clamped to [``deadline_min_s``, ``deadline_max_s``]; ``initial_period_s`` is used
    until the period has been measured.
    """

    name: str = "production"
    max_iterations: int = 20
    deadline_fraction: float = 0.5
    deadline_min_s: float = 0.0002
    deadline_max_s: float = 0.05
    initial_period_s: float = 0.01
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PredictorConfig:
    """Warm-start predictor. It is reset after a hub reboot, after a gap in hub time longer
    than ``reset_gap_s`` and after ``reset_after_invalid`` consecutive rounds without a
    valid agent; shorter gaps (lost frames) are coasted through by prediction."""

    name: str = "previous"
    reset_gap_s: float = 0.5
    reset_after_invalid: int = 5
    #: with a filtering predictor (alpha_beta, kalman), publish its estimate per agent too
    publish_smoothed: bool = True


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings. ``None`` means "not set here": the user's Zenoh config
    file decides, or without one the gateway default (peer, listening on
    tcp/127.0.0.1:7447). Multicast scouting is off unless enabled here."""

    config_file: str | None = None
    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    multicast_scouting: bool = False

    def effective_mode(self) -> str:
        """The mode the session is opened in when no config file overrides it."""
        return self.mode or "peer"


@dataclass(frozen=True)
class RecordConfig:
    """Raw-byte recording. ``dir`` None = off. Files rotate at ``max_file_bytes``; the
    oldest are deleted beyond ``max_files`` (0 = keep all)."""

    dir: str | None = None
    max_file_bytes: int = 64 * 1024 * 1024
    max_files: int = 100


@dataclass(frozen=True)
class GatewayConfig:
    """The whole validated configuration of one gateway instance."""

    body: Body
    gateway_id: str = "hub0"
    status_period_s: float = 1.0
    stats_window: int = 2000
    handoff_depth: int = 8
    handoff_max_wait: float = 3.0
    handoff_min_wait_s: float = 0.01
    handoff_catch_up_s: float = 0.05
    serial: SerialConfig = field(default_factory=SerialConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (as published by the ``info`` queryable)."""
        return {
            "source": self.source,
            "gateway": {"id": self.gateway_id, "status_period_s": self.status_period_s,
                        "stats_window": self.stats_window, "handoff_depth": self.handoff_depth,
                        "handoff_max_wait": self.handoff_max_wait,
                        "handoff_min_wait_s": self.handoff_min_wait_s,
                        "handoff_catch_up_s": self.handoff_catch_up_s},
            "body": self.body.to_dict(),
            "serial": {"port": self.serial.port, "baudrate": self.serial.baudrate,
                       "read_timeout_s": self.serial.read_timeout_s},
            "solver": {"name": self.solver.name, "max_iterations": self.solver.max_iterations,
                       "deadline_fraction": self.solver.deadline_fraction,
                       "deadline_min_s": self.solver.deadline_min_s,
                       "deadline_max_s": self.solver.deadline_max_s,
                       "initial_period_s": self.solver.initial_period_s,
                       "options": dict(self.solver.options)},
            "predictor": {"name": self.predictor.name, "reset_gap_s": self.predictor.reset_gap_s,
                          "reset_after_invalid": self.predictor.reset_after_invalid,
                          "publish_smoothed": self.predictor.publish_smoothed},
            "zenoh": {"config_file": self.zenoh.config_file, "mode": self.zenoh.mode,
                      "listen": None if self.zenoh.listen is None else list(self.zenoh.listen),
                      "connect": None if self.zenoh.connect is None else list(self.zenoh.connect),
                      "multicast_scouting": self.zenoh.multicast_scouting},
            "record": {"dir": self.record.dir, "max_file_bytes": self.record.max_file_bytes,
                       "max_files": self.record.max_files},
        }


# --- loading ----------------------------------------------------------------------------

_SECTIONS: dict[str, set[str]] = {
    "gateway": {"id", "status_period_s", "stats_window", "handoff_depth", "handoff_max_wait",
                "handoff_min_wait_s", "handoff_catch_up_s"},
    "body": set(),  # checked by the body loader
    "clock_groups": set(),
    "serial": {"port", "baudrate", "read_timeout_s"},
    "antenna_delays": {"rx_ticks", "tx_ticks"},
    "solver": {"name", "max_iterations", "deadline_fraction", "deadline_min_s",
               "deadline_max_s", "initial_period_s", "options"},
    "predictor": {"name", "reset_gap_s", "reset_after_invalid", "publish_smoothed"},
    "zenoh": {"config_file", "mode", "listen", "connect", "multicast_scouting"},
    "record": {"dir", "max_file_bytes", "max_files"},
}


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

    Raises:
        ConfigError: ``"<where>: <key>: <problem>"`` for the first problem found.
    """
    try:
        return _build(data, base_dir or Path.cwd(), where)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _build(data: Mapping[str, Any], base: Path, where: str) -> GatewayConfig:
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(_SECTIONS)})")
    sec = {name: _table(data, name) for name in _SECTIONS}
    for name, allowed in _SECTIONS.items():
        if allowed:
            _check_keys(sec[name], allowed, name)

    g = sec["gateway"]
    gateway_id = _str(g, "id", "gateway", "hub0")
    if not _ID_RE.match(gateway_id):
        raise ConfigError(
            f"gateway.id: {gateway_id!r} must be letters, digits, '_', '-' or '.' "
            "(it is a Zenoh key segment)"
        )

    body = _body(sec["body"], sec["clock_groups"], sec["antenna_delays"], base)

    s = sec["serial"]
    serial = SerialConfig(
        port=_str(s, "port", "serial", SerialConfig.port),
        baudrate=_int(s, "baudrate", "serial", SerialConfig.baudrate, lo=BAUD_MIN,
                      hi=BAUD_MAX),
        read_timeout_s=_float(s, "read_timeout_s", "serial", SerialConfig.read_timeout_s,
                              lo=0.001, hi=1.0),
    )

    v = sec["solver"]
    name = _str(v, "name", "solver", SolverConfig.name)
    if name not in KNOWN_SOLVERS:
        raise ConfigError(f"solver.name: {name!r} is not one of {', '.join(KNOWN_SOLVERS)}")
    options = v.get("options", {})
    if not isinstance(options, Mapping):
        raise ConfigError("solver.options: must be a table of keyword options for the solver")
    solver = SolverConfig(
        name=name,
        max_iterations=_int(v, "max_iterations", "solver", SolverConfig.max_iterations,
                            lo=1, hi=10_000),
        deadline_fraction=_float(v, "deadline_fraction", "solver",
                                 SolverConfig.deadline_fraction, lo=0.01, hi=10.0),
        deadline_min_s=_float(v, "deadline_min_s", "solver", SolverConfig.deadline_min_s,
                              lo=0.0, hi=10.0),
        deadline_max_s=_float(v, "deadline_max_s", "solver", SolverConfig.deadline_max_s,
                              lo=1e-5, hi=10.0),
        initial_period_s=_float(v, "initial_period_s", "solver", SolverConfig.initial_period_s,
                                lo=1e-5, hi=10.0),
        options=dict(options),
    )
    if solver.deadline_min_s > solver.deadline_max_s:
        raise ConfigError(
            f"solver.deadline_min_s: {solver.deadline_min_s} exceeds solver.deadline_max_s "
            f"{solver.deadline_max_s}"
        )
    _check_solver_options(solver, body)

    pr = sec["predictor"]
    pname = _str(pr, "name", "predictor", PredictorConfig.name)
    if pname not in KNOWN_PREDICTORS:
        raise ConfigError(
            f"predictor.name: {pname!r} is not one of {', '.join(KNOWN_PREDICTORS)}"
        )
    predictor = PredictorConfig(
        name=pname,
        reset_gap_s=_float(pr, "reset_gap_s", "predictor", PredictorConfig.reset_gap_s,
                           lo=0.0, hi=3600.0),
        reset_after_invalid=_int(pr, "reset_after_invalid", "predictor",
                                 PredictorConfig.reset_after_invalid, lo=1, hi=1_000_000),
        publish_smoothed=_bool(pr, "publish_smoothed", "predictor",
                               PredictorConfig.publish_smoothed),
    )

    z = sec["zenoh"]
    zfile = _opt_str(z, "config_file", "zenoh")
    mode = _opt_str(z, "mode", "zenoh")
    if mode is not None and mode not in ZENOH_MODES:
        raise ConfigError(f"zenoh.mode: {mode!r} is not one of {', '.join(ZENOH_MODES)}")
    zenoh = ZenohConfig(
        config_file=None if zfile is None else str(_resolve(base, zfile)),
        mode=mode,
        listen=_endpoints(z, "listen"),
        connect=_endpoints(z, "connect"),
        multicast_scouting=_bool(z, "multicast_scouting", "zenoh", False),
    )

    r = sec["record"]
    rdir = _opt_str(r, "dir", "record")
    record = RecordConfig(
        dir=None if not rdir else str(_resolve(base, rdir)),
        max_file_bytes=_int(r, "max_file_bytes", "record", RecordConfig.max_file_bytes,
                            lo=4096, hi=1 << 40),
        max_files=_int(r, "max_files", "record", RecordConfig.max_files, lo=0, hi=1_000_000),
    )

    return GatewayConfig(
        body=body,
        gateway_id=gateway_id,
        status_period_s=_float(g, "status_period_s", "gateway", GatewayConfig.status_period_s,
                               lo=0.05, hi=3600.0),
        stats_window=_int(g, "stats_window", "gateway", GatewayConfig.stats_window,
                          lo=10, hi=10_000_000),
        handoff_depth=_int(g, "handoff_depth", "gateway", GatewayConfig.handoff_depth,
                           lo=1, hi=1000),
        handoff_max_wait=_float(g, "handoff_max_wait", "gateway",
                                GatewayConfig.handoff_max_wait, lo=0.0, hi=1000.0),
        handoff_min_wait_s=_float(g, "handoff_min_wait_s", "gateway",
                                  GatewayConfig.handoff_min_wait_s, lo=0.0, hi=10.0),
        handoff_catch_up_s=_float(g, "handoff_catch_up_s", "gateway",
                                  GatewayConfig.handoff_catch_up_s, lo=0.0, hi=10.0),
        serial=serial,
        solver=solver,
        predictor=predictor,
        zenoh=zenoh,
        record=record,
        source=where,
    )


def _check_solver_options(solver: SolverConfig, body: Body) -> None:
    """Build the solver once, so that a bad ``[solver] options`` entry (an unknown
    option or a bad value) is a configuration error, not a failure at start-up.
    Cheap: building compiles nothing (the production solver compiles on first use)."""
    from solver.errors import SolverError
    from solver.registry import make_solver

    try:
        make_solver(solver.name, body, **solver.options)
    except (ValueError, SolverError) as exc:  # solvers check their options either way
        raise ConfigError(f"solver.options: {exc}") from exc


def _body(b: Mapping[str, Any], groups: Mapping[str, Any], delays: Mapping[str, Any],
          base: Path) -> Body:
    spec = dict(b)
    clock_case = spec.pop("clock_case", None)
    if not spec:
        spec = {"builtin": "paper_arm"}  # the paper's arm unless told otherwise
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
            body = builtin_body(builtin)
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
        if clock_case not in CLOCK_CASES:
            raise ConfigError(
                f"body.clock_case: {clock_case!r} is not one of {', '.join(CLOCK_CASES)}"
            )
        body = body.with_clock_case(str(clock_case))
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
    if "rx_ticks" in delays:
        rx = delays["rx_ticks"]
        if not isinstance(rx, list) or len(rx) != len(anchors):
            raise ConfigError(
                f"antenna_delays.rx_ticks: must be a list of {len(anchors)} numbers "
                "(one per anchor, ticks)"
            )
        for i, value in enumerate(rx):
            anchors[i] = replace(anchors[i], rx_delay_ticks=_number(
                value, f"antenna_delays.rx_ticks[{i}]", -1e6, 1e6))
    tx = delays.get("tx_ticks", {})
    if not isinstance(tx, Mapping):
        raise ConfigError("antenna_delays.tx_ticks: must be a table {agent name = ticks}")
    for agent, value in tx.items():
        if agent not in names:
            raise ConfigError(
                f"antenna_delays.tx_ticks.{agent}: no such agent (agents: {', '.join(names)})"
            )
        agents[names[agent]] = replace(agents[names[agent]], tx_delay_ticks=_number(
            value, f"antenna_delays.tx_ticks.{agent}", -1e6, 1e6))
    try:
        return replace(body, anchors=tuple(anchors), agents=tuple(agents))
    except BodyError as exc:
        raise ConfigError(f"body: {exc}") from exc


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


# --- small validators -----------------------------------------------------------------------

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


def _resolve(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def _str(t: Mapping[str, Any], key: str, section: str, default: str) -> str:
    v = t.get(key, default)
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{section}.{key}: {v!r} must be a non-empty string")
    return v


def _opt_str(t: Mapping[str, Any], key: str, section: str) -> str | None:
    if key not in t:
        return None
    v = t[key]
    if not isinstance(v, str):
        raise ConfigError(f"{section}.{key}: {v!r} must be a string")
    return v


def _bool(t: Mapping[str, Any], key: str, section: str, default: bool) -> bool:
    v = t.get(key, default)
    if not isinstance(v, bool):
        raise ConfigError(f"{section}.{key}: {v!r} must be true or false")
    return v


def _int(t: Mapping[str, Any], key: str, section: str, default: int, *, lo: int,
         hi: int) -> int:
    v = t.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{section}.{key}: {v!r} must be an integer")
    if not lo <= v <= hi:
        raise ConfigError(f"{section}.{key}: {v} outside {lo}..{hi}")
    return v


def _float(t: Mapping[str, Any], key: str, section: str, default: float, *, lo: float,
           hi: float) -> float:
    return _number(t.get(key, default), f"{section}.{key}", lo, hi)


def _number(v: Any, key: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{key}: {v!r} must be a finite number")
    if not lo <= v <= hi:
        raise ConfigError(f"{key}: {v} outside {lo}..{hi}")
    return float(v)


def _endpoints(t: Mapping[str, Any], key: str) -> tuple[str, ...] | None:
    if key not in t:
        return None
    v = t[key]
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list):
        raise ConfigError(f"zenoh.{key}: must be a list of endpoints like 'tcp/127.0.0.1:7447'")
    return tuple(_check_endpoint(e, f"zenoh.{key}[{i}]") for i, e in enumerate(v))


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
