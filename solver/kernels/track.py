"""Compiled arithmetic of the tracker (:mod:`solver.track`): prediction and the robust
MAP update of one round, component by component, into preallocated arrays.

State of one component (agents linked by the kinematic chain or a clock group, as in
:func:`solver.production.pack_body`) with A agents and G clock groups, in this order:

* "positions" (n_p = 2A + G): each agent's direction error δ (2 coordinates in its
  tangent basis ``E[a]``, rad), then each group's range offset b (m);
* their rates (n_p): angular rate in the same basis (rad/s), offset rate (m/s).

The model is a nearly-constant-velocity one per coordinate: x' = x + Δt ẋ, with white
acceleration of spectral density q (rad²/s³ for angles, m²/s³ for offsets) scaled by an
adaptive factor per agent / group, plus white phase noise on each offset (m², per round).

Ranges only see the positions, so an update works in n_p dimensions: the prior's
position block is combined with the round's robustly weighted ranges in Gauss–Newton
steps (the iterated EKF), the rates follow by the prior's regression on the positions.

Robust weights (per range, each Gauss–Newton step): a two-component mixture, line of
sight N(e; 0, v) against non-line-of-sight, e = σ·z + bias with an exponential bias of
mean μ (the exponentially modified Gaussian), prior probability π(quality byte). The
weight is σ⁻² times the posterior probability γ of line of sight (EM's responsibility),
so a range that is too long for its prior and its neighbours is dropped as a
line-of-sight range, one that is short is never taken for NLOS (a positive bias cannot
make it short). The remaining 1 − γ keeps the NLOS component's information in the
update: the exponential bias matched by its moments (mean μ, variance μ²), i.e. the
range less μ with variance σ² + μ². That is little per range (1/600 of a line-of-sight
range's weight at the defaults) but what is left when the body blocks most links:
measured on ``uwb-sim --shadowing on`` (62 % of the paper arm's links blocked,
asynchronous, 3000 rounds), 15.8 / 16.7 × the bound against 22.4 / 24.0 without it;
the other scenarios of ``bench/bench_robust.py`` are unchanged or better.

Every function takes plain arrays and scalars: numba references every array of a
named tuple each time a function binds one (see ``solver/kernels/lm.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.kernels.finalize import inverse_from_cholesky, position_covariance
from solver.kernels.geometry import cholesky_factor, cholesky_resolve
from solver.kernels.jit import kernel

#: Any numpy array the kernels take (their dtypes are in the docstrings).
Arr = NDArray[Any]

#: Rounds a new track is "init" and not valid: a start from a single round may be in a
#: wrong basin (a cold start on the full body put a leg 1 m off with a good fit), and
#: the following rounds, whose single-round solves start from the track, confirm it or
#: restart it at their first disagreement.
CONFIRM_ROUNDS = 3
#: Track state of an agent by code, as :func:`outputs` writes it.
STATE_NAMES = ("none", "init", "tracking")
#: Most Gauss–Newton / reweighting steps per round and component.
MAX_STEPS = 4
#: Converged when no coordinate moves by more than this (rad or m) in a step: 1e-6 rad
#: moves a 0.3 m limb by 0.3 µm, a thousandth of the ranging noise.
STEP_TOL = 1e-6
#: An offset whose ranges' median residual exceeds this many σ of its prior is freed.
JUMP_GATE = 5.0
#: Variance of a median of n Gaussian values, in units of σ²/n (asymptotically π/2).
MEDIAN_VAR = 1.571
#: Variance given to a freed offset (m²): no constraint on any range.
FREE_OFFSET_VAR_M2 = 1.0
#: Variance given to the rate of an offset whose clock lost its continuity ((m/s)²):
#: the driver's rate is good to ≈ 1 ppb, 0.3 m/s.
FREE_OFFSET_RATE_VAR = 1.0
#: Components up to this many position coordinates invert by triangular solves, larger
#: ones through LAPACK (measured: the paper arm's 6 and a limb's 7-9 are faster without
#: the library call's overhead; the full body's one-group 33 is 7x faster with it).
SMALL_N = 12
#: A round's posterior covariance is scaled by its variance factor (weighted squared
#: residual per accepted range) when that exceeds the first, up to the second.
VARIANCE_FACTOR_MIN = 3.0
VARIANCE_FACTOR_MAX = 100.0
#: Added to the gate's covariance diagonal (m²): (0.1 mm)².
GATE_FLOOR_M2 = 1e-8
#: A rejected range whose prior probability of NLOS was below this surprised the track.
SUSPECT_PRIOR = 0.2
#: Responsibility below which a range counts as rejected (status counters).
REJECT_GAMMA = 0.5


# -- packed state ---------------------------------------------------------------------
# The tracker's arrays reach the two entry points packed into a few flat buffers: numba
# unboxes every array argument on each call (≈ 0.12 µs each), and 75 separate arrays
# were ≈ 9 µs of a round. Each slot below is a row (start, n0, n1, n2) of the layout
# array ``lay`` (unused trailing sizes 0); :class:`solver.track.Tracker` builds the
# buffers with :data:`SLOT_SHAPES` and keeps numpy views of them as its state, so the
# Python side and the kernels share the memory.

#: float state (buffer ``fs``): posterior, prediction, scales, last outputs, scratch
(F_U, F_E, F_W, F_B, F_BR, F_P, F_UP, F_EP, F_WP, F_BP, F_BRP, F_PP, F_SCALE_A, F_SCALE_G,
 F_POS, F_COV, F_NIS_A, F_ETA_A, F_NIS_G, F_ETA_G, F_COST, F_RAW_OFFSETS, F_STEPS,
 F_MASKED, F_PRIOR) = range(25)
#: integer state (buffer ``is_``)
I_USED, I_REJECTED, I_FINITE, I_SURPRISE, I_DISAGREE, I_AGE = range(25, 31)
#: the body's integer arrays (``solver.production.pack_body``) and settings (``ci``)
(C_COMP_PTR, C_COMP_AGENTS, C_COMP_GPTR, C_COMP_GROUPS, C_LOC, C_GLOCAL, C_PARENT, C_GROUP,
 C_ANC_PTR, C_ANC_IDX, C_COMP_OF, C_UNKNOWNS, C_SETTINGS) = range(31, 44)
#: the body's float arrays, the NLOS prior by quality byte and settings (``cf``)
K_ANCHORS, K_LENGTHS, K_BASE, K_NLOS_TABLE, K_SETTINGS = range(44, 49)
#: rows of ``lay``
N_SLOTS = 49
#: entries of the float settings slot
(S_PRIOR_GOOD, S_NLOS_MEAN, S_ADAPT_GAIN, S_ADAPT_MIN, S_ADAPT_MAX, S_GATE, S_MAX_STD,
 S_Q_ANGLE, S_Q_OFFSET, S_PHASE_VAR) = range(10)
#: entries of the integer settings slot
SI_REINIT_AFTER = 0
N_SETTINGS, N_INT_SETTINGS = 10, 1


def slot_shapes(na: int, nr: int, nb: int, nc: int, n2: int) -> dict[int, tuple[int, ...]]:
    """Shape of every state slot for ``na`` agents, ``nr`` anchors, ``nb`` clock groups
    (at least 1), ``nc`` components and ``n2`` state coordinates per component at most
    (the body's slots take the shapes of its packed arrays)."""
    return {
        F_U: (na, 3), F_E: (na, 2, 3), F_W: (na, 2), F_B: (nb,), F_BR: (nb,),
        F_P: (nc, n2, n2), F_UP: (na, 3), F_EP: (na, 2, 3), F_WP: (na, 2), F_BP: (nb,),
        F_BRP: (nb,), F_PP: (nc, n2, n2), F_SCALE_A: (na,), F_SCALE_G: (nb,),
        F_POS: (na, 3), F_COV: (na, 3, 3), F_NIS_A: (na,), F_ETA_A: (na,), F_NIS_G: (nb,),
        F_ETA_G: (nb,), F_COST: (nc,), F_RAW_OFFSETS: (nb,), F_STEPS: (nb,),
        F_MASKED: (na, nr), F_PRIOR: (na, nr),
        I_USED: (na,), I_REJECTED: (na, nr), I_FINITE: (na,), I_SURPRISE: (na,),
        I_DISAGREE: (nc,), I_AGE: (nc,),
        C_GLOCAL: (na,), C_COMP_OF: (na,), C_UNKNOWNS: (na,), C_SETTINGS: (N_INT_SETTINGS,),
        K_NLOS_TABLE: (256,), K_SETTINGS: (N_SETTINGS,),
    }


@kernel
def _v1(buf: Arr, row: Arr) -> Arr:
    """The slot of layout row ``row`` (a row of ``lay``) of ``buf`` as a 1-D view.
    (A row, not a slot number: numba would compile one copy per literal number.)"""
    return buf[row[0]:row[0] + row[1]]


@kernel
def _v2(buf: Arr, row: Arr) -> Arr:
    """The slot of layout row ``row`` of ``buf`` as a 2-D view."""
    return buf[row[0]:row[0] + row[1] * row[2]].reshape((row[1], row[2]))


@kernel
def _v3(buf: Arr, row: Arr) -> Arr:
    """The slot of layout row ``row`` of ``buf`` as a 3-D view."""
    n = row[1] * row[2] * row[3]
    return buf[row[0]:row[0] + n].reshape((row[1], row[2], row[3]))


@kernel
def _live_agents(live: Arr, comp_of: Arr) -> Arr:
    """Per agent: its component's track is live (``live`` per component)."""
    out = np.empty(comp_of.shape[0], dtype=np.bool_)
    for a in range(comp_of.shape[0]):
        out[a] = live[comp_of[a]]
    return out


@kernel
def _rotate_along(u: Arr, t: Arr, angle: float, out_u: Arr, e: Arr) -> None:
    """Move unit vector u by ``angle`` (rad) along the great circle towards tangent unit
    vector t; parallel-transport the basis ``e`` (2, 3) with it, so that rates in basis
    coordinates keep their meaning. Writes the new direction into ``out_u``."""
    ca = math.cos(angle)
    sa = math.sin(angle)
    # the rotation in the (u, t) plane: u -> ca u + sa t, t -> -sa u + ca t; vectors
    # orthogonal to both are fixed
    for i in range(2):
        eu = e[i, 0] * u[0] + e[i, 1] * u[1] + e[i, 2] * u[2]  # 0 for a tangent basis
        et = e[i, 0] * t[0] + e[i, 1] * t[1] + e[i, 2] * t[2]
        for c in range(3):
            perp = e[i, c] - eu * u[c] - et * t[c]
            e[i, c] = perp + eu * (ca * u[c] + sa * t[c]) + et * (-sa * u[c] + ca * t[c])
    for c in range(3):
        out_u[c] = ca * u[c] + sa * t[c]
    # re-orthonormalise against round-off (Gram–Schmidt in the new tangent plane)
    nu = math.sqrt(out_u[0] ** 2 + out_u[1] ** 2 + out_u[2] ** 2)
    for c in range(3):
        out_u[c] /= nu
    for i in range(2):
        d = e[i, 0] * out_u[0] + e[i, 1] * out_u[1] + e[i, 2] * out_u[2]
        for c in range(3):
            e[i, c] -= d * out_u[c]
        if i == 1:
            d = e[1, 0] * e[0, 0] + e[1, 1] * e[0, 1] + e[1, 2] * e[0, 2]
            for c in range(3):
                e[1, c] -= d * e[0, c]
        n = math.sqrt(e[i, 0] ** 2 + e[i, 1] ** 2 + e[i, 2] ** 2)
        for c in range(3):
            e[i, c] /= n


@kernel
def _move(u: Arr, e: Arr, d0: float, d1: float, out_u: Arr) -> None:
    """Direction u moved by the tangent vector d0 e0 + d1 e1 (geodesic, |d| rad), basis
    transported; ``u``/``e`` are read, ``out_u`` written, ``e`` updated in place."""
    n = math.sqrt(d0 * d0 + d1 * d1)
    if n < 1e-15:
        for c in range(3):
            out_u[c] = u[c]
        return
    t = np.empty(3)
    for c in range(3):
        t[c] = (d0 * e[0, c] + d1 * e[1, c]) / n
    _rotate_along(u, t, n, out_u, e)


@kernel
def _predict_state(dt: float, U: Arr, E: Arr, W: Arr, B: Arr, BR: Arr, P: Arr, steps: Arr,
        comp_ptr: Arr, comp_agents: Arr, comp_gptr: Arr, comp_groups: Arr, q_angle: float,
        q_offset: float, phase_var: float, scale_agent: Arr, scale_group: Arr, Up: Arr,
        Ep: Arr, Wp: Arr, Bp: Arr, BRp: Arr, Pp: Arr, live_agent: Arr, az: Arr,
        po: Arr) -> None:
    """The state moved on by ``dt`` seconds into the ``*p`` arrays (the inputs stay), and
    the predicted directions as azimuth ``az`` / polar ``po`` (rad; NaN for agents
    without a live track).

    ``steps`` (m, per group) are the driver's offset steps (``drivers.ranges``): the
    change of each group's offset that its clock implies, added to the prediction; a
    NaN step (the clock's continuity is broken) frees the offset and its rate.
    ``q_angle`` rad²/s³ and ``q_offset`` m²/s³ are the white-acceleration densities,
    multiplied by each agent's / group's adaptive ``scale_*``; ``phase_var`` (m²) is the
    white phase noise added to every offset's variance per round.
    """
    na = U.shape[0]
    for a in range(na):
        w0 = W[a, 0]
        w1 = W[a, 1]
        for r in range(E.shape[1]):
            for q in range(E.shape[2]):
                Ep[a, r, q] = E[a, r, q]
        Wp[a, 0] = w0
        Wp[a, 1] = w1
        _move(U[a], Ep[a], dt * w0, dt * w1, Up[a])
        if live_agent[a]:
            az[a] = math.atan2(Up[a, 1], Up[a, 0])
            po[a] = math.acos(min(1.0, max(-1.0, Up[a, 2])))
        else:
            az[a] = math.nan
            po[a] = math.nan
    for g in range(B.shape[0]):
        Bp[g] = B[g] + dt * BR[g]
        if math.isfinite(steps[g]):
            Bp[g] += steps[g]
        BRp[g] = BR[g]
    dt2 = dt * dt
    dt3 = dt2 * dt
    for c in range(comp_ptr.shape[0] - 1):
        na_c = comp_ptr[c + 1] - comp_ptr[c]
        ng_c = comp_gptr[c + 1] - comp_gptr[c]
        npos = 2 * na_c + ng_c
        for i in range(npos):
            for j in range(npos):
                pp = P[c, i, j]
                pv = P[c, i, npos + j]
                vp = P[c, npos + i, j]
                vv = P[c, npos + i, npos + j]
                Pp[c, i, j] = pp + dt * (pv + vp) + dt2 * vv
                Pp[c, i, npos + j] = pv + dt * vv
                Pp[c, npos + i, j] = vp + dt * vv
                Pp[c, npos + i, npos + j] = vv
        for i in range(npos):
            if i < 2 * na_c:
                q = q_angle * scale_agent[comp_agents[comp_ptr[c] + i // 2]]
                white = 0.0
            else:
                q = q_offset * scale_group[comp_groups[comp_gptr[c] + i - 2 * na_c]]
                white = phase_var
            Pp[c, i, i] += q * dt3 / 3.0 + white
            Pp[c, i, npos + i] += q * dt2 / 2.0
            Pp[c, npos + i, i] += q * dt2 / 2.0
            Pp[c, npos + i, npos + i] += q * dt
        for l in range(ng_c):
            if not math.isfinite(steps[comp_groups[comp_gptr[c] + l]]):
                i = 2 * na_c + l
                for j in range(2 * npos):
                    for k in (i, npos + i):
                        Pp[c, k, j] = 0.0
                        Pp[c, j, k] = 0.0
                Pp[c, i, i] = FREE_OFFSET_VAR_M2
                Pp[c, npos + i, npos + i] = FREE_OFFSET_RATE_VAR


@kernel
def predict(dt: float, fs: Arr, ci: Arr, cf: Arr, lay: Arr, live: Arr, az: Arr,
        po: Arr) -> None:
    """:func:`_predict_state` on the packed state (``fs``: the offset steps in slot
    :data:`F_STEPS`, the prediction into the ``*P`` slots) for the components whose
    track is ``live``; predicted angles into ``az``/``po`` (rad)."""
    comp_of = _v1(ci, lay[C_COMP_OF])
    live_agent = _live_agents(live, comp_of)
    st = _v1(cf, lay[K_SETTINGS])
    _predict_state(dt, _v2(fs, lay[F_U]), _v3(fs, lay[F_E]), _v2(fs, lay[F_W]),
                   _v1(fs, lay[F_B]), _v1(fs, lay[F_BR]), _v3(fs, lay[F_P]),
                   _v1(fs, lay[F_STEPS]), _v1(ci, lay[C_COMP_PTR]),
                   _v1(ci, lay[C_COMP_AGENTS]), _v1(ci, lay[C_COMP_GPTR]),
                   _v1(ci, lay[C_COMP_GROUPS]), st[S_Q_ANGLE], st[S_Q_OFFSET],
                   st[S_PHASE_VAR], _v1(fs, lay[F_SCALE_A]), _v1(fs, lay[F_SCALE_G]),
                   _v2(fs, lay[F_UP]), _v3(fs, lay[F_EP]), _v2(fs, lay[F_WP]),
                   _v1(fs, lay[F_BP]), _v1(fs, lay[F_BRP]), _v3(fs, lay[F_PP]), live_agent,
                   az, po)


@kernel
def _emg_pdf(e: float, sd: float, mu: float) -> float:
    """Density of sd·z + x, z standard normal, x exponential of mean mu (both > 0)."""
    lam = 1.0 / mu
    arg = (sd * sd * lam - e) / (math.sqrt(2.0) * sd)
    # erfc underflows far in the tail; the density is then ~0, which is the right limit
    return 0.5 * lam * math.exp(0.5 * sd * sd * lam * lam - lam * e) * math.erfc(arg) \
        if arg < 25.0 else 0.0


@kernel
def _los_gamma(e: float, v: float, prior_nlos: float, mu: float) -> float:
    """Posterior probability of line of sight for residual e (m), LOS variance v (m²)."""
    if prior_nlos <= 0.0:
        return 1.0
    sd = math.sqrt(v)
    p_los = math.exp(-0.5 * e * e / v) / (math.sqrt(2.0 * math.pi) * sd)
    p_nlos = _emg_pdf(e, sd, mu)
    num = (1.0 - prior_nlos) * p_los
    den = num + prior_nlos * p_nlos
    if not den > 0.0:
        # both densities underflowed: far out; the NLOS tail is the heavier one for e > 0
        return 0.0 if e > 0.0 else 1.0
    return num / den


@kernel
def los_weights(e: Arr, v: Arr, prior: Arr, mu: float, out: Arr) -> None:
    """:func:`_los_gamma` of every residual ``e`` (m) with variance ``v`` (m²) and prior
    probability of NLOS ``prior``, into ``out`` (same shape; for the calibration's
    bundle adjustment, :mod:`solver.calibrate`)."""
    for k in range(e.size):
        out.flat[k] = _los_gamma(e.flat[k], v.flat[k], prior.flat[k], mu)


@kernel
def _forward(c: int, comp_ptr: Arr, comp_agents: Arr, loc: Arr, parent: Arr, base: Arr,
        lengths: Arr, Up: Arr, Ep: Arr, dpos: Arr, u_it: Arr, pos: Arr, ju: Arr) -> None:
    """Directions, positions and direction Jacobians of component c at error state
    ``dpos`` (its first 2A entries are the agents' tangent coordinates); ``ju[a, i]`` is
    the derivative of agent a's direction along its i-th coordinate."""
    k0 = comp_ptr[c]
    for k in range(comp_ptr[c + 1] - k0):
        a = comp_agents[k0 + k]
        d0 = dpos[2 * k]
        d1 = dpos[2 * k + 1]
        # retraction u = normalise(ū + d0 e0 + d1 e1): its Jacobian is exact and cheap
        n2 = 0.0
        v = np.empty(3)
        for x in range(3):
            v[x] = Up[a, x] + d0 * Ep[a, 0, x] + d1 * Ep[a, 1, x]
            n2 += v[x] * v[x]
        n = math.sqrt(n2)
        for x in range(3):
            u_it[a, x] = v[x] / n
        for i in range(2):
            dot = 0.0
            for x in range(3):
                dot += u_it[a, x] * Ep[a, i, x]
            for x in range(3):
                ju[a, i, x] = (Ep[a, i, x] - dot * u_it[a, x]) / n
        p = parent[a]
        for x in range(3):
            b = base[a, x] if p < 0 else pos[p, x]
            pos[a, x] = b + lengths[a] * u_it[a, x]


@kernel
def _release_jumped_offsets(c: int, ranges: Arr, sigma: Arr, comp_ptr: Arr, comp_agents: Arr,
        comp_gptr: Arr, comp_groups: Arr, loc: Arr, glocal: Arr, parent: Arr, base: Arr,
        lengths: Arr, anchors: Arr, Up: Arr, Ep: Arr, Bp: Arr, Pp: Arr, dpos: Arr, u_it: Arr,
        pos: Arr, ju: Arr, M0: Arr) -> None:
    """Free each offset of component c whose ranges, at the predicted pose, all move
    together beyond what its prior allows (median residual over ``JUMP_GATE`` σ).

    The driver's offset steps (:func:`predict`) carry the offset across the jumps of its
    coarse reference; what is left to jump is the clock itself (a glitch the rate
    tracker has not yet seen, a step the driver could not give): the offset then starts
    afresh for the round instead of dragging every range of the group into rejection.
    """
    _forward(c, comp_ptr, comp_agents, loc, parent, base, lengths, Up, Ep, dpos,
             u_it, pos, ju)
    k0 = comp_ptr[c]
    na_c = comp_ptr[c + 1] - k0
    ng_c = comp_gptr[c + 1] - comp_gptr[c]
    npos = 2 * na_c + ng_c
    nr = anchors.shape[0]
    res = np.empty(na_c * nr)
    for l in range(ng_c):
        n = 0
        s_min = math.inf
        for k in range(na_c):
            a = comp_agents[k0 + k]
            if glocal[a] != l:
                continue
            for j in range(nr):
                z = ranges[a, j]
                if math.isfinite(z) and sigma[a, j] > 0.0:
                    dx = pos[a, 0] - anchors[j, 0]
                    dy = pos[a, 1] - anchors[j, 1]
                    dz = pos[a, 2] - anchors[j, 2]
                    res[n] = z - math.sqrt(dx * dx + dy * dy + dz * dz)
                    s_min = min(s_min, sigma[a, j])
                    n += 1
        if n == 0:
            continue
        i = 2 * na_c + l
        g_res = np.median(res[:n]) - Bp[comp_groups[comp_gptr[c] + l]]
        spread = math.sqrt(Pp[c, i, i] + s_min * s_min)
        if abs(g_res) > JUMP_GATE * spread:
            for j in range(2 * npos):
                if j != i:
                    Pp[c, i, j] = 0.0
                    Pp[c, j, i] = 0.0
            Pp[c, i, i] = FREE_OFFSET_VAR_M2
        # The first weights are judged with the offset at this robust estimate and its
        # own spread (a median's variance ≈ (π/2) σ²/n) instead of its prior, which may
        # be wide: a free offset would otherwise hide every outlier of its group.
        if Pp[c, i, i] > MEDIAN_VAR * s_min * s_min / n:
            dpos[i] = g_res
            for j in range(npos):
                M0[i, j] = 0.0
                M0[j, i] = 0.0
            M0[i, i] = MEDIAN_VAR * s_min * s_min / n


@kernel
def update(ranges: Arr, sigma: Arr, prior_nlos: Arr, nlos_mean_m: float, Up: Arr, Ep: Arr,
        Wp: Arr, Bp: Arr, BRp: Arr, Pp: Arr, comp_ptr: Arr, comp_agents: Arr, comp_gptr: Arr,
        comp_groups: Arr, loc: Arr, glocal: Arr, parent: Arr, group: Arr, anc_ptr: Arr,
        anc_idx: Arr, anchors: Arr, lengths: Arr, base: Arr, U: Arr, E: Arr, W: Arr, B: Arr,
        BR: Arr, P: Arr, pos_out: Arr, cov_out: Arr, n_used: Arr, rejected: Arr,
        nis_agent: Arr, eta_agent: Arr, nis_group: Arr, eta_group: Arr, comp_cost: Arr,
        surprise: Arr) -> None:
    """The robust MAP update of every component from the predicted ``*p`` state and the
    round's ``ranges`` (m, NaN = missing) with ``sigma`` (m) and per-range NLOS prior
    probabilities ``prior_nlos``.

    Writes the posterior state (U, E, W, B, BR, P), positions ``pos_out`` (m) and their
    covariance ``cov_out`` (m²), per agent the ranges used (responsibility ≥ ½, counted
    in ``n_used``; the others in ``rejected`` per range), the normalised correction of
    each agent / group (``nis_*``) with its expectation (``eta_*``), and per component
    the robust cost of its ranges (χ² units, ``comp_cost``).
    """
    na = Up.shape[0]
    nr = anchors.shape[0]
    nmax = P.shape[1] // 2
    nlos_var = nlos_mean_m * nlos_mean_m  # the exponential bias's variance
    M = np.empty((nmax, nmax))
    L = np.empty((nmax, nmax))
    Lp = np.empty((nmax, nmax))
    Linv = np.empty((nmax, nmax))  # scratch of inverse_from_cholesky
    Ppost = np.empty((nmax, nmax))
    rhs = np.empty(nmax)
    dpos = np.zeros(nmax)
    dnew = np.empty(nmax)
    u_it = np.empty((na, 3))
    pos = np.empty((na, 3))
    ju = np.empty((na, 2, 3))
    hidx = np.empty(nmax, dtype=np.int64)  # a range row's non-zero columns ...
    hval = np.empty(nmax)  # ... and values
    gam = np.ones((na, nr))
    gv = np.empty((nmax, nmax))  # the rates' regression on the positions, and scratch
    dd = np.empty((nmax, nmax))
    gd = np.empty((nmax, nmax))
    dvel = np.empty(nmax)
    info = np.empty((nmax, nmax))
    for a in range(na):
        n_used[a] = 0
    for c in range(comp_ptr.shape[0] - 1):
        k0 = comp_ptr[c]
        na_c = comp_ptr[c + 1] - k0
        ng_c = comp_gptr[c + 1] - comp_gptr[c]
        npos = 2 * na_c + ng_c
        for i in range(npos):
            dpos[i] = 0.0
            for j in range(npos):
                M[i, j] = Pp[c, i, j]
        _release_jumped_offsets(c, ranges, sigma, comp_ptr, comp_agents, comp_gptr,
                                comp_groups, loc,
                                glocal, parent, base, lengths, anchors, Up, Ep, Bp, Pp,
                                dpos, u_it, pos, ju, M)
        prior_pp = Pp[c, :npos, :npos].copy()
        for i in range(npos):
            for j in range(npos):
                L[i, j] = prior_pp[i, j]
        if not cholesky_factor(L, npos, 0.0, False):
            # a broken prior (should not happen): keep the prediction
            continue
        if npos <= SMALL_N:
            prior_pp_inv = np.empty((npos, npos))
            inverse_from_cholesky(L, npos, Linv, prior_pp_inv)
        else:
            # C order in both branches (LAPACK returns Fortran order): one array type
            prior_pp_inv = np.ascontiguousarray(np.linalg.inv(prior_pp))
        cost = 0.0
        for _ in range(MAX_STEPS):
            _forward(c, comp_ptr, comp_agents, loc, parent, base, lengths, Up, Ep, dpos,
                     u_it, pos, ju)
            # normal equations: (Λ + HᵀWH) δ = HᵀW (z − h(δᵢ) + H δᵢ)
            for i in range(npos):
                for j in range(npos):
                    Lp[i, j] = prior_pp_inv[i, j]
            for i in range(npos):
                rhs[i] = 0.0
            cost = 0.0
            for k in range(na_c):
                a = comp_agents[k0 + k]
                g = glocal[a]
                for j in range(nr):
                    z = ranges[a, j]
                    s = sigma[a, j]
                    if not (math.isfinite(z) and s > 0.0):
                        gam[a, j] = 0.0
                        continue
                    dx = pos[a, 0] - anchors[j, 0]
                    dy = pos[a, 1] - anchors[j, 1]
                    dz = pos[a, 2] - anchors[j, 2]
                    d = math.sqrt(dx * dx + dy * dy + dz * dz)
                    nx = dx / d
                    ny = dy / d
                    nz = dz / d
                    # the row's non-zeros: the angles of the agent's chain, its offset
                    nz_n = 0
                    pred = d
                    if g >= 0:
                        pred += Bp[group[a]] + dpos[2 * na_c + g]
                        hidx[0] = 2 * na_c + g
                        hval[0] = 1.0
                        nz_n = 1
                    for t in range(anc_ptr[a], anc_ptr[a + 1]):
                        m = anc_idx[t]
                        km = loc[m]
                        for i in range(2):
                            hidx[nz_n] = 2 * km + i
                            hval[nz_n] = lengths[m] * (nx * ju[m, i, 0] + ny * ju[m, i, 1]
                                                       + nz * ju[m, i, 2])
                            nz_n += 1
                    e = z - pred
                    # the residual's spread: noise plus the state's current uncertainty
                    hv = 0.0
                    hd = 0.0
                    for i in range(nz_n):
                        ii = hidx[i]
                        hd += hval[i] * dpos[ii]
                        for j2 in range(nz_n):
                            hv += hval[i] * M[ii, hidx[j2]] * hval[j2]
                    gm = _los_gamma(e, s * s + hv, prior_nlos[a, j], nlos_mean_m)
                    gam[a, j] = gm
                    w = gm / (s * s)
                    cost += w * e * e
                    wn = (1.0 - gm) / (s * s + nlos_var)
                    r = e + hd
                    # the LOS part pulls the residual to 0, the NLOS part to the bias
                    rw = w * r + wn * (r - nlos_mean_m)
                    wt = w + wn
                    for i in range(nz_n):
                        ii = hidx[i]
                        rhs[ii] += hval[i] * rw
                        wh = wt * hval[i]
                        for j2 in range(nz_n):
                            Lp[ii, hidx[j2]] += wh * hval[j2]
            if npos > SMALL_N:  # kept for the inverse (the factor overwrites Lp)
                for i in range(npos):
                    for j in range(npos):
                        info[i, j] = Lp[i, j]
            if not cholesky_factor(Lp, npos, 0.0, False):
                break
            cholesky_resolve(Lp, npos, rhs, dnew)
            if npos <= SMALL_N:
                inverse_from_cholesky(Lp, npos, Linv, M)
            else:
                inv = np.linalg.inv(info[:npos, :npos].copy())
                for i in range(npos):
                    for j in range(npos):
                        M[i, j] = inv[i, j]
            moved = 0.0
            for i in range(npos):
                moved = max(moved, abs(dnew[i] - dpos[i]))
                dpos[i] = dnew[i]
            if moved < STEP_TOL:
                break
        comp_cost[c] = cost
        # final geometry at the solution
        _forward(c, comp_ptr, comp_agents, loc, parent, base, lengths, Up, Ep, dpos,
                 u_it, pos, ju)
        # Variance factor: the accepted ranges' weighted squared residuals per accepted
        # range are ≈ 1 (a little less) when the model holds; with a handful of ranges
        # that ratio scatters by ±0.5, so only a ratio beyond VARIANCE_FACTOR_MIN counts.
        # Under heavy shadowing the ranges taken for line of sight scatter by
        # centimetres; the covariance is then scaled up by that factor, so the estimate
        # says how little it knows (and the next rounds lean on their ranges rather than
        # on a prior that did not hold).
        g_sum = 0.0
        for k in range(na_c):
            a = comp_agents[k0 + k]
            for j in range(nr):
                if math.isfinite(ranges[a, j]) and sigma[a, j] > 0.0:
                    g_sum += gam[a, j]
        factor = 1.0
        if g_sum > 0.0 and cost > VARIANCE_FACTOR_MIN * g_sum:
            factor = min(cost / g_sum, VARIANCE_FACTOR_MAX)
        for i in range(npos):
            for j in range(npos):
                Ppost[i, j] = factor * M[i, j]
        # the rates by regression on the positions: δv = P_vp P_pp⁻¹ δp, and
        # P⁺ = P − G (P_pp − P⁺_pp) Gᵀ with G = [I; P_vp P_pp⁻¹]. Loops, not '@': on
        # matrices of a few rows each BLAS call and its contiguous copies cost more
        # than the arithmetic.
        for i in range(npos):
            for j in range(npos):
                x = 0.0
                for k in range(npos):
                    x += Pp[c, npos + i, k] * prior_pp_inv[k, j]
                gv[i, j] = x
                dd[i, j] = prior_pp[i, j] - Ppost[i, j]
        for i in range(npos):
            for j in range(npos):
                x = 0.0
                for k in range(npos):
                    x += gv[i, k] * dd[k, j]
                gd[i, j] = x
        for i in range(npos):
            for j in range(npos):
                P[c, i, j] = prior_pp[i, j] - dd[i, j]
                x = 0.0
                y = 0.0
                for k in range(npos):
                    x += dd[i, k] * gv[j, k]
                    y += gd[i, k] * gv[j, k]
                pv = Pp[c, i, npos + j] - x
                P[c, i, npos + j] = pv
                P[c, npos + j, i] = pv
                P[c, npos + i, npos + j] = Pp[c, npos + i, npos + j] - y
        nfull = 2 * npos
        for i in range(nfull):  # symmetric against round-off
            for j in range(i):
                x = 0.5 * (P[c, i, j] + P[c, j, i])
                P[c, i, j] = x
                P[c, j, i] = x
        for i in range(npos):
            x = 0.0
            for k in range(npos):
                x += gv[i, k] * dpos[k]
            dvel[i] = x
        # normalised corrections against their expectation (adaptive process noise)
        # (the marginal prior of each agent's two angles: the inverse of its 2×2 block)
        for k in range(na_c):
            a = comp_agents[k0 + k]
            i0 = 2 * k
            p00 = Pp[c, i0, i0]
            p01 = Pp[c, i0, i0 + 1]
            p11 = Pp[c, i0 + 1, i0 + 1]
            det = p00 * p11 - p01 * p01
            if not det > 0.0:
                nis_agent[a] = 0.0
                eta_agent[a] = 0.0
                continue
            i00 = p11 / det
            i01 = -p01 / det
            i11 = p00 / det
            d0 = dpos[i0]
            d1 = dpos[i0 + 1]
            nis_agent[a] = d0 * d0 * i00 + 2.0 * d0 * d1 * i01 + d1 * d1 * i11
            eta_agent[a] = 2.0 - (i00 * Ppost[i0, i0] + 2.0 * i01 * Ppost[i0, i0 + 1]
                                  + i11 * Ppost[i0 + 1, i0 + 1])
        for l in range(ng_c):
            g = comp_groups[comp_gptr[c] + l]
            i0 = 2 * na_c + l
            nis_group[g] = dpos[i0] * dpos[i0] / Pp[c, i0, i0]
            eta_group[g] = 1.0 - Ppost[i0, i0] / Pp[c, i0, i0]
        # commit: directions moved, bases transported, rates updated
        for k in range(na_c):
            a = comp_agents[k0 + k]
            for r in range(E.shape[1]):
                for q in range(E.shape[2]):
                    E[a, r, q] = Ep[a, r, q]
            # the retraction normalise(ū + δ) the update used is the geodesic step of
            # length atan|δ| in the same direction: the committed direction is exactly
            # the one the positions were computed with
            d0 = dpos[2 * k]
            d1 = dpos[2 * k + 1]
            nd = math.sqrt(d0 * d0 + d1 * d1)
            sc = math.atan(nd) / nd if nd > 1e-12 else 1.0
            _move(Up[a], E[a], sc * d0, sc * d1, U[a])
            W[a, 0] = Wp[a, 0] + dvel[2 * k]
            W[a, 1] = Wp[a, 1] + dvel[2 * k + 1]
            for x in range(3):
                pos_out[a, x] = pos[a, x]
            surprise[a] = 0
            for j in range(nr):
                if gam[a, j] >= REJECT_GAMMA:
                    n_used[a] += 1
                elif math.isfinite(ranges[a, j]) and sigma[a, j] > 0.0:
                    rejected[a, j] += 1
                    if prior_nlos[a, j] < SUSPECT_PRIOR:
                        surprise[a] += 1
        for l in range(ng_c):
            g = comp_groups[comp_gptr[c] + l]
            B[g] = Bp[g] + dpos[2 * na_c + l]
            BR[g] = BRp[g] + dvel[2 * na_c + l]
        # position covariance K P_δδ Kᵀ over each agent's chain (ju has the layout of
        # a tangent basis: the derivative of the direction along each coordinate)
        for k in range(na_c):
            position_covariance(comp_agents[k0 + k], lengths, loc, anc_ptr, anc_idx, ju,
                                Ppost, cov_out)


@kernel
def agent_residuals(ranges: Arr, sigma: Arr, pos: Arr, group: Arr, offsets: Arr,
        anchors: Arr, out: Arr) -> None:
    """Per agent, the RMS of the range residuals z − ‖p − anchor‖ − b (m) of a solution
    with positions ``pos`` and group offsets ``offsets`` (NaN without ranges)."""
    for a in range(pos.shape[0]):
        g = group[a]
        b = offsets[g] if g >= 0 else 0.0
        s = 0.0
        n = 0
        for j in range(anchors.shape[0]):
            z = ranges[a, j]
            if math.isfinite(z) and sigma[a, j] > 0.0:
                dx = pos[a, 0] - anchors[j, 0]
                dy = pos[a, 1] - anchors[j, 1]
                dz = pos[a, 2] - anchors[j, 2]
                e = z - math.sqrt(dx * dx + dy * dy + dz * dz) - b
                s += e * e
                n += 1
        out[a] = math.sqrt(s / n) if n > 0 and math.isfinite(b) else math.nan


@kernel
def prepare(ranges: Arr, sigma: Arr, quality: Arr, has_quality: bool, nlos_table: Arr,
        prior_good: float, masked: Arr, prior: Arr, finite: Arr) -> None:
    """The ranges the update uses (``masked``: NaN where the quality byte says "not
    received"), each range's prior probability of NLOS from its quality byte, and per
    agent the number of usable ranges (``finite``)."""
    na, nr = ranges.shape
    for a in range(na):
        finite[a] = 0
        for j in range(nr):
            if has_quality:
                q = quality[a, j]
                masked[a, j] = ranges[a, j] if q > 0 else math.nan
                prior[a, j] = nlos_table[q]
            else:
                masked[a, j] = ranges[a, j]
                prior[a, j] = prior_good
            if math.isfinite(masked[a, j]) and sigma[a, j] > 0.0:
                finite[a] += 1


@kernel
def adapt(nis: Arr, eta: Arr, scale: Arr, gain: float, lo: float, hi: float) -> None:
    """Process-noise scales from normalised corrections: log s += gain (min(ν/η, 4) − 1)
    where η > 0.05 (a correction the data could make), within [lo, hi]."""
    for i in range(scale.shape[0]):
        if eta[i] > 0.05:
            r = min(nis[i] / eta[i], 4.0)
            scale[i] = min(max(scale[i] * math.exp(gain * (r - 1.0)), lo), hi)


@kernel
def _mahalanobis3(d: Arr, c: Arr) -> float:
    """dᵀ c⁻¹ d for a 3-vector and a 3×3 covariance (inf when c is singular)."""
    a = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a[i, j] = c[i, j]
    b = np.empty(3)
    if not cholesky_factor(a, 3, 0.0, False):
        return math.inf
    cholesky_resolve(a, 3, d, b)
    return d[0] * b[0] + d[1] * b[1] + d[2] * b[2]


@kernel
def check_lost(comp_ptr: Arr, comp_agents: Arr, live: Arr, disagree: Arr, age: Arr, used: Arr,
        surprise: Arr, raw_ok: bool, raw_valid: Arr, raw_pos: Arr, raw_cov: Arr, pos: Arr,
        cov: Arr, gate: float, reinit_after: int) -> None:
    """Per live component: a round of disagreement is one where more of its ranges were
    rejected although their quality byte looked like line of sight (``surprise``: prior
    below :data:`SUSPECT_PRIOR`) than were accepted — when the quality byte announces the
    rejections, a mostly shadowed round is expected, not a lost track — or where the raw
    solve (when ``raw_ok`` and valid for every agent of it) lies beyond ``gate`` (χ², 3
    dof per agent) of the track; after ``reinit_after`` in a row the component's track
    is dropped (``live`` False); a track younger than :data:`CONFIRM_ROUNDS` rounds
    (``age``) at its first."""
    d = np.empty(3)
    c3 = np.empty((3, 3))
    for c in range(comp_ptr.shape[0] - 1):
        if not live[c]:
            continue
        n_used = 0
        n_surprise = 0
        all_raw = raw_ok
        for t in range(comp_ptr[c], comp_ptr[c + 1]):
            a = comp_agents[t]
            n_used += used[a]
            n_surprise += surprise[a]
            all_raw = all_raw and raw_valid[a]
        bad = n_surprise > n_used
        if not bad and all_raw:
            for t in range(comp_ptr[c], comp_ptr[c + 1]):
                a = comp_agents[t]
                for x in range(3):
                    d[x] = raw_pos[a, x] - pos[a, x]
                    for y in range(3):
                        c3[x, y] = raw_cov[a, x, y] + cov[a, x, y]
                    # an agent next to its fixed joint moves on a sphere: its covariance
                    # is singular along the limb, and a failed factor is no disagreement
                    c3[x, x] += GATE_FLOOR_M2
                if _mahalanobis3(d, c3) > gate:
                    bad = True
                    break
        disagree[c] = disagree[c] + 1 if bad else 0
        # a track still being confirmed goes at its first disagreement
        if disagree[c] >= (1 if age[c] < CONFIRM_ROUNDS else reinit_after):
            live[c] = False


@kernel
def outputs(U: Arr, pos: Arr, cov: Arr, live_agent: Arr, max_std: float, n_used: Arr,
        finite: Arr, unknowns: Arr, comp_of: Arr, live: Arr, age: Arr, az: Arr, po: Arr,
        std: Arr, valid: Arr, coasting: Arr, rejected_now: Arr, state: Arr) -> None:
    """Per agent: angles of the tracked direction, position σ (√ trace, m), validity
    (a live track confirmed for :data:`CONFIRM_ROUNDS` rounds, with σ ≤ ``max_std``),
    coasting (fewer ranges accepted than unknowns)
    and the ranges rejected this round; NaN angles and σ for an agent without a track."""
    for c in range(live.shape[0]):
        if live[c]:
            age[c] += 1
    for a in range(U.shape[0]):
        c = comp_of[a]
        state[a] = 0 if not live_agent[a] else (1 if age[c] <= CONFIRM_ROUNDS else 2)
        if not live_agent[a]:
            pos[a, :] = math.nan
            cov[a, :, :] = math.nan
            az[a] = math.nan
            po[a] = math.nan
            std[a] = math.nan
            valid[a] = False
            coasting[a] = False
            rejected_now[a] = 0
            continue
        az[a] = math.atan2(U[a, 1], U[a, 0])
        po[a] = math.acos(min(1.0, max(-1.0, U[a, 2])))
        tr = cov[a, 0, 0] + cov[a, 1, 1] + cov[a, 2, 2]
        std[a] = math.sqrt(tr) if tr > 0.0 else 0.0
        valid[a] = std[a] <= max_std and age[c] > CONFIRM_ROUNDS
        coasting[a] = n_used[a] < unknowns[a]
        rejected_now[a] = finite[a] - n_used[a]


@kernel
def round_update(ranges: Arr, sigma: Arr, quality: Arr, has_quality: bool, raw_ok: bool,
        raw_valid: Arr, raw_pos: Arr, raw_cov: Arr, fs: Arr, is_: Arr, ci: Arr, cf: Arr,
        lay: Arr, live: Arr, pos_out: Arr, cov_out: Arr, az: Arr, po: Arr, valid: Arr,
        coasting: Arr, used_out: Arr, rejected_now: Arr, state: Arr, raw_res: Arr) -> int:
    """One round after the tracks were started, on the packed state (``fs``, ``is_``;
    the raw solve's offsets in slot :data:`F_RAW_OFFSETS`) and the packed body and
    settings (``ci``, ``cf``): :func:`prepare`, :func:`update`, :func:`adapt` (agents
    and groups), :func:`check_lost`, :func:`outputs` (into copies ``pos_out``/``cov_out``
    of the state's positions and covariances; ``used_out`` the ranges used per agent)
    and :func:`agent_residuals` of the raw solve, in one compiled call (each call from
    Python costs microseconds of argument handling). Returns the number of components
    whose track is live after the round."""
    st = _v1(cf, lay[K_SETTINGS])
    masked = _v2(fs, lay[F_MASKED])
    prior = _v2(fs, lay[F_PRIOR])
    finite = _v1(is_, lay[I_FINITE])
    n_used = _v1(is_, lay[I_USED])
    surprise = _v1(is_, lay[I_SURPRISE])
    age = _v1(is_, lay[I_AGE])
    pos = _v2(fs, lay[F_POS])
    cov = _v3(fs, lay[F_COV])
    U = _v2(fs, lay[F_U])
    comp_ptr = _v1(ci, lay[C_COMP_PTR])
    comp_agents = _v1(ci, lay[C_COMP_AGENTS])
    comp_of = _v1(ci, lay[C_COMP_OF])
    group = _v1(ci, lay[C_GROUP])
    anchors = _v2(cf, lay[K_ANCHORS])
    prepare(ranges, sigma, quality, has_quality, _v1(cf, lay[K_NLOS_TABLE]),
            st[S_PRIOR_GOOD], masked, prior, finite)
    update(masked, sigma, prior, st[S_NLOS_MEAN], _v2(fs, lay[F_UP]), _v3(fs, lay[F_EP]),
           _v2(fs, lay[F_WP]), _v1(fs, lay[F_BP]), _v1(fs, lay[F_BRP]), _v3(fs, lay[F_PP]),
           comp_ptr, comp_agents, _v1(ci, lay[C_COMP_GPTR]), _v1(ci, lay[C_COMP_GROUPS]),
           _v1(ci, lay[C_LOC]), _v1(ci, lay[C_GLOCAL]), _v1(ci, lay[C_PARENT]), group,
           _v1(ci, lay[C_ANC_PTR]), _v1(ci, lay[C_ANC_IDX]), anchors,
           _v1(cf, lay[K_LENGTHS]), _v2(cf, lay[K_BASE]), U, _v3(fs, lay[F_E]),
           _v2(fs, lay[F_W]), _v1(fs, lay[F_B]), _v1(fs, lay[F_BR]), _v3(fs, lay[F_P]), pos,
           cov, n_used, _v2(is_, lay[I_REJECTED]), _v1(fs, lay[F_NIS_A]),
           _v1(fs, lay[F_ETA_A]), _v1(fs, lay[F_NIS_G]), _v1(fs, lay[F_ETA_G]),
           _v1(fs, lay[F_COST]), surprise)
    gain = st[S_ADAPT_GAIN]
    if gain > 0.0:
        adapt(_v1(fs, lay[F_NIS_A]), _v1(fs, lay[F_ETA_A]), _v1(fs, lay[F_SCALE_A]), gain,
              st[S_ADAPT_MIN], st[S_ADAPT_MAX])
        adapt(_v1(fs, lay[F_NIS_G]), _v1(fs, lay[F_ETA_G]), _v1(fs, lay[F_SCALE_G]), gain,
              st[S_ADAPT_MIN], st[S_ADAPT_MAX])
    # the tracks alive in this round (one dropped by check_lost still published it)
    live_agent = _live_agents(live, comp_of)
    check_lost(comp_ptr, comp_agents, live, _v1(is_, lay[I_DISAGREE]), age, n_used,
               surprise, raw_ok, raw_valid, raw_pos, raw_cov, pos, cov, st[S_GATE],
               _v1(ci, lay[C_SETTINGS])[SI_REINIT_AFTER])
    # element loops, not array assignments: numba's array-to-array assignment carries
    # a shape check whose error message (string formatting) is compiled into every
    # kernel above this one (drivers.kernels.decoder._put says the same)
    for a in range(pos.shape[0]):
        used_out[a] = n_used[a]
        for i in range(pos.shape[1]):
            pos_out[a, i] = pos[a, i]
            for j in range(cov.shape[2]):
                cov_out[a, i, j] = cov[a, i, j]
    std = np.empty(comp_of.shape[0])
    outputs(U, pos_out, cov_out, live_agent, st[S_MAX_STD], n_used, finite,
            _v1(ci, lay[C_UNKNOWNS]), comp_of, live, age, az, po, std, valid, coasting,
            rejected_now, state)
    agent_residuals(masked, sigma, raw_pos, group, _v1(fs, lay[F_RAW_OFFSETS]), anchors,
                    raw_res)
    n_live = 0
    for c in range(live.shape[0]):
        n_live += live[c]
    return n_live
