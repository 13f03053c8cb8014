"""Body shadowing: the torso volume, the link geometry and what shadowed receptions get."""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from sim_helpers import REPO, run_decoded, sim_command, sim_env

from drivers.protocol import HubStatus
from sim_device.cli import build_parser, config_from_args
from sim_device.errors import ConfigError
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.shadowing import (
    MIN_CHORD_M,
    ShadowingConfig,
    anchor_depth_m,
    chord_inside_m,
    shadowed_links,
)
from solver.body import PAPER_SIGMA_M, Torso, TorsoCut, body_from_dict, builtin_body

ON = ShadowingConfig(enabled=True)


# --- geometry -----------------------------------------------------------------------

def _inside(points: np.ndarray, t: Torso) -> np.ndarray:
    """Point membership straight from the definition (the reference for the chords)."""
    cx, cz = t.center_xz_m
    ok = (((points[..., 0] - cx) / t.half_width_m) ** 2
          + ((points[..., 2] - cz) / t.half_depth_m) ** 2 < 1.0)
    ok &= (points[..., 1] > t.top_y_m) & (points[..., 1] < t.bottom_y_m)
    for c in t.cuts:
        ok &= (points - np.array(c.point_m)) @ np.array(c.normal) < 0
    return ok


def _in_a_face(a: tuple[float, ...], b: tuple[float, ...], t: Torso) -> bool:
    """Both ends (within 1 µm) in the plane of a flat face or a cut: the one place where
    the chord jumps (0 on one side of the plane, the full run on the other), so a
    rounding error of the test itself could flip it."""
    ends = np.array([a, b])
    for level in (t.top_y_m, t.bottom_y_m):
        if np.all(np.abs(ends[:, 1] - level) < 1e-6):
            return True
    for c in t.cuts:
        n = np.array(c.normal) / np.linalg.norm(c.normal)
        if np.all(np.abs((ends - np.array(c.point_m)) @ n) < 1e-6):
            return True
    return False


coord = st.floats(-0.6, 0.6, allow_nan=False)
point = st.tuples(coord, coord, coord)


@st.composite
def torsos(draw: st.DrawFn) -> Torso:
    top = draw(st.floats(-0.3, 0.2))
    cuts = ()
    if draw(st.booleans()):
        cuts = (TorsoCut(point_m=draw(st.tuples(st.floats(-0.1, 0.1), st.floats(0.0, 0.3),
                                                st.floats(-0.1, 0.1))),
                         # 3 decimals: no subnormal components, whose products make
                         # the test's reference and the code disagree on a plane itself
                         normal=draw(st.tuples(*[st.floats(-1, 1).map(lambda v: round(v, 3))
                                                 for _ in range(3)]).filter(
                             lambda n: math.hypot(*n) > 0.1))),)
    return Torso(center_xz_m=(draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.2, 0.2))),
                 half_width_m=draw(st.floats(0.05, 0.3)), half_depth_m=draw(st.floats(0.05, 0.3)),
                 top_y_m=top, bottom_y_m=top + draw(st.floats(0.1, 0.7)), cuts=cuts)


@settings(max_examples=300, deadline=None)
@given(torsos(), point, point, st.floats(0.0, 0.1))
def test_chord_matches_a_dense_sampling_of_the_segment(t: Torso, a: tuple[float, ...],
                                                      b: tuple[float, ...], margin: float) -> None:
    p0, p1 = np.array(a), np.array(b)
    length = float(np.linalg.norm(p1 - p0))
    assume(length > 1e-3 and not _in_a_face(a, b, t))
    chord = float(chord_inside_m(p0, p1, t, margin))
    tested = max(length - margin, 0.0)
    n = 20_000
    s = (np.arange(n) + 0.5) / n * (tested / length)
    inside = _inside(p0 + s[:, None] * (p1 - p0), t)
    # a convex volume meets a segment in one piece: the sampled fraction is the chord
    # up to one sample at each end of that piece
    assert abs(chord - inside.mean() * tested) <= 2.0 * tested / n + 1e-12
    assert 0.0 <= chord <= tested + 1e-12


