"""Motions of a body over time: functions of time t (s) → joint angles.

A :class:`Motion` maps time in seconds to :class:`~solver.api.Angles` (azimuth θ and
polar φ per agent, radians, body agent order). The built-in motions work for any
body (the paper's arm, the full body, or a user's TOML): every agent gets a *role*
from its name and its place in the kinematic tree (arm, leg, foot, head; left or
right; how many agents up to its fixed joint), a rest direction for that role, and
the motion rotates the rest directions smoothly. Directions are turned back into
angles with :func:`solver.kinematics.angles_from_vectors`; the azimuth is kept
continuous around the rest azimuth, and the rest directions and rotation amplitudes
keep the polar angle well away from the poles φ = 0 and φ = π (where θ is undefined).

Body frame (see ``docs/body.md``): x towards the body's left, y down the torso,
z out of the chest. A limb hanging down points along +y (θ = π/2, φ = π/2);
swinging it forward rotates it about the x axis towards +z.

Built-ins (:data:`MOTIONS`): ``still``, ``walk`` (arm and leg swing as in walking),
``reach`` (both arms reach forward in turn), ``fig4`` (the forearm/wrist traces a
smooth closed loop in front of the body, like the paper's Fig. 4 trajectory),
``random`` (seeded smooth random motion, a sum of low-frequency sinusoids per
rotation), and two fast ones for trackers under stress: ``punch`` (a jab and a cross,
the wrist at up to 6.4–6.8 m/s) and ``swing`` (a fast underarm swing of each arm, the
wrist at up to 6.2–6.6 m/s). :class:`FileMotion` replays joint angles recorded in a
CSV or JSON-lines file (also the simulator's own truth files), interpolated in time.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sim_device.errors import MotionError
from solver.api import Angles
from solver.body import Body
from solver.kinematics import angles_from_vectors

FloatArray = NDArray[np.float64]

#: The built-in motions' polar angles stay in [POLE_MARGIN, π − POLE_MARGIN], rad.
POLE_MARGIN = 0.2
#: Names of the built-in motions.
MOTIONS = ("still", "walk", "reach", "fig4", "random", "punch", "swing", "calibration")
#: The fast ones among them (wrist speeds of 5 m/s and more).
FAST_MOTIONS = ("punch", "swing")


class Motion(ABC):
    """Joint angles as a smooth function of time for one body.

    Subclasses implement :meth:`evaluate` for a vector of times; calling the motion
    with one time returns :class:`Angles`.
    """

    def __init__(self, body: Body) -> None:
        self.body = body

    @property
    def n_agents(self) -> int:
        """Number of agents the motion drives."""
        return self.body.n_agents

    @abstractmethod
    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Azimuth and polar angles (rad) at times ``t_s`` (s), each shaped (len(t_s), n_agents)."""

    def __call__(self, t_s: float) -> Angles:
        """The angles at one time ``t_s`` (s)."""
        az, po = self.evaluate(np.array([float(t_s)]))
        return Angles(azimuth=az[0].copy(), polar=po[0].copy())


# --- roles and rest directions ----------------------------------------------------------

@dataclass(frozen=True)
class Role:
    """How the built-in motions treat one agent.

    ``kind``: "arm", "leg", "foot", "head"; ``side``: +1 left, −1 right; ``level``:
    number of agents between this one and its fixed joint (0 = upper arm, thigh);
    ``toe``: for feet, True for a forward-pointing segment (toe), False for a heel.
    """

    kind: str
    side: float
    level: int
    toe: bool = False


_HEAD_WORDS = ("head", "neck", "skull")
_FOOT_WORDS = ("toe", "heel", "foot")
_LEG_WORDS = ("knee", "ankle", "leg", "thigh", "shin", "hip", "calf")


