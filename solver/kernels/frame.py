"""The phases of one frame and the single-frame entry point.

:func:`solve_frame` chains the phases (:func:`begin_frame`, :func:`init_all`,
:func:`iterate_all`, :func:`reinit_all`, :func:`finalize_all`) in one compiled call;
with a deadline it iterates in chunks and reads the clock in between
(:mod:`solver.kernels.clock`), so a solve under a deadline is one call too.
"""

from __future__ import annotations

import math

import numpy as np

from solver.kernels.clock import monotonic_s
from solver.kernels.common import (
    CS_CONVERGED,
    CS_ITERS,
    CS_STATUS,
    FrameData,
    KernelBody,
    Outputs,
    Settings,
    Workspace,
)
from solver.kernels.finalize import finalize_comp, summarise
from solver.kernels.geometry import angles_to_unit, component_of, compute_weights
from solver.kernels.global_init import (
    init_comp,
    init_escalate,
    lost_test,
    restore_comp,
    save_comp,
)
from solver.kernels.jit import inline_kernel, kernel
from solver.kernels.lm import lm_comp, objective_comp
from solver.kernels.status import ST_DEADLINE, ST_LOST, ST_MAX_ITER, ST_OK, ST_REINIT
from solver.kernels.workspace import workspace_for

# What the Python side calls (angles_to_unit re-exported for it).
__all__ = ["angles_to_unit", "solve_frame", "solve_frame_ws"]


@kernel
def begin_frame(frame: FrameData, ws: Workspace, cstats: np.ndarray) -> None:
    """Measurement weights into ws.w_base (see :func:`compute_weights`); every component
    active with fresh LM damping; statistics zeroed."""
    ranges, sigma, quality, use_quality, quality_power = frame
    w_base, lam_state, active = ws.w_base, ws.lam_state, ws.active
    compute_weights(ranges, sigma, quality, use_quality, quality_power, w_base)
    for c in range(lam_state.shape[0]):
        lam_state[c, 0] = 0.0
        lam_state[c, 1] = 0.0
        active[c] = True
    cstats[:, :] = 0.0


@inline_kernel
def init_all(pb: KernelBody, cfg: Settings, ranges: np.ndarray, ws: Workspace, U: np.ndarray,
             cstats: np.ndarray) -> None:
    """Cold start: global initialiser for every component."""
    for c in range(pb.comp_ptr.shape[0] - 1):
        _b, it0 = init_escalate(c, pb, cfg, U, ranges, ws)
        cstats[c, CS_ITERS] += it0


@inline_kernel
def iterate_all(pb: KernelBody, cfg: Settings, ranges: np.ndarray, ws: Workspace,
                budget: int, U: np.ndarray, cstats: np.ndarray) -> bool:
    """Up to ``budget`` LM iterations for every still-active component (ws.active);
    True when all are done."""
    all_done = True
    for c in range(pb.comp_ptr.shape[0] - 1):
        if not ws.active[c]:
            continue
        it, conv = lm_comp(c, pb, cfg, U, ranges, ws, budget, ws.no_trace)
        cstats[c, CS_ITERS] += it
        if conv:
            ws.active[c] = False
            cstats[c, CS_CONVERGED] = 1.0
            cstats[c, CS_STATUS] = ST_OK
        else:
            cstats[c, CS_STATUS] = ST_MAX_ITER
            all_done = False
    return all_done


@inline_kernel
def research_comp(c: int, pb: KernelBody, cfg: Settings, ranges: np.ndarray, ws: Workspace,
                  max_iter: int, obj: float, U: np.ndarray, cstats: np.ndarray) -> None:
    """Component c failed the lost-track test at objective ``obj``: a global search plus
    up to ``max_iter`` LM iterations, and the better solution is kept.

    Status becomes "reinitialised" when the global search replaced the warm solution and
    "lost" when the kept solution still fails the residual test.
    """
    agents = component_of(pb, c).agents
    keep = np.empty((agents.shape[0], 3))
    save_comp(agents, U, keep)
    # no escalation here: most failed tests are the test's own 1-in-1000 false alarms,
    # for which a second, larger search would only find the warm solution again
    _b, it0 = init_comp(c, pb, cfg, U, ranges, ws, cfg.beam, cfg.n_seeds)
    it2, conv2 = lm_comp(c, pb, cfg, U, ranges, ws, max_iter, ws.no_trace)
    cstats[c, CS_ITERS] += it0 + it2
    obj_i = objective_comp(c, pb, cfg, U, ranges, ws)
    if obj_i < obj:
        obj = obj_i
        cstats[c, CS_CONVERGED] = 1.0 if conv2 else 0.0
        cstats[c, CS_STATUS] = ST_REINIT if conv2 else ST_MAX_ITER
    else:
        restore_comp(agents, keep, U)
    if lost_test(c, pb, cfg, ws.w_base, obj):
        cstats[c, CS_STATUS] = ST_LOST


