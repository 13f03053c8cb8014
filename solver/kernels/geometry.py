"""Model evaluation on one component: sphere geometry, kinematics, residuals, the
projected normal equations, second-order terms and the small dense solves.

Conventions (shared by every kernel module)
-------------------------------------------
* Each agent's limb direction is a unit vector ``U[a]`` (3,). A step ``δ_a ∈ R²`` lives
  in the tangent plane spanned by ``E[a, 0], E[a, 1]`` and is applied with the exponential
  map of the sphere, so there is no pole singularity.
* The body is split into *components* (:class:`~solver.kernels.common.KernelBody`):
  agents connected by the kinematic chain or a shared clock group, solved on their own.
  Inside a component agents are ordered parents first and parameters are
  ``[δ_a0, δ_a1, …]`` in that order (``loc[a]`` is the local agent index).
* Measurement weights ``w = 1/σ²`` (m⁻²), 0 for missing or unusable measurements.
* Residual ``r = d̂ − ‖A − R‖`` (m). The offsets are eliminated exactly: with the group
  projector ``P = I − G (GᵀWG)⁻¹ GᵀW`` the cost is ``rᵀ W P r`` and, since P does not
  depend on the angles, the reduced Jacobian is exactly ``P J``. For a 0/1 group matrix
  ``P`` subtracts the weighted group mean, so ``Jᵀ W P J = Jᵀ W J − Σ_k s_k s_kᵀ / W_k`` with
  ``s_k = Σ_{rows of k} w J_row`` and ``W_k = Σ_{rows of k} w``.
"""

from __future__ import annotations

import math

import numpy as np

from solver.kernels.common import KernelBody, Workspace
from solver.kernels.jit import inline_kernel, kernel


@kernel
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


@kernel
def exp_step(U: np.ndarray, a: int, E: np.ndarray, d0: float, d1: float, out: np.ndarray) -> None:
    """out[a] = exp_U[a](d0 E[a,0] + d1 E[a,1]): rotate U[a] by |d| (rad) along the tangent."""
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


@kernel
def angles_to_unit(az: np.ndarray, po: np.ndarray, U: np.ndarray) -> bool:
    """U = u(θ, φ) from azimuth/polar (rad); False if any angle is non-finite (U is then
    left partly written)."""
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


@kernel
def unit_to_angles(U: np.ndarray, a: int) -> tuple[float, float]:
    """Azimuth in (-π, π] and polar angle in [0, π] (rad) of the unit vector U[a]."""
    az = math.atan2(U[a, 1], U[a, 0])
    if az <= -math.pi:
        az = math.pi  # atan2 gives -π for y = -0.0; publish the half-open interval
    z = U[a, 2]
    if z > 1.0:
        z = 1.0
    elif z < -1.0:
        z = -1.0
    return az, math.acos(z)


@kernel
def compute_weights(ranges: np.ndarray, sigma: np.ndarray, quality: np.ndarray,
                    use_quality: bool, quality_power: float, w: np.ndarray) -> None:
    """w = 1/σ² (m⁻²) for usable measurements, 0 for missing (NaN/inf range, bad σ,
    quality 0). With ``use_quality`` σ is inflated to σ·(255/q)^quality_power."""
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


@kernel
def forward_comp(c: int, pb: KernelBody, U: np.ndarray, A: np.ndarray) -> None:
    """Positions A (m) of component c's agents (parents first, so one pass)."""
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        p = pb.parent[a]
        la = pb.lengths[a]
        if p < 0:
            A[a, 0] = pb.base[a, 0] + la * U[a, 0]
            A[a, 1] = pb.base[a, 1] + la * U[a, 1]
            A[a, 2] = pb.base[a, 2] + la * U[a, 2]
        else:
            A[a, 0] = A[p, 0] + la * U[a, 0]
            A[a, 1] = A[p, 1] + la * U[a, 1]
            A[a, 2] = A[p, 2] + la * U[a, 2]


@inline_kernel
def copy_weights(c: int, pb: KernelBody, src: np.ndarray, dst: np.ndarray) -> None:
    """dst = src on component c's rows (the base weights before Huber reweighting)."""
    nr = pb.anchors.shape[0]
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        for i in range(nr):
            dst[a, i] = src[a, i]


@inline_kernel
def clear_group_sums(c: int, pb: KernelBody, Sw: np.ndarray, Swr: np.ndarray) -> None:
    """Zero the per-group sums of component c's clock groups."""
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        g = pb.group[pb.comp_agents[q]]
        if g >= 0:
            Sw[g] = 0.0
            Swr[g] = 0.0


