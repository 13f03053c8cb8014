"""Levenberg–Marquardt / Newton iteration on one component, and its objective.

:func:`lm_comp` is the loop; each of its steps is a named helper below.

Speed (measured, not yet fixed): the helpers take the whole ``KernelBody`` /
``Workspace`` named tuples, and numba increments and decrements the reference count of
every array in a tuple each time a function binds it, inlined or not (25 % of a warm
solve's CPU samples were ``NRT_incref``/``NRT_decref``; a helper reading one array costs
500 ns through a 30-array tuple, 14 ns given the array). Until the loops unpack the
fields they need once and call array-only helpers, a warm arm solve costs ≈ 50 µs
against 33 µs before the split (``docs/solver.md``, "Speed and compilation").
"""

from __future__ import annotations

import math

import numpy as np

from solver.kernels.common import ROBUST_HUBER, KernelBody, Settings, Workspace
from solver.kernels.geometry import (
    accel_comp,
    build_comp,
    cholesky_resolve,
    cholesky_solve,
    copy_weights,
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
def accept_trial(c: int, pb: KernelBody, U: np.ndarray, ws: Workspace, robust: int,
                 huber_k: float, cost_trial: float) -> float:
    """Make component c's trial state (ws.Ut, At, rt, Swt, Swrt) the current one (U, ws.A,
    r, Sw, Swr).

    Returns the cost of the new state: ``cost_trial`` as evaluated, or re-evaluated
    after the Huber weights were refreshed for the new residuals.
    """
    nr = pb.anchors.shape[0]
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        for x in range(3):
            U[a, x] = ws.Ut[a, x]
            ws.A[a, x] = ws.At[a, x]
        for i in range(nr):
            ws.r[a, i] = ws.rt[a, i]
    for t in range(pb.comp_gptr[c], pb.comp_gptr[c + 1]):
        k = pb.comp_groups[t]
        ws.Sw[k] = ws.Swt[k]
        ws.Swr[k] = ws.Swrt[k]
    if robust == ROBUST_HUBER:
        huber_reweight(c, pb, ws.r, ws.w_base, ws.w, ws.Sw, ws.Swr, huber_k)
        return cost_comp(c, pb, ws.r, ws.w, ws.Sw, ws.Swr)
    return cost_trial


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
def linearise(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
              ws: Workspace) -> tuple[float, int]:
    """State and normal equations of component c at U from the base weights (Huber-
    reweighted if robust). Returns (cost, m = number of parameters)."""
    copy_weights(c, pb, ws.w_base, ws.w)
    forward_comp(c, pb, U, ws.A)
    resid_comp(c, pb, ws.A, ranges, ws.w, ws.r, ws.Sw, ws.Swr)
    if cfg.robust == ROBUST_HUBER:
        huber_reweight(c, pb, ws.r, ws.w_base, ws.w, ws.Sw, ws.Swr, cfg.huber_k)
    cost = cost_comp(c, pb, ws.r, ws.w, ws.Sw, ws.Swr)
    m = build_comp(c, pb, U, ws)
    return cost, m


@inline_kernel
def damped_solve(ws: Workspace, m: int, lam: float, floor: float,
                 use_newton: bool) -> tuple[bool, bool]:
    """ws.dlt from the Marquardt-damped system (M + λ diag H) δ = g, M = H − Sn (Newton,
    when ``use_newton`` and its damped form is positive definite) or H (Gauss-Newton);
    diag H is floored at ``floor``. ws.Hd keeps the factor. Returns (solved, Newton used).
    """
    H = ws.H
    Hd = ws.Hd
    if use_newton:
        for p in range(m):
            for s in range(m):
                Hd[p, s] = H[p, s] - ws.Sn[p, s]
            dp = H[p, p] if H[p, p] > floor else floor
            Hd[p, p] += lam * dp
        if cholesky_solve(Hd, m, ws.g, ws.dlt):
            return True, True
    for p in range(m):
        for s in range(m):
            Hd[p, s] = H[p, s]
        dp = H[p, p] if H[p, p] > floor else floor
        Hd[p, p] += lam * dp
    return cholesky_solve(Hd, m, ws.g, ws.dlt), False


@inline_kernel
def step_norms(c: int, pb: KernelBody, dlt: np.ndarray) -> tuple[float, float]:
    """(largest limb rotation of the step (rad), squared Euclidean norm of the step)."""
    step = 0.0
    nd2 = 0.0
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        la = 2 * pb.loc[pb.comp_agents[q]]
        sq = dlt[la] * dlt[la] + dlt[la + 1] * dlt[la + 1]
        nd2 += sq
        if sq > step:
            step = sq
    return math.sqrt(step), nd2


@inline_kernel
def add_geodesic_accel(c: int, pb: KernelBody, U: np.ndarray, ws: Workspace, m: int,
                       nd2: float, newton: bool, dec: float) -> float:
    """Correct ws.dlt by half its geodesic acceleration when the step is long enough
    and the correction trusted (``ACCEL_MIN_STEP``, ``ACCEL_MAX``). Returns the model
    decrease of the move actually taken (``dec``, that of δ, if not corrected)."""
    if not (GEODESIC_ACCEL and nd2 > ACCEL_MIN_STEP * ACCEL_MIN_STEP):
        return dec
    dlt = ws.dlt
    acc = ws.acc
    accel_comp(c, pb, U, ws, dlt, m, ws.acc_rhs)
    cholesky_resolve(ws.Hd, m, ws.acc_rhs, acc)
    na2 = 0.0
    for p in range(m):
        na2 += acc[p] * acc[p]
    if na2 <= ACCEL_MAX * ACCEL_MAX * 4.0 * nd2:
        for p in range(m):
            dlt[p] += 0.5 * acc[p]
        return model_decrease(ws.H, ws.Sn, ws.g, dlt, m, newton)  # of the move
    return dec


@inline_kernel
def trial_cost(c: int, pb: KernelBody, U: np.ndarray, ranges: np.ndarray, ws: Workspace,
               alpha: float) -> float:
    """Trial state U ⊕ alpha·δ of component c in ws.Ut, At, rt, Swt, Swrt; its cost.

    ``alpha`` = 1.0 is the full step exactly (1.0·x == x in IEEE arithmetic)."""
    dlt = ws.dlt
    for q in range(pb.comp_ptr[c], pb.comp_ptr[c + 1]):
        a = pb.comp_agents[q]
        la = 2 * pb.loc[a]
        exp_step(U, a, ws.E, alpha * dlt[la], alpha * dlt[la + 1], ws.Ut)
    forward_comp(c, pb, ws.Ut, ws.At)
    resid_comp(c, pb, ws.At, ranges, ws.w, ws.rt, ws.Swt, ws.Swrt)
    return cost_comp(c, pb, ws.rt, ws.w, ws.Swt, ws.Swrt)


@inline_kernel
def nielsen_lambda(lam: float, cost: float, cost_t: float, pred: float) -> float:
    """Nielsen's λ after an accepted step: scaled by max(1/3, 1 − (2ρ − 1)³), ρ the ratio
    of the actual to the predicted decrease; at least 1e-12."""
    rho = (cost - cost_t) / pred if pred > 0.0 else 1.0
    f = 1.0 - (2.0 * rho - 1.0) ** 3
    lam *= f if f > 1.0 / 3.0 else 1.0 / 3.0
    if lam < 1e-12:
        lam = 1e-12
    return lam


@inline_kernel
def contracted(step: float, prev_step: float, newton_pair: bool, step_tol: float) -> bool:
    """Converged by the contraction of two consecutive Newton steps (``CONTRACTION_MAX``)."""
    if newton_pair and prev_step > 0.0:
        ratio = step / prev_step
        if ratio < CONTRACTION_MAX and step * ratio * ratio * 10.0 < step_tol:
            return True
    return False


@inline_kernel
def line_search(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                ws: Workspace, m: int, cost: float, cost_t: float) -> tuple[float, bool]:
    """After a rejected step: the minimiser of the 1-D quadratic through F(0),
    F'(0) = −2gᵀδ and F(δ) = ``cost_t`` along the same step, accepted if it lowers the
    cost. Returns (current cost, accepted)."""
    gd = 0.0
    for p in range(m):
        gd += ws.g[p] * ws.dlt[p]
    if not (gd > 0.0 and math.isfinite(cost_t)):
        return cost, False
    alpha = gd / (cost_t - cost + 2.0 * gd)  # ≤ 1/2 since cost_t ≥ cost
    if alpha < 0.1:
        alpha = 0.1
    cost_a = trial_cost(c, pb, U, ranges, ws, alpha)
    if math.isfinite(cost_a) and cost_a < cost:
        return accept_trial(c, pb, U, ws, cfg.robust, cfg.huber_k, cost_a), True
    return cost, False


@inline_kernel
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
    """
    tol = cfg.tol
    cost, m = linearise(c, pb, cfg, U, ranges, ws)
    # Newton only once GN has had NEWTON_AFTER iterations: far from the minimum the GN
    # model is the safer one; near it GN is only linear here (residual curvature against a
    # weakly determined direction), the exact Hessian quadratic.
    newton = tol[2] > 0.0
    sn_valid = False
    lam = ws.lam_state[c, 0]
    nu = ws.lam_state[c, 1]
    if not (lam > 0.0):
        lam = 1e-3
        nu = 2.0
    it = 0
    conv = False
    prev_step = 0.0  # the last accepted, nearly undamped step (0: none yet)
    prev_newton = False  # ... and whether it was an exact-Hessian step
    while it < budget:
        dmax = max_diag(ws.H, m)
        if not (dmax > 0.0):
            conv = True  # no information at all: nothing can move
            break
        # Newton (exact Hessian H − Sn) when its damped form is positive definite, else
        # Gauss-Newton: quadratic convergence also on large-residual, weakly observable
        # frames, where plain GN crawls linearly.
        use_n = newton and it >= NEWTON_AFTER
        if use_n and not sn_valid:
            second_order_comp(c, pb, U, ws, m)
            sn_valid = True
        ok, used_newton = damped_solve(ws, m, lam, dmax * 1e-9, use_n)
        it += 1
        if not ok:
            lam *= nu
            nu *= 2.0
            record_cost(trace, it, cost)
            continue
        # Convergence is judged on the step δ itself (its size and its model decrease
        # 2δᵀg − δᵀHδ, χ² units): it measures the distance to the minimum, while the
        # acceleration's correction can shorten the move far from it.
        step, nd2 = step_norms(c, pb, ws.dlt)
        dec = model_decrease(ws.H, ws.Sn, ws.g, ws.dlt, m, used_newton)
        pred = add_geodesic_accel(c, pb, U, ws, m, nd2, used_newton, dec)
        cost_t = trial_cost(c, pb, U, ranges, ws, 1.0)
        if math.isfinite(cost_t) and cost_t < cost:
            lam = nielsen_lambda(lam, cost, cost_t, pred)
            nu = 2.0
            cost = accept_trial(c, pb, U, ws, cfg.robust, cfg.huber_k, cost_t)
            record_cost(trace, it, cost)
            # Only a (nearly) undamped step measures the distance to the minimum: after
            # rejections λ is large and an accepted step can be tiny far from it.
            if lam <= LAM_CONVERGED:
                if step < tol[0] or dec < tol[1]:
                    conv = True
                    break
                if contracted(step, prev_step, used_newton and prev_newton, tol[0]):
                    conv = True
                    break
                prev_step = step
                prev_newton = used_newton
            else:
                prev_step = 0.0
            build_comp(c, pb, U, ws)
            sn_valid = False
            continue
        prev_step = 0.0
        if step < tol[0]:
            lam *= nu
            nu *= 2.0
            record_cost(trace, it, cost)
            conv = True  # no step of this size lowers the cost: at the minimum
            break
        # The model overshot (curved valley, weakly observable frame). Before raising λ,
        # try the minimiser of the 1-D quadratic along the same step: one more
        # evaluation, no new linearisation, and it saves the run of rejected iterations
        # that doubling λ needs to reach that scale.
        accepted = False
        if LINE_SEARCH:
            cost, accepted = line_search(c, pb, cfg, U, ranges, ws, m, cost, cost_t)
        # λ grows either way: the undamped model was not trusted over the full step.
        lam *= nu
        nu *= 2.0
        record_cost(trace, it, cost)
        if accepted:
            build_comp(c, pb, U, ws)
            sn_valid = False
    ws.lam_state[c, 0] = lam
    ws.lam_state[c, 1] = nu
    return it, conv


@kernel
def objective_comp(c: int, pb: KernelBody, cfg: Settings, U: np.ndarray, ranges: np.ndarray,
                   ws: Workspace) -> float:
    """The minimised objective of component c at U (σ-normalised; Huber loss if robust),
    evaluated in the trial arrays (ws.At, rt, Swt, Swrt) so the current state is kept."""
    forward_comp(c, pb, U, ws.At)
    if cfg.robust == ROBUST_HUBER:
        return huber_fixed_point(c, pb, ws.At, ranges, ws.w_base, ws.w, ws.rt, ws.Swt,
                                 ws.Swrt, cfg.huber_k)
    resid_comp(c, pb, ws.At, ranges, ws.w_base, ws.rt, ws.Swt, ws.Swrt)
    return cost_comp(c, pb, ws.rt, ws.w_base, ws.Swt, ws.Swrt)
