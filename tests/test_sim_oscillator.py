"""Oscillator noise of the agent clock groups: white phase + random-walk frequency."""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_helpers import REPO, residuals, run_decoded, sim_command, sim_env

from drivers.protocol import C_M_PER_S, WRAP40
from sim_device.cli import build_parser, config_from_args
from sim_device.clocks import (
    TYPICAL_OSCILLATOR,
    ClockSettings,
    GroupClock,
    OscillatorNoise,
    OscillatorSettings,
)
from sim_device.errors import ConfigError
from sim_device.hub import SimConfig, SimulatedHub
from solver.body import PAPER_SIGMA_M


def overlapping_adev(x_s: np.ndarray, tau0_s: float, m: int) -> float:
    """Overlapping Allan deviation at τ = m·τ0 from phase samples x (s) every τ0 (s)."""
    d = x_s[2 * m:] - 2.0 * x_s[m:-m] + x_s[:-2 * m]
    return math.sqrt(float(np.mean(d**2)) / (2.0 * (m * tau0_s) ** 2))


@pytest.mark.parametrize("osc", [
    OscillatorSettings(white_phase_s=20e-12, freq_rw_adev_1s=1e-8),
    OscillatorSettings(white_phase_s=50e-12),
    OscillatorSettings(freq_rw_adev_1s=3e-9),
    TYPICAL_OSCILLATOR,
])
def test_allan_deviation_matches_the_settings(osc: OscillatorSettings) -> None:
    noise = OscillatorNoise(osc, np.random.default_rng(11))
    tau0, n = 0.01, 100_000  # 1000 s at 100 Hz
    x = np.array([noise.phase_s(k * tau0) for k in range(n)])
    for m, tol in ((1, 0.05), (10, 0.05), (100, 0.10), (1000, 0.25)):
        # tolerances: a few standard errors of the estimate (fewer independent
        # second differences at long τ)
        expect = osc.allan_deviation(m * tau0)
        assert overlapping_adev(x, tau0, m) == pytest.approx(expect, rel=tol), m * tau0


def test_the_hub_truth_carries_the_oscillator_wander() -> None:
    osc = OscillatorSettings(white_phase_s=30e-12, freq_rw_adev_1s=2e-8)
    hub = SimulatedHub(SimConfig(seed=12, motion="still", rate_hz=20.0,
                                 clocks=ClockSettings(oscillator=osc)))
    _, truths = hub.stream(4000)  # 200 s at 20 Hz
    offsets = np.array([t.clocks["elbow"]["offset_s"] for t in truths])
    assert np.abs(np.diff(offsets)).max() < 1e-3  # no wrap inside the run
    # the group offset at the frame: the smooth (random-walk) part only
    rw = OscillatorSettings(freq_rw_adev_1s=osc.freq_rw_adev_1s)
    for m, tol in ((1, 0.1), (10, 0.15), (100, 0.3)):
        assert overlapping_adev(offsets, 0.05, m) == pytest.approx(rw.allan_deviation(m * 0.05),
                                                                   rel=tol)
    # the clock term of each blink: random walk and white phase
    blink = np.array([t.range_offset_m[0] for t in truths]) / C_M_PER_S
    for m, tol in ((1, 0.1), (10, 0.15)):
        assert overlapping_adev(blink, 0.05, m) == pytest.approx(osc.allan_deviation(m * 0.05),
                                                                 rel=tol)
    # the reported rate follows the frequency's walk around the drawn rate
    rates = np.array([t.clocks["elbow"]["rate_ppm"] for t in truths])
    start = hub.group_clocks["elbow"].rate_ppm
    walk = (rates - start) * 1e-6
    assert 0 < np.abs(walk).max() < 10 * math.sqrt(3) * osc.freq_rw_adev_1s * math.sqrt(200)


def test_ideal_oscillators_draw_nothing_and_typical_ones_stay_benign() -> None:
    a, _ = SimulatedHub(SimConfig(seed=13)).stream(50)
    b, _ = SimulatedHub(SimConfig(seed=13, clocks=ClockSettings(
        oscillator=OscillatorSettings()))).stream(50)
    assert a == b
    # the gateway's converter keeps up with typical crystals: one group, two agents
    d = run_decoded(2000, seed=14, clock_case="group",
                    clocks=ClockSettings(oscillator=TYPICAL_OSCILLATOR))
    pooled, _ = residuals(d)
    assert pooled.std() < 1.05 * PAPER_SIGMA_M


