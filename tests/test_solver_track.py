"""The tracker (solver.track, solver.kernels.track): its numerics, robust weights, coasting,
restarts, the posterior bound, and what it does to NLOS, misses and mirror jumps in a
capture made by the simulated hub and replayed through the gateway's pipeline."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import ConfigError, config_from_dict, default_config
from gateway.pipeline import Pipeline
from gateway.replay import replay
from gateway.result import RoundResult
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.radio import RadioConfig
from solver.api import Angles, Measurements
from solver.body import builtin_body
from solver.crlb import crlb, motion_psd, posterior_crlb
from solver.errors import OptionError
from solver.kernels import track as tk
from solver.kernels.geometry import tangent_basis
from solver.kinematics import distances, positions
from solver.production import ProductionSolver
from solver.track import Tracker, TrackerSettings

ARM = builtin_body("paper_arm")


# --- numerics -----------------------------------------------------------------------

unit3 = st.tuples(*(st.floats(-1, 1) for _ in range(3))).filter(
    lambda v: math.sqrt(sum(x * x for x in v)) > 0.1)


@given(unit3, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
@settings(max_examples=200, deadline=None)
def test_a_move_keeps_the_direction_unit_and_the_basis_orthonormal(v, d0, d1) -> None:
    u = np.array(v) / np.linalg.norm(v)
    basis = np.empty((1, 2, 3))
    tangent_basis(u[None, :], 0, basis)
    e = basis[0]
    out = np.empty(3)
    tk._move(u, e, d0, d1, out)
    assert abs(np.linalg.norm(out) - 1.0) < 1e-12
    np.testing.assert_allclose(e @ e.T, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(e @ out, 0.0, atol=1e-12)
    # the geodesic distance moved is the tangent step's length
    moved = math.atan2(float(np.linalg.norm(np.cross(u, out))), float(u @ out))
    assert abs(moved - math.hypot(d0, d1)) < 1e-9


@given(st.floats(0.0005, 0.02), st.floats(0.01, 0.3))
@settings(max_examples=30, deadline=None)
def test_the_nlos_density_is_a_density(sd: float, mu: float) -> None:
    x = np.linspace(-10 * sd, 12 * mu + 10 * sd, 40001)
    p = np.array([tk._emg_pdf(e, sd, mu) for e in x])
    assert np.all(p >= 0)
    assert abs(np.trapezoid(p, x) - 1.0) < 2e-3


@given(st.floats(1e-4, 0.5), st.floats(0.001, 0.2), st.floats(0.0005, 0.01))
@settings(max_examples=200, deadline=None)
def test_robust_weights_keep_short_ranges_and_drop_long_ones(prior: float, e: float,
                                                              sd: float) -> None:
    v = sd * sd
    g_pos = tk._los_gamma(e, v, prior, 0.08)
    g_neg = tk._los_gamma(-e, v, prior, 0.08)
    assert 0.0 <= g_pos <= 1.0 and 0.0 <= g_neg <= 1.0
    # a positive bias cannot make a range short: -e is at least as likely LOS as +e
    assert g_neg >= g_pos - 1e-12
    # far out on the long side the range is NLOS whatever the prior
    assert tk._los_gamma(20 * sd + 0.05, v, prior, 0.08) < 0.01
    # no NLOS prior: every range keeps its weight
    assert tk._los_gamma(e, v, 0.0, 0.08) == 1.0


def test_the_quality_byte_maps_to_a_prior_monotonically() -> None:
    s = TrackerSettings()
    t = s.nlos_prior_table()
    assert t.shape == (256,) and t[0] == 0.0
    assert np.all(np.diff(t[1:]) <= 0)  # better quality, less suspicion
    assert abs(t[20] - s.nlos_prior_bad) < 0.01 and abs(t[255] - s.nlos_prior_good) < 0.01


@pytest.mark.parametrize(("field", "value"), [("adapt_min", 2.0), ("nlos_prior_bad", 1.0),
                                              ("reinit_after", 0), ("nlos_mean_m", -1.0)])
def test_settings_out_of_range_are_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(OptionError, match=field):
        dataclasses.replace(TrackerSettings(), **{field: value}).validated()


def test_tracker_keys_are_checked_on_load() -> None:
    with pytest.raises(ConfigError, match=r"tracker\.adapt_min"):
        config_from_dict({"tracker": {"adapt_min": 0.0}})
    with pytest.raises(ConfigError, match=r"tracker\.angle_accel_psd"):
        config_from_dict({"tracker": {"angle_accel_psd": "fast"}})
    cfg = config_from_dict({"tracker": {"enabled": False, "adapt_max": 50.0}})
    assert not cfg.tracker.enabled and cfg.tracker.settings().adapt_max == 50.0


# --- the tracker on synthetic rounds --------------------------------------------------

def _rounds(body, n: int, rng: np.random.Generator, dt: float = 0.01, offsets_at=None):
    """A slow smooth motion: (t, azimuth, polar, ranges) per round, ranges with the
    body's σ and an offset per group: fixed, or ``offsets_at(k)`` in round k."""
    fixed = rng.uniform(-0.3, 0.3, body.n_groups)
    for k in range(n):
        t = k * dt
        az = np.array([0.3 + 0.4 * math.sin(0.7 * t), 0.5 + 0.3 * math.sin(1.1 * t)])
        po = np.array([1.4 + 0.3 * math.cos(0.5 * t), 1.2 + 0.2 * math.cos(0.9 * t)])
        offs = np.concatenate([fixed if offsets_at is None else offsets_at(k), [0.0]])
        d = distances(body, positions(body, az, po)) + offs[body.group_index][:, None]
        yield t, az, po, d + rng.normal(0.0, 1.0, d.shape) * body.sigma_matrix


