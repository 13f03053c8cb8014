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
``min_ratio``, with at least ``min_expected`` degrees of freedom in the window.

A moved anchor also has a test of its own: the displacement d_i of anchor i that best
explains the window's residuals (least squares, each round's angles and offsets
profiled out: per round the residuals and the anchor's Jacobian −e (unit vectors from
the anchor to the agents) projected off the round's own unknowns, summed over the
window into g_i and F_i, d̂_i = F_i⁻¹ g_i) and its statistic T_i = g_iᵀ F_i⁻¹ g_i,
χ² with 3 degrees of freedom when the body fits. Three degrees of freedom instead of
hundreds: a displacement the omnibus χ² cannot see because the agents' free clock
offsets and the angles absorb most of it (with asynchronous clocks and the arm
hanging, 1 cm along z at R1 or R4 raised χ²/E by less than the noise over 30 s) still
stands out (T ≈ 250–380 within 10 s, d̂ within 1–3 mm of the truth). The anchor alarms
when T_i is above the (1 − ``shift_alpha``) quantile and |d̂_i| ≥ ``min_shift_m``:
the size matters as much as the significance, because over a window of a thousand
rounds a sub-millimetre systematic range error becomes significant (on a correct
simulated body T_i averaged 2.0 per single round, as its rank 2 says, 3.1–3.3 over
10–100 rounds, but 6–11 over 10 s), and below a few millimetres a recalibration
changes little. ``per_anchor`` reports T_i and d̂_i; the suspects are listed by T_i, then
by χ² ratio. Checked
when :meth:`ModelFit.status` is called (the daemon's status, once a second): with the
defaults a correct body raised no alarm over 10 simulated minutes, and a 1 cm anchor
displacement was flagged within 10 s (``tests/test_model_fit.py``).

Units: SI (m, s); residuals in units of σ.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from solver.api import Measurements, SolveResult
from solver.body import Body
from solver.calibrate import BundleModel, tangent_bases
from solver.kinematics import unit_vectors

FloatArray = NDArray[np.float64]
#: One round as :class:`ModelFit` keeps it until evaluated: hub time (s), measurements,
#: agents valid, azimuths, polar angles (rad), offsets per group (m).
_Item = tuple[float, Measurements, NDArray[np.bool_], FloatArray, FloatArray, list[float]]

#: Cap on one squared normalised residual (σ²): a 5 σ range counts as 5 σ.
CAP = 25.0
#: Most rounds evaluated together (numpy's per-call cost shared; at 100 Hz one second,
#: and every status evaluates what is pending). Measured (paper arm, asynchronous, two
#: busy cores): 50-66 µs a round, against 110-120 µs with 25 and ~300 µs one by one.
BATCH = 100
#: Ranges (rounds × ranges per round) evaluated together at most, and the fewest rounds:
#: the evaluation runs on the gateway's loop thread, and on the full body (128 ranges a
#: round) 100 rounds at once took 28 ms, a stall of three rounds at 100 Hz; 10 take 2.7 ms.
BATCH_RANGES = 800
MIN_BATCH = 10
#: Bodies with more ranges per round than this have only every k-th round evaluated,
#: k = ⌈ranges / STRIDE_RANGES⌉ (the full body, 128 ranges: every fourth), so the check
#: costs a bounded share of a round (full body ≈ 270 µs per round evaluated, with the
#: anchors' displacement tests). The window then holds fewer rounds; each range is still
#: a χ² term, and the full body has ≈ 250 rounds of 128 ranges in 10 s at 100 Hz.
STRIDE_RANGES = 32

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelFitSettings:
    """Window (s of hub time), false-alarm probability per check, least ratio and degrees
    of freedom for an alarm, the least time between two log lines (s), and the
    displacement test's false-alarm probability and least displacement (m)."""

    window_s: float = 10.0
    alpha: float = 1e-6
    min_ratio: float = 1.3
    min_expected: float = 50.0
    log_every_s: float = 300.0
    nlos_prior_max: float = 0.5
    #: false-alarm probability of one anchor's displacement test per check: stricter
    #: than ``alpha`` because its statistic's tail is a little heavier than χ²(3)
    #: (largest of 92 on a correct body: 17.7, where χ²(3) puts 5·10⁻⁴)
    shift_alpha: float = 1e-9
    #: least estimated displacement (m) for the displacement test to alarm
    min_shift_m: float = 0.004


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
        # the range model and its Jacobians, vectorised over rounds (the nominal body's
        # own delays: the driver removed them, so the model adds none)
        self._model = BundleModel(body, 1.0)
        self._sigma = body.sigma_matrix
        self._groups = body.groups
        nr = body.n_anchors
        #: per evaluated round: hub time, then per anchor χ² terms, expectations,
        #: displacement gradients g (nr, 3) and informations F (nr, 3, 3)
        self._rounds: deque[tuple[float, FloatArray, FloatArray, FloatArray,
                                  FloatArray]] = deque()
        self._pending: list[_Item] = []
        self._none_valid = np.zeros(body.n_agents, dtype=bool)
        self._chi2 = np.zeros(nr)
        self._expected = np.zeros(nr)
        self._g = np.zeros((nr, 3))
        self._info = np.zeros((nr, 3, 3))
        self._anchors = np.asarray(body.anchor_positions, dtype=np.float64)
        self._shift_limit = float(chi2.isf(self.settings.shift_alpha, 3))
        self._last_log_t: float | None = None
        self.alarms = 0
        n_ranges = max(body.n_agents * nr, 1)
        self._batch = int(np.clip(BATCH_RANGES // n_ranges, MIN_BATCH, BATCH))
        #: every k-th round is evaluated (see :data:`STRIDE_RANGES`)
        self.stride = -(-n_ranges // STRIDE_RANGES)
        self._count = 0

    def update(self, t_s: float, meas: Measurements, raw: SolveResult) -> None:
        """Add one round: its hub time (s), ranges and single-round solve. Rounds are
        evaluated in batches of at most :data:`BATCH` (fewer on a large body, see
        :data:`BATCH_RANGES`) and before every :meth:`status`; on a large body only
        every :attr:`stride`-th round is kept."""
        self._count += 1
        if self._count < self.stride:
            return
        self._count = 0
        self._pending.append(self._item(t_s, meas, raw))
        if len(self._pending) >= self._batch:
            self._flush()

    def round_terms(self, meas: Measurements, raw: SolveResult) -> tuple[FloatArray,
                                                                         FloatArray]:
        """Per anchor, one round's capped squared normalised residuals and their
        expectations (both zero where nothing counts)."""
        z2, ex, _, _ = self._terms([self._item(0.0, meas, raw)])
        return z2[0], ex[0]

    def _item(self, t_s: float, meas: Measurements, raw: SolveResult) -> _Item:
        """What :meth:`_terms` needs of a round (references: the pipeline makes fresh
        arrays every round). A solve that did not converge (cut by its deadline or the
        iteration cap, or lost) contributes nothing: its residuals measure the solve, not
        the body (a live full body at 100 Hz, 2 % of its solves cut by the deadline,
        raised a false alarm at two anchors with them)."""
        return (t_s, meas, raw.valid if raw.converged else self._none_valid,
                raw.angles.azimuth, raw.angles.polar,
                [raw.offsets_m.get(g, 0.0) for g in self._groups])

    def _terms(self, items: list[_Item]) -> tuple[FloatArray, FloatArray, FloatArray,
                                                  FloatArray]:
        """Per round and anchor (T, nr): capped squared normalised residuals and their
        expectations 1 − h (h: the leverage of the round's weighted least-squares fit of
        angles and offsets); and per round and anchor the displacement test's terms
        g (T, nr, 3) and F (T, nr, 3, 3) (see the module docstring; units 1/m, 1/m²)."""
        m = self._model
        t = len(items)
        rho = np.stack([it[1].ranges_m for it in items]).astype(np.float64, copy=False)
        use = np.isfinite(rho) & np.stack([it[2] for it in items])[:, :, None]
        q = [it[1].quality for it in items]
        if all(x is not None for x in q):
            use &= self._nlos_ok[np.stack(q).astype(np.int64)]  # type: ignore[arg-type]
        sig = [it[1].sigma_m for it in items]
        sigma = (np.broadcast_to(self._sigma, rho.shape) if all(x is None for x in sig)
                 else np.stack([self._sigma if x is None else x for x in sig]))
        u = unit_vectors(np.stack([it[3] for it in items]), np.stack([it[4] for it in items]))
        ok: NDArray[np.bool_] = np.asarray(np.isfinite(u).all(axis=-1))
        use &= ok[:, :, None]
        u = np.where(ok[..., None], u, np.array([0.0, 0.0, 1.0]))
        b = np.nan_to_num(np.array([it[5] for it in items], dtype=np.float64)).reshape(t, m.ng)
        rho = np.where(use, rho, 0.0)
        z = np.where(use, (rho - m.predict(m.nominal, u, b)) / sigma, 0.0)
        jl, _ = m.jacobians(m.nominal, u, tangent_bases(u), with_global=False)
        w = (use / sigma).reshape(t, -1)
        x = jl * w[:, :, None]
        # batched BLAS (matmul) rather than einsum, and the inverse of the small normal
        # matrix rather than a solve with one right-hand side per range: on the full body
        # (128 ranges) 100 rounds took 42 ms with einsum and solve
        xt = np.swapaxes(x, 1, 2)
        a = np.matmul(xt, x)
        # unknowns no used range sees (an agent left out): a ridge keeps them out of h
        ridge = 1e-12 * np.maximum(np.einsum("tii->ti", a).max(axis=1), 1.0)
        a[:, np.arange(m.n_local), np.arange(m.n_local)] += ridge[:, None]
        a_inv = np.linalg.inv(a)
        h = (np.matmul(x, a_inv) * x).sum(axis=2)
        ex = np.where(use.reshape(t, -1), np.clip(1.0 - h, 0.0, 1.0), 0.0)
        zf = z.reshape(t, -1)
        z2 = np.minimum(zf ** 2, CAP)
        na, nr = self.body.n_agents, self.body.n_anchors
        # the displacement test: residuals (capped as above) and each anchor's Jacobian
        # −e·w, projected off the round's unknowns (I − H)
        zc = np.clip(zf, -math.sqrt(CAP), math.sqrt(CAP))
        zp = zc - np.matmul(x, np.matmul(a_inv, np.matmul(xt, zc[:, :, None])))[:, :, 0]
        diff = m.positions(m.nominal, u)[:, :, None, :] - self._anchors[None, None]
        jac = -diff / np.linalg.norm(diff, axis=-1, keepdims=True) * w.reshape(
            t, na, nr)[..., None]  # (T, na, nr, 3)
        g = np.einsum("tajx,taj->tjx", jac, zp.reshape(t, na, nr))
        cx = np.einsum("tajx,tajl->tjxl", jac, x.reshape(t, na, nr, -1))
        info = (np.einsum("tajx,tajy->tjxy", jac, jac)
                - np.matmul(np.matmul(cx, a_inv[:, None]), np.swapaxes(cx, 2, 3)))
        return (z2.reshape(t, -1, nr).sum(axis=1), ex.reshape(t, -1, nr).sum(axis=1), g,
                info)

    def _flush(self) -> None:
        if not self._pending:
            return
        items, self._pending = self._pending, []
        z2, ex, g, info = self._terms(items)
        for k, it in enumerate(items):
            self._rounds.append((it[0], z2[k], ex[k], g[k], info[k]))
        self._chi2 += z2.sum(axis=0)
        self._expected += ex.sum(axis=0)
        self._g += g.sum(axis=0)
        self._info += info.sum(axis=0)
        horizon = items[-1][0] - self.settings.window_s
        while self._rounds and self._rounds[0][0] < horizon:
            _, c, e, gk, fk = self._rounds.popleft()
            self._chi2 -= c
            self._expected -= e
            self._g -= gk
            self._info -= fk

    def status(self, now_t_s: float | None = None) -> dict[str, Any]:
        """``model_fit`` of the status (``docs/zenoh-api.md``); logs a warning, at most
        every ``log_every_s`` of hub time, when an anchor's ranges do not fit."""
        self._flush()
        s = self.settings
        names = [a.name for a in self.body.anchors]
        per: dict[str, dict[str, Any]] = {}
        suspects = []
        for i, name in enumerate(names):
            c, e = float(self._chi2[i]), float(self._expected[i])
            shift, test = self._shift(i)
            moved = test > self._shift_limit and float(np.linalg.norm(shift)) >= s.min_shift_m
            alarm = moved or self._alarm(c, e)
            per[name] = {"chi2": round(c, 2), "expected": round(e, 2),
                         "ratio": round(c / e, 3) if e > 0 else None,
                         "shift_m": [round(float(v), 4) for v in shift],
                         "shift_test": round(test, 1), "moved": moved, "alarm": alarm}
            if alarm:
                suspects.append(name)
        # the likeliest moved anchor first, then the worst fit
        suspects.sort(key=lambda n: (-per[n]["moved"], -per[n]["shift_test"] if per[n]["moved"]
                                     else -(per[n]["ratio"] or 0.0)))
        c_all, e_all = float(self._chi2.sum()), float(self._expected.sum())
        ok = not suspects and not self._alarm(c_all, e_all)
        t = self._rounds[-1][0] if self._rounds else now_t_s
        if not ok:
            self.alarms += 1
            if t is not None and (self._last_log_t is None
                                  or t - self._last_log_t >= s.log_every_s):
                self._last_log_t = t
                worst = ", ".join(
                    f"{n} (moved by about "
                    f"{', '.join(f'{1e3 * v:+.0f}' for v in per[n]['shift_m'])} mm)"
                    if per[n]["moved"] else
                    f"{n} (χ² {per[n]['chi2']:.0f} for {per[n]['expected']:.0f} expected)"
                    for n in suspects)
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

    def _shift(self, i: int) -> tuple[FloatArray, float]:
        """Anchor ``i``'s displacement that best explains the window (x, y, z, m; zero
        along directions the window did not see) and its test statistic."""
        f = self._info[i]
        scale = float(np.trace(f))
        if not scale > 0.0:
            return np.zeros(3), 0.0
        # a ridge keeps an unseen direction at zero instead of dividing by ~0
        d = np.linalg.solve(f + 1e-9 * scale * np.eye(3), self._g[i])
        return d, max(float(self._g[i] @ d), 0.0)

    def _alarm(self, c: float, e: float) -> bool:
        s = self.settings
        if e < s.min_expected:
            return False
        return c > e * s.min_ratio and c > float(chi2.isf(s.alpha, e))

