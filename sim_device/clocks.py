"""Clocks of the simulated hub: the anchors' common clock and the agents' clocks.

Simulation time is counted in integer ticks ``s`` since the start of the simulation
(1 tick = :data:`~drivers.protocol.TICK_S` ≈ 15.65 ps); sub-tick instants are an
integer plus a float fraction, so hours of simulation keep sub-picosecond precision.

* The anchors' clock (:class:`HubClock`) is the reference: it ticks at the nominal
  rate and reads ``start + (s − boot_s)`` modulo 2^40 (restarting at a hub reboot).
* An agent clock group (:class:`GroupClock`) reads
  ``offset + (1 + rate_ppm·1e-6)·s`` modulo 2^40: an arbitrary offset and a rate
  error of a few ppm against the anchors. Every agent of one group shares it.
  Agents on the anchors' clock (group ``None``) read the hub clock itself.

All counters start close to their 40-bit wrap by default (within
``near_wrap_s`` seconds of it) so that wraps happen within seconds of a run's start.

Oscillator noise (:class:`OscillatorNoise`, off by default). A real group clock is a
crystal whose phase wanders around the straight line offset + (1 + rate)·t. Two
processes are modelled, per clock group (every member of a group reads the same
oscillator; the anchors' clock is the reference and stays ideal):

* white phase noise: every reading (every blink) is off by an independent Gaussian
  of standard deviation ``white_phase_s`` (s); its Allan deviation is
  σ_y(τ) = √3·σ_x/τ.
* random-walk frequency noise: the fractional frequency y does a random walk
  (a Wiener process of diffusion σ_rw² per second) and the phase integrates it;
  its Allan deviation is σ_y(τ) = σ_rw·√(τ/3), set by its value at one second,
  ``freq_rw_adev_1s`` (σ_rw = √3·freq_rw_adev_1s).

The formulas are those of the standard noise types (W. J. Riley, "Handbook of
Frequency Stability Analysis", NIST SP 1065, 2008). Typical values for the crystals of
UWB radios (DW1000/DW3000 modules run a 38.4 MHz crystal or TCXO, ±10–20 ppm before
trimming: ``drift_ppm``): a temperature-compensated crystal has σ_y(1 s) ≈ 1e-9..1e-8
(M. A. Lombardi, "Fundamentals of time and frequency", The Mechatronics Handbook,
CRC Press 2002, table of oscillator types), and the jitter of a crystal oscillator
and the radio's PLL is a few picoseconds. :data:`TYPICAL_OSCILLATOR` takes
σ_y(1 s) = 3e-9 and 2 ps (0.6 mm of range, a fifth of the paper's σ). A crystal's
Allan deviation near 1 s is mostly flicker frequency noise, which is not modelled:
the random walk matched at 1 s understates the wander below 1 s and overstates it
above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.protocol import TICK_S, WRAP40
from sim_device.errors import ConfigError

#: Ticks per second (63.8976 GHz).
TICKS_PER_S = 128 * 499_200_000


def wrap_signed(ticks: int | float) -> float:
    """A tick difference reduced modulo 2^40 into [−2^39, 2^39)."""
    return float((ticks + WRAP40 // 2) % WRAP40 - WRAP40 // 2)


@dataclass(frozen=True)
class HubClock:
    """The anchors' common clock for one hub boot.

    ``start`` is its reading (ticks, 0..2^40−1) at simulation tick ``boot_s``.
    """

    start: int
    boot_s: int

    def unwrapped(self, s: int) -> int:
        """Reading at simulation tick ``s`` without the 40-bit wrap, ticks."""
        return self.start + (s - self.boot_s)

    def reading(self, s: int) -> int:
        """Reading at simulation tick ``s`` as on the wire (modulo 2^40), ticks."""
        return self.unwrapped(s) % WRAP40


@dataclass(frozen=True)
class GroupClock:
    """One agent clock group: reading = offset_ticks + offset_frac + (1 + rate)·s.

    ``offset_ticks`` (integer, 0..2^40−1) and ``offset_frac`` (0..1) give the reading at
    simulation tick 0; ``rate_ppm`` is the rate error against the anchors' clock, ppm.
    """

    name: str
    offset_ticks: int
    offset_frac: float
    rate_ppm: float

    def _excess(self, s: int, noise_ticks: float = 0.0) -> float:
        # Fractional offset plus the drift accumulated by tick s: |value| ≤ a few 1e10
        # ticks for hours of simulation, so a float keeps ~1e-6 tick precision.
        return self.offset_frac + self.rate_ppm * 1e-6 * s + noise_ticks

    def blink(self, s_nominal: int, noise_ticks: float = 0.0) -> tuple[int, float]:
        """Schedule a blink near simulation tick ``s_nominal``.

        An agent transmits exactly when its own counter reaches an integer tick (as a
        DW1000's delayed transmit does), so its tx timestamp carries no rounding error.
        ``noise_ticks`` is the oscillator's phase deviation then (ticks; 0 = ideal).

        Returns:
            ``(tx_time, delta)``: the tx timestamp (ticks, agent clock, modulo 2^40) and
            the true transmit instant ``s_nominal + delta`` in simulation ticks.
        """
        f = self._excess(s_nominal, noise_ticks)
        n = round(f)
        tx = (self.offset_ticks + s_nominal + n) % WRAP40
        delta = (n - f) / (1.0 + self.rate_ppm * 1e-6)
        return tx, delta

    def offset_from(self, hub: HubClock, s: int, noise_ticks: float = 0.0) -> float:
        """This clock minus the anchors' clock at simulation tick ``s``, wrapped, ticks.

        ``noise_ticks``: the oscillator's phase deviation then (ticks; 0 = ideal).
        """
        whole = self.offset_ticks - hub.start + hub.boot_s
        return wrap_signed(whole + self._excess(s, noise_ticks) + 0.0)


@dataclass(frozen=True)
class OscillatorSettings:
    """Oscillator noise of every agent clock group (see the module docstring).

    ``white_phase_s``: standard deviation of the white phase noise of each reading, s.
    ``freq_rw_adev_1s``: Allan deviation at τ = 1 s of the random-walk frequency noise
    (dimensionless; it grows as √τ). Both 0 (the default): an ideal oscillator.

    Raises:
        ConfigError: a value out of range (the field and its ``uwb-sim`` option named).
    """

    white_phase_s: float = 0.0
    freq_rw_adev_1s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.white_phase_s) and 0.0 <= self.white_phase_s <= 1e-6):
            raise ConfigError(f"clocks.white_phase_s (--phase-noise-s): {self.white_phase_s} "
                              "must be in 0..1e-6 s")
        if not (math.isfinite(self.freq_rw_adev_1s) and 0.0 <= self.freq_rw_adev_1s <= 1e-5):
            raise ConfigError(f"clocks.freq_rw_adev_1s (--freq-rw-adev): "
                              f"{self.freq_rw_adev_1s} must be in 0..1e-5")

    @property
    def enabled(self) -> bool:
        """True when either noise is on."""
        return self.white_phase_s > 0.0 or self.freq_rw_adev_1s > 0.0

    def allan_deviation(self, tau_s: float) -> float:
        """The Allan deviation these settings produce at averaging time ``tau_s`` (s)."""
        return math.sqrt(3.0 * (self.white_phase_s / tau_s) ** 2
                         + self.freq_rw_adev_1s**2 * tau_s)


#: Typical oscillator noise of a UWB radio's crystal (see the module docstring).
TYPICAL_OSCILLATOR = OscillatorSettings(white_phase_s=2e-12, freq_rw_adev_1s=3e-9)


class OscillatorNoise:
    """The random part of one clock group's phase, queried in time order.

    State: the fractional-frequency deviation y (dimensionless) and its integral, the
    phase deviation x (s), at the time of the last query. Each query advances both
    exactly (the pair (W(Δ), ∫W) of a Wiener process is jointly Gaussian) and draws
    one white-phase value; a query always draws three normals, so the generator's
    sequence does not depend on the times asked.

    Raises:
        ValueError: a query earlier than the previous one.
    """

    def __init__(self, settings: OscillatorSettings, rng: np.random.Generator) -> None:
        self.settings = settings
        self.rng = rng
        self._sigma_rw = math.sqrt(3.0) * settings.freq_rw_adev_1s  # per √s
        self._t = 0.0
        self.y = 0.0
        self.x_s = 0.0

    def _advance(self, t_s: float) -> None:
        dt = t_s - self._t
        if dt < 0.0:
            raise ValueError(f"oscillator noise queried at {t_s} s, before {self._t} s")
        z1, z2 = self.rng.standard_normal(2)
        dw = math.sqrt(dt) * z1
        # ∫_0^dt W: mean dt·W(dt)/2 given W(dt), conditional variance dt³/12
        integral = dt * dw / 2.0 + dt**1.5 * z2 / math.sqrt(12.0)
        self.x_s += self.y * dt + self._sigma_rw * integral
        self.y += self._sigma_rw * dw
        self._t = t_s

    def phase_s(self, t_s: float) -> float:
        """The phase deviation of a reading at ``t_s`` (s): random walk plus white, s."""
        self._advance(t_s)
        return self.x_s + self.settings.white_phase_s * float(self.rng.standard_normal())

    def smooth_phase_s(self, t_s: float) -> float:
        """The random-walk part of the phase at ``t_s`` (s), without white noise, s."""
        self._advance(t_s)
        self.rng.standard_normal()  # keep three draws per query
        return self.x_s


def near_wrap_start(rng: np.random.Generator,
                    near_wrap_s: tuple[float, float]) -> tuple[int, float]:
    """A counter reading within ``near_wrap_s`` seconds (low, high) before the 40-bit wrap.

    Returns the integer ticks and a sub-tick fraction.
    """
    lo, hi = near_wrap_s
    before = rng.uniform(lo, hi) * TICKS_PER_S
    whole = WRAP40 - math.ceil(before)
    return whole % WRAP40, float(rng.uniform(0.0, 1.0))


@dataclass(frozen=True)
class ClockSettings:
    """How clocks are drawn.

    ``drift_ppm``: each group's rate error is uniform in ±drift_ppm. ``start``:
    "near_wrap" (every counter within ``near_wrap_s`` seconds before its wrap) or
    "random" (anywhere in the 40-bit range). ``oscillator``: the groups' oscillator
    noise (ideal by default; :data:`TYPICAL_OSCILLATOR` for typical crystals).
    """

    drift_ppm: float = 20.0
    start: str = "near_wrap"
    near_wrap_s: tuple[float, float] = (0.5, 5.0)
    oscillator: OscillatorSettings = OscillatorSettings()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.drift_ppm) and 0.0 <= self.drift_ppm <= 1000.0):
            raise ConfigError(f"drift_ppm: {self.drift_ppm} must be in 0..1000 ppm")
        if self.start not in ("near_wrap", "random"):
            raise ConfigError(f"clock start: {self.start!r} must be 'near_wrap' or 'random'")
        lo, hi = self.near_wrap_s
        if not 0.0 <= lo <= hi <= 17.0:
            raise ConfigError(
                f"near_wrap_s: {self.near_wrap_s} must satisfy 0 <= low <= high <= 17 (s)"
            )

    def draw_start(self, rng: np.random.Generator) -> tuple[int, float]:
        """A random counter start (integer ticks, sub-tick fraction) per these settings."""
        if self.start == "random":
            return int(rng.integers(0, WRAP40)), float(rng.uniform(0.0, 1.0))
        return near_wrap_start(rng, self.near_wrap_s)

    def draw_group(self, name: str, rng: np.random.Generator) -> GroupClock:
        """A random agent clock group."""
        whole, frac = self.draw_start(rng)
        rate = float(rng.uniform(-self.drift_ppm, self.drift_ppm))
        return GroupClock(name=name, offset_ticks=whole, offset_frac=frac, rate_ppm=rate)

    def draw_hub(self, rng: np.random.Generator, boot_s: int) -> HubClock:
        """A random anchors' clock booting at simulation tick ``boot_s``."""
        whole, _ = self.draw_start(rng)
        return HubClock(start=whole, boot_s=boot_s)


def ticks_to_s(ticks: float) -> float:
    """Ticks to seconds."""
    return ticks * TICK_S
