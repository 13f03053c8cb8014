"""Global initialiser of one component: beam search over a Fibonacci sphere, LM
refinement of the best candidates, a single-limb basin sweep, and the χ² lost-track
test that decides when it runs on a warm start (method in ``docs/solver.md``)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from solver.kernels.common import Component, KernelBody, Residuals, Settings, Workspace
from solver.kernels.geometry import component_of, copy_rows
from solver.kernels.jit import inline_kernel, kernel
from solver.kernels.lm import lm_comp, objective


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


@kernel
def new_beam(size: int, na_c: int, ngs: int) -> Beam:
    """An all-zero beam of ``size`` candidates."""
    return Beam(np.zeros((size, na_c, 3)), np.zeros((size, na_c, 3)),
                np.zeros((size, ngs, 3)), np.zeros(size))


@kernel
def local_groups(agents: np.ndarray, groups: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Local group index (into ``groups``, the component's groups) of each of its
    ``agents``; -1 for the anchors' clock."""
    lgrp = np.full(agents.shape[0], -1, dtype=np.int64)
    for q in range(agents.shape[0]):
        gk = group[agents[q]]
        if gk >= 0:
            for t in range(groups.shape[0]):
                if groups[t] == gk:
                    lgrp[q] = t
    return lgrp


@kernel
def attach_point(base: np.ndarray, a: int, pl: int, beam_A: np.ndarray,
                 b: int) -> tuple[float, float, float]:
    """Where agent a's limb starts in beam entry b: its parent's position (local index
    ``pl``) in ``beam_A`` (a :class:`Beam`'s A) or, for a root, its base point (m)."""
    if pl >= 0:
        return beam_A[b, pl, 0], beam_A[b, pl, 1], beam_A[b, pl, 2]
    return base[a, 0], base[a, 1], base[a, 2]


@kernel
def pool_insert(pool: Pool, pos: int, cost: float, b: int, d: int, sw: float, swr: float,
                swrr: float) -> None:
    """Put a candidate into slot ``pos`` of the sorted pool (the first free one, or the
    last, whose worse candidate is dropped) and move it up to its place."""
    C, B, D, S = pool
    while pos > 0 and C[pos - 1] > cost:
        C[pos] = C[pos - 1]
        B[pos] = B[pos - 1]
        D[pos] = D[pos - 1]
        S[pos, 0] = S[pos - 1, 0]
        S[pos, 1] = S[pos - 1, 1]
        S[pos, 2] = S[pos - 1, 2]
        pos -= 1
    C[pos] = cost
    B[pos] = b
    D[pos] = d
    S[pos, 0] = sw
    S[pos, 1] = swr
    S[pos, 2] = swrr


@inline_kernel
def extend_level(comp: Component, dirs: np.ndarray, ranges: np.ndarray, w_base: np.ndarray,
                 a: int, pl: int, lg: int, cur: Beam, nb: int, pool: Pool) -> int:
    """Score every beam entry extended by every grid direction for agent a (parent's
    local index ``pl``, local group ``lg``) by the projected cost of the ranges placed so
    far; keep the best in ``pool``. Returns the number of pooled candidates."""
    anchors = comp.anchors
    base = comp.base
    la = comp.lengths[a]
    cur_A = cur.A
    cur_S = cur.S
    cur_C = cur.C
    pool_C = pool.C
    size = pool_C.shape[0]
    nr = anchors.shape[0]
    ncand = 0
    for b in range(nb):
        px, py, pz = attach_point(base, a, pl, cur_A, b)
        old = _group_cost(cur_S[b, lg, 0], cur_S[b, lg, 1], cur_S[b, lg, 2]) if lg >= 0 else 0.0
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
                    dx = x - anchors[i, 0]
                    dy = y - anchors[i, 1]
                    dz = z - anchors[i, 2]
                    e = ranges[a, i] - math.sqrt(dx * dx + dy * dy + dz * dz)
                    sw += wi
                    swr += wi * e
                    swrr += wi * e * e
            if lg >= 0:
                sw += cur_S[b, lg, 0]
                swr += cur_S[b, lg, 1]
                swrr += cur_S[b, lg, 2]
                cost = cur_C[b] - old + _group_cost(sw, swr, swrr)
            else:
                cost = cur_C[b] + swrr
            if ncand < size or cost < pool_C[size - 1]:  # else the pool holds better ones
                pool_insert(pool, min(ncand, size - 1), cost, b, d, sw, swr, swrr)
                ncand = min(ncand + 1, size)
    return ncand


