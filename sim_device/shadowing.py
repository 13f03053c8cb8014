"""Body shadowing: the torso blocks the links whose straight path crosses it.

Geometry. The body's :class:`~solver.body.Torso` is an elliptic cylinder along the
body's y axis, optionally trimmed by planes (a convex volume). Every round, for every
agent → anchor link, the straight segment from the agent's true position (at its
blink) to the anchor is tested against that volume; the last
``torso.anchor_margin_m`` of the segment at the anchor's end is left out, because
anchors sit on the surface (an anchor may be up to that deep inside the volume, and a
path to an anchor that faces the agent only grazes the surface there).
A link is *shadowed* when the rest of its segment runs inside the volume for more than
:data:`MIN_CHORD_M` (so a tangent path is not). Only the torso blocks: the limbs and
the head do not (not modelled), and an agent that a motion puts inside the torso
volume has every link shadowed.

What a shadowed reception gets (:class:`ShadowingConfig`, all configurable):

* an extra positive range bias, log-normal with mean ``bias_mean_m`` (default 8 cm)
  and log-standard deviation ``bias_sigma_ln`` (default 0.5: 90 % of the biases
  within ≈ 3..16 cm). Why this shape and scale: at UWB frequencies almost nothing
  goes *through* the torso; the first path that arrives creeps around it (diffraction
  along the skin), which is how the around-the-torso channel models built for
  IEEE 802.15.4a/15.6 body-area networks describe it (A. Fort et al., "Ultra-wideband
  channel model for communication around the human body", IEEE JSAC 24(4), 2006).
  The detour around a torso 20–30 cm across is a few centimetres for a path that
  clips its edge and up to ≈ 15–20 cm for one through the middle (half the
  circumference against the diameter: (π − 2)·r). A log-normal positive ranging
  error is the usual fit when the direct path is not detected (N. Alsindi, B. Alavi,
  K. Pahlavan, "Measurement and modeling of ultrawideband TOA-based ranging in
  indoor multipath environments", IEEE Trans. Veh. Technol. 58(3), 2009). The
  default numbers are our choice within those scales, not a measured fit;
* a quality byte uniform in ``quality`` (default 100..220), which overlaps the
  line-of-sight range (:attr:`~sim_device.radio.RadioConfig.los_quality`, default
  200..255), so the quality byte hints at NLOS but cannot classify it;
* with probability ``miss_prob`` (default 0.1) no reception at all: quality 0 and
  rx_time 0, as the protocol encodes a missed blink, counted in HUB_STATUS
  ``blinks_lost`` like every miss.

Draws are independent from round to round and link to link (a link stays shadowed
as long as the geometry says so, but its bias is drawn afresh every round), from the
shadowing's own seeded generator, a fixed number per round, so switching shadowing
on does not change the other noise of a run. The i.i.d. NLOS option of the radio
(``nlos_prob``) stays independent of this: on a link that is both, the biases add
and the lower quality is sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim_device.errors import ConfigError
from solver.body import Body, Torso

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: A path counts as crossing the torso when it runs inside it for more than this, m
#: (so a path tangent to the surface, or one that touches it at a point, does not).
MIN_CHORD_M = 1e-6


@dataclass(frozen=True)
class ShadowingConfig:
    """Whether and how the torso blocks links (see the module docstring).

    ``enabled``: shadowing on (it needs a body with a ``[torso]``). ``bias_mean_m``:
    mean extra range of a shadowed reception, m; ``bias_sigma_ln``: standard deviation
    of its logarithm (0 = always exactly the mean). ``quality``: (low, high) of the
    uniform quality byte of shadowed receptions, 1..255. ``miss_prob``: probability
    that a shadowed reception is missed altogether.

    Raises:
        ConfigError: a value out of range, naming it.
    """

    enabled: bool = False
    bias_mean_m: float = 0.08
    bias_sigma_ln: float = 0.5
    quality: tuple[int, int] = (100, 220)
    miss_prob: float = 0.1

    def __post_init__(self) -> None:
        # Messages name the field and the uwb-sim option that sets it.
        if not (math.isfinite(self.bias_mean_m) and 0.0 < self.bias_mean_m <= 5.0):
            raise ConfigError(f"shadowing.bias_mean_m (--shadow-bias-m): {self.bias_mean_m} "
                              "must be in (0, 5] m")
        if not (math.isfinite(self.bias_sigma_ln) and 0.0 <= self.bias_sigma_ln <= 3.0):
            raise ConfigError(f"shadowing.bias_sigma_ln (--shadow-bias-sigma): "
                              f"{self.bias_sigma_ln} must be in 0..3")
        lo, hi = self.quality
        if not (1 <= lo <= hi <= 255):
            raise ConfigError(
                f"shadowing.quality (--shadow-quality): {tuple(self.quality)} must be (low, "
                "high) with 1 <= low <= high <= 255 (quality 0 means a missed reception)")
        if not (math.isfinite(self.miss_prob) and 0.0 <= self.miss_prob <= 1.0):
            raise ConfigError(f"shadowing.miss_prob (--shadow-miss-prob): {self.miss_prob} "
                              "must be a probability in 0..1")

    @property
    def bias_mu_ln(self) -> float:
        """Mean of the bias's logarithm (ln m) that gives the mean ``bias_mean_m``."""
        return math.log(self.bias_mean_m) - 0.5 * self.bias_sigma_ln**2


