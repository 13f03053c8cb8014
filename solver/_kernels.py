"""Compiled (numba) inner loops of the production solver.

Everything one frame needs happens inside one compiled call: measurement weights,
forward kinematics, the full kinematic-chain Jacobian in tangent-plane coordinates,
exact elimination of the clock offsets (weighted variable projection), normal
equations, a small Cholesky solve, the Levenberg–Marquardt update on the sphere, the
observability check, the covariance and, for cold starts or lost tracks, the global
initialiser (beam search over a Fibonacci sphere followed by LM refinement).

Conventions
-----------
* Each agent's limb direction is a unit vector ``U[a]`` (3,). A step ``δ_a ∈ R²`` lives
  in the tangent plane spanned by ``E[a, 0], E[a, 1]`` and is applied with the exponential
  map of the sphere, so there is no pole singularity.
* The body is split into *components*: sets of agents connected by the kinematic chain
  or by a shared clock group. Components share no parameter and no offset, so each is
  solved on its own (own LM damping, own convergence, own reinitialisation). Inside a
  component agents are ordered parents first and parameters are ``[δ_a0, δ_a1, …]`` in
  that order (``loc[a]`` is the local agent index).
* Measurement weights ``w = 1/σ²`` (m⁻²), 0 for missing or unusable measurements.
* Residual ``r = d̂ − ‖A − R‖`` (m). The offsets are eliminated exactly: with the group
  projector ``P = I − G (GᵀWG)⁻¹ GᵀW`` the cost is ``rᵀ W P r`` and, since P does not
  depend on the angles, the reduced Jacobian is exactly ``P J``.  For a 0/1 group matrix
  ``P`` subtracts the weighted group mean, so ``Jᵀ W P J = Jᵀ W J − Σ_k s_k s_kᵀ / W_k`` with
  ``s_k = Σ_{rows of k} w J_row`` and ``W_k = Σ_{rows of k} w``.

Nothing here is compiled at import time: numba compiles on the first call (or loads the
on-disk cache, ``cache=True``; numba honours ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Status codes per component (mapped to strings by solver.production).
ST_OK = 0
ST_MAX_ITER = 1
ST_REINIT = 2
ST_LOST = 3
ST_UNOBSERVABLE = 4
ST_NO_DATA = 5
ST_DEADLINE = 6

# LM iterations of plain Gauss-Newton before the exact Hessian is tried (newton=True).
# From a warm start 0.03-0.2 rad away, GN's first step is the safer one, and on (near)
# zero-residual frames GN alone is quadratic while a Newton matrix with a weak direction
# can overshoot; after that the exact Hessian takes over, because on this weakly
# observable geometry GN is otherwise only linear (rate 0.1-0.4 per step). Measured on
# the accuracy bench's tracked frames (before GEODESIC_ACCEL; with it, 0 is worse:
# median / p99 4/13 async against 3/7, before the step-based stop): 2 gives the lowest
# p99 (5/4/7 iterations sync/group/async), 1 the lowest median (4/3/4 against 4/4/4,
# p99 6/5/8) because two consecutive Newton steps by the third iteration let the
# contraction test stop there.
NEWTON_AFTER = 1

# Geodesic acceleration: every step δ is corrected by ½a, a = H⁻¹JᵀWPc with c the
# residuals' second derivative along δ (:func:`accel_comp`), which cancels the step's
# second-order error, so one linearisation goes further. Measured on the accuracy
# bench's tracked frames (iterations median / p99, sync / group / async): 4/6, 3/5,
# 4/8 without; 3/4, 3/4, 3/8 with it on every step (3/5, -, 3/7 on GN steps only,
# measured before convergence was judged on δ instead of the corrected move).
GEODESIC_ACCEL = True
# Largest |a|/(2|δ|) for which the correction is used (Transtrum & Sethna's 0.75): a
# larger one means the quadratic model of the step's curve is not to be trusted.
ACCEL_MAX = 0.75
# Steps shorter than this (rad; Euclidean norm over the component's tangent
# coordinates) skip it: their correction, ≈ C|δ|² with C ≈ 1-10 here, is below the step
# tolerance, and it costs ≈ 0.4 µs on the arm.
ACCEL_MIN_STEP = 1e-4

# On a rejected LM step, try the 1-D quadratic minimiser along it before raising λ.
LINE_SEARCH = True

# Largest Marquardt λ at which an accepted step's size may declare convergence.
LAM_CONVERGED = 1e-2

# Convergence from the contraction of two consecutive accepted, nearly undamped exact-
# Hessian steps s₁ > s₂: Newton converges quadratically, eₖ₊₁ ≈ C eₖ², and with C
# estimated from the pair (C ≈ s₂/s₁²) the iterate's remaining distance to the minimum
# is ≈ s₂·q² (q = s₂/s₁). Once ten times that is below the step tolerance the next step
# — which would only confirm convergence — is not taken. Only trusted while the steps
# clearly contract (q below this) and only between two Newton steps: after a Gauss-
# Newton step the ratio says nothing about GN's linear rate, and stopping there left
# errors of 1e-5 rad (measured). Measured against fully converged solves from ±0.05 rad
# starts (bench/bench_solver_speed.py): 99.7 % within 1e-6 rad, all within 5e-6 rad.
CONTRACTION_MAX = 0.5

# Robust modes.
ROBUST_NONE = 0
ROBUST_HUBER = 1

# Columns of the per-component statistics array.
CS_ITERS = 0
CS_CONVERGED = 1
CS_COST = 2  # weighted cost rᵀWPr at the solution (dimensionless, σ-normalised)
CS_DOF = 3  # degrees of freedom: used ranges − rank − offsets with data
CS_SUMW = 4  # Σ w over used ranges (m⁻²)
CS_STATUS = 5
CS_NUSED = 6
CS_RANK = 7
CS_OBJECTIVE = 8  # the objective being minimised (Huber loss with robust="huber")
N_CS = 9



# --------------------------------------------------------------------------------------
# Small geometric helpers
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def tangent_basis(U: np.ndarray, a: int, E: np.ndarray) -> None:
    """Orthonormal tangent basis E[a, 0], E[a, 1] at the unit vector U[a] (right-handed)."""
    u0 = U[a, 0]
    u1 = U[a, 1]
    u2 = U[a, 2]
    x0 = abs(u0)
    x1 = abs(u1)
    x2 = abs(u2)
    # The coordinate axis least aligned with u gives a well-conditioned first tangent.
    if x0 <= x1 and x0 <= x2:
        t0, t1, t2 = 1.0, 0.0, 0.0
    elif x1 <= x2:
        t0, t1, t2 = 0.0, 1.0, 0.0
    else:
        t0, t1, t2 = 0.0, 0.0, 1.0
    dot = t0 * u0 + t1 * u1 + t2 * u2
    a0 = t0 - dot * u0
    a1 = t1 - dot * u1
    a2 = t2 - dot * u2
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0 /= n
    a1 /= n
    a2 /= n
    E[a, 0, 0] = a0
    E[a, 0, 1] = a1
    E[a, 0, 2] = a2
    E[a, 1, 0] = u1 * a2 - u2 * a1
    E[a, 1, 1] = u2 * a0 - u0 * a2
    E[a, 1, 2] = u0 * a1 - u1 * a0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def exp_step(U: np.ndarray, a: int, E: np.ndarray, d0: float, d1: float, out: np.ndarray) -> None:
    """out[a] = exp_U[a](d0 E[a,0] + d1 E[a,1]): rotate U[a] by |d| along the tangent."""
    t = math.sqrt(d0 * d0 + d1 * d1)
    v0 = d0 * E[a, 0, 0] + d1 * E[a, 1, 0]
    v1 = d0 * E[a, 0, 1] + d1 * E[a, 1, 1]
    v2 = d0 * E[a, 0, 2] + d1 * E[a, 1, 2]
    if t > 1e-12:
        c = math.cos(t)
        s = math.sin(t) / t
    else:
        c = 1.0
        s = 1.0
    x0 = c * U[a, 0] + s * v0
    x1 = c * U[a, 1] + s * v1
    x2 = c * U[a, 2] + s * v2
    n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)  # re-normalise against rounding drift
    out[a, 0] = x0 / n
    out[a, 1] = x1 / n
    out[a, 2] = x2 / n


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def angles_to_unit(az: np.ndarray, po: np.ndarray, U: np.ndarray) -> bool:
    """U = u(θ, φ); False if any angle is non-finite (U is then left partly written)."""
    for a in range(az.shape[0]):
        t = az[a]
        p = po[a]
        if not (math.isfinite(t) and math.isfinite(p)):
            return False
        sp = math.sin(p)
        U[a, 0] = math.cos(t) * sp
        U[a, 1] = math.sin(t) * sp
        U[a, 2] = math.cos(p)
    return True


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def unit_to_angles(U: np.ndarray, a: int) -> tuple[float, float]:
    """Azimuth in (-π, π] and polar angle in [0, π] of the unit vector U[a]."""
    az = math.atan2(U[a, 1], U[a, 0])
    if az <= -math.pi:
        az = math.pi  # atan2 gives -π for y = -0.0; publish the half-open interval
    z = U[a, 2]
    if z > 1.0:
        z = 1.0
    elif z < -1.0:
        z = -1.0
    return az, math.acos(z)


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def compute_weights(ranges: np.ndarray, sigma: np.ndarray, quality: np.ndarray,
                    use_quality: bool, quality_power: float, w: np.ndarray) -> None:
    """w = 1/σ² for usable measurements, 0 for missing (NaN/inf range, bad σ, quality 0).

    With ``use_quality`` the standard deviation is inflated to σ·(255/q)^quality_power.
    """
    na, nr = ranges.shape
    for a in range(na):
        for i in range(nr):
            d = ranges[a, i]
            s = sigma[a, i]
            if not (math.isfinite(d) and math.isfinite(s) and s > 0.0):
                w[a, i] = 0.0
                continue
            wi = 1.0 / (s * s)
            if use_quality:
                q = quality[a, i]
                if q == 0:
                    wi = 0.0
                else:
                    wi *= (q / 255.0) ** (2.0 * quality_power)
            w[a, i] = wi


# --------------------------------------------------------------------------------------
# Per-component model evaluation
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def forward_comp(c: int, U: np.ndarray, lengths: np.ndarray, base: np.ndarray,
                 parent: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                 A: np.ndarray) -> None:
    """Positions A (m) of component c's agents (parents first, so one pass)."""
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        p = parent[a]
        la = lengths[a]
        if p < 0:
            A[a, 0] = base[a, 0] + la * U[a, 0]
            A[a, 1] = base[a, 1] + la * U[a, 1]
            A[a, 2] = base[a, 2] + la * U[a, 2]
        else:
            A[a, 0] = A[p, 0] + la * U[a, 0]
            A[a, 1] = A[p, 1] + la * U[a, 1]
            A[a, 2] = A[p, 2] + la * U[a, 2]


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def resid_comp(c: int, A: np.ndarray, anchors: np.ndarray, ranges: np.ndarray, w: np.ndarray,
               group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
               r: np.ndarray, Sw: np.ndarray, Swr: np.ndarray) -> None:
    """Residuals r = d̂ − d (0 where w = 0) and per-group Σw, Σw·r of component c."""
    nr = anchors.shape[0]
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        g = group[comp_agents[q]]
        if g >= 0:
            Sw[g] = 0.0
            Swr[g] = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        g = group[a]
        for i in range(nr):
            wi = w[a, i]
            if wi > 0.0:
                dx = A[a, 0] - anchors[i, 0]
                dy = A[a, 1] - anchors[i, 1]
                dz = A[a, 2] - anchors[i, 2]
                ri = ranges[a, i] - math.sqrt(dx * dx + dy * dy + dz * dz)
                r[a, i] = ri
                if g >= 0:
                    Sw[g] += wi
                    Swr[g] += wi * ri
            else:
                r[a, i] = 0.0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def group_mean(g: int, Sw: np.ndarray, Swr: np.ndarray) -> float:
    """Weighted mean residual of group g (its eliminated offset, m); 0 for no group/data."""
    if g < 0:
        return 0.0
    if Sw[g] > 0.0:
        return Swr[g] / Sw[g]
    return 0.0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def cost_comp(c: int, r: np.ndarray, w: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
              comp_agents: np.ndarray, Sw: np.ndarray, Swr: np.ndarray) -> float:
    """Projected weighted cost rᵀ W P r of component c (dimensionless)."""
    nr = r.shape[1]
    s = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wi = w[a, i]
            if wi > 0.0:
                e = r[a, i] - rb
                s += wi * e * e
    return s


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def huber_objective(c: int, r: np.ndarray, w_base: np.ndarray, group: np.ndarray,
                    comp_ptr: np.ndarray, comp_agents: np.ndarray, Sw: np.ndarray,
                    Swr: np.ndarray, k: float) -> float:
    """Σ ρ_k(z) with z the standardised projected residual; ρ = z² inside ±k, 2k|z|−k² out."""
    nr = r.shape[1]
    s = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                s += z * z if z <= k else 2.0 * k * z - k * k
    return s


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def huber_reweight(c: int, r: np.ndarray, w_base: np.ndarray, w_eff: np.ndarray,
                   group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                   Sw: np.ndarray, Swr: np.ndarray, k: float) -> None:
    """IRLS: w_eff = w_base·min(1, k/|z|) from the current projected residuals; refresh sums."""
    nr = r.shape[1]
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                w_eff[a, i] = wb if z <= k else wb * k / z
            else:
                w_eff[a, i] = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        g = group[comp_agents[q]]
        if g >= 0:
            Sw[g] = 0.0
            Swr[g] = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        g = group[a]
        if g >= 0:
            for i in range(nr):
                wi = w_eff[a, i]
                if wi > 0.0:
                    Sw[g] += wi
                    Swr[g] += wi * r[a, i]


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def build_comp(c: int, U: np.ndarray, A: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
               group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
               comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
               anc_ptr: np.ndarray, anc_idx: np.ndarray, r: np.ndarray, w: np.ndarray,
               Sw: np.ndarray, Swr: np.ndarray, E: np.ndarray, H: np.ndarray, g: np.ndarray,
               S: np.ndarray, jr: np.ndarray, jc: np.ndarray) -> int:
    """Projected normal equations of component c: H = Jᵀ W P J, g = Jᵀ W P r.

    J is the full chain Jacobian ∂d/∂δ in tangent coordinates: the row of (agent a,
    anchor i) has the entries l_b n_ai·E[b, k] for every ancestor b of a (a included),
    n_ai the unit vector from anchor i to agent a. Returns m = 2·(agents in c).
    """
    nr = anchors.shape[0]
    m = 2 * (comp_ptr[c + 1] - comp_ptr[c])
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        tangent_basis(U, comp_agents[q], E)
    for p in range(m):
        g[p] = 0.0
        for s in range(m):
            H[p, s] = 0.0
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        k = comp_groups[t]
        for p in range(m):
            S[k, p] = 0.0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        gk = group[a]
        rb = group_mean(gk, Sw, Swr)
        for i in range(nr):
            wi = w[a, i]
            if wi <= 0.0:
                continue
            dx = A[a, 0] - anchors[i, 0]
            dy = A[a, 1] - anchors[i, 1]
            dz = A[a, 2] - anchors[i, 2]
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dn > 0.0:
                dx /= dn
                dy /= dn
                dz /= dn
            nn = 0
            for t in range(anc_ptr[a], anc_ptr[a + 1]):
                b = anc_idx[t]
                lb = lengths[b]
                col = 2 * loc[b]
                jr[nn] = lb * (dx * E[b, 0, 0] + dy * E[b, 0, 1] + dz * E[b, 0, 2])
                jc[nn] = col
                jr[nn + 1] = lb * (dx * E[b, 1, 0] + dy * E[b, 1, 1] + dz * E[b, 1, 2])
                jc[nn + 1] = col + 1
                nn += 2
            rp = wi * (r[a, i] - rb)
            for p in range(nn):
                wj = wi * jr[p]
                cp = jc[p]
                g[cp] += jr[p] * rp
                for s in range(nn):
                    H[cp, jc[s]] += wj * jr[s]
                if gk >= 0:
                    S[gk, cp] += wj
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        k = comp_groups[t]
        if Sw[k] > 0.0:
            inv = 1.0 / Sw[k]
            for p in range(m):
                sp = S[k, p] * inv
                if sp != 0.0:
                    for s in range(m):
                        H[p, s] -= sp * S[k, s]
    return m


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def chain_vectors(a: int, lengths: np.ndarray, E: np.ndarray, loc: np.ndarray,
                  anc_ptr: np.ndarray, anc_idx: np.ndarray, kv: np.ndarray,
                  kc: np.ndarray) -> int:
    """Columns of K_a = ∂A_a/∂δ (m per rad): kv[p] = l_b E[b, k] for each ancestor b of
    a (a included) and k = 0, 1, in component column kc[p]. Returns their number."""
    nn = 0
    for t in range(anc_ptr[a], anc_ptr[a + 1]):
        b = anc_idx[t]
        lb = lengths[b]
        for k in range(2):
            for x in range(3):
                kv[nn, x] = lb * E[b, k, x]
            kc[nn] = 2 * loc[b] + k
            nn += 1
    return nn


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def anchor_direction(A: np.ndarray, a: int, anchors: np.ndarray,
                     i: int) -> tuple[float, float, float, float]:
    """(n_x, n_y, n_z, d): unit vector from anchor i to agent a and their distance (m);
    (0, 0, 0, 0) when they coincide."""
    dx = A[a, 0] - anchors[i, 0]
    dy = A[a, 1] - anchors[i, 1]
    dz = A[a, 2] - anchors[i, 2]
    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not dn > 0.0:
        return 0.0, 0.0, 0.0, 0.0
    return dx / dn, dy / dn, dz / dn, dn


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def second_order_comp(c: int, U: np.ndarray, A: np.ndarray, anchors: np.ndarray,
                      lengths: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
                      comp_agents: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                      anc_idx: np.ndarray, r: np.ndarray, w: np.ndarray, Sw: np.ndarray,
                      Swr: np.ndarray, E: np.ndarray, Sn: np.ndarray, m: int,
                      kv: np.ndarray, kc: np.ndarray, kn: np.ndarray) -> None:
    """Sn = Σ w (P r) ∇²d in tangent coordinates, so that H − Sn is the exact Hessian (½∇²)
    of the projected cost (P does not depend on the angles, so this is exact too).

    ∇²d_ai = K_aᵀ (I − n nᵀ) K_a / d_ai + Σ_b (n·∂²A_a/∂δ_b²): with the exponential map,
    ∂²u_b/∂δ_bk∂δ_bl = −u_b δ_kl, so the second sum is −l_b (n·u_b) on b's diagonal.
    Uses E as left by :func:`build_comp` at the same U.
    """
    nr = anchors.shape[0]
    for p in range(m):
        for q in range(m):
            Sn[p, q] = 0.0
    for q0 in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q0]
        rb = group_mean(group[a], Sw, Swr)
        nn = chain_vectors(a, lengths, E, loc, anc_ptr, anc_idx, kv, kc)
        for i in range(nr):
            wi = w[a, i]
            if wi <= 0.0:
                continue
            wr = wi * (r[a, i] - rb)
            if wr == 0.0:
                continue
            dx, dy, dz, dn = anchor_direction(A, a, anchors, i)
            if not dn > 0.0:
                continue
            for p in range(nn):
                kn[p] = dx * kv[p, 0] + dy * kv[p, 1] + dz * kv[p, 2]
            f = wr / dn
            for p in range(nn):
                cp = kc[p]
                for q in range(nn):
                    gpq = kv[p, 0] * kv[q, 0] + kv[p, 1] * kv[q, 1] + kv[p, 2] * kv[q, 2]
                    Sn[cp, kc[q]] += f * (gpq - kn[p] * kn[q])
            for t in range(anc_ptr[a], anc_ptr[a + 1]):
                b = anc_idx[t]
                nu = dx * U[b, 0] + dy * U[b, 1] + dz * U[b, 2]
                v = -wr * lengths[b] * nu
                cb = 2 * loc[b]
                Sn[cb, cb] += v
                Sn[cb + 1, cb + 1] += v


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def accel_comp(c: int, U: np.ndarray, A: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
               group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
               comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
               anc_ptr: np.ndarray, anc_idx: np.ndarray, w: np.ndarray, Sw: np.ndarray,
               E: np.ndarray, S: np.ndarray, dlt: np.ndarray, m: int, kv: np.ndarray,
               kc: np.ndarray, Swc: np.ndarray, out: np.ndarray) -> None:
    """out = Jᵀ W P c, c the second directional derivative of the residuals along δ = dlt.

    Along the curve t ↦ exp(tδ), r(t) = r − tJδ + ½t²c + O(t³) with c_ai = −δᵀ∇²d_ai δ
    (∇²d as in :func:`second_order_comp`: |(I − nnᵀ)Kδ|²/d − Σ_b l_b (n·u_b)|δ_b|²), so
    a = H⁻¹ out is the geodesic acceleration (Transtrum & Sethna 2012) that cancels
    the second-order term of the step. Uses E and S as left by :func:`build_comp`.
    """
    nr = anchors.shape[0]
    for p in range(m):
        out[p] = 0.0
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        Swc[comp_groups[t]] = 0.0
    for q0 in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q0]
        gk = group[a]
        nn = chain_vectors(a, lengths, E, loc, anc_ptr, anc_idx, kv, kc)
        vx = 0.0
        vy = 0.0
        vz = 0.0
        for p in range(nn):
            vx += kv[p, 0] * dlt[kc[p]]
            vy += kv[p, 1] * dlt[kc[p]]
            vz += kv[p, 2] * dlt[kc[p]]
        vv = vx * vx + vy * vy + vz * vz
        for i in range(nr):
            wi = w[a, i]
            if wi <= 0.0:
                continue
            dx, dy, dz, dn = anchor_direction(A, a, anchors, i)
            if not dn > 0.0:
                continue
            vn = dx * vx + dy * vy + dz * vz
            curv = (vv - vn * vn) / dn
            for t in range(anc_ptr[a], anc_ptr[a + 1]):
                b = anc_idx[t]
                cb = 2 * loc[b]
                nu = dx * U[b, 0] + dy * U[b, 1] + dz * U[b, 2]
                curv -= lengths[b] * nu * (dlt[cb] * dlt[cb] + dlt[cb + 1] * dlt[cb + 1])
            wc = -wi * curv
            for p in range(nn):
                out[kc[p]] += (dx * kv[p, 0] + dy * kv[p, 1] + dz * kv[p, 2]) * wc
            if gk >= 0:
                Swc[gk] += wc
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        k = comp_groups[t]
        if Sw[k] > 0.0:
            mean = Swc[k] / Sw[k]
            for p in range(m):
                out[p] -= S[k, p] * mean


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def cholesky_solve(M: np.ndarray, m: int, b: np.ndarray, x: np.ndarray) -> bool:
    """Solve M x = b for SPD M (m×m, overwritten by its Cholesky factor); False if not PD."""
    for j in range(m):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        if not (s > 0.0) or not math.isfinite(s):
            return False
        d = math.sqrt(s)
        M[j, j] = d
        for i in range(j + 1, m):
            s2 = M[i, j]
            for k in range(j):
                s2 -= M[i, k] * M[j, k]
            M[i, j] = s2 / d
    cholesky_resolve(M, m, b, x)
    return True


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def cholesky_resolve(L: np.ndarray, m: int, b: np.ndarray, x: np.ndarray) -> None:
    """Solve L Lᵀ x = b with the factor :func:`cholesky_solve` left in L's lower triangle."""
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, m):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