def _track(body, rounds, tracker: Tracker, solver: ProductionSolver, edit=None):
    out = []
    for k, (t, az, po, r) in enumerate(rounds):
        q = np.full(r.shape, 230, dtype=np.uint8)
        if edit is not None:
            r, q = edit(k, r.copy(), q)
        m = Measurements(ranges_m=r, quality=q)
        init = tracker.predict(t)
        raw = solver.solve(m, init)
        out.append((positions(body, az, po), raw, tracker.update(t, m, raw)))
    return out


def _clock_rounds(body, n: int, rng: np.random.Generator, jump_at: int | None = None):
    """:func:`_rounds` whose group offsets move as the driver leaves them: a different
    coarse reference every round (centimetres of jump) that the offset step undoes, so
    the step is exact; at ``jump_at`` the clock restarts (0.5 m jump) and the step is
    NaN, as the driver reports it. Yields (t, az, po, ranges, steps, true offsets)."""
    table = rng.uniform(-0.05, 0.05, (n, body.n_groups))
    if jump_at is not None:
        table[jump_at:] += 0.5
    prev = None
    for k, (t, az, po, r) in enumerate(_rounds(body, n, rng, offsets_at=table.__getitem__)):
        offs = table[k]
        if prev is None or k == jump_at:
            steps = dict.fromkeys(body.groups, math.nan)
        else:
            steps = dict(zip(body.groups, (offs - prev).tolist(), strict=True))
        prev = offs
        yield t, az, po, r, steps, offs


def _track_clock(body, rounds, tracker: Tracker, solver: ProductionSolver, use_steps: bool):
    """Offset errors (tracked, raw) per round and group, m, and the track states."""
    out = []
    for t, _az, _po, r, steps, offs in rounds:
        m = Measurements(ranges_m=r, quality=np.full(r.shape, 230, dtype=np.uint8))
        raw = solver.solve(m, tracker.predict(t, steps if use_steps else None))
        tr = tracker.update(t, m, raw)
        err_t = [tr.solution.offsets_m[g] - o for g, o in zip(body.groups, offs, strict=True)]
        err_r = [raw.offsets_m[g] - o for g, o in zip(body.groups, offs, strict=True)]
        out.append((err_t, err_r, tr.state))
    return out


