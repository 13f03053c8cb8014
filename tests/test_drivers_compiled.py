"""The compiled driver (drivers.compiled, drivers.kernels) against the Python one, its
oracle: the same frames, flags, ranges (bit for bit), clock estimates, counters and
error reasons on random valid streams, on corrupted ones (bit flips, truncations,
garbage, oversize runs, repeats, reorders, rogue frames, reboots, resyncs) cut into
random chunks, for the paper's arm and a full body, synchronised agents and clock
groups, across the 40-bit wrap."""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from drivers_helpers import HubModel, SimClock, paper_distances, random_distances
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.compiled import CompiledDriver, FeedResult
from drivers.decoder import SEQ_MOD, DecodedFrame, StreamDecoder
from drivers.errors import FrameError, RangeError
from drivers.interpreted import InterpretedDriver, InterpretedFeed
from drivers.kernels import layout as L
from drivers.kernels.cobs import decode as cobs_kernel
from drivers.kernels.crc import crc32 as crc_kernel
from drivers.protocol import (
    MAX_ENCODED,
    WRAP40,
    AgentBlock,
    Frame,
    Hello,
    HubStatus,
    RangingRound,
    encode_frame,
    with_crc,
)
from drivers.ranges import AgentClock, RangeConfig, RangeConverter, RoundRanges

Record = tuple[Any, ...]


# --- the two drivers side by side --------------------------------------------------
def _ranges_record(rr: RoundRanges) -> Record:
    steps = sorted(rr.offset_steps_m.items())  # as bytes: NaN == NaN
    return (rr.seq, rr.hub_time_s, rr.agent_ids, rr.ranges_m.tobytes(), rr.quality.tobytes(),
            rr.groups, tuple(sorted(rr.clocks.items())), tuple(g for g, _ in steps),
            np.array([v for _, v in steps]).tobytes(), rr.unknown_agents, rr.reboot, rr.late)


class Oracle:
    """StreamDecoder + RangeConverter driven as the gateway's reader drives them."""

    def __init__(self, config: RangeConfig, skip_conflicts: bool) -> None:
        self.dec = StreamDecoder()
        self.conv = RangeConverter(config)
        self.skip_conflicts = skip_conflicts
        self.errors: list[str] = []
        self.dec._on_error = lambda err, _b: self.errors.append(err.reason)

    def feed(self, chunk: bytes) -> list[Record]:
        out: list[Record] = []
        for d in self.dec.feed(chunk):
            out.append(self._record(d))
        return out

    def _record(self, d: DecodedFrame) -> Record:
        f = d.frame
        head = (int(f.type), f.seq, f.hub_time, d.lost_before, d.reboot, d.late, d.conflict)
        if isinstance(f, RangingRound):
            if d.conflict and self.skip_conflicts:
                return (*head, "not converted")
            try:
                return (*head, _ranges_record(self.conv.convert(f, d.reboot, late=d.late)))
            except RangeError as exc:
                return (*head, "refused", str(exc))
        self.conv.feed(d)
        return (*head, f)


def _compiled_records(res: FeedResult | InterpretedFeed) -> list[Record]:
    out: list[Record] = []
    for k, ev in enumerate(res.frames.tolist()):
        head = (ev[L.EV_TYPE], ev[L.EV_SEQ], ev[L.EV_HUB], ev[L.EV_LOST], bool(ev[L.EV_REBOOT]),
                bool(ev[L.EV_LATE]), bool(ev[L.EV_CONFLICT]))
        if ev[L.EV_TYPE] == 1:
            if ev[L.EV_ROUND] == L.NOT_CONVERTED:
                out.append((*head, "not converted"))
            elif ev[L.EV_ROUND] == L.REFUSED:
                out.append((*head, "refused", str(res.range_error(k))))
            else:
                out.append((*head, _ranges_record(res.round_ranges(k))))
        elif ev[L.EV_TYPE] == 2:
            out.append((*head, res.hub_status(k)))
        else:
            out.append((*head, res.hello(k)))
    return out


