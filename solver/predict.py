"""Warm-start predictors: where will each limb point at the next frame?

The paper (Section V, Fig. 4) starts each frame's Taylor-series iterations from the
previous estimate or from a prediction along the known motion; these are the
predictors the gateway and the benchmarks use:

* ``"previous"``: the last accepted estimate of each agent.
* ``"constant_velocity"``: extrapolation from the last two accepted estimates.
  Away from the poles in angle space (azimuth difference wrapped to (−π, π], so a
  limb sweeping through θ = ±π is followed); when either sample is within
  ``pole_margin_rad`` of a pole, where the azimuth is meaningless, along the great
  circle through the two unit vectors at the same angular rate. Exact for motion
  at constant angle rates (away from poles) and for constant-rate great-circle
  motion (near them).
* ``"alpha_beta"``: an α-β tracking filter per limb on the unit sphere: state is the
  direction u and the angular-velocity vector w (rad/s, ⊥ u); prediction rotates
  u by w·Δt; the innovation is the rotation vector taking the prediction to the
  measured direction; u moves by α of it and w by β/Δt of it. ``smoothed()`` is the
  filtered direction (a published smoothed estimate). Zero steady-state error on
  constant-rate great-circle motion.
* ``"kalman"``: the same state on the sphere with Kalman gains from a constant
  angular-velocity model (white angular acceleration), so the gains adapt to the
  update interval and are large while a track is young.

Common behaviour:

* ``update(t_s, result)`` uses only agents with ``result.valid`` and finite angles;
  a result whose status is not one of :data:`ACCEPTED_STATUSES` is ignored whole
  (``accept_unconverged=False`` also ignores ``"max_iterations"``/``"deadline"``).
* Gaps: if ``t_s`` is more than ``max_gap_s`` after the previous update, or earlier
  than it (clock went backwards, e.g. a replay restarted), the predictor resets
  first. An agent whose own last accepted estimate is older than ``max_gap_s`` is
  forgotten individually.
* ``predict(t_s)``: None until some agent has state or after a gap longer than
  ``max_gap_s``; otherwise an :class:`Angles` for every agent, agents without state
  filled with the rest direction θ = φ = π/2 (limb hanging down, +y). The
  extrapolation horizon is capped at ``max_gap_s``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from solver.api import Angles, SolveResult
from solver.body import Body
from solver.errors import SolverError
from solver.paper import FIXED_GUESS_RAD
from solver.registry import PREDICTOR_REGISTRY

#: Names accepted by :func:`make_predictor` (those of ``solver.registry.PREDICTORS``).
PREDICTORS = PREDICTOR_REGISTRY.names()
#: Result statuses whose valid agents are used for tracking ("reinitialised" is the
#: production solver's fresh global solve after a failed warm start; "lost", "no_data",
#: "diverged", "failed" and anything unknown are ignored).
ACCEPTED_STATUSES = frozenset(
    {"ok", "max_iterations", "deadline", "unobservable", "reinitialised"}
)
_UNCONVERGED = frozenset({"max_iterations", "deadline"})


class Predictor(Protocol):
    """What the gateway needs from a predictor."""

    name: str

    def predict(self, t_s: float) -> Angles | None:
        """Predicted orientations at time ``t_s`` (s), or None without usable state."""
        ...

    def update(self, t_s: float, result: SolveResult) -> None:
        """Feed the solve of the frame at ``t_s`` (s)."""
        ...

    def reset(self) -> None:
        """Forget everything."""
        ...

    def smoothed(self) -> Angles | None:
        """The predictor's current (filtered) estimate at the last update, or None."""
        ...


class _Base:
    """Option checks shared by every predictor; the state lives in :class:`_ScalarBase`."""

    name = "base"

    def __init__(self, body: Body, *, max_gap_s: float = 0.25,
                 accept_unconverged: bool = True) -> None:
        if not (np.isfinite(max_gap_s) and max_gap_s > 0):
            raise SolverError(f"max_gap_s: {max_gap_s!r} must be a positive number of seconds")
        self.body = body
        self.max_gap_s = float(max_gap_s)
        self.accept_unconverged = bool(accept_unconverged)
        self.reset()

    def reset(self) -> None:
        """Forget everything."""
        raise NotImplementedError

    def _reset_model(self) -> None:
        pass


Vec = tuple[float, float, float]
_FIXED_AZ, _FIXED_PO = FIXED_GUESS_RAD
_PI, _TWO_PI = math.pi, 2.0 * math.pi


