"""Final evaluation of a component: objective, observability (rank), covariance,
offsets, statistics and the published angles; and the frame summary."""

from __future__ import annotations

import math

import numpy as np

from solver.kernels.common import (
    CS_CONVERGED,
    CS_COST,
    CS_DOF,
    CS_ITERS,
    CS_NUSED,
    CS_OBJECTIVE,
    CS_RANK,
    CS_STATUS,
    CS_SUMW,
    ROBUST_HUBER,
    SM_CONVERGED,
    SM_COST,
    SM_DOF,
    SM_ITERS,
    SM_NVALID,
    SM_STATUS,
    SM_SUMW,
    Component,
    KernelBody,
    Outputs,
    Residuals,
    Settings,
    Workspace,
)
from solver.kernels.geometry import (
    build_comp,
    cholesky_factor,
    component_of,
    copy_rows,
    cost_comp,
    forward_comp,
    huber_fixed_point,
    max_diag,
    resid_comp,
    unit_to_angles,
)
from solver.kernels.jit import inline_kernel, kernel
from solver.kernels.status import (
    ST_NO_DATA,
    ST_OK,
    ST_UNOBSERVABLE,
    STATUS_PRIORITY,
)


@inline_kernel
def evaluate_final(comp: Component, U: np.ndarray, ranges: np.ndarray, w_base: np.ndarray,
                   A: np.ndarray, cur: Residuals, robust: int,
                   huber_k: float) -> tuple[float, float]:
    """The component's state at U in (A, ``cur``): weights from the base weights, at their
    Huber fixed point if robust. Returns (cost rᵀWPr, minimised objective)."""
    forward_comp(comp, U, A)
    if robust == ROBUST_HUBER:
        obj = huber_fixed_point(comp, A, ranges, cur, w_base, huber_k)
        return cost_comp(comp, cur), obj
    copy_rows(comp.agents, w_base, cur.w)
    resid_comp(comp, A, ranges, cur)
    cost = cost_comp(comp, cur)
    return cost, cost


@kernel
def used_ranges(agents: np.ndarray, w: np.ndarray) -> tuple[int, float]:
    """(number of used ranges, Σ w over them in m⁻²) of the given agents."""
    nr = w.shape[1]
    n_used = 0
    sumw = 0.0
    for a in agents:
        for i in range(nr):
            if w[a, i] > 0.0:
                n_used += 1
                sumw += w[a, i]
    return n_used, sumw


@kernel
def write_offsets(groups: np.ndarray, Sw: np.ndarray, Swr: np.ndarray,
                  out_off: np.ndarray) -> int:
    """Eliminated clock offsets Σwr/Σw (m) of the given groups; NaN for a group without
    a range (its offset is undefined). Returns the number with data."""
    n_off = 0
    for k in groups:
        if Sw[k] > 0.0:
            out_off[k] = Swr[k] / Sw[k]
            n_off += 1
        else:
            out_off[k] = np.nan
    return n_off


@kernel
def full_rank_cholesky(H: np.ndarray, Hd: np.ndarray, m: int, dmax: float,
                       rank_rtol: float) -> bool:
    """Cholesky factor of H in Hd, unpivoted; False (Hd partly written) as soon as a
    pivot is not above rank_rtol·dmax, i.e. H is not of full numerical rank."""
    if not dmax > 0.0:
        return False
    for p in range(m):
        for s in range(m):
            Hd[p, s] = H[p, s]
    return cholesky_factor(Hd, m, rank_rtol * dmax, False)


@kernel
def inverse_from_cholesky(L: np.ndarray, m: int, Linv: np.ndarray, C: np.ndarray) -> None:
    """C = H⁻¹ = L⁻ᵀ L⁻¹ from the factor L (lower triangle), via the columns of L⁻¹."""
    for p in range(m):
        for s in range(m):
            Linv[p, s] = 0.0
    for j in range(m):
        for i in range(j, m):
            s0 = 1.0 if i == j else 0.0
            for k in range(j, i):
                s0 -= L[i, k] * Linv[k, j]
            Linv[i, j] = s0 / L[i, i]
    for i in range(m):
        for j in range(i, m):
            s0 = 0.0
            for k in range(j, m):
                s0 += Linv[k, i] * Linv[k, j]
            C[i, j] = s0
            C[j, i] = s0


