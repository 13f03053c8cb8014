"""Production solver: compiled Jacobian and normal equations, exact recovery, edge cases."""

from __future__ import annotations

import math
import sys
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from solver_prod_helpers import (
    frame,
    perturb,
    random_pose,
    reference_cost,
    reference_position_cov,
)

from solver.api import Angles, Measurements
from solver.body import Agent, Anchor, Body, Joint, builtin_body
from solver.errors import ShapeError
from solver.kinematics import (
    angles_from_vectors,
    distances,
    group_matrix,
    positions,
    range_jacobian,
    unit_vectors,
)
from solver.ml import MlSolver, ml_cost
from solver.production import ProductionSolver

CASES = ("synchronous", "group", "partial", "asynchronous")
NO_STEP = np.zeros(64)  # a zero step for normal_equations' acceleration term


def _diagnostics() -> Any:
    """The kernels' test entry points (imported here: importing numba costs ~0.3 s)."""
    from solver.kernels import diagnostics

    return diagnostics


@pytest.fixture(scope="module")
def arm() -> Body:
    return builtin_body("paper_arm")


@pytest.fixture(scope="module")
def full() -> Body:
    return builtin_body("full_body")


def _weights(body: Body, ranges: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(ranges), 1.0 / body.sigma_matrix ** 2, 0.0)


def _tangent_parts(body: Body, ranges: np.ndarray, az: np.ndarray, po: np.ndarray,
                   E: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(J_δ, W, P, r) from solver.kinematics: the range Jacobian in tangent coordinates
    (chain rule through E), the weights, the offset projection and the residuals."""
    J = range_jacobian(body, az, po)
    st, ct, sp, cp = np.sin(az), np.cos(az), np.sin(po), np.cos(po)
    du_dt = np.stack([-st * sp, ct * sp, np.zeros_like(az)], axis=-1)
    du_dp = np.stack([ct * cp, st * cp, -sp], axis=-1)
    Jd = np.empty_like(J)
    for b in range(body.n_agents):
        M = E[b] @ np.stack([du_dt[b], du_dp[b]], axis=1)  # dδ/d(θ, φ), 2×2
        Jd[:, 2 * b:2 * b + 2] = J[:, 2 * b:2 * b + 2] @ np.linalg.inv(M)
    w = _weights(body, ranges).ravel()
    r = np.nan_to_num(ranges - distances(body, positions(body, az, po))).ravel()
    G = group_matrix(body)
    W = np.diag(w)
    P = np.eye(len(w))
    if G.shape[1]:
        P = P - G @ np.linalg.pinv(G.T @ W @ G) @ G.T @ W
    return Jd, W, P, r


def _tangent_reference(body: Body, ranges: np.ndarray, az: np.ndarray, po: np.ndarray,
                       E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H = J_δᵀ W P J_δ and g = J_δᵀ W P r from solver.kinematics via the chain rule."""
    Jd, W, P, r = _tangent_parts(body, ranges, az, po, E)
    return Jd.T @ W @ P @ Jd, Jd.T @ W @ P @ r


def _moved(U: np.ndarray, E: np.ndarray, d: np.ndarray) -> np.ndarray:
    """U moved by the tangent step d (two columns per agent) through the exponential map."""
    out = U.copy()
    for b in range(U.shape[0]):
        v = d[2 * b] * E[b, 0] + d[2 * b + 1] * E[b, 1]
        t = np.linalg.norm(v)
        if t > 0:
            out[b] = np.cos(t) * U[b] + np.sin(t) * v / t
    return out


def _comp_params(solver: ProductionSolver, c: int) -> tuple[np.ndarray, np.ndarray]:
    pb = solver._packed
    agents = pb.comp_agents[pb.comp_ptr[c]:pb.comp_ptr[c + 1]]
    glob = np.ravel([[2 * a, 2 * a + 1] for a in agents])
    loc = np.ravel([[2 * pb.loc[a], 2 * pb.loc[a] + 1] for a in agents])
    return glob, loc


def _perturbed_frame(name: str, case: str, seed: int) -> tuple[
        Body, np.ndarray, Angles, ProductionSolver, np.ndarray, np.random.Generator]:
    """A noisy frame of a random pose, a start 0.2 rad from it (also as unit vectors),
    a solver for the body, and the generator for more draws."""
    body = builtin_body(name).with_clock_case(case)
    rng = np.random.default_rng(seed)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng)
    start = perturb(az, po, rng, 0.2)
    return (body, ranges, start, ProductionSolver(body),
            unit_vectors(start.azimuth, start.polar), rng)


