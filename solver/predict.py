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

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from solver import kinematics
from solver.api import Angles, SolveResult
from solver.body import Body
from solver.errors import SolverError, UnknownSolverError
from solver.paper import FIXED_GUESS_RAD

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Names accepted by :func:`make_predictor`.
PREDICTORS = ("previous", "constant_velocity", "alpha_beta", "kalman")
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


def _rotate(v: FloatArray, rotvec: FloatArray) -> FloatArray:
    """Rodrigues: rotate vectors v (n, 3) by rotation vectors (n, 3) (axis·angle, rad)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    safe = np.where(angle > 0, angle, 1.0)
    k = rotvec / safe
    c, s = np.cos(angle), np.sin(angle)
    out = v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=-1, keepdims=True) * (1 - c)
    return np.asarray(np.where(angle > 0, out, v))


def _rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotation vectors (n, 3) of the shortest rotation taking unit vectors a to b."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    return np.asarray(np.where(s > 1e-15, axis / np.where(s > 0, s, 1.0) * angle, 0.0))


def _wrap(x: FloatArray) -> FloatArray:
    """Angles wrapped to (−π, π]."""
    return np.asarray(np.pi - np.mod(np.pi - x, 2 * np.pi))


class _Base:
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
        n = self.body.n_agents
        self._t_update: float | None = None
        self._t = np.full(n, np.nan)  # time of each agent's last accepted estimate, s
        self._u = np.zeros((n, 3))  # its direction
        self._reset_model()

    def _reset_model(self) -> None:
        pass

    def _accept(self, t_s: float, result: SolveResult) -> BoolArray | None:
        """Gap handling and gating; the agents to use, or None to ignore the result."""
        if not np.isfinite(t_s):
            return None
        if self._t_update is not None and (
            t_s < self._t_update or t_s - self._t_update > self.max_gap_s
        ):
            self.reset()
        self._t_update = t_s
        self._forget_stale(t_s)
        if result.status not in ACCEPTED_STATUSES:
            return None
        if result.status in _UNCONVERGED and not self.accept_unconverged:
            return None
        az = np.asarray(result.angles.azimuth, dtype=np.float64)
        po = np.asarray(result.angles.polar, dtype=np.float64)
        n = self.body.n_agents
        if az.shape != (n,) or po.shape != (n,) or np.shape(result.valid) != (n,):
            raise SolverError(f"result: angles/valid must have shape ({n},) for {self.body.name!r}")
        return np.asarray(result.valid, dtype=bool) & np.isfinite(az) & np.isfinite(po)

    def _forget_stale(self, t_s: float) -> None:
        stale = np.isfinite(self._t) & (t_s - self._t > self.max_gap_s)
        self._t[stale] = np.nan

    def _live(self, t_s: float) -> BoolArray | None:
        if self._t_update is None or not np.isfinite(t_s) or t_s < self._t_update or (
            t_s - self._t_update > self.max_gap_s
        ):
            return None
        live = np.isfinite(self._t) & (t_s - self._t <= self.max_gap_s)
        return live if np.any(live) else None

    def _to_angles(self, u: FloatArray, live: BoolArray) -> Angles:
        az, po = kinematics.angles_from_vectors(u)
        return Angles(np.where(live, az, FIXED_GUESS_RAD[0]),
                      np.where(live, po, FIXED_GUESS_RAD[1]))

    def smoothed(self) -> Angles | None:
        """The last accepted estimate per agent (rest direction for agents without one)."""
        live = np.isfinite(self._t)
        return self._to_angles(self._u, live) if np.any(live) else None


class PreviousPredictor(_Base):
    """Predicts the last accepted estimate (the paper's "previous time step" start)."""

    name = "previous"

    def update(self, t_s: float, result: SolveResult) -> None:
        """Store the valid agents of ``result`` (see module docstring for gating)."""
        use = self._accept(t_s, result)
        if use is None:
            return
        u = kinematics.unit_vectors(result.angles.azimuth, result.angles.polar)
        self._u[use] = u[use]
        self._t[use] = t_s

    def predict(self, t_s: float) -> Angles | None:
        """The last accepted estimate, or None (no state / gap)."""
        live = self._live(t_s)
        return None if live is None else self._to_angles(self._u, live)


class ConstantVelocityPredictor(_Base):
    """Extrapolates the last two accepted estimates (angle space, great circle near poles)."""

    name = "constant_velocity"

    def __init__(self, body: Body, *, max_gap_s: float = 0.25, accept_unconverged: bool = True,
                 pole_margin_rad: float = 0.2) -> None:
        if not (np.isfinite(pole_margin_rad) and 0 <= pole_margin_rad < np.pi / 2):
            raise SolverError(f"pole_margin_rad: {pole_margin_rad!r} must be in [0, π/2)")
        self.pole_margin_rad = float(pole_margin_rad)
        super().__init__(body, max_gap_s=max_gap_s, accept_unconverged=accept_unconverged)

    def _reset_model(self) -> None:
        n = self.body.n_agents
        self._t0 = np.full(n, np.nan)
        self._u0 = np.zeros((n, 3))
        self._ang0 = np.zeros((n, 2))
        self._ang = np.zeros((n, 2))

    def _forget_stale(self, t_s: float) -> None:
        super()._forget_stale(t_s)
        self._t0[~np.isfinite(self._t)] = np.nan

    def update(self, t_s: float, result: SolveResult) -> None:
        """Shift the valid agents' last sample to "previous" and store the new one."""
        use = self._accept(t_s, result)
        if use is None:
            return
        az = np.asarray(result.angles.azimuth, dtype=np.float64)
        po = np.asarray(result.angles.polar, dtype=np.float64)
        u = kinematics.unit_vectors(az, po)
        newer = use & np.isfinite(self._t) & (self._t < t_s)
        self._t0[newer] = self._t[newer]
        self._u0[newer] = self._u[newer]
        self._ang0[newer] = self._ang[newer]
        self._u[use] = u[use]
        self._ang[use, 0] = az[use]
        self._ang[use, 1] = po[use]
        self._t[use] = t_s

    def predict(self, t_s: float) -> Angles | None:
        """Extrapolated orientations at ``t_s``, or None (no state / gap)."""
        live = self._live(t_s)
        if live is None:
            return None
        out = self._u.copy()
        two = live & np.isfinite(self._t0)
        if np.any(two):
            dt = self._t[two] - self._t0[two]
            h = np.minimum(t_s - self._t[two], self.max_gap_s)
            ratio = (h / dt)[:, None]
            po0, po1 = self._ang0[two, 1], self._ang[two, 1]
            margin = np.sin(self.pole_margin_rad)
            polar_ok = (np.abs(np.sin(po0)) > margin) & (np.abs(np.sin(po1)) > margin)
            # Angle space (wrapped azimuth difference), valid away from the poles.
            d_az = _wrap(self._ang[two, 0] - self._ang0[two, 0])
            az_p = self._ang[two, 0] + d_az * ratio[:, 0]
            po_p = po1 + (po1 - po0) * ratio[:, 0]
            u_angle = kinematics.unit_vectors(az_p, po_p)
            # Great circle at the same angular rate, used near the poles.
            rot = _rotation_between(self._u0[two], self._u[two])
            u_circle = _rotate(self._u[two], rot * ratio)
            out[two] = np.where(polar_ok[:, None], u_angle, u_circle)
        return self._to_angles(out, live)


class AlphaBetaPredictor(_Base):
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
        self._w = np.zeros((self.body.n_agents, 3))  # angular velocity, rad/s

    def _forget_stale(self, t_s: float) -> None:
        super()._forget_stale(t_s)
        self._w[~np.isfinite(self._t)] = 0.0

    def update(self, t_s: float, result: SolveResult) -> None:
        """One α-β correction with the valid agents of ``result``."""
        use = self._accept(t_s, result)
        if use is None:
            return
        meas = kinematics.unit_vectors(result.angles.azimuth, result.angles.polar)
        first = use & ~np.isfinite(self._t)
        self._u[first] = meas[first]
        self._w[first] = 0.0
        self._t[first] = t_s
        self._start(first)
        rest = use & ~first
        if np.any(rest):
            h = (t_s - self._t[rest])[:, None]
            u_pred = _rotate(self._u[rest], self._w[rest] * h)
            innov = _rotation_between(u_pred, meas[rest])
            g_pos, g_rate = self._gains(rest, h[:, 0])
            u_new = _rotate(u_pred, g_pos[:, None] * innov)
            w = self._w[rest] + g_rate[:, None] * innov
            w -= np.sum(w * u_new, axis=1, keepdims=True) * u_new  # spin about u does nothing
            self._u[rest] = u_new / np.linalg.norm(u_new, axis=1, keepdims=True)
            self._w[rest] = w
            self._t[rest] = t_s

    def _start(self, first: BoolArray) -> None:
        """Hook: agents starting a track at this update."""

    def _gains(self, rows: BoolArray, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Direction gain (1) and rate gain (1/s) for the agents in ``rows``, Δt ``h`` (s)."""
        g_rate = np.where(h > 0, self.beta / np.where(h > 0, h, 1.0), 0.0)
        return np.full(h.shape, self.alpha), g_rate

    def predict(self, t_s: float) -> Angles | None:
        """The filtered direction rotated forward to ``t_s``, or None (no state / gap)."""
        live = self._live(t_s)
        if live is None:
            return None
        h = np.minimum(np.where(live, t_s - self._t, 0.0), self.max_gap_s)[:, None]
        return self._to_angles(_rotate(self._u, self._w * h), live)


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
        self._p = np.zeros((self.body.n_agents, 2, 2))

    def _start(self, first: BoolArray) -> None:
        self._p[first] = np.diag([self.r, self.p_rate0])

    def _gains(self, rows: BoolArray, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = self._p[rows]
        f = np.zeros((len(h), 2, 2))
        f[:, 0, 0] = f[:, 1, 1] = 1.0
        f[:, 0, 1] = h
        q = self.q * np.stack([np.stack([h**3 / 3, h**2 / 2], -1),
                               np.stack([h**2 / 2, h], -1)], -2)
        p = f @ p @ np.transpose(f, (0, 2, 1)) + q
        s = p[:, 0, 0] + self.r
        k = p[:, :, 0] / s[:, None]  # (m, 2)
        ikh = np.zeros_like(p)
        ikh[:, 0, 0] = 1.0 - k[:, 0]
        ikh[:, 1, 0] = -k[:, 1]
        ikh[:, 1, 1] = 1.0
        self._p[rows] = ikh @ p
        return k[:, 0], k[:, 1]


def make_predictor(name: str, body: Body, **options: float | bool) -> Predictor:
    """A predictor by name (one of :data:`PREDICTORS`) for ``body``.

    Options: ``max_gap_s`` (s, default 0.25), ``accept_unconverged`` (default True);
    ``pole_margin_rad`` for ``constant_velocity``; ``alpha``, ``beta`` for ``alpha_beta``;
    ``accel_sigma_rad_s2``, ``meas_sigma_rad``, ``init_rate_sigma_rad_s`` for ``kalman``.

    Raises:
        UnknownSolverError: unknown name.
        SolverError: an option is out of range.
        TypeError: an option the predictor does not take.
    """
    classes: dict[str, type[PreviousPredictor | ConstantVelocityPredictor | AlphaBetaPredictor]]
    classes = {"previous": PreviousPredictor, "constant_velocity": ConstantVelocityPredictor,
               "alpha_beta": AlphaBetaPredictor, "kalman": KalmanPredictor}
    if name not in classes:
        raise UnknownSolverError(
            f"no predictor named {name!r}; choose one of {', '.join(PREDICTORS)}"
        )
    return classes[name](body, **options)  # type: ignore[arg-type]
