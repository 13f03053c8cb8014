"""Maximum-likelihood reference solver (eqs. 4–5): global search, then exact refinement.

For validation and experiments, not real time (milliseconds to ~100 ms per frame).

Cost: ``Σ w_ij (d̂_ij − ‖R_i − A_j(ω)‖ − b_k)²`` minimised over ω and the offsets b.
The offsets are eliminated exactly (variable projection): for fixed ω the best b is
eq. 6, so the cost becomes ``‖W^½ P (d̂ − d(ω))‖²`` with the W-weighted projection
P onto the complement of the offset columns (:func:`solver.offsets.project_out_offsets`);
since P does not depend on ω the Jacobian of the projected residual is exactly −W^½PJ.

Global search, per kinematic tree (the agents hanging from one fixed joint), parents
first, a beam search over a Fibonacci grid of ``grid_points`` directions on each limb's
sphere: every kept candidate of the parent is extended by every grid direction of
the child; the score is the child's own weighted squared residual with the child's
own offset eliminated (a relaxation of the shared-offset cases, which the refinement
then solves exactly); the ``beam_width`` best candidates that are mutually separated
(so a mirror image and the true pose both survive) are kept. The ``n_refine`` best
candidates of each tree are first refined tree-locally (``least_squares`` on that
tree alone, an offset shared with other trees relaxed to one per tree); the
``n_refine`` best of each tree, combined with the best of the other trees, the warm
start if any and ``n_starts`` random starts are then refined on the full problem;
the lowest cost wins.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from solver import kinematics
from solver.api import Angles, Measurements, SolveResult
from solver.body import Body
from solver.errors import SolverError
from solver.offsets import measurement_weights, project_out_offsets
from solver.paper import FIXED_GUESS_RAD, check_initial, summarize_fit

FloatArray = NDArray[np.float64]


def fibonacci_sphere(n: int) -> FloatArray:
    """``n`` nearly uniform unit vectors (n, 3) (golden-angle spiral)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def ml_cost(body: Body, ranges_m: FloatArray, weights: FloatArray,
            azimuth: FloatArray, polar: FloatArray) -> float:
    """Eq. 5 minimised over the offsets: Σ w (P(d̂ − d(ω)))², dimensionless (χ²)."""
    d = kinematics.distances(body, kinematics.positions(body, azimuth, polar))
    r = np.where(weights > 0, ranges_m - d, 0.0).reshape(-1)
    pr = project_out_offsets(body.group_index, body.n_groups, r, weights)
    return float(np.sum(weights.reshape(-1) * pr * pr))