@kernel
def is_duplicate(dirs: np.ndarray, nms_cos: float, q: int, kept_U: np.ndarray,
                 cur_U: np.ndarray, b: int, d: int) -> bool:
    """Whether beam entry b of ``cur_U`` extended by direction d (for its agent q) has
    every direction within the NMS angle of one of the entries of ``kept_U`` (the
    directions of :class:`Beam` entries, first index: entry)."""
    for s in range(kept_U.shape[0]):
        same = True
        for qq in range(q):
            cs = (kept_U[s, qq, 0] * cur_U[b, qq, 0] + kept_U[s, qq, 1] * cur_U[b, qq, 1]
                  + kept_U[s, qq, 2] * cur_U[b, qq, 2])
            if cs < nms_cos:
                same = False
                break
        if same:
            cs = (kept_U[s, q, 0] * dirs[d, 0] + kept_U[s, q, 1] * dirs[d, 1]
                  + kept_U[s, q, 2] * dirs[d, 2])
            if cs >= nms_cos:
                return True
    return False


@inline_kernel
def select_distinct(comp: Component, dirs: np.ndarray, nms_cos: float, q: int, a: int,
                    pl: int, lg: int, cur: Beam, pool: Pool, ncand: int, nxt: Beam) -> int:
    """Fill ``nxt`` with the best mutually distinct pooled candidates (non-maximum
    suppression), up to the beam width. Returns how many were kept."""
    base = comp.base
    la = comp.lengths[a]
    cur_U, cur_A, cur_S, _cur_C = cur
    nxt_U, nxt_A, nxt_S, nxt_C = nxt
    pool_C, pool_B, pool_D, pool_S = pool
    ngs = cur_S.shape[1]
    width = nxt_C.shape[0]
    nn = 0
    for t in range(ncand):
        b = pool_B[t]
        d = pool_D[t]
        if is_duplicate(dirs, nms_cos, q, nxt_U[:nn], cur_U, b, d):
            continue
        for qq in range(q):
            for x in range(3):
                nxt_U[nn, qq, x] = cur_U[b, qq, x]
                nxt_A[nn, qq, x] = cur_A[b, qq, x]
        for t2 in range(ngs):
            for x in range(3):
                nxt_S[nn, t2, x] = cur_S[b, t2, x]
        px, py, pz = attach_point(base, a, pl, cur_A, b)
        for x in range(3):
            nxt_U[nn, q, x] = dirs[d, x]
        nxt_A[nn, q, 0] = px + la * dirs[d, 0]
        nxt_A[nn, q, 1] = py + la * dirs[d, 1]
        nxt_A[nn, q, 2] = pz + la * dirs[d, 2]
        if lg >= 0:
            nxt_S[nn, lg, 0] = pool_S[t, 0]
            nxt_S[nn, lg, 1] = pool_S[t, 1]
            nxt_S[nn, lg, 2] = pool_S[t, 2]
        nxt_C[nn] = pool_C[t]
        nn += 1
        if nn == width:
            break
    return nn


