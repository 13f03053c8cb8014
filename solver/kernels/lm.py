"""Levenberg–Marquardt / Newton iteration on one component, and its objective.

:func:`lm_comp` is the loop; each of its steps is a named helper below.

Speed: :func:`lm_comp` reads the records (``KernelBody``, ``Settings``, ``Workspace``)
into locals once, at its top, and its steps take those arrays, scalars and the small
``Component``/``Residuals`` views; numba then counts references only for the arrays a
step uses (why: :mod:`solver.kernels.common`). When the helpers took the whole records
instead, 25 % of a warm solve's CPU samples were ``NRT_incref``/``NRT_decref`` and a
warm arm solve cost 50.3–51.1 µs against 34.5–35.7 µs for the single-module kernels;
now 33.8–34.6 µs against 33.9–35.2 µs (CPU medians, alternated in one session;
``docs/solver.md``, "Speed and compilation").
"""

from __future__ import annotations

import math

import numpy as np

from solver.kernels.common import (
    ROBUST_HUBER,
    Component,
    KernelBody,
    Residuals,
    Settings,
    Workspace,
)
from solver.kernels.geometry import (
    accel_comp,
    build_comp,
    cholesky_resolve,
    cholesky_solve,
    component_of,
    copy_rows,
    cost_comp,
    exp_step,
    forward_comp,
    huber_fixed_point,
    huber_reweight,
    max_diag,
    resid_comp,
    second_order_comp,
)
from solver.kernels.jit import inline_kernel, kernel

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


@kernel
def take_trial(agents: np.ndarray, groups: np.ndarray, Ut: np.ndarray, At: np.ndarray,
               trial: Residuals, U: np.ndarray, A: np.ndarray, cur: Residuals) -> None:
    """Make the component's trial state (directions Ut, positions At, ``trial``) its
    current one (U, A, ``cur``); both share the weights."""
    rt, _wt, Swt, Swrt = trial
    r, _w, Sw, Swr = cur
    nr = r.shape[1]
    for a in agents:
        for x in range(3):
            U[a, x] = Ut[a, x]
            A[a, x] = At[a, x]
        for i in range(nr):
            r[a, i] = rt[a, i]
    for k in groups:
        Sw[k] = Swt[k]
        Swr[k] = Swrt[k]


@kernel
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


@inline_kernel
def damped_solve(H: np.ndarray, Sn: np.ndarray, g: np.ndarray, m: int, lam: float,
                 floor: float, use_newton: bool, Hd: np.ndarray,
                 dlt: np.ndarray) -> tuple[bool, bool]:
    """dlt from the Marquardt-damped system (M + λ diag H) δ = g, M = H − Sn (Newton,
    when ``use_newton`` and its damped form is positive definite) or H (Gauss-Newton);
    diag H is floored at ``floor``. Hd keeps the factor. Returns (solved, Newton used).
    """
    if use_newton:
        for p in range(m):
            for s in range(m):
                Hd[p, s] = H[p, s] - Sn[p, s]
            dp = H[p, p] if H[p, p] > floor else floor
            Hd[p, p] += lam * dp
        if cholesky_solve(Hd, m, g, dlt):
            return True, True
    for p in range(m):
        for s in range(m):
            Hd[p, s] = H[p, s]
        dp = H[p, p] if H[p, p] > floor else floor
        Hd[p, p] += lam * dp
    return cholesky_solve(Hd, m, g, dlt), False


@kernel
def step_norms(agents: np.ndarray, loc: np.ndarray, dlt: np.ndarray) -> tuple[float, float]:
    """(largest limb rotation of the step (rad), squared Euclidean norm of the step)."""
    step = 0.0
    nd2 = 0.0
    for a in agents:
        la = 2 * loc[a]
        sq = dlt[la] * dlt[la] + dlt[la + 1] * dlt[la + 1]
        nd2 += sq
        if sq > step:
            step = sq
    return math.sqrt(step), nd2


@kernel
def add_trusted_accel(acc: np.ndarray, dlt: np.ndarray, m: int, nd2: float) -> bool:
    """dlt += ½·acc when the geodesic acceleration is trusted (|acc|/(2|δ|) ≤
    ``ACCEL_MAX``, nd2 = |δ|²). Returns whether the step was corrected."""
    na2 = 0.0
    for p in range(m):
        na2 += acc[p] * acc[p]
    if na2 <= ACCEL_MAX * ACCEL_MAX * 4.0 * nd2:
        for p in range(m):
            dlt[p] += 0.5 * acc[p]
        return True
    return False


@kernel
def retract(agents: np.ndarray, loc: np.ndarray, U: np.ndarray, E: np.ndarray,
            dlt: np.ndarray, alpha: float, Ut: np.ndarray) -> None:
    """Ut = U ⊕ alpha·δ on the component's agents (the exponential map of each sphere).

    ``alpha`` = 1.0 is the full step exactly (1.0·x == x in IEEE arithmetic)."""
    for a in agents:
        la = 2 * loc[a]
        exp_step(U, a, E, alpha * dlt[la], alpha * dlt[la + 1], Ut)


