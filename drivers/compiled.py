"""The compiled hot path of the driver: bytes in, arrays of ranges out.

:class:`CompiledDriver` is :class:`~drivers.decoder.StreamDecoder` and
:class:`~drivers.ranges.RangeConverter` in one object whose work is done by the numba
kernels of :mod:`drivers.kernels`: one compiled call per chunk frames, checks, places
by seq and converts every round it completes, writing into arrays allocated once. No
Python object is made per round unless asked for (:meth:`FeedResult.round_ranges`).
Counters and error reasons are those of the two Python classes, under the same names
and with the same meaning; the property tests check both against them, frame by frame.

What it does not do that the Python decoder does: ``strict`` mode, ``on_error``
callbacks, :meth:`~drivers.decoder.StreamDecoder.drain` and the wire bytes of each
frame (``DecodedFrame.raw``); ``uwb-gateway decode`` keeps using the Python decoder for
those. Its window keeps at most four versions of one seq (see :mod:`drivers.kernels.decoder`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from drivers.decoder import COUNTER_KEYS, MAX_CANDIDATES, RateLimitedLog
from drivers.errors import (
    CobsError,
    CrcError,
    FieldError,
    FrameError,
    LengthError,
    OversizeError,
    RangeError,
    VersionError,
)
from drivers.kernels import layout as L
from drivers.kernels.decoder import feed as _feed_kernel
from drivers.kernels.parse import INFO_LEN
from drivers.kernels.ranges import (
    N_PARAMS,
    P_GAIN_MIN,
    P_GATE_PPM,
    P_LOCK_OBSERVATIONS,
    P_MAX_RATE_PPM,
    P_MAX_STEP_TICKS,
    P_MAX_TICKS,
    P_OUTLIER_FLOOR_TICKS,
    P_OUTLIER_MADS,
    P_RELOCK_AFTER,
)
from drivers.protocol import (
    M_PER_TICK,
    MAX_AGENTS,
    MAX_ANCHORS,
    MAX_ENCODED,
    MAX_FRAME,
    TICK_S,
    VERSION,
    Hello,
    HubStatus,
)
from drivers.ranges import (
    MAX_STEP_GAP_S,
    RANGE_COUNTER_KEYS,
    AgentClock,
    ClockEstimate,
    ClockTrackerConfig,
    RangeConfig,
    RoundRanges,
)

if TYPE_CHECKING:
    from drivers.interpreted import InterpretedDriver

_log = logging.getLogger("drivers.decoder")
_range_log = logging.getLogger("drivers.ranges")

#: Shortest wire encoding of a valid frame: 13 decoded bytes, a code byte, the 0x00.
_MIN_FRAME_WIRE = 15

_ERRORS: dict[int, type[FrameError]] = {
    L.C_COBS: CobsError, L.C_CRC: CrcError, L.C_LENGTH: LengthError,
    L.C_VERSION: VersionError, L.C_FIELD: FieldError, L.C_OVERSIZE: OversizeError,
}


#: The text of each kind of dropped frame (``ER_KIND``), worded as the Python parser's
#: errors; ``a``, ``b``, ``c`` are the values of its ``err`` row.
_MESSAGES: dict[int, str] = {
    L.K_COBS: "COBS code byte {a} at offset {b} runs past the end of the {c}-byte frame",
    L.K_SHORT: "frame of {a} bytes is shorter than header plus CRC (13)",
    L.K_LONG: "frame of {a} bytes exceeds the " f"{MAX_FRAME}-byte maximum",
    L.K_CRC: "CRC mismatch: frame says 0x{a:08x}, payload gives 0x{b:08x}",
    L.K_VERSION: "protocol version {a}, expected " f"{VERSION}",
    L.K_ROUND_HEAD: "RANGING_ROUND payload is {a} bytes, shorter than its 11-byte head",
    L.K_N_ANCHORS: "n_anchors {a} outside 1.." f"{MAX_ANCHORS}",
    L.K_N_AGENTS: "n_agents {a} outside 1.." f"{MAX_AGENTS}",
    L.K_ROUND_LEN: "RANGING_ROUND with {a} anchors and {b} agents must be {want} bytes, is {c}",
    L.K_AGENT_255: "agent_id 255 is outside 0..254",
    L.K_AGENT_TWICE: "agent_id {a} appears twice in one round",
    L.K_STATUS_LEN: "HUB_STATUS payload is {a} bytes, must be 18",
    L.K_HELLO_LEN: "HELLO payload is {a} bytes, must be 16",
    L.K_OVERSIZE: "run of more than " f"{MAX_ENCODED}" " non-zero bytes (at least {a}): junk, "
                  "dropped up to the next 0x00",
}


def _message(kind: int, a: int, b: int, c: int) -> str:
    """The text of a dropped frame's error (as the Python parser words it)."""
    return _MESSAGES[kind].format(a=a, b=b, c=c, want=11 + b * (7 + 6 * a))