def run_both(config: RangeConfig, stream: bytes, cuts: Sequence[int] = (),
             resync_at: Sequence[int] = (), reset_at: Sequence[int] = (),
             skip_conflicts: bool = True) -> tuple[list[Record], CompiledDriver]:
    """Feed the three drivers (the oracle, the compiled one and the interpreted one) the
    same chunks; assert they agree after every chunk."""
    oracle = Oracle(config, skip_conflicts)
    fast = CompiledDriver(config, skip_conflicts=skip_conflicts)
    slow = InterpretedDriver(config, skip_conflicts=skip_conflicts)
    points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    got: list[Record] = []
    for k, (a, b) in enumerate(itertools.pairwise(points)):
        if k in resync_at:
            oracle.dec.resync()
            fast.resync()
            slow.resync()
        if k in reset_at:
            oracle.dec.reset_seq()
            fast.reset_seq()
            slow.reset_seq()
        want = oracle.feed(stream[a:b])
        res = fast.feed(stream[a:b])
        have = _compiled_records(res)
        assert have == want
        assert _compiled_records(slow.feed(stream[a:b])) == want
        reasons = [e.reason for e in res.errors]
        assert reasons == oracle.errors
        oracle.errors.clear()
        assert all(isinstance(e, FrameError) and str(e) for e in res.errors)
        got += have
    assert fast.counters() == oracle.dec.counters() == slow.counters()
    assert fast.range_counters() == oracle.conv.counters() == slow.range_counters()
    assert slow.hub_time_s == oracle.conv.hub_time_s and slow.buffered == fast.buffered
    assert fast.pending == oracle.dec.pending
    assert fast.buffered == oracle.dec.buffered
    assert fast.hub_time_s == oracle.conv.hub_time_s
    for g in config.groups:
        assert fast.clock(g) == oracle.conv.clock(g)
    return got, fast


# --- hubs: the paper's arm and a full body ----------------------------------------
def paper_hub(seed: int, tau0: float) -> HubModel:
    """4 anchors, elbow synchronised, wrist on its own clock."""
    return HubModel(paper_distances(), [1, 2], [None, "wrist"],
                    {"wrist": SimClock(3.1e11, 15e-6)}, period_s=0.01,
                    blink_spacing_s=0.002, tau0_ticks=tau0, noise_ticks=0.7, seed=seed)


def full_hub(seed: int, tau0: float, one_group: bool = False) -> HubModel:
    """8 anchors × 16 agents: 4 synchronised, 4 groups of 3 (or all 16 in one group)."""
    groups: list[str | None] = [None] * 4
    for g in ("left_arm", "right_arm", "left_leg", "right_leg"):
        groups += [g] * 3
    clocks = {g: SimClock(1e11 * (k + 1), (k - 2) * 7e-6) for k, g in
              enumerate(("left_arm", "right_arm", "left_leg", "right_leg"))}
    if one_group:
        groups = ["body"] * 16
        clocks = {"body": SimClock(5e11, 11e-6)}
    return HubModel(random_distances(16, 8, seed), list(range(1, 17)), groups, clocks,
                    period_s=0.02, blink_spacing_s=0.001, tau0_ticks=tau0, noise_ticks=0.7,
                    seed=seed)


#: anchors' clock at the first round: far from a wrap, or just before one
_TAU0 = st.sampled_from([1e9, WRAP40 - 3e9, WRAP40 - 2e8])


def _rogue(rng: random.Random, hub: HubModel) -> bytes:
    """A frame with a valid CRC that is not the hub's: any seq, random contents."""
    seq = rng.randrange(SEQ_MOD) if rng.random() < 0.5 else (hub.seq + rng.randint(-40, 40)) \
        % SEQ_MOD
    if rng.random() < 0.5:
        return encode_frame(HubStatus(seq, rng.randrange(WRAP40), 4, 1, 2, 3))
    r = hub.round()
    return encode_frame(RangingRound(seq, r.hub_time, r.n_anchors, r.agents))