@pytest.mark.parametrize("case", ["group", "asynchronous"])
def test_the_offset_steps_let_the_tracker_follow_each_clock(case: str) -> None:
    """With the driver's steps the tracked offsets average over rounds (a clock of small
    white phase); without them each round's offset is free (known only through the
    round's ranges and the tracked pose)."""
    body = ARM.with_clock_case(case)
    ts = TrackerSettings(offset_phase_std_m=0.0005, offset_accel_psd=0.01)
    rms = {}
    for use in (True, False):
        out = _track_clock(body, _clock_rounds(body, 800, np.random.default_rng(5)),
                           Tracker(body, ts), ProductionSolver(body), use)[200:]
        et = np.array([o[0] for o in out])
        er = np.array([o[1] for o in out])
        rms[use] = (float(np.sqrt(np.mean(et ** 2))), float(np.sqrt(np.mean(er ** 2))))
    assert rms[True][0] < 0.75 * rms[False][0]


def test_a_clock_restart_frees_the_offset_and_the_track_goes_on() -> None:
    """A NaN step (the driver lost the clock's continuity: a relock, a reboot) with a
    0.5 m jump of the offset: the round's offset is free, so the jump is neither taken
    for NLOS on every range nor a lost track."""
    body = ARM.with_clock_case("asynchronous")
    out = _track_clock(body, _clock_rounds(body, 400, np.random.default_rng(6), jump_at=300),
                       Tracker(body, TrackerSettings(offset_phase_std_m=0.0005)),
                       ProductionSolver(body), True)
    assert all(s == ("tracking", "tracking") for _, _, s in out[10:])
    err = np.abs(np.array([o[0] for o in out[300:]]))
    assert err.max() < 0.01


@pytest.mark.parametrize("case", ["synchronous", "asynchronous"])
def test_the_tracked_error_is_below_the_single_frame_one_and_its_covariance_honest(
        case: str) -> None:
    body = ARM.with_clock_case(case)
    out = _track(body, _rounds(body, 1500, np.random.default_rng(4)), Tracker(body),
                 ProductionSolver(body))[100:]
    err_t = np.array([np.linalg.norm(tr.solution.positions_m - p, axis=1) for p, _, tr in out])
    err_r = np.array([np.linalg.norm(raw.positions_m - p, axis=1) for p, raw, _ in out])
    assert np.all(np.sqrt((err_t ** 2).mean(0)) < 0.8 * np.sqrt((err_r ** 2).mean(0)))
    # normalised estimation error squared: its rank when the covariance is honest (the
    # elbow moves on a sphere: rank 2; the wrist: 3)
    nees = np.array([[d @ np.linalg.pinv(c, rcond=1e-8, hermitian=True) @ d for d, c in
                      zip(tr.solution.positions_m - p, tr.solution.covariance_m2, strict=True)]
                     for p, _, tr in out])
    assert np.all(np.mean(nees, axis=0) < np.array([2.0, 3.0]) * 1.6)
    assert all(tr.state == ("tracking", "tracking") for _, _, tr in out)


def test_a_long_range_is_rejected_and_counted() -> None:
    body = ARM.with_clock_case("asynchronous")

    def nlos(k, r, q):
        if k >= 200 and k % 10 == 0:
            r[1, 2] += 0.10  # the wrist's range to R3, 10 cm too long, quality unchanged
        return r, q

    tracker = Tracker(body)
    out = _track(body, _rounds(body, 400, np.random.default_rng(5)), tracker,
                 ProductionSolver(body), nlos)
    hit = [tr for k, (_, _, tr) in enumerate(out) if k >= 200 and k % 10 == 0]
    assert all(tr.ranges_rejected[1] == 1 and tr.ranges_used[1] == 3 for tr in hit)
    assert tracker.rejected[1, 2] == len(hit) and tracker.rejected.sum() == len(hit)
    err = [np.linalg.norm(tr.solution.positions_m[1] - p[1]) for (p, _, tr) in out[200:]]
    assert max(err) < 0.03