@dataclass(frozen=True, slots=True)
class FeedResult:
    """What one :meth:`CompiledDriver.feed` returned: views of the driver's output
    arrays, valid until its next ``feed`` (copy what must outlive it).

    Attributes:
        frames: (n_frames, EV_COLS) int64, one row per valid frame in the order
            :meth:`StreamDecoder.feed <drivers.decoder.StreamDecoder.feed>` returns
            them; columns ``EV_*`` of :mod:`drivers.kernels.layout` (type, seq,
            hub_time ticks, lost_before, reboot, late, conflict, row of the round
            outputs or ``NOT_CONVERTED`` / ``REFUSED``, then the fields of a HUB_STATUS
            or HELLO).
        hub_time_s: (n_rounds,) continuous hub time of each converted round, s.
        n_rows: (n_rounds,) rows (configured agents in the frame) of each round.
        agent_ids: (n_rounds, K) radio id per row (first ``n_rows`` valid).
        ranges_m: (n_rounds, K, n_anchors) pseudo-ranges, metres, NaN = missing.
        quality: (n_rounds, K, n_anchors) quality bytes as received.
        rate_ppm: (n_rounds, n_groups) each group's rate estimate after the round.
        observations: (n_rounds, n_groups) observations behind each estimate.
        offset_steps_m: (n_rounds, n_groups) each group's offset step, m (NaN: none;
            :attr:`RoundRanges.offset_steps_m <drivers.ranges.RoundRanges.offset_steps_m>`).
        n_unknown, unknown: radio ids of each round the configuration does not know.
        errors: the frames dropped, as :class:`~drivers.errors.FrameError`, in order.
    """

    frames: NDArray[np.int64]
    hub_time_s: NDArray[np.float64]
    n_rows: NDArray[np.int64]
    agent_ids: NDArray[np.int64]
    ranges_m: NDArray[np.float64]
    quality: NDArray[np.uint8]
    rate_ppm: NDArray[np.float64]
    observations: NDArray[np.int64]
    offset_steps_m: NDArray[np.float64]
    n_unknown: NDArray[np.int64]
    unknown: NDArray[np.int64]
    errors: tuple[FrameError, ...]
    driver: CompiledDriver

    @property
    def n_rounds(self) -> int:
        """Rounds converted by this feed."""
        return int(self.hub_time_s.shape[0])

    def round_ranges(self, k: int) -> RoundRanges:
        """Frame row ``k`` (a converted round) as the :class:`RoundRanges` that
        :meth:`RangeConverter.convert <drivers.ranges.RangeConverter.convert>` returns
        (copies: it outlives the next feed).

        Raises:
            ValueError: frame ``k`` is not a converted round.
        """
        # plain Python values first: numpy scalar indexing costs more than the rest
        ev = self.frames[k].tolist()
        r = ev[L.EV_ROUND]
        if ev[L.EV_TYPE] != 1 or r < 0:
            raise ValueError(f"frame {k} of this feed is not a converted round")
        n = int(self.n_rows[r])
        ids = tuple(self.agent_ids[r, :n].tolist())
        d = self.driver
        ranges = self.ranges_m[r, :n].copy()
        quality = self.quality[r, :n].copy()
        # read-only as RangeConverter's (numba compiles a read-only array apart: a
        # writable one would make the solver compile at the first live round)
        ranges.flags.writeable = False
        quality.flags.writeable = False
        lock = d.tracker.lock_observations
        clocks = {g: ClockEstimate(rate, obs >= lock, obs) for g, rate, obs in
                  zip(d.groups, self.rate_ppm[r].tolist(), self.observations[r].tolist(),
                      strict=True)}
        group_of = d.group_of
        return RoundRanges(
            seq=ev[L.EV_SEQ], hub_time_s=float(self.hub_time_s[r]), agent_ids=ids,
            ranges_m=ranges, quality=quality, groups=tuple(group_of[i] for i in ids),
            clocks=clocks,
            offset_steps_m=dict(zip(d.groups, self.offset_steps_m[r].tolist(), strict=True)),
            unknown_agents=tuple(self.unknown[r, : self.n_unknown[r]].tolist()),
            reboot=bool(ev[L.EV_REBOOT]), late=bool(ev[L.EV_LATE]))

    def hub_status(self, k: int) -> HubStatus:
        """Frame row ``k`` (a HUB_STATUS) as the frame object.

        Raises:
            ValueError: frame ``k`` is not a HUB_STATUS.
        """
        ev = self.frames[k]
        if ev[L.EV_TYPE] != 2:
            raise ValueError(f"frame {k} of this feed is not a HUB_STATUS")
        f = L.EV_F0
        return HubStatus(int(ev[L.EV_SEQ]), int(ev[L.EV_HUB]), int(ev[f]), int(ev[f + 1]),
                         int(ev[f + 2]), int(ev[f + 3]))

    def hello(self, k: int) -> Hello:
        """Frame row ``k`` (a HELLO) as the frame object.

        Raises:
            ValueError: frame ``k`` is not a HELLO.
        """
        ev = self.frames[k]
        if ev[L.EV_TYPE] != 3:
            raise ValueError(f"frame {k} of this feed is not a HELLO")
        f = L.EV_F0
        return Hello(int(ev[L.EV_SEQ]), int(ev[L.EV_HUB]), int(ev[f]), int(ev[f + 1]),
                     int(ev[f + 2]))

    def range_error(self, k: int) -> RangeError:
        """The error of frame row ``k``, a round the configuration refused (its anchor
        count), worded as :meth:`RangeConverter.convert` raises it."""
        ev = self.frames[k]
        return RangeError(f"round seq {int(ev[L.EV_SEQ])} has {int(ev[L.EV_F0])} anchors, "
                          f"the configuration has {self.driver.config.n_anchors}")