@kernel
def nielsen_lambda(lam: float, cost: float, cost_t: float, pred: float) -> float:
    """Nielsen's λ after an accepted step: scaled by max(1/3, 1 − (2ρ − 1)³), ρ the ratio
    of the actual to the predicted decrease; at least 1e-12."""
    rho = (cost - cost_t) / pred if pred > 0.0 else 1.0
    f = 1.0 - (2.0 * rho - 1.0) ** 3
    lam *= f if f > 1.0 / 3.0 else 1.0 / 3.0
    if lam < 1e-12:
        lam = 1e-12
    return lam


@kernel
def contracted(step: float, prev_step: float, newton_pair: bool, step_tol: float) -> bool:
    """Converged by the contraction of two consecutive Newton steps (``CONTRACTION_MAX``)."""
    if newton_pair and prev_step > 0.0:
        ratio = step / prev_step
        if ratio < CONTRACTION_MAX and step * ratio * ratio * 10.0 < step_tol:
            return True
    return False


@kernel
def line_search_alpha(g: np.ndarray, dlt: np.ndarray, m: int, cost: float,
                      cost_t: float) -> tuple[bool, float]:
    """After a rejected step: the minimiser alpha (≥ 0.1) of the 1-D quadratic through
    F(0) = ``cost``, F'(0) = −2gᵀδ and F(δ) = ``cost_t`` along the same step. Returns
    (whether there is one: gᵀδ > 0 and ``cost_t`` finite, alpha)."""
    gd = 0.0
    for p in range(m):
        gd += g[p] * dlt[p]
    if not (gd > 0.0 and math.isfinite(cost_t)):
        return False, 0.0
    alpha = gd / (cost_t - cost + 2.0 * gd)  # ≤ 1/2 since cost_t ≥ cost
    if alpha < 0.1:
        alpha = 0.1
    return True, alpha


@kernel
def record_cost(trace: np.ndarray, it: int, cost: float) -> None:
    """trace[it − 1] = cost when the trace is that long (tests; empty in the solver)."""
    if it - 1 < trace.shape[0]:
        trace[it - 1] = cost


