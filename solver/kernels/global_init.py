"""Global initialiser of one component: beam search over a Fibonacci sphere, LM
refinement of the best candidates, a single-limb basin sweep, and the χ² lost-track
test that decides when it runs on a warm start (method in ``docs/solver.md``)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from solver.kernels.common import KernelBody, Settings, Workspace
from solver.kernels.jit import inline_kernel, kernel
from solver.kernels.lm import lm_comp, objective_comp


class Beam(NamedTuple):
    """Partial solutions of one level of the beam search (first index: candidate)."""

    U: np.ndarray  # (beam, na_c, 3) directions of the agents placed so far
    A: np.ndarray  # (beam, na_c, 3) their positions, m
    S: np.ndarray  # (beam, ngs, 3) Σw, Σw r, Σw r² per local clock group
    C: np.ndarray  # (beam,) cost of the placed agents


class Pool(NamedTuple):
    """Sorted candidates (parent beam entry × grid direction) of the next level."""

    C: np.ndarray  # (pool,) cost, ascending
    B: np.ndarray  # (pool,) int64 parent beam entry
    D: np.ndarray  # (pool,) int64 grid direction of the new agent
    S: np.ndarray  # (pool, 3) the new agent's group sums


@kernel
def _group_cost(sw: float, swr: float, swrr: float) -> float:
    """Projected cost Σw r² − (Σw r)²/Σw of one group's placed ranges (≥ 0)."""
    if sw > 0.0:
        v = swrr - swr * swr / sw
        return v if v > 0.0 else 0.0
    return 0.0


@inline_kernel
def new_beam(size: int, na_c: int, ngs: int) -> Beam:
    """An all-zero beam of ``size`` candidates."""
    return Beam(np.zeros((size, na_c, 3)), np.zeros((size, na_c, 3)),
                np.zeros((size, ngs, 3)), np.zeros(size))


@inline_kernel
def local_groups(c: int, pb: KernelBody) -> np.ndarray:
    """Local group index (into component c's groups) of each of its agents; -1 for the
    anchors' clock."""
    p0 = pb.comp_ptr[c]
    na_c = pb.comp_ptr[c + 1] - p0
    g0 = pb.comp_gptr[c]
    ng_c = pb.comp_gptr[c + 1] - g0
    lgrp = np.full(na_c, -1, dtype=np.int64)
    for q in range(na_c):
        gk = pb.group[pb.comp_agents[p0 + q]]
        if gk >= 0:
            for t in range(ng_c):
                if pb.comp_groups[g0 + t] == gk:
                    lgrp[q] = t
    return lgrp


@inline_kernel
def attach_point(pb: KernelBody, a: int, pl: int, cur: Beam,
                 b: int) -> tuple[float, float, float]:
    """Where agent a's limb starts in beam entry b: its parent's position (local index
    ``pl``) or, for a root, its base point (m)."""
    if pl >= 0:
        return cur.A[b, pl, 0], cur.A[b, pl, 1], cur.A[b, pl, 2]
    return pb.base[a, 0], pb.base[a, 1], pb.base[a, 2]


@inline_kernel
def pool_insert(pool: Pool, ncand: int, cost: float, b: int, d: int, sw: float, swr: float,
                swrr: float) -> int:
    """Insert a candidate into the sorted pool (dropped if the pool is full of better
    ones). Returns the new number of candidates."""
    size = pool.C.shape[0]
    if ncand < size:
        pos = ncand
        ncand += 1
    elif cost < pool.C[size - 1]:
        pos = size - 1
    else:
        return ncand
    while pos > 0 and pool.C[pos - 1] > cost:
        pool.C[pos] = pool.C[pos - 1]
        pool.B[pos] = pool.B[pos - 1]
        pool.D[pos] = pool.D[pos - 1]
        pool.S[pos, 0] = pool.S[pos - 1, 0]
        pool.S[pos, 1] = pool.S[pos - 1, 1]
        pool.S[pos, 2] = pool.S[pos - 1, 2]
        pos -= 1
    pool.C[pos] = cost
    pool.B[pos] = b
    pool.D[pos] = d
    pool.S[pos, 0] = sw
    pool.S[pos, 1] = swr
    pool.S[pos, 2] = swrr
    return ncand


