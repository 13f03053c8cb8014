"""One round from ranges to a typed result: the part shared by ``run`` and ``replay``.

:class:`Pipeline` owns the solver and the warm-start predictor of one body. For each
round it reorders the driver's rows (frame order, by radio id) into body order, asks the
predictor for a warm start, solves under the iteration cap and a deadline, updates or
resets the predictor, and returns a typed :class:`~gateway.result.RoundResult` (encoded
to the wire only by :mod:`gateway.messages`).

Predictor policy (why): after a hub reboot the hub's clock and our time base restart, and
after a long gap (``reset_gap_s``) the limbs may be anywhere, so the warm start would be
wrong: restart cold. Short gaps (a few lost frames) are coasted through: the predictor
extrapolates to the round's time. Several rounds in a row without any valid agent mean
the track is lost: restart cold.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from drivers.ranges import RoundRanges
from gateway.config import GatewayConfig
from gateway.result import RoundResult
from solver.api import Angles, Measurements, Solver
from solver.body import Body
from solver.predict import Predictor
from solver.track import Tracker

#: The interim solver's cap on function evaluations per round (scipy's ``max_nfev``): the
#: paper arm needs 5-6 with clear links and 16-23 under body shadowing (the NLOS bias
#: slows the fit down), more than ``[solver] max_iterations`` (LM iterations) allows.
INTERIM_MAX_EVALUATIONS = 100


def interim_solver(body: Body) -> Solver:
    """The solver of the interim path: the maximum-likelihood reference
    (:class:`solver.ml.MlSolver`) refining from the warm start alone (tolerance 1e-6,
    well below the ranges' noise), with its global search for cold starts. It runs on
    numpy and scipy, so it serves while numba compiles the production solver; it reaches
    the same minimum, at 2.5-15 ms a round instead of 20-200 µs (``docs/daemon.md``)."""
    from solver.ml import MlSolver

    return MlSolver(body, global_search=False, n_starts=0, tol=1e-6)


class Pipeline:
    """Solver, predictor and body-order mapping for one gateway.

    Args:
        cfg: the configuration (body, solver, predictor settings).
        solver, predictor: pre-built parts (tests, benchmarks); built from ``cfg`` if None.
        interim: the daemon's first-start path (``docs/daemon.md``, "First start"), which
            needs no compiler: the configured solver replaced by :func:`interim_solver`,
            no tracker, the configured predictor for the warm starts.

    Raises:
        solver.errors.UnknownSolverError: no solver or predictor by the configured name.
    """

    def __init__(self, cfg: GatewayConfig, solver: Solver | None = None,
                 predictor: Predictor | None = None, *, interim: bool = False) -> None:
        self.cfg = cfg
        self.body = cfg.body
        #: "interim" (no compiled code, see ``interim``) or "compiled"
        self.stage = "interim" if interim else "compiled"
        self._max_iterations = (INTERIM_MAX_EVALUATIONS if interim
                                else cfg.solver.max_iterations)
        if solver is None:
            if interim:
                solver = interim_solver(cfg.body)
            else:
                from solver.registry import make_solver

                solver = make_solver(cfg.solver.name, cfg.body, **dict(cfg.solver.options))
        if predictor is None:
            from solver.predict import make_predictor

            predictor = make_predictor(cfg.predictor.name, cfg.body)
        self.solver = solver
        self.predictor = predictor
        self.tracker: Tracker | None = None
        if cfg.tracker.enabled and not interim:
            self.tracker = Tracker(cfg.body, cfg.tracker.settings())
        # A body with a mirror plane: each round's twin enters its position_std. With the
        # tracker only in a track's first round: later its prior tells the twins apart.
        from solver.observability import MirrorCheck, body_geometry

        geometry = body_geometry(cfg.body)
        self._mirror = MirrorCheck(cfg.body, geometry) if geometry.has_mirror else None
        from gateway.model_fit import ModelFit

        #: the windowed χ² of the residuals: does the body still fit (docs/zenoh-api.md)
        self.model_fit = ModelFit(cfg.body, cfg.tracker.settings().nlos_prior_table())
        self._row = {rid: k for k, rid in enumerate(self.body.radio_ids)}
        self._names = self.body.agent_names
        self._ids = self.body.radio_ids
        self._groups = tuple(self.body.groups)
        self._last_t: float | None = None
        self._epoch: int | None = None
        self._invalid_run = 0
        self.resets: dict[str, int] = {"reboot": 0, "gap": 0, "lost_track": 0}

    def warm_up(self) -> float:
        """Solve a synthetic frame cold and warm so JIT compilation (or cache loading) is
        done before the first real round; the predictor and tracker are not touched.
        Returns seconds."""
        from solver.kinematics import distances, positions

        t0 = time.perf_counter()
        n = self.body.n_agents
        az = np.full(n, 0.3)
        po = np.full(n, 1.2)
        d = distances(self.body, positions(self.body, az, po))
        meas = Measurements(ranges_m=np.asarray(d, dtype=np.float64),
                            quality=np.full(d.shape, 255, dtype=np.uint8))
        self.solver.solve(meas, None, max_iterations=self.cfg.solver.max_iterations)
        self.solver.solve(meas, Angles(az + 0.01, po - 0.01),
                          max_iterations=self.cfg.solver.max_iterations)
        # The live loop always passes a deadline, which may take its own code path: warm
        # and cold, met and cut short (the first live round is cold, and a cold start under
        # a deadline not warmed up here cost a 20 ms stall, i.e. skipped rounds, at start).
        cap = self.cfg.solver.max_iterations
        for initial in (Angles(az - 0.01, po + 0.01), None):
            for budget in (10.0, 1e-5):
                self.solver.solve(meas, initial, max_iterations=cap,
                                  deadline=time.perf_counter() + budget)
        # Missing ranges and low-quality ones take other paths (masking, re-weighting).
        holes = np.array(meas.ranges_m, copy=True)
        holes[0, 0] = np.nan
        q = np.full(d.shape, 40, dtype=np.uint8)
        q[0, 0] = 0
        self.solver.solve(Measurements(ranges_m=holes, quality=q), Angles(az, po),
                          max_iterations=self.cfg.solver.max_iterations,
                          deadline=time.perf_counter() + 10.0)
        # And the predictor's arithmetic, on a scratch instance when the class allows.
        try:
            scratch: Any = type(self.predictor)(self.body)  # type: ignore[call-arg]
            for k in range(3):
                r = self.solver.solve(meas, Angles(az, po),
                                      max_iterations=self.cfg.solver.max_iterations)
                scratch.update(0.01 * k, r)
                scratch.predict(0.01 * (k + 1))
        except Exception:  # only a warm-up: a predictor that cannot be cloned is fine
            pass
        # The tracker's kernels, with the types the live rounds pass.
        if self.tracker is not None:
            r = self.solver.solve(meas, Angles(az, po),
                                  max_iterations=self.cfg.solver.max_iterations,
                                  deadline=time.perf_counter() + 10.0)
            self.tracker.warm_up(meas, r)
        return time.perf_counter() - t0

    def measurements(self, rr: RoundRanges) -> Measurements:
        """The round's rows in body order; agents absent from the frame are all-NaN."""
        if rr.agent_ids == self._ids:
            # Body order already. Still fresh C-contiguous writable arrays: the compiled
            # solver specialises on array layout and flags, and a read-only or strided
            # input would trigger a new compilation (seconds) in the middle of the run.
            return Measurements(ranges_m=np.array(rr.ranges_m, dtype=np.float64, order="C"),
                                quality=np.array(rr.quality, dtype=np.uint8, order="C"))
        n, m = self.body.n_agents, self.body.n_anchors
        ranges = np.full((n, m), np.nan)
        quality = np.zeros((n, m), dtype=np.uint8)
        for src, rid in enumerate(rr.agent_ids):
            k = self._row.get(rid)
            if k is not None:
                ranges[k] = rr.ranges_m[src]
                quality[k] = rr.quality[src]
        return Measurements(ranges_m=ranges, quality=quality)

    def tracker_status(self) -> dict[str, Any] | None:
        """The tracker's counters for the status (None when it is off): tracks started
        and, per agent and anchor name, the ranges rejected as NLOS since start."""
        tr = self.tracker
        if tr is None:
            return None
        anchors = [a.name for a in self.body.anchors]
        rejected = tr.rejected.tolist()
        return {
            "tracks_started": tr.tracks_started,
            "rejected_ranges": {name: dict(zip(anchors, row, strict=True))
                                for name, row in zip(self._names, rejected, strict=True)},
        }

    def deadline_budget_s(self, period_s: float | None) -> float:
        """Time allowed for one solve, from the measured period (or the initial guess)."""
        s = self.cfg.solver
        period = period_s if period_s is not None else s.initial_period_s
        return min(max(s.deadline_fraction * period, s.deadline_min_s), s.deadline_max_s)

    def _maybe_reset(self, t_s: float, epoch: int) -> str | None:
        reason = None
        if self._epoch is not None and epoch != self._epoch:
            reason = "reboot"
        elif self._last_t is not None and t_s - self._last_t > self.cfg.predictor.reset_gap_s:
            reason = "gap"
        elif self._invalid_run >= self.cfg.predictor.reset_after_invalid:
            reason = "lost_track"
        self._epoch = epoch
        if reason is not None:
            self.predictor.reset()
            if self.tracker is not None:
                self.tracker.reset()
            self.resets[reason] += 1
            self._invalid_run = 0
        return reason

    def process(self, rr: RoundRanges, *, epoch: int = 0, deadline: float | None = None,
                received_unix_s: float | None = None) -> RoundResult:
        """Solve one round.

        Args:
            rr: the round's pseudo-ranges.
            epoch: hub reboot counter of the reader (a change resets the predictor).
            deadline: ``time.perf_counter()`` value for the solver, None = no deadline.
            received_unix_s: when the round was received, Unix s (default: now).
        """
        t = rr.hub_time_s
        reset = self._maybe_reset(t, epoch)
        meas = self.measurements(rr)
        tracker = self.tracker
        initial = (tracker.predict(t, rr.offset_steps_m) if tracker is not None
                   else self.predictor.predict(t))
        t0 = time.perf_counter()
        result = self.solver.solve(meas, initial, max_iterations=self._max_iterations,
                                   deadline=deadline)
        solve_s = time.perf_counter() - t0
        track = None
        if tracker is not None:
            track = tracker.update(t, meas, result)
            solve_s = time.perf_counter() - t0  # the estimate's time includes the tracker
            result = track.solution
            self._invalid_run = 0 if result.valid.any() else self._invalid_run + 1
        elif result.valid.any():
            self.predictor.update(t, result)
            self._invalid_run = 0
        else:
            self._invalid_run += 1
        self._last_t = t
        self.model_fit.update(t, meas, track.raw if track is not None else result)
        twin = None
        # ("init" in a tuple first: most rounds have no new track, and this is per round)
        if self._mirror is not None and (track is None or "init" in track.state):
            twin = self._mirror.extra_mse_m2(meas, result.angles.azimuth, result.angles.polar)
            if track is not None:
                twin = np.where(np.array([s == "init" for s in track.state]), twin, 0.0)
        return RoundResult(
            seq=int(rr.seq), hub_time_s=float(t),
            received_unix_s=time.time() if received_unix_s is None else received_unix_s,
            solution=result, warm_start=initial is not None, solve_s=solve_s,
            predictor_reset=reset, twin_mse_m2=twin, track=track)