@settings(max_examples=200, deadline=None)
@given(torsos(), point, point, st.tuples(coord, coord, coord))
def test_chord_is_symmetric_and_moves_with_the_torso(t: Torso, a: tuple[float, ...],
                                                    b: tuple[float, ...],
                                                    shift: tuple[float, ...]) -> None:
    assume(not _in_a_face(a, b, t))
    p0, p1, d = np.array(a), np.array(b), np.array(shift)
    forward = float(chord_inside_m(p0, p1, t))
    assert float(chord_inside_m(p1, p0, t)) == pytest.approx(forward, abs=1e-9)
    moved = Torso(center_xz_m=(t.center_xz_m[0] + d[0], t.center_xz_m[1] + d[2]),
                  half_width_m=t.half_width_m, half_depth_m=t.half_depth_m,
                  top_y_m=t.top_y_m + d[1], bottom_y_m=t.bottom_y_m + d[1],
                  cuts=tuple(TorsoCut(tuple(np.add(c.point_m, d)), c.normal)  # type: ignore[arg-type]
                             for c in t.cuts))
    assert float(chord_inside_m(p0 + d, p1 + d, moved)) == pytest.approx(forward, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(torsos(), point, point, st.floats(0.0, 0.2), st.floats(0.0, 0.2))
def test_a_larger_anchor_margin_never_adds_shadow(t: Torso, a: tuple[float, ...],
                                                  b: tuple[float, ...], m1: float,
                                                  m2: float) -> None:
    small, large = sorted((m1, m2))
    c_small = float(chord_inside_m(np.array(a), np.array(b), t, small))
    c_large = float(chord_inside_m(np.array(a), np.array(b), t, large))
    assert c_large <= c_small + 1e-12


def test_chord_of_simple_segments_is_exact() -> None:
    t = Torso(center_xz_m=(0.0, 0.0), half_width_m=0.1, half_depth_m=0.2, top_y_m=0.0,
              bottom_y_m=1.0)
    # straight through along x: the full width; along z: the full depth
    assert float(chord_inside_m([-1, 0.5, 0], [1, 0.5, 0], t)) == pytest.approx(0.2)
    assert float(chord_inside_m([0, 0.5, -1], [0, 0.5, 1], t)) == pytest.approx(0.4)
    # vertical through the top and bottom faces; the margin shortens it at the end
    assert float(chord_inside_m([0, -1, 0], [0, 2, 0], t)) == pytest.approx(1.0)
    assert float(chord_inside_m([0, -1, 0], [0, 0.9, 0], t, 0.2)) == pytest.approx(0.7)
    # tangent to the side, or ending at the surface within the margin: no shadow
    assert float(chord_inside_m([0.1, 0.5, -1], [0.1, 0.5, 1], t)) < MIN_CHORD_M
    assert float(chord_inside_m([1, 0.5, 0], [0.09, 0.5, 0], t, 0.03)) == 0.0
    # a cut removes what lies beyond it
    cut = Torso(center_xz_m=(0.0, 0.0), half_width_m=0.1, half_depth_m=0.2, top_y_m=0.0,
                bottom_y_m=1.0, cuts=(TorsoCut((0.0, 0.0, 0.05), (0.0, 0.0, 1.0)),))
    assert float(chord_inside_m([0, 0.5, -1], [0, 0.5, 1], cut)) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="end_margin_m"):
        chord_inside_m([0, 0, 0], [1, 1, 1], t, -0.1)


def test_anchors_sit_on_the_builtin_torsos() -> None:
    for name in ("paper_arm", "full_body"):
        body = builtin_body(name)
        assert body.torso is not None
        depths = [anchor_depth_m(a.position_m, body.torso) for a in body.anchors]
        assert max(depths) <= 0.011, (name, depths)


