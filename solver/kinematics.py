"""Forward kinematics and analytic Jacobians of the body model (numpy reference).

Pure functions of a :class:`~solver.body.Body` and the angle vectors; no state.
They define the model every solver, the CRLB and the simulator agree on; the
compiled solvers reimplement the same formulas for speed and are tested against
these.

Angles: ``azimuth`` θ and ``polar`` φ, shape (n_agents,), radians.
Parameter vector ω = [θ_1, φ_1, θ_2, φ_2, …] (the paper's order).
Measurement vector: ranges shaped (n_agents, n_anchors), flattened agent-major.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver.body import Body

FloatArray = NDArray[np.float64]


def unit_vectors(azimuth: FloatArray, polar: FloatArray) -> FloatArray:
    """Limb directions u(θ, φ) = [cos θ sin φ, sin θ sin φ, cos φ], shape (n, 3)."""
    st, ct = np.sin(azimuth), np.cos(azimuth)
    sp, cp = np.sin(polar), np.cos(polar)
    return np.stack([ct * sp, st * sp, cp], axis=-1)


def angles_from_vectors(v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Azimuth in (-π, π] and polar angle in [0, π] of direction vectors (n, 3)."""
    v = np.asarray(v, dtype=np.float64)
    r = np.linalg.norm(v, axis=-1)
    polar = np.arccos(np.clip(v[..., 2] / np.where(r > 0, r, 1.0), -1.0, 1.0))
    azimuth = np.arctan2(v[..., 1], v[..., 0])
    return azimuth, polar


def positions(body: Body, azimuth: FloatArray, polar: FloatArray) -> FloatArray:
    """Agent positions A_j (eq. 1, chained through parent agents), shape (n_agents, 3), m."""
    u = unit_vectors(np.asarray(azimuth, float), np.asarray(polar, float))
    out = np.empty((body.n_agents, 3))
    parents = body.parent_index
    for j in range(body.n_agents):
        base = body.base_points[j] if parents[j] < 0 else out[parents[j]]
        out[j] = base + body.lengths[j] * u[j]
    return out


def position_jacobian(body: Body, azimuth: FloatArray, polar: FloatArray) -> FloatArray:
    """K = ∂A/∂ω, shape (n_agents, 3, 2·n_agents).

    A_j depends on its own angles and on those of every ancestor on its chain.
    """
    az = np.asarray(azimuth, float)
    po = np.asarray(polar, float)
    st, ct, sp, cp = np.sin(az), np.cos(az), np.sin(po), np.cos(po)
    du_dt = np.stack([-st * sp, ct * sp, np.zeros_like(az)], axis=-1) * body.lengths[:, None]
    du_dp = np.stack([ct * cp, st * cp, -sp], axis=-1) * body.lengths[:, None]
    n = body.n_agents
    k = np.zeros((n, 3, 2 * n))
    anc = body.ancestors
    for j in range(n):
        for m in np.nonzero(anc[j])[0]:
            k[j, :, 2 * m] = du_dt[m]
            k[j, :, 2 * m + 1] = du_dp[m]
    return k


def distances(body: Body, agent_positions: FloatArray) -> FloatArray:
    """True anchor–agent distances ‖R_i − A_j‖, shape (n_agents, n_anchors), m."""
    diff = agent_positions[:, None, :] - body.anchor_positions[None, :, :]
    return np.asarray(np.linalg.norm(diff, axis=-1))


def range_jacobian(body: Body, azimuth: FloatArray, polar: FloatArray) -> FloatArray:
    """J = ∂d/∂ω of the distances, shape (n_agents·n_anchors, 2·n_agents), agent-major rows.

    The full kinematic-chain Jacobian: a wrist row has non-zero entries for the elbow's
    angles too. The paper's block-diagonal Γ keeps only each agent's own two columns.
    """
    a = positions(body, azimuth, polar)
    diff = a[:, None, :] - body.anchor_positions[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    unit = diff / d[..., None]  # (n_agents, n_anchors, 3)
    k = position_jacobian(body, azimuth, polar)  # (n_agents, 3, 2n)
    j = np.einsum("jic,jcp->jip", unit, k)
    return np.asarray(j.reshape(body.n_agents * body.n_anchors, 2 * body.n_agents))


def group_matrix(body: Body) -> FloatArray:
    """G: 0/1 matrix mapping clock-group offsets to measurements, (n_agents·n_anchors, n_groups)."""
    g = np.zeros((body.n_agents * body.n_anchors, body.n_groups))
    for j, k in enumerate(body.group_index):
        if k >= 0:
            g[j * body.n_anchors : (j + 1) * body.n_anchors, k] = 1.0
    return g
