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


@dataclass(frozen=True)
class PosteriorBound:
    """The posterior Cramér–Rao bound of a tracked trajectory (one value per round).

    Attributes:
        position_covariance_m2: (n_rounds, n_agents, 3, 3) position bounds, m².
        rmse_bound_m: (n_rounds, n_agents) √ trace of them, m.
    """

    position_covariance_m2: FloatArray
    rmse_bound_m: FloatArray

    def rms_m(self, start: int = 0) -> FloatArray:
        """Per agent, the RMS over rounds ``start:`` of the bound, m."""
        b = self.rmse_bound_m[start:]
        return np.asarray(np.sqrt(np.mean(b ** 2, axis=0)))


def motion_psd(azimuth: FloatArray, polar: FloatArray, dt_s: float) -> float:
    """The white angular-acceleration density (rad²/s³) of a sampled trajectory: the mean
    squared second difference of its angles over dt³, i.e. the density q for which a
    nearly-constant-velocity model has the trajectory's own acceleration power.

    ``azimuth``/``polar``: (n_rounds, n_agents) rad, at interval ``dt_s`` (s).
    """
    ang = np.concatenate([np.unwrap(np.asarray(azimuth, float), axis=0),
                          np.asarray(polar, float)], axis=1)
    if ang.shape[0] < 3:
        raise SolverError("motion_psd: need at least 3 rounds")
    acc = np.diff(ang, n=2, axis=0) / dt_s ** 2
    return float(np.mean(acc ** 2) * dt_s)


def posterior_crlb(body: Body, azimuth: FloatArray, polar: FloatArray, dt_s: float,
                   angle_accel_psd: float, sigma_m: float | FloatArray | None = None,
                   masks: BoolArray | None = None,
                   initial_rate_std_rad_s: float = 3.0) -> PosteriorBound:
    """Posterior CRLB (Tichavský, Muravchik & Nehorai 1998) of a tracker with the
    nearly-constant-angular-rate model of :mod:`solver.track` along a true trajectory.

    The state per round is every agent's angles ω and rates ω̇, x' = F x + w with
    F = [[I, Δt I], [0, I]] and w white-acceleration noise of density ``angle_accel_psd``
    (rad²/s³; Q = q [[Δt³/3, Δt²/2], [Δt²/2, Δt]] per angle); the clock offsets are
    free per round (nuisance parameters eliminated from each round's Fisher information,
    as the driver's per-round coarse reference makes them). The recursion is

        J₀ = F₀ + prior,   J_{k+1} = (Q + F J_k⁻¹ Fᵀ)⁻¹ + diag(F_{k+1}, 0)

    with F_k = JᵀWPJ the single-frame information at the true pose of round k
    (:func:`information_bound`). This is the bound for the model; a trajectory whose
    motion is not a white-acceleration process is bounded for the density q that
    :func:`motion_psd` measures on it.

    Args:
        body: the body (clock groups as nuisance offsets).
        azimuth, polar: (n_rounds, n_agents) true angles, rad.
        dt_s: round interval, s.
        angle_accel_psd: q, rad²/s³.
        sigma_m: ranging σ (m): scalar, (n_agents, n_anchors), or None for the body's.
        masks: optional (n_rounds, n_agents, n_anchors) True where a range exists.
        initial_rate_std_rad_s: prior σ of the rates at the first round.

    Raises:
        SolverError: shapes that do not match the body, or non-positive dt / q.
    """
    az = np.asarray(azimuth, dtype=np.float64)
    po = np.asarray(polar, dtype=np.float64)
    n = body.n_agents
    if az.ndim != 2 or az.shape[1] != n or po.shape != az.shape:
        raise SolverError(f"azimuth/polar: shapes {az.shape}/{po.shape}, expected "
                          f"(n_rounds, {n})")
    if not (dt_s > 0 and angle_accel_psd > 0):
        raise SolverError(f"dt_s {dt_s} and angle_accel_psd {angle_accel_psd} must be > 0")
    shape = (n, body.n_anchors)
    sigma = body.sigma_matrix if sigma_m is None else np.broadcast_to(
        np.asarray(sigma_m, dtype=np.float64), shape)
    base_w = 1.0 / sigma ** 2
    if masks is not None and np.shape(masks) != (az.shape[0], *shape):
        raise SolverError(f"masks: shape {np.shape(masks)}, expected ({az.shape[0]}, {n}, "
                          f"{body.n_anchors})")
    m = 2 * n
    eye = np.eye(m)
    f = np.block([[eye, dt_s * eye], [np.zeros((m, m)), eye]])
    q = angle_accel_psd
    qm = np.block([[q * dt_s ** 3 / 3 * eye, q * dt_s ** 2 / 2 * eye],
                   [q * dt_s ** 2 / 2 * eye, q * dt_s * eye]])
    n_rounds = az.shape[0]
    cov = np.empty((n_rounds, n, 3, 3))
    info = None
    for k in range(n_rounds):
        w = base_w if masks is None else np.where(masks[k], base_w, 0.0)
        frame = information_bound(body, az[k], po[k], w).fisher
        d = np.zeros((2 * m, 2 * m))
        d[:m, :m] = frame
        if info is None:
            info = d + np.diag(np.r_[np.zeros(m), np.full(m, initial_rate_std_rad_s ** -2)])
            # the first frame alone may not fix every angle: a weak prior keeps J invertible
            info[:m, :m] += np.eye(m) * 1e-9
        else:
            info = np.linalg.inv(qm + f @ np.linalg.solve(info, f.T)) + d
        c = np.linalg.inv(info)[:m, :m]
        kj = kinematics.position_jacobian(body, az[k], po[k])
        cov[k] = np.einsum("jap,pq,jbq->jab", kj, 0.5 * (c + c.T), kj)
    rmse = np.sqrt(np.maximum(np.trace(cov, axis1=2, axis2=3), 0.0))
    return PosteriorBound(cov, rmse)
