"""Range conversion: wraps, clock groups straddling a wrap, drift, delays, missing, time base."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from drivers_helpers import HubModel, SimClock, paper_distances, random_distances
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.decoder import StreamDecoder
from drivers.errors import RangeError
from drivers.protocol import M_PER_TICK, TICK_S, WRAP40, AgentBlock, RangingRound, encode_frame
from drivers.ranges import (
    AgentClock,
    ClockTrackerConfig,
    RangeConfig,
    RangeConverter,
    RoundRanges,
    wrap40_signed,
)

#: Timestamps are integer ticks: tx and rx rounding cost up to one tick of range.
QUANT_M = 1.01 * M_PER_TICK


def _offsets(rr: RoundRanges, d: np.ndarray) -> np.ndarray:
    """Per-row mean of (range − true distance), m: the residual offset each row carries."""
    return np.nanmean(rr.ranges_m - d, axis=1)


def test_wrap40_signed() -> None:
    assert wrap40_signed(5) == 5
    assert wrap40_signed(WRAP40 - 3) == -3
    assert wrap40_signed(-3) == -3
    assert wrap40_signed(1 << 39) == -(1 << 39)
    assert wrap40_signed((1 << 39) - 1) == (1 << 39) - 1


def test_synchronised_agents_give_true_ranges_across_the_wrap_with_delays() -> None:
    d = paper_distances()
    hub = HubModel(d, [1, 2], [None, None], {}, rx_delay_ticks=[16400.5, 16410.0, 16395.0, 16420.0],
                   tx_delay_ticks=[16450.0, 16440.0], tau0_ticks=WRAP40 - 2e6)
    conv = RangeConverter(hub.config())
    for _ in range(5):  # the wrap falls between the agents' blinks in round 0
        rr = conv.convert(hub.round())
        assert np.all(np.abs(rr.ranges_m - d) < QUANT_M)
    assert rr.groups == (None, None) and rr.clocks == {}


def test_delays_that_are_not_configured_show_up_as_an_error() -> None:
    d = paper_distances()
    hub = HubModel(d, [1, 2], [None, None], {}, tx_delay_ticks=[100.0, 0.0])
    conv = RangeConverter(RangeConfig((0.0,) * 4, {1: AgentClock(), 2: AgentClock()}))
    rr = conv.convert(hub.round())
    np.testing.assert_allclose(rr.ranges_m[0] - d[0], 100 * M_PER_TICK, atol=QUANT_M)
    assert np.all(np.abs(rr.ranges_m[1] - d[1]) < QUANT_M)


def _straddling_hub(rate: float = 15e-6, spacing_s: float = 0.002, seed: int = 0) -> HubModel:
    """Two agents of one group whose rx − tx fall on both sides of the 40-bit wrap."""
    d = np.array([[0.30, 0.45, 0.60, 0.75], [0.55, 0.35, 0.80, 0.40], [0.5, 0.5, 0.5, 0.5]])
    tau0 = 3.0e11
    # choose the offset so that the first member's rx − tx is +1000 ticks in round 0;
    # the drift over the 2 ms to the next blink moves the second one below 0
    offset = -rate * tau0 - 1000.0 + d[0, 0] / M_PER_TICK
    return HubModel(d, [10, 11, 12], ["arm", "arm", None], {"arm": SimClock(offset, rate)},
                    blink_spacing_s=spacing_s, tau0_ticks=tau0, seed=seed)


def test_group_straddling_a_wrap_shares_one_offset_once_the_rate_is_tracked() -> None:
    hub = _straddling_hub()
    conv = RangeConverter(hub.config())
    first = hub.round()
    d10 = [(b.rx_times[0] - b.tx_time) % WRAP40 for b in first.agents[:2]]
    assert d10[0] < 5000 and d10[1] > WRAP40 - 5000  # really straddling
    rr = conv.convert(first)
    b = _offsets(rr, hub.distances_m)
    # unlocked: 15 ppm × 2 ms of drift separates the members by ~9 m
    assert abs((b[1] - b[0]) - (-15e-6 * 0.002 * 299_792_458)) < 0.05
    assert not rr.clocks["arm"].locked
    diffs = []
    for _ in range(60):
        rr = conv.convert(hub.round())
        b = _offsets(rr, hub.distances_m)
        diffs.append(b[1] - b[0])
        assert abs(b[0]) < 2.0  # residual offset: metres, not 10^9 m
        assert abs(b[2]) < QUANT_M  # the synchronised agent is unaffected
    assert rr.clocks["arm"].locked
    assert abs(rr.clocks["arm"].rate_ppm - 15.0) < 0.01
    assert max(abs(x) for x in diffs[3:]) < 2 * QUANT_M  # per round: quantisation only
    assert abs(float(np.mean(diffs[3:]))) < 0.001  # shared to the millimetre


def test_lone_agent_in_its_own_group_absorbs_its_drift() -> None:
    d = paper_distances()
    hub = HubModel(d, [1, 2], ["elbow", "wrist"], {"elbow": SimClock(5e11, 12e-6),
                                                   "wrist": SimClock(9e11, -18e-6)})
    conv = RangeConverter(hub.config())
    for _ in range(10):
        rr = conv.convert(hub.round())
        res = rr.ranges_m - d
        for row in res:  # within a row the offset is common: differences are true
            assert np.ptp(row) < 2 * QUANT_M
        assert np.all(np.abs(res) < 1.0)
    assert abs(conv.clock("elbow").rate_ppm - 12.0) < 0.01
    assert abs(conv.clock("wrist").rate_ppm + 18.0) < 0.01


@given(
    rate=st.floats(-20e-6, 20e-6),
    offset=st.floats(0, WRAP40 - 1),
    tau0=st.floats(0, WRAP40 - 1),
    spacing=st.floats(0.0005, 0.003),
    seed=st.integers(0, 1000),
)
@settings(max_examples=40, deadline=None)
def test_any_clock_gives_a_shared_bounded_offset(
    rate: float, offset: float, tau0: float, spacing: float, seed: int
) -> None:
    d = random_distances(4, 6, seed)
    hub = HubModel(d, [3, 4, 5, 6], ["g", "g", "g", None], {"g": SimClock(offset, rate)},
                   blink_spacing_s=spacing, tau0_ticks=tau0, period_s=0.0125, seed=seed)
    conv = RangeConverter(hub.config())
    for _ in range(6):
        rr = conv.convert(hub.round())
    b = _offsets(rr, d)
    assert np.all(np.abs(b[:3] - b[0]) < 2 * QUANT_M)
    assert abs(b[0]) < 2.0
    assert abs(b[3]) < QUANT_M
    assert abs(rr.clocks["g"].rate_ppm - rate * 1e6) < 0.02


#: The simulator's (and the paper's) range noise, m.
SIGMA_M = math.sqrt(0.1e-4)


@pytest.mark.parametrize(("rate", "seed"), [(19.9713e-6, 1), (-19.8377e-6, 2), (19.38e-6, 3)])
def test_one_group_of_16_shares_its_offset_to_a_small_fraction_of_sigma(
    rate: float, seed: int
) -> None:
    """The full body as one clock group: 16 blinks 1 ms apart, ±20 ppm, σ = 3.16 mm noise.

    A rate error e moves member j's residual offset by e·c·(τ_j − τ_ref): 15 ms from
    the first to the last blink. The median of integer-tick pair slopes was biased by
    about 0.0002 ppm here (0.4..0.5 mm = 0.12..0.16 σ); the robust mean is unbiased
    (measured < 1e-7 ppm, members shared to ≤ 0.02 σ). The rates are not commensurate
    with the 20 ms period: at exactly 20 ppm the agents' integer tx rounding would repeat
    every 25 rounds and leave each member a fixed ±0.02 tick (0.1 mm), a model artefact.
    """
    d = random_distances(16, 8, seed)
    hub = HubModel(d, list(range(1, 17)), ["body"] * 16,
                   {"body": SimClock(3.3e11 + seed * 1.7e10, rate)}, blink_spacing_s=1e-3,
                   period_s=0.02, tau0_ticks=2e11, noise_ticks=SIGMA_M / M_PER_TICK, seed=seed)
    conv = RangeConverter(hub.config())
    for _ in range(200):  # lock, and let the running mean settle
        conv.convert(hub.round())
    n = 2000
    dev = np.zeros(16)
    rate_err = 0.0
    for _ in range(n):
        rr = conv.convert(hub.round())
        b = _offsets(rr, d)
        dev += b - b.mean()
        rate_err += rr.clocks["body"].rate_ppm - rate * 1e6
    dev /= n  # per member, what is not shared, averaged over the rounds (noise ≈ 0.04 mm)
    assert abs(rate_err / n) < 5e-6  # ppm
    assert np.abs(dev).max() < 0.05 * SIGMA_M


def test_missing_and_invalid_tx_stay_missing() -> None:
    d = random_distances(3, 4, 1)
    hub = HubModel(d, [1, 2, 3], ["g", "g", None], {"g": SimClock(1e10, 5e-6)})
    conv = RangeConverter(hub.config())
    conv.convert(hub.round())
    # the group's first member is tx-invalid: the reference comes from the next one
    rr = conv.convert(hub.round(missing=[(1, 2), (2, 0)], tx_invalid=[0]))
    assert np.all(np.isnan(rr.ranges_m[0]))
    assert math.isnan(rr.ranges_m[1, 2]) and math.isnan(rr.ranges_m[2, 0])
    assert int(rr.valid.sum()) == 12 - 4 - 2
    assert rr.quality[1, 2] == 0 and rr.quality[0, 0] == 200  # quality as received
    good = ~np.isnan(rr.ranges_m[2])
    assert np.all(np.abs(rr.ranges_m[2][good] - d[2][good]) < QUANT_M)
    c = conv.counters()
    assert c["tx_invalid"] == 1 and c["missing"] == 2
    with pytest.raises(ValueError):
        rr.ranges_m[0, 0] = 1.0  # values are read-only


def test_agent_whose_clock_jumps_costs_only_its_own_ranges() -> None:
    d = random_distances(3, 4, 2)
    hub = HubModel(d, [1, 2, 3], ["g", "g", "g"], {"g": SimClock(4e11, 8e-6)})
    conv = RangeConverter(hub.config())
    for _ in range(5):
        conv.convert(hub.round())
    r = hub.round()
    a = r.agents[2]
    broken = AgentBlock(a.agent_id, a.flags, (a.tx_time + 10**9) % WRAP40, a.rx_times,
                        a.qualities)
    rr = conv.convert(RangingRound(r.seq, r.hub_time, r.n_anchors, (*r.agents[:2], broken)))
    assert np.all(np.isnan(rr.ranges_m[2]))
    b = np.mean(rr.ranges_m[:2] - d[:2], axis=1)
    assert abs(b[1] - b[0]) < 2 * QUANT_M
    assert conv.counters()["implausible"] == 4
    assert abs(conv.clock("g").rate_ppm - 8.0) < 0.01  # the tracker ignored the jump


def test_a_member_slope_within_the_rate_limit_but_far_from_the_others_is_dropped() -> None:
    # a corrupted tx_time off by 50,000 ticks: its pair slopes are ~78 ppm off, within
    # max_rate_ppm, so only the median-based outlier rejection can keep them out
    d = random_distances(3, 4, 6)
    hub = HubModel(d, [1, 2, 3], ["g", "g", "g"], {"g": SimClock(2e11, 7.3e-6)},
                   noise_ticks=0.7)
    conv = RangeConverter(hub.config())
    for k in range(12):
        r = hub.round()
        if k == 6:
            a = r.agents[2]
            bad = AgentBlock(a.agent_id, a.flags, (a.tx_time + 50_000) % WRAP40, a.rx_times,
                             a.qualities)
            r = RangingRound(r.seq, r.hub_time, r.n_anchors, (*r.agents[:2], bad))
        conv.convert(r)
        if k >= 1:  # a rate from the second round on
            assert abs(conv.clock("g").rate_ppm - 7.3) < 0.01, k
    assert conv.counters()["clock_rejects"] == 0


def test_reference_blink_whose_clock_jumped_does_not_cost_the_group() -> None:
    d = random_distances(3, 4, 4)
    hub = HubModel(d, [1, 2, 3], ["g", "g", "g"], {"g": SimClock(4e11, -11e-6)})
    conv = RangeConverter(hub.config())
    for _ in range(5):
        conv.convert(hub.round())
    r = hub.round()
    a = r.agents[0]  # the member that would be the group's reference
    broken = AgentBlock(a.agent_id, a.flags, (a.tx_time + 5 * 10**6) % WRAP40, a.rx_times,
                        a.qualities)
    rr = conv.convert(RangingRound(r.seq, r.hub_time, r.n_anchors, (broken, *r.agents[1:])))
    assert np.all(np.isnan(rr.ranges_m[0])) and not np.any(np.isnan(rr.ranges_m[1:]))
    b = np.mean(rr.ranges_m[1:] - d[1:], axis=1)
    assert abs(b[1] - b[0]) < 2 * QUANT_M and abs(b[0]) < 2.0
    assert conv.counters()["implausible"] == 4


def test_tracker_relocks_when_the_rate_really_changes() -> None:
    hub = _straddling_hub(rate=10e-6)
    conv = RangeConverter(hub.config(), tracker=ClockTrackerConfig(relock_after=4))
    for _ in range(10):
        conv.convert(hub.round())
    assert abs(conv.clock("arm").rate_ppm - 10.0) < 0.01
    hub.clocks["arm"].rate = 16e-6  # a big temperature step, say
    hub.clocks["arm"].offset_ticks -= 6e-6 * hub.tau(hub.n_round)  # clock is continuous
    for _ in range(20):
        conv.convert(hub.round())
    assert abs(conv.clock("arm").rate_ppm - 16.0) < 0.05
    assert conv.counters()["clock_relocks"] == 1


def test_hub_time_is_continuous_across_the_wrap() -> None:
    hub = HubModel(paper_distances(), [1, 2], [None, None], {}, tau0_ticks=WRAP40 - 0.05 / TICK_S,
                   period_s=0.01)
    conv = RangeConverter(hub.config())
    times = [conv.convert(hub.round()).hub_time_s for _ in range(12)]
    steps = np.diff(times)
    np.testing.assert_allclose(steps, 0.01, atol=2 * TICK_S)
    assert times[0] > 17.0  # the first frame's own hub time, then onwards past 17.2 s


def test_hub_time_never_goes_backwards_across_a_reboot() -> None:
    hub = HubModel(paper_distances(), [1, 2], ["elbow", "wrist"],
                   {"elbow": SimClock(1e9, 3e-6), "wrist": SimClock(2e9, -3e-6)},
                   tau0_ticks=5e11)
    stream = encode_frame(hub.hello(0)) + b"".join(encode_frame(hub.round()) for _ in range(5))
    hub.tau0_ticks = 1e6 - hub.n_round * hub.period_s / TICK_S  # hub restarted, clock ~0
    stream += encode_frame(hub.hello(0)) + b"".join(encode_frame(hub.round()) for _ in range(5))
    conv = RangeConverter(hub.config())
    out = [(df, conv.feed(df)) for df in StreamDecoder().feed(stream)]
    assert [df.reboot for df, _ in out].count(True) == 1
    times = [rr.hub_time_s for _, rr in out if rr is not None]
    assert len(times) == 10 and all(b > a for a, b in itertools.pairwise(times))
    np.testing.assert_allclose(np.diff(times[5:]), 0.01, atol=2 * TICK_S)
    assert conv.counters()["reboots"] == 1
    # after the reboot the ranges are right again from the first round on: rate kept
    rr = out[-5][1]
    assert rr is not None
    assert np.all(np.ptp(rr.ranges_m - hub.distances_m, axis=1) < 2 * QUANT_M)


def test_a_late_round_gets_its_own_earlier_time_and_leaves_the_time_base() -> None:
    hub = HubModel(random_distances(3, 4, 5), [1, 2, 3], ["g", "g", None],
                   {"g": SimClock(3e11, 9e-6)}, tau0_ticks=WRAP40 - 0.035 / TICK_S)
    rounds = [hub.round() for _ in range(10)]
    order = [0, 1, 2, 4, 3, 5, 6, 7, 8, 9]  # round 3 overtaken by 4, across the 40-bit wrap
    conv = RangeConverter(hub.config())
    out = [conv.feed(df) for df in StreamDecoder().feed(
        b"".join(encode_frame(rounds[k]) for k in order))]
    assert all(rr is not None for rr in out)
    got = {rr.seq: rr for rr in out if rr is not None}
    assert [got[k].late for k in range(10)] == [k == 3 for k in range(10)]
    times = [got[k].hub_time_s for k in range(10)]
    np.testing.assert_allclose(np.diff(times), 0.01, atol=2 * TICK_S)  # no 17.2 s jump
    for k in range(4, 10):  # late or not, the ranges are right
        b = _offsets(got[k], hub.distances_m)
        assert np.all(np.abs(b[:2] - b[0]) < 2 * QUANT_M) and abs(b[2]) < QUANT_M
    assert abs(conv.clock("g").rate_ppm - 9.0) < 0.01 and conv.counters()["clock_rejects"] == 0


def test_unknown_agents_are_reported_not_fatal() -> None:
    d = random_distances(3, 4, 3)
    hub = HubModel(d, [1, 2, 99], [None, None, None], {})
    cfg = RangeConfig((0.0,) * 4, {1: AgentClock(), 2: AgentClock()})
    conv = RangeConverter(cfg)
    rr = conv.convert(hub.round())
    assert rr.agent_ids == (1, 2) and rr.unknown_agents == (99,)
    assert rr.ranges_m.shape == (2, 4)
    assert conv.counters()["unknown_agents"] == 1
    np.testing.assert_array_equal(rr.row(2), rr.ranges_m[1])
    with pytest.raises(KeyError):
        rr.row(99)


def test_anchor_count_mismatch_is_a_clear_error() -> None:
    hub = HubModel(random_distances(1, 3), [1], [None], {})
    conv = RangeConverter(RangeConfig((0.0,) * 4, {1: AgentClock()}))
    with pytest.raises(RangeError, match="3 anchors, the configuration has 4"):
        conv.convert(hub.round())


def test_config_from_builtin_bodies() -> None:
    from solver.body import builtin_body

    paper = RangeConfig.from_body(builtin_body("paper_arm"))
    assert paper.n_anchors == 4
    assert paper.agents[1] == AgentClock("elbow") and paper.agents[2] == AgentClock("wrist")
    sync = RangeConfig.from_body(builtin_body("paper_arm").with_clock_case("synchronous"))
    assert all(c.group is None for c in sync.agents.values())
    full = RangeConfig.from_body(builtin_body("full_body"))
    assert full.n_anchors == 8 and len(full.agents) == 16 and len(full.groups) == 4


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="anchors"):
        RangeConfig((), {})
    with pytest.raises(ValueError, match="radio id"):
        RangeConfig((0.0,), {300: AgentClock()})
    with pytest.raises(ValueError, match="not finite"):
        RangeConfig((math.nan,), {})
    with pytest.raises(ValueError, match="not a body"):
        RangeConfig.from_body(object())


@st.composite
def garbage_rounds(draw: st.DrawFn) -> list[RangingRound]:
    """Rounds of 3 anchors with arbitrary timestamps, flags, qualities and agent ids."""
    out = []
    for seq in range(draw(st.integers(1, 6))):
        ids = draw(st.lists(st.integers(0, 9), min_size=1, max_size=5, unique=True))
        agents = tuple(
            AgentBlock(aid, draw(st.integers(0, 3)), draw(st.integers(0, WRAP40 - 1)),
                       tuple(draw(st.lists(st.integers(0, WRAP40 - 1), min_size=3,
                                           max_size=3))),
                       tuple(draw(st.lists(st.integers(0, 255), min_size=3, max_size=3))))
            for aid in ids
        )
        out.append(RangingRound(seq, draw(st.integers(0, WRAP40 - 1)), 3, agents))
    return out


@given(garbage_rounds())
@settings(max_examples=100, deadline=None)
def test_arbitrary_timestamps_never_break_the_converter(rounds: list[RangingRound]) -> None:
    cfg = RangeConfig((1.0, 2.0, 3.0), {0: AgentClock(), 1: AgentClock("a"), 2: AgentClock("a"),
                                        3: AgentClock("b"), 4: AgentClock(None, 5.0)})
    conv = RangeConverter(cfg)
    last_t = -math.inf
    for r in rounds:
        rr = conv.convert(r)
        known = [b for b in r.agents if b.agent_id in cfg.agents]
        assert rr.agent_ids == tuple(b.agent_id for b in known)
        assert rr.unknown_agents == tuple(b.agent_id for b in r.agents
                                          if b.agent_id not in cfg.agents)
        assert rr.ranges_m.shape == rr.quality.shape == (len(known), 3)
        for k, b in enumerate(known):
            for i in range(3):
                if b.qualities[i] == 0 or not b.flags & 1:
                    assert math.isnan(rr.ranges_m[k, i])
                elif not math.isnan(rr.ranges_m[k, i]):
                    assert abs(rr.ranges_m[k, i]) < 100.0
        assert rr.hub_time_s >= last_t
        last_t = rr.hub_time_s


def test_tracker_config_rejects_bad_outlier_settings() -> None:
    with pytest.raises(ValueError, match="outlier_mads"):
        ClockTrackerConfig(outlier_mads=0.0)
    with pytest.raises(ValueError, match="outlier_floor_ticks"):
        ClockTrackerConfig(outlier_floor_ticks=-1.0)


# --- offset steps: the link between the rounds' residual offsets ----------------------

@given(
    rate=st.floats(-20e-6, 20e-6),
    offset=st.floats(0, WRAP40 - 1),
    tau0=st.floats(0, WRAP40 - 1),
    seed=st.integers(0, 1000),
)
@settings(max_examples=30, deadline=None)
def test_offset_steps_carry_each_group_offset_from_round_to_round(
    rate: float, offset: float, tau0: float, seed: int
) -> None:
    """The residual offset jumps by centimetres from round to round (the reference blink
    loses anchors, so its median range changes; the body moves millimetres, as at
    1 m/s); the step predicts each jump to the timestamps' quantisation."""
    rng = np.random.default_rng(seed)
    d0 = random_distances(4, 6, seed)
    hub = HubModel(d0.copy(), [3, 4, 5, 6], ["g", "g", "g", None], {"g": SimClock(offset, rate)},
                   tau0_ticks=tau0, period_s=0.01, seed=seed)
    conv = RangeConverter(hub.config())
    prev: float | None = None
    checked = 0
    jumps = []
    for k in range(40):
        hub.distances_m = hub.distances_m + rng.uniform(-0.01, 0.01, d0.shape)
        missing = [(0, int(i)) for i in rng.choice(6, size=int(rng.integers(0, 3)), replace=False)]
        rr = conv.convert(hub.round(missing=missing))
        b = float(_offsets(rr, hub.distances_m)[0])
        step = rr.offset_steps_m["g"]
        assert set(rr.offset_steps_m) == {"g"}  # synchronised agents have no offset
        if k == 0:
            assert math.isnan(step)  # nothing to step from
        if prev is not None and math.isfinite(step):
            jumps.append(abs(b - prev))
            assert abs(b - prev - step) < 3 * QUANT_M
            checked += 1
        prev = b
    assert checked >= 35  # locked after lock_observations rounds, then every round
    assert max(jumps) > 5 * QUANT_M  # the offsets did jump: the steps carried them