@inline_kernel
def pseudo_inverse(H: np.ndarray, m: int, dmax: float, rank_rtol: float, C: np.ndarray,
                   null_diag: np.ndarray) -> int:
    """C += pseudo-inverse of H (eigenvalues ≤ rank_rtol·λ_max dropped) and null_diag +=
    the diagonal of the null-space projector; everything null for a non-finite or zero
    H. Returns the numerical rank."""
    Hm = np.empty((m, m))
    for p in range(m):
        for s in range(m):
            Hm[p, s] = 0.5 * (H[p, s] + H[s, p])
    ok_fin = True
    for p in range(m):
        for s in range(m):
            if not math.isfinite(Hm[p, s]):
                ok_fin = False
    if not (ok_fin and dmax > 0.0):
        for p in range(m):
            null_diag[p] = 1.0
        return 0
    evals, evecs = np.linalg.eigh(Hm)
    lmax = evals[m - 1]
    rank = 0
    for t in range(m):
        if evals[t] > rank_rtol * lmax and lmax > 0.0:
            rank += 1
            inv = 1.0 / evals[t]
            for p in range(m):
                vp = evecs[p, t] * inv
                for s in range(m):
                    C[p, s] += vp * evecs[s, t]
        else:
            for p in range(m):
                null_diag[p] += evecs[p, t] * evecs[p, t]
    return rank


@inline_kernel
def angle_covariance(H: np.ndarray, m: int, rank_rtol: float, want_cov: bool,
                     Hd: np.ndarray, Linv: np.ndarray, C: np.ndarray,
                     null_diag: np.ndarray) -> int:
    """Observability of H (m×m): C = H⁻¹ (full rank, fast Cholesky path, only with
    ``want_cov``) or its pseudo-inverse, null_diag the null-space projector's diagonal
    (0 at full rank); Hd and Linv are scratch. Returns the numerical rank."""
    dmax = max_diag(H, m)
    full = full_rank_cholesky(H, Hd, m, dmax, rank_rtol)
    for p in range(m):
        null_diag[p] = 0.0
        for s in range(m):
            C[p, s] = 0.0
    if full:
        if want_cov:
            inverse_from_cholesky(Hd, m, Linv, C)
        return m
    return pseudo_inverse(H, m, dmax, rank_rtol, C, null_diag)


@kernel
def position_covariance(a: int, lengths: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                        anc_idx: np.ndarray, E: np.ndarray, C: np.ndarray,
                        out_cov: np.ndarray) -> None:
    """out_cov[a] = K_a C K_aᵀ (m²), K_a[:, 2 loc(b) + k] = l_b E[b, k] over a's chain."""
    for x in range(3):
        for y in range(3):
            s0 = 0.0
            for t in range(anc_ptr[a], anc_ptr[a + 1]):
                b = anc_idx[t]
                cb = 2 * loc[b]
                for k in range(2):
                    kx = lengths[b] * E[b, k, x]
                    for t2 in range(anc_ptr[a], anc_ptr[a + 1]):
                        b2 = anc_idx[t2]
                        cb2 = 2 * loc[b2]
                        for k2 in range(2):
                            s0 += kx * C[cb + k, cb2 + k2] * lengths[b2] * E[b2, k2, y]
            out_cov[a, x, y] = s0


@inline_kernel
def publish_agents(comp: Component, U: np.ndarray, A: np.ndarray, E: np.ndarray,
                   C: np.ndarray, null_diag: np.ndarray, want_cov: bool,
                   out: Outputs) -> bool:
    """Angles, positions A, validity and (``want_cov``) position covariance of the
    component's agents. An agent is invalid when its position is not finite or the null
    space touches its own or an ancestor's parameters; it then gets +inf variances.
    Returns whether any agent is invalid."""
    agents, _groups, _group, _anchors, _parent, lengths, _base, loc, anc_ptr, anc_idx = comp
    out_az, out_po, out_pos, out_cov, out_valid = out.az, out.po, out.pos, out.cov, out.valid
    any_invalid = False
    for a in agents:
        ok = (math.isfinite(A[a, 0]) and math.isfinite(A[a, 1])
              and math.isfinite(A[a, 2]))
        for t in range(anc_ptr[a], anc_ptr[a + 1]):
            lb = 2 * loc[anc_idx[t]]
            if null_diag[lb] > 1e-6 or null_diag[lb + 1] > 1e-6:
                ok = False
        out_valid[a] = ok
        if not ok:
            any_invalid = True
        az, po = unit_to_angles(U, a)
        out_az[a] = az
        out_po[a] = po
        for x in range(3):
            out_pos[a, x] = A[a, x]
        if want_cov:
            if ok:
                position_covariance(a, lengths, loc, anc_ptr, anc_idx, E, C, out_cov)
            else:
                for x in range(3):
                    for y in range(3):
                        out_cov[a, x, y] = np.inf if x == y else 0.0
    return any_invalid


