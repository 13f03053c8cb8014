"""Can this body be tracked at all? Its anchor geometry over the limbs' reachable poses.

A body file can describe a harness that no solver can track: anchors that coincide
(every round unobservable) or that lie in one plane, where every pose whose mirror
image across that plane is reachable too has a twin that produces the same ranges — the
solver then reports a small ``position_std`` for whichever of the two it found, right
or wrong. :func:`analyse_geometry` finds both before the first round:

* **anchors**: pairs closer than :data:`COINCIDE_M`; the spread of the distinct anchors
  along their principal axes (singular values of the centred positions, RMS metres),
  from which they are *collinear* or *coplanar* (thinner than :data:`PLANE_M`);
* **reachable poses**: each agent's limb direction over the sphere (the body model has
  no joint limits), ``n_poses`` random poses of the whole body; at each, the Cramér–Rao
  bound (:func:`solver.crlb.information_bound`, clock offsets as nuisance parameters):
  the share of poses where an agent is unobservable, and the median bound;
* **mirror poses**: at each sampled pose, the ranges are fitted again from the pose
  reflected across the anchors' best-fit plane (:func:`solver.ml.refine_fit`, offsets
  eliminated, noise-free ranges of the true pose); a fit that ends farther than
  :data:`MIRROR_MIN_M` and 3 bounds from the truth with a χ² below
  :data:`MIRROR_CHI2` is a twin that noise cannot tell apart.

The verdicts (:class:`GeometryFinding`) are errors when the body cannot be tracked
(coinciding anchors leaving fewer than :data:`MIN_ANCHORS` distinct, an agent
unobservable in most poses) and warnings otherwise, each with its numbers.
:class:`MirrorCheck` is the run-time side: for a body with a mirror plane it turns a
round's estimate into the extra mean squared position error the twin stands for.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Measurements
from solver.body import Body
from solver.crlb import information_bound
from solver.ml import ml_cost, refine_fit
from solver.offsets import measurement_weights

FloatArray = NDArray[np.float64]

#: Anchors closer than this are the same point (m).
COINCIDE_M = 1e-3
#: Fewest distinct anchors a body needs (3 positions in space; fewer leave every pose
#: with a continuum of solutions).
MIN_ANCHORS = 3
#: Distinct anchors whose RMS distance from their best-fit plane is below this are
#: coplanar (m): at the paper's 3 mm ranging σ a thinner spread does not separate a
#: pose from its mirror image.
PLANE_M = 0.01
#: ... and from their best-fit line (m).
LINE_M = 0.01
#: A mirror fit whose χ² (σ-normalised squared range mismatch) stays below this is
#: indistinguishable from the truth with the body's noise (a 3σ mismatch).
MIRROR_CHI2 = 9.0
#: A mirror fit nearer the truth than this is the same solution (m).
MIRROR_MIN_M = 0.02
#: An agent unobservable in more than this share of its reachable poses cannot be
#: tracked: an error, not a warning.
UNOBSERVABLE_ERROR_SHARE = 0.5
#: Reported shares below this are noise of the sampling.
SHARE_REPORTED = 0.01


@dataclass(frozen=True)
class GeometryFinding:
    """One verdict on the body.

    Attributes:
        severity: ``"error"`` (the body cannot be tracked: refuse it) or ``"warning"``.
        code: ``anchors_coincide``, ``too_few_anchors``, ``anchors_collinear``,
            ``anchors_coplanar``, ``unobservable``, ``mirror``.
        message: what was found, with its numbers, and what would help.
    """

    severity: str
    code: str
    message: str


@dataclass(frozen=True)
class GeometryReport:
    """The analysis of one body (see the module docstring).

    Attributes:
        anchor_spread_m: RMS spread of the distinct anchors along their principal axes,
            largest first, m.
        plane_normal: unit normal of the anchors' best-fit plane.
        plane_point_m: a point of it (the anchors' centroid), m.
        n_poses: poses sampled.
        unobservable_share: per agent, share of the poses where it is unobservable.
        median_bound_m: per agent, the median CRLB (RMS position error bound) over the
            observable poses, m (inf when never observable).
        mirror_share: per agent, share of the poses with an indistinguishable mirror twin.
        findings: the verdicts, errors first.
    """

    anchor_spread_m: tuple[float, float, float]
    plane_normal: tuple[float, float, float]
    plane_point_m: tuple[float, float, float]
    n_poses: int
    unobservable_share: dict[str, float]
    median_bound_m: dict[str, float]
    mirror_share: dict[str, float]
    findings: tuple[GeometryFinding, ...]

    @property
    def errors(self) -> tuple[GeometryFinding, ...]:
        """The findings that make the body untrackable."""
        return tuple(f for f in self.findings if f.severity == "error")

    @property
    def has_mirror(self) -> bool:
        """Some reachable poses have an indistinguishable mirror twin."""
        return any(v >= SHARE_REPORTED for v in self.mirror_share.values())


def _distinct_anchors(anchors: FloatArray) -> tuple[FloatArray, list[tuple[int, int, float]]]:
    keep: list[int] = []
    pairs: list[tuple[int, int, float]] = []
    for j in range(anchors.shape[0]):
        near = [(k, float(np.linalg.norm(anchors[j] - anchors[k]))) for k in keep]
        close = [(k, d) for k, d in near if d < COINCIDE_M]
        if close:
            pairs.append((close[0][0], j, close[0][1]))
        else:
            keep.append(j)
    return anchors[keep], pairs


def _principal(points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(centroid, RMS spread along the principal axes, largest first, axes as rows)."""
    centroid = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - centroid, full_matrices=True)
    spread = np.zeros(3)
    spread[: s.size] = s / math.sqrt(points.shape[0])
    return centroid, spread, vt


