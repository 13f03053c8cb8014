"""Allocation of the :class:`~solver.kernels.common.Workspace` of one solve."""

from __future__ import annotations

import numpy as np

from solver.kernels.common import KernelBody, Residuals, Workspace
from solver.kernels.jit import kernel


@kernel
def workspace_for(pb: KernelBody) -> Workspace:
    """All scratch arrays of a solve of the packed body ``pb``, sized for its largest
    component (m = 2·agents parameters), deepest chain and number of clock groups."""
    group, comp_ptr, anc_ptr = pb.group, pb.comp_ptr, pb.anc_ptr
    na = group.shape[0]
    nr = pb.anchors.shape[0]
    nc = comp_ptr.shape[0] - 1
    ng = 0
    for a in range(na):
        if group[a] + 1 > ng:
            ng = group[a] + 1
    mmax = 0
    for c in range(nc):
        if 2 * (comp_ptr[c + 1] - comp_ptr[c]) > mmax:
            mmax = 2 * (comp_ptr[c + 1] - comp_ptr[c])
    depth = 1
    for a in range(na):
        if anc_ptr[a + 1] - anc_ptr[a] > depth:
            depth = anc_ptr[a + 1] - anc_ptr[a]
    ngs = max(ng, 1)
    w = np.empty((na, nr))  # the effective weights, shared by the current and trial state
    return Workspace(
        np.empty((na, 3)),  # A
        Residuals(np.empty((na, nr)), w, np.zeros(ngs), np.zeros(ngs)),  # cur
        np.empty((na, 2, 3)),  # E
        np.empty((mmax, mmax)),  # H
        np.empty(mmax),  # g
        np.zeros((ngs, mmax)),  # S
        np.empty((mmax, mmax)),  # Hd
        np.empty(mmax),  # dlt
        np.empty((na, 3)),  # Ut
        np.empty((na, 3)),  # At
        Residuals(np.empty((na, nr)), w, np.zeros(ngs), np.zeros(ngs)),  # trial
        np.empty(2 * depth),  # jr
        np.empty(2 * depth, dtype=np.int64),  # jc
        np.empty((na, 3)),  # Ubest
        np.empty((na, nr)),  # w_base
        np.zeros((mmax, mmax)),  # Sn
        np.zeros((mmax, mmax)),  # C
        np.zeros(mmax),  # null_diag
        np.zeros((mmax, mmax)),  # Linv
        np.zeros((max(nc, 1), 2)),  # lam_state
        np.ones(max(nc, 1), dtype=np.bool_),  # active
        np.empty(0),  # no_trace
        np.empty((64, 3)),  # kv
        np.empty(64, dtype=np.int64),  # kc
        np.empty(64),  # kn
        np.empty(mmax),  # acc
        np.zeros(ngs),  # Swc
        np.empty(mmax),  # acc_rhs
    )
