"""Maximum-likelihood reference (solver.ml): global optimality, efficiency, robustness."""

from __future__ import annotations

import numpy as np
import pytest
from solver_ref_helpers import CASES, arm, frame, random_pose, true_offsets, truth_positions

from solver.api import Angles, Measurements
from solver.body import builtin_body
from solver.crlb import crlb
from solver.errors import SolverError
from solver.ml import MlSolver, fibonacci_sphere, ml_cost
from solver.offsets import measurement_weights


@pytest.mark.parametrize("case", CASES)
def test_cold_ml_cost_is_never_above_the_cost_at_the_truth(case: str) -> None:
    body = arm(case)
    rng = np.random.default_rng(17)
    solver = MlSolver(body, seed=1)
    for _ in range(12):
        pose = random_pose(rng, 2, margin_rad=0.05)
        meas = frame(body, pose, rng, true_offsets(body, rng))
        res = solver.solve(meas)
        ranges, weights = measurement_weights(body, meas)
        at_truth = ml_cost(body, ranges, weights, pose.azimuth, pose.polar)
        found = ml_cost(body, ranges, weights, res.angles.azimuth, res.angles.polar)
        assert found <= at_truth * (1 + 1e-9) + 1e-12
        assert res.converged and res.status == "ok" and res.valid.all()
        err = np.linalg.norm(res.positions_m - truth_positions(body, pose), axis=1)
        assert np.all(err < 0.1)  # not a mirror image: the right basin (σ = 3 mm)


def test_full_body_partial_case_finds_the_global_minimum() -> None:
    body = builtin_body("full_body")
    rng = np.random.default_rng(23)
    pose = random_pose(rng, body.n_agents)
    meas = frame(body, pose, rng, true_offsets(body, rng))
    res = MlSolver(body, seed=2).solve(meas)
    ranges, weights = measurement_weights(body, meas)
    assert ml_cost(body, ranges, weights, res.angles.azimuth, res.angles.polar) <= ml_cost(
        body, ranges, weights, pose.azimuth, pose.polar) * (1 + 1e-9)
    assert set(res.offsets_m) == set(body.groups)


def test_noise_free_recovers_pose_and_offsets_exactly() -> None:
    body = arm("asynchronous")
    rng = np.random.default_rng(3)
    pose = random_pose(rng, 2)
    offs = true_offsets(body, rng)
    res = MlSolver(body).solve(frame(body, pose, None, offs))
    np.testing.assert_allclose(res.positions_m, truth_positions(body, pose), atol=1e-9)
    assert res.offsets_m["elbow"] == pytest.approx(offs[0], abs=1e-9)
    assert res.offsets_m["wrist"] == pytest.approx(offs[1], abs=1e-9)


@pytest.mark.parametrize("case", CASES)
def test_empirical_covariance_matches_the_crlb(case: str) -> None:
    # If ML is efficient, e = ω̂ − ω ~ N(0, C_ω) and eᵀC_ω⁻¹e ~ χ²(4). The mean of N = 250
    # draws has standard deviation sqrt(2·4/N) = 0.18; we accept 4 ± 0.9 (5 sigma), which
    # still rejects a covariance off by 25 %. The per-agent position MSE (a sum of 3
    # correlated squares, relative standard error ≈ 0.1 at N = 250) must be within 30 %
    # of trace C_A. Azimuth differences are wrapped; fixed seeds. The pose is well
    # conditioned (bound < 1 cm): where the asynchronous wrist's angle error reaches
    # ~0.1 rad the estimator is visibly non-Gaussian and exceeds the (local) bound,
    # as any estimator may in the nonlinear regime (see docs/solver-reference.md).
    body = arm(case)
    pose = Angles(np.array([2.48007291, -0.48558399]), np.array([1.76247329, 0.55244906]))
    bound = crlb(body, pose)
    info = np.linalg.inv(bound.angle_covariance_rad2)
    rng = np.random.default_rng(99)
    solver = MlSolver(body, n_starts=0, beam_width=3, n_refine=1)
    offs = true_offsets(body, rng)
    stats, sq_err = [], []
    for _ in range(250):
        res = solver.solve(frame(body, pose, rng, offs))
        e = np.empty(4)
        e[0::2] = np.angle(np.exp(1j * (res.angles.azimuth - pose.azimuth)))
        e[1::2] = res.angles.polar - pose.polar
        stats.append(e @ info @ e)
        sq_err.append(np.sum((res.positions_m - truth_positions(body, pose)) ** 2, axis=1))
    assert abs(np.mean(stats) - 4.0) < 0.9
    mse = np.mean(sq_err, axis=0)
    np.testing.assert_allclose(mse, bound.rmse_bound_m**2, rtol=0.3)


