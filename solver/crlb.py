"""Cramér–Rao bound of the pose for one frame, with the clock offsets as nuisance parameters.

With J = ∂d/∂ω the full kinematic-chain Jacobian of the true ranges
(:func:`solver.kinematics.range_jacobian`), G the 0/1 group matrix
(:func:`solver.kinematics.group_matrix`), W = Σ⁻¹ (zero rows for missing
measurements) and the W-weighted projection onto the complement of the offset
columns ``P = I − G (GᵀWG)⁻¹ GᵀW``:

    F   = Jᵀ W P J                 (Fisher information of ω, offsets eliminated)
    C_ω = F⁻¹                      (angle covariance bound, rad²)
    C_A = K C_ω Kᵀ, K = ∂A/∂ω      (position covariance bound, m²)

``rmse_bound_m[j] = sqrt(trace C_A[j])``.

Singular cases. F is decomposed into eigenvectors; directions with eigenvalue
below ``rel_tol · max eigenvalue`` form the null space N. An agent whose position
moves along N (‖K_j N‖ above a tiny length) is unobservable: its position block
is +inf and ``observable[j]`` False. The θ of an agent at a pole (φ = 0 or π) is a
null direction of the parametrisation only; it does not move any position, so the
position bound stays finite there while the angle variance of that θ is +inf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Angles
from solver.body import Body
from solver.errors import SolverError
from solver.offsets import project_out_offsets

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Relative eigenvalue threshold below which a direction of F counts as unobservable.
REL_EIG_TOL = 1e-12
#: A null direction moving an agent by more than this fraction of its chain's total
#: length per radian makes that agent unobservable. Physically unobservable directions
#: (missing ranges) move an agent by O(its chain length) per radian; the parametrisation's
#: null direction near a pole only by l·sin φ, so 1e-3 separates them with a wide margin.
REL_POS_TOL = 1e-3


@dataclass(frozen=True)
class CrlbResult:
    """The bound for one pose.

    Attributes:
        angle_covariance_rad2: C_ω, (2·n_agents, 2·n_agents), order [θ_1, φ_1, …];
            rows/columns of unobservable directions are +inf on the diagonal.
        position_covariance_m2: C_A blocks, (n_agents, 3, 3), m²; +inf for unobservable agents.
        rmse_bound_m: sqrt(trace C_A[j]) per agent, m (+inf when unobservable).
        observable: per agent, the position is identifiable from the measurements.
        fisher: F = JᵀWPJ, (2·n_agents, 2·n_agents), 1/rad².
    """

    angle_covariance_rad2: FloatArray
    position_covariance_m2: FloatArray
    rmse_bound_m: FloatArray
    observable: BoolArray
    fisher: FloatArray


def information_bound(
    body: Body, azimuth: FloatArray, polar: FloatArray, weights: FloatArray
) -> CrlbResult:
    """The bound for explicit weights 1/σ² (1/m², shape (n_agents, n_anchors), 0 = missing).

    Also used by the solvers for the covariance of their estimate (evaluated at the
    estimate instead of the truth).
    """
    az = np.asarray(azimuth, dtype=np.float64)
    po = np.asarray(polar, dtype=np.float64)
    n = body.n_agents
    nan_out = not (np.all(np.isfinite(az)) and np.all(np.isfinite(po)))
    if nan_out:
        inf = np.full((n, 3, 3), np.inf)
        return CrlbResult(
            np.full((2 * n, 2 * n), np.inf), inf, np.full(n, np.inf), np.zeros(n, bool),
            np.zeros((2 * n, 2 * n)),
        )
    jac = kinematics.range_jacobian(body, az, po)
    w = weights.reshape(-1)
    pj = project_out_offsets(body.group_index, body.n_groups, jac, weights)
    fisher = jac.T @ (w[:, None] * pj)
    fisher = 0.5 * (fisher + fisher.T)
    k = kinematics.position_jacobian(body, az, po)  # (n, 3, 2n)

    evals, evecs = np.linalg.eigh(fisher)
    top = float(np.max(evals)) if evals.size else 0.0
    keep = evals > REL_EIG_TOL * top if top > 0 else np.zeros_like(evals, dtype=bool)
    inv_vals = np.zeros_like(evals)
    inv_vals[keep] = 1.0 / evals[keep]
    c_omega = (evecs * inv_vals) @ evecs.T
    null = evecs[:, ~keep]

    c_pos = np.einsum("jap,pq,jbq->jab", k, c_omega, k)
    # Chain length of each agent, to judge "moves along a null direction" in metres.
    chain = body.ancestors.astype(float) @ body.lengths
    if null.shape[1]:
        moved = np.linalg.norm(np.einsum("jap,pm->jam", k, null), axis=(1, 2))
        observable = moved <= REL_POS_TOL * chain
        # A parameter is unidentifiable if it has a component along the null space.
        bad_param = np.linalg.norm(null, axis=1) > 1e-9
    else:
        observable = np.ones(n, dtype=bool)
        bad_param = np.zeros(2 * n, dtype=bool)
    c_omega = c_omega.copy()
    c_omega[bad_param, :] = np.where(np.eye(2 * n, dtype=bool)[bad_param], np.inf, 0.0)
    c_omega[:, bad_param] = np.where(np.eye(2 * n, dtype=bool)[:, bad_param], np.inf, 0.0)
    c_pos[~observable] = np.inf
    rmse = np.sqrt(np.maximum(np.trace(c_pos, axis1=1, axis2=2), 0.0))
    return CrlbResult(c_omega, c_pos, rmse, observable, fisher)


def crlb(
    body: Body,
    angles: Angles,
    sigma_m: float | FloatArray | None = None,
    *,
    mask: BoolArray | None = None,
) -> CrlbResult:
    """Cramér–Rao bound at the true pose ``angles``; clock case from ``body``'s grouping.

    Args:
        body: the body (its clock groups define which offsets are nuisance parameters).
        angles: the true orientations (rad).
        sigma_m: ranging standard deviation in metres: a scalar, an
            (n_agents, n_anchors) array, or None for ``body.sigma_matrix``.
        mask: optional (n_agents, n_anchors) bool, True where a measurement exists.

    Raises:
        SolverError: shapes do not match the body, or σ is not positive and finite
            where a measurement exists.
    """
    shape = (body.n_agents, body.n_anchors)
    az = np.asarray(angles.azimuth, dtype=np.float64)
    po = np.asarray(angles.polar, dtype=np.float64)
    if az.shape != (body.n_agents,) or po.shape != (body.n_agents,):
        raise SolverError(
            f"angles: azimuth {az.shape} / polar {po.shape}, body {body.name!r} needs "
            f"({body.n_agents},)"
        )
    if sigma_m is None:
        sigma = body.sigma_matrix
    else:
        sigma = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), shape).copy()
    if mask is None:
        present = np.ones(shape, dtype=bool)
    else:
        present = np.asarray(mask, dtype=bool)
        if present.shape != shape:
            raise SolverError(f"mask: shape {present.shape}, expected {shape}")
    bad = present & ~(np.isfinite(sigma) & (sigma > 0))
    if np.any(bad):
        j, i = np.argwhere(bad)[0]
        raise SolverError(
            f"sigma_m[{j}, {i}] = {sigma[j, i]!r}: must be a positive number of metres"
        )
    weights = np.where(present, 1.0 / np.where(present, sigma, 1.0) ** 2, 0.0)
    return information_bound(body, az, po, weights)