@inline_kernel
def extend_level(pb: KernelBody, cfg: Settings, ranges: np.ndarray, w_base: np.ndarray,
                 a: int, pl: int, lg: int, cur: Beam, nb: int, pool: Pool) -> int:
    """Score every beam entry extended by every grid direction for agent a (parent's
    local index ``pl``, local group ``lg``) by the projected cost of the ranges placed so
    far; keep the best in ``pool``. Returns the number of pooled candidates."""
    dirs = cfg.dirs
    nr = pb.anchors.shape[0]
    la = pb.lengths[a]
    ncand = 0
    for b in range(nb):
        px, py, pz = attach_point(pb, a, pl, cur, b)
        old = _group_cost(cur.S[b, lg, 0], cur.S[b, lg, 1], cur.S[b, lg, 2]) if lg >= 0 else 0.0
        for d in range(dirs.shape[0]):
            x = px + la * dirs[d, 0]
            y = py + la * dirs[d, 1]
            z = pz + la * dirs[d, 2]
            sw = 0.0
            swr = 0.0
            swrr = 0.0
            for i in range(nr):
                wi = w_base[a, i]
                if wi > 0.0:
                    dx = x - pb.anchors[i, 0]
                    dy = y - pb.anchors[i, 1]
                    dz = z - pb.anchors[i, 2]
                    e = ranges[a, i] - math.sqrt(dx * dx + dy * dy + dz * dz)
                    sw += wi
                    swr += wi * e
                    swrr += wi * e * e
            if lg >= 0:
                sw += cur.S[b, lg, 0]
                swr += cur.S[b, lg, 1]
                swrr += cur.S[b, lg, 2]
                cost = cur.C[b] - old + _group_cost(sw, swr, swrr)
            else:
                cost = cur.C[b] + swrr
            ncand = pool_insert(pool, ncand, cost, b, d, sw, swr, swrr)
    return ncand


@inline_kernel
def is_duplicate(dirs: np.ndarray, nms_cos: float, q: int, nxt: Beam, nn: int, cur: Beam,
                 b: int, d: int) -> bool:
    """Whether beam entry b extended by direction d has every direction within the NMS
    angle of one of the ``nn`` entries already kept in ``nxt``."""
    for s in range(nn):
        same = True
        for qq in range(q):
            cs = (nxt.U[s, qq, 0] * cur.U[b, qq, 0] + nxt.U[s, qq, 1] * cur.U[b, qq, 1]
                  + nxt.U[s, qq, 2] * cur.U[b, qq, 2])
            if cs < nms_cos:
                same = False
                break
        if same:
            cs = (nxt.U[s, q, 0] * dirs[d, 0] + nxt.U[s, q, 1] * dirs[d, 1]
                  + nxt.U[s, q, 2] * dirs[d, 2])
            if cs >= nms_cos:
                return True
    return False


@inline_kernel
def select_distinct(pb: KernelBody, cfg: Settings, q: int, a: int, pl: int, lg: int,
                    cur: Beam, pool: Pool, ncand: int, nxt: Beam) -> int:
    """Fill ``nxt`` with the best mutually distinct pooled candidates (non-maximum
    suppression), up to the beam width. Returns how many were kept."""
    dirs = cfg.dirs
    la = pb.lengths[a]
    ngs = cur.S.shape[1]
    width = cur.C.shape[0]
    nn = 0
    for t in range(ncand):
        b = pool.B[t]
        d = pool.D[t]
        if is_duplicate(dirs, cfg.nms_cos, q, nxt, nn, cur, b, d):
            continue
        for qq in range(q):
            for x in range(3):
                nxt.U[nn, qq, x] = cur.U[b, qq, x]
                nxt.A[nn, qq, x] = cur.A[b, qq, x]
        for t2 in range(ngs):
            for x in range(3):
                nxt.S[nn, t2, x] = cur.S[b, t2, x]
        px, py, pz = attach_point(pb, a, pl, cur, b)
        for x in range(3):
            nxt.U[nn, q, x] = dirs[d, x]
        nxt.A[nn, q, 0] = px + la * dirs[d, 0]
        nxt.A[nn, q, 1] = py + la * dirs[d, 1]
        nxt.A[nn, q, 2] = pz + la * dirs[d, 2]
        if lg >= 0:
            nxt.S[nn, lg, 0] = pool.S[t, 0]
            nxt.S[nn, lg, 1] = pool.S[t, 1]
            nxt.S[nn, lg, 2] = pool.S[t, 2]
        nxt.C[nn] = pool.C[t]
        nn += 1
        if nn == width:
            break
    return nn