# --------------------------------------------------------------------------------------
# Workspace
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def make_workspace(na: int, nr: int, ng: int, mmax: int, depth: int, nc: int) -> tuple:
    """All scratch arrays of one solve (allocated once per call or once per batch)."""
    ngs = max(ng, 1)
    return (
        np.empty((na, 3)),  # 0 A
        np.empty((na, nr)),  # 1 r
        np.empty((na, nr)),  # 2 w_eff
        np.zeros(ngs),  # 3 Sw
        np.zeros(ngs),  # 4 Swr
        np.empty((na, 2, 3)),  # 5 E
        np.empty((mmax, mmax)),  # 6 H
        np.empty(mmax),  # 7 g
        np.zeros((ngs, mmax)),  # 8 S
        np.empty((mmax, mmax)),  # 9 Hd
        np.empty(mmax),  # 10 dlt
        np.empty((na, 3)),  # 11 Ut
        np.empty((na, 3)),  # 12 At
        np.empty((na, nr)),  # 13 rt
        np.zeros(ngs),  # 14 Swt
        np.zeros(ngs),  # 15 Swrt
        np.empty(2 * depth),  # 16 jr
        np.empty(2 * depth, dtype=np.int64),  # 17 jc
        np.empty((na, 3)),  # 18 Ubest (initialiser)
        np.empty((na, nr)),  # 19 w_base
        np.zeros((mmax, mmax)),  # 20 Sn: second-order (residual curvature) term
        np.zeros((mmax, mmax)),  # 21 C: angle covariance (finalize)
        np.zeros(mmax),  # 22 null_diag (finalize)
        np.zeros((mmax, mmax)),  # 23 Linv (finalize)
        np.zeros((max(nc, 1), 2)),  # 24 LM state (λ, ν) per component
        np.ones(max(nc, 1), dtype=np.bool_),  # 25 active components
        np.empty(0),  # 26 no trace
        np.empty((64, 3)),  # 27 chain tangent vectors (a chain has ≤ 32 agents)
        np.empty(64, dtype=np.int64),  # 28 their columns
        np.empty(64),  # 29 their projections
        np.empty(mmax),  # 30 geodesic acceleration (lm_comp)
        np.zeros(ngs),  # 31 its per-group Σ w·c (projection)
        np.empty(mmax),  # 32 its right-hand side Jᵀ W P c
    )