def chord_inside_m(start_m: ArrayLike, end_m: ArrayLike, torso: Torso,
                   end_margin_m: float = 0.0) -> FloatArray:
    """Length of the segments start → end that lies inside the torso volume, m.

    The last ``end_margin_m`` metres of each segment (at ``end``) are left out; a
    segment no longer than that has no length left to test and gives 0.

    Args:
        start_m: segment starts, shape (..., 3), body frame, m.
        end_m: segment ends, shape broadcastable with ``start_m``, m.
        torso: the volume.
        end_margin_m: length left out at the end, m (≥ 0).

    Returns:
        Chord lengths, the broadcast shape without the last axis, m.

    Raises:
        ValueError: a negative margin or arrays whose last axis is not 3.
    """
    if end_margin_m < 0:
        raise ValueError(f"end_margin_m: {end_margin_m} must be >= 0 (m)")
    p0 = np.asarray(start_m, dtype=np.float64)
    p1 = np.asarray(end_m, dtype=np.float64)
    if p0.shape[-1:] != (3,) or p1.shape[-1:] != (3,):
        raise ValueError("start_m and end_m must have a last axis of length 3 (x, y, z)")
    p0, p1 = np.broadcast_arrays(p0, p1)
    d = p1 - p0
    length = np.linalg.norm(d, axis=-1)
    cx, cz = torso.center_xz_m
    a, b = torso.half_width_m, torso.half_depth_m
    # In the coordinates u = (x − cx)/a, w = (z − cz)/b the cross-section is the unit
    # circle, so the segment meets the infinite cylinder where a quadratic in t is ≤ 0.
    u0, w0 = (p0[..., 0] - cx) / a, (p0[..., 2] - cz) / b
    du, dw = d[..., 0] / a, d[..., 2] / b
    qa = du * du + dw * dw
    qb = 2.0 * (u0 * du + w0 * dw)
    qc = u0 * u0 + w0 * w0 - 1.0
    # Infinite and NaN intermediates are expected (parallel segments); np.where picks.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = qb * qb - 4.0 * qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        # A segment along y (or a point): inside iff its foot is. (Below 1e-200 the
        # quadratic's terms would underflow; no real segment is that close to vertical.)
        vertical = qa < 1e-200
        t_lo = np.where(vertical, np.where(qc < 0, -np.inf, np.inf), (-qb - root) / (2 * qa))
        t_hi = np.where(vertical, np.where(qc < 0, np.inf, -np.inf), (-qb + root) / (2 * qa))
        t_hi = np.where(~vertical & (disc <= 0), -np.inf, t_hi)
        # The slab between the faces: top_y ≤ y ≤ bottom_y.
        dy = d[..., 1]
        flat = dy == 0.0  # the linear tests are exact for any other dy (even 1e-300)
        ta = (torso.top_y_m - p0[..., 1]) / dy
        tb = (torso.bottom_y_m - p0[..., 1]) / dy
        y_in = (p0[..., 1] > torso.top_y_m) & (p0[..., 1] < torso.bottom_y_m)
        s_lo = np.where(flat, np.where(y_in, -np.inf, np.inf), np.minimum(ta, tb))
        s_hi = np.where(flat, np.where(y_in, np.inf, -np.inf), np.maximum(ta, tb))
        t_end = np.where(length > end_margin_m, 1.0 - end_margin_m / length, 0.0)
        lo = np.maximum(np.maximum(t_lo, s_lo), 0.0)
        hi = np.minimum(np.minimum(t_hi, s_hi), t_end)
        # Each cut keeps the side where (p − point)·normal < 0: linear in t.
        for cut in torso.cuts:
            n = np.asarray(cut.normal, dtype=np.float64)
            f0 = (p0 - np.asarray(cut.point_m, dtype=np.float64)) @ n
            fd = d @ n
            level = fd == 0.0
            root = -f0 / fd
            lo = np.maximum(lo, np.where(level, np.where(f0 < 0, -np.inf, np.inf),
                                         np.where(fd < 0, root, -np.inf)))
            hi = np.minimum(hi, np.where(level, np.where(f0 < 0, np.inf, -np.inf),
                                         np.where(fd > 0, root, np.inf)))
        chord = np.where(hi > lo, (hi - lo) * length, 0.0)
    return np.asarray(chord, dtype=np.float64)


