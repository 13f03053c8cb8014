"""The simulated anchor hub: motion + clocks + radio + faults → protocol-v1 frames.

:class:`SimulatedHub` runs a whole hub in simulation time. Frames are built with the
dataclasses of :mod:`drivers.protocol` and serialised with
:func:`drivers.protocol.encode_frame`, exactly as the wire contract
(``shared/hub-protocol.md``) says:

* a HELLO at boot and every ``hello_every_s`` (10 s), a HUB_STATUS every
  ``status_every_s`` (1 s), one RANGING_ROUND per update period (1 / ``rate_hz``);
* ``seq`` increments for every frame of any type and wraps 65535 → 0, starting at
  ``start_seq`` (default 65000, so every run crosses the wrap within seconds);
* within a round the agents blink one after another, ``blink_spacing_s`` apart, in
  body order; the round frame is made after the last blink.

Python API::

    hub = SimulatedHub(SimConfig(body="paper_arm", motion="walk", seed=1))
    for wire, truth in hub.rounds(100):   # bytes since the previous round, RoundTruth
        ...
    data, truths = SimulatedHub(SimConfig(seed=1)).stream(100)   # everything at once

:meth:`SimulatedHub.emissions` is the lower-level, endless timeline used by the links:
:class:`Emission` items with the simulation time at which their bytes leave the hub,
plus reboot/unplug/replug events. Events are also collected in ``hub.events``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import (
    FLAG_TX_VALID,
    M_PER_TICK,
    TICK_S,
    WRAP40,
    AgentBlock,
    Frame,
    Hello,
    HubStatus,
    RangingRound,
    UnknownFrame,
    encode_frame,
)
from sim_device.clocks import (
    TICKS_PER_S,
    ClockSettings,
    GroupClock,
    HubClock,
    OscillatorNoise,
    wrap_signed,
)
from sim_device.errors import ConfigError, SimError
from sim_device.faults import FaultConfig, FaultInjector
from sim_device.motion import FileMotion, Motion, make_motion
from sim_device.radio import Radio, RadioConfig
from sim_device.shadowing import Shadowing, ShadowingConfig
from sim_device.wearer import WearerPerturbation
from solver.body import ANCHOR_CLOCK, BUILTIN_BODIES, CLOCK_CASES, Body, resolve_body
from solver.errors import BodyError
from solver.kinematics import positions

FloatArray = NDArray[np.float64]

#: Per-frame faults after which the frame does not arrive intact.
_DESTRUCTIVE = ("flip_bits", "drop_bytes", "insert_bytes", "truncate", "lose_frames")


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulation run depends on; equal configs give identical bytes.

    ``body``: a Body, a built-in name or a TOML path. ``motion``: a built-in motion
    name or a :class:`Motion`; ``motion_file`` (CSV / JSON lines) overrides it.
    ``clock_case``: None keeps the body's grouping, else one of "synchronous",
    "group", "partial" (= the body's own grouping), "asynchronous". ``wearer``: a
    wearer that differs from ``body`` (:mod:`sim_device.wearer`), drawn with
    ``wearer_seed`` (None: ``seed``); the hub then simulates that body. ``rate_hz``: round
    rate. ``blink_spacing_s``: time between two agents' blinks (s); None = 1 ms, or less
    when the round would not fit the period (0.8 × period / n_agents).

    Raises:
        ConfigError: any value out of range (named).
    """

    body: Body | str = "paper_arm"
    motion: str | Motion = "walk"
    motion_file: str | None = None
    clock_case: str | None = None
    rate_hz: float = 100.0
    seed: int = 0
    blink_spacing_s: float | None = None
    clocks: ClockSettings = field(default_factory=ClockSettings)
    radio: RadioConfig = field(default_factory=RadioConfig)
    shadowing: ShadowingConfig = field(default_factory=ShadowingConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    wearer: WearerPerturbation | None = None
    wearer_seed: int | None = None
    start_seq: int = 65_000
    hub_serial: int = 0x51D0_0001
    firmware_version: int = 0x0100
    hello_every_s: float = 10.0
    status_every_s: float = 1.0
    temperature_c: float = 34.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 2000.0):
            raise ConfigError(f"rate_hz: {self.rate_hz} must be in 0.1..2000 Hz")
        if self.clock_case is not None and self.clock_case not in CLOCK_CASES:
            raise ConfigError(
                f"clock_case: {self.clock_case!r} is not one of {', '.join(CLOCK_CASES)}"
            )
        if not 0 <= self.start_seq <= 0xFFFF:
            raise ConfigError(f"start_seq: {self.start_seq} must be 0..65535")
        if not 0 <= self.hub_serial <= 0xFFFF_FFFF:
            raise ConfigError(f"hub_serial: {self.hub_serial} must fit in 32 bits")
        if not 0 <= self.firmware_version <= 0xFFFF:
            raise ConfigError(f"firmware_version: {self.firmware_version} must fit in 16 bits")
        for name in ("hello_every_s", "status_every_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: {v} must be a positive time (s)")
        if self.blink_spacing_s is not None and not (
            math.isfinite(self.blink_spacing_s) and self.blink_spacing_s > 0
        ):
            raise ConfigError(f"blink_spacing_s: {self.blink_spacing_s} must be positive (s)")
        if not -300.0 <= self.temperature_c <= 300.0:
            raise ConfigError(f"temperature_c: {self.temperature_c} outside ±300 °C")