def damaged_stream(hub: HubModel, n: int, seed: int, faults: float) -> bytes:
    """``n`` rounds of ``hub`` with statuses and HELLOs, each wire frame hit by a fault
    with probability ``faults``: lost, repeated, overtaken by the next, bit flips,
    truncated, garbage after it, an oversize run, a keep-alive, a rogue frame, a hub
    reboot (a HELLO with a fresh seq), missing receptions, an invalid tx flag."""
    rng = random.Random(seed)
    hub.seq = rng.randrange(SEQ_MOD)  # the 16-bit seq wraps in some runs
    wire: list[bytes] = [encode_frame(hub.hello())]
    for k in range(n):
        n_ag, n_an = hub.distances_m.shape
        missing = [(rng.randrange(n_ag), rng.randrange(n_an))
                   for _ in range(rng.choice([0, 0, 0, 1, 3]))]
        invalid = [rng.randrange(n_ag)] if rng.random() < 0.05 else []
        wire.append(encode_frame(hub.round(missing, invalid)))
        if k % 17 == 16:
            wire.append(encode_frame(hub.status()))
        if k % 53 == 52:
            wire.append(encode_frame(hub.hello()))
        if rng.random() >= faults:
            continue
        kind = rng.choice(["lose", "repeat", "swap", "flip", "truncate", "garbage",
                           "oversize", "keepalive", "rogue", "reboot", "lose_many",
                           "repeat_old"])
        last = wire[-1]
        if kind == "lose":
            wire.pop()
        elif kind == "lose_many":
            for _ in range(rng.randint(30, 40)):
                hub.round()
        elif kind == "repeat":
            wire.append(last)
        elif kind == "repeat_old" and len(wire) > 5:
            wire.append(wire[-rng.randint(2, 5)])
        elif kind == "swap" and len(wire) > 2:
            wire[-1], wire[-2] = wire[-2], wire[-1]
        elif kind == "flip":
            w = bytearray(last)
            for _ in range(rng.randint(1, 3)):
                w[rng.randrange(len(w) - 1)] ^= 1 << rng.randrange(8)
            wire[-1] = bytes(w)
        elif kind == "truncate":
            wire[-1] = last[: rng.randrange(1, len(last))] + b"\x00"
        elif kind == "garbage":
            wire.append(bytes(rng.randrange(256) for _ in range(rng.randint(1, 60))))
        elif kind == "oversize":
            wire.append(b"\x77" * rng.randint(MAX_ENCODED - 5, MAX_ENCODED + 50) + b"\x00")
        elif kind == "keepalive":
            wire.append(b"\x00" * rng.randint(1, 3))
        elif kind == "rogue":
            wire.append(_rogue(rng, hub))
        elif kind == "reboot":
            hub.seq = rng.randrange(SEQ_MOD)
            hub.tau0_ticks = rng.uniform(1e8, 1e10) - hub.n_round * hub.period_s / 1.5650e-11
            wire.append(encode_frame(hub.hello()))
    return b"".join(wire)


@st.composite
def cases(draw: st.DrawFn, full: bool) -> tuple[HubModel, bytes, list[int], list[int], list[int]]:
    seed = draw(st.integers(0, 2**31))
    tau0 = draw(_TAU0)
    hub = full_hub(seed, tau0, draw(st.booleans())) if full else paper_hub(seed, tau0)
    n = draw(st.integers(1, 40 if full else 120))
    stream = damaged_stream(hub, n, seed, draw(st.sampled_from([0.0, 0.05, 0.3])))
    n_cuts = draw(st.integers(0, 12))
    cuts = [draw(st.integers(0, len(stream))) for _ in range(n_cuts)]
    resync = draw(st.lists(st.integers(0, 12), max_size=2))
    reset = draw(st.lists(st.integers(1, 12), max_size=1))
    return hub, stream, cuts, resync, reset