def test_an_agent_without_ranges_coasts_and_stays_valid_while_its_sigma_allows() -> None:
    body = ARM.with_clock_case("synchronous")

    def blind(k, r, q):
        if k >= 300:
            r[1, :] = np.nan
            q[1, :] = 0
        return r, q

    s = TrackerSettings(max_position_std_m=0.02)
    out = _track(body, _rounds(body, 400, np.random.default_rng(6)), Tracker(body, s),
                 ProductionSolver(body), blind)
    coast = [tr for _, _, tr in out[300:]]
    assert all(tr.coasting[1] and not tr.coasting[0] for tr in coast)
    std = [math.sqrt(np.trace(tr.solution.covariance_m2[1])) for tr in coast]
    assert all(b > a for a, b in itertools.pairwise(std))  # grows every round
    valid = [bool(tr.solution.valid[1]) for tr in coast]
    assert valid[0] and not valid[-1]
    assert all(v == (sd <= 0.02) for v, sd in zip(valid, std, strict=True))
    assert all(tr.solution.valid[0] for tr in coast)  # the elbow still has its ranges


def test_no_track_until_the_raw_solve_is_valid_then_init() -> None:
    body = ARM.with_clock_case("synchronous")
    tracker = Tracker(body)
    rounds = list(_rounds(body, 6, np.random.default_rng(7)))
    t, _, _, r = rounds[0]
    empty = Measurements(ranges_m=np.full(r.shape, np.nan), quality=np.zeros(r.shape, np.uint8))
    solver = ProductionSolver(body)
    assert tracker.predict(t) is None
    tr = tracker.update(t, empty, solver.solve(empty, None))
    assert tr.state == ("none", "none") and not tr.solution.valid.any()
    assert np.isnan(tr.solution.positions_m).all()
    out = _track(body, rounds[1:], tracker, solver)
    states = [tr.state for _, _, tr in out]
    assert states[:3] == [("init", "init")] * 3
    assert not any(tr.solution.valid.any() for _, _, tr in out[:3])
    assert states[3] == ("tracking", "tracking") and out[3][2].solution.valid.all()


# --- the posterior bound --------------------------------------------------------------

def test_the_posterior_bound_lies_below_the_single_frame_bound_and_meets_it_for_fast_motion(
        ) -> None:
    body = ARM.with_clock_case("asynchronous")
    rows = list(_rounds(body, 200, np.random.default_rng(8)))
    az = np.array([r[1] for r in rows])
    po = np.array([r[2] for r in rows])
    single = np.array([crlb(body, Angles(a, p)).rmse_bound_m for a, p in zip(az, po, strict=True)])
    tight = posterior_crlb(body, az, po, 0.01, 1.0).rmse_bound_m
    loose = posterior_crlb(body, az, po, 0.01, 1e9).rmse_bound_m
    assert np.all(tight[20:] < 0.7 * single[20:])
    np.testing.assert_allclose(loose[5:], single[5:], rtol=1e-3)
    q = motion_psd(az, po, 0.01)
    assert 0 < q < 1.0  # the slow test motion


# --- captures from the simulated hub through the gateway's pipeline -----------------

def _replay(case: str, radio: RadioConfig, n: int = 2000, seed: int = 1
            ) -> tuple[list[RoundResult], dict]:
    hub = SimulatedHub(SimConfig(body="paper_arm", motion="random", clock_case=case,
                                 seed=seed, radio=radio))
    data, truths = hub.stream(n)
    cfg = dataclasses.replace(default_config(), body=ARM.with_clock_case(case))
    out: list[RoundResult] = []
    replay(cfg, [data], lambda r, d: out.append(r), pipeline=Pipeline(cfg))
    return out, {t.seq: t for t in truths}