def _unit(az: float, po: float) -> Vec:
    """u(θ, φ) of one agent (as :func:`solver.kinematics.unit_vectors`)."""
    sp = math.sin(po)
    return (math.cos(az) * sp, math.sin(az) * sp, math.cos(po))


def _angles(v: Vec) -> tuple[float, float]:
    """θ in (−π, π], φ in [0, π] of one direction (as ``kinematics.angles_from_vectors``)."""
    x, y, z = v
    r = math.sqrt(x * x + y * y + z * z)
    c = z / r if r > 0 else z
    return math.atan2(y, x), math.acos(-1.0 if c < -1.0 else 1.0 if c > 1.0 else c)


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _circle_step(u0: Vec, u1: Vec, ratio: float) -> Vec:
    """u1 rotated on the great circle from u0 through u1 by ``ratio`` × the angle u0→u1
    (scalar :func:`_rotation_between` then :func:`_rotate`)."""
    ax = _cross(u0, u1)
    s = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
    if not s > 1e-15:
        return u1
    c = u0[0] * u1[0] + u0[1] * u1[1] + u0[2] * u1[2]
    angle = math.atan2(s, c) * ratio
    if angle == 0.0:
        return u1
    k = (ax[0] / s, ax[1] / s, ax[2] / s)
    if angle < 0.0:  # rotation vector axis·angle with a negative angle: flip the axis
        k, angle = (-k[0], -k[1], -k[2]), -angle
    ca, sa = math.cos(angle), math.sin(angle)
    kv = _cross(k, u1)
    kd = (k[0] * u1[0] + k[1] * u1[1] + k[2] * u1[2]) * (1.0 - ca)
    return (u1[0] * ca + kv[0] * sa + k[0] * kd, u1[1] * ca + kv[1] * sa + k[1] * kd,
            u1[2] * ca + kv[2] * sa + k[2] * kd)


class _ScalarBase(_Base):
    """Per-agent state in plain Python lists: for 2–16 agents a loop over floats costs a
    few µs where the equivalent numpy expressions cost ~100 µs of call overhead per round.
    Same behaviour (gating, gaps, forgetting, fill) as :class:`_Base`."""

    def reset(self) -> None:
        """Forget everything."""
        n = self.body.n_agents
        self._n = n
        self._t_update: float | None = None
        self._tl: list[float | None] = [None] * n  # time of each agent's last estimate, s
        self._az = [_FIXED_AZ] * n  # its canonical angles (from the unit vector)
        self._po = [_FIXED_PO] * n
        self._reset_model()

    def _forget(self, k: int) -> None:
        self._tl[k] = None

    def _accept_list(self, t_s: float, result: SolveResult
                     ) -> tuple[list[int], list[float], list[float]] | None:
        """Gap handling and gating; (agents to use, azimuths, polars) or None."""
        if not math.isfinite(t_s):
            return None
        tu = self._t_update
        if tu is not None and (t_s < tu or t_s - tu > self.max_gap_s):
            self.reset()
        self._t_update = t_s
        gap = self.max_gap_s
        tl = self._tl
        for k in range(self._n):
            tk = tl[k]
            if tk is not None and t_s - tk > gap:
                self._forget(k)
        status = result.status
        if status not in ACCEPTED_STATUSES or (
            status in _UNCONVERGED and not self.accept_unconverged
        ):
            return None
        az_a = np.asarray(result.angles.azimuth, dtype=np.float64)
        po_a = np.asarray(result.angles.polar, dtype=np.float64)
        valid_a = np.asarray(result.valid)
        n = self._n
        if az_a.shape != (n,) or po_a.shape != (n,) or valid_a.shape != (n,):
            raise SolverError(f"result: angles/valid must have shape ({n},) for {self.body.name!r}")
        az, po, valid = az_a.tolist(), po_a.tolist(), valid_a.tolist()
        isfinite = math.isfinite
        use = [k for k in range(n) if valid[k] and isfinite(az[k]) and isfinite(po[k])]
        return use, az, po

    def _live_list(self, t_s: float) -> list[bool] | None:
        tu = self._t_update
        if tu is None or not math.isfinite(t_s) or t_s < tu or t_s - tu > self.max_gap_s:
            return None
        gap = self.max_gap_s
        live = [tk is not None and t_s - tk <= gap for tk in self._tl]
        return live if any(live) else None

    def _out(self, az: list[float], po: list[float], live: list[bool]) -> Angles:
        return Angles(np.array([a if ok else _FIXED_AZ for a, ok in zip(az, live, strict=True)]),
                      np.array([p if ok else _FIXED_PO for p, ok in zip(po, live, strict=True)]))

    def smoothed(self) -> Angles | None:
        """The last accepted estimate per agent (rest direction for agents without one)."""
        live = [tk is not None for tk in self._tl]
        return self._out(self._az, self._po, live) if any(live) else None


