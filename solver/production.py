"""The production solver: Gauss-Newton/Levenberg–Marquardt with offsets eliminated exactly.

:class:`ProductionSolver` implements :class:`solver.api.Solver`. Per frame it

* weights every range by 1/σ² (0 for missing: NaN/inf ranges, quality 0, bad σ),
* parametrises each limb by a unit direction updated on the sphere (tangent step, then
  the exponential map) — no singularity at the poles; azimuth/polar only at the output,
* eliminates the clock offsets by weighted variable projection (per-group weighted
  means of residual and Jacobian rows), which is exact, not an alternation,
* takes Levenberg–Marquardt steps on the full kinematic-chain Jacobian, so the elbow's
  angles see the wrist's ranges and poor starts cannot diverge,
* checks observability (rank of the projected normal matrix), reports the position
  covariance K (JᵀΣ⁻¹PJ)⁻¹ Kᵀ, and
* runs a global initialiser on cold starts and whenever the warm-started fit fails the
  χ² residual test (status "reinitialised"/"lost").

All the per-frame arithmetic is one compiled numba call (:mod:`solver.kernels`);
nothing is compiled at import. :func:`warmup` compiles (or loads the on-disk cache of)
every kernel. The method is described in ``docs/solver.md``.

The kernels' arguments are assembled in one place, :class:`KernelSetup` (fixed per
solver) plus :meth:`ProductionSolver.frame_data` and :func:`new_outputs` (per frame);
the single-frame, deadline and batch paths all use them.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.api import Angles, Measurements, SolveResult, fast_constructor
from solver.body import Body
from solver.errors import OptionError, ShapeError
from solver.init import fibonacci_sphere, grid_spacing_rad, lost_threshold_table
from solver.kernels.common import (
    N_CS,
    N_SUMMARY,
    ROBUST_HUBER,
    ROBUST_NONE,
    SM_CONVERGED,
    SM_COST,
    SM_DOF,
    SM_ITERS,
    SM_STATUS,
    SM_SUMW,
    BatchOutputs,
    FrameData,
    KernelBody,
    Outputs,
    Settings,
)
from solver.kernels.status import STATUS_NAMES

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["ROBUST_MODES", "STATUS_NAMES", "KernelSetup", "PackedBody", "ProductionSolver",
           "new_outputs", "pack_body", "warmup"]

ROBUST_MODES = (None, "huber", "quality")


@dataclass(frozen=True)
class PackedBody:
    """A body flattened into the arrays the compiled kernels take.

    ``components``: agents linked by the kinematic chain or a shared clock group; they
    share no parameter or offset and are solved independently. ``comp_agents`` lists the
    agents component by component, parents first; ``loc[a]`` is the local index of agent
    a in its component; ``anc_idx[anc_ptr[a]:anc_ptr[a+1]]`` are a's chain (ancestors and
    a itself, root first).
    """

    anchors: FloatArray
    lengths: FloatArray
    base: FloatArray
    parent: IntArray
    group: IntArray
    comp_ptr: IntArray
    comp_agents: IntArray
    comp_gptr: IntArray
    comp_groups: IntArray
    loc: IntArray
    anc_ptr: IntArray
    anc_idx: IntArray
    n_agents: int
    n_anchors: int
    n_groups: int
    max_comp_agents: int
    max_depth: int

    def kernel_body(self) -> KernelBody:
        """The arrays as the kernels take them."""
        return KernelBody(self.anchors, self.lengths, self.base, self.parent, self.group,
                          self.comp_ptr, self.comp_agents, self.comp_gptr, self.comp_groups,
                          self.loc, self.anc_ptr, self.anc_idx)


@dataclass(frozen=True)
class KernelSetup:
    """Everything the kernels take that is fixed per solver: the one place their
    arguments are assembled from the solver's options (single-frame, deadline and batch
    paths alike).

    Attributes:
        body: the packed body.
        settings: the options the kernels read (covariance as configured).
        batch_settings: the same without covariance (the batch path computes none).
        sigma: the body's σ matrix (n_agents, n_anchors), m.
        quality_power: exponent applied to quality bytes (0 unless robust="quality").
        n_components: independent components of the body.
        n_offsets: offset slots of the outputs (max(n_groups, 1)).
        nan_offsets: (n_offsets,) NaN, the offsets before a group has data (each frame's
            outputs start as a copy: 1.2 µs faster than ``np.full``).
    """

    body: KernelBody
    settings: Settings
    batch_settings: Settings
    sigma: FloatArray
    quality_power: float
    n_components: int
    n_offsets: int
    nan_offsets: FloatArray


def _record_of(cls: type[Any]) -> Any:
    """``cls`` (a NamedTuple) built from one tuple of all its fields, in order, for the
    per-frame records: the class's own constructor, a Python function, costs ≈ 0.5 µs a
    call, ``tuple.__new__`` ≈ 0.15 µs."""
    return functools.partial(tuple.__new__, cls)


_new_frame_data = _record_of(FrameData)
_new_outputs = _record_of(Outputs)


def new_outputs(setup: KernelSetup, n_agents: int) -> Outputs:
    """Fresh output arrays for one frame (offsets NaN until a group has data)."""
    return _new_outputs((np.empty(n_agents), np.empty(n_agents), np.empty((n_agents, 3)),
                         np.zeros((n_agents, 3, 3)), np.empty(n_agents, dtype=np.bool_),
                         setup.nan_offsets.copy(), np.zeros((setup.n_components, N_CS)),
                         np.empty(N_SUMMARY)))


def pack_body(body: Body) -> PackedBody:
    """Flatten ``body`` for the kernels (components, chains, local indices)."""
    na = body.n_agents
    parent = np.ascontiguousarray(body.parent_index, dtype=np.int64)
    group = np.ascontiguousarray(body.group_index, dtype=np.int64)
    # union-find over chain links and shared clock groups
    root = list(range(na))

    def find(x: int) -> int:
        while root[x] != x:
            root[x] = root[root[x]]
            x = root[x]
        return x

    first_of_group: dict[int, int] = {}
    for a in range(na):
        if parent[a] >= 0:
            root[find(a)] = find(int(parent[a]))
        g = int(group[a])
        if g >= 0:
            if g in first_of_group:
                root[find(a)] = find(first_of_group[g])
            else:
                first_of_group[g] = a
    comps: dict[int, list[int]] = {}
    for a in range(na):
        comps.setdefault(find(a), []).append(a)  # body order is parents first
    ordered = sorted(comps.values(), key=lambda m: m[0])
    comp_ptr = [0]
    comp_agents: list[int] = []
    comp_gptr = [0]
    comp_groups: list[int] = []
    loc = np.zeros(na, dtype=np.int64)
    for members in ordered:
        for k, a in enumerate(members):
            loc[a] = k
        comp_agents.extend(members)
        comp_ptr.append(len(comp_agents))
        gs: list[int] = []
        for a in members:
            g = int(group[a])
            if g >= 0 and g not in gs:
                gs.append(g)
        comp_groups.extend(gs)
        comp_gptr.append(len(comp_groups))
    anc_ptr = [0]
    anc_idx: list[int] = []
    depth = 1
    for a in range(na):
        chain = []
        k = a
        while k >= 0:
            chain.append(k)
            k = int(parent[k])
        chain.reverse()
        depth = max(depth, len(chain))
        anc_idx.extend(chain)
        anc_ptr.append(len(anc_idx))
    return PackedBody(
        anchors=np.ascontiguousarray(body.anchor_positions, dtype=np.float64),
        lengths=np.ascontiguousarray(body.lengths, dtype=np.float64),
        base=np.ascontiguousarray(body.base_points, dtype=np.float64),
        parent=parent,
        group=group,
        comp_ptr=np.array(comp_ptr, dtype=np.int64),
        comp_agents=np.array(comp_agents, dtype=np.int64),
        comp_gptr=np.array(comp_gptr, dtype=np.int64),
        comp_groups=np.array(comp_groups, dtype=np.int64),
        loc=loc,
        anc_ptr=np.array(anc_ptr, dtype=np.int64),
        anc_idx=np.array(anc_idx, dtype=np.int64),
        n_agents=na,
        n_anchors=body.n_anchors,
        n_groups=body.n_groups,
        max_comp_agents=max(len(m) for m in ordered),
        max_depth=depth,
    )


class ProductionSolver:
    """The default per-frame solver (see the module docstring and ``docs/solver.md``).

    Args:
        body: the body model (anchors, chain, clock groups, σ).
        max_iterations: LM iteration cap per component and solve (default 20).
        step_tol_rad: converged when no proposed step rotates a limb by more (rad).
        decrement_tol: also converged when an accepted step's Gauss-Newton decrement
            δᵀHδ (the step in standard deviations, squared; χ² units) is below this:
            1e-6 means the estimate moved by 0.001 σ. Stops the slow linear tail of GN on
            large-residual, weakly observable frames without any statistical loss.
        newton: use the exact Hessian (Gauss-Newton matrix minus the residual-curvature
            term) whenever its damped form is positive definite; Gauss-Newton otherwise.
        robust: None (Gaussian ML), ``"huber"`` (Huber IRLS on standardised projected
            residuals) or ``"quality"`` (σ inflated by (255/q)^quality_power).
        huber_k: Huber threshold in standard deviations (1.345: 95 % efficiency).
        quality_power: exponent of the quality down-weighting.
        chi2_lost: tail probability p; a warm-started component whose cost/dof exceeds
            the p-quantile of χ²(dof)/dof is searched globally again (default 0.999).
        reinitialise: run that lost-track test at all.
        rank_rtol: relative eigenvalue (pivot) threshold of the observability test.
        covariance: compute the position covariance (a few µs on the full body).
        init_directions: grid directions of the global initialiser (Fibonacci sphere).
        init_beam: partial solutions kept per level of the initialiser.
        init_seeds: complete candidates refined by LM.
        init_iterations: LM iterations per refined candidate.
        deadline_chunk: LM iterations between two readings of the clock when a deadline
            is given.

    Raises:
        OptionError: an option out of range (named in the message); a
            :class:`~solver.errors.SolverError` and a ``ValueError``.
    """

    name = "production"

    def __init__(
        self,
        body: Body,
        *,
        max_iterations: int = 20,
        step_tol_rad: float = 1e-6,
        decrement_tol: float = 1e-6,
        newton: bool = True,
        robust: str | None = None,
        huber_k: float = 1.345,
        quality_power: float = 1.0,
        chi2_lost: float = 0.999,
        reinitialise: bool = True,
        rank_rtol: float = 1e-9,
        covariance: bool = True,
        init_directions: int = 128,
        init_beam: int = 16,
        init_seeds: int = 8,
        init_iterations: int = 30,
        deadline_chunk: int = 4,
    ) -> None:
        _check_int("max_iterations", max_iterations, 1)
        _check_pos("step_tol_rad", step_tol_rad)
        _check_pos("decrement_tol", decrement_tol)
        if robust not in ROBUST_MODES:
            raise OptionError(f"robust: {robust!r} is not one of {ROBUST_MODES}")
        _check_pos("huber_k", huber_k)
        if not (math.isfinite(quality_power) and quality_power >= 0):
            raise OptionError(f"quality_power: {quality_power} must be a number ≥ 0")
        if not 0.0 < chi2_lost < 1.0:
            raise OptionError(f"chi2_lost: {chi2_lost} must be a probability in (0, 1)")
        if not 0.0 < rank_rtol < 1.0:
            raise OptionError(f"rank_rtol: {rank_rtol} must be in (0, 1)")
        _check_int("init_directions", init_directions, 8)
        _check_int("init_beam", init_beam, 1)
        _check_int("init_seeds", init_seeds, 1)
        _check_int("init_iterations", init_iterations, 1)
        _check_int("deadline_chunk", deadline_chunk, 1)
        self.body = body
        self.max_iterations = max_iterations
        self.step_tol_rad = float(step_tol_rad)
        self.decrement_tol = float(decrement_tol)
        self.newton = bool(newton)
        self.robust = robust
        self.huber_k = float(huber_k)
        self.quality_power = float(quality_power)
        self.chi2_lost = float(chi2_lost)
        self.reinitialise = bool(reinitialise)
        self.rank_rtol = float(rank_rtol)
        self.covariance = bool(covariance)
        self.init_directions = init_directions
        self.init_beam = init_beam
        self.init_seeds = min(init_seeds, init_beam)
        self.init_iterations = init_iterations
        self.deadline_chunk = deadline_chunk
        pb = pack_body(body)
        self._packed = pb
        self._shape = (pb.n_agents, pb.n_anchors)
        self._no_quality = np.zeros((1, 1), dtype=np.uint8)
        self._groups = body.groups
        self._setup = self._kernel_setup(pb)
        self._kern: Any = None
        # Compiled overloads of the entry points for the common frame, by entry point
        # (see _call).
        self._entries: dict[str, Any] = {}

    def _kernel_setup(self, pb: PackedBody) -> KernelSetup:
        """The kernels' fixed arguments from the options (see :class:`KernelSetup`)."""
        settings = Settings(
            dirs=fibonacci_sphere(self.init_directions),
            chi2_thr=lost_threshold_table(self.chi2_lost, pb.max_comp_agents * pb.n_anchors),
            # [step tolerance (rad), decrement tolerance (χ²), Newton on/off]
            tol=np.array([self.step_tol_rad, self.decrement_tol, 1.0 if self.newton else 0.0]),
            robust=ROBUST_HUBER if self.robust == "huber" else ROBUST_NONE,
            huber_k=self.huber_k,
            rank_rtol=self.rank_rtol,
            beam=self.init_beam,
            n_seeds=self.init_seeds,
            # Two grid cells: candidates closer than that are the same basin for the beam.
            nms_cos=math.cos(1.5 * grid_spacing_rad(self.init_directions)),
            init_iter=self.init_iterations,
            reinit=self.reinitialise,
            want_cov=self.covariance,
        )
        return KernelSetup(
            body=pb.kernel_body(),
            settings=settings,
            batch_settings=settings._replace(want_cov=False),
            sigma=np.ascontiguousarray(self.body.sigma_matrix, dtype=np.float64),
            quality_power=self.quality_power if self.robust == "quality" else 0.0,
            n_components=len(pb.comp_ptr) - 1,
            n_offsets=max(pb.n_groups, 1),
            nan_offsets=np.full(max(pb.n_groups, 1), np.nan),
        )

    @property
    def kernel_setup(self) -> KernelSetup:
        """The kernels' fixed arguments for this solver (used by :mod:`solver.batch`)."""
        return self._setup

    # ------------------------------------------------------------------------------
    def _kernels(self) -> Any:
        """:mod:`solver.kernels.frame` (the entry points), imported on first use."""
        if self._kern is None:
            from solver.kernels import frame  # deferred: importing numba costs ~0.3 s

            self._kern = frame
        return self._kern

    def frame_data(self, measurements: Measurements) -> FrameData:
        """One frame's measurements as the kernels take them (contiguous float64 ranges
        and σ — the body's when not given — and uint8 quality bytes).

        Raises:
            ShapeError: an array is not (n_agents, n_anchors) (a caller bug).
        """
        ranges = measurements.ranges_m
        if ranges.shape != self._shape:
            raise ShapeError(f"ranges_m: shape {ranges.shape}, expected {self._shape} "
                             "(n_agents, n_anchors) in body order")
        if ranges.dtype != np.float64 or not ranges.flags.c_contiguous:
            ranges = np.ascontiguousarray(ranges, dtype=np.float64)
        sigma = self._setup.sigma
        if measurements.sigma_m is not None:
            sigma = np.ascontiguousarray(measurements.sigma_m, dtype=np.float64)
            if sigma.shape != self._shape:
                raise ShapeError(f"sigma_m: shape {sigma.shape}, expected {self._shape}")
        if measurements.quality is None:
            return _new_frame_data((ranges, sigma, self._no_quality, False, 0.0))
        quality = np.ascontiguousarray(measurements.quality, dtype=np.uint8)
        if quality.shape != self._shape:
            raise ShapeError(f"quality: shape {quality.shape}, expected {self._shape}")
        # quality 0 = not received, always
        return _new_frame_data((ranges, sigma, quality, True, self._setup.quality_power))

    def batch_frames(self, ranges: FloatArray, sigma_m: FloatArray | None = None,
                     quality: NDArray[np.uint8] | None = None) -> FrameData:
        """Many frames as the batch kernels take them: ``ranges`` (n_frames, n_agents,
        n_anchors) m; ``sigma_m`` (n_agents, n_anchors) or one per frame, default the
        body's; ``quality`` bytes one per frame (0 = missing).

        Raises:
            ShapeError: an array does not match the body (named in the message).
        """
        na, nr = self._shape
        r = np.ascontiguousarray(ranges, dtype=np.float64)
        if r.ndim != 3 or r.shape[1:] != (na, nr):
            raise ShapeError(f"ranges: shape {r.shape}, expected (n_frames, {na}, {nr})")
        nf = r.shape[0]
        if sigma_m is None:
            sig = self._setup.sigma[None]
        else:
            sig = np.ascontiguousarray(sigma_m, dtype=np.float64)
            if sig.shape == (na, nr):
                sig = sig[None]
            if sig.shape not in ((1, na, nr), (nf, na, nr)):
                raise ShapeError(f"sigma_m: shape {sig.shape}, expected ({na}, {nr}) or "
                                 f"({nf}, {na}, {nr})")
        if quality is None:
            return FrameData(r, sig, np.zeros((1, 1, 1), dtype=np.uint8), False, 0.0)
        q = np.ascontiguousarray(quality, dtype=np.uint8)
        if q.shape != (nf, na, nr):
            raise ShapeError(f"quality: shape {q.shape}, expected ({nf}, {na}, {nr})")
        return FrameData(r, sig, q, True, self._setup.quality_power)

    def solve_frames(self, frames: FrameData, U0: FloatArray, cold: NDArray[np.bool_], *,
                     tracking: bool, max_iterations: int, threads: int) -> BatchOutputs:
        """Solve every frame of :meth:`batch_frames` output in one compiled call (no
        covariance); the engine of :func:`solver.batch.solve_batch`.

        Frame f starts from the unit vectors ``U0[f]`` (n_agents, 3), or from a global
        search where ``cold[f]``; with ``tracking`` every frame after the first starts
        from the previous estimate. ``threads`` > 1 splits the (independent) frames over
        numba's worker threads, with identical results.
        """
        from solver.kernels import batch  # deferred: importing numba costs ~0.3 s

        setup = self._setup
        nf = frames.ranges.shape[0]
        na = self._shape[0]
        out = BatchOutputs(np.empty((nf, na)), np.empty((nf, na)), np.empty((nf, na, 3)),
                           np.full((nf, setup.n_offsets), np.nan),
                           np.empty((nf, na), dtype=np.bool_), np.zeros((nf, N_SUMMARY)))
        pb = setup.body
        cfg = setup.batch_settings
        if threads <= 1:
            batch.solve_batch_frames(pb, cfg, frames, U0, cold, tracking, max_iterations, out)
            return out
        import numba

        n_threads = min(threads, int(numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        prev = numba.get_num_threads()
        numba.set_num_threads(n_threads)
        try:
            batch.solve_batch_frames_parallel(pb, cfg, frames, U0, cold, 4 * n_threads,
                                              max_iterations, out)
        finally:
            numba.set_num_threads(prev)
        return out

    def solve(
        self,
        measurements: Measurements,
        initial: Angles | None = None,
        *,
        max_iterations: int | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """Estimate one frame (see :meth:`solver.api.Solver.solve`).

        Never raises for bad data (missing/non-finite ranges, too few ranges, degenerate
        geometry, non-finite start: cold start instead).

        Raises:
            ShapeError: arrays of the wrong shape (a caller bug, not bad data); also a
                ``ValueError``.
            OptionError: ``max_iterations`` < 1.
        """
        k = self._kernels()
        na = self._shape[0]
        frame = self.frame_data(measurements)
        U = np.empty((na, 3))
        cold = True
        if initial is not None:
            az = initial.azimuth
            po = initial.polar
            try:
                bad = az.shape != (na,) or po.shape != (na,)
            except AttributeError:  # sequences, not arrays
                bad = np.shape(az) != (na,) or np.shape(po) != (na,)
            if bad:
                raise ShapeError(f"initial: azimuth/polar shapes {np.shape(az)}/{np.shape(po)}, "
                                 f"expected ({na},)")
            # contiguous float64 always: another layout would make numba compile a new
            # specialisation (tens of seconds) in the middle of the stream
            cold = not k.angles_to_unit(np.ascontiguousarray(az, dtype=np.float64),
                                        np.ascontiguousarray(po, dtype=np.float64), U)
        mi = self.max_iterations if max_iterations is None else int(max_iterations)
        if mi < 1:
            raise OptionError(f"max_iterations: {max_iterations} must be ≥ 1")
        setup = self._setup
        out = new_outputs(setup, na)
        # The common frame (body σ, plain writeable float64 ranges and, if any, uint8
        # quality bytes, as the gateway sends) always has the same argument types (a
        # frame without quality bytes carries a writeable (1, 1) placeholder of the same
        # type), so after the first call the compiled overloads are called directly
        # (see _call). Anything else (σ given, a read-only or unaligned array) goes
        # through the dispatcher.
        ranges = frame.ranges
        quality = frame.quality
        common = (frame.sigma is setup.sigma
                  and type(ranges) is np.ndarray and ranges.flags.writeable
                  and ranges.flags.aligned
                  and type(quality) is np.ndarray and quality.flags.writeable
                  and quality.flags.aligned)
        # One compiled call with or without a deadline: the kernel reads the clock
        # between chunks of iterations itself (solver.kernels.clock).
        dl = math.inf if deadline is None else float(deadline)
        self._call(k.solve_frame, (setup.body, setup.settings, frame, U, cold, mi, dl,
                                   self.deadline_chunk, out), common)
        return self._result(out)

    def _call(self, dispatcher: Any, args: tuple[Any, ...], common: bool) -> Any:
        """``dispatcher(*args)``, through its compiled overload when ``common`` (the
        argument types never change between such calls, see :meth:`solve`): numba's
        dispatcher would otherwise type every argument of every call, which for the
        kernels' named tuples (not fingerprinted by numba's fast path) costs tens of µs.
        """
        entry = self._entries.get(dispatcher.__name__) if common else None
        if entry is not None:
            return entry(*args)
        res = dispatcher(*args)
        if common:
            self._entries[dispatcher.__name__] = compiled_entry(dispatcher, args)
        return res

    def _result(self, out: Outputs) -> SolveResult:
        """The :class:`SolveResult` of the kernel outputs ``out``."""
        summary = out.summary.tolist()
        iters = summary[SM_ITERS]
        cost = summary[SM_COST]
        dof = summary[SM_DOF]
        sumw = summary[SM_SUMW]
        # Frozen dataclasses set every field through object.__setattr__ (≈ 3 µs for the
        # ten fields here, 15 % of a warm solve); filling __dict__ directly builds the same
        # complete object. Valid because neither class has __post_init__ or __slots__
        # (checked at import below, and by a test).
        angles = _new_angles()
        angles.__dict__.update(azimuth=out.az, polar=out.po)
        res = _new_result()
        res.__dict__.update(
            angles=angles,
            positions_m=out.pos,
            # out.off has one slot even without groups: zip stops at the names
            offsets_m=dict(zip(self._groups, out.off.tolist(), strict=False)),
            iterations=int(iters),
            converged=summary[SM_CONVERGED] > 0.0,
            residual_rms_m=math.sqrt(cost / sumw) if sumw > 0.0 else math.nan,
            covariance_m2=out.cov,
            valid=out.valid,
            chi2_per_dof=cost / dof if dof > 0.0 else math.nan,
            status=STATUS_NAMES[int(summary[SM_STATUS])],
        )
        return res


def compiled_entry(dispatcher: Any, args: tuple[Any, ...]) -> Any:
    """The compiled entry point of ``dispatcher`` for exactly these argument types.

    Only for arguments whose numba types never change between calls (the caller checks
    dtype, layout, writeability and alignment of the arrays; Python scalars keep their
    type): calling it bypasses the dispatcher's per-call typing of every argument.
    """
    sig = tuple(dispatcher.typeof_pyval(a) for a in args)
    cres = dispatcher.overloads.get(sig)
    return None if cres is None else cres.entry_point


_new_angles = fast_constructor(Angles)
_new_result = fast_constructor(SolveResult)


def _check_int(name: str, v: object, lo: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise OptionError(f"{name}: {v!r} must be an integer ≥ {lo}")


def _check_pos(name: str, v: float) -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise OptionError(f"{name}: {v!r} must be a positive number")


def warmup(body: Body, **options: Any) -> float:
    """Compile (or load from the numba cache) every kernel the solver and batch use.

    Solves a synthetic frame cold and warm, also with a deadline and with quality bytes
    (one specialisation of the single-frame kernel serves all four), and as a 2-frame
    batch (the kernel :func:`solver.batch.solve_batch` runs). Returns the seconds it
    took.
    Safe to call more than once.
    """
    from solver.kinematics import distances, positions

    t0 = time.perf_counter()
    s = ProductionSolver(body, **options)
    na = body.n_agents
    az = np.linspace(-2.0, 2.0, na)
    po = np.full(na, 1.2)
    r = distances(body, positions(body, az, po))
    r = r + np.where(body.group_index[:, None] >= 0, 0.01, 0.0)
    m = Measurements(ranges_m=r)
    res = s.solve(m, None)
    s.solve(m, res.angles)
    s.solve(m, res.angles, deadline=time.perf_counter() + 1.0)
    s.solve(Measurements(ranges_m=r, quality=np.full(r.shape, 200, dtype=np.uint8)), res.angles)
    cold = np.ones(2, dtype=np.bool_)
    s.solve_frames(s.batch_frames(np.stack([r, r])), np.zeros((2, na, 3)), cold,
                   tracking=False, max_iterations=s.max_iterations, threads=1)
    return time.perf_counter() - t0
