"""From RANGING_ROUND timestamps to pseudo-ranges, per clock group, with drift removed.

For anchor i and agent j (protocol spec, "From timestamps to ranges")::

    rho_ij = c * T * (wrap40(rx_ij - tx_j) - rx_delay_i - tx_delay_j)

* Agents synchronised with the anchors (``AgentClock.group is None``): ``wrap40`` is
  the signed difference modulo 2^40 in [-2^39, 2^39); the result is a true range.
* Agents on their own clock: ``D_ij = (rx_ij - tx_j) mod 2^40`` is the time of flight
  plus the group's clock offset, which is anything in 0..17.2 s. One coarse reference
  ``C_k`` per clock group (never per agent, which would destroy the offset the group
  shares) is taken from the group's *reference blink* (its first member in the round
  with a valid blink), and every member's ``D_ij`` is expressed as the signed
  difference ``wrap40(D_ij - C_k)``; members that straddle a 40-bit wrap therefore
  come out right.
* Clocks drift (up to ±20 ppm) and the blinks of one group are milliseconds apart, so
  the offset moves between them (10 ppm × 1 ms ≈ 3 m). Each group's rate against the
  anchors' clock is tracked across rounds (:class:`GroupClock`) and each member is
  referred to the reference blink's instant: ``- rate × (tau_j - tau_ref)``.

The result for a group member is ``d_ij + b_k + e_ij`` with ``b_k`` the residual
offset: bounded by the body's size (metres), the same for every member of the group
within a round, and left for the solver to estimate.

The coarse reference is taken afresh every round, so ``b_k`` alone says nothing about
the group's clock from one round to the next (it is minus the median range of the
reference blink). What links the rounds is reported beside it: the *offset step*
``s_k = rate × (tau_ref - tau_ref') - wrap40(C_k - C_k')`` (metres; primes for the
previous round), the change of ``b_k`` that a clock running at the tracked rate
implies, so that ``b_k = b_k' + s_k`` up to the clock's own noise over one round. A
tracker that follows ``b_k`` through the steps follows the clock's phase
(:mod:`solver.track`). The step is NaN where that link is broken: the group's first
round, after a hub reboot, a late round, a rate tracker not locked or restarted in this
round, or reference blinks more than :data:`MAX_STEP_GAP_S` apart.

No solver import: :meth:`RangeConfig.from_body` reads a body by duck typing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.decoder import DecodedFrame
from drivers.errors import RangeError
from drivers.protocol import (
    FLAG_TX_VALID,
    M_PER_TICK,
    MAX_ANCHORS,
    TICK_S,
    WRAP40,
    Hello,
    RangingRound,
)

_log = logging.getLogger(__name__)

_HALF40 = WRAP40 >> 1
_MASK40 = WRAP40 - 1
#: Largest change of rx - tx between rounds that is motion, not a clock jump: ≈ 9.4 m.
_FOLLOW_TOL_TICKS = 2000
#: Clock-group name a body uses for "synchronised with the anchors" (solver.body.ANCHOR_CLOCK).
ANCHOR_CLOCK = "anchors"
#: Longest time between two reference blinks of a group over which an offset step is
#: reported, s: beyond it the rate's error (about 1 ppb, 0.3 m/s) moves the offset by
#: more than the body's size, and the group's offset starts afresh.
MAX_STEP_GAP_S = 1.0

FloatArray = NDArray[np.float64]


def wrap40_signed(ticks: int) -> int:
    """``ticks`` modulo 2^40 as a signed value in [-2^39, 2^39)."""
    return ((ticks + _HALF40) & _MASK40) - _HALF40


# --- configuration -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class AgentClock:
    """Clock and antenna delay of one agent.

    Attributes:
        group: clock-group name, or None for an agent synchronised with the anchors.
            Agents naming the same group share one clock (and one range offset).
        tx_delay_ticks: transmit antenna delay, ticks (calibration; 0 by default).
    """

    group: str | None = None
    tx_delay_ticks: float = 0.0

    def __post_init__(self) -> None:
        if self.group is not None and not self.group:
            raise ValueError("AgentClock.group must be None or a non-empty name")
        if not math.isfinite(self.tx_delay_ticks):
            raise ValueError(f"AgentClock.tx_delay_ticks {self.tx_delay_ticks} is not finite")


@dataclass(frozen=True, slots=True)
class RangeConfig:
    """Everything range conversion needs to know about the hardware.

    Attributes:
        rx_delay_ticks: receive antenna delay per anchor, ticks, in anchor index order;
            its length is the number of anchors the hub must report.
        agents: radio id (0..254) → :class:`AgentClock`.

    Raises:
        ValueError: an anchor count outside 1..16, a non-finite delay, a bad radio id.
    """

    rx_delay_ticks: tuple[float, ...]
    agents: Mapping[int, AgentClock]

    def __post_init__(self) -> None:
        delays = tuple(float(d) for d in self.rx_delay_ticks)
        if not 1 <= len(delays) <= MAX_ANCHORS:
            raise ValueError(f"RangeConfig needs 1..{MAX_ANCHORS} anchors, got {len(delays)}")
        for i, d in enumerate(delays):
            if not math.isfinite(d):
                raise ValueError(f"RangeConfig.rx_delay_ticks[{i}] = {d} is not finite")
        agents = dict(self.agents)
        for rid, clock in agents.items():
            if not isinstance(rid, int) or not 0 <= rid <= 254:
                raise ValueError(f"RangeConfig.agents: radio id {rid!r} outside 0..254")
            if not isinstance(clock, AgentClock):
                raise ValueError(f"RangeConfig.agents[{rid}] is not an AgentClock: {clock!r}")
        object.__setattr__(self, "rx_delay_ticks", delays)
        object.__setattr__(self, "agents", MappingProxyType(agents))

    @property
    def n_anchors(self) -> int:
        """Number of anchors rounds must carry."""
        return len(self.rx_delay_ticks)

    @property
    def groups(self) -> tuple[str, ...]:
        """Names of the offset-carrying clock groups, in order of first appearance."""
        seen: dict[str, None] = {}
        for c in self.agents.values():
            if c.group is not None:
                seen.setdefault(c.group, None)
        return tuple(seen)

    @classmethod
    def from_body(cls, body: Any, *, anchor_clock: str = ANCHOR_CLOCK) -> RangeConfig:
        """Build the configuration from a body definition (duck-typed ``solver.body.Body``).

        Reads ``body.anchors[i].rx_delay_ticks`` and ``body.agents[j].radio_id``,
        ``.clock_group`` and ``.tx_delay_ticks``; the group named ``anchor_clock``
        means synchronised with the anchors.

        Raises:
            ValueError: the body lacks one of those attributes or has a bad value.
        """
        try:
            rx = tuple(float(a.rx_delay_ticks) for a in body.anchors)
            agents = {
                int(a.radio_id): AgentClock(
                    None if a.clock_group == anchor_clock else str(a.clock_group),
                    float(a.tx_delay_ticks),
                )
                for a in body.agents
            }
        except AttributeError as exc:
            raise ValueError(f"not a body definition: {exc}") from exc
        if len(agents) != len(body.agents):
            raise ValueError("body has two agents with the same radio_id")
        return cls(rx, agents)


# --- clock tracking ----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """State of one clock group's rate tracker after a round.

    Attributes:
        rate_ppm: how fast the group's clock runs relative to the anchors' clock, parts
            per million (+15 = the agents' crystal gains 15 µs per second).
        locked: enough consistent observations for the drift correction to be trusted.
        observations: rounds that contributed to the estimate since (re)acquisition.
    """

    rate_ppm: float
    locked: bool
    observations: int


@dataclass(frozen=True, slots=True)
class ClockTrackerConfig:
    """Tuning of :class:`GroupClock` (defaults suit 10..1000 rounds/s and ±20 ppm crystals).

    Attributes:
        gain_min: floor of the update gain; the estimate is a running mean for the first
            ``1/gain_min`` rounds, then an exponential average of that time constant.
        max_rate_ppm: a pair slope beyond this is physically impossible (a clock restart
            or a corrupted timestamp) and is dropped before anything else.
        gate_ppm: once locked, a round's rate further than this from the estimate is an
            outlier and rejected.
        relock_after: this many consecutive rejected rounds mean the clock really changed:
            the tracker restarts from the latest observation.
        lock_observations: observations needed before ``locked`` is reported.
        outlier_mads: within a round, a pair slope further than this many robust standard
            deviations (1.4826 × the median absolute deviation) from the median slope
            is an outlier (a member whose clock jumped, a corrupted timestamp); the
            round's observation is the mean of the others.
        outlier_floor_ticks: the outlier limit is never tighter than this change of
            rx - tx between two rounds, ticks (timestamp quantisation and motion; with
            integer timestamps the deviation of most pairs can be 0).
    """

    gain_min: float = 0.02
    max_rate_ppm: float = 200.0
    gate_ppm: float = 2.0
    relock_after: int = 5
    lock_observations: int = 3
    outlier_mads: float = 4.0
    outlier_floor_ticks: float = 4.0

    def __post_init__(self) -> None:
        if not 0.0 < self.gain_min <= 1.0:
            raise ValueError(f"gain_min {self.gain_min} outside (0, 1]")
        if not (self.max_rate_ppm > 0 and self.gate_ppm > 0):
            raise ValueError("max_rate_ppm and gate_ppm must be positive")
        if self.relock_after < 1 or self.lock_observations < 1:
            raise ValueError("relock_after and lock_observations must be at least 1")
        if not (self.outlier_mads > 0 and self.outlier_floor_ticks > 0):
            raise ValueError("outlier_mads and outlier_floor_ticks must be positive")


class GroupClock:
    """Rate of one clock group against the anchors' clock, tracked across rounds.

    Observation: for every (agent, anchor) pair of the group heard in two rounds, the
    slope ``Δ(rx - tx) / Δtau`` where ``tau`` is the blink's time on the continuous
    (unwrapped) anchor time base. Between rounds the body moves millimetres while
    ``rx - tx`` moves by rate × Δtau (metres at 10 ppm and 10 ms per round), so one
    pair slope is accurate to a few ppb. The round's observation is the mean of the
    pair slopes after dropping those far from their median (a member whose clock
    jumped): the median alone would pick one integer-tick difference and bias the rate
    by up to half a tick per round interval, and that bias does not average out over
    rounds. Rounds are combined by a running mean that turns into an exponential
    average (gain ``max(1/n, gain_min)``), with outlier gating once locked.
    """

    __slots__ = ("_cfg", "_prev", "n_obs", "rate", "rejects", "relocks")

    def __init__(self, cfg: ClockTrackerConfig) -> None:
        self._cfg = cfg
        # agent id -> (tau of its blink, rx - tx per anchor or None), ticks
        self._prev: dict[int, tuple[int, list[int | None]]] = {}
        self.rate = 0.0  # dimensionless, d(rx - tx)/dtau
        self.n_obs = 0
        self.rejects = 0
        self.relocks = 0

    @property
    def locked(self) -> bool:
        """Enough observations for the rate to be trusted."""
        return self.n_obs >= self._cfg.lock_observations

    def estimate(self) -> ClockEstimate:
        """The current estimate as a value."""
        return ClockEstimate(-self.rate * 1e6, self.locked, self.n_obs)

    def follows(self, aid: int, tau: int, ds: list[int | None]) -> bool | None:
        """Whether a blink continues its agent's previous one at the tracked rate.

        None when that cannot be told (not locked, no previous blink, no common anchor).
        A blink that does not follow (a clock jump, a corrupted tx_time) must not be
        the group's reference: it would cost the whole group, not just itself.
        """
        if not self.locked:
            return None
        old = self._prev.get(aid)
        if old is None:
            return None
        dt = tau - old[0]
        if dt <= 0:
            return None
        for d, d0 in zip(ds, old[1], strict=False):
            if d is not None and d0 is not None:
                err = (((d - d0 + _HALF40) & _MASK40) - _HALF40) - self.rate * dt
                # motion (metres) plus the rate's uncertainty over the interval
                return abs(err) < _FOLLOW_TOL_TICKS + self._cfg.gate_ppm * 1e-6 * dt
        return None

    def forget_pairs(self) -> None:
        """Drop the previous round's blinks (after a hub reboot); the rate is kept."""
        self._prev.clear()

    def update(self, blinks: dict[int, tuple[int, list[int | None]]]) -> None:
        """Add one round: agent id -> (tau, [rx - tx per anchor, None if unheard]), ticks."""
        cfg = self._cfg
        lim = cfg.max_rate_ppm * 1e-6
        slopes: list[float] = []
        dt_min = 0
        prev = self._prev
        for aid, (tau, ds) in blinks.items():
            old = prev.get(aid)
            if old is None:
                continue
            dt = tau - old[0]
            if dt <= 0:
                continue
            n0 = len(slopes)
            for d, d0 in zip(ds, old[1], strict=False):
                if d is not None and d0 is not None:
                    s = (((d - d0 + _HALF40) & _MASK40) - _HALF40) / dt
                    if -lim < s < lim:
                        slopes.append(s)
            if len(slopes) > n0 and (dt_min == 0 or dt < dt_min):
                dt_min = dt
        self._prev = blinks
        if not slopes:
            return
        obs = _robust_mean(slopes, cfg.outlier_mads, cfg.outlier_floor_ticks / dt_min)
        if self.n_obs and self.locked and abs(obs - self.rate) > cfg.gate_ppm * 1e-6:
            self.rejects += 1
            if self.rejects < cfg.relock_after:
                return
            # the clock really changed (or the estimate was wrong): start afresh
            self.relocks += 1
            self.n_obs = 0
        self.rejects = 0
        self.n_obs += 1
        gain = max(1.0 / self.n_obs, cfg.gain_min)
        self.rate += gain * (obs - self.rate)


def _robust_mean(slopes: list[float], mads: float, floor: float) -> float:
    """Mean of the values within ``max(mads × 1.4826 × MAD, floor)`` of their median."""
    slopes.sort()
    n = len(slopes)
    h = n // 2
    med = slopes[h] if n % 2 else 0.5 * (slopes[h - 1] + slopes[h])
    dev = sorted([abs(v - med) for v in slopes])
    mad = dev[h] if n % 2 else 0.5 * (dev[h - 1] + dev[h])
    tol = max(mads * 1.4826 * mad, floor)
    lo, hi = med - tol, med + tol
    kept = [v for v in slopes if lo <= v <= hi]
    return math.fsum(kept) / len(kept)  # never empty: the median's neighbours are kept


def _coarse_reference(ds: list[int | None]) -> int:
    """The median rx - tx of a reference blink (ticks, mod 2^40).

    Taken as signed differences from the first value, so that a wrap among the anchors'
    values is harmless.
    """
    vals = [v for v in ds if v is not None]
    piv = vals[0]
    diffs = sorted(((v - piv + _HALF40) & _MASK40) - _HALF40 for v in vals)
    return (piv + diffs[(len(diffs) - 1) // 2]) & _MASK40


# --- output ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RoundRanges:
    """Pseudo-ranges of one ranging round (rows in the order of the frame's agents).

    Attributes:
        seq: the frame's seq.
        hub_time_s: continuous hub time of the frame, seconds: unwrapped across the
            17.2 s wrap and continued (never backwards) across hub reboots.
        agent_ids: radio ids of the rows (agents known to the configuration only).
        ranges_m: (n_agents, n_anchors) pseudo-ranges, metres; NaN where missing
            (quality 0, tx_time invalid, implausible). Group members carry their
            group's residual offset b_k, the same within the round.
        quality: (n_agents, n_anchors) quality bytes as received (0 = not heard).
        groups: clock group of each row (None = synchronised with the anchors).
        clocks: clock group → :class:`ClockEstimate` after this round.
        offset_steps_m: clock group → offset step ``s_k`` (m; see the module
            docstring): the group's residual offset this round is the previous round's
            plus the step, up to the clock's noise; NaN where that link is broken or
            the group has no blink this round. Every configured clock group is
            present.
        unknown_agents: radio ids in the frame that the configuration does not know
            (their blocks are dropped).
        reboot: the hub restarted just before this round.
        late: the decoder returned this round after a newer frame
            (:attr:`DecodedFrame.late <drivers.decoder.DecodedFrame.late>`); if its
            hub time is before the newest frame's, ``hub_time_s`` is that earlier time
            (the time base does not move) and the clock trackers skip the round.
    """

    seq: int
    hub_time_s: float
    agent_ids: tuple[int, ...]
    ranges_m: FloatArray
    quality: NDArray[np.uint8]
    groups: tuple[str | None, ...]
    clocks: Mapping[str, ClockEstimate] = field(default_factory=dict)
    offset_steps_m: Mapping[str, float] = field(default_factory=dict)
    unknown_agents: tuple[int, ...] = ()
    reboot: bool = False
    late: bool = False

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(n_agents, n_anchors) True where a range is present."""
        return ~np.isnan(self.ranges_m)

    def row(self, agent_id: int) -> FloatArray:
        """The ranges of one agent, metres.

        Raises:
            KeyError: the agent is not in this round.
        """
        try:
            return self.ranges_m[self.agent_ids.index(agent_id)]
        except ValueError:
            raise KeyError(f"agent {agent_id} is not in round {self.seq}") from None


#: Keys of :meth:`RangeConverter.counters`.
RANGE_COUNTER_KEYS: tuple[str, ...] = (
    "rounds",
    "reboots",
    "unknown_agents",  # agent blocks whose radio id the configuration does not know
    "tx_invalid",  # agent blocks whose tx_time flag is clear
    "missing",  # (agent, anchor) pairs with quality 0
    "implausible",  # ranges beyond max_abs_range_m, set to NaN
    "clock_rejects",  # rounds whose rate observation a group's tracker rejected
    "clock_relocks",  # times a group's tracker restarted
)


class RangeConverter:
    """Stateful converter of ranging rounds to :class:`RoundRanges`.

    Feed it every decoded frame (:meth:`feed`), or rounds via :meth:`convert` and the
    other frames' times via :meth:`note_hub_time`, so the continuous time base and the
    reboot handling see everything the hub sends.

    Args:
        config: anchors' and agents' delays and clock groups.
        tracker: tuning of the per-group rate trackers.
        max_abs_range_m: a pseudo-range of larger magnitude is set to NaN (a corrupted
            timestamp, or a clock glitch) and counted as ``implausible``.
    """

    def __init__(
        self,
        config: RangeConfig,
        *,
        tracker: ClockTrackerConfig | None = None,
        max_abs_range_m: float = 100.0,
    ) -> None:
        self.config = config
        self._tracker_cfg = tracker or ClockTrackerConfig()
        self._max_ticks = max_abs_range_m / M_PER_TICK
        self._clocks = {g: GroupClock(self._tracker_cfg) for g in config.groups}
        self._agent = {rid: (c.group, c.tx_delay_ticks) for rid, c in config.agents.items()}
        self._rx_delay = config.rx_delay_ticks
        self._last_raw: int | None = None
        self._total_ticks = 0
        # clock group -> (coarse reference C, tau of its blink) of the latest round, ticks
        self._last_ref: dict[str, tuple[int, int]] = {}
        self._max_step_ticks = MAX_STEP_GAP_S / TICK_S
        self._counts = dict.fromkeys(RANGE_COUNTER_KEYS, 0)
        self._warned_unknown: set[int] = set()

    # --- time base -------------------------------------------------------------------
    def note_hub_time(self, hub_time: int, reboot: bool = False, late: bool = False) -> float:
        """Advance the continuous time base with a frame's hub_time; returns it in seconds.

        Across the 40-bit wrap the time is unwrapped (consecutive frames must be less
        than 17.2 s apart). After a reboot the hub's clock starts afresh; the time then
        continues from the last value plus the new hub_time (the hub's time since boot,
        a lower bound of the outage), so it never goes backwards. A ``late`` frame (the
        decoder saw a newer one first) whose hub_time is before the latest gets that
        earlier time and leaves the time base where it is; read as a forward step it
        would push the time base 17.2 s ahead for good.
        """
        return self._frame_ticks(hub_time, reboot, late)[0] * TICK_S

    def _frame_ticks(self, hub_time: int, reboot: bool, late: bool) -> tuple[int, bool]:
        """Continuous ticks of a frame (see :meth:`note_hub_time`), and whether it is
        a late frame behind the time base (which then stays where it is)."""
        last = self._last_raw
        if late and last is not None and not reboot:
            back = wrap40_signed(hub_time - last)
            if back < 0:
                return self._total_ticks + back, True
        if last is None:
            self._total_ticks = hub_time
        elif reboot:
            self._total_ticks += hub_time
            self._counts["reboots"] += 1
            for clock in self._clocks.values():
                clock.forget_pairs()
            self._last_ref.clear()
        else:
            self._total_ticks += (hub_time - last) % WRAP40
        self._last_raw = hub_time
        return self._total_ticks, False

    @property
    def hub_time_s(self) -> float | None:
        """Continuous hub time of the latest frame, seconds (None before the first)."""
        return None if self._last_raw is None else self._total_ticks * TICK_S

    def time_base(self) -> tuple[int | None, int]:
        """The continuous time base: the latest frame's raw hub_time (None before the
        first) and its continuous value, ticks (what a successor continues from)."""
        return self._last_raw, self._total_ticks

    # --- conversion ------------------------------------------------------------------
    def feed(self, decoded: DecodedFrame) -> RoundRanges | None:
        """Take any decoded frame: ranges for a round, None for the others.

        Raises:
            RangeError: a round's anchor count differs from the configuration's.
        """
        frame = decoded.frame
        if isinstance(frame, RangingRound):
            return self.convert(frame, decoded.reboot, late=decoded.late)
        self.note_hub_time(frame.hub_time, decoded.reboot and isinstance(frame, Hello),
                           late=decoded.late)
        return None

    def convert(self, round: RangingRound, reboot: bool = False, *,
                late: bool = False) -> RoundRanges:
        """Pseudo-ranges of one round (see the module docstring for the method).

        ``late``: the decoder returned the round after a newer frame; see
        :attr:`RoundRanges.late`.

        Raises:
            RangeError: the round's anchor count differs from the configuration's.
        """
        m = len(self._rx_delay)
        if round.n_anchors != m:
            raise RangeError(
                f"round seq {round.seq} has {round.n_anchors} anchors, "
                f"the configuration has {m}"
            )
        counts = self._counts
        counts["rounds"] += 1
        hub_raw = round.hub_time
        # continuous ticks of this frame (before the time base for a late round)
        hub_total, behind = self._frame_ticks(hub_raw, reboot, late)
        hub_s = hub_total * TICK_S
        rx_delay = self._rx_delay
        agent_cfg = self._agent
        max_ticks = self._max_ticks
        half, mask = _HALF40, _MASK40
        nan_row = [math.nan] * m
        anchors = range(m)

        ids: list[int] = []
        groups: list[str | None] = []
        flat: list[float] = []  # ranges, row-major, ticks until scaled at the end
        quals = bytearray()
        unknown: list[int] = []
        missing = implausible = 0
        # clock group -> (coarse reference C, reference blink's rx, its tau) and its blinks
        refs: dict[str, tuple[int, int, int]] = {}
        blinks: dict[str, dict[int, tuple[int, list[int | None]]]] = {}
        pending: list[tuple[int, str, int, float, list[int | None], int]] = []

        for blk in round.agents:
            aid = blk.agent_id
            cfg = agent_cfg.get(aid)
            if cfg is None:
                unknown.append(aid)
                continue
            group, tx_delay = cfg
            q = blk.qualities
            base = len(flat)
            ids.append(aid)
            groups.append(group)
            quals += bytes(q)
            flat += nan_row
            if not blk.flags & FLAG_TX_VALID:
                counts["tx_invalid"] += 1
                continue
            tx = blk.tx_time
            rx_times = blk.rx_times
            if group is None:
                for i in anchors:
                    if q[i]:
                        r = (((rx_times[i] - tx + half) & mask) - half) - rx_delay[i] - tx_delay
                        if -max_ticks < r < max_ticks:
                            flat[base + i] = r
                        else:
                            implausible += 1
                    else:
                        missing += 1
                continue
            ds: list[int | None] = [None] * m
            first_rx = -1
            for i in anchors:
                if q[i]:
                    rx = rx_times[i]
                    ds[i] = (rx - tx) & mask
                    if first_rx < 0:
                        first_rx = rx
                else:
                    missing += 1
            if first_rx < 0:
                continue
            tau = hub_total + (((first_rx - hub_raw + half) & mask) - half)
            blinks.setdefault(group, {})[aid] = (tau, ds)
            if group not in refs and self._clocks[group].follows(aid, tau, ds) is not False:
                refs[group] = (_coarse_reference(ds), first_rx, tau)
            pending.append((base, group, first_rx, tx_delay, ds, tau))
        for _, group, first_rx, _, ds, tau in pending:
            if group not in refs:  # no member followed its previous blink: take the first
                refs[group] = (_coarse_reference(ds), first_rx, tau)

        clocks = self._clocks
        steps = dict.fromkeys(clocks, math.nan)
        for group, gb in blinks.items():
            if behind:
                # an older round than the trackers' last: their pairs stay as they are,
                # and so does the reference the next round's step starts from
                continue
            clock = clocks[group]
            rejects, relocks = clock.rejects, clock.relocks
            clock.update(gb)
            if clock.rejects > rejects:
                counts["clock_rejects"] += 1
            if clock.relocks > relocks:
                counts["clock_relocks"] += 1
            c_ref, _, tau_ref = refs[group]
            last = self._last_ref.get(group)
            self._last_ref[group] = (c_ref, tau_ref)
            dtau = 0 if last is None else tau_ref - last[1]
            if (last is not None and clock.relocks == relocks and clock.locked
                    and 0 < dtau <= self._max_step_ticks):
                steps[group] = (clock.rate * dtau
                                - (((c_ref - last[0] + half) & mask) - half)) * M_PER_TICK

        for base, group, first_rx, tx_delay, ds, _ in pending:
            c_ref, rx_ref, _ = refs[group]
            # refer the blink to the reference blink's instant with the tracked rate
            drift = clocks[group].rate * (((first_rx - rx_ref + half) & mask) - half)
            for i in anchors:
                d = ds[i]
                if d is not None:
                    r = (((d - c_ref + half) & mask) - half) - drift - rx_delay[i] - tx_delay
                    if -max_ticks < r < max_ticks:
                        flat[base + i] = r
                    else:
                        implausible += 1
                        flat[base + i] = math.nan

        counts["missing"] += missing
        counts["implausible"] += implausible
        if unknown:
            counts["unknown_agents"] += len(unknown)
            for aid in unknown:
                if aid not in self._warned_unknown:
                    self._warned_unknown.add(aid)
                    _log.warning("round seq %d: agent %d is not in the configuration; "
                                 "its blocks are dropped", round.seq, aid)
        n = len(ids)
        ranges = np.array(flat, dtype=np.float64).reshape(n, m)
        ranges *= M_PER_TICK
        quality = np.frombuffer(bytes(quals), dtype=np.uint8).reshape(n, m)
        ranges.flags.writeable = False
        return RoundRanges(
            seq=round.seq,
            hub_time_s=hub_s,
            agent_ids=tuple(ids),
            ranges_m=ranges,
            quality=quality,
            groups=tuple(groups),
            clocks={g: c.estimate() for g, c in clocks.items()},
            offset_steps_m=steps,
            unknown_agents=tuple(unknown),
            reboot=reboot,
            late=late,
        )

    def counters(self) -> dict[str, int]:
        """A copy of the counters, keys as in :data:`RANGE_COUNTER_KEYS`."""
        return dict(self._counts)

    def clock(self, group: str) -> ClockEstimate:
        """Current rate estimate of one clock group.

        Raises:
            KeyError: no such group in the configuration.
        """
        return self._clocks[group].estimate()


__all__ = [
    "ANCHOR_CLOCK",
    "MAX_STEP_GAP_S",
    "RANGE_COUNTER_KEYS",
    "AgentClock",
    "ClockEstimate",
    "ClockTrackerConfig",
    "GroupClock",
    "RangeConfig",
    "RangeConverter",
    "RoundRanges",
    "wrap40_signed",
]
