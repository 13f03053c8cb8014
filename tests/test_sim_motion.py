"""Motions: every built-in on every body is smooth, plausible, seeded; files replay."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_device.cli import build_parser, config_from_args
from sim_device.errors import MotionError
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.motion import (
    FAST_MOTIONS,
    MOTIONS,
    POLE_MARGIN,
    FileMotion,
    make_motion,
    roles,
)
from sim_device.shadowing import chord_inside_m
from solver.body import Body, builtin_body, load_body
from solver.kinematics import positions

CUSTOM_BODY = """
name = "two_arms"
[[anchors]]
name = "A"
position_m = [0.0, 0.1, 0.05]
[[anchors]]
name = "B"
position_m = [-0.2, 0.3, 0.0]
[[anchors]]
name = "C"
position_m = [-0.1, 0.5, 0.1]
[[joints]]
name = "s1"
position_m = [0.05, 0.0, 0.0]
[[joints]]
name = "s2"
position_m = [-0.25, 0.0, 0.0]
[[agents]]
name = "a1"
radio_id = 10
parent = "s1"
length_m = 0.3
[[agents]]
name = "a2"
radio_id = 11
parent = "a1"
length_m = 0.25
[[agents]]
name = "b1"
radio_id = 12
parent = "s2"
length_m = 0.3
"""


@pytest.fixture(scope="module")
def bodies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    p = tmp_path_factory.mktemp("bodies") / "two_arms.toml"
    p.write_text(CUSTOM_BODY)
    return {"paper_arm": builtin_body("paper_arm"), "full_body": builtin_body("full_body"),
            "two_arms": load_body(p)}


@pytest.mark.parametrize("motion", MOTIONS)
@pytest.mark.parametrize("body_name", ["paper_arm", "full_body", "two_arms"])
def test_builtin_motions_are_smooth_and_stay_off_the_poles(
    bodies: dict[str, object], body_name: str, motion: str
) -> None:
    body = bodies[body_name]
    m = make_motion(motion, body, seed=7)  # type: ignore[arg-type]
    t = np.arange(0.0, 30.0, 0.01)
    az, po = m.evaluate(t)
    assert az.shape == po.shape == (t.size, m.n_agents)
    assert np.isfinite(az).all() and np.isfinite(po).all()
    assert po.min() >= POLE_MARGIN - 1e-12 and po.max() <= math.pi - POLE_MARGIN + 1e-12
    # Smooth: no angle moves more than 0.05 rad in 10 ms (≈ 5 rad/s), no azimuth jumps.
    # The fast motions turn limbs at up to ≈ 13 rad/s, and a forearm passing 0.35 rad
    # from the pole turns its azimuth faster still: 0.4 rad per 10 ms is still no jump.
    step = 0.4 if motion in FAST_MOTIONS else 0.05
    assert np.abs(np.diff(az, axis=0)).max() < step
    assert np.abs(np.diff(po, axis=0)).max() < step
    # Limbs stay attached: every agent at its limb's length from its parent joint.
    p = positions(body, az[123], po[123])  # type: ignore[arg-type]
    parents = body.parent_index  # type: ignore[attr-defined]
    base = body.base_points  # type: ignore[attr-defined]
    for j, length in enumerate(body.lengths):  # type: ignore[attr-defined]
        parent = base[j] if parents[j] < 0 else p[parents[j]]
        assert np.linalg.norm(p[j] - parent) == pytest.approx(length, rel=1e-9)


@pytest.mark.parametrize("motion", ["walk", "reach", "fig4", "random", "calibration"])
def test_moving_motions_actually_move_the_wrist(bodies: dict[str, object], motion: str) -> None:
    body = bodies["paper_arm"]
    m = make_motion(motion, body, seed=1)  # type: ignore[arg-type]
    t = np.arange(0.0, 8.0, 0.05)
    az, po = m.evaluate(t)
    wrist = np.array([positions(body, az[k], po[k])[1] for k in range(t.size)])  # type: ignore[arg-type]
    extent = np.ptp(wrist, axis=0)
    assert extent.max() > 0.10, f"{motion}: wrist moved only {extent} m"


def test_still_does_not_move(bodies: dict[str, object]) -> None:
    m = make_motion("still", bodies["full_body"])  # type: ignore[arg-type]
    az, po = m.evaluate(np.array([0.0, 1.7, 100.0]))
    assert np.ptp(az, axis=0).max() == 0.0 and np.ptp(po, axis=0).max() == 0.0


def test_walk_is_periodic_and_opposes_left_and_right(bodies: dict[str, object]) -> None:
    body = bodies["full_body"]
    m = make_motion("walk", body)  # type: ignore[arg-type]
    a0, a1 = m(0.3), m(0.3 + 1.0 / 0.9)
    np.testing.assert_allclose(a0.polar, a1.polar, atol=1e-9)
    # Left and right upper arms half a cycle apart: z (forward) components opposite.
    t = np.array([0.25 / 0.9])
    az, po = m.evaluate(t)
    names = body.agent_names  # type: ignore[attr-defined]
    le, re = names.index("left_elbow"), names.index("right_elbow")
    p = positions(body, az[0], po[0])  # type: ignore[arg-type]
    assert p[le, 2] > 0.05 and p[re, 2] < -0.05


def test_random_motion_is_seeded(bodies: dict[str, object]) -> None:
    body = bodies["paper_arm"]
    t = np.linspace(0, 10, 50)
    a = make_motion("random", body, seed=3).evaluate(t)  # type: ignore[arg-type]
    b = make_motion("random", body, seed=3).evaluate(t)  # type: ignore[arg-type]
    c = make_motion("random", body, seed=4).evaluate(t)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a[0], b[0])
    assert np.abs(a[1] - c[1]).max() > 0.05


def test_roles_from_names_and_tree(bodies: dict[str, object]) -> None:
    r = {a.name: role for a, role in zip(bodies["full_body"].agents,  # type: ignore[attr-defined]
                                           roles(bodies["full_body"]), strict=True)}  # type: ignore[arg-type]
    assert (r["left_elbow"].kind, r["left_elbow"].side, r["left_elbow"].level) == ("arm", 1.0, 0)
    assert (r["right_hand"].kind, r["right_hand"].side, r["right_hand"].level) == ("arm", -1.0, 2)
    assert r["left_knee"].kind == "leg" and r["right_toe"].kind == "foot" and r["right_toe"].toe
    assert r["left_heel"].kind == "foot" and not r["left_heel"].toe
    assert r["head_top"].kind == "head"
    # no names to go by: side from the joint's x against the anchors' centroid
    two = {a.name: role for a, role in zip(bodies["two_arms"].agents,  # type: ignore[attr-defined]
                                             roles(bodies["two_arms"]), strict=True)}  # type: ignore[arg-type]
    assert two["a1"].side == 1.0 and two["a2"].side == 1.0 and two["b1"].side == -1.0


@pytest.mark.parametrize("motion", FAST_MOTIONS)
@pytest.mark.parametrize("body_name", ["paper_arm", "full_body"])
def test_fast_motions_move_the_wrist_at_5_m_per_s(body_name: str, motion: str) -> None:
    # measured as a tracker would see it: from the truth trajectory, round to round
    hub = SimulatedHub(SimConfig(body=body_name, motion=motion, rate_hz=100.0, seed=3))
    _, truths = hub.stream(300)  # 3 s: two punches of each arm, one swing of each
    pos = np.array([t.positions_m for t in truths])          # (rounds, agents, 3)
    blink = np.array([t.blink_t_s for t in truths])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) / np.diff(blink, axis=0)
    names = hub.body.agent_names
    wrists = [j for j, n in enumerate(names) if "wrist" in n]
    assert wrists
    for j in wrists:
        assert 5.0 <= speed[:, j].max() <= 10.0, (names[j], speed[:, j].max())
    # only the arms move
    still = [j for j, r in enumerate(roles(hub.body)) if r.kind != "arm"]
    assert all(speed[:, j].max() < 1e-9 for j in still)


def _segment_angles(body: Body, p: np.ndarray) -> np.ndarray:
    """Per agent whose parent is an agent: the angle between its limb and the parent's
    (the joint's flexion), rad; shape (n_times, n_agents), NaN elsewhere."""
    parents = body.parent_index
    out = np.full(p.shape[:2], np.nan)
    for j in range(body.n_agents):
        k = int(parents[j])
        if k < 0:
            continue
        kk = int(parents[k])
        start = np.broadcast_to(body.base_points[k], p[:, k].shape) if kk < 0 else p[:, kk]
        u, v = p[:, k] - start, p[:, j] - p[:, k]
        cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        out[:, j] = np.arccos(np.clip(cos, -1.0, 1.0))
    return out


@pytest.mark.parametrize("motion", FAST_MOTIONS)
@pytest.mark.parametrize("body_name", ["paper_arm", "full_body"])
def test_fast_motions_stay_within_joint_limits_and_outside_the_torso(
    bodies: dict[str, object], body_name: str, motion: str
) -> None:
    body = bodies[body_name]
    assert isinstance(body, Body) and body.torso is not None
    m = make_motion(motion, body)
    t = np.arange(0.0, 4.8, 0.002)  # two periods of either
    az, po = m.evaluate(t)
    p = np.array([positions(body, az[k], po[k]) for k in range(t.size)])
    # elbows (and the wrist joint of the full body's hands) flex within 0..150°
    flex = _segment_angles(body, p)
    assert np.nanmax(flex) <= math.radians(150.0) and np.nanmin(flex) >= 0.0
    # the shoulder never lifts an upper arm more than 90° from hanging (+y)
    for j, r in enumerate(roles(body)):
        if r.kind == "arm" and r.level == 0:
            u = p[:, j] - body.base_points[j]
            lift = np.arccos(np.clip(u[:, 1] / np.linalg.norm(u, axis=-1), -1.0, 1.0))
            assert lift.max() <= math.radians(90.0), (body.agent_names[j], lift.max())
    # no limb goes through the torso: every agent stays outside its volume
    nudge = p + np.array([1e-4, 0.0, 0.0])
    assert (chord_inside_m(p, nudge, body.torso) == 0.0).all()


def test_cli_takes_the_fast_motions() -> None:
    for motion in FAST_MOTIONS:
        args = build_parser().parse_args(["--link", "file:x", "--motion", motion])
        assert config_from_args(args).motion == motion


def test_unknown_motion_names_the_choices(bodies: dict[str, object]) -> None:
    with pytest.raises(MotionError, match="choose one of still, walk"):
        make_motion("dance", bodies["paper_arm"])  # type: ignore[arg-type]


# --- files --------------------------------------------------------------------------

def test_csv_motion_interpolates_and_holds(tmp_path: Path, bodies: dict[str, object]) -> None:
    p = tmp_path / "m.csv"
    p.write_text("t_s,elbow_az,elbow_po,wrist_az,wrist_po\n"
                 "# comment\n"
                 "0.0, 1.0, 1.5, 2.0, 1.2\n"
                 "1.0, 1.2, 1.3, 2.4, 1.0\n")
    m = FileMotion(bodies["paper_arm"], p)  # type: ignore[arg-type]
    a = m(0.5)
    np.testing.assert_allclose(a.azimuth, [1.1, 2.2])
    np.testing.assert_allclose(a.polar, [1.4, 1.1])
    np.testing.assert_allclose(m(-3.0).azimuth, [1.0, 2.0])  # before: first pose
    np.testing.assert_allclose(m(9.0).polar, [1.3, 1.0])  # after: last pose
    assert m.duration_s == 1.0


def test_jsonl_motion_unwraps_azimuth_and_accepts_names(tmp_path: Path,
                                                       bodies: dict[str, object]) -> None:
    p = tmp_path / "m.jsonl"
    lines = [
        {"event": "start", "t_s": 0.0},
        {"t_s": 0.0, "angles": {"elbow": [3.1, 1.5], "wrist": [0.0, 1.0]}},
        {"t_s": 2.0, "azimuth": [-3.1, 0.2], "polar": [1.5, 1.2]},
    ]
    p.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    m = FileMotion(bodies["paper_arm"], p)  # type: ignore[arg-type]
    a = m(1.0)
    # 3.1 → −3.1 crosses ±π: halfway is π, not 0
    assert abs(abs(a.azimuth[0]) - math.pi) < 1e-9
    np.testing.assert_allclose([a.azimuth[1], a.polar[1]], [0.1, 1.1])


def test_motion_file_loops(tmp_path: Path, bodies: dict[str, object]) -> None:
    p = tmp_path / "m.csv"
    p.write_text("0,1,1.5,1,1.5\n2,2,1.5,1,1.5\n")
    m = FileMotion(bodies["paper_arm"], p, loop=True)  # type: ignore[arg-type]
    np.testing.assert_allclose(m(2.5).azimuth[0], m(0.5).azimuth[0])


@pytest.mark.parametrize(("text", "match"), [
    ("0,1,1,1,1\n1,2,2,2\n", r"m\.bad:2: 4 columns, expected 5"),
    ("0,1,1,1,1\n1,2,x,2,2\n", r"m\.bad:2: not a number"),
    ("0,1,1,1,1\n0,2,2,2,2\n", r"sample 2: t_s 0\.0 does not increase"),
    ('{"t_s": 0, "angles": {"elbow": [1, 1], "knee": [1, 1]}}\n', r":1: unknown agent 'knee'"),
    ('{"t_s": 0, "azimuth": [1], "polar": [1]}\n', r":1: 1 azimuths and 1 polar"),
    ('{"azimuth": [1, 1], "polar": [1, 1]}\n', r":1: missing 't_s'"),
    ('{"t_s": 0\n', r":1: not valid JSON"),
    ("# only a comment\n", r"no samples"),
    ("0,nan,1,1,1\n", r":1: non-finite"),
])
def test_bad_motion_files_name_file_and_line(tmp_path: Path, bodies: dict[str, object],
                                             text: str, match: str) -> None:
    p = tmp_path / "m.bad"
    p.write_text(text)
    with pytest.raises(MotionError, match=match):
        FileMotion(bodies["paper_arm"], p)  # type: ignore[arg-type]


def test_missing_motion_file(tmp_path: Path, bodies: dict[str, object]) -> None:
    with pytest.raises(MotionError, match="cannot read motion file"):
        FileMotion(bodies["paper_arm"], tmp_path / "nope.csv")  # type: ignore[arg-type]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(0.3, 2.8)), min_size=2, max_size=6),
       st.floats(0.0, 1.0))