@pytest.mark.parametrize("name", ["paper_arm", "full_body"])
@pytest.mark.parametrize("case", CASES)
def test_compiled_normal_equations_match_kinematics_reference(name: str, case: str) -> None:
    body, ranges, start, s, U, _rng = _perturbed_frame(name, case, 11)
    k = _diagnostics()
    pb = s._packed
    n_comp = len(pb.comp_ptr) - 1
    E_all = np.zeros((body.n_agents, 2, 3))
    parts = []
    for c in range(n_comp):
        H, g, _cost, E, _ = k.normal_equations(s.kernel_setup.body, ranges,
                                               _weights(body, ranges), U, c, NO_STEP)
        members = pb.comp_agents[pb.comp_ptr[c]:pb.comp_ptr[c + 1]]
        E_all[members] = E[members]
        parts.append((c, H, g))
    H_ref, g_ref = _tangent_reference(body, ranges, start.azimuth, start.polar, E_all)
    for c, H, g in parts:
        glob, loc = _comp_params(s, c)
        np.testing.assert_allclose(H[np.ix_(loc, loc)], H_ref[np.ix_(glob, glob)],
                                   atol=1e-9 * np.abs(H_ref).max(), rtol=1e-9)
        np.testing.assert_allclose(g[loc], g_ref[glob], atol=1e-9 * np.abs(g_ref).max() + 1e-12)
    # cross-component blocks of the reference vanish: components really are independent
    for c in range(n_comp):
        glob, _ = _comp_params(s, c)
        others = np.setdiff1d(np.arange(2 * body.n_agents), glob)
        assert np.abs(H_ref[np.ix_(glob, others)]).max(initial=0.0) < 1e-9 * np.abs(H_ref).max()
    # the projected cost of the whole body is the dense definition
    total = 0.0
    for c in range(len(s._packed.comp_ptr) - 1):
        total += k.normal_equations(s.kernel_setup.body, ranges, _weights(body, ranges), U, c,
                                    NO_STEP)[2]
    assert total == pytest.approx(reference_cost(body, ranges, start.azimuth, start.polar),
                                  rel=1e-10)


def test_chain_jacobian_matches_finite_differences_on_the_sphere(arm: Body) -> None:
    """The gradient g = JᵀWPr is −½ ∂cost/∂δ, with δ applied by the exponential map; at a
    noise-free solution the Hessian of the cost is 2H. Wrist rows carry the elbow terms."""
    body = arm.with_clock_case("group")
    rng = np.random.default_rng(5)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng, noise=False)
    s = ProductionSolver(body)
    k = _diagnostics()

    def cost_at(U: np.ndarray) -> float:
        a, p = angles_from_vectors(U)
        return reference_cost(body, ranges, a, p)

    start = perturb(az, po, rng, 0.3)
    U = unit_vectors(start.azimuth, start.polar)
    H, g, _, E, _ = k.normal_equations(s.kernel_setup.body, ranges, _weights(body, ranges), U, 0,
                                        NO_STEP)
    h = 1e-6
    for p in range(4):
        e = np.zeros(4)
        e[p] = h
        fd = (cost_at(_moved(U, E, e)) - cost_at(_moved(U, E, -e))) / (2 * h)
        assert fd == pytest.approx(-2.0 * g[p], rel=1e-5, abs=1e-3)
    # the elbow's columns of the wrist rows are non-zero: full chain, not block-diagonal
    assert abs(H[0:2, 2:4]).max() > 1e-3 * abs(H).max()
    # Hessian of the cost at the exact solution = 2 H (zero residual)
    U0 = unit_vectors(az, po)
    H0, _, c0, E0, _ = k.normal_equations(s.kernel_setup.body, ranges, _weights(body, ranges), U0,
                                           0, NO_STEP)
    assert c0 < 1e-16
    h = 1e-4
    for p in range(4):
        for q in range(4):
            ep = np.zeros(4)
            eq = np.zeros(4)
            ep[p] = h
            eq[q] = h
            fd = (cost_at(_moved(U0, E0, ep + eq)) - cost_at(_moved(U0, E0, ep - eq))
                  - cost_at(_moved(U0, E0, eq - ep))
                  + cost_at(_moved(U0, E0, -ep - eq))) / (4 * h * h)
            assert fd == pytest.approx(2.0 * H0[p, q], rel=2e-3, abs=2e-3 * abs(H0).max())