def test_the_far_flank_is_shadowed_and_the_near_one_is_not() -> None:
    body = builtin_body("paper_arm")
    assert body.torso is not None
    hanging = np.array([[0.04, 0.30, 0.0]])       # the left elbow at the side
    forward = np.array([[0.04, 0.05, 0.30]])      # the left elbow raised in front
    # anchors R1 (top of the sternum), R2 (right flank), R3 (left flank), R4 (belly):
    # at the side the elbow sees only the flank it faces; in front it sees the front
    # (and grazes along its own flank to R3, which the torso clips)
    assert shadowed_links(hanging, body.anchor_positions, body.torso).tolist() == \
        [[True, True, False, True]]
    assert shadowed_links(forward, body.anchor_positions, body.torso).tolist() == \
        [[False, True, True, False]]


def test_shadowing_needs_a_torso_with_anchors_on_its_surface() -> None:
    d = builtin_body("paper_arm").to_dict()
    del d["torso"]
    with pytest.raises(ConfigError, match=r"shadowing: body paper_arm has no \[torso\]"):
        SimulatedHub(SimConfig(body=body_from_dict(d), shadowing=ON))
    SimulatedHub(SimConfig(body=body_from_dict(d)))  # without shadowing it is fine
    d["torso"] = {"center_xz_m": [-0.15, 0.0], "half_width_m": 0.3, "half_depth_m": 0.3,
                  "top_y_m": 0.0, "bottom_y_m": 0.5}
    with pytest.raises(ConfigError, match=r"anchor R2 of body paper_arm is 20\.0 cm inside"):
        SimulatedHub(SimConfig(body=body_from_dict(d), shadowing=ON))


# --- what shadowed receptions get ---------------------------------------------------

def test_a_still_arm_has_the_geometric_shadow_and_its_statistics() -> None:
    cfg = ShadowingConfig(enabled=True, bias_mean_m=0.1, bias_sigma_ln=0.4,
                          quality=(90, 210), miss_prob=0.2)
    d = run_decoded(1500, seed=41, motion="still", clock_case="synchronous", shadowing=cfg)
    shadowed = np.array([t.shadowed for t in d.truths])
    missed = np.array([t.missed for t in d.truths])
    nlos = np.array([t.nlos for t in d.truths])
    bias = np.array([t.nlos_bias_m for t in d.truths])
    # the rest pose: R1, R2 and R4 behind the torso for both agents, R3 in sight
    assert (shadowed == np.array([True, True, False, True])).all()
    n_sh = int(shadowed.sum())
    assert abs(missed.sum() / n_sh - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n_sh)
    assert (missed <= shadowed).all() and (nlos == (shadowed & ~missed)).all()
    # log-normal: the log of the bias has the configured spread, the bias the mean
    b = bias[nlos]
    assert (bias[~nlos] == 0).all() and (b > 0).all()
    assert abs(b.mean() - 0.1) < 4 * 0.1 * math.sqrt(math.exp(0.4**2) - 1) / math.sqrt(b.size)
    assert abs(np.log(b).std() - 0.4) < 4 * 0.4 / math.sqrt(2 * b.size)
    # the bias is in the bytes: decoded error − bias is the ordinary ranging noise
    err = np.array([r.ranges_m - t.distances_m for r, t in zip(d.ranges, d.truths, strict=True)])
    rest = err[nlos] - b
    assert abs(rest.std() - PAPER_SIGMA_M) < 5 * PAPER_SIGMA_M / math.sqrt(2 * rest.size)
    assert abs(rest.mean()) < 5 * PAPER_SIGMA_M / math.sqrt(rest.size)
    # quality: shadowed uniform in 90..210, line of sight 200..255: they overlap
    q = np.array([r.quality for r in d.ranges])
    assert q[nlos].min() == 90 and q[nlos].max() == 210
    assert q[~shadowed].min() >= 200
    assert ((q[nlos] >= 200).mean()) == pytest.approx(11 / 121, abs=0.02)
    ranges = np.array([r.ranges_m for r in d.ranges])
    assert (q[missed] == 0).all() and np.isnan(ranges[missed]).all()