@inline_kernel
def finalize_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                  ws: Workspace, out: Outputs) -> None:
    """Evaluate component c at U and write its published outputs and statistics.

    Observability: H = Jᵀ W P J at the solution. If its Cholesky factorisation has every
    pivot above ``rank_rtol``·max diag(H), all agents are valid and C_ω = H⁻¹. Otherwise
    an eigen-decomposition gives the numerical null space (eigenvalues ≤ rank_rtol·λ_max);
    an agent is invalid when the null space touches its own or any ancestor's parameters
    (its direction or position is then not determined), and C_ω is the pseudo-inverse.
    Position covariance of agent a: K_a C_ω K_aᵀ, K_a = ∂A_a/∂δ (m²). Invalid agents get
    +inf variances. No σ scaling: the σ are taken as known.
    """
    want_cov, rank_rtol, robust, huber_k = cfg.want_cov, cfg.rank_rtol, cfg.robust, cfg.huber_k
    A, cur, w_base = ws.A, ws.cur, ws.w_base
    E, H, g, S, jr, jc = ws.E, ws.H, ws.g, ws.S, ws.jr, ws.jc
    Hd, Linv, C, null_diag = ws.Hd, ws.Linv, ws.C, ws.null_diag
    cstats = out.cstats
    comp = component_of(pb, c)
    cost, obj = evaluate_final(comp, U, ranges, w_base, A, cur, robust, huber_k)
    m = build_comp(comp, U, A, cur, E, H, g, S, jr, jc)
    n_used, sumw = used_ranges(comp.agents, cur.w)
    n_off = write_offsets(comp.groups, cur.Sw, cur.Swr, out.off)
    rank = angle_covariance(H, m, rank_rtol, want_cov, Hd, Linv, C, null_diag)
    any_invalid = publish_agents(comp, U, A, E, C, null_diag, want_cov, out)
    cstats[c, CS_COST] = cost
    cstats[c, CS_OBJECTIVE] = obj
    cstats[c, CS_DOF] = n_used - rank - n_off
    cstats[c, CS_SUMW] = sumw
    cstats[c, CS_NUSED] = n_used
    cstats[c, CS_RANK] = rank
    if n_used == 0:
        cstats[c, CS_STATUS] = ST_NO_DATA
    elif any_invalid:
        cstats[c, CS_STATUS] = ST_UNOBSERVABLE


@kernel
def summarise(cstats: np.ndarray, valid: np.ndarray, summary: np.ndarray) -> None:
    """The frame summary (columns SM_*) from the component statistics: iterations (max),
    converged (all, and every agent valid), Σ cost, Σ dof, Σ w, the status of highest
    priority (STATUS_PRIORITY; a component without data counts as unobservable unless
    none has data) and the number of valid agents."""
    nc = cstats.shape[0]
    iters = 0.0
    conv = 1.0
    cost = 0.0
    dof = 0.0
    sumw = 0.0
    st = ST_OK
    n_nodata = 0
    for c in range(nc):
        if cstats[c, CS_ITERS] > iters:
            iters = cstats[c, CS_ITERS]
        if cstats[c, CS_CONVERGED] == 0.0:
            conv = 0.0
        cost += cstats[c, CS_COST]
        dof += cstats[c, CS_DOF]
        sumw += cstats[c, CS_SUMW]
        sc = int(cstats[c, CS_STATUS])
        if sc == ST_NO_DATA:
            n_nodata += 1
            sc = ST_UNOBSERVABLE
        if STATUS_PRIORITY[sc] > STATUS_PRIORITY[st]:
            st = sc
    if n_nodata == nc:
        st = ST_NO_DATA
    nvalid = 0
    for a in range(valid.shape[0]):
        if valid[a]:
            nvalid += 1
    if nvalid < valid.shape[0]:
        conv = 0.0
    summary[SM_ITERS] = iters
    summary[SM_CONVERGED] = conv
    summary[SM_COST] = cost
    summary[SM_DOF] = dof
    summary[SM_SUMW] = sumw
    summary[SM_STATUS] = st
    summary[SM_NVALID] = nvalid