def _errors(out: list[RoundResult], truth: dict, start: int = 50):
    rows = [(r, truth[r.seq]) for r in out if r.seq in truth][start:]
    err_t = np.array([np.linalg.norm(r.solution.positions_m - t.positions_m, axis=1)
                      for r, t in rows])
    err_r = np.array([np.linalg.norm(r.track.raw.positions_m - t.positions_m, axis=1)
                      for r, t in rows])
    bound = np.array([crlb(ARM.with_clock_case("asynchronous"),
                           Angles(t.azimuth, t.polar)).rmse_bound_m for _, t in rows])
    return err_t, err_r, bound, rows


def test_a_raw_solve_in_another_basin_does_not_move_the_track() -> None:
    """The single-round solve jumping to another basin for a round or two (here: the pose
    reflected across the anchors' principal plane, what a mirror solution looks like)
    leaves the published pose where the ranges and the motion put it."""
    from solver.observability import body_geometry, reflect_angles

    body = ARM.with_clock_case("asynchronous")
    normal = np.asarray(body_geometry(body).plane_normal)

    def run(jump: bool) -> tuple[np.ndarray, float, int]:
        solver = ProductionSolver(body)
        tracker = Tracker(body)
        published, apart = [], math.inf
        for k, (t, az, po, r) in enumerate(_rounds(body, 300, np.random.default_rng(9))):
            m = Measurements(ranges_m=r, quality=np.full(r.shape, 230, np.uint8))
            raw = solver.solve(m, tracker.predict(t))
            if jump and k in (150, 200, 201):
                raz, rpo = reflect_angles(az, po, normal)
                twin = positions(body, raz, rpo)
                apart = min(apart, np.linalg.norm(twin - positions(body, az, po), axis=1).max())
                raw = dataclasses.replace(raw, angles=Angles(raz, rpo), positions_m=twin)
            published.append(tracker.update(t, m, raw).solution.positions_m)
        return np.array(published), apart, tracker.tracks_started

    clean, _, _ = run(False)
    jumped, apart, started = run(True)
    assert apart > 0.05  # the twins are elsewhere
    np.testing.assert_array_equal(jumped, clean)
    assert started == 1


def test_a_lost_track_restarts_from_the_raw_solve() -> None:
    """The body jumps (a track that no longer fits its ranges): most ranges are rejected,
    and after reinit_after rounds the track restarts from the single-round solve."""
    body = ARM.with_clock_case("synchronous")
    solver = ProductionSolver(body)
    tracker = Tracker(body)
    errs = []
    for k, (t, az, po, r) in enumerate(_rounds(body, 300, np.random.default_rng(10))):
        if k >= 150:
            az = az + 1.2
            d = distances(body, positions(body, az, po))
            r = d + np.random.default_rng(k).normal(0.0, 1.0, d.shape) * body.sigma_matrix
        m = Measurements(ranges_m=r, quality=np.full(r.shape, 230, np.uint8))
        tr = tracker.update(t, m, solver.solve(m, tracker.predict(t)))
        errs.append(np.linalg.norm(tr.solution.positions_m - positions(body, az, po),
                                   axis=1).max())
    assert tracker.tracks_started == 2
    assert max(errs[150 + tracker.settings.reinit_after + 2:]) < 0.03