@dataclass(frozen=True)
class RoundTruth:
    """The true state behind one RANGING_ROUND (one line of the ``--truth`` file).

    Per agent (body order): ``azimuth``/``polar`` (rad), ``positions_m`` (n, 3) and
    ``distances_m`` (n, n_anchors) at that agent's own blink instant ``blink_t_s``;
    ``nlos``, ``missed``, ``shadowed`` (n, n_anchors): received with an NLOS bias,
    not received, blocked by the torso; ``nlos_bias_m``: that bias, m (0 elsewhere);
    ``range_offset_m``: the clock term of its pseudo-ranges, c·T·wrap40(H − A) at
    the blink (H the anchors' clock, A the agent's; 0 for synchronised agents), so
    rho_ij = distances_m[j, i] + range_offset_m[j] + noise. ``clocks``: per clock
    group, the offset A − H (s, wrapped to ±8.6 s) at the frame's hub_time and the
    rate error (ppm; with oscillator noise both include its random walk then).
    ``sigma_m``: standard deviation of the total range error of each agent's ranges
    incl. rounding. ``faults``: the faults applied to this
    frame's bytes; ``delivered``: the frame reached the link intact (possibly late or
    twice); ``lost``: why not ("fault", "unplugged") or None.
    """

    round: int
    boot: int
    seq: int
    hub_time: int
    hub_time_s: float
    t_s: float
    agent_names: tuple[str, ...]
    radio_ids: tuple[int, ...]
    agent_groups: tuple[str | None, ...]
    azimuth: FloatArray
    polar: FloatArray
    positions_m: FloatArray
    distances_m: FloatArray
    blink_t_s: FloatArray
    tx_time: tuple[int, ...]
    range_offset_m: FloatArray
    clocks: Mapping[str, Mapping[str, float]]
    quality: NDArray[np.uint8]
    nlos: NDArray[np.bool_]
    missed: NDArray[np.bool_]
    shadowed: NDArray[np.bool_]
    nlos_bias_m: FloatArray
    sigma_m: FloatArray
    faults: tuple[str, ...] = ()
    delivered: bool = True
    lost: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (one truth-file line); see ``docs/sim.md`` for the keys.

        Top level: the frame and the angles of all agents (lists in body order, the
        motion-file format); ``agents``: one object per agent in body order. Angles are
        rounded to 1e-10 rad and positions and distances to 1e-8 m (far below the
        ranging noise) to keep the file small; times and offsets are exact.
        """
        az = np.round(self.azimuth, 10)
        po = np.round(self.polar, 10)
        pos = np.round(self.positions_m, 8).tolist()
        dist = np.round(self.distances_m, 8).tolist()
        quality = self.quality.tolist()
        bias = np.round(self.nlos_bias_m, 8).tolist()
        return {
            "round": self.round,
            "boot": self.boot,
            "seq": self.seq,
            "hub_time": self.hub_time,
            "hub_time_s": self.hub_time_s,
            "t_s": self.t_s,
            "azimuth": az.tolist(),
            "polar": po.tolist(),
            "agents": [
                {
                    "name": name,
                    "radio_id": rid,
                    "group": grp,
                    "azimuth": float(az[j]),
                    "polar": float(po[j]),
                    "position_m": pos[j],
                    "blink_t_s": float(self.blink_t_s[j]),
                    "tx_time": self.tx_time[j],
                    "range_offset_m": float(self.range_offset_m[j]),
                    "sigma_m": float(self.sigma_m[j]),
                    "distances_m": dist[j],
                    "quality": quality[j],
                    "nlos": np.nonzero(self.nlos[j])[0].tolist(),
                    "missed": np.nonzero(self.missed[j])[0].tolist(),
                    "shadowed": np.nonzero(self.shadowed[j])[0].tolist(),
                    "nlos_bias_m": bias[j],
                }
                for j, (name, rid, grp) in enumerate(
                    zip(self.agent_names, self.radio_ids, self.agent_groups, strict=True)
                )
            ],
            "clocks": {k: dict(v) for k, v in self.clocks.items()},
            "faults": list(self.faults),
            "delivered": self.delivered,
            "lost": self.lost,
        }


@dataclass(frozen=True)
class Emission:
    """Bytes that leave the hub at simulation time ``t_s`` (s), or an event.

    ``truth`` is set when ``wire`` ends a round's frame (even if faults destroyed or
    delayed it); ``event`` is a JSON-ready dict with an ``"event"`` key ("reboot",
    "unplug", "replug") and then ``wire`` is empty.
    """

    t_s: float
    wire: bytes
    truth: RoundTruth | None = None
    event: dict[str, Any] | None = None


def _resolve_body(spec: Body | str, clock_case: str | None) -> Body:
    if isinstance(spec, str) and spec.replace("-", "_") not in BUILTIN_BODIES \
            and not Path(spec).exists():
        raise ConfigError(
            f"body: no built-in body {spec!r} ({', '.join(BUILTIN_BODIES)}) and no such file"
        )
    try:
        body = spec if isinstance(spec, Body) else resolve_body(spec)
    except BodyError as exc:
        raise ConfigError(f"body: {exc}") from exc
    return body if clock_case is None else body.with_clock_case(clock_case)


class SimulatedHub:
    """One simulated hub run (see the module docstring)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        #: the body file's body (what a gateway is configured with) ...
        self.nominal_body = _resolve_body(config.body, config.clock_case)
        #: ... and the one simulated: the wearer's, when it differs
        self.body = self.nominal_body if config.wearer is None else config.wearer.apply(
            self.nominal_body, config.seed if config.wearer_seed is None else config.wearer_seed)
        body = self.body
        # One generator per concern, so switching one on leaves the others' draws alone
        # (spawn(n)'s first children do not depend on n: older runs replay unchanged).
        seeds = np.random.SeedSequence(config.seed).spawn(6)
        self._clock_rng = np.random.default_rng(seeds[0])
        motion_seed = int(seeds[3].generate_state(1)[0])
        if config.motion_file is not None:
            self.motion: Motion = FileMotion(body, config.motion_file)
        elif isinstance(config.motion, Motion):
            self.motion = config.motion
        else:
            self.motion = make_motion(config.motion, body, seed=motion_seed)
        if self.motion.n_agents != body.n_agents:
            raise ConfigError(
                f"motion drives {self.motion.n_agents} agents, body {body.name} has {body.n_agents}"
            )
        self.period_ticks = round(TICKS_PER_S / config.rate_hz)
        n = body.n_agents
        if config.blink_spacing_s is None:
            self.spacing_ticks = min(round(1e-3 * TICKS_PER_S), int(0.8 * self.period_ticks / n))
        else:
            self.spacing_ticks = round(config.blink_spacing_s * TICKS_PER_S)
            if self.spacing_ticks * n >= self.period_ticks:
                raise ConfigError(
                    f"blink_spacing_s: {n} agents × {config.blink_spacing_s} s do not fit in "
                    f"one round of {1.0 / config.rate_hz} s"
                )
        self.group_clocks: dict[str, GroupClock] = {
            g: config.clocks.draw_group(g, self._clock_rng) for g in body.groups
        }
        self._agent_clock: list[GroupClock | None] = [
            None if a.clock_group == ANCHOR_CLOCK else self.group_clocks[a.clock_group]
            for a in body.agents
        ]
        # One noise process per group, all from one generator queried in a fixed order;
        # none at all when the oscillators are ideal (older runs replay unchanged).
        osc = config.clocks.oscillator
        osc_rng = np.random.default_rng(seeds[4])
        self._oscillators: dict[str, OscillatorNoise] = (
            {g: OscillatorNoise(osc, osc_rng) for g in body.groups} if osc.enabled else {})
        self.radio = Radio(config.radio, np.array([a.rx_delay_ticks for a in body.anchors]),
                           np.random.default_rng(seeds[1]))
        self.faults = FaultInjector(config.faults, np.random.default_rng(seeds[2]))
        self.shadowing = (Shadowing(config.shadowing, body, np.random.default_rng(seeds[5]))
                          if config.shadowing.enabled else None)
        for i in config.radio.dead_anchors:
            if i >= body.n_anchors:
                raise ConfigError(
                    f"dead_anchors: anchor {i} does not exist (body {body.name} has "
                    f"{body.n_anchors} anchors, 0..{body.n_anchors - 1})"
                )
        self._anchor_ok = (1 << body.n_anchors) - 1
        for i in config.radio.dead_anchors:
            self._anchor_ok &= ~(1 << i)
        self._tx_delay = np.array([a.tx_delay_ticks for a in body.agents])
        self._gauss_sigma = config.radio.gaussian_sigma_m(body.sigma_matrix[:, 0])
        self._eff_sigma = config.radio.effective_sigma_m(body.sigma_matrix[:, 0])
        self.events: list[dict[str, Any]] = []
        #: One entry per frame that a fault touched: seq, frame type, faults, and why lost.
        self.fault_log: list[dict[str, Any]] = []
        self.frames_sent = 0
        self.rounds_made = 0
        self._started = False

    # --- public API -----------------------------------------------------------------
    @property
    def effective_sigma_m(self) -> FloatArray:
        """Std of each agent's total range error incl. tick rounding, m (see radio)."""
        return self._eff_sigma.copy()

    def start_record(self, motion: str | None = None) -> dict[str, Any]:
        """The first line of a truth file: what is being simulated (JSON-ready)."""
        body = self.body
        label = motion if motion is not None else (
            self.config.motion_file or (self.config.motion if isinstance(self.config.motion, str)
                                        else type(self.config.motion).__name__))
        return {
            "event": "start",
            "t_s": 0.0,
            "body": body.name,
            "clock_case": body.clock_case,
            "rate_hz": self.config.rate_hz,
            "seed": self.config.seed,
            "motion": label,
            "agent_names": list(body.agent_names),
            "radio_ids": list(body.radio_ids),
            "groups": {name: {"rate_ppm": gc.rate_ppm} for name, gc in self.group_clocks.items()},
            "sigma_m": self._eff_sigma.tolist(),
            "blink_spacing_s": self.spacing_ticks * TICK_S,
            "oscillator": dataclasses.asdict(self.config.clocks.oscillator),
            "shadowing": (dataclasses.asdict(self.config.shadowing)
                          if self.shadowing is not None else None),
            "torso": body.torso.to_dict() if body.torso is not None else None,
        }

    def emissions(self) -> Iterator[Emission]:
        """The hub's endless timeline of emissions in simulation-time order.

        Raises:
            SimError: when called twice on one hub (a hub runs once).
        """
        if self._started:
            raise SimError("a SimulatedHub runs once; make a new one for another run")
        self._started = True
        return self._run()

    def rounds(self, n_rounds: int | None = None) -> Iterator[tuple[bytes, RoundTruth]]:
        """(wire bytes, truth) per round: the bytes emitted since the previous round,
        ending with this round's frame (unless faults destroyed or delayed it)."""
        buf: list[bytes] = []
        count = 0
        for em in self.emissions():
            buf.append(em.wire)
            if em.truth is not None:
                yield b"".join(buf), em.truth
                buf = []
                count += 1
                if n_rounds is not None and count >= n_rounds:
                    return

    def stream(self, n_rounds: int) -> tuple[bytes, list[RoundTruth]]:
        """All bytes of ``n_rounds`` rounds (plus frames held for a late burst) and truths."""
        parts: list[bytes] = []
        truths: list[RoundTruth] = []
        for wire, truth in self.rounds(n_rounds):
            parts.append(wire)
            truths.append(truth)
        parts.extend(self.flush())
        return b"".join(parts), truths

    def flush(self) -> list[bytes]:
        """Frames still held back by a late-burst fault; call at the end of a run."""
        return self.faults.flush()

    # --- the timeline ---------------------------------------------------------------
    def _run(self) -> Iterator[Emission]:
        cfg = self.config
        fcfg = cfg.faults
        reboots = sorted(fcfg.reboot_at)
        unplugs = sorted(fcfg.unplug_at)
        self._boot_index = 0
        self._boot(0, cfg.start_seq)
        self._unplugged_until: float | None = None
        self._off = False  # hub powered off (unplug_reboots) or rebooting
        self._reboot_at_s: float | None = None  # when a rebooting hub comes back
        yield from self._boot_frames(0)
        r = 0
        while True:
            s_round = r * self.period_ticks
            t_round = s_round * TICK_S
            r += 1
            if self._unplugged_until is not None and t_round >= self._unplugged_until:
                self._unplugged_until = None
                yield self._event({"event": "replug", "t_s": t_round})
                if fcfg.unplug_reboots:
                    yield from self._reboot(t_round, s_round)
            # Events take effect at the first round boundary at or after their time, and
            # carry that time, so the timeline stays in order.
            if unplugs and t_round >= unplugs[0]:
                unplugs.pop(0)
                if self._unplugged_until is None:
                    self._unplugged_until = t_round + fcfg.unplug_for_s
                    yield self._event({"event": "unplug", "t_s": t_round,
                                       "for_s": fcfg.unplug_for_s})
                    if fcfg.unplug_reboots:
                        self._off = True
            if reboots and t_round >= reboots[0]:
                reboots.pop(0)
                yield self._event({"event": "reboot_start", "t_s": t_round,
                                   "gap_s": fcfg.reboot_gap_s})
                self._off = True
                self._reboot_at_s = t_round + fcfg.reboot_gap_s
            if self._off:
                wake = self._reboot_at_s
                if wake is not None and t_round >= wake:
                    self._reboot_at_s = None
                    yield from self._reboot(t_round, s_round)
                else:
                    continue
            s_frame = s_round + self.body.n_agents * self.spacing_ticks
            yield from self._periodic_frames(s_frame)
            yield from self._round(r - 1, s_round, s_frame)

    def _event(self, ev: dict[str, Any]) -> Emission:
        self.events.append(ev)
        return Emission(t_s=float(ev["t_s"]), wire=b"", event=ev)

    def _boot(self, s_boot: int, seq: int) -> None:
        self.hub_clock: HubClock = self.config.clocks.draw_hub(self._clock_rng, s_boot)
        self._seq = seq
        self._blinks_lost = 0
        self._next_hello = s_boot + round(self.config.hello_every_s * TICKS_PER_S)
        self._next_status = s_boot + round(self.config.status_every_s * TICKS_PER_S)

    def _reboot(self, t_s: float, s_boot: int) -> Iterator[Emission]:
        # A restarted hub counts seq from 0; if that happened to follow the last seq the
        # gateway could not tell, so start at 1 then (a real hub's seq would not match).
        restart = 1 if (self._seq & 0xFFFF) == 0 else 0
        self._boot_index += 1
        self._boot(s_boot, restart)
        self._off = False
        yield self._event({"event": "reboot", "t_s": t_s, "boot": self._boot_index,
                           "seq": restart, "hub_time": self.hub_clock.reading(s_boot)})
        yield from self._boot_frames(s_boot)

    def _boot_frames(self, s: int) -> Iterator[Emission]:
        yield from self._send(lambda seq: Hello(seq, self.hub_clock.reading(s),
                                                self.config.hub_serial,
                                                self.config.firmware_version,
                                                self.body.n_anchors), s)

    def _periodic_frames(self, s_until: int) -> Iterator[Emission]:
        while True:
            s = min(self._next_hello, self._next_status)
            if s > s_until:
                return
            if s == self._next_hello:
                self._next_hello += round(self.config.hello_every_s * TICKS_PER_S)
                yield from self._boot_frames(s)
            else:
                self._next_status += round(self.config.status_every_s * TICKS_PER_S)
                yield from self._send(functools.partial(self._status, s=s), s)

    def _status(self, seq: int, s: int) -> HubStatus:
        t = s * TICK_S
        temp = self.config.temperature_c + 0.4 * math.sin(2.0 * math.pi * t / 300.0)
        return HubStatus(seq, self.hub_clock.reading(s), self.body.n_anchors,
                         self._anchor_ok, self._blinks_lost & 0xFFFF_FFFF,
                         round(temp * 100.0))

    def _next_seq(self) -> int:
        seq = self._seq & 0xFFFF
        self._seq = (seq + 1) & 0xFFFF
        return seq

    def _send(self, make: Callable[[int], Frame], s: int,
              truth_parts: dict[str, Any] | None = None) -> Iterator[Emission]:
        """Number, encode, fault and emit one frame made at simulation tick ``s``."""
        t_s = s * TICK_S
        ff = self.faults.decide(t_s)
        chunks = list(ff.before)
        unknown_seq: int | None = None
        if ff.unknown_type:
            ftype, body = self.faults.unknown_body()
            unknown_seq = self._next_seq()
            chunks.append(encode_frame(UnknownFrame(unknown_seq, self.hub_clock.reading(s),
                                                    ftype, body)))
            self.frames_sent += 1
        seq = self._next_seq()
        frame: Frame = make(seq)
        chunks.extend(self.faults.damage(encode_frame(frame), ff.kinds))
        self.frames_sent += 1
        lost: str | None = None
        if any(k in _DESTRUCTIVE for k in ff.kinds):
            lost = "fault"
        if self._unplugged_until is not None:
            chunks = []
            lost = "unplugged"
        if ff.kinds or ff.stream or lost is not None:
            self.fault_log.append({"seq": seq, "t_s": t_s, "frame": type(frame).__name__,
                                   "kinds": list(ff.kinds), "stream": list(ff.stream),
                                   "unknown_seq": unknown_seq, "lost": lost})
        truth = None
        if truth_parts is not None:
            truth = RoundTruth(seq=seq, hub_time=frame.hub_time, faults=tuple(ff.kinds),
                               delivered=lost is None, lost=lost, **truth_parts)
        yield Emission(t_s=t_s, wire=b"".join(chunks), truth=truth)

    def _round(self, r: int, s_round: int, s_frame: int) -> Iterator[Emission]:
        body = self.body
        n = body.n_agents
        hub = self.hub_clock
        s_nom = [s_round + j * self.spacing_ticks for j in range(n)]
        tx_times: list[int] = []
        deltas = np.zeros(n)
        for j, clock in enumerate(self._agent_clock):
            if clock is None:
                tx_times.append(hub.reading(s_nom[j]))
            else:
                noise = self._oscillators.get(clock.name)
                phase = 0.0 if noise is None else noise.phase_s(s_nom[j] * TICK_S) * TICKS_PER_S
                tx, deltas[j] = clock.blink(s_nom[j], phase)
                tx_times.append(tx)
        blink_t = (np.array(s_nom, dtype=np.float64) + deltas) * TICK_S
        az_all, po_all = self.motion.evaluate(blink_t)  # row k = pose at agent k's blink
        pos = np.empty((n, 3))
        for j in range(n):
            pos[j] = positions(body, az_all[j], po_all[j])[j]
        dist = np.linalg.norm(pos[:, None, :] - body.anchor_positions[None, :, :], axis=-1)
        shadow = self.shadowing.draw(pos) if self.shadowing is not None else None
        rec = self.radio.receive(dist, self._tx_delay, self._gauss_sigma, shadow)
        steps = np.rint(deltas[:, None] + rec.rx_excess_ticks).astype(np.int64).tolist()
        missed = rec.missed
        miss_rows = missed.tolist()
        q_lists = rec.quality.tolist()
        self._blinks_lost += int(missed.sum())
        offsets = np.zeros(n)
        blocks = []
        for j, agent in enumerate(body.agents):
            base = hub.unwrapped(s_nom[j])
            rx = tuple(0 if m else (base + k) % WRAP40
                       for k, m in zip(steps[j], miss_rows[j], strict=True))
            if self._agent_clock[j] is not None:
                offsets[j] = M_PER_TICK * wrap_signed(base - tx_times[j] + deltas[j])
            blocks.append(AgentBlock(agent.radio_id, FLAG_TX_VALID, tx_times[j], rx,
                                     tuple(q_lists[j])))
        clocks = {}
        for name, gc in self.group_clocks.items():
            noise = self._oscillators.get(name)
            if noise is None:
                clocks[name] = {"offset_s": gc.offset_from(hub, s_frame) * TICK_S,
                                "rate_ppm": gc.rate_ppm}
            else:
                # the smooth part only: white phase noise belongs to readings (blinks)
                x_ticks = noise.smooth_phase_s(s_frame * TICK_S) * TICKS_PER_S
                clocks[name] = {"offset_s": gc.offset_from(hub, s_frame, x_ticks) * TICK_S,
                                "rate_ppm": gc.rate_ppm + noise.y * 1e6}
        parts = {
            "round": r,
            "boot": self._boot_index,
            "hub_time_s": hub.unwrapped(s_frame) * TICK_S,
            "t_s": s_frame * TICK_S,
            "agent_names": body.agent_names,
            "radio_ids": body.radio_ids,
            "agent_groups": tuple(None if a.clock_group == ANCHOR_CLOCK else a.clock_group
                                  for a in body.agents),
            "azimuth": np.diagonal(az_all).copy(),
            "polar": np.diagonal(po_all).copy(),
            "positions_m": pos,
            "distances_m": dist,
            "blink_t_s": blink_t,
            "tx_time": tuple(tx_times),
            "range_offset_m": offsets,
            "clocks": clocks,
            "quality": rec.quality,
            "nlos": rec.nlos,
            "missed": missed,
            "shadowed": rec.shadowed,
            "nlos_bias_m": rec.nlos_bias_m,
            "sigma_m": self._eff_sigma,
        }
        self.rounds_made += 1
        yield from self._send(
            lambda seq: RangingRound(seq, hub.reading(s_frame), body.n_anchors, tuple(blocks)),
            s_frame, parts)
