"""The Fig. 4 arm motion and the predictor that knows its path and speed.

The paper draws a wrist path without giving it. Ours is a periodic waving motion of
the paper's two-agent arm in the body frame (origin at the left shoulder, x to the
body's left, y down the torso, z out of the chest): the upper arm swings between
hanging and sideways-raised while the forearm swings further, both slightly forward
of the frontal plane. Each limb's azimuth and polar angle are sinusoids of the phase;
the polar angles stay within [0.8, 1.6] rad, away from the parametrisation's poles.
At a period of 2 s the wrist moves at up to ≈1.3 m/s, about 1.3 cm per frame at 100 Hz.

The predictor is the paper's "a priori knowledge of the trajectory and the speed":
it projects the previous estimate onto the known path (nearest point, positions of
both agents, searched near the previous projection) and advances along the path by
one frame at the known phase rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from experiments import ExperimentError
from solver import kinematics
from solver.api import Angles
from solver.body import Body

FloatArray = NDArray[np.float64]

#: Per limb: (azimuth mean, azimuth amplitude, polar mean, polar amplitude, phase), rad.
_WAVE = (
    (1.00, 0.50, 1.30, 0.20, 0.0),  # upper arm: between hanging (θ≈π/2) and sideways
    (0.30, 0.80, 1.10, 0.30, 0.6),  # forearm: swings further, lags by 0.6 rad
)


@dataclass(frozen=True)
class WaveTrajectory:
    """The periodic two-limb arm motion; ``period_s`` seconds per cycle."""

    period_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ExperimentError(f"period_s: {self.period_s} must be > 0 s")

    @staticmethod
    def check_body(body: Body) -> None:
        """Raise unless ``body`` is a two-agent chain (shoulder → elbow → wrist).

        Raises:
            ExperimentError: the body has another shape.
        """
        if body.n_agents != 2 or list(body.parent_index) != [-1, 0]:
            raise ExperimentError(
                f"body {body.name!r}: the trajectory needs two chained agents "
                f"(shoulder -> elbow -> wrist), it has {body.n_agents} agents"
            )

    def angles(self, t_s: float) -> Angles:
        """The pose at time ``t_s`` (s), both limbs, rad."""
        w = 2.0 * np.pi * t_s / self.period_s
        az = np.array([m + a * np.sin(w + ph) for m, a, _, _, ph in _WAVE])
        po = np.array([m + a * np.cos(w + ph) for _, _, m, a, ph in _WAVE])
        return Angles(azimuth=az, polar=po)


class KnownPathPredictor:
    """Predicts the next pose from an estimate, the known path and the known speed.

    The path is sampled at ``samples`` phases per period; the estimate's phase is the
    sample whose agent positions are nearest (sum of squared distances, m²), searched
    within a quarter period of the last phase found so a self-crossing path cannot
    make it jump. The prediction is the path one frame (``1/rate_hz`` s) further on.
    """

    def __init__(
        self, body: Body, trajectory: WaveTrajectory, rate_hz: float, samples: int = 4000
    ) -> None:
        WaveTrajectory.check_body(body)
        self._body = body
        self._trajectory = trajectory
        self._dt_s = 1.0 / rate_hz
        self._times = np.arange(samples) * (trajectory.period_s / samples)
        self._path = np.stack(
            [kinematics.positions(body, a.azimuth, a.polar)
             for a in (trajectory.angles(float(t)) for t in self._times)]
        )  # (samples, n_agents, 3)
        self._last: int | None = None

    def reset(self, t_s: float | None = None) -> None:
        """Forget the last phase; optionally anchor it at the known time ``t_s``."""
        if t_s is None:
            self._last = None
        else:
            period = self._trajectory.period_s
            self._last = round((t_s % period) / period * len(self._times)) % len(
                self._times
            )

    def phase_of(self, positions_m: FloatArray) -> float:
        """Time on the path (s, within one period) nearest to the agent positions."""
        cost = np.sum((self._path - positions_m[None, :, :]) ** 2, axis=(1, 2))
        n = len(self._times)
        if self._last is not None:
            window = np.arange(self._last - n // 4, self._last + n // 4 + 1) % n
            best = int(window[np.argmin(cost[window])])
        else:
            best = int(np.argmin(cost))
        self._last = best
        return float(self._times[best])

    def predict(self, positions_m: FloatArray) -> Angles:
        """The pose one frame after the path point nearest to ``positions_m`` (rad)."""
        return self._trajectory.angles(self.phase_of(positions_m) + self._dt_s)