class PreviousPredictor(_ScalarBase):
    """Predicts the last accepted estimate (the paper's "previous time step" start)."""

    name = "previous"

    def update(self, t_s: float, result: SolveResult) -> None:
        """Store the valid agents of ``result`` (see module docstring for gating)."""
        acc = self._accept_list(t_s, result)
        if acc is None:
            return
        use, az, po = acc
        for k in use:
            self._az[k], self._po[k] = _angles(_unit(az[k], po[k]))
            self._tl[k] = t_s

    def predict(self, t_s: float) -> Angles | None:
        """The last accepted estimate, or None (no state / gap)."""
        live = self._live_list(t_s)
        return None if live is None else self._out(self._az, self._po, live)


class ConstantVelocityPredictor(_ScalarBase):
    """Extrapolates the last two accepted estimates (angle space, great circle near poles)."""

    name = "constant_velocity"

    def __init__(self, body: Body, *, max_gap_s: float = 0.25, accept_unconverged: bool = True,
                 pole_margin_rad: float = 0.2) -> None:
        if not (np.isfinite(pole_margin_rad) and 0 <= pole_margin_rad < np.pi / 2):
            raise SolverError(f"pole_margin_rad: {pole_margin_rad!r} must be in [0, π/2)")
        self.pole_margin_rad = float(pole_margin_rad)
        self._margin = math.sin(self.pole_margin_rad)
        super().__init__(body, max_gap_s=max_gap_s, accept_unconverged=accept_unconverged)

    def _reset_model(self) -> None:
        n = self._n
        zero: Vec = (0.0, 0.0, 0.0)
        self._t0: list[float | None] = [None] * n  # time of the sample before the last
        self._u0: list[Vec] = [zero] * n
        self._u1: list[Vec] = [zero] * n
        self._raw0 = [(0.0, 0.0)] * n  # raw (θ, φ) as the solver returned them
        self._raw1 = [(0.0, 0.0)] * n

    def _forget(self, k: int) -> None:
        self._tl[k] = None
        self._t0[k] = None

    def update(self, t_s: float, result: SolveResult) -> None:
        """Shift the valid agents' last sample to "previous" and store the new one."""
        acc = self._accept_list(t_s, result)
        if acc is None:
            return
        use, az, po = acc
        for k in use:
            tk = self._tl[k]
            if tk is not None and tk < t_s:
                self._t0[k] = tk
                self._u0[k] = self._u1[k]
                self._raw0[k] = self._raw1[k]
            u = _unit(az[k], po[k])
            self._u1[k] = u
            self._raw1[k] = (az[k], po[k])
            self._az[k], self._po[k] = _angles(u)
            self._tl[k] = t_s

    def predict(self, t_s: float) -> Angles | None:
        """Extrapolated orientations at ``t_s``, or None (no state / gap)."""
        live = self._live_list(t_s)
        if live is None:
            return None
        az_out = list(self._az)
        po_out = list(self._po)
        margin = self._margin
        gap = self.max_gap_s
        for k in range(self._n):
            t0 = self._t0[k]
            t1 = self._tl[k]
            if not live[k] or t0 is None or t1 is None:
                continue
            ratio = min(t_s - t1, gap) / (t1 - t0)
            az0, po0 = self._raw0[k]
            az1, po1 = self._raw1[k]
            if abs(math.sin(po0)) > margin and abs(math.sin(po1)) > margin:
                # Angle space (wrapped azimuth difference), valid away from the poles.
                d_az = _PI - (_PI - (az1 - az0)) % _TWO_PI
                u = _unit(az1 + d_az * ratio, po1 + (po1 - po0) * ratio)
            else:
                # Great circle at the same angular rate, used near the poles.
                u = _circle_step(self._u0[k], self._u1[k], ratio)
            az_out[k], po_out[k] = _angles(u)
        return self._out(az_out, po_out, live)