@kernel
def resid_comp(c: int, pb: KernelBody, A: np.ndarray, ranges: np.ndarray, w: np.ndarray,
               r: np.ndarray, Sw: np.ndarray, Swr: np.ndarray) -> None:
    """Residuals r = d̂ − d (m, 0 where w = 0) and per-group Σw, Σw·r of component c."""
    nr = pb.anchors.shape[0]
    clear_group_sums(c, pb, Sw, Swr)
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        g = pb.group[a]
        for i in range(nr):
            wi = w[a, i]
            if wi > 0.0:
                dx = A[a, 0] - pb.anchors[i, 0]
                dy = A[a, 1] - pb.anchors[i, 1]
                dz = A[a, 2] - pb.anchors[i, 2]
                ri = ranges[a, i] - math.sqrt(dx * dx + dy * dy + dz * dz)
                r[a, i] = ri
                if g >= 0:
                    Sw[g] += wi
                    Swr[g] += wi * ri
            else:
                r[a, i] = 0.0


@kernel
def group_mean(g: int, Sw: np.ndarray, Swr: np.ndarray) -> float:
    """Weighted mean residual of group g (its eliminated offset, m); 0 for no group/data."""
    if g < 0:
        return 0.0
    if Sw[g] > 0.0:
        return Swr[g] / Sw[g]
    return 0.0


@kernel
def cost_comp(c: int, pb: KernelBody, r: np.ndarray, w: np.ndarray, Sw: np.ndarray,
              Swr: np.ndarray) -> float:
    """Projected weighted cost rᵀ W P r of component c (dimensionless)."""
    nr = r.shape[1]
    s = 0.0
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        rb = group_mean(pb.group[a], Sw, Swr)
        for i in range(nr):
            wi = w[a, i]
            if wi > 0.0:
                e = r[a, i] - rb
                s += wi * e * e
    return s