# --------------------------------------------------------------------------------------
# Levenberg–Marquardt on one component
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def accept_trial(c: int, p0: int, p1: int, nr: int, comp_ptr: np.ndarray,
                 comp_agents: np.ndarray, comp_gptr: np.ndarray, comp_groups: np.ndarray,
                 group: np.ndarray, U: np.ndarray, A: np.ndarray, r: np.ndarray,
                 Ut: np.ndarray, At: np.ndarray, rt: np.ndarray, Sw: np.ndarray,
                 Swr: np.ndarray, Swt: np.ndarray, Swrt: np.ndarray, robust: int,
                 w_base: np.ndarray, w: np.ndarray, huber_k: float, cost_trial: float) -> float:
    """Make component c's trial state (Ut, At, rt, Swt, Swrt) the current one.

    Returns the cost of the new state: ``cost_trial`` as evaluated, or re-evaluated
    after the Huber weights were refreshed for the new residuals.
    """
    for q in range(p0, p1):
        a = comp_agents[q]
        for x in range(3):
            U[a, x] = Ut[a, x]
            A[a, x] = At[a, x]
        for i in range(nr):
            r[a, i] = rt[a, i]
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        k = comp_groups[t]
        Sw[k] = Swt[k]
        Swr[k] = Swrt[k]
    if robust == ROBUST_HUBER:
        huber_reweight(c, r, w_base, w, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
        return cost_comp(c, r, w, group, comp_ptr, comp_agents, Sw, Swr)
    return cost_trial


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def model_decrease(H: np.ndarray, Sn: np.ndarray, g: np.ndarray, dlt: np.ndarray, m: int,
                   newton: bool) -> float:
    """Decrease of the quadratic model over the step: 2δᵀg − δᵀMδ, M = H − Sn (Newton) or
    H (Gauss-Newton); χ² units."""
    pred = 0.0
    for p in range(m):
        hp = 0.0
        for s in range(m):
            hp += (H[p, s] - Sn[p, s]) * dlt[s] if newton else H[p, s] * dlt[s]
        pred += dlt[p] * (2.0 * g[p] - hp)
    return pred


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def lm_comp(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray,
            parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
            comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
            anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, w_base: np.ndarray,
            ws: tuple, budget: int, tol: np.ndarray, robust: int, huber_k: float,
            lam_state: np.ndarray, trace: np.ndarray) -> tuple[int, bool]:
    """Up to ``budget`` LM iterations (linear solves) on component c, updating U in place.

    Marquardt damping (H + λ diag H) with Nielsen's λ update, so a poor start cannot
    diverge: a step is only taken when it lowers the cost. Converged when a rejected step
    rotates no limb by more than ``tol[0]`` rad (no step that small lowers the cost), or
    when an accepted, nearly undamped (λ ≤ LAM_CONVERGED) step does, or its predicted
    cost decrease (the Gauss-Newton decrement δᵀHδ, in χ² units: the step
    measured in standard deviations, squared) is below ``tol[1]``. Every step carries
    its geodesic acceleration (``GEODESIC_ACCEL``). A rejected step is
    retried once, in the same iteration, at the minimiser of the 1-D quadratic along it
    (``LINE_SEARCH``); λ grows either way. ``lam_state[c, :]``
    holds (λ, ν) between chunked calls (λ ≤ 0: start afresh). ``trace`` (if longer than
    the budget) receives the cost after each iteration, for tests.
    Returns (iterations used, converged).
    """
    A = ws[0]
    r = ws[1]
    w = ws[2]
    Sw = ws[3]
    Swr = ws[4]
    E = ws[5]
    H = ws[6]
    g = ws[7]
    S = ws[8]
    Hd = ws[9]
    dlt = ws[10]
    Ut = ws[11]
    At = ws[12]
    rt = ws[13]
    Swt = ws[14]
    Swrt = ws[15]
    jr = ws[16]
    jc = ws[17]
    p0 = comp_ptr[c]
    p1 = comp_ptr[c + 1]
    nr = anchors.shape[0]
    for q in range(p0, p1):
        a = comp_agents[q]
        for i in range(nr):
            w[a, i] = w_base[a, i]
    forward_comp(c, U, lengths, base, parent, comp_ptr, comp_agents, A)
    resid_comp(c, A, anchors, ranges, w, group, comp_ptr, comp_agents, r, Sw, Swr)
    if robust == ROBUST_HUBER:
        huber_reweight(c, r, w_base, w, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
    cost = cost_comp(c, r, w, group, comp_ptr, comp_agents, Sw, Swr)
    m = build_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                   comp_groups, loc, anc_ptr, anc_idx, r, w, Sw, Swr, E, H, g, S, jr, jc)
    Sn = ws[20]
    # Newton only once GN has had NEWTON_AFTER iterations: far from the minimum the GN
    # model is the safer one; near it GN is only linear here (residual curvature against a
    # weakly determined direction), the exact Hessian quadratic.
    newton = tol[2] > 0.0
    sn_valid = False
    lam = lam_state[c, 0]
    nu = lam_state[c, 1]
    if not (lam > 0.0):
        lam = 1e-3
        nu = 2.0
    it = 0
    conv = False
    prev_step = 0.0  # the last accepted, nearly undamped step (0: none yet)
    prev_newton = False  # ... and whether it was an exact-Hessian step
    while it < budget:
        dmax = 0.0
        for p in range(m):
            if H[p, p] > dmax:
                dmax = H[p, p]
        if not (dmax > 0.0):
            conv = True  # no information at all: nothing can move
            break
        floor = dmax * 1e-9
        # Newton (exact Hessian H − Sn) when its damped form is positive definite, else
        # Gauss-Newton: quadratic convergence also on large-residual, weakly observable
        # frames, where plain GN crawls linearly.
        use_n = newton and it >= NEWTON_AFTER
        if use_n and not sn_valid:
            second_order_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, loc,
                              anc_ptr, anc_idx, r, w, Sw, Swr, E, Sn, m, ws[27], ws[28], ws[29])
            sn_valid = True
        used_newton = use_n
        ok = False
        if use_n:
            for p in range(m):
                for s in range(m):
                    Hd[p, s] = H[p, s] - Sn[p, s]
                dp = H[p, p] if H[p, p] > floor else floor
                Hd[p, p] += lam * dp
            ok = cholesky_solve(Hd, m, g, dlt)
        if not ok:
            used_newton = False
            for p in range(m):
                for s in range(m):
                    Hd[p, s] = H[p, s]
                dp = H[p, p] if H[p, p] > floor else floor
                Hd[p, p] += lam * dp
            ok = cholesky_solve(Hd, m, g, dlt)
        it += 1
        if not ok:
            lam *= nu
            nu *= 2.0
            if it - 1 < trace.shape[0]:
                trace[it - 1] = cost
            continue
        # Convergence is judged on the step δ itself (its size and its model decrease
        # 2δᵀg − δᵀHδ, χ² units): it measures the distance to the minimum, while the
        # acceleration's correction can shorten the move far from it.
        step = 0.0
        nd2 = 0.0
        for q in range(p0, p1):
            la = 2 * loc[comp_agents[q]]
            sq = dlt[la] * dlt[la] + dlt[la + 1] * dlt[la + 1]
            nd2 += sq
            if sq > step:
                step = sq
        step = math.sqrt(step)
        dec = model_decrease(H, Sn, g, dlt, m, used_newton)
        pred = dec
        if GEODESIC_ACCEL and nd2 > ACCEL_MIN_STEP * ACCEL_MIN_STEP:
            accel_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                       comp_groups, loc, anc_ptr, anc_idx, w, Sw, E, S, dlt, m, ws[27],
                       ws[28], ws[31], ws[32])
            acc = ws[30]
            cholesky_resolve(Hd, m, ws[32], acc)
            na2 = 0.0
            for p in range(m):
                na2 += acc[p] * acc[p]
            if na2 <= ACCEL_MAX * ACCEL_MAX * 4.0 * nd2:
                for p in range(m):
                    dlt[p] += 0.5 * acc[p]
                pred = model_decrease(H, Sn, g, dlt, m, used_newton)  # of the move
        for q in range(p0, p1):
            a = comp_agents[q]
            la = 2 * loc[a]
            exp_step(U, a, E, dlt[la], dlt[la + 1], Ut)
        forward_comp(c, Ut, lengths, base, parent, comp_ptr, comp_agents, At)
        resid_comp(c, At, anchors, ranges, w, group, comp_ptr, comp_agents, rt, Swt, Swrt)
        cost_t = cost_comp(c, rt, w, group, comp_ptr, comp_agents, Swt, Swrt)
        if math.isfinite(cost_t) and cost_t < cost:
            rho = (cost - cost_t) / pred if pred > 0.0 else 1.0
            f = 1.0 - (2.0 * rho - 1.0) ** 3
            lam *= f if f > 1.0 / 3.0 else 1.0 / 3.0
            if lam < 1e-12:
                lam = 1e-12
            nu = 2.0
            cost = accept_trial(c, p0, p1, nr, comp_ptr, comp_agents, comp_gptr, comp_groups,
                                group, U, A, r, Ut, At, rt, Sw, Swr, Swt, Swrt, robust,
                                w_base, w, huber_k, cost_t)
            if it - 1 < trace.shape[0]:
                trace[it - 1] = cost
            # Only a (nearly) undamped step measures the distance to the minimum: after
            # rejections λ is large and an accepted step can be tiny far from it.
            if lam <= LAM_CONVERGED:
                if step < tol[0] or dec < tol[1]:
                    conv = True
                    break
                if used_newton and prev_newton and prev_step > 0.0:
                    ratio = step / prev_step
                    if ratio < CONTRACTION_MAX and step * ratio * ratio * 10.0 < tol[0]:
                        conv = True
                        break
                prev_step = step
                prev_newton = used_newton
            else:
                prev_step = 0.0
            build_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                       comp_groups, loc, anc_ptr, anc_idx, r, w, Sw, Swr, E, H, g, S, jr, jc)
            sn_valid = False
        else:
            prev_step = 0.0
            if step < tol[0]:
                lam *= nu
                nu *= 2.0
                if it - 1 < trace.shape[0]:
                    trace[it - 1] = cost
                conv = True  # no step of this size lowers the cost: at the minimum
                break
            # The model overshot (curved valley, weakly observable frame). Before raising λ,
            # try the minimiser of the 1-D quadratic through F(0), F'(0) = −2gᵀδ and F(δ)
            # along the same step: one more evaluation, no new linearisation, and it saves
            # the run of rejected iterations that doubling λ needs to reach that scale.
            gd = 0.0
            for p in range(m):
                gd += g[p] * dlt[p]
            accepted = False
            if LINE_SEARCH and gd > 0.0 and math.isfinite(cost_t):
                alpha = gd / (cost_t - cost + 2.0 * gd)  # ≤ 1/2 since cost_t ≥ cost
                if alpha < 0.1:
                    alpha = 0.1
                for q in range(p0, p1):
                    a = comp_agents[q]
                    la = 2 * loc[a]
                    exp_step(U, a, E, alpha * dlt[la], alpha * dlt[la + 1], Ut)
                forward_comp(c, Ut, lengths, base, parent, comp_ptr, comp_agents, At)
                resid_comp(c, At, anchors, ranges, w, group, comp_ptr, comp_agents, rt, Swt,
                           Swrt)
                cost_a = cost_comp(c, rt, w, group, comp_ptr, comp_agents, Swt, Swrt)
                if math.isfinite(cost_a) and cost_a < cost:
                    accepted = True
                    cost = accept_trial(c, p0, p1, nr, comp_ptr, comp_agents, comp_gptr,
                                        comp_groups, group, U, A, r, Ut, At, rt, Sw, Swr, Swt,
                                        Swrt, robust, w_base, w, huber_k, cost_a)
            # λ grows either way: the undamped model was not trusted over the full step.
            lam *= nu
            nu *= 2.0
            if it - 1 < trace.shape[0]:
                trace[it - 1] = cost
            if accepted:
                build_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                           comp_groups, loc, anc_ptr, anc_idx, r, w, Sw, Swr, E, H, g, S, jr,
                           jc)
                sn_valid = False
    lam_state[c, 0] = lam
    lam_state[c, 1] = nu
    return it, conv


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def objective_comp(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
                   base: np.ndarray, parent: np.ndarray, group: np.ndarray,
                   comp_ptr: np.ndarray, comp_agents: np.ndarray, ranges: np.ndarray,
                   w_base: np.ndarray, ws: tuple, robust: int,
                   huber_k: float) -> float:
    """The minimised objective of component c at U (σ-normalised; Huber loss if robust)."""
    A = ws[12]
    r = ws[13]
    Sw = ws[14]
    Swr = ws[15]
    w = ws[2]
    forward_comp(c, U, lengths, base, parent, comp_ptr, comp_agents, A)
    if robust == ROBUST_HUBER:
        # IRLS fixed point: offsets are the w_eff-weighted means; a few sweeps settle them.
        nr = anchors.shape[0]
        for q in range(comp_ptr[c], comp_ptr[c + 1]):
            a = comp_agents[q]
            for i in range(nr):
                w[a, i] = w_base[a, i]
        resid_comp(c, A, anchors, ranges, w, group, comp_ptr, comp_agents, r, Sw, Swr)
        for _ in range(3):
            huber_reweight(c, r, w_base, w, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
        return huber_objective(c, r, w_base, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
    resid_comp(c, A, anchors, ranges, w_base, group, comp_ptr, comp_agents, r, Sw, Swr)
    return cost_comp(c, r, w_base, group, comp_ptr, comp_agents, Sw, Swr)


# --------------------------------------------------------------------------------------
# Global initialiser: beam search over a Fibonacci sphere, then LM refinement
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _group_cost(sw: float, swr: float, swrr: float) -> float:
    if sw > 0.0:
        v = swrr - swr * swr / sw
        return v if v > 0.0 else 0.0
    return 0.0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def init_comp(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
              base: np.ndarray, parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
              comp_agents: np.ndarray, comp_gptr: np.ndarray, comp_groups: np.ndarray,
              loc: np.ndarray, anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray,
              w_base: np.ndarray, ws: tuple, dirs: np.ndarray, beam: int,
              n_seeds: int, nms_cos: float, refine_iter: int, tol: np.ndarray, robust: int,
              huber_k: float, lam_state: np.ndarray) -> tuple[float, int]:
    """Global initialisation of component c; writes the best refined directions into U.

    Level by level (parents first), every kept partial solution is extended by every grid
    direction for the next agent; a candidate is scored by the variable-projected cost of
    the ranges of the agents placed so far (offsets of partly placed groups estimated from
    the placed members only). The ``beam`` best, mutually distinct (no two with all
    directions within the NMS angle) survive each level. The ``n_seeds`` best complete
    candidates are refined by LM and the lowest objective wins.
    Returns (best objective, total LM iterations).
    """
    p0 = comp_ptr[c]
    na_c = comp_ptr[c + 1] - p0
    g0 = comp_gptr[c]
    ng_c = comp_gptr[c + 1] - g0
    ngs = max(ng_c, 1)
    nr = anchors.shape[0]
    nd = dirs.shape[0]
    # local group index of each agent of the component (-1: anchors' clock)
    lgrp = np.full(na_c, -1, dtype=np.int64)
    for q in range(na_c):
        gk = group[comp_agents[p0 + q]]
        if gk >= 0:
            for t in range(ng_c):
                if comp_groups[g0 + t] == gk:
                    lgrp[q] = t
    bU = np.zeros((beam, na_c, 3))
    bA = np.zeros((beam, na_c, 3))
    bS = np.zeros((beam, ngs, 3))  # Σw, Σw r, Σw r² per local group
    bC = np.zeros(beam)  # cost of the placed agents
    nU = np.zeros((beam, na_c, 3))
    nA = np.zeros((beam, na_c, 3))
    nS = np.zeros((beam, ngs, 3))
    nC = np.zeros(beam)
    pool = 4 * beam
    cC = np.empty(pool)
    cB = np.empty(pool, dtype=np.int64)
    cD = np.empty(pool, dtype=np.int64)
    cS = np.empty((pool, 3))
    nb = 1
    for q in range(na_c):
        a = comp_agents[p0 + q]
        pa = parent[a]
        pl = loc[pa] if pa >= 0 else -1
        la = lengths[a]
        lg = lgrp[q]
        ncand = 0
        for b in range(nb):
            if pl >= 0:
                px = bA[b, pl, 0]
                py = bA[b, pl, 1]
                pz = bA[b, pl, 2]
            else:
                px = base[a, 0]
                py = base[a, 1]
                pz = base[a, 2]
            old = _group_cost(bS[b, lg, 0], bS[b, lg, 1], bS[b, lg, 2]) if lg >= 0 else 0.0
            for d in range(nd):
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
                    sw += bS[b, lg, 0]
                    swr += bS[b, lg, 1]
                    swrr += bS[b, lg, 2]
                    cost = bC[b] - old + _group_cost(sw, swr, swrr)
                else:
                    cost = bC[b] + swrr
                # insertion into the sorted candidate pool
                if ncand < pool:
                    pos = ncand
                    ncand += 1
                elif cost < cC[pool - 1]:
                    pos = pool - 1
                else:
                    continue
                while pos > 0 and cC[pos - 1] > cost:
                    cC[pos] = cC[pos - 1]
                    cB[pos] = cB[pos - 1]
                    cD[pos] = cD[pos - 1]
                    cS[pos, 0] = cS[pos - 1, 0]
                    cS[pos, 1] = cS[pos - 1, 1]
                    cS[pos, 2] = cS[pos - 1, 2]
                    pos -= 1
                cC[pos] = cost
                cB[pos] = b
                cD[pos] = d
                cS[pos, 0] = sw
                cS[pos, 1] = swr
                cS[pos, 2] = swrr
        # non-maximum suppression while filling the next beam
        nn = 0
        for t in range(ncand):
            b = cB[t]
            d = cD[t]
            dup = False
            for s in range(nn):
                same = True
                for qq in range(q):
                    cs = (nU[s, qq, 0] * bU[b, qq, 0] + nU[s, qq, 1] * bU[b, qq, 1]
                          + nU[s, qq, 2] * bU[b, qq, 2])
                    if cs < nms_cos:
                        same = False
                        break
                if same:
                    cs = (nU[s, q, 0] * dirs[d, 0] + nU[s, q, 1] * dirs[d, 1]
                          + nU[s, q, 2] * dirs[d, 2])
                    if cs >= nms_cos:
                        dup = True
                        break
            if dup:
                continue
            for qq in range(q):
                for x in range(3):
                    nU[nn, qq, x] = bU[b, qq, x]
                    nA[nn, qq, x] = bA[b, qq, x]
            for t2 in range(ngs):
                for x in range(3):
                    nS[nn, t2, x] = bS[b, t2, x]
            if pl >= 0:
                px = bA[b, pl, 0]
                py = bA[b, pl, 1]
                pz = bA[b, pl, 2]
            else:
                px = base[a, 0]
                py = base[a, 1]
                pz = base[a, 2]
            for x in range(3):
                nU[nn, q, x] = dirs[d, x]
            nA[nn, q, 0] = px + la * dirs[d, 0]
            nA[nn, q, 1] = py + la * dirs[d, 1]
            nA[nn, q, 2] = pz + la * dirs[d, 2]
            if lg >= 0:
                nS[nn, lg, 0] = cS[t, 0]
                nS[nn, lg, 1] = cS[t, 1]
                nS[nn, lg, 2] = cS[t, 2]
            nC[nn] = cC[t]
            nn += 1
            if nn == beam:
                break
        nb = nn
        bU, nU = nU, bU
        bA, nA = nA, bA
        bS, nS = nS, bS
        bC, nC = nC, bC
    # refine the best few complete candidates
    Ubest = ws[18]
    best = np.inf
    total_it = 0
    dummy = np.empty(0)
    for s in range(min(n_seeds, nb)):
        for q in range(na_c):
            a = comp_agents[p0 + q]
            for x in range(3):
                U[a, x] = bU[s, q, x]
        lam_state[c, 0] = 0.0
        it, _conv = lm_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                            comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws,
                            refine_iter, tol, robust, huber_k, lam_state, dummy)
        total_it += it
        obj = objective_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                             comp_agents, ranges, w_base, ws, robust, huber_k)
        if obj < best or s == 0:
            best = obj
            for q in range(na_c):
                a = comp_agents[p0 + q]
                for x in range(3):
                    Ubest[a, x] = U[a, x]
    for q in range(na_c):
        a = comp_agents[p0 + q]
        for x in range(3):
            U[a, x] = Ubest[a, x]
    if na_c > 1:
        best, it_s = sweep_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                                comp_agents, comp_gptr, comp_groups, loc, anc_ptr, anc_idx,
                                ranges, w_base, ws, dirs, nms_cos, refine_iter, tol, robust,
                                huber_k, lam_state, best)
        total_it += it_s
    lam_state[c, 0] = 0.0
    return best, total_it


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def sweep_comp(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
               base: np.ndarray, parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
               comp_agents: np.ndarray, comp_gptr: np.ndarray, comp_groups: np.ndarray,
               loc: np.ndarray, anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray,
               w_base: np.ndarray, ws: tuple, dirs: np.ndarray, nms_cos: float,
               refine_iter: int, tol: np.ndarray, robust: int, huber_k: float,
               lam_state: np.ndarray, best: float) -> tuple[float, int]:
    """Escape single-limb wrong basins of a refined solution (e.g. a short leaf limb fitted
    around a slightly wrong parent): for each agent, the 3 best grid directions away from its
    current one (all other limbs fixed, descendants carried along) are LM-refined and kept
    when they lower the objective. Up to two passes over the component."""
    p0 = comp_ptr[c]
    p1 = comp_ptr[c + 1]
    nd = dirs.shape[0]
    dummy = np.empty(0)
    save = np.empty((p1 - p0, 3))
    top_o = np.empty(3)
    top_d = np.empty(3, dtype=np.int64)
    total_it = 0
    for _pass in range(2):
        improved = False
        for q in range(p0, p1):
            a = comp_agents[q]
            for qq in range(p0, p1):
                for x in range(3):
                    save[qq - p0, x] = U[comp_agents[qq], x]
            cur0 = save[q - p0, 0]
            cur1 = save[q - p0, 1]
            cur2 = save[q - p0, 2]
            nt = 0
            for d in range(nd):
                if dirs[d, 0] * cur0 + dirs[d, 1] * cur1 + dirs[d, 2] * cur2 >= nms_cos:
                    continue  # the current basin
                U[a, 0] = dirs[d, 0]
                U[a, 1] = dirs[d, 1]
                U[a, 2] = dirs[d, 2]
                o = objective_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                                   comp_agents, ranges, w_base, ws, robust, huber_k)
                # keep the 3 best, mutually distinct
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
            for t in range(nt):
                for qq in range(p0, p1):
                    for x in range(3):
                        U[comp_agents[qq], x] = save[qq - p0, x]
                d = top_d[t]
                U[a, 0] = dirs[d, 0]
                U[a, 1] = dirs[d, 1]
                U[a, 2] = dirs[d, 2]
                lam_state[c, 0] = 0.0
                it, _conv = lm_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                                    comp_agents, comp_gptr, comp_groups, loc, anc_ptr, anc_idx,
                                    ranges, w_base, ws, refine_iter, tol, robust, huber_k,
                                    lam_state, dummy)
                total_it += it
                o = objective_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                                   comp_agents, ranges, w_base, ws, robust, huber_k)
                if o < best * (1.0 - 1e-9) - 1e-12:
                    best = o
                    improved = True
                    for qq in range(p0, p1):
                        for x in range(3):
                            save[qq - p0, x] = U[comp_agents[qq], x]
            for qq in range(p0, p1):
                for x in range(3):
                    U[comp_agents[qq], x] = save[qq - p0, x]
        if not improved:
            break
    return best, total_it


