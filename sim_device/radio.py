"""Radio model: what the anchors timestamp when an agent blinks.

For agent j blinking at true instant t (simulation ticks) the anchors' continuous
arrival time at anchor i is

    rx_ij = t + d_ij / (c·T) + rx_delay_i + tx_delay_j + nlos_ij / (c·T) + e_ij

(hub clock, ticks; T the tick) and the wire carries it rounded to an integer tick.

Noise budget. One tick is c·T ≈ 4.69 mm of range, so rounding alone adds a uniform
error of variance q²/12 (std ≈ 1.35 mm), comparable to the paper's σ = 3.16 mm. The
sub-tick phase of ``rx`` is effectively random (Gaussian noise of more than half a
tick plus an agent clock's arbitrary phase), which makes the rounding error uniform
and independent of the Gaussian part. With ``compensate_quantisation`` (default) the
Gaussian part is drawn with σ_g = sqrt(σ² − q²/12), so the **total** error of the
ranges the gateway computes has standard deviation σ, the body's ``range_sigma_m``
(or the override). Without it, or when σ < q/√12, the total is
sqrt(σ_g² + q²/12): :meth:`RadioConfig.effective_sigma_m` reports it and the truth
file carries it. The agent's tx timestamp itself is exact (it transmits on an
integer tick of its own clock); optional tx jitter adds a common error to all of an
agent's ranges in one round.

Multipath/NLOS: with probability ``nlos_prob`` per reception a positive bias
uniform in ``nlos_bias_m`` is added and the quality byte is low (``nlos_quality``).
Body shadowing (:mod:`sim_device.shadowing`), when on, is drawn separately and
passed in: its biases add to those, its quality replaces a higher one, its misses
join the others.
Missed receptions (probability ``miss_prob``): quality 0 and rx_time 0. Anchors in
``dead_anchors`` (indices) hear nothing and are reported unhealthy in HUB_STATUS.
Line-of-sight receptions have quality in ``los_quality``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import M_PER_TICK
from sim_device.clocks import TICKS_PER_S
from sim_device.errors import ConfigError
from sim_device.shadowing import ShadowDraw

FloatArray = NDArray[np.float64]

#: Variance of the rounding of a uniformly distributed phase to integer ticks, m².
QUANTISATION_VAR_M2 = M_PER_TICK**2 / 12.0


def _check_prob(name: str, p: float) -> None:
    if not (math.isfinite(p) and 0.0 <= p <= 1.0):
        raise ConfigError(f"{name}: {p} must be a probability in 0..1")


def _check_qrange(name: str, r: tuple[int, int], lo: int) -> None:
    if not (lo <= r[0] <= r[1] <= 255):
        raise ConfigError(f"{name}: {r} must be (low, high) with {lo} <= low <= high <= 255")


@dataclass(frozen=True)
class RadioConfig:
    """Ranging errors and reception faults.

    ``sigma_m``: total ranging standard deviation (m) for every range; None = the
    body's (per agent). ``jitter_s``: std of a transmit-instant jitter unknown to the
    receivers (s), 0 by default. See the module docstring for the rest.

    Raises:
        ConfigError: a value out of range, naming it.
    """

    sigma_m: float | None = None
    compensate_quantisation: bool = True
    nlos_prob: float = 0.0
    nlos_bias_m: tuple[float, float] = (0.05, 0.50)
    nlos_quality: tuple[int, int] = (5, 60)
    los_quality: tuple[int, int] = (200, 255)
    miss_prob: float = 0.0
    jitter_s: float = 0.0
    dead_anchors: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.sigma_m is not None and not (math.isfinite(self.sigma_m) and self.sigma_m >= 0):
            raise ConfigError(f"sigma_m: {self.sigma_m} must be a non-negative number (m)")
        _check_prob("nlos_prob", self.nlos_prob)
        _check_prob("miss_prob", self.miss_prob)
        lo, hi = self.nlos_bias_m
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ConfigError(f"nlos_bias_m: {self.nlos_bias_m} must be 0 <= low <= high (m)")
        _check_qrange("nlos_quality", self.nlos_quality, 1)
        _check_qrange("los_quality", self.los_quality, 1)
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ConfigError(f"jitter_s: {self.jitter_s} must be a non-negative time (s)")
        for i in self.dead_anchors:
            if not 0 <= i < 16:
                raise ConfigError(f"dead_anchors: anchor index {i} outside 0..15")

    def total_sigma_m(self, body_sigma_m: FloatArray) -> FloatArray:
        """The requested total σ per measurement (m): the override or the body's."""
        if self.sigma_m is None:
            return np.asarray(body_sigma_m, dtype=np.float64)
        return np.full_like(np.asarray(body_sigma_m, dtype=np.float64), self.sigma_m)

    def gaussian_sigma_m(self, body_sigma_m: FloatArray) -> FloatArray:
        """σ of the Gaussian part drawn before rounding (m), per measurement."""
        total = self.total_sigma_m(body_sigma_m)
        if not self.compensate_quantisation:
            return total
        return np.sqrt(np.maximum(total**2 - QUANTISATION_VAR_M2, 0.0))

    def effective_sigma_m(self, body_sigma_m: FloatArray) -> FloatArray:
        """Standard deviation of the total range error incl. rounding (m), per measurement.

        Excludes tx jitter, which is common to an agent's ranges (reported separately
        as ``jitter_s``), and NLOS biases.
        """
        g = self.gaussian_sigma_m(body_sigma_m)
        return np.sqrt(g**2 + QUANTISATION_VAR_M2)


