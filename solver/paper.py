"""The paper's Taylor-series method (Mekonnen & Wittneben, Section IV), implemented literally.

One iteration (:func:`paper_iteration`), at trial angles ω' = [θ'_1, φ'_1, …]:

1. trial positions A'_j from eq. 1, chained: a child's joint S_j is its parent's
   *current trial* position;
2. trial distances d'_ij = ‖R_i − A'_j‖ and residuals ψ_ij = d̂_ij − d'_ij;
3. eq. 6 offsets b'_k = weighted mean of ψ over group k (weights 1/σ²);
4. z_ij = d̂_ij − b'_k − d'_ij (z_ij = d̂_ij − d'_ij for agents on the anchors' clock);
5. Γ = diag{Γ_1, …, Γ_Na}: agent j's rows hold only a_ij^(θ_j) = ∂d_ij/∂θ_j and
   a_ij^(φ_j) = ∂d_ij/∂φ_j with S_j held fixed (so the wrist ignores that its
   ranges also depend on the elbow's angles — that is the paper's Γ);
6. eq. 9: δ = (ΓᵀΣ⁻¹Γ)⁻¹ΓᵀΣ⁻¹z; because Γ is block-diagonal and Σ diagonal this
   is exactly one 2×2 solve per agent, which is how it is computed;
7. θ'_j ← θ'_j + δ_θj, φ'_j ← φ'_j + δ_φj (raw angles, no wrapping during the
   iterations).

Choices the paper leaves open (see docs/solver-reference.md):

* stopping rule: stop after the first iteration whose step has
  ``max_j |δ_j| < step_tol_rad`` (max-abs norm over all angles, radians), the step
  having been applied; otherwise stop at ``max_iterations`` (default 100, the
  paper's cap). ``iterations`` counts the steps taken.
* cold start (``initial=None``): ``cold_start="random"`` (default, as in the paper)
  draws each limb direction uniformly on the sphere from ``numpy.random.default_rng(seed)``
  held by the solver; ``"fixed"`` starts every limb at θ = π/2, φ = π/2 (+y: the
  limb hanging down along the torso in the built-in bodies' frame).
* missing measurements have weight 0; an agent whose 2×2 block is singular
  (fewer than two usable ranges, or a rank-deficient geometry) is frozen for that
  iteration (δ_j = 0) and flagged invalid in the result, as are its descendants.
* the returned covariance is the full-chain bound evaluated at the estimate
  (:func:`solver.crlb.information_bound`), not the block-diagonal normal matrix,
  because the latter ignores the offsets and the chain coupling.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Angles, Measurements, SolveResult
from solver.body import Body
from solver.crlb import information_bound
from solver.errors import SolverError
from solver.offsets import (
    group_offsets,
    measurement_weights,
    offsets_per_measurement,
    project_out_offsets,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Fixed cold-start direction: θ = π/2, φ = π/2, i.e. +y (down the torso).
FIXED_GUESS_RAD = (float(np.pi / 2), float(np.pi / 2))
#: A 2×2 normal block is singular when its smaller eigenvalue is below this fraction
#: of the larger one (or the block is zero).
SINGULAR_REL_TOL = 1e-12


@dataclass(frozen=True)
class PaperStep:
    """One iteration of eqs. 6–9.

    Attributes:
        azimuth, polar: the updated raw angles (rad), (n_agents,).
        delta: the step [δθ_1, δφ_1, …] (rad), (2·n_agents,); 0 for singular agents.
        offsets_m: eq.-6 offsets at the trial angles, (n_groups,), m.
        gamma: the block-diagonal Γ, (n_agents·n_anchors, 2·n_agents), m/rad.
        z: the offset-corrected residual vector, (n_agents·n_anchors,), m; 0 where missing.
        singular: per agent, its normal block could not be inverted.
    """

    azimuth: FloatArray
    polar: FloatArray
    delta: FloatArray
    offsets_m: FloatArray
    gamma: FloatArray
    z: FloatArray
    singular: BoolArray


def chain_positions(
    base_points_m: FloatArray,
    parent_index: IntArray,
    lengths_m: FloatArray,
    azimuth: FloatArray,
    polar: FloatArray,
) -> FloatArray:
    """Eq. 1 chained through parents (parents first): positions (n_agents, 3), m."""
    u = kinematics.unit_vectors(azimuth, polar)
    out = np.empty((len(lengths_m), 3))
    for j in range(len(lengths_m)):
        base = base_points_m[j] if parent_index[j] < 0 else out[parent_index[j]]
        out[j] = base + lengths_m[j] * u[j]
    return out


def paper_iteration(
    anchors_m: FloatArray,
    base_points_m: FloatArray,
    parent_index: IntArray,
    lengths_m: FloatArray,
    group_index: IntArray,
    n_groups: int,
    ranges_m: FloatArray,
    weights: FloatArray,
    azimuth: FloatArray,
    polar: FloatArray,
) -> PaperStep:
    """One step of the paper's eqs. 6–9 on explicit arrays (see the module docstring).

    Args:
        anchors_m: (n_anchors, 3) anchor positions R_i, m.
        base_points_m: (n_agents, 3) fixed joint of agents with ``parent_index < 0``, m.
        parent_index: (n_agents,) parent agent, -1 for a fixed joint; parents first.
        lengths_m: (n_agents,) l_j, m.
        group_index: (n_agents,) clock group, -1 for the anchors' clock.
        n_groups: number of offset-carrying groups.
        ranges_m: (n_agents, n_anchors) d̂, m (any finite value where the weight is 0).
        weights: (n_agents, n_anchors) 1/σ², 1/m², 0 for missing.
        azimuth, polar: (n_agents,) trial angles θ', φ', rad.
    """
    az = np.asarray(azimuth, dtype=np.float64)
    po = np.asarray(polar, dtype=np.float64)
    n_agents, n_anchors = weights.shape
    pos = chain_positions(base_points_m, parent_index, lengths_m, az, po)
    diff = pos[:, None, :] - anchors_m[None, :, :]
    dist = np.linalg.norm(diff, axis=-1)  # d'_ij, (n_agents, n_anchors)
    used = weights > 0
    psi = np.where(used, ranges_m - dist, 0.0)
    offsets, _ = group_offsets(group_index, n_groups, psi, weights)
    z = np.where(used, psi - offsets_per_measurement(group_index, offsets, n_anchors), 0.0)

    # a_ij = (A'_j − R_i)/d'_ij · ∂A_j/∂(θ_j, φ_j), S_j held at its current value.
    st, ct, sp, cp = np.sin(az), np.cos(az), np.sin(po), np.cos(po)
    du_dt = np.stack([-st * sp, ct * sp, np.zeros_like(az)], axis=-1) * lengths_m[:, None]
    du_dp = np.stack([ct * cp, st * cp, -sp], axis=-1) * lengths_m[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(dist[..., None] > 0, diff / dist[..., None], 0.0)
    a_theta = np.einsum("jic,jc->ji", unit, du_dt)
    a_phi = np.einsum("jic,jc->ji", unit, du_dp)

    gamma = np.zeros((n_agents * n_anchors, 2 * n_agents))
    delta = np.zeros(2 * n_agents)
    singular = np.zeros(n_agents, dtype=bool)
    for j in range(n_agents):
        rows = slice(j * n_anchors, (j + 1) * n_anchors)
        g = np.stack([a_theta[j], a_phi[j]], axis=1)  # Γ_j, (n_anchors, 2)
        gamma[rows, 2 * j : 2 * j + 2] = g
        w = weights[j]
        normal = g.T @ (w[:, None] * g)
        evals = np.linalg.eigvalsh(normal)
        if not (np.all(np.isfinite(evals)) and evals[-1] > 0
                and evals[0] > SINGULAR_REL_TOL * evals[-1]):
            singular[j] = True
            continue
        delta[2 * j : 2 * j + 2] = np.linalg.solve(normal, g.T @ (w * z[j]))
    return PaperStep(
        azimuth=az + delta[0::2],
        polar=po + delta[1::2],
        delta=delta,
        offsets_m=offsets,
        gamma=gamma,
        z=z.reshape(-1),
        singular=singular,
    )


def iteration_rate(body: Body, angles: Angles, weights: FloatArray | None = None) -> float:
    """Spectral radius of the paper iteration's linearisation at a noise-free fixed point.

    At the true pose of noise-free data z = 0, and the iteration map ω ↦ ω + δ(ω) has
    Jacobian ``I − (ΓᵀWΓ)⁻¹ΓᵀW P J`` (Γ block-diagonal, J the full chain Jacobian, P the
    offset projection). Its spectral radius ρ is the asymptotic linear convergence
    factor: ρ = 0 in the synchronous case (the block-lower-triangular error map is
    nilpotent), close to 1 in the offset cases, and ρ > 1 means the true pose repels
    the iteration (it cannot converge there from any nearby start). ``weights`` are
    1/σ² (n_agents, n_anchors), default from the body; inf when a block is singular.
    """
    az = np.asarray(angles.azimuth, dtype=np.float64)
    po = np.asarray(angles.polar, dtype=np.float64)
    w_mat = 1.0 / body.sigma_matrix**2 if weights is None else np.asarray(weights, float)
    jac = kinematics.range_jacobian(body, az, po)
    n, m = body.n_agents, body.n_anchors
    block = np.zeros_like(jac)
    for j in range(n):
        block[j * m : (j + 1) * m, 2 * j : 2 * j + 2] = jac[j * m : (j + 1) * m, 2 * j : 2 * j + 2]
    w = w_mat.reshape(-1)
    pj = project_out_offsets(body.group_index, body.n_groups, jac, w_mat)
    try:
        step = np.linalg.solve(block.T @ (w[:, None] * block), block.T @ (w[:, None] * pj))
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.max(np.abs(np.linalg.eigvals(np.eye(2 * n) - step))))


def summarize_fit(
    body: Body,
    ranges_m: FloatArray,
    weights: FloatArray,
    azimuth: FloatArray,
    polar: FloatArray,
    *,
    iterations: int,
    converged: bool,
    status: str,
    invalid: BoolArray | None = None,
) -> SolveResult:
    """Build a complete :class:`SolveResult` at the final angles (shared by the reference solvers).

    Angles are normalised to azimuth (−π, π], polar [0, π]; offsets are eq. 6 at the
    final angles; the covariance is the full-chain bound at the estimate; agents in
    ``invalid``, unobservable ones and descendants of either are flagged invalid
    (their numbers stay finite). ``status`` becomes ``"unobservable"`` when any
    agent is invalid.
    """
    az = np.asarray(azimuth, dtype=np.float64)
    po = np.asarray(polar, dtype=np.float64)
    finite = np.isfinite(az) & np.isfinite(po)
    az = np.where(finite, az, FIXED_GUESS_RAD[0])
    po = np.where(finite, po, FIXED_GUESS_RAD[1])
    az, po = kinematics.angles_from_vectors(kinematics.unit_vectors(az, po))
    pos = kinematics.positions(body, az, po)
    dist = kinematics.distances(body, pos)
    used = weights > 0
    psi = np.where(used, ranges_m - dist, 0.0)
    offsets, has = group_offsets(body.group_index, body.n_groups, psi, weights)
    resid = np.where(used, psi - offsets_per_measurement(body.group_index, offsets, body.n_anchors),
                     0.0)
    bound = information_bound(body, az, po, weights)
    bad = ~finite | ~bound.observable
    if invalid is not None:
        bad |= invalid
    valid = ~np.any(body.ancestors & bad[None, :], axis=1)

    keep = used & valid[:, None]
    wsum = float(np.sum(weights[keep]))
    chi2 = float(np.sum(weights[keep] * resid[keep] ** 2))
    rms = float(np.sqrt(chi2 / wsum)) if wsum > 0 else float("nan")
    groups_used = np.zeros(body.n_groups, dtype=bool)
    for j in np.nonzero(valid)[0]:
        if body.group_index[j] >= 0 and np.any(used[j]):
            groups_used[body.group_index[j]] = True
    dof = int(np.sum(keep)) - 2 * int(np.sum(valid)) - int(np.sum(groups_used & has))
    cov = np.where(valid[:, None, None], bound.position_covariance_m2, np.inf)
    if not np.all(valid):
        status = "unobservable"
    return SolveResult(
        angles=Angles(az, po),
        positions_m=pos,
        offsets_m={name: float(offsets[k]) for k, name in enumerate(body.groups)},
        iterations=iterations,
        converged=bool(converged and np.all(valid)),
        residual_rms_m=rms,
        covariance_m2=cov,
        valid=valid,
        chi2_per_dof=chi2 / dof if dof > 0 else float("nan"),
        status=status,
    )


def check_initial(body: Body, initial: Angles) -> tuple[FloatArray, FloatArray]:
    """The warm start as float arrays.

    Raises:
        SolverError: the arrays do not have shape (n_agents,).
    """
    az = np.asarray(initial.azimuth, dtype=np.float64)
    po = np.asarray(initial.polar, dtype=np.float64)
    if az.shape != (body.n_agents,) or po.shape != (body.n_agents,):
        raise SolverError(
            f"initial: azimuth {az.shape} / polar {po.shape}, body {body.name!r} needs "
            f"({body.n_agents},)"
        )
    return az, po


class PaperSolver:
    """The paper's Taylor-series method as a :class:`solver.api.Solver` (name ``"paper"``).

    Args:
        body: the body; its clock grouping selects the paper's case.
        max_iterations: default iteration cap (the paper's 100).
        step_tol_rad: stop when the max-abs step falls below this, rad.
        cold_start: ``"random"`` (uniform on the sphere per limb) or ``"fixed"``.
        seed: seed of the cold-start generator (None: fresh entropy).

    Raises:
        SolverError: an option is out of range.
    """

    name = "paper"

    def __init__(
        self,
        body: Body,
        *,
        max_iterations: int = 100,
        step_tol_rad: float = 1e-6,
        cold_start: Literal["random", "fixed"] = "random",
        seed: int | None = 0,
    ) -> None:
        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise SolverError(f"max_iterations: {max_iterations!r} must be an integer >= 1")
        if not (np.isfinite(step_tol_rad) and step_tol_rad > 0):
            raise SolverError(f"step_tol_rad: {step_tol_rad!r} must be a positive number (rad)")
        if cold_start not in ("random", "fixed"):
            raise SolverError(f"cold_start: {cold_start!r} must be 'random' or 'fixed'")
        self.body = body
        self.max_iterations = max_iterations
        self.step_tol_rad = float(step_tol_rad)
        self.cold_start = cold_start
        self._rng = np.random.default_rng(seed)

    def cold_guess(self) -> Angles:
        """A cold-start guess per the ``cold_start`` option (advances the generator)."""
        n = self.body.n_agents
        if self.cold_start == "fixed":
            return Angles(np.full(n, FIXED_GUESS_RAD[0]), np.full(n, FIXED_GUESS_RAD[1]))
        az = self._rng.uniform(-np.pi, np.pi, n)
        po = np.arccos(self._rng.uniform(-1.0, 1.0, n))
        return Angles(az, po)

    def solve(
        self,
        measurements: Measurements,
        initial: Angles | None = None,
        *,
        max_iterations: int | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """Iterate eqs. 6–9 from ``initial`` (or a cold guess); never raises for bad data.

        Raises:
            SolverError: array shapes do not match the body (programming error).
        """
        body = self.body
        ranges, weights = measurement_weights(body, measurements)
        cap = self.max_iterations if max_iterations is None else int(max_iterations)
        guess = self.cold_guess()
        if initial is None:
            az, po = guess.azimuth.copy(), guess.polar.copy()
        else:
            az, po = check_initial(body, initial)
            bad = ~(np.isfinite(az) & np.isfinite(po))
            az = np.where(bad, guess.azimuth, az)
            po = np.where(bad, guess.polar, po)
        singular_any = np.zeros(body.n_agents, dtype=bool)
        converged = False
        status = "max_iterations"
        iterations = 0
        for it in range(1, cap + 1):
            step = paper_iteration(
                body.anchor_positions, body.base_points, body.parent_index, body.lengths,
                body.group_index, body.n_groups, ranges, weights, az, po,
            )
            iterations = it
            singular_any = step.singular
            if not np.all(np.isfinite(step.delta)):
                status = "diverged"
                break
            az, po = step.azimuth, step.polar
            if float(np.max(np.abs(step.delta))) < self.step_tol_rad:
                converged = True
                status = "ok"
                break
            if deadline is not None and time.perf_counter() > deadline:
                status = "deadline"
                break
        return summarize_fit(
            body, ranges, weights, az, po, iterations=iterations, converged=converged,
            status=status, invalid=singular_any,
        )