_SETTINGS = settings(max_examples=60, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@given(cases(full=False), st.booleans())
@_SETTINGS
def test_paper_arm_streams_decode_and_convert_as_the_python_driver(
        case: tuple[HubModel, bytes, list[int], list[int], list[int]], skip: bool) -> None:
    hub, stream, cuts, resync, reset = case
    run_both(hub.config(), stream, cuts, resync, reset, skip_conflicts=skip)


def _same_round_apart_from_clocks(have: Record, want: Record, grouped: set[int]) -> bool:
    """Two ``_ranges_record`` rounds alike in everything but what the clock groups'
    rate trackers decide: the ranges of agents in a clock group, the clocks, the steps."""
    seq, t, ids, rng, q, groups, _clocks, _sg, _steps, unknown, reboot, late = have
    w = want
    if (seq, t, ids, q, groups, unknown, reboot, late) != (w[0], w[1], w[2], w[4], w[5],
                                                           w[9], w[10], w[11]):
        return False
    m = len(rng) // 8 // max(1, len(ids))
    a = np.frombuffer(rng, np.float64).reshape(len(ids), m)
    b = np.frombuffer(w[3], np.float64).reshape(len(ids), m)
    keep = [k for k, rid in enumerate(ids) if rid not in grouped]
    return a[keep].tobytes() == b[keep].tobytes()


@given(cases(full=False), st.integers(0, 12), st.booleans())
@_SETTINGS
def test_a_compiled_driver_continues_the_interpreted_ones_stream(
        case: tuple[HubModel, bytes, list[int], list[int], list[int]], swap: int,
        skip: bool) -> None:
    """The daemon's hand-over (docs/daemon.md, "First start"): the interpreted driver
    decodes the first chunks, a compiled one ``continue_from`` it for the rest. Every
    frame, counter and the time base are as one driver's over the whole stream; only
    what the clock groups' rate trackers relearn may differ (grouped agents' ranges and
    the clock counters)."""
    hub, stream, cuts, _resync, _reset = case
    config = hub.config()
    grouped = {rid for rid, c in config.agents.items() if c.group is not None}
    oracle = Oracle(config, skip)
    driver: InterpretedDriver | CompiledDriver = InterpretedDriver(config, skip_conflicts=skip)
    points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    for k, (a, b) in enumerate(itertools.pairwise(points)):
        if k == swap:
            assert isinstance(driver, InterpretedDriver)
            fast = CompiledDriver(config, skip_conflicts=skip)
            fast.continue_from(driver)
            driver = fast
        want = oracle.feed(stream[a:b])
        have = _compiled_records(driver.feed(stream[a:b]))
        assert len(have) == len(want)
        for h, w in zip(have, want, strict=True):
            assert h[:7] == w[:7]
            if isinstance(w[7], tuple):
                assert _same_round_apart_from_clocks(h[7], w[7], grouped), (h, w)
            else:
                assert h == w
    assert driver.counters() == oracle.dec.counters()
    clocks = {"clock_rejects", "clock_relocks"}
    assert ({k: v for k, v in driver.range_counters().items() if k not in clocks}
            == {k: v for k, v in oracle.conv.counters().items() if k not in clocks})
    assert driver.hub_time_s == oracle.conv.hub_time_s
    assert driver.buffered == oracle.dec.buffered


@given(cases(full=True))
@_SETTINGS
def test_full_body_streams_decode_and_convert_as_the_python_driver(
        case: tuple[HubModel, bytes, list[int], list[int], list[int]]) -> None:
    hub, stream, cuts, resync, reset = case
    run_both(hub.config(), stream, cuts, resync, reset)


def test_a_clean_stream_gives_every_round_with_locked_clocks() -> None:
    """Not vacuous: the oracle comparison above sees rounds, locked groups and wraps."""
    hub = full_hub(3, WRAP40 - 2e8)
    stream = damaged_stream(hub, 300, 3, 0.0)
    got, fast = run_both(hub.config(), stream, [4096 * k for k in range(1, 80)])
    rounds = [r for r in got if r[0] == 1]
    assert len(rounds) == 300 and all(isinstance(r[7], tuple) for r in rounds)
    assert all(fast.clock(g).locked for g in hub.config().groups)
    assert rounds[-1][7][1] > rounds[0][7][1] + 5.0  # hub time continued across the wrap


# --- configurations the hub does not match -----------------------------------------
u40 = st.integers(0, WRAP40 - 1)


@st.composite
def arbitrary_frames(draw: st.DrawFn) -> list[Frame]:
    """Frames with arbitrary timestamps, flags, qualities, agent ids and anchor counts."""
    out: list[Frame] = []
    seq = draw(st.integers(0, SEQ_MOD - 1))
    for _ in range(draw(st.integers(1, 12))):
        seq = (seq + draw(st.sampled_from([1, 1, 1, 0, 2, 40, -3]))) % SEQ_MOD
        kind = draw(st.sampled_from(["round"] * 6 + ["status", "hello"]))
        if kind == "status":
            out.append(HubStatus(seq, draw(u40), 3, 7, 0, -5))
            continue
        if kind == "hello":
            out.append(Hello(seq, draw(u40), 1, 2, 3))
            continue
        n_an = draw(st.sampled_from([3, 3, 3, 2]))
        ids = draw(st.lists(st.integers(0, 9), min_size=1, max_size=5, unique=True))
        agents = tuple(
            AgentBlock(aid, draw(st.integers(0, 3)), draw(u40),
                       tuple(draw(st.lists(u40, min_size=n_an, max_size=n_an))),
                       tuple(draw(st.lists(st.sampled_from([0, 1, 200]), min_size=n_an,
                                           max_size=n_an))))
            for aid in ids)
        out.append(RangingRound(seq, draw(u40), n_an, agents))
    return out


@given(arbitrary_frames(), st.integers(1, 200))
@settings(max_examples=150, deadline=None)
def test_arbitrary_rounds_unknown_agents_and_wrong_anchor_counts_as_the_python_driver(
        frames: list[Frame], chunk: int) -> None:
    cfg = RangeConfig((1.0, 2.0, 3.0), {0: AgentClock(), 1: AgentClock("a"), 2: AgentClock("a"),
                                        3: AgentClock("b"), 4: AgentClock(None, 5.0)})
    stream = b"".join(encode_frame(f) for f in frames)
    run_both(cfg, stream, list(range(chunk, len(stream), chunk)), skip_conflicts=False)


def test_wrong_anchor_count_is_refused_with_the_converters_error() -> None:
    hub = paper_hub(0, 1e9)
    cfg = RangeConfig((0.0, 0.0, 0.0), {1: AgentClock(), 2: AgentClock("wrist")})
    res = CompiledDriver(cfg).feed(encode_frame(hub.round()))
    assert res.frames[0, L.EV_ROUND] == L.REFUSED and res.n_rounds == 0
    assert str(res.range_error(0)) == "round seq 0 has 4 anchors, the configuration has 3"
    with pytest.raises(ValueError, match="not a converted round"):
        res.round_ranges(0)


# --- every kind of damage in the spec vectors --------------------------------------
def test_every_error_reason_is_counted_and_worded_as_the_python_decoder(
        caplog: pytest.LogCaptureFixture) -> None:
    good = with_crc(bytes([1, 2, 5, 0]) + bytes(5) + bytes([4, 15, 0, 0, 0, 0, 0, 0, 0]))
    from drivers import cobs

    frames = [
        b"\x05\x01\x00",  # COBS code past the end
        cobs.encode(b"\x01\x02") + b"\x00",  # too short
        cobs.encode(good[:-1] + bytes([good[-1] ^ 1])) + b"\x00",  # CRC
        cobs.encode(with_crc(bytes([2]) + good[1:-4])) + b"\x00",  # version
        cobs.encode(with_crc(good[:-4] + b"\x00")) + b"\x00",  # HUB_STATUS length
        # a HELLO with 0 anchors
        cobs.encode(with_crc(bytes([1, 3, 0, 0]) + bytes(5) + bytes(7))) + b"\x00",
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([0, 1]))) + b"\x00",
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([1, 33]))) + b"\x00",
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([1, 1]) + bytes(12)))
        + b"\x00",  # round length
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([1, 1, 255]) + bytes(12)))
        + b"\x00",
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([1, 2, 7]) + bytes(12)
                             + bytes([7]) + bytes(12))) + b"\x00",
        cobs.encode(with_crc(bytes([1, 1, 0, 0]) + bytes(5) + bytes([1]))) + b"\x00",
        b"\x33" * (MAX_ENCODED + 10) + b"\x00",
        cobs.encode(good) + b"\x00",
    ]
    stream = b"".join(frames)
    dec = StreamDecoder()
    want: list[str] = []
    dec._on_error = lambda err, _b: want.append(f"{err.reason}: {err}")
    dec.feed(stream)
    res = CompiledDriver(RangeConfig((0.0,), {})).feed(stream)
    assert [f"{e.reason}: {e}" for e in res.errors] == want
    assert len({w.split(":")[0] for w in want}) == 6  # every reason, each worded
    assert res.frames.shape[0] == 1 and res.hub_status(0) == HubStatus(5, 0, 4, 15, 0, 0)


