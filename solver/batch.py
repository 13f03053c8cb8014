"""Many frames in one compiled call: offline replay, simulation studies, benchmarks.

:func:`solve_batch` runs the production solver's per-frame kernel over every frame in a
compiled loop (one workspace for the whole batch; the kernel call is
:meth:`solver.production.ProductionSolver.solve_frames`). Each frame starts from its own
row of ``initial`` (warm), from a global search (``initial=None``), or — ``tracking=True`` — from
the previous frame's estimate, the way the daemon runs live.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.api import Angles
from solver.body import Body
from solver.errors import OptionError, ShapeError
from solver.kernels.common import SM_CONVERGED, SM_COST, SM_DOF, SM_ITERS, SM_STATUS, SM_SUMW
from solver.kernels.status import STATUS_NAMES
from solver.production import ProductionSolver

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BatchResult:
    """Per-frame results as arrays (frame index first).

    Attributes:
        azimuth, polar: (n_frames, n_agents), rad; azimuth in (-π, π], polar in [0, π].
        positions_m: (n_frames, n_agents, 3), m.
        offsets_m: (n_frames, n_groups), m, columns in ``groups`` order (NaN: no data).
        groups: clock-group names of the offset columns.
        iterations: (n_frames,) LM iterations (max over components, initialiser included).
        converged: (n_frames,) bool.
        residual_rms_m: (n_frames,) weighted residual RMS, m (NaN without data).
        chi2_per_dof: (n_frames,) (NaN without degrees of freedom).
        valid: (n_frames, n_agents) bool.
        status: (n_frames,) status codes; ``STATUS_NAMES[code]`` is the string.
    """

    azimuth: FloatArray
    polar: FloatArray
    positions_m: FloatArray
    offsets_m: FloatArray
    groups: tuple[str, ...]
    iterations: NDArray[np.int64]
    converged: NDArray[np.bool_]
    residual_rms_m: FloatArray
    chi2_per_dof: FloatArray
    valid: NDArray[np.bool_]
    status: NDArray[np.int64]

    def angles(self, frame: int) -> Angles:
        """The estimate of one frame as :class:`Angles`."""
        return Angles(azimuth=self.azimuth[frame].copy(), polar=self.polar[frame].copy())

    def status_name(self, frame: int) -> str:
        """The status string of one frame."""
        return STATUS_NAMES[int(self.status[frame])]


def solve_batch(
    body: Body,
    ranges: FloatArray,
    initial: Angles | None = None,
    *,
    tracking: bool = False,
    sigma_m: FloatArray | None = None,
    quality: NDArray[np.uint8] | None = None,
    max_iterations: int = 20,
    threads: int = 1,
    **options: Any,
) -> BatchResult:
    """Solve every frame of ``ranges`` (n_frames, n_agents, n_anchors), metres, NaN missing.

    Args:
        body: the body model.
        ranges: pseudo-ranges per frame, agents in body order.
        initial: warm starts, ``Angles`` with (n_frames, n_agents) arrays (or (n_agents,)
            arrays, used for every frame); None: global search per frame (or for the first
            frame only with ``tracking``). Non-finite rows are cold-started.
        tracking: start each frame from the previous frame's estimate (live replay).
        sigma_m: per-measurement σ, (n_agents, n_anchors) or per frame; default the body's.
        quality: quality bytes per frame (n_frames, n_agents, n_anchors); 0 = missing.
        max_iterations: LM iteration cap per frame.
        threads: > 1 splits independent frames over numba worker threads (not with
            ``tracking``, whose frames depend on each other); results are identical.
        **options: further :class:`~solver.production.ProductionSolver` options
            (``robust``, ``step_tol_rad``, ``chi2_lost``, ``init_directions``, …).

    Raises:
        ShapeError: shapes that do not match the body.
        OptionError: bad options.
        (Both are :class:`~solver.errors.SolverError` and ``ValueError``.)
    """
    solver = ProductionSolver(body, max_iterations=max_iterations, **options)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise OptionError(f"threads: {threads!r} must be an integer ≥ 1")
    if threads > 1 and tracking:
        raise OptionError("threads: tracking runs frames in sequence; use threads=1")
    na = body.n_agents
    frames = solver.batch_frames(ranges, sigma_m, quality)
    nf = frames.ranges.shape[0]
    U0 = np.zeros((nf, na, 3))
    cold = np.ones(nf, dtype=np.bool_)
    if initial is not None:
        az = np.asarray(initial.azimuth, dtype=np.float64)
        po = np.asarray(initial.polar, dtype=np.float64)
        if az.shape == (na,):
            az = np.broadcast_to(az, (nf, na))
        if po.shape == (na,):
            po = np.broadcast_to(po, (nf, na))
        if az.shape != (nf, na) or po.shape != (nf, na):
            raise ShapeError(f"initial: shapes {az.shape}/{po.shape}, expected ({nf}, {na})")
        sp = np.sin(po)
        U0[..., 0] = np.cos(az) * sp
        U0[..., 1] = np.sin(az) * sp
        U0[..., 2] = np.cos(po)
        cold = ~np.all(np.isfinite(U0), axis=(1, 2))
        U0[cold] = 0.0
    out = solver.solve_frames(frames, U0, cold, tracking=tracking,
                              max_iterations=max_iterations, threads=threads)
    summ = out.summary
    cost = summ[:, SM_COST]
    dof = summ[:, SM_DOF]
    sumw = summ[:, SM_SUMW]
    with np.errstate(divide="ignore", invalid="ignore"):
        rms = np.where(sumw > 0, np.sqrt(cost / np.where(sumw > 0, sumw, 1.0)), np.nan)
        chi2 = np.where(dof > 0, cost / np.where(dof > 0, dof, 1.0), np.nan)
    return BatchResult(
        azimuth=out.az,
        polar=out.po,
        positions_m=out.pos,
        offsets_m=out.off[:, : body.n_groups],
        groups=body.groups,
        iterations=summ[:, SM_ITERS].astype(np.int64),
        converged=summ[:, SM_CONVERGED] > 0,
        residual_rms_m=rms,
        chi2_per_dof=chi2,
        valid=out.valid,
        status=summ[:, SM_STATUS].astype(np.int64),
    )
