"""``uwb-gateway calibrate``'s work: captures -> tracked rounds -> bundle adjustment.

Each capture is replayed through the daemon's own pipeline (:func:`gateway.replay.replay`)
with the configured (nominal) body; the agents tracked and valid (with every agent up
their chain) give the bundle adjustment (:func:`solver.calibrate.calibrate`) their
ranges, quality bytes and starting directions. The calibrated body is then checked by
tracking the same captures with it: a body whose median range residual is not below
the nominal body's is not written (the nominal one is, with every verdict saying so).

Units: SI; delays in ticks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.protocol import M_PER_TICK
from drivers.ranges import RoundRanges
from gateway.config import GatewayConfig
from gateway.errors import CaptureError, GatewayError
from gateway.messages import Delivery
from gateway.pipeline import Pipeline
from gateway.recorder import read_capture
from gateway.replay import replay
from gateway.result import RoundResult
from solver.api import Measurements
from solver.body import Body
from solver.calibrate import (
    KEPT_UNOBSERVABLE,
    CalibrationData,
    CalibrationError,
    CalibrationResult,
    CalibrationSettings,
    calibrate,
)
from solver.kinematics import unit_vectors

#: Refinements from the calibrated body (each: one more tracking of the captures and
#: one more bundle adjustment), kept while they fit better.
REFINE_PASSES = 1


class CalibrationFailed(GatewayError):
    """A capture cannot be used for calibration, or the calibration failed; the message
    names the capture or the reason."""


@dataclass(frozen=True)
class SessionTrack:
    """A capture tracked with one body: the rounds usable for calibration and the fit.

    ``median_residual_m``: median over the used rounds of the single-round solve's
    range residual RMS (mean over the used agents), m — what "tracks the session worse"
    means.
    """

    data: CalibrationData
    rounds: int
    median_residual_m: float


class _RecordingPipeline(Pipeline):
    """The daemon's pipeline that also keeps each round's measurements."""

    def __init__(self, cfg: GatewayConfig) -> None:
        super().__init__(cfg)
        self.last: Measurements | None = None

    def measurements(self, rr: RoundRanges) -> Measurements:
        """The round's measurements, kept for the caller."""
        self.last = super().measurements(rr)
        return self.last


def track_capture(cfg: GatewayConfig, capture: str | Path) -> SessionTrack:
    """Replay ``capture`` with ``cfg`` (its body, solver and tracker) and collect the
    rounds with an agent valid (tracked, with the tracker on, or else valid in the
    round's single solve) together with every agent up its chain; the other agents'
    ranges of the round are left out.

    Raises:
        CalibrationFailed: the capture cannot be read, or no round fits the body.
    """
    pipe = _RecordingPipeline(cfg)
    ranges: list[np.ndarray] = []
    quality: list[np.ndarray] = []
    dirs: list[np.ndarray] = []
    offsets: list[list[float]] = []
    fit: list[float] = []
    groups = cfg.body.groups

    anc = cfg.body.ancestors

    def on_round(result: RoundResult, delivery: Delivery) -> None:
        meas = pipe.last
        sol = result.solution
        if meas is None:
            return
        ok = np.asarray(sol.valid, dtype=bool)
        u = unit_vectors(sol.angles.azimuth, sol.angles.polar)
        if result.track is not None:
            ok = ok & np.array([s == "tracking" for s in result.track.state])
            # an agent the tracker does not hold (a nominal body far off keeps tracks from
            # starting) starts from the round's own solve
            raw = result.track.raw
            alt = ~ok & np.asarray(raw.valid, dtype=bool)
            if alt.any():
                u = np.where(alt[:, None], unit_vectors(raw.angles.azimuth,
                                                        raw.angles.polar), u)
                ok = ok | alt
        # an agent's ranges count when it and every agent up its chain do
        ok = np.array([bool(np.all(ok[anc[j]])) for j in range(len(ok))])
        if not ok.any():
            return
        if result.track is not None:
            res = result.track.raw_residual_m[ok]
            if np.all(np.isfinite(res)):
                fit.append(float(np.mean(res)))
        ranges.append(np.where(ok[:, None], meas.ranges_m, np.nan))
        quality.append(meas.quality if meas.quality is not None
                       else np.full(meas.ranges_m.shape, 255, dtype=np.uint8))
        dirs.append(np.where(np.isfinite(u), u, np.array([0.0, 0.0, 1.0])))
        offsets.append([sol.offsets_m.get(g, math.nan) for g in groups])  # refitted anyway

    try:
        stats = replay(cfg, read_capture(capture), on_round, pipeline=pipe)
    except (CaptureError, OSError) as exc:
        raise CalibrationFailed(f"{capture}: cannot read the capture: {exc}") from exc
    if not ranges:
        why = (f"none of its {stats.range_errors} ranging rounds fits the body"
               if stats.rounds == 0 else
               f"none of its {stats.rounds} rounds had an agent tracked")
        raise CalibrationFailed(f"{capture}: {why}")
    ng = len(groups)
    data = CalibrationData(
        ranges_m=np.stack(ranges), quality=np.stack(quality), directions=np.stack(dirs),
        offsets_m=np.array(offsets, dtype=np.float64).reshape(len(offsets), ng))
    return SessionTrack(data=data, rounds=stats.rounds,
                        median_residual_m=float(np.median(fit)) if fit else math.nan)