def roles(body: Body) -> tuple[Role, ...]:
    """The role of every agent of ``body`` (see :class:`Role`), from names and the tree.

    An agent whose name gives no hint inherits its parent agent's kind; a root agent
    without a hint is an arm. The side comes from "left"/"right" in the name, else from
    the sign of its fixed joint's x relative to the anchors' centroid.
    """
    centroid_x = float(body.anchor_positions[:, 0].mean())
    out: list[Role] = []
    parents = body.parent_index
    for j, agent in enumerate(body.agents):
        name = agent.name.lower()
        p = int(parents[j])
        level = 0 if p < 0 else out[p].level + 1
        if any(w in name for w in _HEAD_WORDS):
            kind = "head"
        elif any(w in name for w in _FOOT_WORDS):
            kind = "foot"
        elif any(w in name for w in _LEG_WORDS):
            kind = "leg"
        else:
            kind = out[p].kind if p >= 0 else "arm"
        if "left" in name:
            side = 1.0
        elif "right" in name:
            side = -1.0
        elif p >= 0:
            side = out[p].side
        else:
            side = 1.0 if float(body.base_points[j, 0]) >= centroid_x else -1.0
        out.append(Role(kind=kind, side=side, level=level, toe="heel" not in name))
    return tuple(out)


def _rot_x(a: FloatArray) -> FloatArray:
    """Rotations about x by ``a`` (rad), shape (..., 3, 3); positive swings +y towards +z."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                     np.stack([z, s, c], -1)], -2)


def _rot_y(a: FloatArray) -> FloatArray:
    """Rotations about y (the body's long axis) by ``a`` (rad), shape (..., 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def _rot_z(a: FloatArray) -> FloatArray:
    """Rotations about z (out of the chest) by ``a`` (rad): abduction for a hanging limb."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _unit(v: Sequence[float]) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    return np.asarray(a / np.linalg.norm(a))


_ABDUCTION = math.radians(8.0)
_ELBOW_FLEX = math.radians(15.0)


def rest_direction(role: Role) -> FloatArray:
    """Unit rest direction of an agent's limb for its role (body frame)."""
    if role.kind == "head":
        return _unit([0.0, -1.0, 0.15])
    if role.kind == "foot":
        return _unit([0.0, 0.6, 0.8]) if role.toe else _unit([0.0, 0.87, -0.5])
    if role.kind == "leg":
        return _unit([role.side * math.sin(math.radians(3.0)), 1.0, 0.0])
    base = np.array([role.side * math.sin(_ABDUCTION), math.cos(_ABDUCTION), 0.0])
    if role.level >= 1:
        return np.asarray(_rot_x(np.array(_ELBOW_FLEX)) @ base)
    return base


class _RotationMotion(Motion):
    """Base of the built-ins: per agent, rest direction rotated by Rz(ζ) Ry(γ) Rx(α)."""

    def __init__(self, body: Body) -> None:
        super().__init__(body)
        self.roles = roles(body)
        self._rest = np.stack([rest_direction(r) for r in self.roles])  # (n, 3)
        self._rest_az, _ = angles_from_vectors(self._rest)

    @abstractmethod
    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Swing α (about x), twist γ (about y), abduction ζ (about z), rad, each (m, n)."""

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """See :meth:`Motion.evaluate`."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        alpha, gamma, zeta = self.rotations(t)
        r = _rot_z(zeta) @ _rot_y(gamma) @ _rot_x(alpha)  # (m, n, 3, 3)
        u = np.einsum("mnij,nj->mni", r, self._rest)
        az, po = angles_from_vectors(u)
        # Safety margin from the poles: map [0, π] linearly onto [m, π − m]. The rest
        # poses and amplitudes already stay clear; this only guarantees it.
        po = POLE_MARGIN + (1.0 - 2.0 * POLE_MARGIN / np.pi) * po
        # Keep θ continuous: represent it within ±π of the rest azimuth.
        az = self._rest_az + np.mod(az - self._rest_az + np.pi, 2.0 * np.pi) - np.pi
        return np.asarray(az, dtype=np.float64), np.asarray(po, dtype=np.float64)

    def _zeros(self, t: FloatArray) -> FloatArray:
        return np.zeros((t.shape[0], self.n_agents))


class StillMotion(_RotationMotion):
    """Every agent at its rest pose: arms hanging slightly abducted, elbows bent 15°."""

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        z = self._zeros(t_s)
        return z, z.copy(), z.copy()


class WalkMotion(_RotationMotion):
    """Walking: arms swing ±20° in opposition to the legs, elbows and knees flex.

    ``stride_hz`` is the arm-swing (stride) frequency; the right side runs half a
    cycle behind the left.
    """

    def __init__(self, body: Body, stride_hz: float = 0.9) -> None:
        super().__init__(body)
        self.stride_hz = stride_hz

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        w = 2.0 * math.pi * self.stride_hz
        alpha = self._zeros(t_s)
        for j, role in enumerate(self.roles):
            ph = w * t_s + (0.0 if role.side > 0 else math.pi)
            if role.kind == "arm":
                swing = 0.35 * np.sin(ph)
                # The forearm lags the upper arm and flexes more on the forward swing.
                flex = 0.0 if role.level == 0 else 0.12 * (1.0 + np.sin(ph - 0.4))
                alpha[:, j] = swing + flex
            elif role.kind in ("leg", "foot"):
                thigh = -0.40 * np.sin(ph)
                # Knee flexion (shank swings back), largest just after toe-off.
                knee = 0.05 + 0.30 * (1.0 - np.cos(ph + 0.6))
                if role.kind == "foot":
                    # The ankle keeps the foot nearer level than the shank.
                    alpha[:, j] = 0.5 * (thigh - knee)
                elif role.level == 0:
                    alpha[:, j] = thigh
                else:
                    alpha[:, j] = thigh - knee
            else:
                alpha[:, j] = 0.05 * np.sin(2.0 * ph)
        z = self._zeros(t_s)
        return alpha, z, z.copy()


class ReachMotion(_RotationMotion):
    """Reaching: each arm rises forward with a bent elbow, extends, and returns.

    One reach takes ``period_s``; the right arm reaches half a period after the left.
    The largest forward angle keeps the polar angle above ≈ 0.25 rad.
    """

    def __init__(self, body: Body, period_s: float = 4.0) -> None:
        super().__init__(body)
        self.period_s = period_s

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        alpha = self._zeros(t_s)
        for j, role in enumerate(self.roles):
            if role.kind != "arm":
                continue
            shift = 0.0 if role.side > 0 else 0.5 * self.period_s
            s = 0.5 * (1.0 - np.cos(2.0 * math.pi * (t_s - shift) / self.period_s))
            upper = 1.0 * s
            alpha[:, j] = upper if role.level == 0 else upper + 0.5 * np.sin(math.pi * s)
        z = self._zeros(t_s)
        return alpha, z, z.copy()


class Fig4Motion(_RotationMotion):
    """A Fig.-4-like wrist path: the forearm sweeps a smooth closed loop in front.

    The upper arm is held forward (≈ 30°) and oscillates gently; the forearm's forward
    angle and its twist about the body's long axis run a quarter cycle apart, so the
    wrist traces an ellipse-like loop about 20 cm across once per ``period_s``.
    """

    def __init__(self, body: Body, period_s: float = 4.0) -> None:
        super().__init__(body)
        self.period_s = period_s

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        ph = 2.0 * math.pi * t_s / self.period_s
        alpha = self._zeros(t_s)
        gamma = self._zeros(t_s)
        for j, role in enumerate(self.roles):
            if role.kind != "arm":
                continue
            if role.level == 0:
                alpha[:, j] = 0.5 + 0.12 * np.sin(ph)
            else:
                alpha[:, j] = 0.75 + 0.35 * np.sin(ph)
                gamma[:, j] = role.side * 0.35 * np.cos(ph)
        return alpha, gamma, self._zeros(t_s)


class RandomMotion(_RotationMotion):
    """Seeded smooth random motion: per agent and rotation, a sum of slow sinusoids.

    Each of α, γ, ζ of every agent is a sum of three sinusoids with frequencies drawn
    from ``[0.05, max_hz]`` Hz and random phases; amplitudes are bounded (|α| ≤ 0.9,
    |γ| ≤ 0.45, |ζ| ≤ 0.3 rad) so limbs stay in plausible ranges away from the poles.
    """

    def __init__(self, body: Body, seed: int = 0, max_hz: float = 0.5) -> None:
        super().__init__(body)
        rng = np.random.default_rng(seed)
        n = body.n_agents
        self._freq = rng.uniform(0.05, max_hz, size=(3, n, 3))
        self._phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, n, 3))
        weights = rng.uniform(0.5, 1.0, size=(3, n, 3))
        bounds = np.array([0.9, 0.45, 0.3])[:, None, None]
        # Feet and head move less than limbs: their rest directions are nearer the poles.
        scale = np.array([0.4 if r.kind in ("foot", "head") else 1.0 for r in self.roles])
        self._amp = bounds * scale[None, :, None] * weights / weights.sum(axis=2, keepdims=True)

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        arg = 2.0 * math.pi * self._freq[None] * t_s[:, None, None, None] + self._phase[None]
        vals = (self._amp[None] * np.sin(arg)).sum(axis=-1)  # (m, 3, n)
        return vals[:, 0], vals[:, 1], vals[:, 2]


