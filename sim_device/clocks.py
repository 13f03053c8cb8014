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

    def _excess(self, s: int) -> float:
        # Fractional offset plus the drift accumulated by tick s: |value| ≤ a few 1e10
        # ticks for hours of simulation, so a float keeps ~1e-6 tick precision.
        return self.offset_frac + self.rate_ppm * 1e-6 * s

    def blink(self, s_nominal: int) -> tuple[int, float]:
        """Schedule a blink near simulation tick ``s_nominal``.

        An agent transmits exactly when its own counter reaches an integer tick (as a
        DW1000's delayed transmit does), so its tx timestamp carries no rounding error.

        Returns:
            ``(tx_time, delta)``: the tx timestamp (ticks, agent clock, modulo 2^40) and
            the true transmit instant ``s_nominal + delta`` in simulation ticks.
        """
        f = self._excess(s_nominal)
        n = round(f)
        tx = (self.offset_ticks + s_nominal + n) % WRAP40
        delta = (n - f) / (1.0 + self.rate_ppm * 1e-6)
        return tx, delta

    def offset_from(self, hub: HubClock, s: int) -> float:
        """This clock minus the anchors' clock at simulation tick ``s``, wrapped, ticks."""
        whole = self.offset_ticks - hub.start + hub.boot_s
        return wrap_signed(whole + self._excess(s) + 0.0)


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
    "random" (anywhere in the 40-bit range).
    """

    drift_ppm: float = 20.0
    start: str = "near_wrap"
    near_wrap_s: tuple[float, float] = (0.5, 5.0)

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
