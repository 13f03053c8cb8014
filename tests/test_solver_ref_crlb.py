"""Cramér-Rao bound (solver.crlb): the formula, its singular cases, the notes' medians."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from solver_ref_helpers import CASES, arm, random_pose

from solver import kinematics
from solver.api import Angles
from solver.body import builtin_body
from solver.crlb import crlb
from solver.errors import SolverError


def test_matches_the_explicit_formula_with_the_group_matrix() -> None:
    body = builtin_body("full_body")  # partial grouping plus agents on the anchors' clock
    rng = np.random.default_rng(1)
    pose = random_pose(rng, body.n_agents)
    sigma = rng.uniform(0.002, 0.006, (body.n_agents, body.n_anchors))
    res = crlb(body, pose, sigma)
    J = kinematics.range_jacobian(body, pose.azimuth, pose.polar)
    G = kinematics.group_matrix(body)
    Si = np.diag(1 / sigma.reshape(-1) ** 2)
    P = np.eye(J.shape[0]) - G @ np.linalg.inv(G.T @ Si @ G) @ G.T @ Si
    C = np.linalg.inv(J.T @ Si @ P @ J)
    K = kinematics.position_jacobian(body, pose.azimuth, pose.polar)
    np.testing.assert_allclose(res.angle_covariance_rad2, C, rtol=1e-6, atol=1e-14)
    for j in range(body.n_agents):
        CA = K[j] @ C @ K[j].T
        np.testing.assert_allclose(res.position_covariance_m2[j], CA, rtol=1e-6, atol=1e-14)
        assert res.rmse_bound_m[j] == pytest.approx(np.sqrt(np.trace(CA)), rel=1e-6)
    assert res.observable.all()


def test_reproduces_the_notes_medians() -> None:
    # The notes: median bound 0.69/1.07/1.27 cm (elbow), 1.08/1.28/2.20 cm (wrist) over
    # poses uniform in azimuth and in polar 0.2..π−0.2. 1500 poses: the sample median's
    # relative standard error is ~2-3 %, so 5 % tolerance.
    notes = {"synchronous": (0.69, 1.08), "group": (1.07, 1.28), "asynchronous": (1.27, 2.20)}
    rng = np.random.default_rng(2026)
    poses = [random_pose(rng, 2) for _ in range(1500)]
    for case in CASES:
        body = arm(case)
        bounds = np.array([crlb(body, p).rmse_bound_m for p in poses]) * 100
        med = np.median(bounds, axis=0)
        np.testing.assert_allclose(med, notes[case], rtol=0.05)


def test_more_unknown_offsets_never_tighten_the_bound() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = random_pose(rng, 2)
        s, g, a = (crlb(arm(c), pose).rmse_bound_m for c in CASES)
        assert np.all(s <= g * (1 + 1e-9)) and np.all(g <= a * (1 + 1e-9))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), case=st.sampled_from(CASES),
       drop=st.tuples(st.integers(0, 1), st.integers(0, 3)))
def test_removing_a_measurement_never_tightens_the_bound(seed: int, case: str,
                                                         drop: tuple[int, int]) -> None:
    body = arm(case)
    pose = random_pose(np.random.default_rng(seed), 2)
    full = crlb(body, pose)
    mask = np.ones((2, 4), dtype=bool)
    mask[drop] = False
    less = crlb(body, pose, mask=mask)
    assert np.all(less.rmse_bound_m >= full.rmse_bound_m * (1 - 1e-9))


def test_unobservable_agents_get_an_infinite_bound() -> None:
    pose = random_pose(np.random.default_rng(4), 2)
    mask = np.ones((2, 4), dtype=bool)
    mask[1] = False  # wrist: no measurement
    res = crlb(arm("synchronous"), pose, mask=mask)
    assert res.observable.tolist() == [True, False]
    assert np.isfinite(res.rmse_bound_m[0]) and np.isinf(res.rmse_bound_m[1])
    # Asynchronous, elbow with two anchors: still observable, because the wrist's ranges
    # depend on the elbow's angles too (6 ranges for 4 angles + 2 offsets).
    mask = np.ones((2, 4), dtype=bool)
    mask[0, 2:] = False
    assert crlb(arm("asynchronous"), pose, mask=mask).observable.all()
    # Elbow with one anchor, wrist with two: 3 ranges for 4 angles + 2 offsets.
    mask[0, 1:] = False
    mask[1, 2:] = False
    res = crlb(arm("asynchronous"), pose, mask=mask)
    assert not res.observable[0] and not res.observable[1]
    assert np.all(np.isinf(res.position_covariance_m2[0]))


def test_pole_keeps_a_finite_position_bound() -> None:
    pose = Angles(np.array([0.7, -1.0]), np.array([0.0, 1.2]))
    res = crlb(arm("group"), pose)
    assert res.observable.all() and np.all(np.isfinite(res.rmse_bound_m))
    assert np.isinf(res.angle_covariance_rad2[0, 0])  # θ of the elbow is undefined there
    near = crlb(arm("group"), Angles(pose.azimuth, np.array([1e-6, 1.2])))
    np.testing.assert_allclose(res.rmse_bound_m, near.rmse_bound_m, rtol=1e-3)


def test_nan_angles_give_infinite_bounds_not_errors() -> None:
    res = crlb(arm("group"), Angles(np.array([np.nan, 0.0]), np.array([1.0, 1.0])))
    assert not res.observable.any() and np.all(np.isinf(res.rmse_bound_m))


def test_bad_inputs_raise_solver_error() -> None:
    pose = random_pose(np.random.default_rng(0), 2)
    with pytest.raises(SolverError, match="sigma_m"):
        crlb(arm("group"), pose, sigma_m=0.0)
    with pytest.raises(SolverError, match="mask"):
        crlb(arm("group"), pose, mask=np.ones((3, 4), dtype=bool))
    with pytest.raises(SolverError, match="angles"):
        crlb(arm("group"), Angles(np.zeros(3), np.zeros(3)))
    # σ may be anything where there is no measurement.
    sigma = np.full((2, 4), 0.003)
    sigma[0, 0] = np.nan
    mask = np.ones((2, 4), dtype=bool)
    mask[0, 0] = False
    assert np.all(np.isfinite(crlb(arm("group"), pose, sigma, mask=mask).rmse_bound_m))


def test_bound_scales_with_sigma() -> None:
    pose = random_pose(np.random.default_rng(5), 2)
    a = crlb(arm("asynchronous"), pose, 0.001).rmse_bound_m
    b = crlb(arm("asynchronous"), pose, 0.003).rmse_bound_m
    np.testing.assert_allclose(b, 3 * a, rtol=1e-9)