# --- the kernels one by one ---------------------------------------------------------
@given(st.binary(min_size=1, max_size=600))
@settings(max_examples=200, deadline=None)
def test_cobs_kernel_decodes_as_the_python_cobs(data: bytes) -> None:
    from drivers import cobs

    enc = np.frombuffer(cobs.encode(data), np.uint8).copy()
    out = np.zeros(len(enc) + 1, np.uint8)
    n = cobs_kernel(enc, len(enc), out)
    assert out[:n].tobytes() == data
    # cut short: the Python decoder raises exactly when the kernel refuses
    for cut in {1, len(enc) // 2, len(enc) - 1} - {0}:
        try:
            want: bytes | None = cobs.decode(enc[:cut].tobytes())
        except FrameError:
            want = None
        k = cobs_kernel(enc, cut, out)
        assert (None if k < 0 else out[:k].tobytes()) == want


@given(st.binary(max_size=300))
@settings(max_examples=200, deadline=None)
def test_crc_kernel_is_zlibs_crc32(data: bytes) -> None:
    import zlib

    assert crc_kernel(np.frombuffer(data, np.uint8).copy(), len(data)) == zlib.crc32(data)


def test_fsum_kernel_rounds_exactly_as_math_fsum() -> None:
    from drivers.kernels.ranges import fsum

    rng = np.random.default_rng(1)
    for _ in range(200):
        v = rng.normal(0, 1, rng.integers(1, 40)) * 10.0 ** rng.integers(-8, 8, 1)
        v[rng.integers(0, len(v))] = 1e16
        assert fsum(v, len(v), np.zeros(len(v) + 1)) == math.fsum(v)