class CompiledDriver:
    """Stream decoder and range converter on compiled kernels (see the module docstring).

    Args:
        config: anchors' and agents' delays and clock groups (as for ``RangeConverter``).
        tracker: tuning of the per-group rate trackers.
        max_abs_range_m: a pseudo-range of larger magnitude is NaN, ``implausible``.
        convert: False: decode only (``range_counters`` stay 0, no round outputs).
        skip_conflicts: True: a round returned as a seq conflict is not converted (what
            the gateway's reader does: that seq was solved already); it is still in
            ``frames`` with ``EV_ROUND = NOT_CONVERTED``.
        logger: where dropped frames are logged (DEBUG each, WARNING rate-limited).
        log_interval_s: at most one WARNING per reason per this many seconds.
    """

    def __init__(self, config: RangeConfig, *, tracker: ClockTrackerConfig | None = None,
                 max_abs_range_m: float = 100.0, convert: bool = True,
                 skip_conflicts: bool = False, logger: logging.Logger | None = None,
                 log_interval_s: float = 5.0) -> None:
        self.config = config
        self.tracker = tracker or ClockTrackerConfig()
        #: the configuration's clock groups (the columns of ``rate_ppm``) and each
        #: radio id's group, looked up once
        self.groups = config.groups
        self.group_of = {rid: c.group for rid, c in config.agents.items()}
        self._log = RateLimitedLog(logger or _log, log_interval_s)
        self._warned_unknown: set[int] = set()
        self._unknown_seen = 0  # the unknown_agents counter when last looked at
        m = config.n_anchors
        ids = list(config.agents)
        groups = config.groups
        n_agents = len(ids)
        self._k = max(1, min(MAX_AGENTS, n_agents))
        ist = np.zeros(L.IST_LEN, np.int64)
        ist[[L.LASTSEQ, L.LASTHUB, L.LASTRAW]] = -1
        ist[L.CONVERT] = int(convert)
        ist[L.SKIP_CONFLICTS] = int(skip_conflicts)
        self._ist = ist
        self._slen = np.zeros(L.N_ROWS, np.int64)
        self._dec = (ist, np.zeros((L.N_ROWS, MAX_ENCODED), np.uint8), self._slen,
                     np.zeros(L.RING, np.int64), np.zeros((MAX_CANDIDATES, 4), np.int64),
                     np.zeros(INFO_LEN, np.int64), np.zeros(257, np.int64),
                     np.zeros(L.N_STACK, np.int64))
        lut = np.full(256, -1, np.int64)
        for a, rid in enumerate(ids):
            lut[rid] = a
        agent_group = np.array([-1 if config.agents[r].group is None else
                                groups.index(config.agents[r].group) for r in ids]
                               or [-1], np.int64)
        agent_txd = np.array([config.agents[r].tx_delay_ticks for r in ids] or [0.0])
        t = self.tracker
        params = np.zeros(N_PARAMS)
        params[P_MAX_TICKS] = max_abs_range_m / M_PER_TICK
        params[P_GAIN_MIN] = t.gain_min
        params[P_MAX_RATE_PPM] = t.max_rate_ppm
        params[P_GATE_PPM] = t.gate_ppm
        params[P_RELOCK_AFTER] = t.relock_after
        params[P_LOCK_OBSERVATIONS] = t.lock_observations
        params[P_OUTLIER_MADS] = t.outlier_mads
        params[P_OUTLIER_FLOOR_TICKS] = t.outlier_floor_ticks
        params[P_MAX_STEP_TICKS] = MAX_STEP_GAP_S / TICK_S
        self._cfg = (lut, agent_group, agent_txd,
                     np.array(config.rx_delay_ticks, np.float64), params)
        a = agent_group.shape[0]
        g = len(groups)
        self._clk = (np.zeros(g), np.zeros((g, 3), np.int64), np.zeros(a, np.int64),
                     np.zeros(a, np.int64), np.zeros((a, m), np.int64),
                     np.zeros((g, 2), np.int64), np.zeros(g, np.int64))
        self._scr = (np.zeros((MAX_AGENTS, m), np.int64), np.zeros((MAX_AGENTS, 4), np.int64),
                     np.zeros((g, 3), np.int64), np.zeros(MAX_AGENTS * MAX_ANCHORS),
                     np.zeros(MAX_AGENTS * MAX_ANCHORS),
                     np.zeros(MAX_AGENTS * MAX_ANCHORS + 1), np.zeros(MAX_ANCHORS, np.int64))
        self._inbuf = np.zeros(0, np.uint8)
        self._capacity = -1
        self._res: tuple[NDArray[np.int64], NDArray[np.int64]] = (
            np.zeros((0, L.EV_COLS), np.int64), np.zeros((0, L.ER_COLS), np.int64))
        self._out: tuple[Any, ...] = ()
        self._grow(4096)

    def _grow(self, n: int) -> None:
        """Size the input copy and the outputs for chunks of up to ``n`` bytes."""
        cap = max(n, 4096)
        self._inbuf = np.zeros(cap, np.uint8)
        m = self.config.n_anchors
        g = len(self.config.groups)
        # a chunk completes at most one frame per 15 bytes, plus the buffered one and
        # those a confirmed jump releases; each error needs 2 bytes (a byte and a 0x00)
        n_ev = cap // _MIN_FRAME_WIRE + L.N_STACK + MAX_CANDIDATES + 2
        n_rounds = cap // (11 + 7 + 6 * m + 4 + 2) + L.N_STACK + MAX_CANDIDATES + 2
        self._res = (np.zeros((n_ev, L.EV_COLS), np.int64),
                     np.zeros((cap // 2 + 4, L.ER_COLS), np.int64))
        k = self._k
        self._out = (np.zeros(n_rounds), np.zeros(n_rounds, np.int64),
                     np.zeros((n_rounds, k), np.int64), np.zeros((n_rounds, k, m)),
                     np.zeros((n_rounds, k, m), np.uint8), np.zeros(n_rounds, np.int64),
                     np.zeros((n_rounds, MAX_AGENTS), np.int64), np.zeros((n_rounds, g)),
                     np.zeros((n_rounds, g), np.int64), np.zeros((n_rounds, g)))
        self._capacity = cap

    # --- public ----------------------------------------------------------------------
    def feed(self, chunk: bytes | bytearray | memoryview) -> FeedResult:
        """Consume ``chunk``: the valid frames it completes, the rounds among them
        converted, the invalid ones counted, logged and listed (nothing raised: a
        corrupt frame costs that frame only)."""
        n = len(chunk)
        if n > self._capacity:
            self._grow(n)
        buf = self._inbuf[:n]
        buf[:] = np.frombuffer(chunk, np.uint8)
        ist = self._ist
        ist[L.CNT] += n  # "bytes"
        _feed_kernel(buf, self._dec, self._res, self._cfg, self._clk, self._scr, self._out)
        ev_all, err_all = self._res
        n_err = int(ist[L.N_ERR])
        errors: tuple[FrameError, ...] = ()
        if n_err:
            errors = tuple(self._report(row) for row in err_all[:n_err].tolist())
        k = int(ist[L.N_ROUNDS])
        hub_s, n_rows, ids, rng, q, n_unk, unk, rate, obs, steps = self._out
        unknown = int(ist[L.R_UNKNOWN])
        if unknown != self._unknown_seen:  # rare: not looked for in every round
            self._unknown_seen = unknown
            self._warn_unknown(unk[:k], n_unk[:k], ev_all[: ist[L.N_EV]])
        return FeedResult(ev_all[: ist[L.N_EV]], hub_s[:k], n_rows[:k], ids[:k], rng[:k],
                          q[:k], rate[:k], obs[:k], steps[:k], n_unk[:k], unk[:k], errors,
                          self)

    def _report(self, row: list[int]) -> FrameError:
        err = _ERRORS[row[L.ER_COUNTER]](_message(*row[L.ER_KIND: L.ER_C + 1]))
        self._log(err.reason, f"dropped frame ({err.reason}): {err}")
        return err

    def _warn_unknown(self, unk: NDArray[np.int64], n_unk: NDArray[np.int64],
                      ev: NDArray[np.int64]) -> None:
        seq_of = {int(e[L.EV_ROUND]): int(e[L.EV_SEQ]) for e in ev if e[L.EV_ROUND] >= 0}
        for r in np.flatnonzero(n_unk).tolist():
            for aid in unk[r, : n_unk[r]].tolist():
                if aid not in self._warned_unknown:
                    self._warned_unknown.add(aid)
                    _range_log.warning("round seq %d: agent %d is not in the configuration; "
                                       "its blocks are dropped", seq_of.get(r, -1), aid)

    def counters(self) -> dict[str, int]:
        """The decoder's counters, keys and meaning as ``StreamDecoder.counters``."""
        v = self._ist[L.CNT: L.RCNT].tolist()
        return dict(zip(COUNTER_KEYS, v, strict=True))

    def range_counters(self) -> dict[str, int]:
        """The converter's counters, keys and meaning as ``RangeConverter.counters``."""
        v = self._ist[L.RCNT: L.IST_LEN].tolist()
        return dict(zip(RANGE_COUNTER_KEYS, v, strict=True))

    def clock(self, group: str) -> ClockEstimate:
        """Current rate estimate of one clock group.

        Raises:
            KeyError: no such group in the configuration.
        """
        groups = self.config.groups
        if group not in groups:
            raise KeyError(group)
        g = groups.index(group)
        rate, ints = self._clk[0], self._clk[1]
        n = int(ints[g, 0])
        return ClockEstimate(float(-rate[g] * 1e6), n >= self.tracker.lock_observations, n)

    @property
    def clocks(self) -> Mapping[str, ClockEstimate]:
        """Every group's current estimate."""
        return {g: self.clock(g) for g in self.config.groups}

    @property
    def hub_time_s(self) -> float | None:
        """Continuous hub time of the latest frame, seconds (None before the first)."""
        ist = self._ist
        return None if ist[L.LASTRAW] < 0 else int(ist[L.TOTAL]) * TICK_S

    def resync(self) -> None:
        """As ``StreamDecoder.resync``: drop the unfinished frame; the bytes up to the
        next 0x00 are decoded, and dropped uncounted if they are not a valid frame."""
        ist = self._ist
        ist[L.BUFLEN] = 0
        ist[L.DISCARD] = 0
        ist[L.PARTIAL] = 1

    def reset_seq(self) -> None:
        """As ``StreamDecoder.reset_seq``: the next frame counts no gap; held frames are
        dropped and counted in ``seq_outliers``."""
        ist = self._ist
        ist[L.C_OUTLIERS] += ist[L.NCAND]
        ist[L.NCAND] = 0
        ist[L.LASTSEQ] = -1
        ist[L.CONFIRMED] = 0
        ist[L.SEEN] = 0
        self._slen[L.ROW_HELLO] = 0

    def continue_from(self, old: InterpretedDriver) -> None:
        """Carry on the stream ``old`` decoded so far, as if this driver had decoded it
        (call between two chunks, before this driver's first ``feed``).

        Taken over: the counters of both stages, the unfinished frame, the seq window
        with the wire bytes it tells repeats by, the frames held for confirmation and
        the last HELLO (so nothing is lost, counted twice or solved twice across the
        hand-over), and the continuous time base. Not taken over: the clock groups' rate
        trackers, which relock within ``lock_observations`` rounds (until then a
        group's rounds carry the unlocked estimate, as after a start).
        """
        st = old.decoder.state()
        ist, slen = self._ist, self._slen
        store, ringn, cmeta = self._dec[1], self._dec[3], self._dec[4]
        ist[L.CNT: L.RCNT] = [st.counters[k] for k in COUNTER_KEYS]
        rc = old.range_counters()
        ist[L.RCNT: L.IST_LEN] = [rc[k] for k in RANGE_COUNTER_KEYS]

        def put(row: int, enc: bytes) -> None:
            store[row, : len(enc)] = np.frombuffer(enc, np.uint8)
            slen[row] = len(enc)

        n = len(st.unfinished)
        store[L.ROW_BUF, :n] = np.frombuffer(st.unfinished, np.uint8)
        ist[L.BUFLEN] = n
        ist[L.DISCARD] = st.discarding
        ist[L.PARTIAL] = st.partial_ok
        ist[L.LASTSEQ] = -1 if st.last_seq is None else st.last_seq
        ist[L.LASTHUB] = -1 if st.last_hub_ticks is None else st.last_hub_ticks
        ist[L.CONFIRMED] = st.confirmed
        ist[L.SEEN] = st.seen
        for c, (seq, ftype, hub, overruled, enc) in enumerate(st.held):
            put(L.ROW_CAND + c, enc)
            cmeta[c, [L.CM_SEQ, L.CM_TYPE, L.CM_HUB, L.CM_OVERRULED]] = seq, ftype, hub, overruled
        ist[L.NCAND] = len(st.held)
        for slot, versions in enumerate(st.ring):
            # the accepted frame and the newest others, as the kernel keeps them
            kept = versions[:1] + versions[1:][-(L.RING_VERSIONS - 1):]
            for v, enc in enumerate(kept):
                put(L.ROW_RING + slot * L.RING_VERSIONS + v, enc)
            ringn[slot] = len(kept)
        put(L.ROW_HELLO, st.last_hello)
        last_raw, total = old.converter.time_base()
        ist[L.LASTRAW] = -1 if last_raw is None else last_raw
        ist[L.TOTAL] = total

    @property
    def pending(self) -> int:
        """Valid frames with a far-off seq held until a later frame confirms them."""
        return int(self._ist[L.NCAND])

    @property
    def buffered(self) -> int:
        """Bytes of the unfinished frame currently held (≤ MAX_ENCODED)."""
        return int(self._ist[L.BUFLEN])


def warm_up() -> float:
    """Compile (first start) or load from numba's cache the driver's kernels, so the
    first chunk a reader feeds does not wait for the compiler (≈ 19 s of CPU with an
    empty cache, ≈ 0.6 s from it). One specialisation serves every configuration.

    Returns:
        the seconds it took.
    """
    import time

    from drivers.protocol import AgentBlock, RangingRound, encode_frame

    t0 = time.perf_counter()
    config = RangeConfig((0.0,), {1: AgentClock(), 2: AgentClock("g")})
    frame = RangingRound(0, 1000, 1, (AgentBlock(1, 1, 900, (1000,), (200,)),
                                      AgentBlock(2, 1, 5, (1001,), (200,))))
    CompiledDriver(config).feed(encode_frame(frame))
    return time.perf_counter() - t0