@pytest.mark.parametrize("name", ["paper_arm", "full_body"])
@pytest.mark.parametrize("case", CASES)
def test_geodesic_acceleration_is_the_residuals_second_derivative(name: str, case: str) -> None:
    """accel_comp's Jᵀ W P c: c the second derivative of the residuals along the curve
    t ↦ exp(tδ) (central differences of solver.kinematics), for every component."""
    body, ranges, start, s, U, rng = _perturbed_frame(name, case, 11)
    k = _diagnostics()
    pb = s._packed
    for c in range(len(pb.comp_ptr) - 1):
        glob, loc = _comp_params(s, c)
        d_loc = np.zeros(64)
        d_loc[loc] = rng.normal(0.0, 0.1, len(loc))
        _H, _g, _cost, E, rhs = k.normal_equations(s.kernel_setup.body, ranges,
                                                   _weights(body, ranges), U, c, d_loc)
        d = np.zeros(2 * body.n_agents)
        d[glob] = d_loc[loc]
        Jd, W, P, _r = _tangent_parts(body, ranges, start.azimuth, start.polar, E)
        h = 1e-4

        def resid(t: float, d: np.ndarray = d, E: np.ndarray = E) -> np.ndarray:
            a, p = angles_from_vectors(_moved(U, E, t * d))
            return np.nan_to_num(ranges - distances(body, positions(body, a, p))).ravel()

        c_fd = (resid(h) - 2.0 * resid(0.0) + resid(-h)) / h**2
        ref = (Jd.T @ W @ P @ c_fd)[glob]
        np.testing.assert_allclose(rhs[loc], ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
        assert np.abs(ref).max() > 0.0


@pytest.mark.parametrize("name", ["paper_arm", "full_body"])
@pytest.mark.parametrize("case", CASES)
def test_noise_free_frames_recover_pose_and_offsets_exactly(name: str, case: str) -> None:
    body = builtin_body(name).with_clock_case(case)
    rng = np.random.default_rng(zlib.crc32(f"{name}-{case}".encode()))
    # Exactness needs tight tolerances: the defaults stop within ~1e-7 rad of the minimum.
    s = ProductionSolver(body, step_tol_rad=1e-10, decrement_tol=1e-20)
    for _ in range(3):
        az, po = random_pose(body, rng)
        ranges, offs = frame(body, az, po, rng, noise=False)
        truth = positions(body, az, po)
        for start in (perturb(az, po, rng, 0.15), None):
            res = s.solve(Measurements(ranges_m=ranges), start)
            assert res.status == "ok", res.status
            assert res.valid.all() and res.converged
            np.testing.assert_allclose(res.positions_m, truth, atol=1e-8)
            for gname, true in zip(body.groups, offs, strict=True):
                assert res.offsets_m[gname] == pytest.approx(true, abs=1e-8)
            assert res.residual_rms_m < 1e-8


def test_covariance_is_the_projected_fisher_bound(full: Body) -> None:
    body = full
    rng = np.random.default_rng(3)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng, noise=False)
    res = ProductionSolver(body).solve(Measurements(ranges), perturb(az, po, rng, 0.01))
    ref = reference_position_cov(body, az, po)
    np.testing.assert_allclose(res.covariance_m2, ref, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("polar", [0.0, math.pi])
@pytest.mark.parametrize("case", ["synchronous", "asynchronous"])
def test_poles_are_not_singular(arm: Body, polar: float, case: str) -> None:
    body = arm.with_clock_case(case)
    az = np.array([0.7, -2.0])
    po = np.array([polar, 1.0])
    ranges, _ = frame(body, az, po, noise=False)
    # Exactness needs tight tolerances: the defaults stop within ~1e-7 rad of the minimum.
    s = ProductionSolver(body, step_tol_rad=1e-10, decrement_tol=1e-20)
    # start exactly at the pole, and truth at the pole from elsewhere
    for start in (Angles(np.array([0.0, -1.9]), np.array([polar, 1.05])),
                  Angles(np.array([2.5, -2.1]), np.array([abs(polar - 0.3), 0.9]))):
        res = s.solve(Measurements(ranges), start)
        assert res.valid.all() and res.status == "ok"
        np.testing.assert_allclose(res.positions_m, positions(body, az, po), atol=1e-8)
        assert res.angles.polar[0] == pytest.approx(polar, abs=1e-6)
        assert np.all(np.isfinite(res.covariance_m2))


def test_published_angles_are_wrapped(arm: Body) -> None:
    body = arm
    az = np.array([math.pi - 1e-3, -math.pi + 1e-3])
    po = np.array([0.5, 2.5])
    ranges, _ = frame(body, az, po, noise=False)
    # starts given far outside the principal ranges (same directions)
    start = Angles(az + np.array([4 * math.pi, -6 * math.pi]), -po)  # φ → −φ, θ unchanged
    start = Angles(start.azimuth + math.pi, start.polar)  # …and θ + π: the same unit vectors
    res = ProductionSolver(body).solve(Measurements(ranges), start)
    assert np.all((res.angles.azimuth > -math.pi) & (res.angles.azimuth <= math.pi))
    assert np.all((res.angles.polar >= 0) & (res.angles.polar <= math.pi))
    np.testing.assert_allclose(res.positions_m, positions(body, az, po), atol=1e-7)


def test_collinear_anchors_make_agents_unobservable_not_a_crash() -> None:
    # anchors and the joint on one line: every rotation about it leaves all ranges unchanged,
    # so one direction of the limb is unobservable everywhere (rank 1 of 2)
    body = Body(
        name="line",
        anchors=tuple(Anchor(f"R{i}", (0.1 * i - 0.15, 0.0, 0.0)) for i in range(4)),
        joints=(Joint("s", (0.0, 0.0, 0.0)),),
        agents=(Agent("e", 1, 0.3, "s", "anchors"),),
    )
    az, po = np.array([1.0]), np.array([1.0])
    ranges, _ = frame(body, az, po, noise=False)
    res = ProductionSolver(body).solve(Measurements(ranges), Angles(az + 0.1, po - 0.1))
    assert not res.valid[0]
    assert res.status == "unobservable" and not res.converged
    assert np.all(np.isfinite(res.positions_m)) and np.all(np.isfinite(res.angles.azimuth))
    assert np.isinf(res.covariance_m2[0, 0, 0])


def test_missing_measurements(arm: Body) -> None:
    body = arm.with_clock_case("asynchronous")
    rng = np.random.default_rng(8)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng, noise=False)
    truth = positions(body, az, po)
    # zero degrees of freedom for the wrist below: its weakest direction is so flat that the
    # default decrement test (0.001 σ) may stop µm from the noise-free truth; a tighter
    # decrement makes "exact" checkable at 1 µm
    s = ProductionSolver(body, decrement_tol=1e-12)
    start = perturb(az, po, rng, 0.05)
    # one anchor missing for the wrist: 3 ranges for 2 angles + 1 offset — still determined
    r = ranges.copy()
    r[1, 2] = np.nan
    res = s.solve(Measurements(r), start)
    assert res.valid.all()
    np.testing.assert_allclose(res.positions_m, truth, atol=1e-6)
    # two missing: wrist unobservable, elbow fine
    r[1, 0] = np.inf
    res = s.solve(Measurements(r), start)
    assert res.valid.tolist() == [True, False]
    assert res.status == "unobservable"
    np.testing.assert_allclose(res.positions_m[0], truth[0], atol=1e-6)
    # a whole agent missing
    r = ranges.copy()
    r[1, :] = np.nan
    res = s.solve(Measurements(r), start)
    assert res.valid.tolist() == [True, False]
    assert math.isnan(res.offsets_m["wrist"])
    r = ranges.copy()
    r[0, :] = np.nan  # elbow missing: the wrist's 4 ranges cannot fix 4 angles + 1 offset
    res = s.solve(Measurements(r), start)
    assert res.valid.tolist() == [False, False]
    for rr in (r, np.full_like(r, np.nan)):
        res = s.solve(Measurements(rr), None)
        assert not res.valid.any()
        assert np.all(np.isfinite(res.positions_m))
    assert s.solve(Measurements(np.full_like(r, np.nan)), start).status == "no_data"
    # quality 0 means "not received" even with a finite range
    q = np.full(ranges.shape, 255, dtype=np.uint8)
    q[1, :2] = 0
    res = s.solve(Measurements(ranges, quality=q), start)
    assert res.valid.tolist() == [True, False]