@kernel
def huber_objective(c: int, pb: KernelBody, r: np.ndarray, w_base: np.ndarray,
                    Sw: np.ndarray, Swr: np.ndarray, k: float) -> float:
    """Σ ρ_k(z) with z the standardised projected residual; ρ = z² inside ±k, 2k|z|−k² out."""
    nr = r.shape[1]
    s = 0.0
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        rb = group_mean(pb.group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                s += z * z if z <= k else 2.0 * k * z - k * k
    return s


@kernel
def huber_reweight(c: int, pb: KernelBody, r: np.ndarray, w_base: np.ndarray,
                   w_eff: np.ndarray, Sw: np.ndarray, Swr: np.ndarray, k: float) -> None:
    """IRLS: w_eff = w_base·min(1, k/|z|) from the current projected residuals; refresh sums."""
    nr = r.shape[1]
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        rb = group_mean(pb.group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                w_eff[a, i] = wb if z <= k else wb * k / z
            else:
                w_eff[a, i] = 0.0
    clear_group_sums(c, pb, Sw, Swr)
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        g = pb.group[a]
        if g >= 0:
            for i in range(nr):
                wi = w_eff[a, i]
                if wi > 0.0:
                    Sw[g] += wi
                    Swr[g] += wi * r[a, i]


@inline_kernel
def huber_fixed_point(c: int, pb: KernelBody, A: np.ndarray, ranges: np.ndarray,
                      w_base: np.ndarray, w: np.ndarray, r: np.ndarray, Sw: np.ndarray,
                      Swr: np.ndarray, k: float) -> float:
    """The Huber objective at positions A: offsets are the w-weighted means of the IRLS
    fixed point, which three reweighting sweeps from the base weights settle."""
    copy_weights(c, pb, w_base, w)
    resid_comp(c, pb, A, ranges, w, r, Sw, Swr)
    for _ in range(3):
        huber_reweight(c, pb, r, w_base, w, Sw, Swr, k)
    return huber_objective(c, pb, r, w_base, Sw, Swr, k)


@kernel
def build_comp(c: int, pb: KernelBody, U: np.ndarray, ws: Workspace) -> int:
    """Projected normal equations of component c: ws.H = Jᵀ W P J, ws.g = Jᵀ W P r, at
    the current state (ws.A, ws.r, ws.w, ws.Sw, ws.Swr); also ws.E and ws.S.

    J is the full chain Jacobian ∂d/∂δ in tangent coordinates: the row of (agent a,
    anchor i) has the entries l_b n_ai·E[b, k] for every ancestor b of a (a included),
    n_ai the unit vector from anchor i to agent a. Returns m = 2·(agents in c).
    """
    A = ws.A
    E = ws.E
    H = ws.H
    g = ws.g
    S = ws.S
    jr = ws.jr
    jc = ws.jc
    nr = pb.anchors.shape[0]
    m = 2 * (pb.comp_ptr[c + 1] - pb.comp_ptr[c])
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        tangent_basis(U, pb.comp_agents[q], E)
    for p in range(m):
        g[p] = 0.0
        for s in range(m):
            H[p, s] = 0.0
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        k = pb.comp_groups[t]
        for p in range(m):
            S[k, p] = 0.0
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        gk = pb.group[a]
        rb = group_mean(gk, ws.Sw, ws.Swr)
        for i in range(nr):
            wi = ws.w[a, i]
            if wi <= 0.0:
                continue
            dx = A[a, 0] - pb.anchors[i, 0]
            dy = A[a, 1] - pb.anchors[i, 1]
            dz = A[a, 2] - pb.anchors[i, 2]
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dn > 0.0:
                dx /= dn
                dy /= dn
                dz /= dn
            nn = 0
            for t in range(pb.anc_ptr[a], pb.anc_ptr[a + 1]):
                b = pb.anc_idx[t]
                lb = pb.lengths[b]
                col = 2 * pb.loc[b]
                jr[nn] = lb * (dx * E[b, 0, 0] + dy * E[b, 0, 1] + dz * E[b, 0, 2])
                jc[nn] = col
                jr[nn + 1] = lb * (dx * E[b, 1, 0] + dy * E[b, 1, 1] + dz * E[b, 1, 2])
                jc[nn + 1] = col + 1
                nn += 2
            rp = wi * (ws.r[a, i] - rb)
            for p in range(nn):
                wj = wi * jr[p]
                cp = jc[p]
                g[cp] += jr[p] * rp
                for s in range(nn):
                    H[cp, jc[s]] += wj * jr[s]
                if gk >= 0:
                    S[gk, cp] += wj
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        k = pb.comp_groups[t]
        if ws.Sw[k] > 0.0:
            inv = 1.0 / ws.Sw[k]
            for p in range(m):
                sp = S[k, p] * inv
                if sp != 0.0:
                    for s in range(m):
                        H[p, s] -= sp * S[k, s]
    return m


@kernel
def chain_vectors(a: int, pb: KernelBody, E: np.ndarray, kv: np.ndarray,
                  kc: np.ndarray) -> int:
    """Columns of K_a = ∂A_a/∂δ (m per rad): kv[p] = l_b E[b, k] for each ancestor b of
    a (a included) and k = 0, 1, in component column kc[p]. Returns their number."""
    nn = 0
    for t in range(pb.anc_ptr[a], pb.anc_ptr[a + 1]):
        b = pb.anc_idx[t]
        lb = pb.lengths[b]
        for k in range(2):
            for x in range(3):
                kv[nn, x] = lb * E[b, k, x]
            kc[nn] = 2 * pb.loc[b] + k
            nn += 1
    return nn


@kernel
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


@kernel
def second_order_comp(c: int, pb: KernelBody, U: np.ndarray, ws: Workspace, m: int) -> None:
    """ws.Sn = Σ w (P r) ∇²d in tangent coordinates, so that H − Sn is the exact Hessian
    (½∇²) of the projected cost (P does not depend on the angles, so this is exact too).

    ∇²d_ai = K_aᵀ (I − n nᵀ) K_a / d_ai + Σ_b (n·∂²A_a/∂δ_b²): with the exponential map,
    ∂²u_b/∂δ_bk∂δ_bl = −u_b δ_kl, so the second sum is −l_b (n·u_b) on b's diagonal.
    Uses ws.E as left by :func:`build_comp` at the same U.
    """
    Sn = ws.Sn
    kv = ws.kv
    kc = ws.kc
    kn = ws.kn
    nr = pb.anchors.shape[0]
    for p in range(m):
        for q in range(m):
            Sn[p, q] = 0.0
    for q0 in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q0]
        rb = group_mean(pb.group[a], ws.Sw, ws.Swr)
        nn = chain_vectors(a, pb, ws.E, kv, kc)
        for i in range(nr):
            wi = ws.w[a, i]
            if wi <= 0.0:
                continue
            wr = wi * (ws.r[a, i] - rb)
            if wr == 0.0:
                continue
            dx, dy, dz, dn = anchor_direction(ws.A, a, pb.anchors, i)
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
            for t in range(pb.anc_ptr[a], pb.anc_ptr[a + 1]):
                b = pb.anc_idx[t]
                nu = dx * U[b, 0] + dy * U[b, 1] + dz * U[b, 2]
                v = -wr * pb.lengths[b] * nu
                cb = 2 * pb.loc[b]
                Sn[cb, cb] += v
                Sn[cb + 1, cb + 1] += v


@kernel
def accel_comp(c: int, pb: KernelBody, U: np.ndarray, ws: Workspace, dlt: np.ndarray,
               m: int, out: np.ndarray) -> None:
    """out = Jᵀ W P c, c the second directional derivative of the residuals along δ = dlt.

    Along the curve t ↦ exp(tδ), r(t) = r − tJδ + ½t²c + O(t³) with c_ai = −δᵀ∇²d_ai δ
    (∇²d as in :func:`second_order_comp`: |(I − nnᵀ)Kδ|²/d − Σ_b l_b (n·u_b)|δ_b|²), so
    a = H⁻¹ out is the geodesic acceleration (Transtrum & Sethna 2012) that cancels
    the second-order term of the step. Uses ws.E and ws.S as left by :func:`build_comp`.
    """
    kv = ws.kv
    kc = ws.kc
    Swc = ws.Swc
    nr = pb.anchors.shape[0]
    for p in range(m):
        out[p] = 0.0
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        Swc[pb.comp_groups[t]] = 0.0
    for q0 in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q0]
        gk = pb.group[a]
        nn = chain_vectors(a, pb, ws.E, kv, kc)
        vx = 0.0
        vy = 0.0
        vz = 0.0
        for p in range(nn):
            vx += kv[p, 0] * dlt[kc[p]]
            vy += kv[p, 1] * dlt[kc[p]]
            vz += kv[p, 2] * dlt[kc[p]]
        vv = vx * vx + vy * vy + vz * vz
        for i in range(nr):
            wi = ws.w[a, i]
            if wi <= 0.0:
                continue
            dx, dy, dz, dn = anchor_direction(ws.A, a, pb.anchors, i)
            if not dn > 0.0:
                continue
            vn = dx * vx + dy * vy + dz * vz
            curv = (vv - vn * vn) / dn
            for t in range(pb.anc_ptr[a], pb.anc_ptr[a + 1]):
                b = pb.anc_idx[t]
                cb = 2 * pb.loc[b]
                nu = dx * U[b, 0] + dy * U[b, 1] + dz * U[b, 2]
                curv -= pb.lengths[b] * nu * (dlt[cb] * dlt[cb] + dlt[cb + 1] * dlt[cb + 1])
            wc = -wi * curv
            for p in range(nn):
                out[kc[p]] += (dx * kv[p, 0] + dy * kv[p, 1] + dz * kv[p, 2]) * wc
            if gk >= 0:
                Swc[gk] += wc
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        k = pb.comp_groups[t]
        if ws.Sw[k] > 0.0:
            mean = Swc[k] / ws.Sw[k]
            for p in range(m):
                out[p] -= ws.S[k, p] * mean


