"""Measurement weights and the clock-offset algebra shared by the reference solvers.

* :func:`measurement_weights` turns a :class:`~solver.api.Measurements` into finite
  ranges and weights w_ij = 1/σ_ij² (1/m²), with weight 0 for every missing
  measurement (NaN/inf range, quality byte 0, non-positive or non-finite σ).
* :func:`group_offsets` is eq. 6 of the paper: for fixed trial positions the best
  offset of clock group k is the weighted mean of its residuals ψ_ij.
* :func:`project_out_offsets` is the same operation applied to vectors and Jacobian
  columns (variable projection): ``x − G (GᵀWG)⁻¹ GᵀW x`` with the measurement
  rows ordered agent-major, as everywhere in the solver package.

Everything is plain numpy on arrays shaped (n_agents, n_anchors) (or flattened
agent-major); groups without any weighted measurement get offset 0 and
``has_data`` False, never NaN.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver.api import Measurements
from solver.body import Body
from solver.errors import SolverError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def measurement_weights(body: Body, measurements: Measurements) -> tuple[FloatArray, FloatArray]:
    """Finite ranges (m, 0 where missing) and weights 1/σ² (1/m², 0 where missing).

    Raises:
        SolverError: an array has the wrong shape for ``body`` (a programming error,
            not bad data: bad values only zero their own weight).
    """
    shape = (body.n_agents, body.n_anchors)
    ranges = np.asarray(measurements.ranges_m, dtype=np.float64)
    if ranges.shape != shape:
        raise SolverError(
            f"measurements.ranges_m: shape {ranges.shape}, body {body.name!r} needs {shape} "
            "(n_agents, n_anchors)"
        )
    sigma = body.sigma_matrix
    if measurements.sigma_m is not None:
        sigma = np.asarray(measurements.sigma_m, dtype=np.float64)
        if sigma.shape != shape:
            raise SolverError(f"measurements.sigma_m: shape {sigma.shape}, expected {shape}")
    ok = np.isfinite(ranges) & np.isfinite(sigma) & (sigma > 0)
    if measurements.quality is not None:
        quality = np.asarray(measurements.quality)
        if quality.shape != shape:
            raise SolverError(f"measurements.quality: shape {quality.shape}, expected {shape}")
        ok &= quality > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        weights = np.where(ok, 1.0 / np.where(ok, sigma, 1.0) ** 2, 0.0)
    return np.where(ok, ranges, 0.0), weights


def group_offsets(
    group_index: IntArray, n_groups: int, psi: FloatArray, weights: FloatArray
) -> tuple[FloatArray, BoolArray]:
    """Eq. 6: weighted mean of the residuals ψ of each clock group (m).

    Args:
        group_index: (n_agents,) group of each agent, -1 for the anchors' clock.
        n_groups: number of offset-carrying groups.
        psi: (n_agents, n_anchors) residuals d̂_ij − ‖R_i − A'_j‖, metres.
        weights: (n_agents, n_anchors) 1/σ², 0 for missing.

    Returns:
        ``(offsets, has_data)``, each (n_groups,); a group without weight gets 0, False.
    """
    num = np.zeros(n_groups)
    den = np.zeros(n_groups)
    rows = group_index >= 0
    np.add.at(num, group_index[rows], np.sum(weights[rows] * psi[rows], axis=1))
    np.add.at(den, group_index[rows], np.sum(weights[rows], axis=1))
    has = den > 0
    out = np.divide(num, den, out=np.zeros(n_groups), where=has)
    return out, has


def offsets_per_measurement(
    group_index: IntArray, offsets: FloatArray, n_anchors: int
) -> FloatArray:
    """The offset each measurement carries, (n_agents, n_anchors), 0 for the anchors' clock."""
    padded = np.append(np.asarray(offsets, dtype=np.float64), 0.0)  # index -1 -> 0.0
    per_agent = padded[np.where(group_index >= 0, group_index, len(padded) - 1)]
    return np.repeat(per_agent[:, None], n_anchors, axis=1)


def project_out_offsets(
    group_index: IntArray, n_groups: int, x: FloatArray, weights: FloatArray
) -> FloatArray:
    """Variable projection: remove each group's weighted mean from x, row-wise per column.

    ``x`` is (n_agents·n_anchors,) or (n_agents·n_anchors, p), rows agent-major;
    ``weights`` is (n_agents, n_anchors). Returns ``P x`` with
    ``P = I − G (GᵀWG)⁻¹ GᵀW`` (groups without weight are left untouched).
    """
    n_agents, n_anchors = weights.shape
    vec = x.ndim == 1
    cols = x.reshape(n_agents, n_anchors, -1)
    out = cols.copy()
    for k in range(n_groups):
        members = group_index == k
        w = weights[members]  # (m, n_anchors)
        total = float(np.sum(w))
        if total <= 0:
            continue
        mean = np.einsum("ma,map->p", w, cols[members]) / total
        out[members] -= mean[None, None, :]
    flat: FloatArray = out.reshape(x.shape[0], -1)
    return flat[:, 0] if vec else flat