def test_non_finite_input_is_flagged_not_raised(arm: Body) -> None:
    body = arm
    rng = np.random.default_rng(9)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng)
    s = ProductionSolver(body)
    bad = ranges.copy()
    bad[0, :] = [np.inf, -np.inf, np.nan, np.inf]
    res = s.solve(Measurements(bad), Angles(az, po))
    assert not res.valid[0] and np.all(np.isfinite(res.angles.polar))
    # a non-finite start is a cold start
    res = s.solve(Measurements(ranges), Angles(np.array([np.nan, 0.0]), np.array([1.0, np.inf])))
    assert res.valid.all() and res.status in ("ok", "max_iterations")
    # bad σ overrides mark measurements unusable
    sig = body.sigma_matrix.copy()
    sig[1, :] = [0.0, -1.0, np.nan, 0.0]
    res = s.solve(Measurements(ranges, sigma_m=sig), Angles(az, po))
    assert res.valid.tolist() == [True, False]
    # any memory layout or float dtype gives the same answer (and no recompilation)
    ref = s.solve(Measurements(ranges), Angles(az, po))
    odd = s.solve(Measurements(np.asfortranarray(ranges)),
                  Angles(az.astype(np.float32)[::-1][::-1], np.asfortranarray(po)))
    np.testing.assert_allclose(odd.positions_m, ref.positions_m, atol=1e-6)
    with pytest.raises(ShapeError, match="ranges_m: shape"):
        s.solve(Measurements(ranges[:, :3]), None)
    with pytest.raises(ShapeError, match="initial"):
        s.solve(Measurements(ranges), Angles(az[:1], po[:1]))