def _rotate1(v: Vec, r: Vec) -> Vec:
    """Rodrigues for one vector (scalar :func:`_rotate`): v rotated by rotation vector r."""
    angle = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if not angle > 0.0:
        return v
    k = (r[0] / angle, r[1] / angle, r[2] / angle)
    c, s = math.cos(angle), math.sin(angle)
    kv = _cross(k, v)
    kd = (k[0] * v[0] + k[1] * v[1] + k[2] * v[2]) * (1.0 - c)
    return (v[0] * c + kv[0] * s + k[0] * kd, v[1] * c + kv[1] * s + k[1] * kd,
            v[2] * c + kv[2] * s + k[2] * kd)


def _between1(a: Vec, b: Vec) -> Vec:
    """Rotation vector of the shortest rotation from unit a to unit b (scalar
    :func:`_rotation_between`)."""
    ax = _cross(a, b)
    s = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
    if not s > 1e-15:
        return (0.0, 0.0, 0.0)
    f = math.atan2(s, a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / s
    return (ax[0] * f, ax[1] * f, ax[2] * f)


class AlphaBetaPredictor(_ScalarBase):
    """α-β filter per limb on the unit sphere; ``smoothed()`` is the filtered direction.

    Args:
        alpha: position gain in (0, 1].
        beta: rate gain in (0, 2); the default follows Kalata's critically damped
            relation β = α²/(2 − α) for α = 0.5.
    """

    name = "alpha_beta"

    def __init__(self, body: Body, *, max_gap_s: float = 0.25, accept_unconverged: bool = True,
                 alpha: float = 0.5, beta: float = 1.0 / 6.0) -> None:
        if not (np.isfinite(alpha) and 0 < alpha <= 1):
            raise SolverError(f"alpha: {alpha!r} must be in (0, 1]")
        if not (np.isfinite(beta) and 0 <= beta < 2):
            raise SolverError(f"beta: {beta!r} must be in [0, 2)")
        self.alpha = float(alpha)
        self.beta = float(beta)
        super().__init__(body, max_gap_s=max_gap_s, accept_unconverged=accept_unconverged)

    def _reset_model(self) -> None:
        zero: Vec = (0.0, 0.0, 0.0)
        self._uv: list[Vec] = [zero] * self._n  # filtered direction
        self._w: list[Vec] = [zero] * self._n  # angular velocity, rad/s

    def _forget(self, k: int) -> None:
        self._tl[k] = None
        self._w[k] = (0.0, 0.0, 0.0)

    def update(self, t_s: float, result: SolveResult) -> None:
        """One α-β correction with the valid agents of ``result``."""
        acc = self._accept_list(t_s, result)
        if acc is None:
            return
        use, az, po = acc
        for k in use:
            meas = _unit(az[k], po[k])
            tk = self._tl[k]
            if tk is None:
                self._uv[k] = meas
                self._w[k] = (0.0, 0.0, 0.0)
                self._tl[k] = t_s
                self._start(k)
                continue
            h = t_s - tk
            w = self._w[k]
            u_pred = _rotate1(self._uv[k], (w[0] * h, w[1] * h, w[2] * h))
            innov = _between1(u_pred, meas)
            g_pos, g_rate = self._gains(k, h)
            u_new = _rotate1(u_pred, (g_pos * innov[0], g_pos * innov[1], g_pos * innov[2]))
            w = (w[0] + g_rate * innov[0], w[1] + g_rate * innov[1], w[2] + g_rate * innov[2])
            d = w[0] * u_new[0] + w[1] * u_new[1] + w[2] * u_new[2]  # spin about u does nothing
            self._w[k] = (w[0] - d * u_new[0], w[1] - d * u_new[1], w[2] - d * u_new[2])
            norm = math.sqrt(u_new[0] ** 2 + u_new[1] ** 2 + u_new[2] ** 2)
            self._uv[k] = (u_new[0] / norm, u_new[1] / norm, u_new[2] / norm)
            self._tl[k] = t_s

    def _start(self, k: int) -> None:
        """Hook: agent ``k`` starts a track at this update."""

    def _gains(self, k: int, h: float) -> tuple[float, float]:
        """Direction gain (1) and rate gain (1/s) for agent ``k``, Δt ``h`` (s)."""
        return self.alpha, (self.beta / h if h > 0 else 0.0)

    def predict(self, t_s: float) -> Angles | None:
        """The filtered direction rotated forward to ``t_s``, or None (no state / gap)."""
        live = self._live_list(t_s)
        if live is None:
            return None
        az_out = [_FIXED_AZ] * self._n
        po_out = [_FIXED_PO] * self._n
        gap = self.max_gap_s
        for k in range(self._n):
            tk = self._tl[k]
            if live[k] and tk is not None:
                h = min(t_s - tk, gap)
                w = self._w[k]
                az_out[k], po_out[k] = _angles(_rotate1(self._uv[k],
                                                        (w[0] * h, w[1] * h, w[2] * h)))
        return self._out(az_out, po_out, live)

    def smoothed(self) -> Angles | None:
        """The filtered direction per agent at the last update (rest direction without)."""
        live = [tk is not None for tk in self._tl]
        if not any(live):
            return None
        az_out = [_FIXED_AZ] * self._n
        po_out = [_FIXED_PO] * self._n
        for k in range(self._n):
            if live[k]:
                az_out[k], po_out[k] = _angles(self._uv[k])
        return self._out(az_out, po_out, live)


class KalmanPredictor(AlphaBetaPredictor):
    """Constant-angular-velocity Kalman filter per limb on the unit sphere.

    Same state and innovation as :class:`AlphaBetaPredictor`, with time-varying gains:
    per limb a 2×2 covariance of (direction error, rate error) shared by the two tangent
    axes (the model is isotropic), white angular-acceleration process noise of spectral
    density ``accel_sigma_rad_s2``² and direction measurement noise ``meas_sigma_rad``².
    A new track starts with the measured direction, zero rate and rate standard
    deviation ``init_rate_sigma_rad_s``. Gaps and gating as for every predictor.
    """

    name = "kalman"

    def __init__(self, body: Body, *, max_gap_s: float = 0.25, accept_unconverged: bool = True,
                 accel_sigma_rad_s2: float = 5.0, meas_sigma_rad: float = 0.02,
                 init_rate_sigma_rad_s: float = 5.0) -> None:
        for key, val in (("accel_sigma_rad_s2", accel_sigma_rad_s2),
                         ("meas_sigma_rad", meas_sigma_rad),
                         ("init_rate_sigma_rad_s", init_rate_sigma_rad_s)):
            if not (np.isfinite(val) and val > 0):
                raise SolverError(f"{key}: {val!r} must be a positive number")
        self.q = float(accel_sigma_rad_s2) ** 2
        self.r = float(meas_sigma_rad) ** 2
        self.p_rate0 = float(init_rate_sigma_rad_s) ** 2
        super().__init__(body, max_gap_s=max_gap_s, accept_unconverged=accept_unconverged)

    def _reset_model(self) -> None:
        super()._reset_model()
        # per agent (p00, p01, p10, p11): covariance of (direction, rate) errors
        self._p = [(0.0, 0.0, 0.0, 0.0)] * self._n

    def _start(self, k: int) -> None:
        self._p[k] = (self.r, 0.0, 0.0, self.p_rate0)

    def _gains(self, k: int, h: float) -> tuple[float, float]:
        a, b, c, d = self._p[k]
        q = self.q
        # P = F P Fᵀ + Q with F = [[1, h], [0, 1]], Q = q [[h³/3, h²/2], [h²/2, h]]
        p00 = a + h * (b + c) + h * h * d + q * h ** 3 / 3
        p01 = b + h * d + q * h * h / 2
        p10 = c + h * d + q * h * h / 2
        p11 = d + q * h
        s = p00 + self.r
        k0, k1 = p00 / s, p10 / s
        # P = (I − K H) P with H = [1, 0]
        self._p[k] = ((1.0 - k0) * p00, (1.0 - k0) * p01, p10 - k1 * p00, p11 - k1 * p01)
        return k0, k1


def make_predictor(name: str, body: Body, **options: float | bool) -> Predictor:
    """A predictor by name (one of :data:`PREDICTORS`) for ``body``, looked up in
    ``solver.registry.PREDICTORS`` the same way solvers are.

    Options: ``max_gap_s`` (s, default 0.25), ``accept_unconverged`` (default True);
    ``pole_margin_rad`` for ``constant_velocity``; ``alpha``, ``beta`` for ``alpha_beta``;
    ``accel_sigma_rad_s2``, ``meas_sigma_rad``, ``init_rate_sigma_rad_s`` for ``kalman``.

    Raises:
        UnknownSolverError: unknown name (the message lists the registered ones).
        SolverError: an option is out of range.
        ValueError: an option the predictor does not take (named).
    """
    predictor: Predictor = PREDICTOR_REGISTRY.build(name, body, **options)
    return predictor