def test_global_ml_can_prefer_a_mirror_basin_that_local_ml_from_truth_avoids() -> None:
    # The asynchronous wrist is ambiguous at some poses: a solution ~0.4 m away fits the
    # noisy ranges better than the truth. Global ML must find it (it is the ML estimate);
    # global_search=False refines from the given start only and stays in the true basin.
    body = arm("asynchronous")
    rng = np.random.default_rng(41)
    glob, local = MlSolver(body), MlSolver(body, global_search=False)
    for _ in range(150):  # ~4 % of uniformly drawn poses are ambiguous
        pose = random_pose(rng, 2)
        meas = frame(body, pose, rng, true_offsets(body, rng))
        g = glob.solve(meas)
        if np.linalg.norm(g.positions_m[1] - truth_positions(body, pose)[1]) > 0.2:
            break
    else:
        pytest.fail("no ambiguous frame found; the test's premise does not hold")
    loc = local.solve(meas, pose)
    ranges, weights = measurement_weights(body, meas)
    cost = lambda a: ml_cost(body, ranges, weights, a.azimuth, a.polar)  # noqa: E731
    assert cost(g.angles) <= cost(loc.angles) <= cost(pose)
    assert np.linalg.norm(loc.positions_m[1] - truth_positions(body, pose)[1]) < 0.1


def test_missing_measurements_are_flagged_not_raised() -> None:
    body = arm("asynchronous")
    rng = np.random.default_rng(5)
    meas = frame(body, random_pose(rng, 2), rng, true_offsets(body, rng))
    r = meas.ranges_m.copy()
    r[0, 1:] = np.nan
    r[1, 2:] = np.inf
    res = MlSolver(body).solve(Measurements(r))
    assert not res.valid.any() and res.status == "unobservable" and not res.converged
    assert np.all(np.isfinite(res.positions_m))
    res = MlSolver(body).solve(Measurements(np.full((2, 4), np.nan)))
    assert not res.valid.any() and np.all(np.isfinite(res.positions_m))


def test_one_missing_range_still_solves() -> None:
    body = arm("group")
    rng = np.random.default_rng(6)
    pose = random_pose(rng, 2)
    meas = frame(body, pose, rng, true_offsets(body, rng))
    r = meas.ranges_m.copy()
    r[1, 3] = np.nan
    res = MlSolver(body).solve(Measurements(r))
    assert res.valid.all() and res.converged
    ranges, weights = measurement_weights(body, Measurements(r))
    assert weights[1, 3] == 0.0
    assert ml_cost(body, ranges, weights, res.angles.azimuth, res.angles.polar) <= ml_cost(
        body, ranges, weights, pose.azimuth, pose.polar) * (1 + 1e-9)
    # The error is consistent with the reported (weaker) covariance: within 5 sigma.
    err = res.positions_m - truth_positions(body, pose)
    for j in range(2):
        assert err[j] @ np.linalg.pinv(res.covariance_m2[j]) @ err[j] < 25.0


def test_pole_pose_is_solved() -> None:
    body = arm("synchronous")
    pose = Angles(np.array([0.0, 1.0]), np.array([0.0, 2.0]))
    res = MlSolver(body).solve(frame(body, pose))
    np.testing.assert_allclose(res.positions_m, truth_positions(body, pose), atol=1e-7)
    assert res.valid.all()


def test_bad_options_and_shapes_raise() -> None:
    body = arm("group")
    with pytest.raises(SolverError, match="grid_points"):
        MlSolver(body, grid_points=3)
    with pytest.raises(SolverError, match="ranges_m"):
        MlSolver(body).solve(Measurements(np.zeros((2, 3))))


def test_fibonacci_grid_is_unit_and_spread() -> None:
    g = fibonacci_sphere(500)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0)
    assert np.linalg.norm(g.mean(axis=0)) < 0.01
