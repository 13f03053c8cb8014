"""Model evaluation on one component: sphere geometry, kinematics, residuals, the
projected normal equations, second-order terms and the small dense solves.

Conventions (shared by every kernel module)
-------------------------------------------
* Each agent's limb direction is a unit vector ``U[a]`` (3,). A step ``δ_a ∈ R²`` lives
  in the tangent plane spanned by ``E[a, 0], E[a, 1]`` and is applied with the exponential
  map of the sphere, so there is no pole singularity.
* The body is split into *components* (:class:`~solver.kernels.common.KernelBody`):
  agents connected by the kinematic chain or a shared clock group, solved on their own.
  The model kernels take one component's view (:class:`~solver.kernels.common.Component`)
  and read its fields into locals at their top, like every kernel that takes a record
  (why: :mod:`solver.kernels.common`).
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

from solver.kernels.common import Component, KernelBody, Residuals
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
def component_of(pb: KernelBody, c: int) -> Component:
    """Component c's view of the packed body (:class:`~solver.kernels.common.Component`;
    slices, no copies)."""
    comp_ptr = pb.comp_ptr
    comp_gptr = pb.comp_gptr
    return Component(pb.comp_agents[comp_ptr[c]:comp_ptr[c + 1]],
                     pb.comp_groups[comp_gptr[c]:comp_gptr[c + 1]], pb.group, pb.anchors,
                     pb.parent, pb.lengths, pb.base, pb.loc, pb.anc_ptr, pb.anc_idx)


@kernel
def forward_comp(comp: Component, U: np.ndarray, A: np.ndarray) -> None:
    """Positions A (m) of the component's agents (parents first, so one pass)."""
    agents = comp.agents
    parent = comp.parent
    lengths = comp.lengths
    base = comp.base
    for a in agents:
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