def test_file_motion_interpolation_property(samples: list[tuple[float, float]],
                                            frac: float) -> None:
    body = builtin_body("paper_arm")
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.csv"
        p.write_text("".join(f"{k},{a},{b},{-a},{b}\n" for k, (a, b) in enumerate(samples)))
        m = FileMotion(body, p)
    k = int(frac * (len(samples) - 1) * 0.999)
    t = k + frac
    t = min(t, len(samples) - 1)
    lo = min(math.floor(t), len(samples) - 1)
    hi = min(lo + 1, len(samples) - 1)
    w = t - lo
    a = m(t)
    # polar interpolates linearly between the neighbouring samples; exact at samples
    expect = samples[lo][1] * (1 - w) + samples[hi][1] * w
    assert a.polar[0] == pytest.approx(expect, abs=1e-12)
    assert m(float(lo)).polar[1] == pytest.approx(samples[lo][1], abs=1e-12)
    # azimuth along the shorter arc between the neighbours (across ±π when that is
    # shorter), whatever representative of the angle the motion returns
    a0, a1 = samples[lo][0], samples[hi][0]
    step = math.remainder(a1 - a0, 2 * math.pi)
    for j, sign in ((0, 1.0), (1, -1.0)):  # the file's second agent has azimuth -a
        want = sign * a0 + w * sign * step
        assert math.remainder(a.azimuth[j] - want, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
