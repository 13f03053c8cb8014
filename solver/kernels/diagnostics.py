"""Entry points for tests and diagnostics, on the same code paths as the solver."""

from __future__ import annotations

import numpy as np

from solver.kernels.common import KernelBody, Settings
from solver.kernels.geometry import (
    accel_comp,
    build_comp,
    component_of,
    cost_comp,
    forward_comp,
    resid_comp,
)
from solver.kernels.jit import kernel
from solver.kernels.lm import lm_comp
from solver.kernels.workspace import workspace_for


@kernel
def normal_equations(pb: KernelBody, ranges: np.ndarray, w: np.ndarray, U: np.ndarray, c: int,
                     dlt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray,
                                               np.ndarray]:
    """(H, g, cost, E, Jᵀ W P c) of component c at U with weights w (m⁻²), exactly as the
    LM loop builds them; the last for the step ``dlt`` (component columns, see
    :func:`~solver.kernels.geometry.accel_comp`)."""
    ws = workspace_for(pb)
    ws.cur.w[:, :] = w
    comp = component_of(pb, c)
    cur = ws.cur
    forward_comp(comp, U, ws.A)
    resid_comp(comp, ws.A, ranges, cur)
    cost = cost_comp(comp, cur)
    m = build_comp(comp, U, ws.A, cur, ws.E, ws.H, ws.g, ws.S, ws.jr, ws.jc)
    rhs = np.zeros(m)
    accel_comp(comp, U, ws.A, cur, ws.E, ws.S, dlt, m, ws.kv, ws.kc, ws.Swc, rhs)
    return ws.H[:m, :m].copy(), ws.g[:m].copy(), cost, ws.E.copy(), rhs


@kernel
def lm_trace(pb: KernelBody, cfg: Settings, ranges: np.ndarray, w: np.ndarray, U: np.ndarray,
             c: int, budget: int) -> tuple[np.ndarray, int, bool]:
    """Run LM on component c from U (updated) with base weights w and return the cost
    after every iteration, the iterations used and whether it converged."""
    ws = workspace_for(pb)
    ws.w_base[:, :] = w
    trace = np.full(budget, np.nan)
    it, conv = lm_comp(c, pb, cfg, U, ranges, ws, budget, trace)
    return trace, it, conv
