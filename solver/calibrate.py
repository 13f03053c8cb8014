"""Self-calibration: the wearer's body from the ranges of whole sessions.

A sparse bundle adjustment over every round of one or more captures:

* **Local unknowns** of round t: each agent's limb direction (a unit vector, moved by two
  coordinates δ in a tangent basis, so no pole singularity) and each clock group's range
  offset b (m). Round t's ranges see only its own locals.
* **Global unknowns** θ (the body), in this order: limb lengths (m), anchor positions
  (m, 3 per anchor), receive delays per anchor and transmit delays per agent (ticks).
* **Model** of range (agent j, anchor i): ‖A_j − R_i‖ + m_tick·(rx_i − rx_i⁰) +
  m_tick·(tx_j − tx_j⁰) + b_g(j), with A_j on the kinematic chain (``solver.kinematics``)
  and rx⁰, tx⁰ the nominal delays the driver already removed (``drivers.ranges``).
* **Method**: Gauss–Newton with Levenberg–Marquardt damping on the normal equations,
  each round's locals eliminated by the Schur complement (a dense solve of at most
  2·agents + groups unknowns per round, vectorised over rounds), so one step costs
  O(rounds) and the reduced system has only the body's size.
* **Robust weights**: each range's weight is σ⁻² times its posterior probability of line
  of sight under the tracker's mixture (the exponentially modified Gaussian,
  ``solver.kernels.track._los_gamma``; prior from the quality byte,
  :meth:`solver.track.TrackerSettings.nlos_prior_table`), re-computed every outer
  iteration (EM). The nominal body may be centimetres off, which that mixture would read
  as NLOS; the line-of-sight width therefore starts wide and is annealed down to σ
  (:attr:`CalibrationSettings.anneal`).
* **Gauge**: the frame is the nominal body's: the fixed joints stay where they are
  (they hold the origin), and the rotation about them, which ranges cannot see, is held
  by a weak isotropic prior of the anchors on their nominal positions, whose minimum over
  rotations is the least-squares (Procrustes) alignment with the nominal anchors; it is
  then removed from the estimate exactly (the final solve moves only in the observable
  subspace). Weak priors on every parameter keep the first iterations well-posed.
* **Identifiability**: the Fisher information of the body (the Schur complement at the
  solution, data only) is analysed in units of :attr:`CalibrationSettings.resolution`:
  eigen-directions the session determines worse than one unit (σ > resolution) are weak;
  the final solve keeps the nominal value along them. With per-agent clocks every
  transmit delay and the common part of the receive delays are absorbed by the offsets;
  in synchronous sessions a common receive delay trades against a common transmit delay.

Units: SI (m, s, rad); delays in ticks; ``m_per_tick`` (the driver's metres per tick)
is given by the caller, since the solver does not import the driver.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import null_space
from scipy.stats import chi2

from solver.body import ANCHOR_CLOCK, Body
from solver.errors import SolverError
from solver.kernels.track import los_weights as _los_weights
from solver.track import TrackerSettings

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Parameter kinds, in the order of θ.
KINDS = ("length", "anchor", "rx_delay", "tx_delay")
#: How much of the accepted share of ranges the projection of the final solve may cost
#: (see ``_solve_in``): a projection along weak directions changes the fit by far less.
PROJECTION_SLACK = 0.02
#: Unit of each kind (the report's).
UNITS = {"length": "m", "anchor": "m", "rx_delay": "ticks", "tx_delay": "ticks"}
#: Verdicts per parameter.
CHANGED, KEPT_UNOBSERVABLE, KEPT_NOISE = "changed", "kept: unobservable", "kept: within noise"


class CalibrationError(SolverError):
    """The data cannot calibrate the body (too few usable rounds, nothing converged);
    the message says why."""


@dataclass(frozen=True)
class CalibrationSettings:
    """Settings of :func:`calibrate`.

    Attributes:
        anneal: line-of-sight width of the robust weights as multiples of σ, one outer
            (EM) iteration each, while only the delays move (stage 1).
        geometry_anneal: the same for stage 2 (every parameter); its last value is
            repeated until convergence.
        max_outer: outer iterations at the last annealing value, at most.
        inner: Gauss–Newton steps per outer iteration, at most.
        tol: convergence: relative decrease of the cost below this and no global
            parameter moving by more than ``tol`` × its resolution.
        prior_sigma: weak prior standard deviation per kind (m, m, ticks, ticks), around
            the nominal body (gauge and conditioning only).
        resolution: per kind, the σ above which a direction counts as not determined
            (m, m, ticks, ticks).
        change_sigmas: a parameter whose change is within this many σ is kept.
        restart_width: from this robust width (multiples of σ) on, rounds with ranges
            rejected against their quality byte are solved again from cold.
        tracker: the robust-weight model (NLOS prior from quality, excess mean).
        chunk: rounds per vectorised block (memory: chunk × ranges × parameters).
    """

    anneal: tuple[float, ...] = (30.0, 12.0, 5.0, 2.5, 1.0)
    geometry_anneal: tuple[float, ...] = (5.0, 2.5, 1.0)
    max_outer: int = 8
    inner: int = 6
    tol: float = 1e-4
    prior_sigma: tuple[float, float, float, float] = (0.03, 0.02, 50.0, 50.0)
    resolution: tuple[float, float, float, float] = (0.01, 0.01, 10.0, 10.0)
    change_sigmas: float = 1.0
    restart_width: float = 5.0
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    chunk: int = 1024


@dataclass(frozen=True)
class CalibrationData:
    """The rounds to calibrate from, in body agent order.

    ``ranges_m``: (T, n_agents, n_anchors) pseudo-ranges as the driver made them with the
    nominal delays, NaN where missing; ``quality``: same shape, uint8 quality bytes;
    ``directions``: (T, n_agents, 3) initial limb directions (unit vectors, e.g. the
    tracker's with the nominal body); ``offsets_m``: (T, n_groups) initial offsets or
    None (then each group's median residual).
    """

    ranges_m: FloatArray
    quality: NDArray[np.uint8]
    directions: FloatArray
    offsets_m: FloatArray | None = None

    @property
    def n_rounds(self) -> int:
        """Number of rounds."""
        return int(self.ranges_m.shape[0])


@dataclass(frozen=True)
class Parameter:
    """One body parameter: ``name`` (e.g. ``elbow.length_m``, ``R1.position_m[x]``,
    ``R1.rx_delay_ticks``), ``kind`` (:data:`KINDS`), ``unit``, ``nominal``, the
    ``estimate`` the session supports, its 1σ ``sigma`` (0 when the session says nothing
    along it: kept), the ``value`` written and the ``verdict``."""

    name: str
    kind: str
    unit: str
    nominal: float
    estimate: float
    sigma: float
    value: float
    verdict: str

    @property
    def change(self) -> float:
        """Value written minus nominal."""
        return self.value - self.nominal


@dataclass(frozen=True)
class WeakDirection:
    """A combination of parameters the session did not determine: ``loadings`` (name ->
    coefficient, in units of the resolution, the largest first), its σ in resolution
    units (inf when unobservable), and the ``advice`` on what would determine it."""

    loadings: dict[str, float]
    sigma_units: float
    advice: str


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` found.

    Attributes:
        body: the calibrated body (the nominal one with the written values).
        parameters: every parameter, in θ order.
        weak: the combinations kept at nominal.
        gauge: what fixes the frame (text).
        covariance: of the estimates (P × P, θ order, units of each parameter), 0 along
            the weak and gauge directions.
        correlations: the strongest correlations, (name, name, ρ), strongest first.
        weights: robust-weight statistics (mean weight, share rejected, per anchor).
        residual_rms_before_m, residual_rms_after_m: RMS of the accepted ranges'
            residuals (line-of-sight weight ≥ ½) with the nominal body (offsets and
            directions refitted) and with the calibrated one, m.
        variance_factor: weighted χ² per degree of freedom at the solution (σ scaled by
            its root when above 1).
        rounds: rounds used; iterations: Gauss–Newton steps taken; converged.
    """

    body: Body
    parameters: tuple[Parameter, ...]
    weak: tuple[WeakDirection, ...]
    gauge: str
    covariance: FloatArray
    correlations: tuple[tuple[str, str, float], ...]
    weights: dict[str, Any]
    residual_rms_before_m: float
    residual_rms_after_m: float
    variance_factor: float
    rounds: int
    iterations: int
    converged: bool


class BundleModel:
    """The range model of a body over many rounds, with its analytic Jacobians.

    Args:
        body: the nominal body (structure, nominal values, σ).
        m_per_tick: metres per tick (``drivers.protocol.M_PER_TICK``).
    """

    def __init__(self, body: Body, m_per_tick: float) -> None:
        self.body = body
        self.m_per_tick = float(m_per_tick)
        na, nr, ng = body.n_agents, body.n_anchors, body.n_groups
        self.na, self.nr, self.ng = na, nr, ng
        self.n_local = 2 * na + ng
        self.n_global = na + 3 * nr + nr + na
        self.anc = body.ancestors.astype(np.float64)  # (na, na): anc[j, k]
        self.base = body.base_points
        self.parent = body.parent_index
        gm = np.zeros((na, ng))
        for j, g in enumerate(body.group_index):
            if g >= 0:
                gm[j, g] = 1.0
        self.group_matrix = gm
        self.nominal = np.concatenate([
            body.lengths, body.anchor_positions.ravel(),
            [a.rx_delay_ticks for a in body.anchors], [a.tx_delay_ticks for a in body.agents]])
        self.kinds = np.array(["length"] * na + ["anchor"] * (3 * nr) + ["rx_delay"] * nr
                              + ["tx_delay"] * na)
        names = [f"{a.name}.length_m" for a in body.agents]
        names += [f"{a.name}.position_m[{c}]" for a in body.anchors for c in "xyz"]
        names += [f"{a.name}.rx_delay_ticks" for a in body.anchors]
        names += [f"{a.name}.tx_delay_ticks" for a in body.agents]
        self.names = tuple(names)
        s = slice
        self.sl_len = s(0, na)
        self.sl_anc = s(na, na + 3 * nr)
        self.sl_rx = s(na + 3 * nr, na + 4 * nr)
        self.sl_tx = s(na + 4 * nr, na + 4 * nr + na)

    def unpack(self, theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray,
                                                  FloatArray]:
        """(lengths, anchors (nr, 3), rx delays, tx delays) of θ."""
        return (theta[self.sl_len], theta[self.sl_anc].reshape(self.nr, 3),
                theta[self.sl_rx], theta[self.sl_tx])

    def body_of(self, theta: FloatArray) -> Body:
        """The nominal body with the values of θ (everything else unchanged)."""
        lengths, anchors, rx, tx = self.unpack(theta)
        b = self.body
        return replace(
            b,
            anchors=tuple(replace(a, position_m=(float(anchors[i, 0]), float(anchors[i, 1]),
                                                 float(anchors[i, 2])),
                                  rx_delay_ticks=float(rx[i]))
                          for i, a in enumerate(b.anchors)),
            agents=tuple(replace(a, length_m=float(lengths[j]), tx_delay_ticks=float(tx[j]))
                         for j, a in enumerate(b.agents)))

    def positions(self, theta: FloatArray, u: FloatArray) -> FloatArray:
        """Agent positions (T, na, 3) for directions u (T, na, 3), m."""
        lengths = theta[self.sl_len]
        pos = np.empty_like(u)
        for j in range(self.na):
            p = int(self.parent[j])
            base = self.base[j] if p < 0 else pos[:, p]
            pos[:, j] = base + lengths[j] * u[:, j]
        return pos

    def predict(self, theta: FloatArray, u: FloatArray, b: FloatArray) -> FloatArray:
        """Modelled ranges (T, na, nr), m, for directions u (T, na, 3), offsets b (T, ng)."""
        _, anchors, rx, tx = self.unpack(theta)
        pos = self.positions(theta, u)
        d = np.linalg.norm(pos[:, :, None, :] - anchors[None, None], axis=-1)
        delay = self.m_per_tick * ((rx - self.nominal[self.sl_rx])[None, :]
                                   + (tx - self.nominal[self.sl_tx])[:, None])
        return np.asarray(d + delay[None] + (b @ self.group_matrix.T)[:, :, None])

    def jacobians(self, theta: FloatArray, u: FloatArray, basis: FloatArray,
                  with_global: bool = True) -> tuple[FloatArray, FloatArray]:
        """∂ranges/∂locals (T, m, L) and ∂ranges/∂θ (T, m, P), rows agent-major (the
        second an empty (T, m, 0) array unless ``with_global``).

        Locals: per agent two tangent coordinates along ``basis`` (T, na, 2, 3) (the
        direction moves as u + δ₀ e₀ + δ₁ e₁, renormalised), then the offsets.
        """
        na, nr = self.na, self.nr
        lengths, anchors, _, _ = self.unpack(theta)
        t = u.shape[0]
        pos = self.positions(theta, u)
        diff = pos[:, :, None, :] - anchors[None, None]
        e = diff / np.linalg.norm(diff, axis=-1, keepdims=True)  # (T, na, nr, 3)
        le = basis * lengths[None, :, None, None]  # (T, na, 2, 3)
        jl = np.zeros((t, na, nr, self.n_local))
        ja = np.einsum("tjix,tkcx->tjikc", e, le) * self.anc[None, :, None, :, None]
        jl[..., :2 * na] = ja.reshape(t, na, nr, 2 * na)
        jl[..., 2 * na:] = self.group_matrix[None, :, None, :]
        m = na * nr
        if not with_global:
            return jl.reshape(t, m, self.n_local), np.zeros((t, m, 0))
        jg = np.zeros((t, na, nr, self.n_global))
        jg[..., self.sl_len] = np.einsum("tjix,tkx->tjik", e, u) * self.anc[None, :, None, :]
        janc = jg[..., self.sl_anc].reshape(t, na, nr, nr, 3)
        idx = np.arange(nr)
        janc[:, :, idx, idx, :] = -e
        jg[..., self.sl_anc] = janc.reshape(t, na, nr, 3 * nr)
        rx0 = self.sl_rx.start
        tx0 = self.sl_tx.start
        jg[:, :, idx, rx0 + idx] = self.m_per_tick
        jg[:, np.arange(na), :, tx0 + np.arange(na)] = self.m_per_tick
        return jl.reshape(t, m, self.n_local), jg.reshape(t, m, self.n_global)


def tangent_bases(u: FloatArray) -> FloatArray:
    """Orthonormal bases (…, 2, 3) of the planes orthogonal to unit vectors u (…, 3)."""
    ax = np.argmin(np.abs(u), axis=-1)
    k = np.zeros_like(u)
    np.put_along_axis(k, ax[..., None], 1.0, axis=-1)
    e0 = k - np.take_along_axis(u, ax[..., None], axis=-1) * u
    e0 /= np.linalg.norm(e0, axis=-1, keepdims=True)
    e1 = np.cross(u, e0)
    return np.stack([e0, e1], axis=-2)


class _State:
    """Locals of every round and the body, with the fixed per-range data."""

    def __init__(self, model: BundleModel, data: CalibrationData, theta: FloatArray) -> None:
        self.model = model
        self.rho = np.ascontiguousarray(data.ranges_m, dtype=np.float64)
        t = self.rho.shape[0]
        self.finite = np.isfinite(self.rho)
        self.rho0 = np.where(self.finite, self.rho, 0.0)
        self.quality = np.ascontiguousarray(data.quality, dtype=np.uint8)
        sig = model.body.sigma_matrix
        self.inv_var = np.broadcast_to(1.0 / sig ** 2, self.rho.shape).copy()
        self.var = np.broadcast_to(sig ** 2, self.rho.shape).copy()
        u = np.asarray(data.directions, dtype=np.float64)
        self.u = u / np.linalg.norm(u, axis=-1, keepdims=True)
        self.theta = theta.copy()
        if data.offsets_m is not None and model.ng:
            self.b = np.nan_to_num(np.asarray(data.offsets_m, dtype=np.float64))
        else:
            self.b = np.zeros((t, model.ng))
        self.refit_offsets()

    def refit_offsets(self) -> None:
        """Each group's offset at the median of its ranges' residuals (robust start)."""
        m = self.model
        if not m.ng:
            return
        pred = m.predict(self.theta, self.u, np.zeros_like(self.b))
        res = np.where(self.finite, self.rho0 - pred, np.nan)
        for g in range(m.ng):
            rows = np.flatnonzero(m.group_matrix[:, g])
            med = np.nanmedian(res[:, rows, :].reshape(res.shape[0], -1), axis=1)
            self.b[:, g] = np.nan_to_num(med)

    def residuals(self, theta: FloatArray, u: FloatArray, b: FloatArray,
                  rows: slice = slice(None)) -> FloatArray:
        """ρ − model (T, na, nr) of the rounds ``rows`` (u and b are theirs), 0 where
        missing."""
        return np.where(self.finite[rows], self.rho0[rows] - self.model.predict(theta, u, b),
                        0.0)


def _cost(res: FloatArray, w: FloatArray, theta: FloatArray, prior_w: FloatArray | None,
          nominal: FloatArray) -> float:
    c = float(np.sum(w * res * res))
    if prior_w is not None:
        c += float(np.sum(prior_w * (theta - nominal) ** 2))
    return c


def _normal_equations(st: _State, w: FloatArray, lam: float, chunk: int
                      ) -> tuple[FloatArray, FloatArray, list[tuple[FloatArray, FloatArray,
                                                                    FloatArray]]]:
    """The reduced (Schur-complement) system S Δθ = g of the weighted problem (data
    only) and, per chunk, what back-substitution needs: (H_ll⁻¹ g_l, H_ll⁻¹ H_lg, basis).
    ``lam`` damps the locals' blocks (Levenberg–Marquardt)."""
    m = st.model
    p = m.n_global
    s = np.zeros((p, p))
    g = np.zeros(p)
    back = []
    t = st.rho.shape[0]
    for a in range(0, t, chunk):
        sl = slice(a, min(a + chunk, t))
        basis = tangent_bases(st.u[sl])
        jl, jg = m.jacobians(st.theta, st.u[sl], basis)
        res = st.residuals(st.theta, st.u[sl], st.b[sl], sl).reshape(jl.shape[0], -1)
        ww = w[sl].reshape(jl.shape[0], -1)
        jlw = jl * ww[:, :, None]
        hll = np.einsum("tmi,tmj->tij", jlw, jl)
        diag = np.einsum("tii->ti", hll)
        # a round whose ranges are all rejected has no information: the ridge keeps its
        # block regular (its locals then do not move)
        ridge = 1e-9 * np.maximum(diag.max(axis=1, keepdims=True), 1.0)
        hll[:, np.arange(m.n_local), np.arange(m.n_local)] += lam * diag + ridge
        hlg = np.einsum("tmi,tmp->tip", jlw, jg)
        gl = np.einsum("tmi,tm->ti", jlw, res)
        rhs = np.concatenate([hlg, gl[:, :, None]], axis=2)
        x = np.linalg.solve(hll, rhs)
        x_g, x_l = x[:, :, :p], x[:, :, p]
        jgw = jg * ww[:, :, None]
        s += np.einsum("tmp,tmq->pq", jgw, jg) - np.einsum("tlp,tlq->pq", hlg, x_g)
        g += np.einsum("tmp,tm->p", jgw, res) - np.einsum("tlp,tl->p", hlg, x_l)
        back.append((x_l, x_g, basis))
    return s, g, back


def _apply(st: _State, dtheta: FloatArray, back: list[tuple[FloatArray, FloatArray,
                                                           FloatArray]],
           chunk: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Candidate (θ, u, b) after the global step ``dtheta``."""
    m = st.model
    na = m.na
    u = np.empty_like(st.u)
    b = st.b.copy()
    for k, (x_l, x_g, basis) in enumerate(back):
        sl = slice(k * chunk, k * chunk + x_l.shape[0])
        dl = x_l - x_g @ dtheta
        d = dl[:, :2 * na].reshape(-1, na, 2)
        v = st.u[sl] + np.einsum("tjc,tjcx->tjx", d, basis)
        u[sl] = v / np.linalg.norm(v, axis=-1, keepdims=True)
        b[sl] += dl[:, 2 * na:]
    return st.theta + dtheta, u, b


def _weights(st: _State, settings: CalibrationSettings, scale: float,
             prior_nlos: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(weights σ⁻²·γ, γ) at the current state, line-of-sight std ``scale``·σ."""
    res = st.residuals(st.theta, st.u, st.b)
    gamma = np.empty_like(res)
    _los_weights(np.ascontiguousarray(res), np.ascontiguousarray(st.var * scale * scale),
                 np.ascontiguousarray(np.where(st.finite, prior_nlos, 0.0)),
                 settings.tracker.nlos_mean_m, gamma)
    gamma = np.where(st.finite, gamma, 0.0)
    return gamma * st.inv_var / (scale * scale), gamma


def _solve_global(s: FloatArray, g: FloatArray, prior_w: FloatArray | None,
                  theta: FloatArray, nominal: FloatArray, lam: float,
                  subspace: FloatArray | None) -> FloatArray:
    if subspace is not None and subspace.shape[1] == 0:
        return np.zeros_like(theta)
    a = s.copy()
    rhs = g.copy()
    if prior_w is not None:
        a += np.diag(prior_w)
        rhs -= prior_w * (theta - nominal)
    if subspace is not None:
        a = subspace.T @ a @ subspace
        rhs = subspace.T @ rhs
    a[np.diag_indices_from(a)] += lam * np.diag(a) + 1e-12 * max(float(np.max(np.diag(a))), 1.0)
    step = np.linalg.solve(a, rhs)
    return np.asarray(step if subspace is None else subspace @ step, dtype=np.float64)


def _gauss_newton(st: _State, w: FloatArray, settings: CalibrationSettings,
                  prior_w: FloatArray | None, subspace: FloatArray | None,
                  res_scale: FloatArray) -> tuple[int, float]:
    """Up to ``settings.inner`` damped steps at fixed weights; returns (steps, cost)."""
    m = st.model
    lam = 1e-3
    cost = _cost(st.residuals(st.theta, st.u, st.b), w, st.theta, prior_w, m.nominal)
    steps = 0
    for _ in range(settings.inner):
        s, g, back = _normal_equations(st, w, lam, settings.chunk)
        accepted = False
        for _try in range(8):
            dtheta = _solve_global(s, g, prior_w, st.theta, m.nominal, lam, subspace)
            theta, u, b = _apply(st, dtheta, back, settings.chunk)
            new = _cost(st.residuals(theta, u, b), w, theta, prior_w, m.nominal)
            if new <= cost:
                accepted = True
                break
            lam *= 4.0
            s, g, back = _normal_equations(st, w, lam, settings.chunk)
        if not accepted:
            break
        steps += 1
        st.theta, st.u, st.b = theta, u, b
        rel = (cost - new) / max(cost, 1e-300)
        cost = new
        lam = max(lam / 3.0, 1e-7)
        if rel < settings.tol and np.max(np.abs(dtheta) / res_scale) < settings.tol:
            break
    return steps, cost


def _rotation_generators(model: BundleModel, theta: FloatArray) -> FloatArray:
    """Columns (P, 3): θ's change under an infinitesimal rotation about the origin (the
    fixed joint) about x, y, z at θ: anchors move by ω × R; lengths and delays do not."""
    g = np.zeros((model.n_global, 3))
    anchors = theta[model.sl_anc].reshape(model.nr, 3)
    for k in range(3):
        axis = np.zeros(3)
        axis[k] = 1.0
        g[model.sl_anc, k] = np.cross(axis, anchors).ravel()
    return g


def calibrate(body: Body, data: CalibrationData | Sequence[CalibrationData],
              m_per_tick: float, settings: CalibrationSettings | None = None,
              progress: Callable[[str], None] | None = None,
              start: Body | None = None) -> CalibrationResult:
    """Estimate the body from the rounds of one or more sessions (module docstring).

    Args:
        body: the nominal body (the one the ranges were converted and tracked with).
        data: the rounds (several sessions are concatenated: the body is common, every
            round has its own locals).
        m_per_tick: metres per tick of the delays.
        settings: method settings.
        progress: called with one line per outer iteration.
        start: where the body's iterations start (same structure as ``body``; default
            ``body``); the gauge and the kept values stay ``body``'s.

    Raises:
        CalibrationError: fewer rounds than body parameters, or inconsistent shapes.
    """
    cs = settings or CalibrationSettings()
    say = progress or (lambda _line: None)
    parts = [data] if isinstance(data, CalibrationData) else list(data)
    if not parts:
        raise CalibrationError("no rounds to calibrate from")
    shape = (body.n_agents, body.n_anchors)
    for p in parts:
        if p.ranges_m.shape[1:] != shape or p.directions.shape[1:] != (body.n_agents, 3):
            raise CalibrationError(f"rounds of shape {p.ranges_m.shape[1:]} do not fit body "
                                   f"{body.name} ({shape[0]} agents × {shape[1]} anchors)")
    joined = CalibrationData(
        ranges_m=np.concatenate([p.ranges_m for p in parts]),
        quality=np.concatenate([p.quality for p in parts]),
        directions=np.concatenate([p.directions for p in parts]),
        offsets_m=(np.concatenate([p.offsets_m for p in parts])
                   if all(p.offsets_m is not None for p in parts) else None))
    model = BundleModel(body, m_per_tick)
    if joined.n_rounds < 2 * model.n_global:
        raise CalibrationError(f"{joined.n_rounds} usable rounds; at least {2 * model.n_global} "
                               f"are needed for the {model.n_global} parameters of {body.name}")
    kind_index = {k: i for i, k in enumerate(KINDS)}
    kidx = np.array([kind_index[k] for k in model.kinds])
    prior_w = 1.0 / np.asarray(cs.prior_sigma)[kidx] ** 2
    res_scale = np.asarray(cs.resolution)[kidx]
    table = cs.tracker.nlos_prior_table()
    prior_nlos = table[np.asarray(joined.quality, dtype=np.int64)]
    st = _State(model, joined, model.nominal if start is None
                else BundleModel(start, m_per_tick).nominal)
    # before: the nominal body with the locals refitted (body fixed)
    iterations = 0
    zero_space = np.zeros((model.n_global, 0))
    for scale in cs.anneal:
        w, gamma = _weights(st, cs, scale, prior_nlos)
        n, _ = _locals_only(st, w, cs, zero_space)
        iterations += n
    w, gamma = _weights(st, cs, 1.0, prior_nlos)
    rms_before = _accepted_rms(st, gamma)
    # then the body too, annealing the robust weights again from wide (the nominal
    # body's errors are not NLOS)
    # stage 1: the delays alone (the largest, linear, errors of a nominal body: 25 ticks
    # are 12 cm of range), annealing from wide; stage 2: everything, annealing again
    delays_only = np.eye(model.n_global)[:, model.sl_rx.start:model.sl_tx.stop]
    schedule = ([(s, delays_only) for s in cs.anneal]
                + [(s, None) for s in cs.geometry_anneal]
                + [(cs.geometry_anneal[-1], None)] * (cs.max_outer - 1))
    converged = False
    prev = math.inf
    for k, (scale, space) in enumerate(schedule):
        w, gamma = _weights(st, cs, scale, prior_nlos)
        if space is None and scale <= cs.restart_width:
            restarted = _restart_bad_rounds(st, cs, _weights(st, cs, 1.0, prior_nlos)[1])
            if restarted:
                w, gamma = _weights(st, cs, scale, prior_nlos)
                say(f"calibrate: {restarted} rounds in a wrong basin solved again from cold")
        n, cost = _gauss_newton(st, w, cs, prior_w, space, res_scale)
        iterations += n
        say(f"calibrate: pass {k + 1}/{len(schedule)}: "
            f"{'delays' if space is not None else 'body'}, robust width {scale:g} σ, "
            f"{n} steps, cost {cost:.6g}, accepted {_accepted_share(st, gamma):.1%}")
        if k >= len(cs.anneal) + len(cs.geometry_anneal) - 1 and \
                abs(prev - cost) <= cs.tol * max(cost, 1.0):
            converged = True
            break
        prev = cost
    # identifiability: the body's information from the data alone
    w, gamma = _weights(st, cs, 1.0, prior_nlos)
    info, _, _ = _normal_equations(st, w, 0.0, cs.chunk)
    good, weak, gauge_rot, trade_gauge = _subspaces(model, st.theta, info, res_scale)
    # the final solve in the determined subspace, from the nominal along the others: the
    # rotation gauge first exactly (anchors and directions together), then the rest by
    # projection, with the locals refitted to it
    _align_rotation(st)
    n_weak = weak.shape[1] - gauge_rot - int(trade_gauge)
    n, cost = _solve_in(st, good, cs, prior_nlos)
    iterations += n
    say(f"calibrate: final solve in the {good.shape[1]}-dimensional determined subspace "
        f"({n_weak} weak, {gauge_rot} rotation gauge"
        f"{', delay trade gauge' if trade_gauge else ''}), cost {cost:.6g}")
    sigma, sigma_all, cov, vf, info, gamma = _uncertainty(st, good, cs, prior_nlos,
                                                          trade_gauge, weak[:, :n_weak])
    # per parameter: unobservable when it lies mostly in the weak (not gauge) directions;
    # kept within noise when its change is within change_sigmas σ. Kept parameters are
    # fixed at nominal and the others solved again without them.
    weak_share = np.sum(weak[:, :n_weak] ** 2, axis=1)
    shifted = _trade_shifted(model, st.theta) if trade_gauge else st.theta
    verdicts = []
    for i in range(model.n_global):
        if weak_share[i] > 0.5 or sigma[i] == 0.0:
            verdicts.append(KEPT_UNOBSERVABLE)
        elif abs(shifted[i] - model.nominal[i]) <= cs.change_sigmas * sigma[i]:
            verdicts.append(KEPT_NOISE)
        else:
            verdicts.append(CHANGED)
    estimate = shifted.copy()
    kept = np.array([v != CHANGED for v in verdicts])
    noise = np.array([v == KEPT_NOISE for v in verdicts])
    if noise.any():
        # keeping them is a joint hypothesis: accepted when the fit gets worse by no more
        # than χ²(0.95) of as many degrees of freedom (the variance factor applied);
        # else none is kept for noise (the marginal σ hid a correlated change)
        saved = (st.theta.copy(), st.u.copy(), st.b.copy())
        w0, _ = _weights(st, cs, 1.0, prior_nlos)
        c0 = _cost(st.residuals(st.theta, st.u, st.b), w0, st.theta, None, model.nominal)
        free = good @ null_space(good[kept, :]) if not kept.all() else good[:, :0]
        n, _ = _solve_in(st, free, cs, prior_nlos)
        iterations += n
        c1 = _cost(st.residuals(st.theta, st.u, st.b), w0, st.theta, None, model.nominal)
        limit = float(chi2.ppf(0.95, int(noise.sum()))) * max(vf, 1.0)
        if c1 - c0 <= limit:
            say(f"calibrate: {int(noise.sum())} changes within noise kept at nominal "
                f"(fit worse by {c1 - c0:.1f} ≤ {limit:.1f})")
        else:
            say(f"calibrate: keeping the {int(noise.sum())} changes within noise at nominal "
                f"would worsen the fit by {c1 - c0:.1f} > {limit:.1f}: all are changed")
            st.theta, st.u, st.b = saved
            verdicts = [CHANGED if v == KEPT_NOISE else v for v in verdicts]
            kept = np.array([v != CHANGED for v in verdicts])
    value = _trade_shifted(model, st.theta) if trade_gauge else st.theta.copy()
    value[kept] = model.nominal[kept]
    params: list[Parameter] = []
    for i, name in enumerate(model.names):
        kind = str(model.kinds[i])
        params.append(Parameter(name, kind, UNITS[kind], float(model.nominal[i]),
                                float(estimate[i]), float(sigma_all[i]), float(value[i]),
                                verdicts[i]))
    weak_dirs = tuple(_describe_weak(model, weak, info, res_scale, body, n_weak))
    rms_after = _accepted_rms(st, gamma)
    rejected = (gamma < 0.5) & st.finite
    weights = {
        "mean_weight": float(np.mean(gamma[st.finite])) if st.finite.any() else math.nan,
        "rejected_share": float(np.mean(rejected[st.finite])) if st.finite.any() else 0.0,
        "rejected_share_per_anchor": {
            a.name: float(np.sum(rejected[:, :, i]) / max(np.sum(st.finite[:, :, i]), 1))
            for i, a in enumerate(body.anchors)},
        "ranges": int(np.sum(st.finite)),
    }
    return CalibrationResult(
        body=model.body_of(value), parameters=tuple(params), weak=weak_dirs,
        gauge=("origin at the fixed joints (kept); rotation about them fixed against the "
               "nominal anchors (least-squares alignment, by a weak prior, then removed "
               f"from the estimate); {gauge_rot} rotation direction(s) unobservable"
               + ("; a common receive delay trades against a common transmit delay: the "
                  "transmit delays keep their nominal mean" if trade_gauge else "")),
        covariance=cov, correlations=_strongest_correlations(model, cov),
        weights=weights, residual_rms_before_m=rms_before, residual_rms_after_m=rms_after,
        variance_factor=vf, rounds=joined.n_rounds, iterations=iterations,
        converged=converged)


def _solve_in(st: _State, basis: FloatArray, cs: CalibrationSettings,
              prior_nlos: FloatArray) -> tuple[int, float]:
    """Solve with θ − nominal restricted to the span of ``basis`` (orthonormal columns in
    resolution units): project, refit the locals (annealing from 5 σ), then Gauss–Newton
    in the subspace. Returns (steps, cost).

    The projection sets the directions outside ``basis`` (weak at θ: the information
    there) back to nominal. That is a small move when they are weak everywhere between
    θ and the nominal; when θ came from far away (a refinement started from a body in
    another basin) it can land where the ranges no longer fit and every range is taken
    for NLOS (measured: cost 0, median residual 42 mm). So the move is halved, down to
    none, until the share of ranges accepted stays within ``PROJECTION_SLACK`` of
    what it was; the Gauss–Newton then moves θ along ``basis`` only."""
    m = st.model
    d = np.asarray(cs.resolution)[_kind_index(m)]
    share0 = _accepted_share(st, _weights(st, cs, 1.0, prior_nlos)[1])
    saved = (st.theta.copy(), st.u.copy(), st.b.copy())
    delta = (saved[0] - m.nominal) / d
    target = m.nominal + d * (basis @ (basis.T @ delta))
    zero_space = np.zeros((m.n_global, 0))
    steps = 0
    for frac in (1.0, 0.5, 0.25, 0.0):
        st.theta = saved[0] + frac * (target - saved[0])
        st.u, st.b = saved[1].copy(), saved[2].copy()
        for scale in (5.0, 2.5, 1.0):
            w, _ = _weights(st, cs, scale, prior_nlos)
            steps += _locals_only(st, w, cs, zero_space)[0]
        if frac == 0.0 or _accepted_share(
                st, _weights(st, cs, 1.0, prior_nlos)[1]) >= share0 - PROJECTION_SLACK:
            break
    space = d[:, None] * basis
    cost = math.nan
    for _ in range(3):
        w, _ = _weights(st, cs, 1.0, prior_nlos)
        n, cost = _gauss_newton(st, w, cs, None, space, d)
        steps += n
        if n == 0:
            break
    return steps, cost


def _uncertainty(st: _State, basis: FloatArray, cs: CalibrationSettings,
                 prior_nlos: FloatArray, trade_gauge: bool,
                 weak: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray, float, FloatArray,
                            FloatArray]:
    """(σ per parameter from the data, σ and covariance with the weak directions' prior,
    variance factor, information, γ) of the estimate
    restricted to ``basis``: the inverse Fisher information in the subspace, scaled by
    the variance factor when above 1, with the delay convention applied. Along ``weak``
    (orthonormal columns in resolution units: the directions kept at nominal) the
    prior's covariance projected onto them is added for the second σ and the
    covariance: there the estimate is the nominal value, as uncertain as a wearer's
    difference from it."""
    m = st.model
    d = np.asarray(cs.resolution)[_kind_index(m)]
    w, gamma = _weights(st, cs, 1.0, prior_nlos)
    info, _, _ = _normal_equations(st, w, 0.0, cs.chunk)
    res = st.residuals(st.theta, st.u, st.b)
    dof = max(float(np.sum(gamma)) - basis.shape[1] - st.rho.shape[0] * m.n_local, 1.0)
    vf = float(np.sum(w * res * res)) / dof
    space = d[:, None] * basis
    cov = space @ np.linalg.pinv(space.T @ info @ space) @ space.T * max(vf, 1.0)
    prior_s = np.asarray(cs.prior_sigma)[_kind_index(m)] / d
    proj = weak @ weak.T
    total = cov + d[:, None] * (proj @ np.diag(prior_s ** 2) @ proj) * d[None, :]
    if trade_gauge:
        mmat = np.eye(m.n_global) + np.outer(_delay_trade(m), _tx_mean(m))
        cov = mmat @ cov @ mmat.T
        total = mmat @ total @ mmat.T
    return (np.sqrt(np.clip(np.diag(cov), 0.0, None)),
            np.sqrt(np.clip(np.diag(total), 0.0, None)), total, vf, info, gamma)


def _tx_mean(m: BundleModel) -> FloatArray:
    a = np.zeros(m.n_global)
    a[m.sl_tx] = 1.0 / m.na
    return a


def _trade_shifted(m: BundleModel, theta: FloatArray) -> FloatArray:
    """θ moved along the delay trade so that the transmit delays keep their nominal mean
    (the common part goes to the receive delays; no range changes)."""
    return theta + _delay_trade(m) * float(_tx_mean(m) @ (theta - m.nominal))


def _kind_index(m: BundleModel) -> IntArray:
    index = {k: i for i, k in enumerate(KINDS)}
    return np.array([index[str(k)] for k in m.kinds], dtype=np.int64)


def _restart_bad_rounds(st: _State, cs: CalibrationSettings, gamma: FloatArray) -> int:
    """Solve again, cold, the rounds whose locals sit in a wrong basin (a mirror image, a
    track that was lost with the nominal body): those with more than one range rejected
    as NLOS although its quality byte looked like line of sight. The single-round solver
    (``production``, its global initialiser) runs on the current body with the delays
    removed from the ranges; a round takes its solution when that fits it better.
    Returns the rounds restarted."""
    from solver.api import Measurements
    from solver.kinematics import unit_vectors
    from solver.registry import make_solver

    m = st.model
    suspect = (gamma < 0.5) & st.finite & (st.quality >= cs.tracker.quality_mid)
    bad = np.flatnonzero(suspect.sum(axis=(1, 2)) > 1)
    if bad.size == 0:
        return 0
    body = m.body_of(st.theta)
    solver = make_solver("production", body)
    _, _, rx, tx = m.unpack(st.theta)
    delay = m.m_per_tick * ((rx - m.nominal[m.sl_rx])[None, :]
                            + (tx - m.nominal[m.sl_tx])[:, None])
    sig2 = m.body.sigma_matrix ** 2
    restarted = 0
    for t in bad.tolist():
        old = st.residuals(st.theta, st.u[t:t + 1], st.b[t:t + 1], slice(t, t + 1))[0]
        r = solver.solve(Measurements(ranges_m=st.rho[t] - delay, quality=st.quality[t]), None)
        if not bool(np.all(r.valid)):
            continue
        u = unit_vectors(r.angles.azimuth, r.angles.polar)[None]
        b = np.array([[r.offsets_m.get(g, 0.0) for g in body.groups]]).reshape(1, m.ng)
        new = st.residuals(st.theta, u, b, slice(t, t + 1))[0]
        # compare robustly: the sum of the smaller squared normalised residuals
        if _robust_sum(new ** 2 / sig2) < _robust_sum(old ** 2 / sig2):
            st.u[t], st.b[t] = u[0], b[0]
            restarted += 1
    return restarted


def _robust_sum(z2: FloatArray) -> float:
    return float(np.sum(np.minimum(z2, 25.0)))


def _align_rotation(st: _State) -> None:
    """Rotate the anchors and every round's directions together about the origin (the
    fixed joint) onto the least-squares alignment with the nominal anchors (Kabsch); the
    ranges do not change."""
    m = st.model
    a = st.theta[m.sl_anc].reshape(m.nr, 3)
    a0 = m.nominal[m.sl_anc].reshape(m.nr, 3)
    u_, _, vt = np.linalg.svd(a.T @ a0)
    sign = np.sign(np.linalg.det(u_ @ vt))
    rot = (u_ @ np.diag([1.0, 1.0, sign]) @ vt).T  # rot @ a_i ≈ a0_i
    theta = st.theta.copy()
    theta[m.sl_anc] = (a @ rot.T).ravel()
    st.theta = theta
    st.u = st.u @ rot.T


def _locals_only(st: _State, w: FloatArray, cs: CalibrationSettings,
                 zero_space: FloatArray) -> tuple[int, float]:
    return _gauss_newton(st, w, cs, None, zero_space, np.ones(st.model.n_global))


def _accepted_share(st: _State, gamma: FloatArray) -> float:
    """Share of the usable ranges accepted as line of sight (γ ≥ ½)."""
    return float(np.mean(gamma[st.finite] >= 0.5)) if st.finite.any() else 0.0


def _accepted_rms(st: _State, gamma: FloatArray) -> float:
    ok = (gamma >= 0.5) & st.finite
    res = st.residuals(st.theta, st.u, st.b)
    return float(np.sqrt(np.mean(res[ok] ** 2))) if ok.any() else math.nan


def _delay_trade(model: BundleModel) -> FloatArray:
    """θ's change (P,) when every receive delay grows by one tick and every transmit delay
    shrinks by one: every range stays the same."""
    g = np.zeros(model.n_global)
    g[model.sl_rx] = 1.0
    g[model.sl_tx] = -1.0
    return g


def _subspaces(model: BundleModel, theta: FloatArray, info: FloatArray,
               res_scale: FloatArray) -> tuple[FloatArray, FloatArray, int, bool]:
    """Orthonormal bases (in resolution units) of the determined and the weak directions
    of θ, how many rotation directions are gauge, and whether the delay trade
    (:func:`_delay_trade`) is. The gauge directions (the rotation about the fixed joint,
    the delay trade, where the data do not see them) are taken out first, so the other
    weak directions are not mixed with them; they are part of the weak basis."""
    d = res_scale
    f = d[:, None] * info * d[None, :]
    rot = _rotation_generators(model, theta) / d[:, None]
    q, _ = np.linalg.qr(rot)
    w_rot, v_rot = np.linalg.eigh(q.T @ f @ q)
    gauge = q @ v_rot[:, w_rot < 1.0]
    n_rot = gauge.shape[1]
    trade = _delay_trade(model) / d
    trade -= gauge @ (gauge.T @ trade)
    trade /= np.linalg.norm(trade)
    trade_gauge = float(trade @ f @ trade) < 1.0
    if trade_gauge:
        gauge = np.concatenate([gauge, trade[:, None]], axis=1)
    p = model.n_global
    proj = np.eye(p) - gauge @ gauge.T
    wv, vv = np.linalg.eigh(proj @ f @ proj)
    # the gauge directions come out with eigenvalue ~0 too: drop them here
    keep = (np.linalg.norm(gauge.T @ vv, axis=0) < 0.5 if gauge.shape[1]
            else np.ones(p, dtype=bool))
    good = vv[:, (wv >= 1.0) & keep]
    weak = vv[:, (wv < 1.0) & keep]
    return good, np.concatenate([weak, gauge], axis=1), n_rot, trade_gauge


def _describe_weak(model: BundleModel, weak: FloatArray, info: FloatArray,
                   res_scale: FloatArray, body: Body, n_weak: int) -> list[WeakDirection]:
    """The weak directions (the first ``n_weak`` columns of ``weak``; the others are the
    gauge: rotation directions, then the delay trade)."""
    out = []
    d = res_scale
    f = d[:, None] * info * d[None, :]
    for k in range(weak.shape[1]):
        v = weak[:, k]
        lam = float(v @ f @ v)
        order = np.argsort(-np.abs(v))
        loadings = {model.names[i]: round(float(v[i]), 3) for i in order[:6]
                    if abs(v[i]) >= 0.1}
        kinds = {str(model.kinds[i]) for i in order[:6] if abs(v[i]) >= 0.2}
        if k < n_weak:
            advice = _advice(kinds, body)
        elif kinds == {"anchor"}:
            advice = ("gauge: the rotation about the fixed joint, which no range sees; held "
                      "at the least-squares alignment with the nominal anchors")
        else:
            advice = _advice({"rx_delay", "tx_delay"}, replace(body, agents=tuple(
                replace(a, clock_group=ANCHOR_CLOCK) for a in body.agents)))
        out.append(WeakDirection(loadings=loadings,
                                 sigma_units=(1.0 / math.sqrt(lam) if lam > 1e-9 else math.inf),
                                 advice=advice))
    return out


def _advice(kinds: set[str], body: Body) -> str:
    own_clock = any(a.clock_group != ANCHOR_CLOCK for a in body.agents)
    if kinds <= {"rx_delay", "tx_delay"}:
        if own_clock:
            return ("delays: the agents' clock offsets absorb their transmit delays and the "
                    "receive delays' common part; no motion helps: record a session with the "
                    "agents on the anchors' clock, or measure the delays on the bench")
        return ("delays: a common receive delay trades against a common transmit delay; "
                "no motion helps: fix one radio's delay (bench-measured) in the body file")
    if kinds == {"anchor"}:
        return ("anchor placement: the ranges only saw these anchors from a narrow set of "
                "directions; raise the forearm above the shoulder, reach across the chest "
                "and out to the side, so the limbs pass the anchors from all sides")
    if "length" in kinds:
        return ("limb length: bend and stretch the elbow fully and circle the arm in large "
                "loops, so each limb points towards and away from the anchors")
    return ("mixed: move through the whole range of every joint (arm raised above the "
            "shoulder, across the chest, out to the side, elbow bent and stretched)")


def _strongest_correlations(model: BundleModel, cov: FloatArray,
                            n: int = 8) -> tuple[tuple[str, str, float], ...]:
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    ok = s > 0
    idx = np.flatnonzero(ok)
    if idx.size < 2:
        return ()
    c = cov[np.ix_(idx, idx)] / np.outer(s[idx], s[idx])
    iu = np.triu_indices(idx.size, 1)
    vals = c[iu]
    order = np.argsort(-np.abs(vals))[:n]
    return tuple((model.names[idx[iu[0][k]]], model.names[idx[iu[1][k]]],
                  round(float(vals[k]), 3)) for k in order)