def _random_directions(rng: np.random.Generator, shape: tuple[int, ...]
                       ) -> tuple[FloatArray, FloatArray]:
    """Azimuth and polar angles of directions uniform on the sphere, rad."""
    az = rng.uniform(-math.pi, math.pi, shape)
    po = np.arccos(rng.uniform(-1.0, 1.0, shape))
    return az, po


def reflect_angles(azimuth: FloatArray, polar: FloatArray, normal: FloatArray
                   ) -> tuple[FloatArray, FloatArray]:
    """Each limb direction reflected across a plane of unit ``normal``, rad."""
    u = kinematics.unit_vectors(azimuth, polar)
    r = u - 2.0 * (u @ normal)[:, None] * normal[None, :]
    return kinematics.angles_from_vectors(r)


def _anchor_findings(body: Body, spread: FloatArray,
                     pairs: list[tuple[int, int, float]], n_distinct: int
                     ) -> list[GeometryFinding]:
    names = [a.name for a in body.anchors]
    out: list[GeometryFinding] = []
    same: dict[int, list[int]] = {}
    for a, b, _ in pairs:
        same.setdefault(a, [a]).append(b)
    for group in same.values():
        listed = ", ".join(names[k] for k in group[:-1]) + f" and {names[group[-1]]}"
        out.append(GeometryFinding(
            "error" if n_distinct < MIN_ANCHORS else "warning", "anchors_coincide",
            f"anchors {listed} are at the same point (within {COINCIDE_M * 1e3:.0f} mm: "
            "a copy-and-paste error in the body file?)"))
    if n_distinct < MIN_ANCHORS:
        out.append(GeometryFinding(
            "error", "too_few_anchors",
            f"only {n_distinct} distinct anchor position(s): at least {MIN_ANCHORS} are "
            "needed for any pose to be observable"))
    elif spread[1] < LINE_M:
        out.append(GeometryFinding(
            "warning", "anchors_collinear",
            f"the anchors lie within {spread[1] * 1e3:.1f} mm (RMS) of a line: every pose "
            "can turn about it unseen; spread them over the torso"))
    elif spread[2] < PLANE_M:
        out.append(GeometryFinding(
            "warning", "anchors_coplanar",
            f"the anchors lie within {spread[2] * 1e3:.1f} mm (RMS) of a plane (spread "
            f"{spread[0] * 1e3:.0f} x {spread[1] * 1e3:.0f} mm in it): a pose and its "
            "mirror image across it give nearly the same ranges; move an anchor "
            f"{PLANE_M * 1e2:.0f} cm or more out of it (e.g. to the side or the back)"))
    return out


