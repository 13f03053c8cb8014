"""Shared helpers of the solver-reference tests: poses and simulated frames."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Angles, Measurements
from solver.body import Body, builtin_body

FloatArray = NDArray[np.float64]
CASES = ("synchronous", "group", "asynchronous")


def arm(case: str) -> Body:
    """The paper's arm regrouped for one clock case."""
    return builtin_body("paper_arm").with_clock_case(case)


def random_pose(rng: np.random.Generator, n: int, margin_rad: float = 0.2) -> Angles:
    """Azimuth uniform in (−π, π], polar uniform in [margin, π − margin] (the notes' draw)."""
    return Angles(rng.uniform(-np.pi, np.pi, n), rng.uniform(margin_rad, np.pi - margin_rad, n))


def true_offsets(body: Body, rng: np.random.Generator, scale_m: float = 0.3) -> FloatArray:
    """Random clock offsets, one per group, metres."""
    return rng.normal(0.0, scale_m, body.n_groups)


def frame(
    body: Body,
    pose: Angles,
    rng: np.random.Generator | None = None,
    offsets_m: FloatArray | None = None,
) -> Measurements:
    """Pseudo-ranges of ``pose``: true distance + group offset (+ N(0, σ²) noise if rng)."""
    d = kinematics.distances(body, kinematics.positions(body, pose.azimuth, pose.polar))
    if offsets_m is not None and body.n_groups:
        per_agent = np.where(body.group_index >= 0, offsets_m[np.maximum(body.group_index, 0)],
                             0.0)
        d = d + per_agent[:, None]
    if rng is not None:
        d = d + rng.normal(0.0, 1.0, d.shape) * body.sigma_matrix
    return Measurements(ranges_m=d)


def truth_positions(body: Body, pose: Angles) -> FloatArray:
    """Agent positions of ``pose``, (n_agents, 3), m."""
    return kinematics.positions(body, pose.azimuth, pose.polar)
