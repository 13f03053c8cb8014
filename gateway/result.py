"""What one round produces inside the gateway: a typed value, encoded only at the edges.

The pipeline returns a :class:`RoundResult` per round; the loop counts from it, the
publisher and ``replay --output`` encode it (:mod:`gateway.messages`). Nothing inside
the gateway reads a wire message back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.api import SolveResult
from solver.track import TrackResult

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RoundResult:
    """One solved round, agents in body order.

    Attributes:
        seq: the hub's frame sequence number.
        hub_time_s: the round's hub time, s.
        received_unix_s: Unix time at which the round was received (or solved, in a
            replay), s.
        solution: the published estimate (angles, positions, covariance, offsets,
            validity, iterations, status, residuals): the tracker's when it is on,
            else the round's single-frame solve.
        warm_start: whether the solve started from the predictor's estimate.
        solve_s: wall time of the estimate, s: the solve, and the tracker's update
            when it is on.
        predictor_reset: why the predictor was reset before this round ("reboot",
            "gap", "lost_track"), or None.
        twin_mse_m2: per agent, the extra mean squared position error of a mirror twin
            that fits the round nearly as well (:class:`solver.observability.MirrorCheck`,
            bodies with near-coplanar anchors only), m²; None when the body has none.
            With the tracker on, only for the agents whose track starts in this round
            (later the prior tells the twins apart), 0 for the others.
        track: the tracker's extras (the single-frame solve as ``raw``, coasting,
            ranges accepted and rejected, track state); None when the tracker is off.
    """

    seq: int
    hub_time_s: float
    received_unix_s: float
    solution: SolveResult
    warm_start: bool
    solve_s: float
    predictor_reset: str | None = None
    twin_mse_m2: FloatArray | None = None
    track: TrackResult | None = None

    @property
    def n_invalid(self) -> int:
        """Agents whose estimate is not usable in this round."""
        v = self.solution.valid
        return int(v.size - np.count_nonzero(v))

    def position_std_m(self) -> list[float]:
        """Per agent √ of the position covariance's trace plus a mirror twin's mean
        squared error, m (NaN where it is unknown)."""
        cov = np.asarray(self.solution.covariance_m2, dtype=np.float64)
        n = self.solution.valid.shape[0]
        if cov.ndim != 3 or cov.shape[0] != n or cov.shape[1] < 3 or cov.shape[2] < 3:
            return [math.nan] * n
        trace = cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]
        if self.twin_mse_m2 is not None:
            trace = trace + self.twin_mse_m2
        tr = trace.tolist()
        # a negative trace is round-off of a zero covariance
        return [(math.sqrt(t) if t > 0.0 else 0.0) if math.isfinite(t) else math.nan
                for t in tr]
