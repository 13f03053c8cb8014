"""Self-calibration (issue 12): the simulated wearer, the body file writer, the bundle
adjustment's model and Jacobians, the method on synthetic sessions, and the real
``uwb-gateway calibrate`` command on a simulated capture."""

from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from gateway_helpers import gateway_argv, sim_argv, subprocess_env
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_device.errors import ConfigError
from sim_device.wearer import WearerPerturbation
from solver.body import body_from_dict, builtin_body, load_body
from solver.body_toml import body_to_toml, write_body
from solver.calibrate import (
    CHANGED,
    BundleModel,
    CalibrationData,
    CalibrationError,
    calibrate,
    tangent_bases,
)
from solver.kinematics import positions

M_PER_TICK = 299_792_458.0 / (128 * 499.2e6)


# --- the wearer and the body file -------------------------------------------------------

@settings(max_examples=20, deadline=None)
@given(name=st.sampled_from(["paper_arm", "full_body"]), seed=st.integers(0, 2**31),
       case=st.sampled_from(["synchronous", "group", "asynchronous", "partial"]))
def test_body_file_round_trip_of_any_wearer(name: str, seed: int, case: str) -> None:
    nominal = builtin_body(name).with_clock_case(case)
    wearer = WearerPerturbation(limbs=0.02, anchors=0.01, rx_delays=25,
                                tx_delays=25).apply(nominal, seed)
    back = body_from_dict(tomllib.loads(body_to_toml(wearer, ["a header"])))
    assert back == wearer
    assert back.to_dict() == wearer.to_dict()  # description and torso too


def test_wearer_draws_within_its_bounds_and_is_seeded() -> None:
    nominal = builtin_body("full_body")
    pert = WearerPerturbation.parse("limbs=0.02, anchors=0.01, delays=25")
    a, b = pert.apply(nominal, 7), pert.apply(nominal, 7)
    assert a == b and pert.apply(nominal, 8) != a
    dl = a.lengths - nominal.lengths
    dr = np.linalg.norm(a.anchor_positions - nominal.anchor_positions, axis=1)
    drx = np.array([x.rx_delay_ticks for x in a.anchors])
    dtx = np.array([x.tx_delay_ticks for x in a.agents])
    assert np.all(np.abs(dl) <= 0.02) and np.all(dr <= 0.01)
    assert np.all(np.abs(drx) <= 25) and np.all(np.abs(dtx) <= 25)
    assert np.std(dl) > 0.005 and np.std(drx) > 5  # they do move
    assert [j.position_m for j in a.joints] == [j.position_m for j in nominal.joints]
    assert a.radio_ids == nominal.radio_ids and a.groups == nominal.groups
    assert WearerPerturbation().apply(nominal, 1).to_dict()["anchors"] == \
        nominal.to_dict()["anchors"]


@pytest.mark.parametrize("spec, needle", [
    ("limbs", "expected KEY=VALUE"), ("legs=0.1", "unknown key"),
    ("limbs=abc", "not a number"), ("anchors=-1", "must be a finite number ≥ 0"),
])
def test_wearer_spec_errors_name_the_problem(spec: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        WearerPerturbation.parse(spec)


def test_wearer_that_breaks_the_body_is_refused() -> None:
    with pytest.raises(ConfigError, match="invalid body"):
        WearerPerturbation(limbs=5.0).apply(builtin_body("paper_arm"), 0)


def test_write_body_reports_an_unwritable_path(tmp_path: Path) -> None:
    from solver.errors import BodyError

    with pytest.raises(BodyError, match="cannot write"):
        write_body(builtin_body("paper_arm"), tmp_path / "missing" / "b.toml")


# --- the model and its Jacobians ---------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(["paper_arm", "full_body"]),
       case=st.sampled_from(["synchronous", "group", "asynchronous", "partial"]),
       seed=st.integers(0, 2**31))