@inline_kernel
def beam_search(c: int, pb: KernelBody, cfg: Settings, ranges: np.ndarray,
                w_base: np.ndarray, beam: int) -> tuple[Beam, int]:
    """Level by level (parents first), every kept partial solution of component c is
    extended by every grid direction for the next agent; the ``beam`` best, mutually
    distinct survive. Returns (the last level, sorted by cost, and its size)."""
    p0 = pb.comp_ptr[c]
    na_c = pb.comp_ptr[c + 1] - p0
    ngs = max(pb.comp_gptr[c + 1] - pb.comp_gptr[c], 1)
    lgrp = local_groups(c, pb)
    cur = new_beam(beam, na_c, ngs)
    nxt = new_beam(beam, na_c, ngs)
    size = 4 * beam
    pool = Pool(np.empty(size), np.empty(size, dtype=np.int64),
                np.empty(size, dtype=np.int64), np.empty((size, 3)))
    nb = 1
    for q in range(na_c):
        a = pb.comp_agents[p0 + q]
        pa = pb.parent[a]
        pl = pb.loc[pa] if pa >= 0 else -1
        ncand = extend_level(pb, cfg, ranges, w_base, a, pl, lgrp[q], cur, nb, pool)
        nb = select_distinct(pb, cfg, q, a, pl, lgrp[q], cur, pool, ncand, nxt)
        cur, nxt = nxt, cur
    return cur, nb


@inline_kernel
def set_comp_directions(c: int, pb: KernelBody, src: np.ndarray, dst: np.ndarray) -> None:
    """dst[a] = src[a] for component c's agents (save or restore a solution)."""
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        for x in range(3):
            dst[a, x] = src[a, x]


@inline_kernel
def save_comp(c: int, pb: KernelBody, U: np.ndarray, keep: np.ndarray) -> None:
    """keep[q − p0] = U[a] for component c's agents a = comp_agents[q] (compact copy)."""
    p0 = pb.comp_ptr[c]
    for q in range(p0, pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        for x in range(3):
            keep[q - p0, x] = U[a, x]


@inline_kernel
def restore_comp(c: int, pb: KernelBody, keep: np.ndarray, U: np.ndarray) -> None:
    """The inverse of :func:`save_comp`."""
    p0 = pb.comp_ptr[c]
    for q in range(p0, pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        for x in range(3):
            U[a, x] = keep[q - p0, x]


@kernel
def init_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
              ws: Workspace, beam: int, n_seeds: int) -> tuple[float, int]:
    """Global initialisation of component c; writes the best refined directions into U.

    :func:`beam_search` scores candidates by the variable-projected cost of the ranges of
    the agents placed so far (offsets of partly placed groups estimated from the placed
    members only). The ``n_seeds`` best complete candidates are refined by LM, the lowest
    objective wins, and :func:`sweep_comp` then escapes single-limb wrong basins.
    Returns (best objective, total LM iterations).
    """
    p0 = pb.comp_ptr[c]
    na_c = pb.comp_ptr[c + 1] - p0
    cand, nb = beam_search(c, pb, cfg, ranges, ws.w_base, beam)
    best = np.inf
    total_it = 0
    for s in range(min(n_seeds, nb)):
        for q in range(na_c):
            a = pb.comp_agents[p0 + q]
            for x in range(3):
                U[a, x] = cand.U[s, q, x]
        ws.lam_state[c, 0] = 0.0
        it, _conv = lm_comp(c, pb, cfg, U, ranges, ws, cfg.init_iter, ws.no_trace)
        total_it += it
        obj = objective_comp(c, pb, cfg, U, ranges, ws)
        if obj < best or s == 0:
            best = obj
            set_comp_directions(c, pb, U, ws.Ubest)
    set_comp_directions(c, pb, ws.Ubest, U)
    if na_c > 1:
        best, it_s = sweep_comp(c, pb, cfg, U, ranges, ws, best)
        total_it += it_s
    ws.lam_state[c, 0] = 0.0
    return best, total_it


@inline_kernel
def sweep_candidates(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray,
                     ranges: np.ndarray, ws: Workspace, a: int, cur0: float, cur1: float,
                     cur2: float, top_o: np.ndarray, top_d: np.ndarray) -> int:
    """The 3 best, mutually distinct grid directions for agent a away from its current
    one (cur0, cur1, cur2), all other limbs fixed: objectives in top_o, directions in
    top_d. Leaves U[a] at the last direction tried. Returns how many were found."""
    dirs = cfg.dirs
    nms_cos = cfg.nms_cos
    nt = 0
    for d in range(dirs.shape[0]):
        if dirs[d, 0] * cur0 + dirs[d, 1] * cur1 + dirs[d, 2] * cur2 >= nms_cos:
            continue  # the current basin
        U[a, 0] = dirs[d, 0]
        U[a, 1] = dirs[d, 1]
        U[a, 2] = dirs[d, 2]
        o = objective_comp(c, pb, cfg, U, ranges, ws)
        clash = -1
        for t in range(nt):
            dt = top_d[t]
            if (dirs[dt, 0] * dirs[d, 0] + dirs[dt, 1] * dirs[d, 1]
                    + dirs[dt, 2] * dirs[d, 2]) >= nms_cos:
                clash = t
                break
        if clash >= 0:
            if o < top_o[clash]:
                top_o[clash] = o
                top_d[clash] = d
            continue
        if nt < 3:
            top_o[nt] = o
            top_d[nt] = d
            nt += 1
        else:
            worst = 0
            for t in range(1, 3):
                if top_o[t] > top_o[worst]:
                    worst = t
            if o < top_o[worst]:
                top_o[worst] = o
                top_d[worst] = d
    return nt


@kernel
def sweep_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
               ws: Workspace, best: float) -> tuple[float, int]:
    """Escape single-limb wrong basins of a refined solution (e.g. a short leaf limb fitted
    around a slightly wrong parent): for each agent, the 3 best grid directions away from its
    current one (all other limbs fixed, descendants carried along) are LM-refined and kept
    when they lower the objective. Up to two passes over the component."""
    p0 = pb.comp_ptr[c]
    p1 = pb.comp_ptr[c + 1]
    dirs = cfg.dirs
    save = np.empty((p1 - p0, 3))
    top_o = np.empty(3)
    top_d = np.empty(3, dtype=np.int64)
    total_it = 0
    for _pass in range(2):
        improved = False
        for q in range(p0, p1):
            a = pb.comp_agents[q]
            save_comp(c, pb, U, save)
            nt = sweep_candidates(c, pb, cfg, U, ranges, ws, a, save[q - p0, 0],
                                  save[q - p0, 1], save[q - p0, 2], top_o, top_d)
            for t in range(nt):
                restore_comp(c, pb, save, U)
                d = top_d[t]
                U[a, 0] = dirs[d, 0]
                U[a, 1] = dirs[d, 1]
                U[a, 2] = dirs[d, 2]
                ws.lam_state[c, 0] = 0.0
                it, _conv = lm_comp(c, pb, cfg, U, ranges, ws, cfg.init_iter, ws.no_trace)
                total_it += it
                o = objective_comp(c, pb, cfg, U, ranges, ws)
                if o < best * (1.0 - 1e-9) - 1e-12:
                    best = o
                    improved = True
                    save_comp(c, pb, U, save)
            restore_comp(c, pb, save, U)
        if not improved:
            break
    return best, total_it