def _min_jerk(u: FloatArray) -> FloatArray:
    """The minimum-jerk blend 0 → 1 over u in [0, 1] (zero speed and acceleration at
    both ends; peak speed 1.875 at u = 0.5)."""
    u = np.clip(u, 0.0, 1.0)
    return np.asarray(u**3 * (10.0 + u * (-15.0 + 6.0 * u)))


def _keyframes(t_s: FloatArray, period_s: float, knots: Sequence[tuple[float, float]]
               ) -> FloatArray:
    """A periodic profile through ``knots`` (time in the period, s; value), blended
    between consecutive knots by :func:`_min_jerk`. The first knot is at 0 and the
    profile returns to its value at ``period_s``."""
    kt = np.array([k[0] for k in knots] + [period_s])
    kv = np.array([k[1] for k in knots] + [knots[0][1]])
    ph = np.mod(t_s, period_s)
    i = np.clip(np.searchsorted(kt, ph, side="right") - 1, 0, len(knots) - 1)
    u = (ph - kt[i]) / (kt[i + 1] - kt[i])
    return np.asarray(kv[i] + (kv[i + 1] - kv[i]) * _min_jerk(u))


class PunchMotion(_RotationMotion):
    """Boxing: a left jab, then a right cross half a period later, from a guard.

    Guard: upper arm 14° forward, elbow bent ≈ 120°, fist in front of the chest. A
    punch extends the arm to 69° forward with the elbow nearly straight (3°) in
    ``extend_s`` (0.11 s), holds 0.1 s and returns in 0.3 s (minimum-jerk blends); the
    wrist then peaks at 6.8 m/s on the paper's arm, 6.4 m/s (the hand 7.7 m/s) on the
    full body (measured boxing punches: 6–10 m/s). Both segments are turned 34° towards
    the midline, so a punch aims across the body (a punch straight ahead would point
    the arm along z, a pole of the angles) and the fist stays in front of the torso.
    Legs, feet and head hold their rest pose. Joint ranges: shoulder flexion 14..69°,
    elbow flexion 3..122° (a real elbow flexes to ≈ 145°).
    """

    GUARD_UPPER, REACH_UPPER = 0.25, 1.20          # swing α of the upper arm, rad
    GUARD_ELBOW, REACH_ELBOW = 2.05, 0.05          # forearm angle to the upper arm, rad
    INWARD = 0.60                                  # twist towards the midline, rad

    def __init__(self, body: Body, period_s: float = 1.2, extend_s: float = 0.11) -> None:
        super().__init__(body)
        self.period_s = period_s
        self.knots = ((0.0, 0.0), (extend_s, 1.0), (extend_s + 0.1, 1.0),
                      (extend_s + 0.4, 0.0))

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        alpha = self._zeros(t_s)
        gamma = self._zeros(t_s)
        rest_flex = _ELBOW_FLEX  # the forearm's rest direction is already flexed so far
        for j, role in enumerate(self.roles):
            if role.kind != "arm":
                continue
            shift = 0.0 if role.side > 0 else 0.5 * self.period_s
            s = _keyframes(t_s - shift, self.period_s, self.knots)
            upper = self.GUARD_UPPER + (self.REACH_UPPER - self.GUARD_UPPER) * s
            elbow = self.GUARD_ELBOW + (self.REACH_ELBOW - self.GUARD_ELBOW) * s
            alpha[:, j] = upper if role.level == 0 else upper + elbow - rest_flex
            gamma[:, j] = -role.side * self.INWARD
        return alpha, gamma, self._zeros(t_s)


