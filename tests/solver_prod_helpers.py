"""Shared helpers of the production-solver tests and benchmark: frames, references."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver.api import Angles, Measurements
from solver.body import Body
from solver.kinematics import distances, group_matrix, position_jacobian, positions, range_jacobian

FloatArray = NDArray[np.float64]


def random_pose(body: Body, rng: np.random.Generator,
                polar_margin: float = 0.2) -> tuple[FloatArray, FloatArray]:
    """Azimuth uniform in (-π, π], polar uniform in [margin, π − margin] (rad)."""
    az = rng.uniform(-np.pi, np.pi, body.n_agents)
    po = rng.uniform(polar_margin, np.pi - polar_margin, body.n_agents)
    return az, po


def frame(body: Body, az: FloatArray, po: FloatArray, rng: np.random.Generator | None = None,
          offset_scale_m: float = 0.5, noise: bool = True) -> tuple[FloatArray, FloatArray]:
    """Pseudo-ranges (n_agents, n_anchors) for a pose, and the true offset per group (m).

    Offsets are uniform in ±offset_scale_m per clock group; Gaussian noise with the body's σ.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    d = distances(body, positions(body, az, po))
    offs = rng.uniform(-offset_scale_m, offset_scale_m, body.n_groups)
    g = body.group_index
    padded = np.concatenate([offs, [0.0]])  # index -1 (anchors' clock) → no offset
    d = d + padded[g][:, None]
    if noise:
        d = d + rng.normal(0.0, 1.0, d.shape) * body.sigma_matrix
    return d, offs


def perturb(az: FloatArray, po: FloatArray, rng: np.random.Generator,
            scale: float) -> Angles:
    """Angles moved by up to ±scale rad in each angle."""
    return Angles(azimuth=az + rng.uniform(-scale, scale, az.shape),
                  polar=np.clip(po + rng.uniform(-scale, scale, po.shape), 0.0, np.pi))


def reference_cost(body: Body, ranges: FloatArray, az: FloatArray, po: FloatArray) -> float:
    """Variable-projected weighted cost rᵀΣ⁻¹P r by dense numpy (the definition)."""
    r = (ranges - distances(body, positions(body, az, po))).ravel()
    w = (1.0 / body.sigma_matrix ** 2).ravel()
    ok = np.isfinite(r)
    r = np.where(ok, r, 0.0)
    w = np.where(ok, w, 0.0)
    G = group_matrix(body)
    if G.shape[1]:
        gw = G.T @ (w * r)
        gs = G.T @ w
        b = np.where(gs > 0, gw / np.where(gs > 0, gs, 1.0), 0.0)
        r = r - G @ b
    return float(np.sum(w * r * r))


def reference_position_cov(body: Body, az: FloatArray, po: FloatArray) -> FloatArray:
    """K (Jᵀ Σ⁻¹ P J)⁻¹ Kᵀ per agent by dense numpy in (θ, φ) coordinates, (n_agents, 3, 3)."""
    J = range_jacobian(body, az, po)
    W = np.diag((1.0 / body.sigma_matrix ** 2).ravel())
    G = group_matrix(body)
    if G.shape[1]:
        P = np.eye(J.shape[0]) - G @ np.linalg.solve(G.T @ W @ G, G.T @ W)
    else:
        P = np.eye(J.shape[0])
    C = np.linalg.inv(J.T @ W @ P @ J)
    K = position_jacobian(body, az, po)
    return np.einsum("jap,pq,jbq->jab", K, C, K)


def brute_force_ml(solver: object, body: Body, ranges: FloatArray, n_starts: int,
                   rng: np.random.Generator) -> tuple[FloatArray, float]:
    """Global minimum by brute force: LM from ``n_starts`` uniform random starts.

    Returns (positions of the best, its projected cost). ``solver`` is a
    ProductionSolver used only as a local optimiser (reinitialisation off).
    """
    best_cost = np.inf
    best_pos = np.full((body.n_agents, 3), np.nan)
    m = Measurements(ranges_m=ranges)
    for _ in range(n_starts):
        az = rng.uniform(-np.pi, np.pi, body.n_agents)
        po = np.arccos(rng.uniform(-1.0, 1.0, body.n_agents))
        res = solver.solve(m, Angles(az, po), max_iterations=100)  # type: ignore[attr-defined]
        c = reference_cost(body, ranges, res.angles.azimuth, res.angles.polar)
        if c < best_cost:
            best_cost = c
            best_pos = res.positions_m
    return best_pos, best_cost
