"""Does the body still fit? A windowed χ² of the normalised range residuals, per anchor.

Every round, the single-round solve's residuals (the round's ranges minus the body's
distances at the solved pose minus the solved clock offsets) are normalised by the
ranging σ. For a body that fits, a residual's expected square is 1 − h, h its leverage
(the diagonal of the weighted least-squares hat matrix of the round, angles and offsets
together), so over a window the sum of squares of the ranges to anchor i, χ²_i, is
χ²-distributed with E_i = Σ (1 − h) degrees of freedom. A displaced anchor, a wrong limb
length or a receive delay that changed makes χ²_i grow; :class:`ModelFit` reports it
for the whole body and per anchor (so a displaced anchor is named) and says so in a
rate-limited log line that suggests recalibration (``uwb-gateway calibrate``).

What it leaves out: ranges whose quality byte gives a prior probability of NLOS above
one half (the tracker's table), and each squared normalised residual is capped at
:data:`CAP` so that the NLOS receptions a quality byte does not announce cannot raise an
alarm alone (their share is small for a body that fits: a few per cent, each adding at
most ``CAP``); the expectation is capped the same way.

Alarm: χ²_i above the (1 − ``alpha``) quantile of χ²(E_i) and χ²_i / E_i above
``min_ratio``, with at least ``min_expected`` degrees of freedom in the window. Checked
when :meth:`ModelFit.status` is called (the daemon's status, once a second): with the
defaults a correct body raised no alarm over 10 simulated minutes, and a 1 cm anchor
displacement was flagged within 10 s (``tests/test_model_fit.py``).

Units: SI (m, s); residuals in units of σ.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from solver.api import Measurements, SolveResult
from solver.body import Body
from solver.kinematics import group_matrix, range_jacobian

FloatArray = NDArray[np.float64]

#: Cap on one squared normalised residual (σ²): a 5 σ range counts as 5 σ.
CAP = 25.0

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelFitSettings:
    """Window (s of hub time), false-alarm probability per check, least ratio and degrees
    of freedom for an alarm, and the least time between two log lines (s)."""

    window_s: float = 10.0
    alpha: float = 1e-6
    min_ratio: float = 1.3
    min_expected: float = 50.0
    log_every_s: float = 300.0
    nlos_prior_max: float = 0.5


class ModelFit:
    """The windowed χ² of one body (see the module docstring).

    Args:
        body: the body the gateway tracks with.
        nlos_prior: prior probability of NLOS per quality byte (256 values, e.g.
            :meth:`solver.track.TrackerSettings.nlos_prior_table`).
        settings: window and alarm settings.
    """

    def __init__(self, body: Body, nlos_prior: FloatArray,
                 settings: ModelFitSettings | None = None) -> None:
        self.body = body
        self.settings = settings or ModelFitSettings()
        self._nlos_ok = np.asarray(nlos_prior) <= self.settings.nlos_prior_max
        self._g = group_matrix(body)
        self._sigma = body.sigma_matrix
        self._groups = body.groups
        nr = body.n_anchors
        self._rounds: deque[tuple[float, FloatArray, FloatArray]] = deque()
        self._chi2 = np.zeros(nr)
        self._expected = np.zeros(nr)
        self._last_log_t: float | None = None
        self.alarms = 0

    def update(self, t_s: float, meas: Measurements, raw: SolveResult) -> None:
        """Add one round: its hub time (s), ranges and single-round solve."""
        z2, ex = self.round_terms(meas, raw)
        self._rounds.append((t_s, z2, ex))
        self._chi2 += z2
        self._expected += ex
        horizon = t_s - self.settings.window_s
        while self._rounds and self._rounds[0][0] < horizon:
            _, a, b = self._rounds.popleft()
            self._chi2 -= a
            self._expected -= b

    def round_terms(self, meas: Measurements, raw: SolveResult) -> tuple[FloatArray,
                                                                         FloatArray]:
        """Per anchor, the round's capped squared normalised residuals and their
        expectations (both zero where nothing counts)."""
        body = self.body
        na, nr = body.n_agents, body.n_anchors
        zero = np.zeros(nr)
        rho = np.asarray(meas.ranges_m, dtype=np.float64)
        use = np.isfinite(rho) & np.asarray(raw.valid, dtype=bool)[:, None]
        if meas.quality is not None:
            use &= self._nlos_ok[np.asarray(meas.quality, dtype=np.int64)]
        if not use.any() or raw.status == "lost":
            return zero, zero
        pos = np.asarray(raw.positions_m, dtype=np.float64)
        if not np.all(np.isfinite(pos[raw.valid])):
            return zero, zero
        d = np.linalg.norm(pos[:, None, :] - body.anchor_positions[None], axis=-1)
        off = np.array([raw.offsets_m.get(g, 0.0) for g in self._groups])
        b = self._g @ off if off.size else np.zeros(na * nr)
        sigma = (self._sigma if meas.sigma_m is None else np.asarray(meas.sigma_m))
        z = ((rho - d).ravel() - b) / sigma.ravel()
        rows = np.flatnonzero(use.ravel())
        x = np.concatenate([range_jacobian(body, raw.angles.azimuth, raw.angles.polar),
                            self._g], axis=1)[rows] / sigma.ravel()[rows, None]
        # unknowns seen by no used range (an agent left out, a group without ranges)
        x = x[:, np.any(x != 0.0, axis=0)]
        h = np.einsum("ij,ij->i", x, np.linalg.pinv(x).T)  # diag of X X⁺
        z2 = np.minimum(z[rows] ** 2, CAP)
        ex = np.clip(1.0 - h, 0.0, 1.0)
        anchor = rows % nr
        return (np.bincount(anchor, weights=z2, minlength=nr).astype(np.float64),
                np.bincount(anchor, weights=ex, minlength=nr).astype(np.float64))

    def status(self, now_t_s: float | None = None) -> dict[str, Any]:
        """``model_fit`` of the status (``docs/zenoh-api.md``); logs a warning, at most
        every ``log_every_s`` of hub time, when an anchor's ranges do not fit."""
        s = self.settings
        names = [a.name for a in self.body.anchors]
        per = {}
        suspects = []
        for i, name in enumerate(names):
            c, e = float(self._chi2[i]), float(self._expected[i])
            alarm = self._alarm(c, e)
            per[name] = {"chi2": round(c, 2), "expected": round(e, 2),
                         "ratio": round(c / e, 3) if e > 0 else None, "alarm": alarm}
            if alarm:
                suspects.append(name)
        c_all, e_all = float(self._chi2.sum()), float(self._expected.sum())
        ok = not suspects and not self._alarm(c_all, e_all)
        t = self._rounds[-1][0] if self._rounds else now_t_s
        if not ok:
            self.alarms += 1
            if t is not None and (self._last_log_t is None
                                  or t - self._last_log_t >= s.log_every_s):
                self._last_log_t = t
                worst = ", ".join(f"{n} (χ² {per[n]['chi2']:.0f} for "
                                  f"{per[n]['expected']:.0f} expected)" for n in suspects)
                _log.warning("model_fit: the ranges fit the body worse than their noise "
                             "over the last %.0f s%s; the harness may have moved or the "
                             "body is not this wearer's: recalibrate (uwb-gateway "
                             "calibrate, docs/calibration.md)", s.window_s,
                             f" at {worst}" if worst else "")
        return {
            "window_s": s.window_s,
            "rounds": len(self._rounds),
            "chi2": round(c_all, 2),
            "expected": round(e_all, 2),
            "ratio": round(c_all / e_all, 3) if e_all > 0 else None,
            "ok": ok,
            "suspect_anchors": suspects,
            "per_anchor": per,
        }

    def _alarm(self, c: float, e: float) -> bool:
        s = self.settings
        if e < s.min_expected:
            return False
        return c > e * s.min_ratio and c > float(chi2.isf(s.alpha, e))