@settings(max_examples=200, deadline=None)
@given(st.integers(0, WRAP40 - 1), st.floats(0.0, 0.999999), st.floats(-50.0, 50.0),
       st.integers(0, 10**13), st.floats(-1e4, 1e4))
def test_a_noisy_clock_still_blinks_on_an_integer_tick(offset: int, frac: float, ppm: float,
                                                       s: int, noise_ticks: float) -> None:
    clock = GroupClock("g", offset, frac, ppm)
    tx, delta = clock.blink(s, noise_ticks)
    # the (noisy) counter reads exactly tx at the true instant s + delta
    excess = frac + ppm * 1e-6 * s + noise_ticks + (1.0 + ppm * 1e-6) * delta
    assert (offset + s + round(excess)) % WRAP40 == tx
    assert abs(excess - round(excess)) < 1e-5
    assert abs(delta) <= 0.5 / (1.0 - 50e-6) + 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(1e-13, 1e-9), st.floats(1e-11, 1e-6), st.floats(1e-3, 1e3))
def test_allan_deviation_formula_has_the_two_slopes(white: float, rw: float,
                                                    tau: float) -> None:
    only_white = OscillatorSettings(white_phase_s=white)
    only_rw = OscillatorSettings(freq_rw_adev_1s=rw)
    # σ_y ∝ 1/τ for white phase, ∝ √τ for a random walk of frequency
    assert only_white.allan_deviation(2 * tau) == pytest.approx(
        only_white.allan_deviation(tau) / 2)
    assert only_rw.allan_deviation(4 * tau) == pytest.approx(2 * only_rw.allan_deviation(tau))
    assert only_rw.allan_deviation(1.0) == pytest.approx(rw)
    both = OscillatorSettings(white_phase_s=white, freq_rw_adev_1s=rw)
    assert both.allan_deviation(tau) ** 2 == pytest.approx(
        only_white.allan_deviation(tau) ** 2 + only_rw.allan_deviation(tau) ** 2)


def test_oscillator_noise_runs_forward_only() -> None:
    noise = OscillatorNoise(TYPICAL_OSCILLATOR, np.random.default_rng(0))
    noise.phase_s(1.0)
    with pytest.raises(ValueError, match=r"before 1\.0 s"):
        noise.phase_s(0.5)


def test_oscillator_settings_errors_name_the_option() -> None:
    with pytest.raises(ConfigError, match=r"clocks\.white_phase_s \(--phase-noise-s\): -1"):
        OscillatorSettings(white_phase_s=-1e-12)
    with pytest.raises(ConfigError, match=r"clocks\.freq_rw_adev_1s \(--freq-rw-adev\): inf"):
        OscillatorSettings(freq_rw_adev_1s=math.inf)


def test_cli_oscillator_preset_and_overrides() -> None:
    def osc(*argv: str) -> OscillatorSettings:
        args = build_parser().parse_args(["--link", "file:x", *argv])
        return config_from_args(args).clocks.oscillator

    assert osc() == OscillatorSettings() and not osc().enabled
    assert osc("--oscillator", "typical") == TYPICAL_OSCILLATOR
    assert osc("--oscillator", "typical", "--phase-noise-s", "0") == OscillatorSettings(
        white_phase_s=0.0, freq_rw_adev_1s=TYPICAL_OSCILLATOR.freq_rw_adev_1s)
    assert osc("--freq-rw-adev", "1e-8") == OscillatorSettings(freq_rw_adev_1s=1e-8)
    out = subprocess.run(sim_command("--link", "file:/dev/null", "--rounds", "1",
                                     "--phase-noise-s", "-5"),
                         env=sim_env(), cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2
    assert "clocks.white_phase_s (--phase-noise-s): -5.0 must be in 0..1e-6 s" in out.stderr


def test_truth_start_record_names_the_oscillator() -> None:
    rec = SimulatedHub(SimConfig(clocks=ClockSettings(oscillator=TYPICAL_OSCILLATOR))
                       ).start_record()
    assert rec["oscillator"] == {"white_phase_s": 2e-12, "freq_rw_adev_1s": 3e-9}
