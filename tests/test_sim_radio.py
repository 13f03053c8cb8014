"""Clocks and radio: pseudo-ranges, read by the driver's converter, have the right errors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_helpers import decode_stream, raw_pseudo_ranges, residuals, run_decoded

from drivers.protocol import C_M_PER_S, M_PER_TICK, TICK_S, WRAP40, HubStatus, RangingRound
from sim_device.clocks import TICKS_PER_S, ClockSettings, GroupClock, HubClock, wrap_signed
from sim_device.errors import ConfigError
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.radio import QUANTISATION_VAR_M2, RadioConfig
from solver.body import PAPER_SIGMA_M, body_from_dict, builtin_body

Q_STD_M = M_PER_TICK / math.sqrt(12.0)


def _std_tolerance(n: int, sigma: float) -> float:
    # 5 standard errors of a sample std (≈ σ / sqrt(2n)); the draws are seeded
    return 5.0 * sigma / math.sqrt(2.0 * n)


# --- clocks --------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.integers(0, WRAP40 - 1), st.floats(0.0, 0.999999), st.floats(-50.0, 50.0),
       st.integers(0, 10**15))
def test_group_clock_blinks_on_an_integer_tick(offset: int, frac: float, ppm: float,
                                               s: int) -> None:
    clock = GroupClock("g", offset, frac, ppm)
    tx, delta = clock.blink(s)
    assert 0 <= tx < WRAP40
    assert abs(delta) <= 0.5 / (1.0 - 50e-6) + 1e-9
    # the clock reads exactly tx at the true instant s + delta
    # (integer part offset + s kept apart so the float keeps sub-tick precision)
    excess = frac + ppm * 1e-6 * s + (1.0 + ppm * 1e-6) * delta
    assert (offset + s + round(excess)) % WRAP40 == tx
    assert abs(excess - round(excess)) < 1e-5


def test_hub_clock_wraps_and_offsets_are_signed() -> None:
    hub = HubClock(start=WRAP40 - 100, boot_s=1000)
    assert hub.reading(1000) == WRAP40 - 100
    assert hub.reading(1100) == 0 and hub.unwrapped(1100) == WRAP40
    g = GroupClock("g", offset_ticks=50, offset_frac=0.25, rate_ppm=0.0)
    # group clock reads 50.25 + s, hub reads WRAP40 - 1100 + s: difference wraps to ~1150
    assert g.offset_from(hub, 5000) == pytest.approx(1150.25)
    assert wrap_signed(WRAP40 - 1) == -1.0 and wrap_signed(WRAP40 // 2) == -(WRAP40 // 2)


def test_counters_start_near_their_wrap() -> None:
    rng = np.random.default_rng(0)
    settings_ = ClockSettings()
    for _ in range(20):
        hub = settings_.draw_hub(rng, 0)
        before = (WRAP40 - hub.start) / TICKS_PER_S
        assert 0.5 <= before <= 5.0 + 1e-9
        g = settings_.draw_group("g", rng)
        assert 0.5 <= (WRAP40 - g.offset_ticks) / TICKS_PER_S <= 5.0 + 1e-9
        assert abs(g.rate_ppm) <= 20.0
    far = ClockSettings(start="random").draw_hub(rng, 0)
    assert 0 <= far.start < WRAP40


def test_clock_settings_reject_bad_values() -> None:
    with pytest.raises(ConfigError, match="drift_ppm"):
        ClockSettings(drift_ppm=-1.0)
    with pytest.raises(ConfigError, match="clock start"):
        ClockSettings(start="sometime")


def test_hub_time_wraps_within_seconds_and_the_driver_unwraps_it() -> None:
    d = run_decoded(600, seed=11)  # 6 s: every counter starts ≤ 5 s before its wrap
    raw = [f.frame.hub_time for f in d.frames]
    assert any(b < a for a, b in itertools.pairwise(raw)), "hub_time never wrapped"
    tx = [f.frame.agents[0].tx_time for f in d.frames if isinstance(f.frame, RangingRound)]
    assert any(b < a for a, b in itertools.pairwise(tx)), "agent clock never wrapped"
    t_conv = np.array([r.hub_time_s for r in d.ranges])
    t_true = np.array([t.t_s for t in d.truths])
    # the converter's continuous time runs exactly with the hub clock
    np.testing.assert_allclose(t_conv - t_conv[0], t_true - t_true[0], atol=1e-9)
    # before any reboot the truth's hub_time_s is the converter's time base itself
    np.testing.assert_allclose(t_conv, [t.hub_time_s for t in d.truths], atol=1e-9)
    np.testing.assert_allclose(np.array([t.hub_time_s for t in d.truths]) - t_true,
                               d.truths[0].hub_time_s - t_true[0], atol=1e-9)


# --- noise ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["synchronous", "group", "asynchronous"])
def test_total_range_error_has_the_bodys_sigma(case: str) -> None:
    d = run_decoded(1500, seed=21, clock_case=case, motion="random")
    res, _ = residuals(d)
    sigma = PAPER_SIGMA_M
    assert abs(res.mean()) < 5 * sigma / math.sqrt(res.size)
    assert abs(res.std() - sigma) < _std_tolerance(res.size, sigma), res.std()
    assert d.counters["crc_error"] == d.counters["cobs_error"] == 0


def test_without_compensation_rounding_adds_q_squared_over_12() -> None:
    d = run_decoded(1500, seed=22, clock_case="synchronous",
                    radio=RadioConfig(compensate_quantisation=False))
    res, _ = residuals(d)
    expect = math.sqrt(PAPER_SIGMA_M**2 + QUANTISATION_VAR_M2)
    assert abs(res.std() - expect) < _std_tolerance(res.size, expect)
    assert abs(res.std() - PAPER_SIGMA_M) > _std_tolerance(res.size, expect)
    assert d.hub.effective_sigma_m[0] == pytest.approx(expect)


def test_sigma_override_and_effective_sigma() -> None:
    d = run_decoded(800, seed=23, clock_case="synchronous", radio=RadioConfig(sigma_m=0.01))
    res, _ = residuals(d)
    assert abs(res.std() - 0.01) < _std_tolerance(res.size, 0.01)
    # below the rounding floor the total cannot reach σ: reported honestly
    tiny = RadioConfig(sigma_m=0.0005)
    eff = tiny.effective_sigma_m(np.array([PAPER_SIGMA_M]))
    assert eff[0] == pytest.approx(Q_STD_M)


def test_per_agent_sigma_from_the_body() -> None:
    data = builtin_body("paper_arm").to_dict()
    data["agents"][1]["range_sigma_m"] = 0.02
    body = body_from_dict(data)
    d = run_decoded(800, seed=24, body=body, clock_case="synchronous")
    err = np.array([r.ranges_m - t.distances_m for r, t in zip(d.ranges, d.truths, strict=True)])
    n = err[:, 0].size
    assert abs(err[:, 0].std() - PAPER_SIGMA_M) < _std_tolerance(n, PAPER_SIGMA_M)
    assert abs(err[:, 1].std() - 0.02) < _std_tolerance(n, 0.02)
    np.testing.assert_allclose(d.truths[0].sigma_m, [PAPER_SIGMA_M, 0.02])


def test_antenna_delays_are_in_the_timestamps_and_removed_by_the_config() -> None:
    data = builtin_body("paper_arm").to_dict()
    for i, a in enumerate(data["anchors"]):
        a["rx_delay_ticks"] = 16400.0 + 7 * i
    data["agents"][0]["tx_delay_ticks"] = 16420.5
    data["agents"][1]["tx_delay_ticks"] = 16390.0
    body = body_from_dict(data)
    d = run_decoded(500, seed=25, body=body, clock_case="synchronous")
    err = np.array([r.ranges_m - t.distances_m for r, t in zip(d.ranges, d.truths, strict=True)])
    assert abs(err.mean()) < 5 * PAPER_SIGMA_M / math.sqrt(err.size)
    # raw rx − tx carries the delays: about 2 × 16400 ticks ≈ 154 m
    raw = raw_pseudo_ranges(d.frames[1].frame)  # type: ignore[arg-type]
    assert raw.min() > 150.0


# --- clock groups and drift -----------------------------------------------------------

@pytest.mark.parametrize("drift", [0.0, 20.0])
def test_group_offsets_are_shared_after_the_converter_removes_drift(drift: float) -> None:
    d = run_decoded(800, seed=26, body="full_body", clock_case="group",
                    clocks=ClockSettings(drift_ppm=drift))
    res, dev = residuals(d, skip=20)
    dev_arr = np.array(dev)
    sigma = PAPER_SIGMA_M
    # one group of 16 agents blinking 0.59 ms apart: at 20 ppm the last agent's offset
    # is 0.2 µs ≈ 56 m away from the first's unless the converter refers it back
    assert abs(res.std() - sigma) < _std_tolerance(res.size, sigma), res.std()
    per_agent_bias = dev_arr.mean(axis=0)  # each agent's mean offset minus the group's
    # "Shared well below σ". Measured (seed 26): 0.017σ without drift and 0.018σ with
    # it, since the rate estimate is the robust mean of the pair slopes. The median of
    # integer-tick slopes it replaced was biased by up to half a tick per round period,
    # which times the 8.9 ms spread of the blinks gave ±0.13σ along the blink order: the
    # limit sits between the two, so that regression fails here.
    assert np.abs(per_agent_bias).max() < 0.06 * sigma, per_agent_bias
    if drift == 0.0:
        bound = 6 * sigma / math.sqrt(8 * dev_arr.shape[0])  # 8 anchors per agent per round
        assert np.abs(per_agent_bias).max() < bound, per_agent_bias


def test_truth_range_offsets_explain_the_raw_pseudo_ranges() -> None:
    hub = SimulatedHub(SimConfig(seed=27, body="full_body", motion="walk"))
    data, truths = hub.stream(60)
    d = decode_stream(data, hub, truths)
    for df, tr in zip([f for f in d.frames if isinstance(f.frame, RangingRound)], truths,
                      strict=True):
        raw = raw_pseudo_ranges(df.frame)  # type: ignore[arg-type]
        noise = raw - tr.distances_m - tr.range_offset_m[:, None]
        assert np.abs(noise).max() < 6 * PAPER_SIGMA_M
        for j, g in enumerate(tr.agent_groups):
            if g is None:
                assert tr.range_offset_m[j] == 0.0
                continue
            c = tr.clocks[g]
            # offset at the frame instant, moved back to the blink with the rate
            expect = -C_M_PER_S * (c["offset_s"] + c["rate_ppm"] * 1e-6 *
                                   (tr.blink_t_s[j] - tr.t_s))
            assert tr.range_offset_m[j] == pytest.approx(expect, abs=1e-3)


def test_converter_tracks_the_true_clock_rates() -> None:
    d = run_decoded(300, seed=28, body="full_body")
    last = d.ranges[-1]
    for name, est in last.clocks.items():
        true = d.hub.group_clocks[name].rate_ppm
        assert est.locked and est.rate_ppm == pytest.approx(true, abs=0.01)
    assert set(d.truths[-1].clocks) == set(d.hub.body.groups)


def test_synchronised_agents_carry_the_anchor_clock() -> None:
    d = run_decoded(30, seed=29, clock_case="synchronous")
    for df in d.frames:
        if isinstance(df.frame, RangingRound):
            for blk in df.frame.agents:
                # tx in the anchors' clock: a few ticks of flight before every rx
                assert all(0 < (rx - blk.tx_time) % WRAP40 < 1000 for rx in blk.rx_times)


def test_blinks_are_scheduled_one_after_another() -> None:
    hub = SimulatedHub(SimConfig(seed=30, body="full_body"))
    _, truths = hub.stream(3)
    gaps = np.diff(truths[0].blink_t_s)
    np.testing.assert_allclose(gaps, 0.8 * 0.01 / 16, rtol=1e-3)  # 16 agents fit 10 ms
    hub2 = SimulatedHub(SimConfig(seed=30, blink_spacing_s=2e-3))
    _, t2 = hub2.stream(2)
    assert np.diff(t2[0].blink_t_s)[0] == pytest.approx(2e-3, rel=1e-6)
    with pytest.raises(ConfigError, match="do not fit"):
        SimulatedHub(SimConfig(body="full_body", blink_spacing_s=1e-3))
    assert truths[0].t_s >= truths[0].blink_t_s.max()


# --- NLOS and misses -------------------------------------------------------------------

def test_nlos_adds_a_positive_bias_with_low_quality() -> None:
    d = run_decoded(800, seed=31, clock_case="synchronous",
                    radio=RadioConfig(nlos_prob=0.1, nlos_bias_m=(0.1, 0.3)))
    err = np.array([r.ranges_m - t.distances_m for r, t in zip(d.ranges, d.truths, strict=True)])
    q = np.array([r.quality for r in d.ranges])
    nlos = np.array([t.nlos for t in d.truths])
    assert 0.08 < nlos.mean() < 0.12
    assert err[nlos].min() > 0.1 - 6 * PAPER_SIGMA_M and err[nlos].max() < 0.3 + 6 * PAPER_SIGMA_M
    assert abs(err[~nlos].mean()) < 5 * PAPER_SIGMA_M / math.sqrt((~nlos).sum())
    assert q[nlos].max() <= 60 and q[~nlos].min() >= 200
    np.testing.assert_array_equal(q, np.array([t.quality for t in d.truths]))


def test_missed_receptions_have_quality_zero_and_count_as_lost_blinks() -> None:
    d = run_decoded(400, seed=32, radio=RadioConfig(miss_prob=0.05))
    missed = np.array([t.missed for t in d.truths])
    ranges = np.array([r.ranges_m for r in d.ranges])
    q = np.array([r.quality for r in d.ranges])
    assert 0.03 < missed.mean() < 0.07
    assert (q[missed] == 0).all() and np.isnan(ranges[missed]).all()
    assert np.isfinite(ranges[~missed]).all()
    statuses = [f.frame for f in d.frames if isinstance(f.frame, HubStatus)]
    assert len(statuses) == 3  # at 1, 2 and 3 s of the 4 s run
    for k, st_frame in enumerate(statuses, start=1):
        # a status counts the misses of every round made before it since boot
        lost = sum(int(t.missed.sum()) for t in d.truths if t.t_s < k * 1.0)
        assert st_frame.blinks_lost == lost


def test_radio_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="nlos_prob"):
        RadioConfig(nlos_prob=1.5)
    with pytest.raises(ConfigError, match="sigma_m"):
        RadioConfig(sigma_m=-1.0)
    with pytest.raises(ConfigError, match="nlos_bias_m"):
        RadioConfig(nlos_bias_m=(0.5, 0.1))


def test_tick_constants_agree() -> None:
    assert abs(TICK_S * TICKS_PER_S - 1.0) < 1e-15


def test_tx_jitter_adds_an_error_common_to_an_agents_ranges() -> None:
    jitter_s = 20e-12  # 20 ps ≈ 6 mm of range
    d = run_decoded(800, seed=33, clock_case="synchronous", radio=RadioConfig(jitter_s=jitter_s))
    err = np.array([r.ranges_m - t.distances_m for r, t in zip(d.ranges, d.truths, strict=True)])
    common = err.mean(axis=2)  # per round and agent: mean over the 4 anchors
    expect = math.sqrt((C_M_PER_S * jitter_s) ** 2 + PAPER_SIGMA_M**2 / 4)
    assert abs(common.std() - expect) < _std_tolerance(common.size, expect)
    within = (err - common[..., None]).std() * math.sqrt(4 / 3)
    assert abs(within - PAPER_SIGMA_M) < _std_tolerance(err.size, PAPER_SIGMA_M)


def test_dead_anchors_hear_nothing_and_are_reported_unhealthy() -> None:
    d = run_decoded(250, seed=34, radio=RadioConfig(dead_anchors=(2,)))
    ranges = np.array([r.ranges_m for r in d.ranges])
    assert np.isnan(ranges[:, :, 2]).all() and np.isfinite(ranges[:, :, [0, 1, 3]]).all()
    statuses = [f.frame for f in d.frames if isinstance(f.frame, HubStatus)]
    assert statuses and all(s.anchor_ok == 0b1011 for s in statuses)
    assert statuses[0].blinks_lost == 2 * 100  # the 100 rounds before 1 s × 2 agents
    with pytest.raises(ConfigError, match="anchor 7 does not exist"):
        SimulatedHub(SimConfig(radio=RadioConfig(dead_anchors=(7,))))
