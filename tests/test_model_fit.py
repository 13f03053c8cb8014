"""``model_fit`` (issue 12): the windowed χ² that says when the body no longer fits, on
simulated captures through the daemon's own replay (hub time, no wall clock)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from scipy.stats import chi2

from gateway.calibration import model_fit_checks
from gateway.config import default_config
from gateway.model_fit import ModelFit, ModelFitSettings
from sim_device.hub import SimConfig, SimulatedHub
from solver.api import Measurements
from solver.body import Body, builtin_body
from solver.kinematics import distances, positions
from solver.registry import make_solver
from solver.track import TrackerSettings


def _moved(body: Body, anchor: int, shift_m: tuple[float, float, float]) -> Body:
    anchors = tuple(
        replace(a, position_m=tuple(float(p + s) for p, s in zip(a.position_m, shift_m,
                                                                  strict=True)))
        if i == anchor else a for i, a in enumerate(body.anchors))
    return replace(body, anchors=anchors)


def _checks(nominal: Body, simulated: Body, seconds: float, seed: int,
            motion: str = "walk") -> list[tuple[float, dict[str, Any]]]:
    """Replay a capture of ``simulated`` tracked with ``nominal``; the ``model_fit``
    status once per second of hub time, as the daemon publishes it."""
    hub = SimulatedHub(SimConfig(body=simulated, motion=motion, seed=seed))
    data, _ = hub.stream(int(seconds * 100))
    return model_fit_checks(replace(default_config(), body=nominal), [data])


@pytest.mark.parametrize("case", ["asynchronous", "synchronous"])
def test_a_correct_body_raises_no_alarm(case: str) -> None:
    body = builtin_body("paper_arm").with_clock_case(case)
    checks = _checks(body, body, 120.0, seed=11)
    assert len(checks) >= 115
    assert all(st["ok"] and not st["suspect_anchors"] for _, st in checks)
    ratios = [st["ratio"] for _, st in checks[10:]]
    assert min(ratios) > 0.8 and max(ratios) < 1.2  # χ² at its expectation


@pytest.mark.parametrize("anchor, shift", [(2, (0.0, 0.0, 0.01)), (0, (0.01, 0.0, 0.0))])
def test_a_displaced_anchor_is_flagged_within_10_s(anchor: int, shift: tuple[float, ...],
                                                   caplog: pytest.LogCaptureFixture) -> None:
    nominal = builtin_body("paper_arm")
    moved = _moved(nominal, anchor, shift)  # type: ignore[arg-type]
    with caplog.at_level(logging.WARNING, logger="gateway.model_fit"):
        checks = _checks(nominal, moved, 30.0, seed=12)
    first = next((t for t, st in checks if nominal.anchors[anchor].name
                  in st["suspect_anchors"]), None)
    assert first is not None and first <= 10.0, [(t, st["per_anchor"]) for t, st in checks]
    assert not checks[-1][1]["ok"]
    # one log line for the whole episode (rate-limited), naming what to do
    lines = [r.getMessage() for r in caplog.records if "model_fit" in r.getMessage()]
    assert len(lines) == 1 and "recalibrate" in lines[0]


def test_a_displacement_the_offsets_absorb_is_found_by_the_anchor_test() -> None:
    """Asynchronous clocks, the arm walking, R1 moved 1 cm along z: the agents' free
    offsets and the angles absorb most of it, so the omnibus χ² stays within its noise;
    the anchor's own displacement test flags it, names R1 first and estimates the
    shift."""
    nominal = builtin_body("paper_arm")  # asynchronous
    checks = _checks(nominal, _moved(nominal, 0, (0.0, 0.0, 0.01)), 30.0, seed=22)
    first = next((t for t, st in checks if st["per_anchor"]["R1"]["moved"]), None)
    assert first is not None and first <= 10.0
    last = checks[-1][1]
    assert last["suspect_anchors"][0] == "R1"
    assert last["per_anchor"]["R1"]["ratio"] < 1.3  # what the χ² alone sees
    shift = np.array(last["per_anchor"]["R1"]["shift_m"])
    assert np.linalg.norm(shift - [0.0, 0.0, 0.01]) < 0.004, shift


def test_the_anchor_test_is_quiet_on_a_correct_body() -> None:
    """No anchor taken for moved; the statistic alone stays below its alarm level (it
    runs above χ²(3) over a 10 s window, see the module docstring), and so does the
    estimated displacement where the window sees it well."""
    body = builtin_body("paper_arm")
    checks = _checks(body, body, 60.0, seed=13)
    per = [st["per_anchor"][a.name] for _, st in checks for a in body.anchors]
    assert not any(p["moved"] for p in per)
    limit = chi2.isf(ModelFitSettings().shift_alpha, 3)
    assert max(p["shift_test"] for p in per) < limit


def test_expectation_is_the_fit_degrees_of_freedom() -> None:
    """Exact ranges: no residual; the expectations sum to ranges − unknowns (the trace
    of the hat matrix is its rank)."""
    body = builtin_body("paper_arm")  # asynchronous: 2 angles + 1 offset per agent
    az, po = np.array([0.4, -0.8]), np.array([1.1, 1.9])
    d = distances(body, positions(body, az, po)) + np.array([[0.3], [-0.2]])
    meas = Measurements(ranges_m=d, quality=np.full(d.shape, 230, dtype=np.uint8))
    raw = make_solver("production", body).solve(meas, None)
    fit = ModelFit(body, TrackerSettings().nlos_prior_table())
    z2, ex = fit.round_terms(meas, raw)
    assert np.all(z2 < 1e-6)
    assert ex.sum() == pytest.approx(8 - 6, abs=1e-6)
    # a missing range and a low-quality (likely NLOS) one take their rows out
    d2 = d.copy()
    d2[0, 1] = np.nan
    q = meas.quality.copy()  # type: ignore[union-attr]
    q[1, 3] = 20
    z2, ex = fit.round_terms(Measurements(ranges_m=d2, quality=q), raw)
    assert ex.sum() == pytest.approx(6 - 6, abs=1e-6)
    assert np.all(np.abs(ex) < 1e-6)  # each agent: 3 ranges for 3 unknowns