def analyse_geometry(body: Body, *, n_poses: int = 64, seed: int = 0) -> GeometryReport:
    """Analyse ``body``'s anchors over ``n_poses`` random reachable poses.

    Deterministic for a given ``seed``. Costs a few milliseconds per pose (the mirror
    fits only when the anchors are near-coplanar).

    Raises:
        ValueError: ``n_poses`` < 1.
    """
    if n_poses < 1:
        raise ValueError(f"n_poses: {n_poses} must be at least 1")
    anchors = np.asarray(body.anchor_positions, dtype=np.float64)
    distinct, pairs = _distinct_anchors(anchors)
    centroid, spread, axes = _principal(distinct)
    normal = axes[2] if axes.shape[0] >= 3 else np.array([0.0, 0.0, 1.0])
    findings = _anchor_findings(body, spread, pairs, distinct.shape[0])
    # Mirror twins need a plane to mirror across; without one the fits cost time only.
    look_for_mirrors = spread[2] < 2.0 * PLANE_M and distinct.shape[0] >= MIN_ANCHORS
    names = body.agent_names
    n = body.n_agents
    weights = 1.0 / body.sigma_matrix ** 2
    rng = np.random.default_rng(seed)
    unobs = np.zeros(n)
    mirrors = np.zeros(n)
    bounds: list[list[float]] = [[] for _ in range(n)]
    for _ in range(n_poses):
        az, po = _random_directions(rng, (n,))
        cr = information_bound(body, az, po, weights)
        unobs += ~cr.observable
        for j in np.flatnonzero(cr.observable):
            bounds[j].append(float(cr.rmse_bound_m[j]))
        if look_for_mirrors:
            mirrors += _mirror_twins(body, az, po, weights, normal, cr.rmse_bound_m)
    unobs_share = unobs / n_poses
    mirror_share = mirrors / n_poses
    median = [float(np.median(b)) if b else math.inf for b in bounds]
    findings += _pose_findings(names, unobs_share, mirror_share, median)
    findings.sort(key=lambda f: f.severity != "error")
    return GeometryReport(
        anchor_spread_m=(float(spread[0]), float(spread[1]), float(spread[2])),
        plane_normal=(float(normal[0]), float(normal[1]), float(normal[2])),
        plane_point_m=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
        n_poses=n_poses,
        unobservable_share=dict(zip(names, unobs_share.tolist(), strict=True)),
        median_bound_m=dict(zip(names, median, strict=True)),
        mirror_share=dict(zip(names, mirror_share.tolist(), strict=True)),
        findings=tuple(findings),
    )


@functools.lru_cache(maxsize=16)
def body_geometry(body: Body) -> GeometryReport:
    """:func:`analyse_geometry` with its defaults, once per body (bodies are frozen):
    configuration loading, check-config and the daemon's start all ask for it."""
    return analyse_geometry(body)