@inline_kernel
def reinit_all(pb: KernelBody, cfg: Settings, ranges: np.ndarray, ws: Workspace,
               max_iter: int, U: np.ndarray, cstats: np.ndarray) -> None:
    """Lost-track test of every component (warm starts only); a failing one is searched
    again (:func:`research_comp`)."""
    for c in range(pb.comp_ptr.shape[0] - 1):
        obj = objective_comp(c, pb, cfg, U, ranges, ws)
        if lost_test(c, pb, cfg, ws.w_base, obj):
            research_comp(c, pb, cfg, ranges, ws, max_iter, obj, U, cstats)


@inline_kernel
def finalize_all(pb: KernelBody, cfg: Settings, ranges: np.ndarray, ws: Workspace,
                 U: np.ndarray, out: Outputs) -> None:
    """Outputs of every component (:func:`finalize_comp`), then the frame summary."""
    for c in range(pb.comp_ptr.shape[0] - 1):
        finalize_comp(c, pb, cfg, U, ranges, ws, out)
    summarise(out.cstats, out.valid, out.summary)


@inline_kernel
def solve_frame_ws(pb: KernelBody, cfg: Settings, frame: FrameData, U: np.ndarray,
                   cold: bool, max_iter: int, deadline_s: float, chunk: int, ws: Workspace,
                   out: Outputs) -> None:
    """Solve one frame with a caller-provided workspace.

    ``U`` (n_agents, 3) holds the start directions (ignored when ``cold``) and receives
    the solution; at most ``max_iter`` LM iterations per component after any search.
    ``deadline_s``: a CLOCK_MONOTONIC time (``time.perf_counter()``'s, s) or inf for
    none. With a deadline the iterations run ``chunk`` at a time with the clock read in
    between; components still iterating at the deadline get status "deadline", and the
    lost-track test runs only if time is left. The global search of a cold start is not
    interrupted (it is bounded by its beam).
    """
    ranges = frame.ranges
    cstats = out.cstats
    begin_frame(frame, ws, cstats)
    if cold:
        init_all(pb, cfg, ranges, ws, U, cstats)
    # one call site of the iterations (a second would double LLVM's work on them):
    # without a deadline the whole budget at once
    timed = not math.isinf(deadline_s)
    step = chunk if timed else max_iter
    hit = False
    used = 0
    while used < max_iter:
        if timed and monotonic_s() >= deadline_s:
            hit = True
            break
        n = min(step, max_iter - used)
        if iterate_all(pb, cfg, ranges, ws, n, U, cstats):
            break
        used += n
    if hit:
        active = ws.active
        for c in range(pb.comp_ptr.shape[0] - 1):
            if active[c]:
                cstats[c, CS_STATUS] = ST_DEADLINE
    elif cfg.reinit and not cold and (not timed or monotonic_s() < deadline_s):
        reinit_all(pb, cfg, ranges, ws, max_iter, U, cstats)
    finalize_all(pb, cfg, ranges, ws, U, out)


@kernel
def solve_frame(pb: KernelBody, cfg: Settings, frame: FrameData, U: np.ndarray, cold: bool,
                max_iter: int, deadline_s: float, chunk: int, out: Outputs) -> None:
    """Solve one frame in one call (its own workspace); see :func:`solve_frame_ws`."""
    solve_frame_ws(pb, cfg, frame, U, cold, max_iter, deadline_s, chunk, workspace_for(pb),
                   out)
