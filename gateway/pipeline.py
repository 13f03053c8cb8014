"""One round from ranges to a published pose: the part shared by ``run`` and ``replay``.

:class:`Pipeline` owns the solver and the warm-start predictor of one body. For each
round it reorders the driver's rows (frame order, by radio id) into body order, asks the
predictor for a warm start, solves under the iteration cap and a deadline, updates or
resets the predictor, and returns the pose as plain data (the JSON of ``uwb/<id>/pose``,
see ``docs/zenoh-api.md``).

Predictor policy (why): after a hub reboot the hub's clock and our time base restart, and
after a long gap (``reset_gap_s``) the limbs may be anywhere, so the warm start would be
wrong: restart cold. Short gaps (a few lost frames) are coasted through: the predictor
extrapolates to the round's time. Several rounds in a row without any valid agent mean
the track is lost: restart cold.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.ranges import RoundRanges
from gateway.config import GatewayConfig
from solver.api import Angles, Measurements, Solver, SolveResult
from solver.predict import ACCEPTED_STATUSES


@dataclass(frozen=True)
class RoundItem:
    """A converted round on its way from the reader to the solver loop.

    Attributes:
        ranges: the driver's pseudo-ranges.
        received_ns: ``time.perf_counter_ns()`` when the read that completed the frame
            returned (the start of the latency measurement).
        received_unix_s: Unix time at receipt, seconds.
        epoch: increments at every hub reboot the reader saw (survives skipped rounds).
        period_s: the update period measured by the reader so far (None until known).
    """

    ranges: RoundRanges
    received_ns: int
    received_unix_s: float
    epoch: int = 0
    period_s: float | None = None


class PeriodEstimator:
    """Update period of the rounds, seconds: the median of recent hub-time steps.

    Steps that are not positive or longer than ``max_step_s`` (gaps, reboots) are ignored;
    a median is robust to the odd lost round doubling one step.
    """

    def __init__(self, window: int = 64, max_step_s: float = 1.0) -> None:
        self._steps: deque[float] = deque(maxlen=window)
        self._last: float | None = None
        self._max = max_step_s
        self._value: float | None = None

    def update(self, t_s: float) -> float | None:
        """Note a round at hub time ``t_s``; returns the current estimate."""
        if self._last is not None:
            dt = t_s - self._last
            if 0.0 < dt <= self._max:
                self._steps.append(dt)
                if len(self._steps) >= 3:
                    self._value = statistics.median(self._steps)
        self._last = t_s
        return self._value

    @property
    def period_s(self) -> float | None:
        """Current estimate, or None until three steps were seen."""
        return self._value


#: Predictors that filter (their ``smoothed()`` is an estimate of its own).
SMOOTHING_PREDICTORS = frozenset({"alpha_beta", "kalman"})


@dataclass(frozen=True)
class Processed:
    """Result of one round: the pose as plain data plus what the loop's statistics need."""

    pose: dict[str, Any]
    result: SolveResult
    solve_s: float
    warm: bool
    predictor_reset: str | None


def _num(x: float) -> float | None:
    """A float for JSON: NaN and infinities become null."""
    return float(x) if math.isfinite(x) else None


def _std(trace_m2: float) -> float | None:
    """sqrt of a covariance trace (negative round-off → 0), null when not finite."""
    if not math.isfinite(trace_m2):
        return None
    return math.sqrt(trace_m2) if trace_m2 > 0.0 else 0.0


