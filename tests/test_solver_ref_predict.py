"""Warm-start predictors (solver.predict): exactness on their motion models, wrapping, gaps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from solver_ref_helpers import arm

from solver import kinematics
from solver.api import Angles, SolveResult
from solver.errors import SolverError, UnknownSolverError
from solver.predict import PREDICTORS, make_predictor

BODY = arm("asynchronous")


def result(az: np.ndarray, po: np.ndarray, valid: np.ndarray | None = None,
           status: str = "ok") -> SolveResult:
    az, po = np.asarray(az, float), np.asarray(po, float)
    return SolveResult(
        angles=Angles(az, po), positions_m=kinematics.positions(BODY, az, po), offsets_m={},
        iterations=1, converged=status == "ok", residual_rms_m=0.0,
        covariance_m2=np.zeros((2, 3, 3)),
        valid=np.ones(2, bool) if valid is None else valid, chi2_per_dof=1.0, status=status)


def directions(a: Angles) -> np.ndarray:
    return kinematics.unit_vectors(a.azimuth, a.polar)


@settings(max_examples=50, deadline=None)
@given(az0=st.floats(-np.pi, np.pi), rate=st.floats(-20.0, 20.0),
       po0=st.floats(0.5, 2.6), prate=st.floats(-1.0, 1.0))
def test_constant_velocity_is_exact_on_constant_angle_rates(az0: float, rate: float,
                                                            po0: float, prate: float) -> None:
    # Constant azimuth and polar rates at 100 Hz; the azimuth crosses ±π for many draws and
    # the solver reports wrapped angles (as the solvers do).
    p = make_predictor("constant_velocity", BODY)
    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        az = np.array([az0 + rate * t, az0 - 0.5 * rate * t])
        return np.angle(np.exp(1j * az)), np.array([po0 + prate * t, po0])
    for k in range(5):
        p.update(0.01 * k, result(*pose(0.01 * k)))
    pred = p.predict(0.05)
    assert pred is not None
    az, po = pose(0.05)
    np.testing.assert_allclose(directions(pred), kinematics.unit_vectors(az, po), atol=1e-9)


def test_constant_velocity_follows_a_great_circle_through_the_pole() -> None:
    p = make_predictor("constant_velocity", BODY)
    # A limb swinging through the pole φ = 0 in the x–z plane at 2 rad/s.
    def u(t: float) -> np.ndarray:
        a = -0.05 + 2.0 * t
        return np.array([[np.sin(a), 0.0, np.cos(a)], [np.sin(a), 0.0, np.cos(a)]])
    for t in (0.0, 0.01, 0.02):
        az, po = kinematics.angles_from_vectors(u(t))
        p.update(t, result(az, po))
    pred = p.predict(0.03)
    assert pred is not None
    np.testing.assert_allclose(directions(pred), u(0.03), atol=1e-12)


def test_previous_returns_the_last_valid_estimate_per_agent() -> None:
    p = make_predictor("previous", BODY)
    assert p.predict(0.0) is None and p.smoothed() is None
    p.update(0.0, result([0.1, 0.2], [1.0, 1.1]))
    p.update(0.01, result([0.3, np.nan], [1.2, 1.3], valid=np.array([True, False])))
    pred = p.predict(0.02)
    assert pred is not None
    np.testing.assert_allclose(pred.azimuth, [0.3, 0.2])
    np.testing.assert_allclose(pred.polar, [1.2, 1.1])


@pytest.mark.parametrize("name", PREDICTORS)
def test_gap_and_backwards_time_reset(name: str) -> None:
    p = make_predictor(name, BODY, max_gap_s=0.1)
    p.update(0.0, result([0.1, 0.2], [1.0, 1.1]))
    p.update(0.01, result([0.11, 0.21], [1.0, 1.1]))
    assert p.predict(0.02) is not None
    assert p.predict(0.5) is None  # longer than max_gap_s since the last update
    p.update(0.5, result([2.0, 2.0], [1.5, 1.5]))  # after the gap: starts afresh
    pred = p.predict(0.51)
    assert pred is not None
    np.testing.assert_allclose(pred.azimuth, [2.0, 2.0], atol=1e-12)  # no stale velocity
    p.update(0.2, result([-1.0, -1.0], [1.5, 1.5]))  # time went backwards
    pred = p.predict(0.21)
    assert pred is not None
    np.testing.assert_allclose(pred.azimuth, [-1.0, -1.0], atol=1e-12)
    p.reset()
    assert p.predict(0.21) is None and p.smoothed() is None


@pytest.mark.parametrize("name", PREDICTORS)
def test_agent_without_state_is_filled_and_stale_agents_forgotten(name: str) -> None:
    p = make_predictor(name, BODY, max_gap_s=0.1)
    p.update(0.0, result([0.5, 0.0], [1.0, 0.0], valid=np.array([True, False])))
    pred = p.predict(0.01)
    assert pred is not None
    assert pred.azimuth[1] == pytest.approx(np.pi / 2) and pred.polar[1] == pytest.approx(np.pi / 2)
    for k in range(1, 20):  # the wrist stays invalid for 0.19 s
        p.update(0.01 * k, result([0.5, 1.0], [1.0, 1.0], valid=np.array([True, k == 1])))
    pred = p.predict(0.2)
    assert pred is not None and pred.azimuth[1] == pytest.approx(np.pi / 2)


@pytest.mark.parametrize("name", PREDICTORS)
def test_failed_results_are_ignored_and_unconverged_optional(name: str) -> None:
    p = make_predictor(name, BODY)
    p.update(0.0, result([0.1, 0.2], [1.0, 1.1]))
    p.update(0.01, result([3.0, 3.0], [2.0, 2.0], status="diverged"))
    s = p.smoothed()
    assert s is not None and s.azimuth[0] == pytest.approx(0.1)
    q = make_predictor(name, BODY, accept_unconverged=False)
    q.update(0.0, result([0.1, 0.2], [1.0, 1.1]))
    q.update(0.01, result([3.0, 3.0], [2.0, 2.0], status="max_iterations"))
    s = q.smoothed()
    assert s is not None and s.azimuth[0] == pytest.approx(0.1)


@pytest.mark.parametrize("name", ["alpha_beta", "kalman"])
def test_filters_lock_onto_constant_rate_great_circle_motion(name: str) -> None:
    p = make_predictor(name, BODY)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    u0 = np.cross(axis, [1.0, 0.0, 0.0])
    u0 /= np.linalg.norm(u0)
    def u(t: float) -> np.ndarray:
        a = 3.0 * t  # rad/s
        v = u0 * np.cos(a) + np.cross(axis, u0) * np.sin(a)
        return np.stack([v, v])
    for k in range(300):
        az, po = kinematics.angles_from_vectors(u(0.01 * k))
        p.update(0.01 * k, result(az, po))
    pred = p.predict(3.0)
    assert pred is not None
    np.testing.assert_allclose(directions(pred), u(3.0), atol=1e-9)


@pytest.mark.parametrize("name", ["alpha_beta", "kalman"])
def test_filters_smooth_a_noisy_static_limb(name: str) -> None:
    rng = np.random.default_rng(0)
    p = make_predictor(name, BODY)
    truth = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    raw, smooth = [], []
    for k in range(400):
        v = truth + rng.normal(0, 0.01, truth.shape)
        az, po = kinematics.angles_from_vectors(v)
        p.update(0.01 * k, result(az, po))
        s = p.smoothed()
        assert s is not None
        if k > 50:
            raw.append(np.sum((v / np.linalg.norm(v, axis=1)[:, None] - truth) ** 2))
            smooth.append(np.sum((directions(s) - truth) ** 2))
    assert np.mean(smooth) < 0.6 * np.mean(raw)


def test_make_predictor_rejects_unknown_names_and_bad_options() -> None:
    with pytest.raises(UnknownSolverError, match="particle"):
        make_predictor("particle", BODY)
    with pytest.raises(SolverError, match="meas_sigma_rad"):
        make_predictor("kalman", BODY, meas_sigma_rad=-1.0)
    with pytest.raises(SolverError, match="max_gap_s"):
        make_predictor("previous", BODY, max_gap_s=0.0)
    with pytest.raises(SolverError, match="alpha"):
        make_predictor("alpha_beta", BODY, alpha=1.5)
