"""The paper's Taylor-series method (solver.paper): faithful to eqs. 6-9, and its behaviour."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from solver_ref_helpers import CASES, arm, frame, random_pose, true_offsets, truth_positions

from solver.api import Angles, Measurements
from solver.body import Body, builtin_body
from solver.errors import SolverError
from solver.offsets import measurement_weights
from solver.paper import PaperSolver, iteration_rate, paper_iteration


def written_out_step(body: Body, d_hat: np.ndarray, present: np.ndarray,
                     theta: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 1, 6, 7, 8, 9 spelled out with scalar loops; missing measurements are dropped rows."""
    n_a, n_r = body.n_agents, body.n_anchors
    sigma2 = body.sigma_matrix**2
    R = body.anchor_positions
    # eq. 1, chained: S_j is the parent's trial position.
    A = np.zeros((n_a, 3))
    for j in range(n_a):
        S = body.base_points[j] if body.parent_index[j] < 0 else A[body.parent_index[j]]
        A[j] = S + body.lengths[j] * np.array(
            [np.cos(theta[j]) * np.sin(phi[j]), np.sin(theta[j]) * np.sin(phi[j]), np.cos(phi[j])])
    dist = np.array([[np.linalg.norm(R[i] - A[j]) for i in range(n_r)] for j in range(n_a)])
    # eq. 6: b'_k = d̄_k/γ̄_k − (1/γ̄_k) Σ ‖R_i − A'_j‖/σ²
    b = {}
    for k in range(body.n_groups):
        gamma_bar = d_bar = s = 0.0
        for j in range(n_a):
            if body.group_index[j] != k:
                continue
            for i in range(n_r):
                if present[j, i]:
                    gamma_bar += 1 / sigma2[j, i]
                    d_bar += d_hat[j, i] / sigma2[j, i]
                    s += dist[j, i] / sigma2[j, i]
        b[k] = d_bar / gamma_bar - s / gamma_bar
    rows, z, w = [], [], []
    for j in range(n_a):
        for i in range(n_r):
            if not present[j, i]:
                continue
            unit = (A[j] - R[i]) / dist[j, i]
            a_theta = unit @ (body.lengths[j] * np.array(
                [-np.sin(theta[j]) * np.sin(phi[j]), np.cos(theta[j]) * np.sin(phi[j]), 0.0]))
            a_phi = unit @ (body.lengths[j] * np.array(
                [np.cos(theta[j]) * np.cos(phi[j]), np.sin(theta[j]) * np.cos(phi[j]),
                 -np.sin(phi[j])]))
            row = np.zeros(2 * n_a)
            row[2 * j], row[2 * j + 1] = a_theta, a_phi
            rows.append(row)
            k = body.group_index[j]
            d_tilde = d_hat[j, i] - (b[k] if k >= 0 else 0.0)
            z.append(d_tilde - dist[j, i])
            w.append(1 / sigma2[j, i])
    Gam, zv, Winv = np.array(rows), np.array(z), np.diag(w)
    delta = np.linalg.solve(Gam.T @ Winv @ Gam, Gam.T @ Winv @ zv)  # eq. 9
    return theta + delta[0::2], phi + delta[1::2]


@pytest.mark.parametrize("case", [*CASES, "partial_full_body"])
@pytest.mark.parametrize("drop", [False, True])
def test_paper_iteration_equals_written_out_equations(case: str, drop: bool) -> None:
    rng = np.random.default_rng(11)
    body = (builtin_body("full_body") if case == "partial_full_body" else arm(case))
    pose = random_pose(rng, body.n_agents)
    meas = frame(body, pose, rng, true_offsets(body, rng))
    present = np.ones((body.n_agents, body.n_anchors), dtype=bool)
    ranges = meas.ranges_m.copy()
    if drop:
        present[0, 1] = False
        ranges[0, 1] = np.nan
    ranges_f, weights = measurement_weights(body, Measurements(ranges))
    th = pose.azimuth + rng.normal(0, 0.3, body.n_agents)
    ph = pose.polar + rng.normal(0, 0.3, body.n_agents)
    th_ref, ph_ref = th.copy(), ph.copy()
    for _ in range(6):
        step = paper_iteration(body.anchor_positions, body.base_points, body.parent_index,
                               body.lengths, body.group_index, body.n_groups, ranges_f, weights,
                               th, ph)
        th, ph = step.azimuth, step.polar
        th_ref, ph_ref = written_out_step(body, ranges, present, th_ref, ph_ref)
        np.testing.assert_allclose(th, th_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ph, ph_ref, rtol=0, atol=1e-9)


