"""Property tests of the production solver's numerics (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from solver_prod_helpers import frame, reference_cost

from solver.api import Angles, Measurements
from solver.body import builtin_body
from solver.kinematics import positions, unit_vectors
from solver.production import ProductionSolver

ARM = builtin_body("paper_arm")
SOLVERS = {case: ProductionSolver(ARM.with_clock_case(case))
           for case in ("synchronous", "group", "asynchronous")}
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

angle = st.floats(-math.pi, math.pi, allow_nan=False)
polar = st.floats(0.25, math.pi - 0.25, allow_nan=False)
# poles included: the sphere parametrisation must make them ordinary
polar_any = st.floats(0.0, math.pi, allow_nan=False)
small = st.floats(-0.15, 0.15, allow_nan=False)
# a clock case, a pose, a start within 0.15 rad of it and a noise seed
NEAR_TRUTH = given(case=st.sampled_from(sorted(SOLVERS)), az=st.tuples(angle, angle),
                   po=st.tuples(polar_any, polar_any), daz=st.tuples(small, small),
                   dpo=st.tuples(small, small), seed=st.integers(0, 2**32 - 1))


@SETTINGS
@NEAR_TRUTH
def test_starts_near_the_truth_converge_to_the_local_ml_solution(
        case: str, az: tuple[float, float], po: tuple[float, float],
        daz: tuple[float, float], dpo: tuple[float, float], seed: int) -> None:
    """Noise-free: from a start within 0.15 rad the exact pose is found (or, in the rare
    asynchronous frames with a second exact-fit basin nearby, another zero-cost pose)."""
    body = ARM.with_clock_case(case)
    s = SOLVERS[case]
    a = np.array(az)
    p = np.array(po)
    ranges, _ = frame(body, a, p, np.random.default_rng(seed), noise=False)
    res = s.solve(Measurements(ranges), Angles(a + np.array(daz), p + np.array(dpo)))
    assert res.valid.all()
    cost = reference_cost(body, ranges, res.angles.azimuth, res.angles.polar)
    err = np.abs(res.positions_m - positions(body, a, p)).max()
    # the second basin fits exactly too: zero cost up to the 1e-6 rad stop, not "close"
    assert err < 1e-6 or (case == "asynchronous" and cost < 1e-6), (err, cost)
    assert np.all(np.isfinite(res.covariance_m2))


@SETTINGS
@given(az=st.tuples(angle, angle), po=st.tuples(polar, polar),
       k=st.tuples(st.integers(-3, 3), st.integers(-3, 3)),
       flip=st.tuples(st.booleans(), st.booleans()), seed=st.integers(0, 2**32 - 1))
def test_angle_wrapping_of_the_start_does_not_matter(
        az: tuple[float, float], po: tuple[float, float], k: tuple[int, int],
        flip: tuple[bool, bool], seed: int) -> None:
    """(θ + 2πk, φ) and (θ + π, −φ) are the same direction: same solution, same output."""
    s = SOLVERS["asynchronous"]
    a = np.array(az)
    p = np.array(po)
    ranges, _ = frame(ARM, a, p, np.random.default_rng(seed))
    start = Angles(a + 0.05, p - 0.05)
    ref = s.solve(Measurements(ranges), start)
    a2 = start.azimuth + 2 * math.pi * np.array(k, dtype=float)
    p2 = start.polar.copy()
    for j in range(2):
        if flip[j]:
            a2[j] += math.pi
            p2[j] = -p2[j]
    np.testing.assert_allclose(unit_vectors(a2, p2), unit_vectors(start.azimuth, start.polar),
                               atol=1e-12)
    res = s.solve(Measurements(ranges), Angles(a2, p2))
    np.testing.assert_allclose(res.positions_m, ref.positions_m, atol=1e-9)
    assert np.all((res.angles.azimuth > -math.pi) & (res.angles.azimuth <= math.pi))
    assert np.all((res.angles.polar >= 0.0) & (res.angles.polar <= math.pi))


@SETTINGS
@given(az=st.tuples(angle, angle), po=st.tuples(polar, polar),
       start_az=st.tuples(angle, angle), start_u=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
       seed=st.integers(0, 2**32 - 1), drop=st.lists(st.integers(0, 7), max_size=4))
def test_any_start_and_missing_data_give_finite_flagged_results(
        az: tuple[float, float], po: tuple[float, float], start_az: tuple[float, float],
        start_u: tuple[float, float], seed: int, drop: list[int]) -> None:
    """Arbitrary starts and dropped ranges: never an exception, never a NaN pose; the cost
    never ends above the start's (LM only accepts decreasing steps)."""
    s = ProductionSolver(ARM, reinitialise=False)
    a = np.array(az)
    p = np.array(po)
    ranges, _ = frame(ARM, a, p, np.random.default_rng(seed))
    flat = ranges.ravel()
    flat[drop] = np.nan
    ranges = flat.reshape(ranges.shape)
    start = Angles(np.array(start_az), np.arccos(np.array(start_u)))
    res = s.solve(Measurements(ranges), start)
    assert np.all(np.isfinite(res.positions_m))
    assert np.all(np.isfinite(res.angles.azimuth)) and np.all(np.isfinite(res.angles.polar))
    c0 = reference_cost(ARM, ranges, start.azimuth, start.polar)
    c1 = reference_cost(ARM, ranges, res.angles.azimuth, res.angles.polar)
    assert c1 <= c0 * (1 + 1e-12) + 1e-12
    for j in range(2):
        if res.valid[j]:
            assert np.all(np.isfinite(res.covariance_m2[j]))


TIGHT = {case: ProductionSolver(ARM.with_clock_case(case), step_tol_rad=1e-12,
                                decrement_tol=1e-16, max_iterations=60)
         for case in SOLVERS}


@SETTINGS
@NEAR_TRUTH
def test_default_stop_is_close_to_the_fully_converged_minimum(
        case: str, az: tuple[float, float], po: tuple[float, float],
        daz: tuple[float, float], dpo: tuple[float, float], seed: int) -> None:
    """Noisy frames: stopping when the next step is predicted below 1e-6 rad (the
    contraction test) leaves the estimate within 1e-5 rad of the minimum the same start
    reaches with tight tolerances (measured: 99.7 % within 1e-6 rad, all within 5e-6)."""
    body = ARM.with_clock_case(case)
    a = np.array(az)
    p = np.array(po)
    ranges, _ = frame(body, a, p, np.random.default_rng(seed))
    start = Angles(a + np.array(daz), p + np.array(dpo))
    res = SOLVERS[case].solve(Measurements(ranges), start)
    ref = TIGHT[case].solve(Measurements(ranges), start)
    # a re-initialised or unobservable frame is another test's business (assume: hypothesis
    # fails the test if that filters out most examples, so it cannot pass vacuously)
    assume(res.status == "ok" and ref.status == "ok")
    limb = float(ARM.lengths.min())
    assert np.abs(res.positions_m - ref.positions_m).max() / limb < 1e-5