@inline_kernel
def cholesky_factor(M: np.ndarray, m: int, floor: float, require_finite: bool) -> bool:
    """Unpivoted Cholesky factor of M[:m, :m] in its lower triangle, in place; False
    (M partly overwritten) at the first pivot not above ``floor`` (or not finite, with
    ``require_finite``)."""
    for j in range(m):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        if not (s > floor) or (require_finite and not math.isfinite(s)):
            return False
        d = math.sqrt(s)
        M[j, j] = d
        for i in range(j + 1, m):
            s2 = M[i, j]
            for k in range(j):
                s2 -= M[i, k] * M[j, k]
            M[i, j] = s2 / d
    return True


@kernel
def cholesky_solve(M: np.ndarray, m: int, b: np.ndarray, x: np.ndarray) -> bool:
    """Solve M x = b for SPD M (m×m, overwritten by its Cholesky factor); False if not PD."""
    if not cholesky_factor(M, m, 0.0, True):
        return False
    cholesky_resolve(M, m, b, x)
    return True


@kernel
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


@inline_kernel
def max_diag(H: np.ndarray, m: int) -> float:
    """Largest diagonal entry of H[:m, :m] (0 if none is positive)."""
    dmax = 0.0
    for p in range(m):
        if H[p, p] > dmax:
            dmax = H[p, p]
    return dmax