# --------------------------------------------------------------------------------------
# Final evaluation: observability, covariance, offsets, statistics, published angles
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def finalize_comp(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
                  base: np.ndarray, parent: np.ndarray, group: np.ndarray,
                  comp_ptr: np.ndarray, comp_agents: np.ndarray, comp_gptr: np.ndarray,
                  comp_groups: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                  anc_idx: np.ndarray, ranges: np.ndarray, w_base: np.ndarray,
                  ws: tuple, robust: int, huber_k: float, rank_rtol: float,
                  want_cov: bool, out_az: np.ndarray, out_po: np.ndarray, out_pos: np.ndarray,
                  out_cov: np.ndarray, out_valid: np.ndarray, out_off: np.ndarray,
                  cstats: np.ndarray) -> None:
    """Evaluate component c at U and write its published outputs.

    Observability: H = Jᵀ W P J at the solution. If its Cholesky factorisation has every
    pivot above ``rank_rtol``·max diag(H), all agents are valid and C_ω = H⁻¹. Otherwise
    an eigen-decomposition gives the numerical null space (eigenvalues ≤ rank_rtol·λ_max);
    an agent is invalid when the null space touches its own or any ancestor's parameters
    (its direction or position is then not determined), and C_ω is the pseudo-inverse.
    Position covariance of agent a: K_a C_ω K_aᵀ, K_a = ∂A_a/∂δ (m²). Invalid agents get
    +inf variances. No σ scaling: the σ are taken as known.
    """
    A = ws[0]
    r = ws[1]
    w = ws[2]
    Sw = ws[3]
    Swr = ws[4]
    E = ws[5]
    H = ws[6]
    g = ws[7]
    S = ws[8]
    Hd = ws[9]
    jr = ws[16]
    jc = ws[17]
    p0 = comp_ptr[c]
    p1 = comp_ptr[c + 1]
    nr = anchors.shape[0]
    forward_comp(c, U, lengths, base, parent, comp_ptr, comp_agents, A)
    if robust == ROBUST_HUBER:
        for q in range(p0, p1):
            a = comp_agents[q]
            for i in range(nr):
                w[a, i] = w_base[a, i]
        resid_comp(c, A, anchors, ranges, w, group, comp_ptr, comp_agents, r, Sw, Swr)
        for _ in range(3):
            huber_reweight(c, r, w_base, w, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
        obj = huber_objective(c, r, w_base, group, comp_ptr, comp_agents, Sw, Swr, huber_k)
    else:
        for q in range(p0, p1):
            a = comp_agents[q]
            for i in range(nr):
                w[a, i] = w_base[a, i]
        resid_comp(c, A, anchors, ranges, w, group, comp_ptr, comp_agents, r, Sw, Swr)
        obj = 0.0
    cost = cost_comp(c, r, w, group, comp_ptr, comp_agents, Sw, Swr)
    if robust != ROBUST_HUBER:
        obj = cost
    m = build_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                   comp_groups, loc, anc_ptr, anc_idx, r, w, Sw, Swr, E, H, g, S, jr, jc)
    n_used = 0
    sumw = 0.0
    for q in range(p0, p1):
        a = comp_agents[q]
        for i in range(nr):
            if w[a, i] > 0.0:
                n_used += 1
                sumw += w[a, i]
    n_off = 0
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        k = comp_groups[t]
        if Sw[k] > 0.0:
            out_off[k] = Swr[k] / Sw[k]
            n_off += 1
        else:
            out_off[k] = np.nan  # no range of this clock group: its offset is undefined
    dmax = 0.0
    for p in range(m):
        if H[p, p] > dmax:
            dmax = H[p, p]
    # Fast path: pivoted-free Cholesky; every pivot well above the threshold means full rank.
    full = dmax > 0.0
    if full:
        for p in range(m):
            for s in range(m):
                Hd[p, s] = H[p, s]
        for j in range(m):
            s0 = Hd[j, j]
            for k in range(j):
                s0 -= Hd[j, k] * Hd[j, k]
            if not (s0 > rank_rtol * dmax):
                full = False
                break
            dj = math.sqrt(s0)
            Hd[j, j] = dj
            for i in range(j + 1, m):
                s2 = Hd[i, j]
                for k in range(j):
                    s2 -= Hd[i, k] * Hd[j, k]
                Hd[i, j] = s2 / dj
    C = ws[21]
    null_diag = ws[22]
    for p in range(m):
        null_diag[p] = 0.0
        for s in range(m):
            C[p, s] = 0.0
    rank = m
    if full:
        if want_cov:
            # C = H⁻¹ = L⁻ᵀ L⁻¹ by solving for the columns of the identity.
            Linv = ws[23]
            for p in range(m):
                for s in range(m):
                    Linv[p, s] = 0.0
            for j in range(m):
                for i in range(j, m):
                    s0 = 1.0 if i == j else 0.0
                    for k in range(j, i):
                        s0 -= Hd[i, k] * Linv[k, j]
                    Linv[i, j] = s0 / Hd[i, i]
            for i in range(m):
                for j in range(i, m):
                    s0 = 0.0
                    for k in range(j, m):
                        s0 += Linv[k, i] * Linv[k, j]
                    C[i, j] = s0
                    C[j, i] = s0
    else:
        Hm = np.empty((m, m))
        for p in range(m):
            for s in range(m):
                Hm[p, s] = 0.5 * (H[p, s] + H[s, p])
        ok_fin = True
        for p in range(m):
            for s in range(m):
                if not math.isfinite(Hm[p, s]):
                    ok_fin = False
        if ok_fin and dmax > 0.0:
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
        else:
            rank = 0
            for p in range(m):
                null_diag[p] = 1.0
    any_invalid = False
    for q in range(p0, p1):
        a = comp_agents[q]
        ok = math.isfinite(A[a, 0]) and math.isfinite(A[a, 1]) and math.isfinite(A[a, 2])
        for t in range(anc_ptr[a], anc_ptr[a + 1]):
            b = anc_idx[t]
            lb = 2 * loc[b]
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
                # K_a C K_aᵀ with K_a[:, 2 loc(b) + k] = l_b E[b, k]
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
            else:
                for x in range(3):
                    for y in range(3):
                        out_cov[a, x, y] = np.inf if x == y else 0.0
    dof = n_used - rank - n_off
    cstats[c, CS_COST] = cost
    cstats[c, CS_OBJECTIVE] = obj
    cstats[c, CS_DOF] = dof
    cstats[c, CS_SUMW] = sumw
    cstats[c, CS_NUSED] = n_used
    cstats[c, CS_RANK] = rank
    if n_used == 0:
        cstats[c, CS_STATUS] = ST_NO_DATA
    elif any_invalid:
        cstats[c, CS_STATUS] = ST_UNOBSERVABLE