@kernel
def lost_test(c: int, pb: KernelBody, cfg: Settings, w_base: np.ndarray, obj: float) -> bool:
    """Residual test: objective/dof above chi2_thr[dof] means the fit is implausible.

    dof = used ranges − 2·(agents with data) − (offset groups with data); the test needs
    dof ≥ 1 (with fewer, any fit is exact and nothing can be tested).
    """
    nr = pb.anchors.shape[0]
    chi2_thr = cfg.chi2_thr
    n_used = 0
    n_ag = 0
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        k = 0
        for i in range(nr):
            if w_base[a, i] > 0.0:
                k += 1
        n_used += k
        if k > 0:
            n_ag += 1
    n_off = 0
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        kk = pb.comp_groups[t]
        has = False
        for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
            a = pb.comp_agents[q]
            if pb.group[a] == kk:
                for i in range(nr):
                    if w_base[a, i] > 0.0:
                        has = True
        if has:
            n_off += 1
    dof = n_used - 2 * n_ag - n_off
    if dof < 1 or dof >= chi2_thr.shape[0]:
        return False
    return obj > chi2_thr[dof] * dof


@kernel
def init_escalate(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                  ws: Workspace) -> tuple[float, int]:
    """:func:`init_comp`, repeated with twice the beam and seeds if its best candidate
    still fails the residual test (rare: hard asynchronous chains); the better is kept."""
    obj, it = init_comp(c, pb, cfg, U, ranges, ws, cfg.beam, cfg.n_seeds)
    if not lost_test(c, pb, cfg, ws.w_base, obj):
        return obj, it
    keep = np.empty((pb.comp_ptr[c + 1] - pb.comp_ptr[c], 3))
    save_comp(c, pb, U, keep)
    obj2, it2 = init_comp(c, pb, cfg, U, ranges, ws, 2 * cfg.beam, 2 * cfg.n_seeds)
    if obj2 < obj:
        return obj2, it + it2
    restore_comp(c, pb, keep, U)
    return obj, it + it2