@pytest.mark.parametrize(("radio", "limit"), [
    (RadioConfig(nlos_prob=0.05, nlos_bias_m=(0.03, 0.15), nlos_quality=(20, 90)), 1.3),
    (RadioConfig(nlos_prob=0.05, nlos_bias_m=(0.03, 0.15), nlos_quality=(200, 255)), 2.0),
    (RadioConfig(miss_prob=0.05), 1.2),
], ids=["nlos-low-quality", "nlos-uninformative", "missing"])
def test_nlos_and_missed_receptions_through_replay_meet_the_targets(radio, limit) -> None:
    out, truth = _replay("asynchronous", radio)
    err_t, _, bound, rows = _errors(out, truth)
    ratio = np.sqrt((err_t ** 2).mean(0)) / np.sqrt((bound ** 2).mean(0))
    assert np.all(ratio <= limit), ratio
    invalid = np.mean([~r.solution.valid for r, _ in rows], axis=0)
    assert np.all(invalid <= 0.02)
    if radio.nlos_prob:
        nlos = sum(int(np.count_nonzero(t.nlos)) for _, t in rows)
        rejected = sum(int(r.track.ranges_rejected.sum()) for r, _ in rows)
        assert rejected >= 0.8 * nlos


def test_a_hub_reboot_restarts_the_tracks() -> None:
    cfg = default_config()
    pipe = Pipeline(cfg)
    hub = SimulatedHub(SimConfig(seed=2))
    data, _ = hub.stream(30)
    states: list[tuple[str, ...]] = []
    replay(cfg, [data], lambda r, d: states.append(r.track.state), pipeline=pipe)
    assert states[-1] == ("tracking", "tracking")
    from drivers.ranges import RoundRanges

    body = cfg.body
    d = distances(body, positions(body, np.array([0.3, 0.5]), np.array([1.4, 1.2])))
    rr = RoundRanges(seq=1, hub_time_s=100.0, agent_ids=body.radio_ids, ranges_m=d,
                     quality=np.full(d.shape, 230, np.uint8), groups=("elbow", "wrist"))
    after = pipe.process(rr, epoch=7)
    assert after.predictor_reset == "reboot"
    assert after.track.state == ("init", "init")
    assert pipe.tracker_status()["tracks_started"] == 2


@pytest.mark.parametrize("seed", [0, 2])
def test_a_full_body_cold_start_is_right_or_says_it_is_not(seed: int) -> None:
    """The robust-tracking issue's case: the first single-round solve of a full-body
    capture put a leg a metre off with a good fit. New tracks are "init" and not valid
    until the next rounds confirm them; a disagreement restarts them at once."""
    body = builtin_body("full_body")
    hub = SimulatedHub(SimConfig(body="full_body", motion="random", seed=seed))
    data, truths = hub.stream(40)
    truth = {t.seq: t for t in truths}
    cfg = dataclasses.replace(default_config(), body=body)
    out: list[RoundResult] = []
    replay(cfg, [data], lambda r, d: out.append(r), pipeline=Pipeline(cfg))
    for r in out:
        err = np.linalg.norm(r.solution.positions_m - truth[r.seq].positions_m, axis=1)
        assert not np.any(r.solution.valid & (err > 0.10)), (r.seq, err, r.track.state)
    assert out[0].track.state[0] == "init" and not out[0].solution.valid.any()
    assert out[-1].solution.valid.all()


def test_after_warm_up_the_live_rounds_compile_nothing() -> None:
    """A kernel first compiled in the live loop stalls it for tens of seconds (all rounds
    skipped): Pipeline.warm_up must have compiled every specialisation a round uses."""
    import solver.kernels.frame as frame_kernels

    def overloads() -> dict[str, int]:
        return {f"{m.__name__}.{n}": len(getattr(m, n).overloads)
                for m in (tk, frame_kernels) for n in dir(m)
                if hasattr(getattr(m, n), "overloads")}

    cfg = default_config()
    pipe = Pipeline(cfg)
    pipe.warm_up()
    before = overloads()
    data, _ = SimulatedHub(SimConfig(seed=3)).stream(30)
    replay(cfg, [data], lambda r, d: None, pipeline=pipe, use_deadline=True)
    after = overloads()
    assert {k: v for k, v in after.items() if v != before.get(k)} == {}