# --------------------------------------------------------------------------------------
# Phases of one frame (solve_frame chains them; the deadline path calls them in chunks)
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def lost_test(c: int, obj: float, comp_ptr: np.ndarray, comp_agents: np.ndarray,
              comp_gptr: np.ndarray, comp_groups: np.ndarray, group: np.ndarray,
              w_base: np.ndarray, chi2_thr: np.ndarray, nr: int) -> bool:
    """Residual test: objective/dof above chi2_thr[dof] means the fit is implausible.

    dof = used ranges − 2·(agents with data) − (offset groups with data); the test needs
    dof ≥ 1 (with fewer, any fit is exact and nothing can be tested).
    """
    n_used = 0
    n_ag = 0
    for q in range(comp_ptr[c], comp_ptr[c + 1]):
        a = comp_agents[q]
        k = 0
        for i in range(nr):
            if w_base[a, i] > 0.0:
                k += 1
        n_used += k
        if k > 0:
            n_ag += 1
    n_off = 0
    for t in range(comp_gptr[c], comp_gptr[c + 1]):
        kk = comp_groups[t]
        has = False
        for q in range(comp_ptr[c], comp_ptr[c + 1]):
            a = comp_agents[q]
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


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def init_escalate(c: int, U: np.ndarray, anchors: np.ndarray, lengths: np.ndarray,
                  base: np.ndarray, parent: np.ndarray, group: np.ndarray,
                  comp_ptr: np.ndarray, comp_agents: np.ndarray, comp_gptr: np.ndarray,
                  comp_groups: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                  anc_idx: np.ndarray, ranges: np.ndarray, w_base: np.ndarray, ws: tuple,
                  dirs: np.ndarray, chi2_thr: np.ndarray, beam: int, n_seeds: int,
                  nms_cos: float, init_iter: int, tol: np.ndarray, robust: int,
                  huber_k: float, lam_state: np.ndarray) -> tuple[float, int]:
    """:func:`init_comp`, repeated with twice the beam and seeds if its best candidate
    still fails the residual test (rare: hard asynchronous chains); the better is kept."""
    obj, it = init_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                        comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws, dirs,
                        beam, n_seeds, nms_cos, init_iter, tol, robust, huber_k, lam_state)
    if not lost_test(c, obj, comp_ptr, comp_agents, comp_gptr, comp_groups, group, w_base,
                     chi2_thr, anchors.shape[0]):
        return obj, it
    p0 = comp_ptr[c]
    p1 = comp_ptr[c + 1]
    keep = np.empty((p1 - p0, 3))
    for q in range(p0, p1):
        a = comp_agents[q]
        for x in range(3):
            keep[q - p0, x] = U[a, x]
    obj2, it2 = init_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                          comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws,
                          dirs, 2 * beam, 2 * n_seeds, nms_cos, init_iter, tol, robust, huber_k,
                          lam_state)
    if obj2 < obj:
        return obj2, it + it2
    for q in range(p0, p1):
        a = comp_agents[q]
        for x in range(3):
            U[a, x] = keep[q - p0, x]
    return obj, it + it2


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def init_all(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
             group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
             comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
             anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, ws: tuple,
             dirs: np.ndarray, chi2_thr: np.ndarray, beam: int, n_seeds: int,
             nms_cos: float, init_iter: int, tol: np.ndarray, robust: int, huber_k: float,
             U: np.ndarray, lam_state: np.ndarray, cstats: np.ndarray) -> None:
    """Cold start: global initialiser for every component."""
    w_base = ws[19]
    nc = comp_ptr.shape[0] - 1
    for c in range(nc):
        _b, it0 = init_escalate(c, U, anchors, lengths, base, parent, group, comp_ptr,
                                comp_agents, comp_gptr, comp_groups, loc, anc_ptr, anc_idx,
                                ranges, w_base, ws, dirs, chi2_thr, beam, n_seeds, nms_cos,
                                init_iter, tol, robust, huber_k, lam_state)
        cstats[c, CS_ITERS] += it0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def iterate_all(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
                group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
                anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, ws: tuple,
                budget: int, tol: np.ndarray, robust: int, huber_k: float, U: np.ndarray,
                lam_state: np.ndarray, active: np.ndarray, cstats: np.ndarray) -> bool:
    """Up to ``budget`` LM iterations for every still-active component; True when all done."""
    w_base = ws[19]
    nc = comp_ptr.shape[0] - 1
    dummy = ws[26]
    all_done = True
    for c in range(nc):
        if not active[c]:
            continue
        it, conv = lm_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                           comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws,
                           budget, tol, robust, huber_k, lam_state, dummy)
        cstats[c, CS_ITERS] += it
        if conv:
            active[c] = False
            cstats[c, CS_CONVERGED] = 1.0
            cstats[c, CS_STATUS] = ST_OK
        else:
            cstats[c, CS_STATUS] = ST_MAX_ITER
            all_done = False
    return all_done


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def reinit_all(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
               group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
               comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
               anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, ws: tuple,
               dirs: np.ndarray, chi2_thr: np.ndarray, beam: int, n_seeds: int,
               nms_cos: float, init_iter: int, max_iter: int, tol: np.ndarray, robust: int,
               huber_k: float, U: np.ndarray, lam_state: np.ndarray,
               cstats: np.ndarray) -> None:
    """Lost-track test per component; a failing one is searched globally, the better kept.

    Status becomes "reinitialised" when the global search replaced the warm solution and
    "lost" when the kept solution still fails the residual test.
    """
    w_base = ws[19]
    nr = anchors.shape[0]
    nc = comp_ptr.shape[0] - 1
    dummy = ws[26]
    for c in range(nc):
        obj = objective_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                             comp_agents, ranges, w_base, ws, robust, huber_k)
        if not lost_test(c, obj, comp_ptr, comp_agents, comp_gptr, comp_groups, group, w_base,
                         chi2_thr, nr):
            continue
        p0 = comp_ptr[c]
        p1 = comp_ptr[c + 1]
        keep = np.empty((p1 - p0, 3))
        for q in range(p0, p1):
            a = comp_agents[q]
            for x in range(3):
                keep[q - p0, x] = U[a, x]
        # no escalation here: most failed tests are the test's own 1-in-1000 false alarms,
        # for which a second, larger search would only find the warm solution again
        _b, it0 = init_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                            comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws,
                            dirs, beam, n_seeds, nms_cos, init_iter, tol, robust, huber_k,
                            lam_state)
        it2, conv2 = lm_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                             comp_agents, comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges,
                             w_base, ws, max_iter, tol, robust, huber_k, lam_state, dummy)
        cstats[c, CS_ITERS] += it0 + it2
        obj_i = objective_comp(c, U, anchors, lengths, base, parent, group, comp_ptr,
                               comp_agents, ranges, w_base, ws, robust, huber_k)
        if obj_i < obj:
            obj = obj_i
            cstats[c, CS_CONVERGED] = 1.0 if conv2 else 0.0
            cstats[c, CS_STATUS] = ST_REINIT if conv2 else ST_MAX_ITER
        else:
            for q in range(p0, p1):
                a = comp_agents[q]
                for x in range(3):
                    U[a, x] = keep[q - p0, x]
        if lost_test(c, obj, comp_ptr, comp_agents, comp_gptr, comp_groups, group, w_base,
                     chi2_thr, nr):
            cstats[c, CS_STATUS] = ST_LOST