def test_solver_runs_the_same_iterations_as_paper_iteration() -> None:
    body = arm("asynchronous")
    rng = np.random.default_rng(5)
    pose = random_pose(rng, 2)
    meas = frame(body, pose, rng, true_offsets(body, rng))
    start = Angles(pose.azimuth + 0.2, pose.polar - 0.1)
    ranges, weights = measurement_weights(body, meas)
    th, ph = start.azimuth, start.polar
    for _ in range(7):
        s = paper_iteration(body.anchor_positions, body.base_points, body.parent_index,
                            body.lengths, body.group_index, body.n_groups, ranges, weights, th, ph)
        th, ph = s.azimuth, s.polar
    res = PaperSolver(body, max_iterations=7).solve(meas, start)
    assert res.iterations == 7 and not res.converged and res.status == "max_iterations"
    expected = truth_positions(body, Angles(th, ph))
    np.testing.assert_allclose(res.positions_m, expected, atol=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_noise_free_from_near_truth_recovers_exact_pose(case: str) -> None:
    body = arm(case)
    rng = np.random.default_rng(2)
    solver = PaperSolver(body, max_iterations=20000, step_tol_rad=1e-12)
    done = 0
    while done < 4:
        pose = random_pose(rng, 2, margin_rad=0.4)
        if iteration_rate(body, pose) > 0.99:
            continue  # truth repels (or nearly) the paper iteration there; tested below
        done += 1
        offs = true_offsets(body, rng)
        res = solver.solve(frame(body, pose, None, offs),
                           Angles(pose.azimuth + 0.003, pose.polar - 0.003))
        assert res.converged and res.status == "ok"
        np.testing.assert_allclose(res.positions_m, truth_positions(body, pose), atol=1e-8)
        for k, name in enumerate(body.groups):
            assert res.offsets_m[name] == pytest.approx(offs[k], abs=1e-8)
        assert res.valid.all() and res.residual_rms_m < 1e-8


def test_iteration_rate_reproduces_the_three_regimes() -> None:
    rng = np.random.default_rng(0)
    poses = [random_pose(rng, 2) for _ in range(200)]
    rates = {c: np.array([iteration_rate(arm(c), p) for p in poses]) for c in CASES}
    assert np.max(rates["synchronous"]) < 1e-6  # nilpotent error map: 2-step convergence
    assert 0.8 < np.median(rates["group"]) < 1.0 and np.mean(rates["group"] > 1) > 0.01
    assert 0.9 < np.median(rates["asynchronous"]) < 1.0


def test_truth_repels_the_paper_iteration_where_the_rate_exceeds_one() -> None:
    body = arm("group")
    rng = np.random.default_rng(6)
    pose = random_pose(rng, 2)
    while iteration_rate(body, pose) < 1.05:
        pose = random_pose(rng, 2)
    res = PaperSolver(body, max_iterations=300).solve(
        frame(body, pose, None, true_offsets(body, rng)),
        Angles(pose.azimuth + 1e-4, pose.polar - 1e-4))
    err = np.max(np.linalg.norm(res.positions_m - truth_positions(body, pose), axis=1))
    assert err > 1e-3  # moved away from the exact solution it started next to


def _median_iterations(case: str, n: int = 12) -> float:
    body = arm(case)
    rng = np.random.default_rng(8)
    solver = PaperSolver(body, max_iterations=400)
    its = []
    for _ in range(n):
        pose = random_pose(rng, 2, margin_rad=0.4)
        res = solver.solve(frame(body, pose, rng, true_offsets(body, rng)),
                           Angles(pose.azimuth + 0.05, pose.polar + 0.05))
        its.append(res.iterations)
    return float(np.median(its))


def test_offset_subtraction_converges_slowly_in_non_synchronous_cases() -> None:
    # The notes: from 0.05 rad the synchronous case converges in a handful of Gauss-Newton
    # steps, the group and asynchronous cases only linearly (tens to hundreds).
    sync = _median_iterations("synchronous")
    assert sync <= 10
    for case in ("group", "asynchronous"):
        assert _median_iterations(case) >= 3 * sync


def test_convergence_is_linear_in_the_asynchronous_case() -> None:
    body = arm("asynchronous")
    rng = np.random.default_rng(21)
    pose = random_pose(rng, 2, margin_rad=0.5)
    meas = frame(body, pose, rng, true_offsets(body, rng))
    ranges, weights = measurement_weights(body, meas)
    th, ph = pose.azimuth + 0.05, pose.polar + 0.05
    norms = []
    for _ in range(60):
        s = paper_iteration(body.anchor_positions, body.base_points, body.parent_index,
                            body.lengths, body.group_index, body.n_groups, ranges, weights, th, ph)
        th, ph = s.azimuth, s.polar
        norms.append(np.max(np.abs(s.delta)))
    ratios = np.array(norms[31:60]) / np.array(norms[30:59])
    # Linear: successive steps shrink by a roughly constant factor well away from 0 (quadratic)
    # and below 1 (convergent).
    assert 0.3 < np.median(ratios) < 1.0
    assert np.ptp(ratios[-10:]) < 0.1


def test_missing_agent_is_flagged_and_others_still_solved() -> None:
    body = arm("synchronous")
    rng = np.random.default_rng(4)
    pose = random_pose(rng, 2)
    meas = frame(body, pose)
    r = meas.ranges_m.copy()
    r[1, :] = np.nan
    res = PaperSolver(body).solve(Measurements(r), Angles(pose.azimuth + 0.01, pose.polar))
    assert res.valid.tolist() == [True, False]
    assert res.status == "unobservable" and not res.converged
    assert np.all(np.isfinite(res.positions_m)) and np.all(np.isfinite(res.angles.azimuth))
    np.testing.assert_allclose(res.positions_m[0], truth_positions(body, pose)[0], atol=1e-9)
    assert np.all(np.isinf(res.covariance_m2[1]))


def test_missing_elbow_invalidates_the_wrist_too() -> None:
    body = arm("asynchronous")
    r = frame(body, random_pose(np.random.default_rng(1), 2)).ranges_m.copy()
    r[0, :] = np.nan
    res = PaperSolver(body).solve(Measurements(r))
    assert not res.valid.any() and res.status == "unobservable"
    assert np.all(np.isfinite(res.positions_m))


def test_all_missing_and_nonfinite_inputs_never_raise() -> None:
    body = arm("group")
    n = (body.n_agents, body.n_anchors)
    for ranges in (np.full(n, np.nan), np.full(n, np.inf)):
        res = PaperSolver(body).solve(Measurements(ranges))
        assert not res.valid.any() and np.all(np.isfinite(res.positions_m))
    q = np.zeros(n, dtype=np.uint8)
    res = PaperSolver(body).solve(Measurements(np.ones(n), quality=q))
    assert not res.valid.any()


def test_nan_initial_angle_falls_back_to_cold_guess_for_that_agent() -> None:
    """A NaN in one agent's start is replaced by the cold guess for that agent only: the
    same as starting there explicitly, with the other agent's start kept."""
    from solver.paper import FIXED_GUESS_RAD

    body = arm("synchronous")
    pose = random_pose(np.random.default_rng(9), 2)
    s = PaperSolver(body, cold_start="fixed", max_iterations=3)
    res = s.solve(frame(body, pose), Angles(np.array([np.nan, 0.0]), np.array([1.0, 1.0])))
    explicit = s.solve(frame(body, pose), Angles(np.array([FIXED_GUESS_RAD[0], 0.0]),
                                                 np.array([FIXED_GUESS_RAD[1], 1.0])))
    assert np.all(np.isfinite(res.positions_m))
    np.testing.assert_array_equal(res.positions_m, explicit.positions_m)
    # and not the same as replacing both agents' starts
    both = s.solve(frame(body, pose), None)
    assert not np.array_equal(res.positions_m, both.positions_m)


def test_start_exactly_at_a_pole_is_flagged_not_raised() -> None:
    # At φ = 0 the θ column of Γ_j is zero: the 2×2 block is singular and the paper's
    # step is undefined; the agent is frozen and reported, without NaN.
    body = arm("synchronous")
    pose = random_pose(np.random.default_rng(3), 2)
    res = PaperSolver(body, max_iterations=5).solve(
        frame(body, pose), Angles(np.array([0.3, 0.2]), np.array([0.0, 1.0])))
    assert not res.valid[0] and not res.valid[1]
    assert np.all(np.isfinite(res.positions_m))


def test_bad_shapes_and_options_raise_solver_error() -> None:
    body = arm("synchronous")
    with pytest.raises(SolverError, match="ranges_m"):
        PaperSolver(body).solve(Measurements(np.zeros((3, 4))))
    with pytest.raises(SolverError, match="initial"):
        PaperSolver(body).solve(Measurements(np.ones((2, 4))), Angles(np.zeros(3), np.zeros(3)))
    with pytest.raises(SolverError, match="max_iterations"):
        PaperSolver(body, max_iterations=0)
    with pytest.raises(SolverError, match="cold_start"):
        PaperSolver(body, cold_start="x")  # type: ignore[arg-type]


def test_cold_start_is_seeded() -> None:
    body = arm("asynchronous")
    meas = frame(body, random_pose(np.random.default_rng(0), 2))
    a = PaperSolver(body, seed=3, max_iterations=4).solve(meas)
    b = PaperSolver(body, seed=3, max_iterations=4).solve(meas)
    np.testing.assert_array_equal(a.positions_m, b.positions_m)
    # and the seed is used: another one starts elsewhere (4 iterations do not converge)
    c = PaperSolver(body, seed=4, max_iterations=4).solve(meas)
    assert not np.array_equal(a.positions_m, c.positions_m)


@settings(max_examples=40, deadline=None)
@given(
    case=st.sampled_from(CASES),
    az=st.lists(st.floats(-np.pi, np.pi), min_size=2, max_size=2),
    po=st.lists(st.floats(0.1, np.pi - 0.1), min_size=2, max_size=2),
    offs=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
)
def test_truth_is_a_fixed_point_of_the_iteration(case: str, az: list[float], po: list[float],
                                                 offs: list[float]) -> None:
    body = arm(case)
    pose = Angles(np.array(az), np.array(po))
    ranges, weights = measurement_weights(
        body, frame(body, pose, None, np.array(offs[: body.n_groups])))
    s = paper_iteration(body.anchor_positions, body.base_points, body.parent_index, body.lengths,
                        body.group_index, body.n_groups, ranges, weights, pose.azimuth, pose.polar)
    assert np.max(np.abs(s.delta)) < 1e-9
    np.testing.assert_allclose(s.offsets_m, offs[: body.n_groups], atol=1e-9)