@pytest.mark.parametrize("case", ["group", "asynchronous"])
def test_lm_never_increases_the_cost_from_poor_starts(arm: Body, case: str) -> None:
    body = arm.with_clock_case(case)
    rng = np.random.default_rng(21)
    s = ProductionSolver(body)
    k = _diagnostics()
    w = None
    for _ in range(30):
        az, po = random_pose(body, rng)
        ranges, _ = frame(body, az, po, rng)
        w = _weights(body, ranges)
        U = unit_vectors(rng.uniform(-np.pi, np.pi, 2), np.arccos(rng.uniform(-1, 1, 2)))
        c0 = k.normal_equations(s.kernel_setup.body, ranges, w, U, 0, NO_STEP)[2]
        trace, it, _conv = k.lm_trace(s.kernel_setup.body, s.kernel_setup.settings, ranges, w, U, 0,
                                      100)
        t = np.concatenate([[c0], trace[:it]])
        assert np.all(np.diff(t) <= 1e-12 * t[:-1] + 1e-300), t
        assert np.all(np.isfinite(U)) and np.allclose(np.linalg.norm(U, axis=1), 1.0)


def test_warm_start_converges_in_few_iterations(full: Body) -> None:
    body = full
    rng = np.random.default_rng(4)
    s = ProductionSolver(body)
    its = []
    for _ in range(10):
        az, po = random_pose(body, rng)
        ranges, _ = frame(body, az, po, rng)
        first = s.solve(Measurements(ranges), perturb(az, po, rng, 0.02))
        its.append(first.iterations)
        # within a few times each agent's Cramér-Rao RMS bound (≈ 1 cm): another basin
        # is tens of cm off (measured worst over 4 seeds: 3.1 × the bound per coordinate)
        from solver.crlb import crlb

        bound = crlb(body, Angles(az, po)).rmse_bound_m
        err = np.abs(first.positions_m - positions(body, az, po)).max(axis=1)
        assert np.all(err <= 5 * bound), (err, bound)
        # re-solving from a tightly converged solution: one or two confirming steps
        tight = s.solve(Measurements(ranges), first.angles, max_iterations=500)
        again = s.solve(Measurements(ranges), tight.angles)
        assert again.iterations <= 2
        np.testing.assert_allclose(again.positions_m, tight.positions_m, atol=1e-5)
    assert np.median(its) <= 6