# Priority of component statuses when summarising a frame (higher wins).
_PRIORITY = np.array([0, 2, 1, 5, 4, 6, 3], dtype=np.int64)  # indexed by ST_* code


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def finalize_all(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
                 group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                 comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
                 anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, ws: tuple,
                 robust: int, huber_k: float, rank_rtol: float, want_cov: bool, U: np.ndarray,
                 out_az: np.ndarray, out_po: np.ndarray, out_pos: np.ndarray,
                 out_cov: np.ndarray, out_valid: np.ndarray, out_off: np.ndarray,
                 cstats: np.ndarray, summary: np.ndarray) -> None:
    """Outputs of every component, then the frame summary.

    summary = [iterations (max over components), converged (all), cost, dof, Σw,
    status code, valid agents].
    """
    w_base = ws[19]
    nc = comp_ptr.shape[0] - 1
    for c in range(nc):
        finalize_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                      comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w_base, ws,
                      robust, huber_k, rank_rtol, want_cov, out_az, out_po, out_pos, out_cov,
                      out_valid, out_off, cstats)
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
        if _PRIORITY[sc] > _PRIORITY[st]:
            st = sc
    if n_nodata == nc:
        st = ST_NO_DATA
    nvalid = 0
    for a in range(out_valid.shape[0]):
        if out_valid[a]:
            nvalid += 1
    if nvalid < out_valid.shape[0]:
        conv = 0.0
    summary[0] = iters
    summary[1] = conv
    summary[2] = cost
    summary[3] = dof
    summary[4] = sumw
    summary[5] = st
    summary[6] = nvalid


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def solve_frame_ws(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
                group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
                anc_ptr: np.ndarray, anc_idx: np.ndarray, dirs: np.ndarray,
                chi2_thr: np.ndarray, ranges: np.ndarray, sigma: np.ndarray,
                quality: np.ndarray, use_quality: bool, quality_power: float,
                U: np.ndarray, cold: bool, max_iter: int, tol: np.ndarray, robust: int,
                huber_k: float, rank_rtol: float, beam: int, n_seeds: int, nms_cos: float,
                init_iter: int, reinit: bool, want_cov: bool, ws: tuple,
                out_az: np.ndarray, out_po: np.ndarray, out_pos: np.ndarray,
                out_cov: np.ndarray, out_valid: np.ndarray, out_off: np.ndarray,
                cstats: np.ndarray, summary: np.ndarray) -> None:
    """Solve one frame completely (no deadline) with a caller-provided workspace.

    ``U`` (n_agents, 3) holds the start directions (ignored when ``cold``) and receives
    the solution. ``chi2_thr[dof]`` is the lost-track threshold on objective/dof.
    """
    nc = comp_ptr.shape[0] - 1
    compute_weights(ranges, sigma, quality, use_quality, quality_power, ws[19])
    lam_state = ws[24]
    active = ws[25]
    for c in range(nc):
        lam_state[c, 0] = 0.0
        lam_state[c, 1] = 0.0
        active[c] = True
    cstats[:, :] = 0.0
    if cold:
        init_all(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                 comp_groups, loc, anc_ptr, anc_idx, ranges, ws, dirs, chi2_thr, beam, n_seeds,
                 nms_cos, init_iter, tol, robust, huber_k, U, lam_state, cstats)
    iterate_all(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                comp_groups, loc, anc_ptr, anc_idx, ranges, ws, max_iter, tol, robust, huber_k,
                U, lam_state, active, cstats)
    if reinit and not cold:
        reinit_all(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                   comp_groups, loc, anc_ptr, anc_idx, ranges, ws, dirs, chi2_thr, beam,
                   n_seeds, nms_cos, init_iter, max_iter, tol, robust, huber_k, U, lam_state,
                   cstats)
    finalize_all(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                 comp_groups, loc, anc_ptr, anc_idx, ranges, ws, robust, huber_k, rank_rtol,
                 want_cov, U, out_az, out_po, out_pos, out_cov, out_valid, out_off, cstats,
                 summary)


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def workspace_for(anchors: np.ndarray, lengths: np.ndarray, group: np.ndarray,
                  comp_ptr: np.ndarray, anc_ptr: np.ndarray) -> tuple:
    """A workspace sized for the packed body."""
    na = lengths.shape[0]
    ng = 0
    for a in range(na):
        if group[a] + 1 > ng:
            ng = group[a] + 1
    mmax = 0
    for c in range(comp_ptr.shape[0] - 1):
        if 2 * (comp_ptr[c + 1] - comp_ptr[c]) > mmax:
            mmax = 2 * (comp_ptr[c + 1] - comp_ptr[c])
    depth = 1
    for a in range(na):
        if anc_ptr[a + 1] - anc_ptr[a] > depth:
            depth = anc_ptr[a + 1] - anc_ptr[a]
    return make_workspace(na, anchors.shape[0], ng, mmax, depth, comp_ptr.shape[0] - 1)


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def solve_frame(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
                group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
                comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
                anc_ptr: np.ndarray, anc_idx: np.ndarray, dirs: np.ndarray,
                chi2_thr: np.ndarray, ranges: np.ndarray, sigma: np.ndarray,
                quality: np.ndarray, use_quality: bool, quality_power: float,
                U: np.ndarray, cold: bool, max_iter: int, tol: np.ndarray, robust: int,
                huber_k: float, rank_rtol: float, beam: int, n_seeds: int, nms_cos: float,
                init_iter: int, reinit: bool, want_cov: bool,
                out_az: np.ndarray, out_po: np.ndarray, out_pos: np.ndarray,
                out_cov: np.ndarray, out_valid: np.ndarray, out_off: np.ndarray,
                cstats: np.ndarray, summary: np.ndarray) -> None:
    """Solve one frame completely (no deadline) in one call; see :func:`solve_frame_ws`."""
    ws = workspace_for(anchors, lengths, group, comp_ptr, anc_ptr)
    solve_frame_ws(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                   comp_groups, loc, anc_ptr, anc_idx, dirs, chi2_thr, ranges, sigma, quality,
                   use_quality, quality_power, U, cold, max_iter, tol, robust, huber_k,
                   rank_rtol, beam, n_seeds, nms_cos, init_iter, reinit, want_cov, ws, out_az,
                   out_po, out_pos, out_cov, out_valid, out_off, cstats, summary)


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def solve_batch_frames(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray,
                       parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
                       comp_agents: np.ndarray, comp_gptr: np.ndarray, comp_groups: np.ndarray,
                       loc: np.ndarray, anc_ptr: np.ndarray, anc_idx: np.ndarray,
                       dirs: np.ndarray, chi2_thr: np.ndarray, ranges: np.ndarray,
                       sigma: np.ndarray, quality: np.ndarray, use_quality: bool,
                       quality_power: float, U0: np.ndarray, cold: np.ndarray, tracking: bool,
                       max_iter: int, tol: np.ndarray, robust: int, huber_k: float,
                       rank_rtol: float, beam: int, n_seeds: int, nms_cos: float,
                       init_iter: int, reinit: bool, az: np.ndarray, po: np.ndarray,
                       pos: np.ndarray, off: np.ndarray, valid: np.ndarray,
                       summ: np.ndarray) -> None:
    """Every frame of ``ranges`` (n_frames, n_agents, n_anchors) with one workspace.

    Frame f starts from ``U0[f]`` (or a global search where ``cold[f]``); with
    ``tracking`` every frame after the first starts from the previous estimate. No
    covariance. Kept in this module so numba's cache is invalidated with the kernels.
    """
    nf = ranges.shape[0]
    na = lengths.shape[0]
    nc = comp_ptr.shape[0] - 1
    ws = workspace_for(anchors, lengths, group, comp_ptr, anc_ptr)
    U = np.empty((na, 3))
    cov = np.zeros((na, 3, 3))
    cstats = np.zeros((nc, N_CS))
    for f in range(nf):
        if not tracking or f == 0:
            for a in range(na):
                for x in range(3):
                    U[a, x] = U0[f, a, x]
            c0 = cold[f]
        else:
            c0 = False  # U holds the previous frame's estimate
        qf = quality[f] if use_quality else quality[0]
        sf = sigma[f] if sigma.shape[0] == nf else sigma[0]
        solve_frame_ws(anchors, lengths, base, parent, group, comp_ptr, comp_agents, comp_gptr,
                       comp_groups, loc, anc_ptr, anc_idx, dirs, chi2_thr, ranges[f], sf, qf,
                       use_quality, quality_power, U, c0, max_iter, tol, robust, huber_k,
                       rank_rtol, beam, n_seeds, nms_cos, init_iter, reinit, False, ws, az[f],
                       po[f], pos[f], cov, valid[f], off[f], cstats, summ[f])


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy", parallel=True)
def solve_batch_frames_parallel(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray,
                                parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
                                comp_agents: np.ndarray, comp_gptr: np.ndarray,
                                comp_groups: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                                anc_idx: np.ndarray, dirs: np.ndarray, chi2_thr: np.ndarray,
                                ranges: np.ndarray, sigma: np.ndarray, quality: np.ndarray,
                                use_quality: bool, quality_power: float, U0: np.ndarray,
                                cold: np.ndarray, n_chunks: int, max_iter: int,
                                tol: np.ndarray, robust: int, huber_k: float,
                                rank_rtol: float, beam: int, n_seeds: int, nms_cos: float,
                                init_iter: int, reinit: bool, az: np.ndarray, po: np.ndarray,
                                pos: np.ndarray, off: np.ndarray, valid: np.ndarray,
                                summ: np.ndarray) -> None:
    """:func:`solve_batch_frames` (independent frames) split into ``n_chunks`` chunks run on
    numba's worker threads, one workspace per chunk. Results are identical to the serial
    loop: each frame's solve depends only on its own data and start."""
    nf = ranges.shape[0]
    na = lengths.shape[0]
    nc = comp_ptr.shape[0] - 1
    for ch in prange(n_chunks):
        f0 = (nf * ch) // n_chunks
        f1 = (nf * (ch + 1)) // n_chunks
        ws = workspace_for(anchors, lengths, group, comp_ptr, anc_ptr)
        U = np.empty((na, 3))
        cov = np.zeros((na, 3, 3))
        cstats = np.zeros((nc, N_CS))
        for f in range(f0, f1):
            for a in range(na):
                for x in range(3):
                    U[a, x] = U0[f, a, x]
            qf = quality[f] if use_quality else quality[0]
            sf = sigma[f] if sigma.shape[0] == nf else sigma[0]
            solve_frame_ws(anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                           comp_gptr, comp_groups, loc, anc_ptr, anc_idx, dirs, chi2_thr,
                           ranges[f], sf, qf, use_quality, quality_power, U, cold[f], max_iter,
                           tol, robust, huber_k, rank_rtol, beam, n_seeds, nms_cos, init_iter,
                           reinit, False, ws, az[f], po[f], pos[f], cov, valid[f], off[f],
                           cstats, summ[f])


