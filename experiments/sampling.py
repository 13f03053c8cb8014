"""Seeded random draws: poses, random initial guesses, clock offsets and ranging noise.

Common random numbers: a trial's draws depend only on (seed, stream, index), never on
the clock case, the method or how many trials run. The clock cases of one trial thus
share the pose, the random start and the noise and differ only in their offsets, which
the estimators eliminate; comparisons between cases are paired and far less noisy than
independent draws, and ``--trials N`` reproduces the first N trials of a longer run.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Angles
from solver.body import Body

FloatArray = NDArray[np.float64]


def trial_rng(seed: int, stream: str, index: int) -> np.random.Generator:
    """The generator of trial ``index`` of ``stream`` (e.g. ``"arm"``) under ``seed``."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed {seed} and index {index} must be non-negative")
    key = zlib.crc32(stream.encode("utf-8"))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, key, index])))


def sample_angles(rng: np.random.Generator, n_agents: int, polar_margin_rad: float) -> Angles:
    """Independent limb orientations: azimuth U[-π, π), polar U[margin, π - margin], rad."""
    azimuth = rng.uniform(-np.pi, np.pi, n_agents)
    polar = rng.uniform(polar_margin_rad, np.pi - polar_margin_rad, n_agents)
    return Angles(azimuth=azimuth, polar=polar)


@dataclass(frozen=True)
class TrialDraw:
    """The random part of one frame.

    Attributes:
        truth: the true pose (rad).
        initial: a random initial guess, independent of the truth, same distribution (rad).
        unit_noise: standard-normal draws, shape (n_agents, n_anchors); scaled by the
            body's per-measurement σ when the ranges are formed.
        unit_offsets: U[-1, 1] draws, one per agent; clock group k uses entry k, scaled
            by the offset range.
    """

    truth: Angles
    initial: Angles
    unit_noise: FloatArray
    unit_offsets: FloatArray


def draw_trial(
    body: Body, rng: np.random.Generator, polar_margin_rad: float, truth: Angles | None = None
) -> TrialDraw:
    """Draw one frame's pose (unless ``truth`` is given), random start, noise and offsets.

    The draw order is fixed so the same generator state gives the same frame.
    """
    drawn = sample_angles(rng, body.n_agents, polar_margin_rad)
    initial = sample_angles(rng, body.n_agents, polar_margin_rad)
    unit_noise = rng.standard_normal((body.n_agents, body.n_anchors))
    unit_offsets = rng.uniform(-1.0, 1.0, body.n_agents)
    return TrialDraw(
        truth=drawn if truth is None else truth,
        initial=initial,
        unit_noise=unit_noise,
        unit_offsets=unit_offsets,
    )


def true_positions(body: Body, angles: Angles) -> FloatArray:
    """Agent positions of a pose, shape (n_agents, 3), m (eq. 1 through the chain)."""
    return kinematics.positions(body, angles.azimuth, angles.polar)


def group_offsets(body: Body, unit_offsets: FloatArray, offset_max_m: float) -> FloatArray:
    """The range offset b_k of each clock group of ``body``, shape (n_groups,), m."""
    return np.asarray(unit_offsets[: body.n_groups] * offset_max_m, dtype=np.float64)


def simulate_ranges(body: Body, draw: TrialDraw, offset_max_m: float) -> FloatArray:
    """Pseudo-ranges of one frame (eq. 3): true distance + group offset + N(0, σ²), m.

    Shape (n_agents, n_anchors). The grouping (clock case) is the body's own; agents on
    the anchors' clock get no offset. σ per measurement is ``body.sigma_matrix``.
    """
    distances = kinematics.distances(body, true_positions(body, draw.truth))
    offsets = group_offsets(body, draw.unit_offsets, offset_max_m)
    gi = body.group_index
    per_agent = np.where(gi >= 0, offsets[np.maximum(gi, 0)] if offsets.size else 0.0, 0.0)
    return np.asarray(
        distances + per_agent[:, None] + body.sigma_matrix * draw.unit_noise, dtype=np.float64
    )