def test_tracked_stop_is_at_the_minimum_on_long_chains(full: Body) -> None:
    """The accuracy bench's tracked full body (its smooth 100 Hz motion and noisy frames,
    each frame started from the previous estimate, 0.1-0.4 rad away; chains of three
    limbs): every estimate is a minimum of the cost — the ML reference refined from it
    (scipy, independent code) finds nothing lower. A convergence test judged on the
    accelerated move instead of the step once settled up to 7 mm (χ² 5.7) short on the
    right hand and wrist in frames 6, 38, 44 and 47, tight tolerances included."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_solver_accuracy import frames_for, smooth_motion

    rng = np.random.default_rng([1, 3])
    poses = smooth_motion(full, 50, rng)
    frames = frames_for(full, poses, rng)
    s = ProductionSolver(full)
    ml = MlSolver(full, global_search=False)
    w = 1.0 / full.sigma_matrix**2
    start = None
    for k, m in enumerate(frames):
        res = s.solve(m, start)
        a = res.angles
        ref = ml.solve(m, a).angles
        excess = (ml_cost(full, m.ranges_m, w, a.azimuth, a.polar)
                  - ml_cost(full, m.ranges_m, w, ref.azimuth, ref.polar))
        assert excess < 1e-6, (k, excess)
        start = a


def test_lost_track_is_reinitialised(arm: Body) -> None:
    """A warm start in a wrong basin (e.g. a mirror image) fails the χ² test and the global
    search recovers the right pose; without the test the solver stays in the wrong basin."""
    body = arm.with_clock_case("synchronous")
    rng = np.random.default_rng(2)
    plain = ProductionSolver(body, reinitialise=False)
    guarded = ProductionSolver(body)
    found = 0
    for _ in range(200):
        az, po = random_pose(body, rng)
        ranges, _ = frame(body, az, po, rng)
        start = Angles(rng.uniform(-np.pi, np.pi, 2), np.arccos(rng.uniform(-1, 1, 2)))
        stuck = plain.solve(Measurements(ranges), start)
        if np.abs(stuck.positions_m - positions(body, az, po)).max() < 0.05:
            continue
        if not stuck.chi2_per_dof > 10.0:
            continue
        found += 1
        res = guarded.solve(Measurements(ranges), start)
        assert res.status == "reinitialised"
        np.testing.assert_allclose(res.positions_m, positions(body, az, po), atol=0.03)
        assert res.chi2_per_dof < stuck.chi2_per_dof
        if found == 3:
            break
    assert found >= 1


def test_huber_and_quality_resist_a_multipath_outlier(full: Body) -> None:
    body = full.with_clock_case("synchronous")
    rng = np.random.default_rng(6)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng)
    bad = ranges.copy()
    bad[1, 3] += 0.15  # a 15 cm excess delay on one wrist range
    truth = positions(body, az, po)
    start = perturb(az, po, rng, 0.02)
    err = {}
    q = np.full(ranges.shape, 255, dtype=np.uint8)
    q[1, 3] = 10
    for robust in (None, "huber", "quality"):
        res = ProductionSolver(body, robust=robust).solve(
            Measurements(bad, quality=q if robust == "quality" else None), start)
        err[robust] = float(np.linalg.norm(res.positions_m[1] - truth[1]))
    assert err["huber"] < 0.5 * err[None]
    assert err["quality"] < 0.5 * err[None]


def test_deadline_in_the_past_returns_best_estimate_flagged(arm: Body) -> None:
    import time

    rng = np.random.default_rng(1)
    az, po = random_pose(arm, rng)
    ranges, _ = frame(arm, az, po, rng)
    s = ProductionSolver(arm)
    start = perturb(az, po, rng, 0.1)
    res = s.solve(Measurements(ranges), start, deadline=time.perf_counter() - 1.0)
    assert res.status == "deadline" and res.iterations == 0 and not res.converged
    np.testing.assert_allclose(res.angles.polar, np.clip(start.polar, 0, np.pi), atol=1e-12)
    # a generous deadline gives the undeadlined answer
    res2 = s.solve(Measurements(ranges), start, deadline=time.perf_counter() + 60.0)
    ref = s.solve(Measurements(ranges), start)
    np.testing.assert_allclose(res2.positions_m, ref.positions_m, atol=1e-12)
    assert res2.iterations == ref.iterations
    # max_iterations is honoured
    assert s.solve(Measurements(ranges), start, max_iterations=1).iterations == 1
    # after a cold solve under a deadline as well (the deadline is one compiled call)
    s.solve(Measurements(ranges), None, deadline=time.perf_counter() + 60.0)
    res3 = s.solve(Measurements(ranges), start, deadline=time.perf_counter() + 60.0)
    np.testing.assert_allclose(res3.positions_m, ref.positions_m, atol=1e-12)
    assert res3.iterations == ref.iterations and res3.status == ref.status
    late = s.solve(Measurements(ranges), start, deadline=time.perf_counter() - 1.0)
    assert late.status == "deadline" and late.iterations == 0