def test_jacobians_match_finite_differences(name: str, case: str, seed: int) -> None:
    body = builtin_body(name).with_clock_case(case)
    m = BundleModel(body, M_PER_TICK)
    rng = np.random.default_rng(seed)
    t = 3
    u = rng.normal(size=(t, body.n_agents, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    b = rng.normal(scale=0.1, size=(t, m.ng))
    theta = m.nominal + rng.normal(scale=1e-2, size=m.n_global) * np.where(
        np.isin(m.kinds, ["rx_delay", "tx_delay"]), 100.0, 1.0)
    basis = tangent_bases(u)
    jl, jg = m.jacobians(theta, u, basis)
    h = 1e-6
    for p in range(m.n_global):
        d = np.zeros(m.n_global)
        d[p] = h
        fd = (m.predict(theta + d, u, b) - m.predict(theta - d, u, b)).reshape(t, -1) / (2 * h)
        np.testing.assert_allclose(jg[:, :, p], fd, atol=1e-6, err_msg=m.names[p])
    for a in range(body.n_agents):
        for c in range(2):
            def moved(s: float, a: int = a, c: int = c) -> np.ndarray:
                v = u.copy()
                v[:, a] += s * basis[:, a, c]
                v /= np.linalg.norm(v, axis=-1, keepdims=True)
                return m.predict(theta, v, b).reshape(t, -1)
            fd = (moved(h) - moved(-h)) / (2 * h)
            np.testing.assert_allclose(jl[:, :, 2 * a + c], fd, atol=1e-6)
    for g in range(m.ng):
        d = np.zeros_like(b)
        d[:, g] = h
        fd = (m.predict(theta, u, b + d) - m.predict(theta, u, b - d)).reshape(t, -1) / (2 * h)
        np.testing.assert_allclose(jl[:, :, 2 * body.n_agents + g], fd, atol=1e-6)


def test_model_ranges_are_the_kinematic_distances_plus_delays() -> None:
    body = builtin_body("paper_arm").with_clock_case("asynchronous")
    m = BundleModel(body, M_PER_TICK)
    az, po = np.array([0.3, -1.0]), np.array([1.2, 2.0])
    pos = positions(body, az, po)
    u = np.stack([pos[0], pos[1] - pos[0]]) / 0.3
    theta = m.nominal.copy()
    theta[m.sl_rx] += [1.0, 0.0, 0.0, 0.0]
    pred = m.predict(theta, u[None], np.array([[0.5, -0.25]]))[0]
    d = np.linalg.norm(pos[:, None] - body.anchor_positions[None], axis=-1)
    expect = d + np.array([[0.5], [-0.25]]) + np.array([M_PER_TICK, 0, 0, 0])[None]
    np.testing.assert_allclose(pred, expect, atol=1e-12)


# --- the method on synthetic sessions (no tracker: directions drawn, ranges exact + noise)

def _synthetic(true: object, nominal: object, rounds: int, seed: int,
               init_noise: float = 0.02) -> CalibrationData:
    """Ranges of ``true`` (a Body) as the driver would make them with ``nominal``'s
    delays, over random limb directions; initial directions perturbed."""
    from solver.body import Body

    assert isinstance(true, Body) and isinstance(nominal, Body)
    rng = np.random.default_rng(seed)
    mt = BundleModel(true, M_PER_TICK)
    u = rng.normal(size=(rounds, true.n_agents, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    b = rng.normal(scale=0.5, size=(rounds, true.n_groups))
    # the driver removed the nominal delays, the true ones are in the ranges
    rx_nom = np.array([a.rx_delay_ticks for a in nominal.anchors])
    tx_nom = np.array([a.tx_delay_ticks for a in nominal.agents])
    ranges = mt.predict(mt.nominal, u, b) + M_PER_TICK * (
        (mt.nominal[mt.sl_rx] - rx_nom)[None, None, :]
        + (mt.nominal[mt.sl_tx] - tx_nom)[None, :, None])
    ranges = ranges + rng.normal(scale=true.range_sigma_m, size=ranges.shape)
    u0 = u + rng.normal(scale=init_noise, size=u.shape)
    return CalibrationData(ranges_m=ranges, quality=np.full(ranges.shape, 230, np.uint8),
                           directions=u0 / np.linalg.norm(u0, axis=-1, keepdims=True))


def test_synchronous_session_recovers_lengths_anchors_and_delays() -> None:
    nominal = builtin_body("paper_arm").with_clock_case("synchronous")
    true = WearerPerturbation(limbs=0.02, anchors=0.01, rx_delays=25).apply(nominal, 3)
    data = _synthetic(true, nominal, 1500, seed=1)
    res = calibrate(nominal, data, M_PER_TICK)
    got = res.body
    assert np.max(np.abs(got.lengths - true.lengths)) < 2e-3
    pts_t = np.vstack([true.anchor_positions, [0.0, 0.0, 0.0]])
    pts_g = np.vstack([got.anchor_positions, [0.0, 0.0, 0.0]])
    dist = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    assert np.max(np.abs(dist(pts_g) - dist(pts_t))) < 3e-3
    rx_err = [g.rx_delay_ticks - t.rx_delay_ticks
              for g, t in zip(got.anchors, true.anchors, strict=True)]
    assert np.max(np.abs(rx_err)) < 1.0
    # the fit: residuals at the noise after, far above it before
    assert res.residual_rms_after_m < 1.3 * true.range_sigma_m < res.residual_rms_before_m
    # names, ids, joints, groups and noise kept
    assert got.radio_ids == nominal.radio_ids and got.joints == nominal.joints
    assert [a.clock_group for a in got.agents] == [a.clock_group for a in nominal.agents]
    assert got.range_sigma_m == nominal.range_sigma_m and got.torso == nominal.torso
    # the one exact degeneracy of synchronous clocks is named
    assert any("trades against" in w.advice for w in res.weak)


def test_asynchronous_session_keeps_transmit_delays_and_says_why() -> None:
    nominal = builtin_body("paper_arm").with_clock_case("asynchronous")
    true = WearerPerturbation(limbs=0.02, anchors=0.01, rx_delays=25).apply(nominal, 5)
    data = _synthetic(true, nominal, 1500, seed=2)
    res = calibrate(nominal, data, M_PER_TICK)
    by = {p.name: p for p in res.parameters}
    for agent in nominal.agents:
        p = by[f"{agent.name}.tx_delay_ticks"]
        assert p.verdict == "kept: unobservable" and p.value == p.nominal
    assert any("absorb" in w.advice for w in res.weak)
    # the limbs are observable and move towards the truth, within a few σ
    for j, agent in enumerate(nominal.agents):
        p = by[f"{agent.name}.length_m"]
        assert p.verdict == CHANGED
        assert abs(p.estimate - true.lengths[j]) < max(4 * p.sigma, 1e-3)
    # the receive delays' differences are recovered (their mean is not observable)
    rx_true = np.array([a.rx_delay_ticks for a in true.anchors])
    rx_got = np.array([a.rx_delay_ticks for a in res.body.anchors])
    assert np.max(np.abs((rx_got - rx_got.mean()) - (rx_true - rx_true.mean()))) < 1.5


def test_too_few_rounds_and_wrong_shapes_are_refused() -> None:
    body = builtin_body("paper_arm")
    data = _synthetic(body, body, 10, seed=0)
    with pytest.raises(CalibrationError, match="usable rounds"):
        calibrate(body, data, M_PER_TICK)
    with pytest.raises(CalibrationError, match="do not fit body"):
        calibrate(builtin_body("full_body"), data, M_PER_TICK)


# --- the command, as a user runs it -------------------------------------------------------

def _run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(gateway_argv(*args), env=subprocess_env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def sync_capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A 20 s synchronous capture of a simulated wearer, its true body and a config."""
    tmp = tmp_path_factory.mktemp("calib")
    cap, true = tmp / "session.bin", tmp / "true.toml"
    r = subprocess.run(sim_argv("--link", f"file:{cap}", "--duration", "20", "--motion",
                                "random", "--clock-case", "synchronous", "--seed", "4",
                                "--wearer-perturb", "limbs=0.02,anchors=0.01,rx_delays=25",
                                "--wearer-seed", "9", "--wearer-out", str(true)),
                       env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cfg = tmp / "gateway.toml"
    cfg.write_text('[body]\nbuiltin = "paper_arm"\nclock_case = "synchronous"\n')
    return cap, true, cfg


def test_calibrate_command_writes_a_body_that_tracks_better(
        sync_capture: tuple[Path, Path, Path], tmp_path: Path) -> None:
    cap, true_path, cfg = sync_capture
    out, report = tmp_path / "wearer.toml", tmp_path / "report.json"
    r = _run("calibrate", str(cap), "--config", str(cfg), "--output", str(out),
             "--report", str(report))
    assert r.returncode == 0, r.stderr
    assert "calibrate: pass" in r.stderr  # progress on stderr
    header = r.stdout.splitlines()[0].split()
    assert header[:5] == ["parameter", "nominal", "estimate", "1", "sigma"]
    assert "R4.rx_delay_ticks" in r.stdout and "wrist.length_m" in r.stdout
    body, true = load_body(out), load_body(true_path)
    nominal = builtin_body("paper_arm").with_clock_case("synchronous")
    assert body.radio_ids == nominal.radio_ids and body.agent_names == nominal.agent_names
    err_cal = np.abs(body.lengths - true.lengths)
    err_nom = np.abs(nominal.lengths - true.lengths)
    assert np.all(err_cal < np.maximum(0.5 * err_nom, 3e-3))
    rx = np.array([a.rx_delay_ticks for a in body.anchors])
    rx_true = np.array([a.rx_delay_ticks for a in true.anchors])
    assert np.max(np.abs(rx - rx_true)) < 2.0
    rep = json.loads(report.read_text())
    assert rep["accepted"] is True
    assert rep["tracking_median_residual_m"]["calibrated"] < \
        0.5 * rep["tracking_median_residual_m"]["nominal"]
    assert rep["residual_rms_m"]["after"] < rep["residual_rms_m"]["before"]
    assert {p["verdict"] for p in rep["parameters"]} <= {
        "changed", "kept: unobservable", "kept: within noise"}
    assert {"value", "sigma", "nominal", "estimate"} <= set(rep["parameters"][0])
    assert rep["correlations"] and "rejected_share" in rep["robust_weights"]
    # the written body is a configuration's body as it stands
    cfg2 = tmp_path / "cfg2.toml"
    cfg2.write_text(f'[body]\nfile = "{out}"\n')
    r2 = _run("check-config", str(cfg2))
    assert r2.returncode == 0, r2.stderr


def test_calibrate_command_errors_are_specific(sync_capture: tuple[Path, Path, Path],
                                               tmp_path: Path) -> None:
    cap = sync_capture[0]
    r = _run("calibrate", str(tmp_path / "nope.bin"), "--output", str(tmp_path / "b.toml"))
    assert r.returncode == 2 and "no such capture" in r.stderr
    r = _run("calibrate", str(cap), "--output", str(tmp_path / "no" / "b.toml"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    full = tmp_path / "full.toml"
    full.write_text('[body]\nbuiltin = "full_body"\n')
    r = _run("calibrate", str(cap), "--config", str(full), "--output", str(tmp_path / "b.toml"))
    assert r.returncode == 2 and "fits the body" in r.stderr
    assert not (tmp_path / "b.toml").exists()


def test_a_correct_nominal_body_changes_only_within_noise() -> None:
    from solver.calibrate import KEPT_UNOBSERVABLE

    nominal = builtin_body("paper_arm").with_clock_case("synchronous")
    res = calibrate(nominal, _synthetic(nominal, nominal, 400, seed=3), M_PER_TICK)
    # the nominal body is the truth here: nothing may change beyond noise
    for p in res.parameters:
        if p.verdict == CHANGED:
            assert abs(p.value - p.nominal) < 5 * p.sigma + 1e-12, p
        else:
            assert p.value == p.nominal or p.verdict == KEPT_UNOBSERVABLE