@kernel
def copy_rows(agents: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
    """dst[a] = src[a] for the given agents (e.g. the base weights before Huber
    reweighting, or a component's directions)."""
    for a in agents:
        for i in range(src.shape[1]):
            dst[a, i] = src[a, i]


@kernel
def clear_group_sums(groups: np.ndarray, Sw: np.ndarray, Swr: np.ndarray) -> None:
    """Zero the per-group sums of the given clock groups."""
    for k in groups:
        Sw[k] = 0.0
        Swr[k] = 0.0


@kernel
def resid_comp(comp: Component, A: np.ndarray, ranges: np.ndarray, res: Residuals) -> None:
    """Residuals res.r = d̂ − d (m, 0 where res.w = 0) of the component's agents at the
    positions A, and the per-group sums res.Sw = Σw, res.Swr = Σw·r."""
    agents = comp.agents
    groups = comp.groups
    group = comp.group
    anchors = comp.anchors
    r, w, Sw, Swr = res
    nr = anchors.shape[0]
    clear_group_sums(groups, Sw, Swr)
    for a in agents:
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


@kernel
def group_mean(g: int, Sw: np.ndarray, Swr: np.ndarray) -> float:
    """Weighted mean residual of group g (its eliminated offset, m); 0 for no group/data."""
    if g < 0:
        return 0.0
    if Sw[g] > 0.0:
        return Swr[g] / Sw[g]
    return 0.0


@kernel
def cost_comp(comp: Component, res: Residuals) -> float:
    """Projected weighted cost rᵀ W P r of the component (dimensionless)."""
    agents = comp.agents
    group = comp.group
    r, w, Sw, Swr = res
    nr = r.shape[1]
    s = 0.0
    for a in agents:
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wi = w[a, i]
            if wi > 0.0:
                e = r[a, i] - rb
                s += wi * e * e
    return s


@kernel
def huber_objective(comp: Component, res: Residuals, w_base: np.ndarray, k: float) -> float:
    """Σ ρ_k(z) with z the standardised projected residual (base weights w_base); ρ = z²
    inside ±k, 2k|z|−k² out."""
    agents = comp.agents
    group = comp.group
    r, _w, Sw, Swr = res
    nr = r.shape[1]
    s = 0.0
    for a in agents:
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                s += z * z if z <= k else 2.0 * k * z - k * k
    return s


@kernel
def huber_reweight(comp: Component, res: Residuals, w_base: np.ndarray, k: float) -> None:
    """IRLS: res.w = w_base·min(1, k/|z|) from the current projected residuals; the
    group sums are refreshed."""
    agents = comp.agents
    groups = comp.groups
    group = comp.group
    r, w_eff, Sw, Swr = res
    nr = r.shape[1]
    for a in agents:
        rb = group_mean(group[a], Sw, Swr)
        for i in range(nr):
            wb = w_base[a, i]
            if wb > 0.0:
                z = abs(r[a, i] - rb) * math.sqrt(wb)
                w_eff[a, i] = wb if z <= k else wb * k / z
            else:
                w_eff[a, i] = 0.0
    clear_group_sums(groups, Sw, Swr)
    for a in agents:
        g = group[a]
        if g >= 0:
            for i in range(nr):
                wi = w_eff[a, i]
                if wi > 0.0:
                    Sw[g] += wi
                    Swr[g] += wi * r[a, i]


@inline_kernel
def huber_fixed_point(comp: Component, A: np.ndarray, ranges: np.ndarray, res: Residuals,
                      w_base: np.ndarray, k: float) -> float:
    """The Huber objective at positions A, evaluated in ``res`` (weights included): offsets
    are the weighted means of the IRLS fixed point, which three reweighting sweeps from
    the base weights settle."""
    copy_rows(comp.agents, w_base, res.w)
    resid_comp(comp, A, ranges, res)
    for _ in range(3):
        huber_reweight(comp, res, w_base, k)
    return huber_objective(comp, res, w_base, k)


@kernel
def build_comp(comp: Component, U: np.ndarray, A: np.ndarray, res: Residuals, E: np.ndarray,
               H: np.ndarray, g: np.ndarray, S: np.ndarray, jr: np.ndarray,
               jc: np.ndarray) -> int:
    """Projected normal equations of the component: H = Jᵀ W P J, g = Jᵀ W P r at the
    state (U, A, res); also the tangent bases E and the per-group Σ w J rows S. jr, jc:
    scratch for one Jacobian row's non-zeros (2·depth).

    J is the full chain Jacobian ∂d/∂δ in tangent coordinates: the row of (agent a,
    anchor i) has the entries l_b n_ai·E[b, k] for every ancestor b of a (a included),
    n_ai the unit vector from anchor i to agent a. Returns m = 2·(agents in the component).
    """
    agents, groups, group, anchors, _parent, lengths, _base, loc, anc_ptr, anc_idx = comp
    r, w, Sw, Swr = res
    nr = anchors.shape[0]
    m = 2 * agents.shape[0]
    for a in agents:
        tangent_basis(U, a, E)
    for p in range(m):
        g[p] = 0.0
        for s in range(m):
            H[p, s] = 0.0
    for k in groups:
        for p in range(m):
            S[k, p] = 0.0
    for a in agents:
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
    for k in groups:
        if Sw[k] > 0.0:
            inv = 1.0 / Sw[k]
            for p in range(m):
                sp = S[k, p] * inv
                if sp != 0.0:
                    for s in range(m):
                        H[p, s] -= sp * S[k, s]
    return m


@kernel
def chain_vectors(a: int, lengths: np.ndarray, loc: np.ndarray, anc_ptr: np.ndarray,
                  anc_idx: np.ndarray, E: np.ndarray, kv: np.ndarray, kc: np.ndarray) -> int:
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
def second_order_comp(comp: Component, U: np.ndarray, A: np.ndarray, res: Residuals,
                      E: np.ndarray, m: int, Sn: np.ndarray, kv: np.ndarray, kc: np.ndarray,
                      kn: np.ndarray) -> None:
    """Sn = Σ w (P r) ∇²d in tangent coordinates, so that H − Sn is the exact Hessian
    (½∇²) of the projected cost (P does not depend on the angles, so this is exact too).
    kv, kc, kn: scratch for one chain's tangent vectors (:func:`chain_vectors`).

    ∇²d_ai = K_aᵀ (I − n nᵀ) K_a / d_ai + Σ_b (n·∂²A_a/∂δ_b²): with the exponential map,
    ∂²u_b/∂δ_bk∂δ_bl = −u_b δ_kl, so the second sum is −l_b (n·u_b) on b's diagonal.
    Uses E as left by :func:`build_comp` at the same state.
    """
    agents, _groups, group, anchors, _parent, lengths, _base, loc, anc_ptr, anc_idx = comp
    r, w, Sw, Swr = res
    nr = anchors.shape[0]
    for p in range(m):
        for q in range(m):
            Sn[p, q] = 0.0
    for a in agents:
        rb = group_mean(group[a], Sw, Swr)
        nn = chain_vectors(a, lengths, loc, anc_ptr, anc_idx, E, kv, kc)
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


@kernel
def accel_comp(comp: Component, U: np.ndarray, A: np.ndarray, res: Residuals, E: np.ndarray,
               S: np.ndarray, dlt: np.ndarray, m: int, kv: np.ndarray, kc: np.ndarray,
               Swc: np.ndarray, out: np.ndarray) -> None:
    """out = Jᵀ W P c, c the second directional derivative of the residuals along δ = dlt.
    kv, kc: scratch of :func:`chain_vectors`; Swc: scratch for the per-group Σ w·c.

    Along the curve t ↦ exp(tδ), r(t) = r − tJδ + ½t²c + O(t³) with c_ai = −δᵀ∇²d_ai δ
    (∇²d as in :func:`second_order_comp`: |(I − nnᵀ)Kδ|²/d − Σ_b l_b (n·u_b)|δ_b|²), so
    a = H⁻¹ out is the geodesic acceleration (Transtrum & Sethna 2012) that cancels
    the second-order term of the step. Uses E and S as left by :func:`build_comp`.
    """
    agents, groups, group, anchors, _parent, lengths, _base, loc, anc_ptr, anc_idx = comp
    w = res.w
    Sw = res.Sw
    nr = anchors.shape[0]
    for p in range(m):
        out[p] = 0.0
    for k in groups:
        Swc[k] = 0.0
    for a in agents:
        gk = group[a]
        nn = chain_vectors(a, lengths, loc, anc_ptr, anc_idx, E, kv, kc)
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
    for k in groups:
        if Sw[k] > 0.0:
            mean = Swc[k] / Sw[k]
            for p in range(m):
                out[p] -= S[k, p] * mean


@kernel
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


@kernel
def max_diag(H: np.ndarray, m: int) -> float:
    """Largest diagonal entry of H[:m, :m] (0 if none is positive)."""
    dmax = 0.0
    for p in range(m):
        if H[p, p] > dmax:
            dmax = H[p, p]
    return dmax