class MlSolver:
    """Maximum-likelihood reference as a :class:`solver.api.Solver` (name ``"ml"``).

    Args:
        body: the body; its clock grouping selects the case.
        n_starts: extra uniformly random starts refined besides the grid candidates.
        seed: seed of the random starts.
        grid_points: directions per limb sphere in the global search.
        beam_width: candidates kept per agent in the beam search.
        n_refine: best tree candidates refined per tree.
        tol: xtol/ftol/gtol of ``least_squares``.
        global_search: False makes a warm-started solve refine from ``initial`` only (the
            local ML estimate in that basin, e.g. started at the truth to measure
            efficiency); cold starts always search globally.

    Raises:
        SolverError: an option is out of range.
    """

    name = "ml"

    def __init__(
        self,
        body: Body,
        *,
        n_starts: int = 2,
        seed: int | None = 0,
        grid_points: int = 600,
        beam_width: int = 8,
        n_refine: int = 3,
        tol: float = 1e-12,
        global_search: bool = True,
    ) -> None:
        for key, val, low in (("n_starts", n_starts, 0), ("grid_points", grid_points, 12),
                              ("beam_width", beam_width, 1), ("n_refine", n_refine, 1)):
            if not (isinstance(val, int) and val >= low):
                raise SolverError(f"{key}: {val!r} must be an integer >= {low}")
        if not (np.isfinite(tol) and tol > 0):
            raise SolverError(f"tol: {tol!r} must be a positive number")
        self.body = body
        self.n_starts = n_starts
        self.beam_width = beam_width
        self.n_refine = min(n_refine, beam_width)
        self.tol = float(tol)
        self.global_search = bool(global_search)
        self._rng = np.random.default_rng(seed)
        self._grid = fibonacci_sphere(grid_points)
        self._spacing_rad = float(np.sqrt(4.0 * np.pi / grid_points))
        roots = []
        for j in range(body.n_agents):
            k = j
            while body.parent_index[k] >= 0:
                k = int(body.parent_index[k])
            roots.append(k)
        self._trees = [np.nonzero(np.array(roots) == r)[0] for r in sorted(set(roots))]
        # One sub-body per tree for the tree-local refinement (same anchors and joints).
        self._sub_bodies = [
            replace(body, name=f"{body.name}:{body.agents[int(t[0])].name}",
                    agents=tuple(body.agents[int(j)] for j in t))
            for t in self._trees
        ]

    # --- global search ---------------------------------------------------------------
    def _tree_candidates(self, tree: NDArray[np.int64], ranges: FloatArray,
                         weights: FloatArray) -> FloatArray:
        """Beam search over one tree: candidate unit vectors (n_cand, len(tree), 3)."""
        body = self.body
        grid = self._grid
        anchors = body.anchor_positions
        local = {int(a): i for i, a in enumerate(tree)}
        beam_pos = np.zeros((1, len(tree), 3))
        beam_dir = np.zeros((1, len(tree), 3))
        beam_cost = np.zeros(1)
        for i, j in enumerate(tree):
            p = int(body.parent_index[j])
            base = (np.broadcast_to(body.base_points[j], (len(beam_cost), 3)) if p < 0
                    else beam_pos[:, local[p], :])
            cand = base[:, None, :] + body.lengths[j] * grid[None, :, :]  # (K, N, 3)
            d = np.linalg.norm(cand[:, :, None, :] - anchors[None, None, :, :], axis=-1)
            w = weights[j]
            psi = ranges[j][None, None, :] - d
            if body.group_index[j] >= 0 and np.sum(w) > 0:
                psi = psi - (np.sum(w * psi, axis=-1) / np.sum(w))[..., None]
            total = beam_cost[:, None] + np.sum(w * psi * psi, axis=-1)  # (K, N)
            order = np.argsort(total, axis=None)
            sep = 1.5 * self._spacing_rad * float(body.lengths[j])
            chosen: list[tuple[int, int]] = []
            chosen_pos: list[FloatArray] = []
            for flat in order:
                kk, nn = divmod(int(flat), grid.shape[0])
                pos = beam_pos[kk].copy()
                pos[i] = cand[kk, nn]
                if all(np.max(np.linalg.norm((pos - q)[: i + 1], axis=1)) > sep
                       for q in chosen_pos):
                    chosen.append((kk, nn))
                    chosen_pos.append(pos)
                    if len(chosen) == self.beam_width:
                        break
            new_dir = np.stack([beam_dir[kk] for kk, _ in chosen])
            for c, (_, nn) in enumerate(chosen):
                new_dir[c, i] = grid[nn]
            beam_pos = np.stack(chosen_pos)
            beam_dir = new_dir
            beam_cost = np.array([total[kk, nn] for kk, nn in chosen])
        return beam_dir

    # --- refinement ------------------------------------------------------------------
    def solve(
        self,
        measurements: Measurements,
        initial: Angles | None = None,
        *,
        max_iterations: int | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """Global search plus refinement; never raises for bad data.

        ``iterations`` is the number of function evaluations of the winning refinement;
        ``max_iterations`` caps each refinement's evaluations; after ``deadline`` no
        further start is refined (status ``"deadline"``).

        Raises:
            SolverError: array shapes do not match the body (programming error).
        """
        body = self.body
        ranges, weights = measurement_weights(body, measurements)
        status = "ok"
        if not np.any(weights > 0):
            n = body.n_agents
            az, po = np.full(n, FIXED_GUESS_RAD[0]), np.full(n, FIXED_GUESS_RAD[1])
            return summarize_fit(body, ranges, weights, az, po, iterations=0,
                                 converged=False, status="unobservable")
        if not self.global_search and initial is not None:
            az, po = check_initial(body, initial)
            if np.all(np.isfinite(az)) and np.all(np.isfinite(po)):
                x0 = np.empty(2 * body.n_agents)
                x0[0::2], x0[1::2] = az, po
                x, cost, nfev, ok = refine_fit(body, ranges, weights, x0, self.tol, max_iterations)
                return summarize_fit(
                    body, ranges, weights, x[0::2], x[1::2], iterations=nfev,
                    converged=ok and np.isfinite(cost),
                    status="ok" if ok and np.isfinite(cost) else "max_iterations",
                )
        # Tree-local refinement of every beam candidate (offsets shared between trees
        # are relaxed to one per tree here), so each tree's basins are all explored.
        per_tree: list[list[FloatArray]] = []
        for tree, sub in zip(self._trees, self._sub_bodies, strict=True):
            cands = self._tree_candidates(tree, ranges, weights)
            scored = []
            for u in cands:
                az, po = kinematics.angles_from_vectors(u)
                x0 = np.empty(2 * len(tree))
                x0[0::2], x0[1::2] = az, po
                x, cost, _, _ = refine_fit(sub, ranges[tree], weights[tree], x0, self.tol,
                                        max_iterations)
                scored.append((cost, x))
            scored.sort(key=lambda cx: cx[0])
            per_tree.append([x for _, x in scored[: self.n_refine]])
            if deadline is not None and time.perf_counter() > deadline:
                status = "deadline"
        n_par = 2 * body.n_agents
        best = np.empty(n_par)
        for tree, xs in zip(self._trees, per_tree, strict=True):
            best[_cols(tree)] = xs[0]
        starts = [best]
        for tree, xs in zip(self._trees, per_tree, strict=True):
            for x in xs[1:]:
                alt = best.copy()
                alt[_cols(tree)] = x
                starts.append(alt)
        if initial is not None:
            az, po = check_initial(body, initial)
            if np.all(np.isfinite(az)) and np.all(np.isfinite(po)):
                x0 = np.empty(n_par)
                x0[0::2], x0[1::2] = az, po
                starts.append(x0)
        for _ in range(self.n_starts):
            x0 = np.empty(n_par)
            x0[0::2] = self._rng.uniform(-np.pi, np.pi, body.n_agents)
            x0[1::2] = np.arccos(self._rng.uniform(-1.0, 1.0, body.n_agents))
            starts.append(x0)
        single = len(self._trees) == 1
        best_x, best_cost, best_nfev, best_ok = best, np.inf, 0, False
        for k, x0 in enumerate(starts):
            if deadline is not None and k > 0 and time.perf_counter() > deadline:
                status = "deadline"
                break
            if single and 0 < k < len(per_tree[0]):
                continue  # already refined with the full model in the tree step
            x, cost, nfev, ok = refine_fit(body, ranges, weights, x0, self.tol, max_iterations)
            if cost < best_cost:
                best_x, best_cost, best_nfev, best_ok = x, cost, nfev, ok
        if single:
            # The tree step refined the other candidates with the full model already.
            for x in per_tree[0][1:]:
                cost = ml_cost(body, ranges, weights, x[0::2], x[1::2])
                if cost < best_cost:
                    best_x, best_cost = x, cost
        if not np.isfinite(best_cost):
            status = "failed"
        if status == "ok" and not best_ok:
            status = "max_iterations"
        return summarize_fit(
            body, ranges, weights, best_x[0::2], best_x[1::2], iterations=best_nfev,
            converged=best_ok and status == "ok", status=status,
        )


def _cols(tree: NDArray[np.int64]) -> NDArray[np.int64]:
    """Parameter columns [θ, φ] of the agents in ``tree``."""
    return np.stack([2 * tree, 2 * tree + 1], axis=1).reshape(-1)


def refine_fit(body: Body, ranges: FloatArray, weights: FloatArray, x0: FloatArray, tol: float,
               max_nfev: int | None) -> tuple[FloatArray, float, int, bool]:
    """The local minimum of the ML cost nearest ``x0``: ``least_squares`` on the
    variable-projected residual (offsets eliminated).

    Args:
        body: the body model.
        ranges: (n_agents, n_anchors) pseudo-ranges, m.
        weights: (n_agents, n_anchors) 1/σ², 1/m², 0 for missing.
        x0: the start, [θ_1, φ_1, θ_2, …], rad.
        tol: ``xtol``/``ftol``/``gtol`` of the fit.
        max_nfev: evaluation cap (None: scipy's default).

    Returns:
        ``(x, cost, nfev, success)``, cost the χ² (dimensionless); inf for a degenerate
        start or no measurement.
    """
    used = weights.reshape(-1) > 0
    sqrt_w = np.sqrt(weights.reshape(-1))[used]
    gi, ng = body.group_index, body.n_groups

    def residual(x: FloatArray) -> FloatArray:
        d = kinematics.distances(body, kinematics.positions(body, x[0::2], x[1::2]))
        r = np.where(weights > 0, ranges - d, 0.0).reshape(-1)
        return np.asarray(sqrt_w * project_out_offsets(gi, ng, r, weights)[used])

    def jacobian(x: FloatArray) -> FloatArray:
        jac = kinematics.range_jacobian(body, x[0::2], x[1::2])
        return np.asarray(-sqrt_w[:, None] * project_out_offsets(gi, ng, jac, weights)[used])

    if not np.any(used):
        return x0, float("inf"), 0, False
    method = "lm" if int(np.sum(used)) >= len(x0) else "trf"
    try:
        sol = least_squares(residual, x0, jac=jacobian, method=method, xtol=tol, ftol=tol,
                            gtol=tol, max_nfev=max_nfev)
    except (ValueError, np.linalg.LinAlgError):
        return x0, float("inf"), 0, False  # a degenerate start; the others decide
    cost = float(np.sum(sol.fun**2))
    if not (np.isfinite(cost) and np.all(np.isfinite(sol.x))):
        return x0, float("inf"), int(sol.nfev), False
    return np.asarray(sol.x), cost, int(sol.nfev), bool(sol.status > 0)