def shadowed_links(agent_positions_m: ArrayLike, anchor_positions_m: ArrayLike,
                   torso: Torso) -> BoolArray:
    """Which agent → anchor links the torso blocks (see the module docstring).

    Args:
        agent_positions_m: (n_agents, 3), m.
        anchor_positions_m: (n_anchors, 3), m.
        torso: the volume; its ``anchor_margin_m`` is left out at each anchor.

    Returns:
        Boolean (n_agents, n_anchors).
    """
    ag = np.asarray(agent_positions_m, dtype=np.float64)[:, None, :]
    an = np.asarray(anchor_positions_m, dtype=np.float64)[None, :, :]
    return np.asarray(chord_inside_m(ag, an, torso, torso.anchor_margin_m) > MIN_CHORD_M)


def anchor_depth_m(point_m: ArrayLike, torso: Torso) -> float:
    """How deep a point lies inside the torso volume, m (0 when it is outside).

    The depth is the distance to the nearest face: the top or bottom face, a cut, or
    the elliptic side (measured to the ellipse by a fine sweep, to < 0.1 mm).
    """
    p = np.asarray(point_m, dtype=np.float64)
    cx, cz = torso.center_xz_m
    a, b = torso.half_width_m, torso.half_depth_m
    dx, dz = float(p[0] - cx), float(p[2] - cz)
    y = float(p[1])
    cut_depths = []
    for cut in torso.cuts:
        n = np.asarray(cut.normal, dtype=np.float64)
        cut_depths.append(float(-(p - np.asarray(cut.point_m)) @ n / np.linalg.norm(n)))
    if not ((dx / a) ** 2 + (dz / b) ** 2 < 1.0 and torso.top_y_m < y < torso.bottom_y_m
            and all(c > 0 for c in cut_depths)):
        return 0.0
    phi = np.linspace(0.0, 2.0 * math.pi, 20_001)
    side = float(np.min(np.hypot(a * np.cos(phi) - dx, b * np.sin(phi) - dz)))
    return min([side, y - torso.top_y_m, torso.bottom_y_m - y, *cut_depths])


class Shadowing:
    """Applies body shadowing to one body's links, with its own random generator.

    Raises:
        ConfigError: shadowing is enabled but the body has no torso, or an anchor lies
            deeper inside the torso than its ``anchor_margin_m`` (every link to it
            would be shadowed).
    """

    def __init__(self, config: ShadowingConfig, body: Body, rng: np.random.Generator) -> None:
        if body.torso is None:
            raise ConfigError(
                f"shadowing: body {body.name} has no [torso] (docs/body.md); add one or "
                "switch shadowing off")
        torso = body.torso
        for an in body.anchors:
            depth = anchor_depth_m(an.position_m, torso)
            if depth > torso.anchor_margin_m:
                raise ConfigError(
                    f"shadowing: anchor {an.name} of body {body.name} is {depth * 100:.1f} cm "
                    f"inside the torso, deeper than torso.anchor_margin_m "
                    f"({torso.anchor_margin_m * 100:.1f} cm): every link to it would be "
                    "shadowed; move it onto the surface or raise the margin")
        self.config = config
        self.torso = torso
        self.anchor_positions_m = body.anchor_positions
        self.rng = rng

    def draw(self, agent_positions_m: FloatArray) -> ShadowDraw:
        """One round: which links are shadowed and what their receptions get.

        Every round draws the same number of random values whatever the geometry, so
        the sequence of a run does not depend on how many links were shadowed before.
        """
        cfg = self.config
        blocked = shadowed_links(agent_positions_m, self.anchor_positions_m, self.torso)
        shape = blocked.shape
        bias = self.rng.lognormal(cfg.bias_mu_ln, cfg.bias_sigma_ln, size=shape)
        quality = self.rng.integers(cfg.quality[0], cfg.quality[1] + 1, size=shape)
        miss = self.rng.random(shape) < cfg.miss_prob
        return ShadowDraw(
            shadowed=blocked,
            bias_m=np.where(blocked, bias, 0.0),
            quality=np.asarray(quality, dtype=np.int64),
            missed=np.asarray(blocked & miss),
        )


@dataclass(frozen=True)
class ShadowDraw:
    """One round's shadowing, shape (n_agents, n_anchors) each.

    ``shadowed``: the torso blocks the link; ``bias_m``: extra range of a shadowed link
    (0 elsewhere), m; ``quality``: the quality byte a shadowed reception gets (only
    meaningful where shadowed); ``missed``: shadowed and not received.
    """

    shadowed: BoolArray
    bias_m: FloatArray
    quality: NDArray[np.int64]
    missed: BoolArray