@dataclass(frozen=True)
class CalibrationOutcome:
    """The result, whether it is written, and the fit of both bodies on the sessions.

    ``body``: the body to write (the calibrated one, or the nominal one when it did not
    track the sessions better); ``fit_nominal_m`` / ``fit_calibrated_m``: the median
    range residual of tracking the sessions with each (m, mean over captures).
    """

    result: CalibrationResult
    body: Body
    accepted: bool
    fit_nominal_m: float
    fit_calibrated_m: float
    rounds_total: int


def run_calibration(cfg: GatewayConfig, captures: Sequence[str | Path],
                    settings: CalibrationSettings | None = None,
                    progress: Callable[[str], None] | None = None) -> CalibrationOutcome:
    """Track every capture with the nominal body, calibrate, and check the result.

    Raises:
        CalibrationFailed: a capture is unusable, or the bundle adjustment cannot run.
    """
    say = progress or (lambda _line: None)
    tracks = _track_all(cfg, captures, say, f"the nominal body {cfg.body.name}")
    try:
        result = calibrate(cfg.body, [t.data for t in tracks], M_PER_TICK, settings, say)
    except CalibrationError as exc:
        raise CalibrationFailed(str(exc)) from exc
    fit_nom = float(np.mean([t.median_residual_m for t in tracks]))
    # A nominal body far off leaves many rounds untracked and others poorly started: track
    # again with the calibrated body and refine from it, with every round it tracks
    # (ranges back in the nominal delays' convention; the nominal body stays the
    # reference of priors, gauge and verdicts), while that fits the sessions better.
    best, fit_cal = result, math.inf
    for k in range(REFINE_PASSES + 1):
        try:
            again = _track_all(replace(cfg, body=result.body), captures, say,
                               "the calibrated body")
        except CalibrationFailed as exc:
            say(f"calibrate: {exc}")
            break
        fit = float(np.mean([t.median_residual_m for t in again]))
        if not fit < fit_cal:
            say("calibrate: the refinement does not fit better; the previous body is kept")
            break
        best, fit_cal = result, fit
        if k == REFINE_PASSES:
            break
        say("calibrate: refining from the calibrated body")
        try:
            result = calibrate(cfg.body, [_to_nominal(t.data, result.body, cfg.body)
                                          for t in again], M_PER_TICK, settings, say,
                               start=result.body)
        except CalibrationError as exc:
            say(f"calibrate: the refinement failed: {exc}")
            break
    result = best
    accepted = fit_cal <= fit_nom or not math.isfinite(fit_nom)
    say(f"calibrate: median residual {fit_nom * 1e3:.3f} mm nominal, "
        f"{fit_cal * 1e3:.3f} mm calibrated: "
        + ("the calibrated body is written" if accepted else
           "the calibrated body tracks worse; the nominal one is written"))
    if not accepted:
        result = replace(result, body=cfg.body, parameters=tuple(
            replace(p, value=p.nominal, verdict=p.verdict if p.verdict == KEPT_UNOBSERVABLE
                    else "kept: fit not better") for p in result.parameters))
    return CalibrationOutcome(result=result, body=result.body, accepted=accepted,
                              fit_nominal_m=fit_nom, fit_calibrated_m=fit_cal,
                              rounds_total=sum(t.rounds for t in tracks))