@inline_kernel
def beam_search(comp: Component, dirs: np.ndarray, nms_cos: float, ranges: np.ndarray,
                w_base: np.ndarray, beam: int) -> tuple[Beam, int]:
    """Level by level (parents first), every kept partial solution of the component is
    extended by every grid direction ``dirs`` for the next agent; the ``beam`` best,
    mutually distinct (``nms_cos``) survive. Returns (the last level, sorted by cost, and
    its size)."""
    agents = comp.agents
    parent = comp.parent
    loc = comp.loc
    na_c = agents.shape[0]
    ngs = max(comp.groups.shape[0], 1)
    lgrp = local_groups(agents, comp.groups, comp.group)
    cur = new_beam(beam, na_c, ngs)
    nxt = new_beam(beam, na_c, ngs)
    size = 4 * beam
    pool = Pool(np.empty(size), np.empty(size, dtype=np.int64),
                np.empty(size, dtype=np.int64), np.empty((size, 3)))
    # 1, not as a literal: numba would compile extend_level for Literal[int](1) too
    nb = min(1, beam)
    for q in range(na_c):
        a = agents[q]
        pa = parent[a]
        pl = loc[pa] if pa >= 0 else -1
        ncand = extend_level(comp, dirs, ranges, w_base, a, pl, lgrp[q], cur, nb, pool)
        nb = select_distinct(comp, dirs, nms_cos, q, a, pl, lgrp[q], cur, pool, ncand, nxt)
        cur, nxt = nxt, cur
    return cur, nb


@kernel
def save_comp(agents: np.ndarray, U: np.ndarray, keep: np.ndarray) -> None:
    """keep[q] = U[agents[q]] (a compact copy of a component's directions)."""
    for q in range(agents.shape[0]):
        a = agents[q]
        for x in range(3):
            keep[q, x] = U[a, x]


@kernel
def restore_comp(agents: np.ndarray, keep: np.ndarray, U: np.ndarray) -> None:
    """The inverse of :func:`save_comp`."""
    for q in range(agents.shape[0]):
        a = agents[q]
        for x in range(3):
            U[a, x] = keep[q, x]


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
    comp = component_of(pb, c)
    agents = comp.agents
    na_c = agents.shape[0]
    lam_state = ws.lam_state
    Ubest = ws.Ubest
    trial = ws.trial
    cand, nb = beam_search(comp, cfg.dirs, cfg.nms_cos, ranges, ws.w_base, beam)
    best = np.inf
    total_it = 0
    for s in range(min(n_seeds, nb)):
        restore_comp(agents, cand.U[s], U)
        lam_state[c, 0] = 0.0
        it, _conv = lm_comp(c, pb, cfg, U, ranges, ws, cfg.init_iter, ws.no_trace)
        total_it += it
        obj = objective(comp, U, ranges, ws.w_base, ws.At, trial, cfg.robust, cfg.huber_k)
        if obj < best or s == 0:
            best = obj
            copy_rows(agents, U, Ubest)
    copy_rows(agents, Ubest, U)
    if na_c > 1:
        best, it_s = sweep_comp(c, pb, cfg, U, ranges, ws, best)
        total_it += it_s
    lam_state[c, 0] = 0.0
    return best, total_it


@inline_kernel
def sweep_candidates(comp: Component, dirs: np.ndarray, nms_cos: float, U: np.ndarray,
                     ranges: np.ndarray, w_base: np.ndarray, At: np.ndarray,
                     trial: Residuals, robust: int, huber_k: float, a: int,
                     top_o: np.ndarray, top_d: np.ndarray) -> int:
    """The 3 best, mutually distinct grid directions for agent a away from its current
    one U[a], all other limbs fixed: objectives (:func:`objective`, evaluated in At,
    ``trial``) in top_o, directions in top_d. Leaves U[a] at the last direction tried.
    Returns how many were found."""
    cur0 = U[a, 0]
    cur1 = U[a, 1]
    cur2 = U[a, 2]
    nt = 0
    for d in range(dirs.shape[0]):
        if dirs[d, 0] * cur0 + dirs[d, 1] * cur1 + dirs[d, 2] * cur2 >= nms_cos:
            continue  # the current basin
        U[a, 0] = dirs[d, 0]
        U[a, 1] = dirs[d, 1]
        U[a, 2] = dirs[d, 2]
        o = objective(comp, U, ranges, w_base, At, trial, robust, huber_k)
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


