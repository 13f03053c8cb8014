"""Body model: anchors on the torso, agents on limbs, joints, clock groups, noise.

Conventions (SI units throughout):

* Positions in metres in a body frame whose origin is a fixed joint (the left
  shoulder for the built-in bodies, as in the paper).
* Agent j hangs at ``length_m`` from its parent joint, which is a fixed
  :class:`Joint` or another agent (eq. 1 of the paper):
  ``A_j = l_j [cos θ_j sin φ_j, sin θ_j sin φ_j, cos φ_j] + S_j``; θ is the
  azimuth, φ the polar angle, both radians.
* Agents are stored parents-first, so one forward pass computes every position.
* Range arrays are shaped ``(n_agents, n_anchors)``: agent-major, anchor index
  fastest, the order of the paper's measurement vector and of the wire format.
* Clock groups: each agent names one. The reserved name :data:`ANCHOR_CLOCK`
  means "synchronised with the anchors" (no offset). All other groups carry one
  unknown range offset b_k shared by their members.
* An optional :class:`Torso` volume describes the body that the anchors sit on. The
  solver ignores it; the simulator uses it to decide which links the torso blocks
  (body shadowing, ``sim_device.shadowing``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.errors import BodyError

#: Clock-group name of agents synchronised with the anchors (no offset).
ANCHOR_CLOCK = "anchors"
#: The paper's four clock cases, plus "custom" for whatever the definition says.
CLOCK_CASES = ("synchronous", "group", "partial", "asynchronous")
#: The paper's ranging noise: σ² = 0.1 cm², i.e. σ = 0.3162 cm (see docs; the printed
#: 0.3612 cm contradicts the stated variance).
PAPER_SIGMA_M = float(np.sqrt(0.1e-4))

Vec3 = tuple[float, float, float]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Anchor:
    """A torso anchor: position (m) and receive antenna delay (ticks)."""

    name: str
    position_m: Vec3
    rx_delay_ticks: float = 0.0


@dataclass(frozen=True)
class Joint:
    """A fixed, known joint (e.g. a shoulder or hip), position in metres."""

    name: str
    position_m: Vec3


@dataclass(frozen=True)
class Agent:
    """A transmit-only agent on a limb.

    ``parent`` names a :class:`Joint` or an earlier agent; ``clock_group`` names the
    clock it runs on (:data:`ANCHOR_CLOCK` for the anchors' own). ``range_sigma_m``
    overrides the body's ranging standard deviation for this agent's ranges.
    """

    name: str
    radio_id: int
    length_m: float
    parent: str
    clock_group: str = ANCHOR_CLOCK
    tx_delay_ticks: float = 0.0
    range_sigma_m: float | None = None


@dataclass(frozen=True)
class TorsoCut:
    """A plane that trims the torso volume: the side ``normal`` points to is cut away.

    ``point_m``: a point of the plane, m; ``normal``: its outward normal (any length;
    only the direction counts).
    """

    point_m: Vec3
    normal: Vec3


@dataclass(frozen=True)
class Torso:
    """The torso as a volume: an elliptic cylinder along the body's y axis.

    The cross-section is the ellipse centred at ``center_xz_m`` (x, z in the body
    frame, m) with semi-axes ``half_width_m`` along x and ``half_depth_m`` along z; the
    cylinder runs from ``top_y_m`` down to ``bottom_y_m`` (y points down the torso, so
    ``top_y_m < bottom_y_m``). Optional ``cuts`` trim it with planes (e.g. the upper
    chest, which slopes back towards the neck). A point is inside when it is inside the
    ellipse, between the two faces and behind every cut: the volume is convex.

    Anchors sit on the torso's surface, so a link's last centimetres before its anchor
    graze or dip into the volume even when nothing blocks it: the simulator ignores the
    last ``anchor_margin_m`` (m) of every link at the anchor's end. An anchor may be
    at most that deep inside the volume.

    Only the simulator uses the torso (which links it blocks); the solver ignores it.
    """

    center_xz_m: tuple[float, float]
    half_width_m: float
    half_depth_m: float
    top_y_m: float
    bottom_y_m: float
    anchor_margin_m: float = 0.03
    cuts: tuple[TorsoCut, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (the TOML ``[torso]`` table)."""
        out: dict[str, Any] = {
            "center_xz_m": list(self.center_xz_m), "half_width_m": self.half_width_m,
            "half_depth_m": self.half_depth_m, "top_y_m": self.top_y_m,
            "bottom_y_m": self.bottom_y_m, "anchor_margin_m": self.anchor_margin_m}
        if self.cuts:
            out["cuts"] = [{"point_m": list(c.point_m), "normal": list(c.normal)}
                           for c in self.cuts]
        return out


@dataclass(frozen=True)
class Body:
    """A complete body definition; validated on construction.

    Raises:
        BodyError: with the offending key named, for any inconsistency.
    """

    name: str
    anchors: tuple[Anchor, ...]
    joints: tuple[Joint, ...]
    agents: tuple[Agent, ...]
    range_sigma_m: float = PAPER_SIGMA_M
    description: str = field(default="", compare=False)
    torso: Torso | None = None

    def __post_init__(self) -> None:
        _validate(self)

    # --- sizes and names -------------------------------------------------------------
    @property
    def n_anchors(self) -> int:
        """Number of anchors."""
        return len(self.anchors)

    @property
    def n_agents(self) -> int:
        """Number of agents."""
        return len(self.agents)

    @cached_property
    def agent_names(self) -> tuple[str, ...]:
        """Agent names in solver order."""
        return tuple(a.name for a in self.agents)

    @cached_property
    def radio_ids(self) -> tuple[int, ...]:
        """Agent radio ids in solver order."""
        return tuple(a.radio_id for a in self.agents)

    # --- kinematic tree as arrays ----------------------------------------------------
    @cached_property
    def anchor_positions(self) -> FloatArray:
        """Anchor positions, shape (n_anchors, 3), metres."""
        return np.array([a.position_m for a in self.anchors], dtype=np.float64)

    @cached_property
    def lengths(self) -> FloatArray:
        """Limb lengths l_j, shape (n_agents,), metres."""
        return np.array([a.length_m for a in self.agents], dtype=np.float64)

    @cached_property
    def parent_index(self) -> NDArray[np.int64]:
        """Index of each agent's parent agent, or -1 when it hangs from a fixed joint."""
        idx = {a.name: k for k, a in enumerate(self.agents)}
        return np.array([idx.get(a.parent, -1) for a in self.agents], dtype=np.int64)

    @cached_property
    def base_points(self) -> FloatArray:
        """Fixed joint position for agents hanging from a joint, zeros otherwise; (n_agents, 3)."""
        joints = {j.name: j.position_m for j in self.joints}
        return np.array(
            [joints.get(a.parent, (0.0, 0.0, 0.0)) for a in self.agents], dtype=np.float64
        )

    @cached_property
    def ancestors(self) -> NDArray[np.bool_]:
        """``ancestors[j, k]`` is True when agent k is j itself or on j's chain to a fixed joint."""
        n = self.n_agents
        out = np.zeros((n, n), dtype=np.bool_)
        parents = self.parent_index
        for j in range(n):
            k = j
            while k >= 0:
                out[j, k] = True
                k = int(parents[k])
        return out

    # --- clocks ----------------------------------------------------------------------
    @cached_property
    def groups(self) -> tuple[str, ...]:
        """Names of the offset-carrying clock groups, in order of first appearance."""
        seen: list[str] = []
        for a in self.agents:
            if a.clock_group != ANCHOR_CLOCK and a.clock_group not in seen:
                seen.append(a.clock_group)
        return tuple(seen)

    @cached_property
    def group_index(self) -> NDArray[np.int64]:
        """Clock-group index of each agent into :attr:`groups`, -1 for the anchors' clock."""
        pos = {g: k for k, g in enumerate(self.groups)}
        return np.array([pos.get(a.clock_group, -1) for a in self.agents], dtype=np.int64)

    @property
    def n_groups(self) -> int:
        """Number of unknown clock offsets."""
        return len(self.groups)

    @property
    def clock_case(self) -> str:
        """Which of the paper's cases this grouping is (or "partial" for any other mix)."""
        g = self.group_index
        if np.all(g < 0):
            return "synchronous"
        if np.all(g >= 0) and self.n_groups == 1:
            return "group"
        if np.all(g >= 0) and self.n_groups == self.n_agents:
            return "asynchronous"
        return "partial"

    def with_clock_case(self, case: str) -> Body:
        """A copy with the agents regrouped for one of the paper's clock cases.

        ``synchronous``: every agent on the anchors' clock; ``group``: one shared
        clock ``agents``; ``asynchronous``: one clock per agent (named after it);
        ``partial``: the grouping of this definition unchanged.

        Raises:
            ValueError: ``case`` is not one of :data:`CLOCK_CASES`.
        """
        if case == "synchronous":
            agents = tuple(replace(a, clock_group=ANCHOR_CLOCK) for a in self.agents)
        elif case == "group":
            agents = tuple(replace(a, clock_group="agents") for a in self.agents)
        elif case == "asynchronous":
            agents = tuple(replace(a, clock_group=a.name) for a in self.agents)
        elif case == "partial":
            return self
        else:
            raise ValueError(f"clock case {case!r} is not one of {', '.join(CLOCK_CASES)}")
        return replace(self, agents=agents)

    # --- noise -----------------------------------------------------------------------
    @cached_property
    def sigma_matrix(self) -> FloatArray:
        """Ranging standard deviation per measurement, shape (n_agents, n_anchors), metres."""
        s = np.array(
            [a.range_sigma_m if a.range_sigma_m is not None else self.range_sigma_m
             for a in self.agents],
            dtype=np.float64,
        )
        return np.repeat(s[:, None], self.n_anchors, axis=1)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (the TOML schema), e.g. for publishing the effective config."""
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "range_sigma_m": self.range_sigma_m,
            "anchors": [
                {"name": a.name, "position_m": list(a.position_m),
                 "rx_delay_ticks": a.rx_delay_ticks} for a in self.anchors
            ],
            "joints": [{"name": j.name, "position_m": list(j.position_m)} for j in self.joints],
            "agents": [
                {k: v for k, v in {
                    "name": a.name, "radio_id": a.radio_id, "length_m": a.length_m,
                    "parent": a.parent, "clock_group": a.clock_group,
                    "tx_delay_ticks": a.tx_delay_ticks, "range_sigma_m": a.range_sigma_m,
                }.items() if v is not None}
                for a in self.agents
            ],
        }
        if self.torso is not None:
            out["torso"] = self.torso.to_dict()
        return out


def _validate(body: Body) -> None:
    if not body.name:
        raise BodyError("name: must not be empty")
    if not 1 <= len(body.anchors) <= 16:
        raise BodyError(f"anchors: {len(body.anchors)} given, the protocol allows 1..16")
    if not 1 <= len(body.agents) <= 32:
        raise BodyError(f"agents: {len(body.agents)} given, the protocol allows 1..32")
    if not (np.isfinite(body.range_sigma_m) and body.range_sigma_m > 0):
        raise BodyError(f"range_sigma_m: {body.range_sigma_m} must be a positive number (m)")
    names: set[str] = set()
    for i, an in enumerate(body.anchors):
        _check_vec(an.position_m, f"anchors[{i}].position_m")
        _check_name(an.name, names, f"anchors[{i}].name")
    for i, jt in enumerate(body.joints):
        _check_vec(jt.position_m, f"joints[{i}].position_m")
        _check_name(jt.name, names, f"joints[{i}].name")
    joint_names = {j.name for j in body.joints}
    placed: set[str] = set()
    ids: set[int] = set()
    for i, ag in enumerate(body.agents):
        key = f"agents[{i}]"
        _check_name(ag.name, names, f"{key}.name")
        if ag.name == ANCHOR_CLOCK:
            raise BodyError(f"{key}.name: {ANCHOR_CLOCK!r} is reserved for the anchors' clock")
        if not (isinstance(ag.radio_id, int) and 0 <= ag.radio_id <= 254):
            raise BodyError(f"{key}.radio_id: {ag.radio_id!r} must be an integer 0..254")
        if ag.radio_id in ids:
            raise BodyError(f"{key}.radio_id: {ag.radio_id} is used by another agent")
        ids.add(ag.radio_id)
        if not (np.isfinite(ag.length_m) and ag.length_m > 0):
            raise BodyError(f"{key}.length_m: {ag.length_m} must be a positive length (m)")
        if ag.parent not in joint_names and ag.parent not in placed:
            raise BodyError(
                f"{key}.parent: {ag.parent!r} is neither a joint nor an agent defined before it"
            )
        if not ag.clock_group:
            raise BodyError(f"{key}.clock_group: must not be empty")
        if ag.range_sigma_m is not None and not (
            np.isfinite(ag.range_sigma_m) and ag.range_sigma_m > 0
        ):
            raise BodyError(f"{key}.range_sigma_m: {ag.range_sigma_m} must be positive (m)")
        placed.add(ag.name)
    if body.torso is not None:
        _validate_torso(body.torso)


def _validate_torso(t: Torso) -> None:
    if len(t.center_xz_m) != 2 or not all(math.isfinite(float(v)) for v in t.center_xz_m):
        raise BodyError(f"torso.center_xz_m: {list(t.center_xz_m)!r} must be two finite "
                        "numbers (x, z in m)")
    for key in ("half_width_m", "half_depth_m"):
        v = getattr(t, key)
        if not (math.isfinite(v) and v > 0):
            raise BodyError(f"torso.{key}: {v} must be a positive length (m)")
    if not t.top_y_m < t.bottom_y_m:
        raise BodyError(f"torso.bottom_y_m: {t.bottom_y_m} must be below top_y_m "
                        f"{t.top_y_m} (y points down the torso, so bottom_y_m > top_y_m)")
    if not (math.isfinite(t.anchor_margin_m) and 0.0 <= t.anchor_margin_m <= 0.2):
        raise BodyError(f"torso.anchor_margin_m: {t.anchor_margin_m} must be in 0..0.2 m")
    for i, c in enumerate(t.cuts):
        _check_vec(c.point_m, f"torso.cuts[{i}].point_m")
        _check_vec(c.normal, f"torso.cuts[{i}].normal")
        if not any(float(v) != 0.0 for v in c.normal):
            raise BodyError(f"torso.cuts[{i}].normal: must not be the zero vector")


def _check_vec(v: Sequence[float], key: str) -> None:
    if len(v) != 3 or not all(np.isfinite(float(x)) for x in v):
        raise BodyError(f"{key}: {list(v)!r} must be three finite numbers (m)")


def _check_name(name: str, seen: set[str], key: str) -> None:
    if not isinstance(name, str) or not name:
        raise BodyError(f"{key}: must be a non-empty string")
    if name in seen:
        raise BodyError(f"{key}: {name!r} is already used by another anchor, joint or agent")
    seen.add(name)


# --- loading -----------------------------------------------------------------------------

_TOP_KEYS = {"name", "description", "range_sigma_m", "anchors", "joints", "agents", "torso"}
_TORSO_KEYS = {"center_xz_m", "half_width_m", "half_depth_m", "top_y_m", "bottom_y_m",
               "anchor_margin_m", "cuts"}
_CUT_KEYS = {"point_m", "normal"}
_ANCHOR_KEYS = {"name", "position_m", "rx_delay_ticks"}
_JOINT_KEYS = {"name", "position_m"}
_AGENT_KEYS = {"name", "radio_id", "length_m", "parent", "clock_group", "tx_delay_ticks",
               "range_sigma_m"}


def body_from_dict(data: Mapping[str, Any], where: str = "body") -> Body:
    """Build a :class:`Body` from the TOML schema (see ``docs/body.md``).

    Raises:
        BodyError: unknown or missing keys, wrong types, inconsistent definitions;
            the message names the key, prefixed by ``where``.
    """
    try:
        _check_keys(data, _TOP_KEYS, where)
        anchors = tuple(
            Anchor(
                name=str(_req(a, "name", f"{where}.anchors[{i}]")),
                position_m=_vec(_req(a, "position_m", f"{where}.anchors[{i}]"),
                                f"{where}.anchors[{i}].position_m"),
                rx_delay_ticks=_num(a.get("rx_delay_ticks", 0.0),
                                    f"{where}.anchors[{i}].rx_delay_ticks"),
            )
            for i, a in enumerate(_tables(data, "anchors", where, _ANCHOR_KEYS))
        )
        joints = tuple(
            Joint(
                name=str(_req(j, "name", f"{where}.joints[{i}]")),
                position_m=_vec(_req(j, "position_m", f"{where}.joints[{i}]"),
                                f"{where}.joints[{i}].position_m"),
            )
            for i, j in enumerate(_tables(data, "joints", where, _JOINT_KEYS))
        )
        agents = []
        for i, a in enumerate(_tables(data, "agents", where, _AGENT_KEYS)):
            key = f"{where}.agents[{i}]"
            rid = _req(a, "radio_id", key)
            if not isinstance(rid, int) or isinstance(rid, bool):
                raise BodyError(f"{key}.radio_id: {rid!r} must be an integer 0..254")
            sigma = a.get("range_sigma_m")
            agents.append(Agent(
                name=str(_req(a, "name", key)),
                radio_id=rid,
                length_m=_num(_req(a, "length_m", key), f"{key}.length_m"),
                parent=str(_req(a, "parent", key)),
                clock_group=str(a.get("clock_group", ANCHOR_CLOCK)),
                tx_delay_ticks=_num(a.get("tx_delay_ticks", 0.0), f"{key}.tx_delay_ticks"),
                range_sigma_m=None if sigma is None else _num(sigma, f"{key}.range_sigma_m"),
            ))
        return Body(
            name=str(_req(data, "name", where)),
            anchors=anchors,
            joints=joints,
            agents=tuple(agents),
            range_sigma_m=_num(data.get("range_sigma_m", PAPER_SIGMA_M),
                               f"{where}.range_sigma_m"),
            description=str(data.get("description", "")),
            torso=_torso(data["torso"], f"{where}.torso") if "torso" in data else None,
        )
    except BodyError as exc:
        msg = str(exc)
        if not msg.startswith(where):
            raise BodyError(f"{where}.{msg}") from exc
        raise


def load_body(path: str | Path) -> Body:
    """Load a body definition from a TOML file.

    Raises:
        BodyError: the file is missing, not TOML, or not a valid body (key named).
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BodyError(f"{p}: cannot read body file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise BodyError(f"{p}: not a UTF-8 text file (byte 0x{exc.object[exc.start]:02x} "
                        f"at offset {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise BodyError(f"{p}: not valid TOML: {exc}") from exc
    return body_from_dict(data, where=str(p))


#: Names of the bodies shipped with the package.
BUILTIN_BODIES = ("paper_arm", "full_body")


def builtin_body(name: str) -> Body:
    """One of :data:`BUILTIN_BODIES` (``-`` and ``_`` are interchangeable).

    Raises:
        BodyError: no built-in body has that name.
    """
    key = name.replace("-", "_")
    if key not in BUILTIN_BODIES:
        raise BodyError(f"no built-in body {name!r}; choose one of {', '.join(BUILTIN_BODIES)}")
    text = resources.files("solver").joinpath("bodies", f"{key}.toml").read_text("utf-8")
    return body_from_dict(tomllib.loads(text), where=key)


def resolve_body(spec: str) -> Body:
    """A built-in body by name, or a TOML file by path."""
    if spec.replace("-", "_") in BUILTIN_BODIES:
        return builtin_body(spec)
    return load_body(spec)


def _check_keys(data: Mapping[str, Any], allowed: set[str], key: str) -> None:
    if not isinstance(data, Mapping):
        raise BodyError(f"{key}: must be a table")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise BodyError(f"{key}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")


def _tables(data: Mapping[str, Any], name: str, where: str,
            allowed: set[str]) -> list[Mapping[str, Any]]:
    items = data.get(name, [])
    if not isinstance(items, list):
        raise BodyError(f"{where}.{name}: must be an array of tables ([[{name}]])")
    for i, item in enumerate(items):
        _check_keys(item, allowed, f"{where}.{name}[{i}]")
    return items


def _req(data: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise BodyError(f"{where}.{key}: missing")
    return data[key]


def _num(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise BodyError(f"{key}: {v!r} must be a number")
    if not math.isfinite(v):  # TOML has nan and inf; no body quantity can be either
        raise BodyError(f"{key}: {v!r} must be a finite number")
    return float(v)


def _torso(t: Any, key: str) -> Torso:
    _check_keys(t, _TORSO_KEYS, key)
    c = _req(t, "center_xz_m", key)
    if not isinstance(c, list) or len(c) != 2:
        raise BodyError(f"{key}.center_xz_m: {c!r} must be a list of two numbers (x, z in m)")
    return Torso(
        center_xz_m=(_num(c[0], f"{key}.center_xz_m"), _num(c[1], f"{key}.center_xz_m")),
        half_width_m=_num(_req(t, "half_width_m", key), f"{key}.half_width_m"),
        half_depth_m=_num(_req(t, "half_depth_m", key), f"{key}.half_depth_m"),
        top_y_m=_num(_req(t, "top_y_m", key), f"{key}.top_y_m"),
        bottom_y_m=_num(_req(t, "bottom_y_m", key), f"{key}.bottom_y_m"),
        anchor_margin_m=_num(t.get("anchor_margin_m", 0.03), f"{key}.anchor_margin_m"),
        cuts=tuple(
            TorsoCut(point_m=_vec(_req(c, "point_m", f"{key}.cuts[{i}]"),
                                  f"{key}.cuts[{i}].point_m"),
                     normal=_vec(_req(c, "normal", f"{key}.cuts[{i}]"),
                                 f"{key}.cuts[{i}].normal"))
            for i, c in enumerate(_tables(t, "cuts", key, _CUT_KEYS))
        ),
    )


def _vec(v: Any, key: str) -> Vec3:
    if not isinstance(v, list) or len(v) != 3:
        raise BodyError(f"{key}: {v!r} must be a list of three numbers (m)")
    x, y, z = (_num(c, key) for c in v)
    return (x, y, z)