class SwingMotion(_RotationMotion):
    """A fast underarm swing (bowling, a forehand): each arm in turn, half a period apart.

    Per ``period_s`` (2.4 s): a backswing to 40° behind in 0.8 s, the forward swing to
    57° in front in ``forward_s`` (0.25 s), a short hold, a slow return to rest. The
    arm swings as one piece (the elbow keeps its rest flexion, 13–15°); the forward
    swing turns the shoulder at up to 12.8 rad/s and the wrist peaks at 6.6 m/s on
    the paper's arm, 6.2 m/s (the hand 7.2 m/s) on the full body. Legs, feet and head
    hold their rest pose. Joint range: shoulder −40..57° (flexion).
    """

    BACK, FRONT = -0.70, 1.00  # swing α, rad

    def __init__(self, body: Body, period_s: float = 2.4, forward_s: float = 0.25) -> None:
        super().__init__(body)
        self.period_s = period_s
        self.knots = ((0.0, 0.0), (0.8, self.BACK), (0.8 + forward_s, self.FRONT),
                      (1.0 + forward_s, self.FRONT), (2.2, 0.0))

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        alpha = self._zeros(t_s)
        for j, role in enumerate(self.roles):
            if role.kind != "arm":
                continue
            shift = 0.0 if role.side > 0 else 0.5 * self.period_s
            alpha[:, j] = _keyframes(t_s - shift, self.period_s, self.knots)
        z = self._zeros(t_s)
        return alpha, z, z.copy()