def test_offset_steps_break_at_a_reboot_a_late_round_and_a_long_gap() -> None:
    hub = HubModel(random_distances(3, 4, 5), [1, 2, 3], ["g", "g", None],
                   {"g": SimClock(3e11, 9e-6)}, tau0_ticks=4e11)
    rounds = [hub.round() for _ in range(8)]
    conv = RangeConverter(hub.config())
    order = [0, 1, 2, 3, 5, 4, 6]  # round 4 overtaken by 5
    out = {rr.seq: rr for rr in (conv.feed(df) for df in StreamDecoder().feed(
        b"".join(encode_frame(rounds[k]) for k in order))) if rr is not None}
    steps = [out[k].offset_steps_m["g"] for k in range(7)]
    # the rate tracker locks at its third observation (the fourth round)
    assert [math.isfinite(s) for s in steps] == [False, False, False, True, False, True, True]
    assert out[4].late
    # a reboot: the clock's pairs and the reference are forgotten
    rr = conv.convert(rounds[7], reboot=True)
    assert math.isnan(rr.offset_steps_m["g"])
    # a gap longer than MAX_STEP_GAP_S
    hub.n_round += int(1.5 / hub.period_s)
    conv.convert(hub.round())
    rr = conv.convert(hub.round())
    assert math.isfinite(rr.offset_steps_m["g"])
    hub.n_round += int(1.5 / hub.period_s)
    assert math.isnan(conv.convert(hub.round()).offset_steps_m["g"])