@dataclass(frozen=True)
class Reception:
    """One blink as heard by every anchor.

    ``rx_excess_ticks``: arrival minus transmit instant in the hub clock (ticks,
    continuous, incl. delays, bias and noise), shape (n_agents, n_anchors); ``quality``:
    uint8; ``nlos``: received with an NLOS bias (i.i.d. or shadowed); ``missed``: not
    received; ``shadowed``: the torso blocks the link (received or not);
    ``nlos_bias_m``: the NLOS bias in the received range, m (0 where none or missed).
    """

    rx_excess_ticks: FloatArray
    quality: NDArray[np.uint8]
    nlos: NDArray[np.bool_]
    missed: NDArray[np.bool_]
    shadowed: NDArray[np.bool_]
    nlos_bias_m: FloatArray


class Radio:
    """Draws receptions for a body's anchors with one random generator."""

    def __init__(self, config: RadioConfig, rx_delay_ticks: FloatArray,
                 rng: np.random.Generator) -> None:
        self.config = config
        self.rx_delay_ticks = np.asarray(rx_delay_ticks, dtype=np.float64)
        self.rng = rng

    def receive(self, distances_m: FloatArray, tx_delay_ticks: FloatArray,
                gaussian_sigma_m: FloatArray, shadow: ShadowDraw | None = None) -> Reception:
        """Receptions of one round's blinks.

        Args:
            distances_m: true distances, shape (n_agents, n_anchors), m.
            tx_delay_ticks: transmit antenna delay per agent, (n_agents,), ticks.
            gaussian_sigma_m: σ of the Gaussian part per agent, (n_agents,), m.
            shadow: this round's body shadowing, drawn by
                :class:`~sim_device.shadowing.Shadowing`, or None (off).

        Returns:
            A :class:`Reception` whose arrays are shaped (n_agents, n_anchors).
        """
        cfg = self.config
        rng = self.rng
        shape = distances_m.shape
        excess = (distances_m / M_PER_TICK + self.rx_delay_ticks[None, :]
                  + np.asarray(tx_delay_ticks, dtype=np.float64)[:, None]
                  + rng.standard_normal(shape)
                  * (np.asarray(gaussian_sigma_m, dtype=np.float64)[:, None] / M_PER_TICK))
        if cfg.jitter_s > 0.0:
            # Jitter moves the transmit instant: one draw per blink, shared by every anchor.
            jit = np.asarray(rng.standard_normal(shape[0])) * (cfg.jitter_s * TICKS_PER_S)
            excess = excess + jit[:, None]
        nlos: NDArray[np.bool_] = np.zeros(shape, dtype=bool)
        missed: NDArray[np.bool_] = np.zeros(shape, dtype=bool)
        if cfg.nlos_prob > 0:
            nlos = np.asarray(rng.random(shape) < cfg.nlos_prob)
        if cfg.miss_prob > 0:
            missed = np.asarray(rng.random(shape) < cfg.miss_prob)
        if cfg.dead_anchors:
            missed = missed.copy()
            missed[:, list(cfg.dead_anchors)] = True
        q = np.asarray(rng.integers(cfg.los_quality[0], cfg.los_quality[1] + 1, size=shape))
        bias_m: FloatArray = np.zeros(shape)
        if nlos.any():
            bias = rng.uniform(cfg.nlos_bias_m[0], cfg.nlos_bias_m[1], size=shape)
            bias_m = np.where(nlos, bias, 0.0)
            low = rng.integers(cfg.nlos_quality[0], cfg.nlos_quality[1] + 1, size=shape)
            q = np.where(nlos, low, q)
        shadowed: NDArray[np.bool_] = np.zeros(shape, dtype=bool)
        if shadow is not None:
            shadowed = shadow.shadowed
            bias_m = bias_m + shadow.bias_m
            # A shadowed link sends the shadow's quality, or the i.i.d. NLOS one if lower.
            q = np.where(shadowed, np.where(nlos, np.minimum(q, shadow.quality),
                                            shadow.quality), q)
            missed = missed | shadow.missed
            nlos = nlos | shadowed
        if bias_m.any():
            excess = excess + bias_m / M_PER_TICK
        quality = np.where(missed, 0, q).astype(np.uint8)
        return Reception(rx_excess_ticks=excess, quality=quality, nlos=nlos & ~missed,
                         missed=missed, shadowed=shadowed,
                         nlos_bias_m=np.where(missed, 0.0, bias_m))