class Pipeline:
    """Solver, predictor and body-order mapping for one gateway.

    Args:
        cfg: the configuration (body, solver, predictor settings).
        solver, predictor: pre-built parts (tests, benchmarks); built from ``cfg`` if None.

    Raises:
        solver.errors.UnknownSolverError: no solver or predictor by the configured name.
    """

    def __init__(self, cfg: GatewayConfig, solver: Solver | None = None,
                 predictor: Any | None = None) -> None:
        self.cfg = cfg
        self.body = cfg.body
        if solver is None:
            from solver.registry import make_solver

            solver = make_solver(cfg.solver.name, cfg.body, **dict(cfg.solver.options))
        if predictor is None:
            from solver.predict import make_predictor

            predictor = make_predictor(cfg.predictor.name, cfg.body)
        self.solver = solver
        self.predictor = predictor
        # Only a filter has an estimate of its own; the others' would repeat the solve's.
        self._smoothed = (cfg.predictor.publish_smoothed
                          and getattr(predictor, "name", None) in SMOOTHING_PREDICTORS)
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
        done before the first real round; the predictor is not touched. Returns seconds."""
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
            self.resets[reason] += 1
            self._invalid_run = 0
        return reason

    def process(self, rr: RoundRanges, *, epoch: int = 0, deadline: float | None = None,
                gateway_id: str | None = None, received_unix_s: float | None = None
                ) -> Processed:
        """Solve one round and build its pose message (without latency fields).

        Args:
            rr: the round's pseudo-ranges.
            epoch: hub reboot counter of the reader (a change resets the predictor).
            deadline: ``time.perf_counter()`` value for the solver, None = no deadline.
            gateway_id: the ``gateway`` field (default: the configuration's id).
            received_unix_s: the ``time`` field (default: now).
        """
        t = rr.hub_time_s
        reset = self._maybe_reset(t, epoch)
        meas = self.measurements(rr)
        initial: Angles | None = self.predictor.predict(t)
        t0 = time.perf_counter()
        result = self.solver.solve(meas, initial, max_iterations=self.cfg.solver.max_iterations,
                                   deadline=deadline)
        solve_s = time.perf_counter() - t0
        pose = self.pose_message(rr, result, solve_s, gateway_id=gateway_id,
                                 received_unix_s=received_unix_s, warm=initial is not None)
        if any(a["valid"] for a in pose["agents"]):
            self.predictor.update(t, result)
            self._invalid_run = 0
            # a result the filter did not take (a lost track) must not carry its old state
            if self._smoothed and result.status in ACCEPTED_STATUSES:
                self._add_smoothed(pose)
        else:
            self._invalid_run += 1
        self._last_t = t
        return Processed(pose=pose, result=result, solve_s=solve_s, warm=initial is not None,
                         predictor_reset=reset)

    def pose_message(self, rr: RoundRanges, result: SolveResult, solve_s: float, *,
                     gateway_id: str | None, received_unix_s: float | None,
                     warm: bool) -> dict[str, Any]:
        """The ``uwb/<id>/pose`` sample as plain data (see docs/zenoh-api.md)."""
        # This runs per round: one conversion to Python floats per array (not per element),
        # then plain loops; numpy calls on 2-16 agents cost more in overhead than work.
        n = len(self._names)
        pos = np.asarray(result.positions_m, dtype=np.float64).tolist()
        az = np.asarray(result.angles.azimuth, dtype=np.float64).tolist()
        po = np.asarray(result.angles.polar, dtype=np.float64).tolist()
        valid = np.asarray(result.valid, dtype=bool).tolist()
        cov = np.asarray(result.covariance_m2, dtype=np.float64)
        if cov.ndim == 3 and cov.shape[0] == n and cov.shape[1] >= 3 and cov.shape[2] >= 3:
            std = [_std(x) for x in (cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]).tolist()]
        else:
            std = [None] * n
        isfinite = math.isfinite
        agents = [
            {
                "id": rid,
                "name": name,
                "position": [x if isfinite(x) else None for x in pk],
                "azimuth": a if isfinite(a) else None,
                "polar": b if isfinite(b) else None,
                "valid": v,
                "position_std": sd,
            }
            for rid, name, pk, a, b, v, sd in zip(self._ids, self._names, pos, az, po, valid,
                                                   std, strict=True)
        ]
        offsets: Mapping[str, float] = result.offsets_m
        return {
            "gateway": gateway_id or self.cfg.gateway_id,
            "seq": int(rr.seq),
            "hub_time": float(rr.hub_time_s),
            "time": float(received_unix_s if received_unix_s is not None else time.time()),
            "agents": agents,
            "offsets": {g: _num(float(offsets[g])) for g in offsets},
            "iterations": int(result.iterations),
            "converged": bool(result.converged),
            "status": str(result.status),
            "residual_rms": _num(float(result.residual_rms_m)),
            "chi2_per_dof": _num(float(result.chi2_per_dof)),
            "warm_start": warm,
            "solve_us": round(solve_s * 1e6, 1),
        }

    def _add_smoothed(self, pose: dict[str, Any]) -> None:
        """The filter's estimate at this round (just updated with it) for every agent
        valid in it: ``{"position": [x, y, z] (m), "azimuth", "polar" (rad)}``."""
        from solver.kinematics import positions

        est = self.predictor.smoothed()
        if est is None:
            return
        pos = positions(self.body, est.azimuth, est.polar).tolist()
        az = np.asarray(est.azimuth, dtype=np.float64).tolist()
        po = np.asarray(est.polar, dtype=np.float64).tolist()
        for agent, pk, a, b in zip(pose["agents"], pos, az, po, strict=True):
            if agent["valid"]:
                agent["smoothed"] = {"position": [_num(x) for x in pk], "azimuth": _num(a),
                                     "polar": _num(b)}

    @staticmethod
    def agent_message(pose: Mapping[str, Any], agent: Mapping[str, Any]) -> dict[str, Any]:
        """The ``uwb/<id>/agent/<name>/position`` sample of one agent of a pose."""
        msg = {"gateway": pose["gateway"], "seq": pose["seq"], "hub_time": pose["hub_time"],
               "time": pose["time"], **{k: agent[k] for k in
                                        ("id", "name", "position", "azimuth", "polar",
                                         "valid")}}
        if "smoothed" in agent:
            msg["smoothed"] = agent["smoothed"]
        return msg