# --------------------------------------------------------------------------------------
# Entry points for tests and diagnostics (same code paths as the solver)
# --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def normal_equations(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray,
                     parent: np.ndarray, group: np.ndarray, comp_ptr: np.ndarray,
                     comp_agents: np.ndarray, comp_gptr: np.ndarray, comp_groups: np.ndarray,
                     loc: np.ndarray, anc_ptr: np.ndarray, anc_idx: np.ndarray,
                     ranges: np.ndarray, w: np.ndarray, U: np.ndarray, c: int,
                     dlt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray,
                                               np.ndarray]:
    """(H, g, cost, E, Jᵀ W P c) of component c at U with weights w, exactly as the LM
    loop builds them; the last for the step ``dlt`` (component columns, see
    :func:`accel_comp`)."""
    ws = workspace_for(anchors, lengths, group, comp_ptr, anc_ptr)
    A = ws[0]
    r = ws[1]
    Sw = ws[3]
    Swr = ws[4]
    E = ws[5]
    forward_comp(c, U, lengths, base, parent, comp_ptr, comp_agents, A)
    resid_comp(c, A, anchors, ranges, w, group, comp_ptr, comp_agents, r, Sw, Swr)
    cost = cost_comp(c, r, w, group, comp_ptr, comp_agents, Sw, Swr)
    m = build_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr,
                   comp_groups, loc, anc_ptr, anc_idx, r, w, Sw, Swr, E, ws[6], ws[7], ws[8],
                   ws[16], ws[17])
    rhs = np.zeros(m)
    accel_comp(c, U, A, anchors, lengths, group, comp_ptr, comp_agents, comp_gptr, comp_groups,
               loc, anc_ptr, anc_idx, w, Sw, E, ws[8], dlt, m, ws[27], ws[28], ws[31], rhs)
    return ws[6][:m, :m].copy(), ws[7][:m].copy(), cost, E.copy(), rhs


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def lm_trace(anchors: np.ndarray, lengths: np.ndarray, base: np.ndarray, parent: np.ndarray,
             group: np.ndarray, comp_ptr: np.ndarray, comp_agents: np.ndarray,
             comp_gptr: np.ndarray, comp_groups: np.ndarray, loc: np.ndarray,
             anc_ptr: np.ndarray, anc_idx: np.ndarray, ranges: np.ndarray, w: np.ndarray,
             U: np.ndarray, c: int, budget: int, tol: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """Run LM on component c from U (updated) and return the cost after every iteration."""
    ws = workspace_for(anchors, lengths, group, comp_ptr, anc_ptr)
    nc = comp_ptr.shape[0] - 1
    lam = np.zeros((nc, 2))
    trace = np.full(budget, np.nan)
    it, conv = lm_comp(c, U, anchors, lengths, base, parent, group, comp_ptr, comp_agents,
                       comp_gptr, comp_groups, loc, anc_ptr, anc_idx, ranges, w, ws, budget,
                       tol, ROBUST_NONE, 1.0, lam, trace)
    return trace, it, conv