@kernel
def lm_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
            ws: Workspace, budget: int, trace: np.ndarray) -> tuple[int, bool]:
    """Up to ``budget`` LM iterations (linear solves) on component c, updating U in place.

    Marquardt damping (H + λ diag H) with Nielsen's λ update, so a poor start cannot
    diverge: a step is only taken when it lowers the cost. Converged when a rejected step
    rotates no limb by more than ``tol[0]`` rad (no step that small lowers the cost), or
    when an accepted, nearly undamped (λ ≤ LAM_CONVERGED) step does, or its predicted
    cost decrease (the Gauss-Newton decrement δᵀHδ, in χ² units: the step
    measured in standard deviations, squared) is below ``tol[1]``. Every step carries
    its geodesic acceleration (``GEODESIC_ACCEL``). A rejected step is
    retried once, in the same iteration, at the minimiser of the 1-D quadratic along it
    (``LINE_SEARCH``); λ grows either way. ``ws.lam_state[c, :]``
    holds (λ, ν) between chunked calls (λ ≤ 0: start afresh); the weights are
    ``ws.w_base``. ``trace`` (if longer than the budget) receives the cost after each
    iteration, for tests. Returns (iterations used, converged).

    One piece (≈ 110 lines) on purpose: the records are read into locals once, here, and
    the steps are leaf helpers taking those arrays (see :mod:`solver.kernels.common`); a
    helper that passed the state on to others would pay its arrays' reference counts per
    iteration. The normal equations are rebuilt lazily, at the top of the iteration
    after a state change (none after the last iteration).
    """
    tol, robust, huber_k = cfg.tol, cfg.robust, cfg.huber_k
    lam_state, w_base, A, Ut, At = ws.lam_state, ws.w_base, ws.A, ws.Ut, ws.At
    cur, trial = ws.cur, ws.trial
    E, H, g, S, jr, jc = ws.E, ws.H, ws.g, ws.S, ws.jr, ws.jc
    Sn, Hd, dlt = ws.Sn, ws.Hd, ws.dlt
    kv, kc, kn = ws.kv, ws.kc, ws.kn
    acc, Swc, acc_rhs = ws.acc, ws.Swc, ws.acc_rhs
    comp = component_of(pb, c)
    agents, groups, loc = comp.agents, comp.groups, comp.loc
    m = 2 * agents.shape[0]
    # the state at U from the base weights (Huber-reweighted if robust)
    copy_rows(agents, w_base, cur.w)
    forward_comp(comp, U, A)
    resid_comp(comp, A, ranges, cur)
    if robust == ROBUST_HUBER:
        huber_reweight(comp, cur, w_base, huber_k)
    cost = cost_comp(comp, cur)
    stale = True  # the normal equations are not those of the current state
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
        if stale:
            build_comp(comp, U, A, cur, E, H, g, S, jr, jc)
            stale = False
            sn_valid = False
        dmax = max_diag(H, m)
        if not (dmax > 0.0):
            conv = True  # no information at all: nothing can move
            break
        # Newton (exact Hessian H − Sn) when its damped form is positive definite, else
        # Gauss-Newton: quadratic convergence also on large-residual, weakly observable
        # frames, where plain GN crawls linearly.
        use_n = newton and it >= NEWTON_AFTER
        if use_n and not sn_valid:
            second_order_comp(comp, U, A, cur, E, m, Sn, kv, kc, kn)
            sn_valid = True
        ok, used_newton = damped_solve(H, Sn, g, m, lam, dmax * 1e-9, use_n, Hd, dlt)
        it += 1
        if not ok:
            lam *= nu
            nu *= 2.0
            record_cost(trace, it, cost)
            continue
        # Convergence is judged on the step δ itself (its size and its model decrease
        # 2δᵀg − δᵀHδ, χ² units): it measures the distance to the minimum, while the
        # acceleration's correction can shorten the move far from it.
        step, nd2 = step_norms(agents, loc, dlt)
        dec = model_decrease(H, Sn, g, dlt, m, used_newton)
        pred = dec  # the model decrease of the move actually taken
        if GEODESIC_ACCEL and nd2 > ACCEL_MIN_STEP * ACCEL_MIN_STEP:
            accel_comp(comp, U, A, cur, E, S, dlt, m, kv, kc, Swc, acc_rhs)
            cholesky_resolve(Hd, m, acc_rhs, acc)
            if add_trusted_accel(acc, dlt, m, nd2):
                pred = model_decrease(H, Sn, g, dlt, m, used_newton)
        retract(agents, loc, U, E, dlt, 1.0, Ut)
        forward_comp(comp, Ut, At)
        resid_comp(comp, At, ranges, trial)
        cost_t = cost_comp(comp, trial)
        full_step = math.isfinite(cost_t) and cost_t < cost
        if full_step:
            lam = nielsen_lambda(lam, cost, cost_t, pred)
            nu = 2.0
        else:
            prev_step = 0.0
            if step < tol[0]:
                lam *= nu
                nu *= 2.0
                record_cost(trace, it, cost)
                conv = True  # no step of this size lowers the cost: at the minimum
                break
            # The model overshot (curved valley, weakly observable frame). Before raising
            # λ, try the minimiser of the 1-D quadratic along the same step: one more
            # evaluation, no new linearisation, and it saves the run of rejected
            # iterations that doubling λ needs to reach that scale.
            if LINE_SEARCH:
                has_alpha, alpha = line_search_alpha(g, dlt, m, cost, cost_t)
                if has_alpha:
                    retract(agents, loc, U, E, dlt, alpha, Ut)
                    forward_comp(comp, Ut, At)
                    resid_comp(comp, At, ranges, trial)
                    cost_t = cost_comp(comp, trial)
            # λ grows either way: the undamped model was not trusted over the full step.
            lam *= nu
            nu *= 2.0
        if math.isfinite(cost_t) and cost_t < cost:  # the full or the line-search step
            take_trial(agents, groups, Ut, At, trial, U, A, cur)
            cost = cost_t
            if robust == ROBUST_HUBER:  # refresh the weights for the new residuals
                huber_reweight(comp, cur, w_base, huber_k)
                cost = cost_comp(comp, cur)
            stale = True
        record_cost(trace, it, cost)
        # Only a (nearly) undamped full step measures the distance to the minimum: after
        # rejections λ is large and an accepted step can be tiny far from it.
        if full_step and lam <= LAM_CONVERGED:
            if step < tol[0] or dec < tol[1]:
                conv = True
                break
            if contracted(step, prev_step, used_newton and prev_newton, tol[0]):
                conv = True
                break
            prev_step = step
            prev_newton = used_newton
        elif full_step:
            prev_step = 0.0
    lam_state[c, 0] = lam
    lam_state[c, 1] = nu
    return it, conv


@kernel
def objective(comp: Component, U: np.ndarray, ranges: np.ndarray, w_base: np.ndarray,
              At: np.ndarray, trial: Residuals, robust: int, huber_k: float) -> float:
    """The minimised objective of the component at U (σ-normalised; Huber loss if
    robust, ``robust`` and ``huber_k`` as in :class:`~solver.kernels.common.Settings`),
    evaluated in the trial arrays (At, ``trial``) so the current state is kept."""
    forward_comp(comp, U, At)
    if robust == ROBUST_HUBER:
        return huber_fixed_point(comp, At, ranges, trial, w_base, huber_k)
    probe = Residuals(trial.r, w_base, trial.Sw, trial.Swr)  # the base weights
    resid_comp(comp, At, ranges, probe)
    return cost_comp(comp, probe)


@inline_kernel
def objective_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                   ws: Workspace) -> float:
    """:func:`objective` of component c (for the frame-level kernels)."""
    w_base, At, trial = ws.w_base, ws.At, ws.trial
    robust, huber_k = cfg.robust, cfg.huber_k
    return objective(component_of(pb, c), U, ranges, w_base, At, trial, robust, huber_k)