@inline_kernel
def sweep_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
               ws: Workspace, best: float) -> tuple[float, int]:
    """Escape single-limb wrong basins of a refined solution (e.g. a short leaf limb fitted
    around a slightly wrong parent): for each agent, the 3 best grid directions away from its
    current one (all other limbs fixed, descendants carried along) are LM-refined and kept
    when they lower the objective. Up to two passes over the component."""
    comp = component_of(pb, c)
    agents = comp.agents
    dirs = cfg.dirs
    lam_state = ws.lam_state
    trial = ws.trial
    save = np.empty((agents.shape[0], 3))
    top_o = np.empty(3)
    top_d = np.empty(3, dtype=np.int64)
    total_it = 0
    for _pass in range(2):
        improved = False
        for a in agents:
            save_comp(agents, U, save)
            nt = sweep_candidates(comp, dirs, cfg.nms_cos, U, ranges, ws.w_base, ws.At, trial,
                                  cfg.robust, cfg.huber_k, a, top_o, top_d)
            for t in range(nt):
                restore_comp(agents, save, U)
                d = top_d[t]
                U[a, 0] = dirs[d, 0]
                U[a, 1] = dirs[d, 1]
                U[a, 2] = dirs[d, 2]
                lam_state[c, 0] = 0.0
                it, _conv = lm_comp(c, pb, cfg, U, ranges, ws, cfg.init_iter, ws.no_trace)
                total_it += it
                o = objective(comp, U, ranges, ws.w_base, ws.At, trial, cfg.robust,
                              cfg.huber_k)
                if o < best * (1.0 - 1e-9) - 1e-12:
                    best = o
                    improved = True
                    save_comp(agents, U, save)
            restore_comp(agents, save, U)
        if not improved:
            break
    return best, total_it


@kernel
def lost_test(c: int, pb: KernelBody, cfg: Settings, w_base: np.ndarray, obj: float) -> bool:
    """Residual test: objective/dof above chi2_thr[dof] means the fit is implausible.

    dof = used ranges − 2·(agents with data) − (offset groups with data); the test needs
    dof ≥ 1 (with fewer, any fit is exact and nothing can be tested).
    """
    chi2_thr = cfg.chi2_thr
    comp = component_of(pb, c)
    agents, groups, group = comp.agents, comp.groups, comp.group
    nr = w_base.shape[1]
    n_used = 0
    n_ag = 0
    for a in agents:
        k = 0
        for i in range(nr):
            if w_base[a, i] > 0.0:
                k += 1
        n_used += k
        if k > 0:
            n_ag += 1
    n_off = 0
    for kk in groups:
        has = False
        for a in agents:
            if group[a] == kk:
                for i in range(nr):
                    if w_base[a, i] > 0.0:
                        has = True
        if has:
            n_off += 1
    dof = n_used - 2 * n_ag - n_off
    if dof < 1 or dof >= chi2_thr.shape[0]:
        return False
    return obj > chi2_thr[dof] * dof


@inline_kernel
def init_escalate(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                  ws: Workspace) -> tuple[float, int]:
    """:func:`init_comp`, repeated with twice the beam and seeds if its best candidate
    still fails the residual test (rare: hard asynchronous chains); the better is kept."""
    obj, it = init_comp(c, pb, cfg, U, ranges, ws, cfg.beam, cfg.n_seeds)
    if not lost_test(c, pb, cfg, ws.w_base, obj):
        return obj, it
    agents = component_of(pb, c).agents
    keep = np.empty((agents.shape[0], 3))
    save_comp(agents, U, keep)
    obj2, it2 = init_comp(c, pb, cfg, U, ranges, ws, 2 * cfg.beam, 2 * cfg.n_seeds)
    if obj2 < obj:
        return obj2, it + it2
    restore_comp(agents, keep, U)
    return obj, it + it2