def _track_all(cfg: GatewayConfig, captures: Sequence[str | Path],
               say: Callable[[str], None], which: str) -> list[SessionTrack]:
    out = []
    for cap in captures:
        say(f"calibrate: tracking {cap} with {which}")
        tr = track_capture(cfg, cap)
        say(f"calibrate: {cap}: {tr.data.n_rounds} of {tr.rounds} rounds usable, median "
            f"residual {tr.median_residual_m * 1e3:.2f} mm")
        out.append(tr)
    return out


def _to_nominal(data: CalibrationData, used: Body, nominal: Body) -> CalibrationData:
    """Ranges the driver converted with ``used``'s delays, as it would have with
    ``nominal``'s (a group's coarse reference moves with them, which its per-round offset
    absorbs: the offsets are left to be refitted)."""
    rx = np.array([a.rx_delay_ticks - b.rx_delay_ticks
                   for a, b in zip(used.anchors, nominal.anchors, strict=True)])
    tx = np.array([a.tx_delay_ticks - b.tx_delay_ticks
                   for a, b in zip(used.agents, nominal.agents, strict=True)])
    shift = M_PER_TICK * (rx[None, :] + tx[:, None])
    return replace(data, ranges_m=data.ranges_m + shift[None], offsets_m=None)


def model_fit_checks(cfg: GatewayConfig, chunks: Iterable[bytes], every_s: float = 1.0,
                     pipeline: Pipeline | None = None) -> list[tuple[float, dict[str, Any]]]:
    """Replay a capture and read ``model_fit`` as the daemon publishes it: once per
    ``every_s`` of hub time (s since the first round, the status), the first check left
    out (a window of one round).

    Raises:
        CaptureError: a file of the capture cannot be read.
    """
    pipe = pipeline or Pipeline(cfg)
    out: list[tuple[float, dict[str, Any]]] = []
    start: list[float] = []

    def on_round(r: RoundResult, d: Delivery) -> None:
        if not start:
            start.append(r.hub_time_s)
        t = r.hub_time_s - start[0]
        if not out or t >= out[-1][0] + every_s:
            out.append((t, pipe.model_fit.status()))

    replay(cfg, chunks, on_round, pipeline=pipe)
    return out[1:]


def report_dict(outcome: CalibrationOutcome, captures: Sequence[str | Path]) -> dict[str, Any]:
    """The ``--report`` JSON (see ``docs/calibration.md``)."""
    r = outcome.result
    return {
        "captures": [str(c) for c in captures],
        "body": r.body.name,
        "rounds_used": r.rounds,
        "rounds_total": outcome.rounds_total,
        "iterations": r.iterations,
        "converged": r.converged,
        "accepted": outcome.accepted,
        "gauge": r.gauge,
        "parameters": [
            {"name": p.name, "kind": p.kind, "unit": p.unit, "nominal": p.nominal,
             "estimate": p.estimate, "sigma": p.sigma, "value": p.value,
             "change": p.change, "verdict": p.verdict} for p in r.parameters],
        "weak_combinations": [
            {"loadings": w.loadings,
             "sigma_resolution_units": w.sigma_units if math.isfinite(w.sigma_units) else None,
             "advice": w.advice} for w in r.weak],
        "correlations": [{"a": a, "b": b, "rho": rho} for a, b, rho in r.correlations],
        "robust_weights": r.weights,
        "residual_rms_m": {"before": r.residual_rms_before_m, "after": r.residual_rms_after_m},
        "variance_factor": r.variance_factor,
        "tracking_median_residual_m": {"nominal": outcome.fit_nominal_m,
                                       "calibrated": outcome.fit_calibrated_m},
    }