class CalibrationMotion(_RotationMotion):
    """The calibration routine of ``docs/calibration.md`` (step 2), one arm after the
    other: each arm through the whole range of its joints, slowly, in ``period_s``
    (60 s; the right arm half a period behind the left).

    In order, from hanging: raised sideways above the shoulder (abduction to 126°) and
    down; turned 34° towards the midline and raised forwards above the shoulder (115°,
    elbow bent 11°) and down; reaching across the chest and out to the side (63°
    forward, turned 46° in, then out); two large loops (forward 17–69°, abduction
    17–69°, turned 26° in); the elbow bent and stretched twice (0–92°) with the upper
    arm 20° forward; hanging. Every limb is turned towards the midline whenever it
    points forward, so no direction passes near z, the poles of the angles; the
    fastest joint turns at ≈ 0.9 rad/s (minimum-jerk blends between the poses). Legs,
    feet and head hold their rest pose. Why this motion: a limb length is only told
    apart from the anchors' positions by ranges from many directions (``random`` keeps
    the arm within ±52° of hanging: calibrated from it, two of three simulated wearers
    tracked 1.2–1.6× worse than with their true body, from this routine 1.04–1.11×;
    ``bench/bench_calibrate.py``).
    """

    # time in the routine (s): forward swing α of the upper arm, twist towards the
    # midline, abduction, elbow flexion (rad); the loops' quarter points in between
    KNOTS = (
        (0.0, 0.0, 0.0, 0.0, 0.0), (3.0, 0.0, 0.0, 0.0, 0.0), (7.0, 0.0, 0.0, 2.2, 0.0),
        (8.5, 0.0, 0.0, 2.2, 0.0), (12.0, 0.0, 0.0, 0.0, 0.0), (14.0, 0.0, 0.6, 0.0, 0.0),
        (19.0, 2.0, 0.6, 0.0, 0.2), (20.5, 2.0, 0.6, 0.0, 0.2), (25.0, 0.3, 0.6, 0.0, 0.0),
        (28.0, 1.1, 0.8, 0.0, 0.0), (31.0, 1.1, -0.8, 0.0, 0.0), (34.0, 0.7, 0.45, 0.3, 0.0),
        (35.75, 1.2, 0.45, 0.7, 0.0), (37.5, 0.7, 0.45, 1.2, 0.0), (39.25, 0.3, 0.45, 0.7, 0.0),
        (41.0, 0.7, 0.45, 0.3, 0.0), (42.75, 1.2, 0.45, 0.7, 0.0), (44.5, 0.7, 0.45, 1.2, 0.0),
        (46.25, 0.3, 0.45, 0.7, 0.0), (48.0, 0.35, 0.6, 0.0, 0.0), (50.0, 0.35, 0.6, 0.0, 1.6),
        (52.0, 0.35, 0.6, 0.0, 0.0), (54.0, 0.35, 0.6, 0.0, 1.6), (56.0, 0.35, 0.6, 0.0, 0.0),
        (58.0, 0.0, 0.0, 0.0, 0.0),
    )

    def __init__(self, body: Body, period_s: float = 60.0) -> None:
        super().__init__(body)
        self.period_s = period_s
        scale = period_s / 60.0
        self._knots = [[(k[0] * scale, k[i]) for k in self.KNOTS] for i in range(1, 5)]

    def rotations(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """See :meth:`_RotationMotion.rotations`."""
        alpha = self._zeros(t_s)
        gamma = self._zeros(t_s)
        zeta = self._zeros(t_s)
        for j, role in enumerate(self.roles):
            if role.kind != "arm":
                continue
            t = t_s - (0.0 if role.side > 0 else 0.5 * self.period_s)
            swing, inward, abduct, flex = (_keyframes(t, self.period_s, k)
                                           for k in self._knots)
            alpha[:, j] = swing if role.level == 0 else swing + flex
            # towards the midline is −x for the left arm (side +1): Ry turns +z to +x
            gamma[:, j] = -role.side * inward
            # abduction lifts the left arm (side +1) towards +x: Rz by −ζ
            zeta[:, j] = -role.side * abduct
        return alpha, gamma, zeta


# --- recorded motions ---------------------------------------------------------------------

class FileMotion(Motion):
    """Joint angles replayed from a file, linearly interpolated in time.

    Formats (chosen by content, not by extension):

    * CSV: one row per sample, ``t_s`` then per agent (body order) azimuth and polar
      in radians: ``t_s, az_1, polar_1, az_2, polar_2, …``. An optional header line
      (any non-numeric first row) is skipped; ``#`` lines and blank lines are ignored.
    * JSON lines: one object per sample with ``t_s`` and either ``azimuth`` and
      ``polar`` lists (body order) or ``angles``: ``{agent name: [az, polar]}``.
      Lines with an ``event`` key are skipped, so the simulator's own ``--truth``
      files replay directly.

    Times must increase strictly. Before the first sample the first pose holds,
    after the last the last pose holds (or the motion repeats when ``loop``).
    Azimuths are unwrapped before interpolation so a crossing of ±π interpolates
    the short way round.

    Raises:
        MotionError: unreadable file, wrong column count, non-numeric value, unknown
            agent name, non-increasing time; the file and line are named.
    """

    def __init__(self, body: Body, path: str | Path, loop: bool = False) -> None:
        super().__init__(body)
        self.path = Path(path)
        self.loop = loop
        try:
            text = self.path.read_text(encoding="utf-8")
        except OSError as exc:
            raise MotionError(f"{self.path}: cannot read motion file: {exc.strerror or exc}") \
                from exc
        first = next((ln.strip() for ln in text.splitlines()
                      if ln.strip() and not ln.lstrip().startswith("#")), "")
        if not first:
            raise MotionError(f"{self.path}: motion file has no samples")
        rows = self._parse_jsonl(text) if first.startswith("{") else self._parse_csv(text)
        if len(rows) < 1:
            raise MotionError(f"{self.path}: motion file has no samples")
        data = np.array(rows, dtype=np.float64)
        self._t = data[:, 0]
        for k in range(1, len(self._t)):
            if not self._t[k] > self._t[k - 1]:
                raise MotionError(
                    f"{self.path}: sample {k + 1}: t_s {self._t[k]} does not increase "
                    f"(previous {self._t[k - 1]})"
                )
        self._az = np.unwrap(data[:, 1::2], axis=0)
        self._po = data[:, 2::2]

    @property
    def duration_s(self) -> float:
        """Time span covered by the samples, s."""
        return float(self._t[-1] - self._t[0])

    def _parse_csv(self, text: str) -> list[list[float]]:
        n_cols = 1 + 2 * self.n_agents
        rows: list[list[float]] = []
        for lineno, line in enumerate(text.splitlines(), start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            cells = [c.strip() for c in s.split(",")]
            try:
                vals = [float(c) for c in cells]
            except ValueError as exc:
                if not rows and lineno == _first_content_line(text):
                    continue  # a header row
                raise MotionError(f"{self.path}:{lineno}: not a number in {s!r}") from exc
            if len(vals) != n_cols:
                raise MotionError(
                    f"{self.path}:{lineno}: {len(vals)} columns, expected {n_cols} "
                    f"(t_s then azimuth, polar for each of {', '.join(self.body.agent_names)})"
                )
            self._check_finite(vals, lineno)
            rows.append(vals)
        return rows

    def _parse_jsonl(self, text: str) -> list[list[float]]:
        names = self.body.agent_names
        rows: list[list[float]] = []
        for lineno, line in enumerate(text.splitlines(), start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                obj = json.loads(s)
            except json.JSONDecodeError as exc:
                raise MotionError(f"{self.path}:{lineno}: not valid JSON: {exc.msg}") from exc
            if not isinstance(obj, dict):
                raise MotionError(f"{self.path}:{lineno}: expected a JSON object")
            if "event" in obj:
                continue
            try:
                t = float(obj["t_s"])
                if "azimuth" in obj and "polar" in obj:
                    az = [float(v) for v in obj["azimuth"]]
                    po = [float(v) for v in obj["polar"]]
                elif "angles" in obj:
                    ang = obj["angles"]
                    unknown = sorted(set(ang) - set(names))
                    if unknown:
                        raise MotionError(
                            f"{self.path}:{lineno}: unknown agent {unknown[0]!r} "
                            f"(body {self.body.name} has {', '.join(names)})"
                        )
                    az = [float(ang[nm][0]) for nm in names]
                    po = [float(ang[nm][1]) for nm in names]
                else:
                    raise MotionError(
                        f"{self.path}:{lineno}: needs 'azimuth' and 'polar' lists or 'angles'"
                    )
            except KeyError as exc:
                raise MotionError(f"{self.path}:{lineno}: missing {exc.args[0]!r}") from exc
            except (TypeError, ValueError, IndexError) as exc:
                raise MotionError(f"{self.path}:{lineno}: bad value: {exc}") from exc
            if len(az) != self.n_agents or len(po) != self.n_agents:
                raise MotionError(
                    f"{self.path}:{lineno}: {len(az)} azimuths and {len(po)} polar angles, "
                    f"expected {self.n_agents} each"
                )
            vals = [t]
            for a, p in zip(az, po, strict=True):
                vals += [a, p]
            self._check_finite(vals, lineno)
            rows.append(vals)
        return rows

    def _check_finite(self, vals: list[float], lineno: int) -> None:
        if not all(math.isfinite(v) for v in vals):
            raise MotionError(f"{self.path}:{lineno}: non-finite value")

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """See :meth:`Motion.evaluate`."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self.loop and len(self._t) > 1:
            t = self._t[0] + np.mod(t - self._t[0], self._t[-1] - self._t[0])
        az = np.stack([np.interp(t, self._t, self._az[:, j]) for j in range(self.n_agents)], -1)
        po = np.stack([np.interp(t, self._t, self._po[:, j]) for j in range(self.n_agents)], -1)
        return az, po


def _first_content_line(text: str) -> int:
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            return lineno
    return 0


def make_motion(name: str, body: Body, seed: int = 0) -> Motion:
    """A built-in motion by name (see :data:`MOTIONS`) for ``body``.

    ``seed`` only matters for ``random``.

    Raises:
        MotionError: ``name`` is not a built-in motion.
    """
    key = name.replace("-", "_").lower()
    if key == "still":
        return StillMotion(body)
    if key == "walk":
        return WalkMotion(body)
    if key == "reach":
        return ReachMotion(body)
    if key == "fig4":
        return Fig4Motion(body)
    if key == "random":
        return RandomMotion(body, seed=seed)
    if key == "punch":
        return PunchMotion(body)
    if key == "swing":
        return SwingMotion(body)
    if key == "calibration":
        return CalibrationMotion(body)
    raise MotionError(f"no built-in motion {name!r}; choose one of {', '.join(MOTIONS)}")