def _mirror_twins(body: Body, az: FloatArray, po: FloatArray, weights: FloatArray,
                  normal: FloatArray, bound_m: FloatArray) -> FloatArray:
    """1.0 for each agent whose position has an indistinguishable twin at this pose."""
    truth = kinematics.positions(body, az, po)
    ranges = kinematics.distances(body, truth)
    raz, rpo = reflect_angles(az, po, normal)
    x0 = np.stack([raz, rpo], axis=1).reshape(-1)
    x, cost, _, _ = refine_fit(body, ranges, weights, x0, 1e-10, 200)
    if not cost < MIRROR_CHI2:
        return np.zeros(body.n_agents)
    twin = kinematics.positions(body, x[0::2], x[1::2])
    apart = np.linalg.norm(twin - truth, axis=1)
    limit = np.maximum(MIRROR_MIN_M, 3.0 * np.where(np.isfinite(bound_m), bound_m, 0.0))
    return (apart > limit).astype(np.float64)


def _pose_findings(names: tuple[str, ...], unobs: FloatArray, mirror: FloatArray,
                   median: list[float]) -> list[GeometryFinding]:
    out: list[GeometryFinding] = []
    for j, name in enumerate(names):
        if unobs[j] >= SHARE_REPORTED:
            severe = unobs[j] > UNOBSERVABLE_ERROR_SHARE
            out.append(GeometryFinding(
                "error" if severe else "warning", "unobservable",
                f"agent {name} is unobservable in {100 * unobs[j]:.0f} % of its reachable "
                "poses: too few anchors see it independently"))
        if mirror[j] >= SHARE_REPORTED:
            out.append(GeometryFinding(
                "warning", "mirror",
                f"agent {name}: {100 * mirror[j]:.0f} % of its reachable poses have a "
                f"mirror twin the ranges cannot tell apart (median bound "
                f"{median[j] * 1e2:.1f} cm); its position_std includes the twin while "
                "the fit cannot exclude it"))
    return out


class MirrorCheck:
    """Run-time side of a mirror plane: how much a round's twin adds to its error.

    For a round's estimate it fits the measured ranges again from the estimate reflected
    across the plane, compares the two fits' χ² (Δ) and gives each agent the extra mean
    squared error ``p · D²`` of the twin, ``D`` its distance from the estimate and
    ``p = 1 / (1 + exp(Δ / 2))`` the twin's probability against the estimate (equal
    priors). Only built for bodies whose :attr:`GeometryReport.has_mirror` is set: a
    few milliseconds per round.

    Args:
        body: the body.
        report: its analysis (the plane).
    """

    def __init__(self, body: Body, report: GeometryReport) -> None:
        self.body = body
        self.normal = np.asarray(report.plane_normal, dtype=np.float64)

    def extra_mse_m2(self, measurements: Measurements, azimuth: FloatArray,
                     polar: FloatArray) -> FloatArray:
        """Per agent, the twin's extra mean squared position error, m² (0: no twin).

        Args:
            measurements: the round's ranges in body order.
            azimuth, polar: the round's estimate, rad.

        Raises:
            SolverError: measurement arrays of the wrong shape.
        """
        body = self.body
        n = body.n_agents
        if not (np.all(np.isfinite(azimuth)) and np.all(np.isfinite(polar))):
            return np.zeros(n)
        r, weights = measurement_weights(body, measurements)
        best = ml_cost(body, r, weights, azimuth, polar)
        raz, rpo = reflect_angles(azimuth, polar, self.normal)
        x0 = np.stack([raz, rpo], axis=1).reshape(-1)
        x, cost, _, _ = refine_fit(body, r, weights, x0, 1e-8, 50)
        delta = cost - best
        if not math.isfinite(delta):
            return np.zeros(n)
        p = 1.0 / (1.0 + math.exp(min(delta / 2.0, 700.0)))
        est = kinematics.positions(body, azimuth, polar)
        twin = kinematics.positions(body, x[0::2], x[1::2])
        d2 = np.sum((twin - est) ** 2, axis=1)
        return np.asarray(p * d2)


__all__ = [
    "GeometryFinding",
    "GeometryReport",
    "MirrorCheck",
    "analyse_geometry",
    "body_geometry",
    "reflect_angles",
]