def test_shadow_misses_count_as_lost_blinks() -> None:
    d = run_decoded(250, seed=42, motion="random", shadowing=ON)
    statuses = [f.frame for f in d.frames if isinstance(f.frame, HubStatus)]
    assert statuses
    lost = sum(int(t.missed.sum()) for t in d.all_truths if t.t_s < 1.0)
    assert lost > 0 and statuses[0].blinks_lost == lost


def test_shadowing_leaves_the_other_links_as_they_were() -> None:
    _, off = SimulatedHub(SimConfig(seed=43, motion="random")).stream(300)
    _, on = SimulatedHub(SimConfig(seed=43, motion="random", shadowing=ON)).stream(300)
    for a, b in zip(off, on, strict=True):
        clear = ~b.shadowed
        np.testing.assert_array_equal(a.quality[clear], b.quality[clear])
        assert a.tx_time == b.tx_time
        np.testing.assert_array_equal(a.positions_m, b.positions_m)
    assert any(t.shadowed.any() for t in on) and not any(t.shadowed.any() for t in off)


def test_iid_nlos_and_shadowing_add_up() -> None:
    from sim_device.radio import RadioConfig

    d = run_decoded(400, seed=44, motion="still", clock_case="synchronous", shadowing=ON,
                    radio=RadioConfig(nlos_prob=0.3, nlos_bias_m=(0.2, 0.2)))
    shadowed = np.array([t.shadowed for t in d.truths])
    nlos = np.array([t.nlos for t in d.truths])
    bias = np.array([t.nlos_bias_m for t in d.truths])
    # R3 is in sight: only the i.i.d. option biases it, by exactly 0.2 m
    r3 = nlos[:, :, 2]
    assert 0.2 < r3.mean() < 0.4 and np.allclose(bias[:, :, 2][r3], 0.2)
    both = nlos & shadowed & (bias > 0.2)
    assert both.any()  # shadowed links that also drew the i.i.d. bias carry both


# --- the command line ---------------------------------------------------------------

def test_cli_options_build_the_shadowing_config() -> None:
    args = build_parser().parse_args(["--link", "file:x", "--shadowing", "on",
                                      "--shadow-bias-m", "0.12", "--shadow-bias-sigma", "0.3",
                                      "--shadow-quality", "50", "230",
                                      "--shadow-miss-prob", "0.05"])
    cfg = config_from_args(args)
    assert cfg.shadowing == ShadowingConfig(enabled=True, bias_mean_m=0.12, bias_sigma_ln=0.3,
                                            quality=(50, 230), miss_prob=0.05)
    default = config_from_args(build_parser().parse_args(["--link", "file:x"]))
    assert default.shadowing == ShadowingConfig() and not default.shadowing.enabled


@pytest.mark.parametrize(("args", "message"), [
    (["--shadowing", "on", "--shadow-miss-prob", "1.5"],
     "shadowing.miss_prob (--shadow-miss-prob): 1.5 must be a probability"),
    (["--shadowing", "on", "--shadow-quality", "0", "100"],
     "shadowing.quality (--shadow-quality): (0, 100) must be"),
    (["--shadow-bias-m", "-0.1"], "shadowing.bias_mean_m (--shadow-bias-m): -0.1 must be"),
    (["--shadowing", "yes"], "argument --shadowing: invalid choice: 'yes'"),
])
def test_cli_shadowing_errors_exit_2_naming_the_option(args: list[str], message: str,
                                                        tmp_path: object) -> None:
    out = subprocess.run(sim_command("--link", "file:/dev/null", "--rounds", "1", *args),
                         env=sim_env(), cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2
    assert message in out.stderr


def test_truth_start_record_says_what_shadowing_ran() -> None:
    hub = SimulatedHub(SimConfig(shadowing=ON))
    rec = hub.start_record()
    assert rec["shadowing"]["enabled"] is True and rec["shadowing"]["bias_mean_m"] == 0.08
    assert rec["torso"] == hub.body.torso.to_dict()  # type: ignore[union-attr]
    assert SimulatedHub(SimConfig()).start_record()["shadowing"] is None
