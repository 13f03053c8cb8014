"""The pipeline shared by run and replay: body order, deadline budget, predictor policy,
pose messages; and the daemon's reader on real bytes from the simulator."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.ranges import RoundRanges
from gateway.config import default_config
from gateway.handoff import NewestWins
from gateway.messages import Delivery, PoseEncoder
from gateway.pipeline import Pipeline
from gateway.reader import PeriodEstimator, Reader, RoundItem
from gateway.result import RoundResult
from sim_device.hub import SimConfig, SimulatedHub
from solver.kinematics import distances, positions

REPO = Path(__file__).resolve().parent.parent


class CountingPredictor:
    """A real predictor wrapped to count resets (the policy is what is under test)."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.resets = 0

    def predict(self, t_s: float):  # type: ignore[no-untyped-def]
        return self.inner.predict(t_s)  # type: ignore[attr-defined]

    def update(self, t_s: float, result: object) -> None:
        self.inner.update(t_s, result)  # type: ignore[attr-defined]

    def reset(self) -> None:
        self.resets += 1
        self.inner.reset()  # type: ignore[attr-defined]

    def smoothed(self):  # type: ignore[no-untyped-def]
        return self.inner.smoothed()  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def pipe() -> Pipeline:
    from solver.predict import make_predictor

    cfg = default_config()
    p = Pipeline(cfg, predictor=CountingPredictor(make_predictor("previous", cfg.body)))
    p.warm_up()
    return p


def _round(body, seq: int, t: float, order: tuple[int, ...]) -> RoundRanges:  # type: ignore[no-untyped-def]
    az = np.array([0.4, 0.9])
    po = np.array([1.3, 1.0])
    d = distances(body, positions(body, az, po))
    rows = [body.radio_ids.index(rid) for rid in order]
    return RoundRanges(seq=seq, hub_time_s=t, agent_ids=order, ranges_m=d[rows],
                       quality=np.full(d[rows].shape, 200, dtype=np.uint8),
                       groups=tuple(None for _ in order))


def test_rows_go_to_body_order_and_absent_agents_are_nan(pipe: Pipeline) -> None:
    body = pipe.body
    rr = _round(body, 1, 0.0, (2, 1))  # wrist first on the wire
    meas = pipe.measurements(rr)
    want = distances(body, positions(body, np.array([0.4, 0.9]), np.array([1.3, 1.0])))
    np.testing.assert_allclose(meas.ranges_m, want)
    only_wrist = replace(rr, agent_ids=(2,), ranges_m=rr.ranges_m[:1], quality=rr.quality[:1])
    meas = pipe.measurements(only_wrist)
    assert np.all(np.isnan(meas.ranges_m[0])) and np.all(meas.quality[0] == 0)
    np.testing.assert_allclose(meas.ranges_m[1], want[1])


def _pose(pipe: Pipeline, out: RoundResult, gateway_id: str = "g") -> dict[str, Any]:
    return PoseEncoder(pipe.body, gateway_id).pose(out, Delivery(skipped=0, latency_us=1.0))


def _agent_messages(pipe: Pipeline, out: RoundResult) -> dict[str, Any]:
    import json

    _, agents = PoseEncoder(pipe.body, "g").encode(out, Delivery(0, 1.0), lambda _: True)
    return {name: json.loads(text) for name, text in agents.items()}


def test_pose_message_and_solution(pipe: Pipeline) -> None:
    # a new track is "init" and not valid for its first rounds (solver.track)
    first = pipe.process(_round(pipe.body, 3, 0.96, (1, 2)), received_unix_s=4.96)
    assert [a["valid"] for a in _pose(pipe, first)["agents"]] == [False, False]
    assert [a["track"] for a in _pose(pipe, first)["agents"]] == ["init", "init"]
    for k in range(4, 7):
        pipe.process(_round(pipe.body, k, 0.97 + 0.01 * (k - 4), (1, 2)))
    out = pipe.process(_round(pipe.body, 7, 1.0, (1, 2)), received_unix_s=5.0)
    p = _pose(pipe, out)
    assert (p["gateway"], p["seq"], p["hub_time"], p["time"]) == ("g", 7, 1.0, 5.0)
    assert [a["name"] for a in p["agents"]] == ["elbow", "wrist"]
    want = positions(pipe.body, np.array([0.4, 0.9]), np.array([1.3, 1.0]))
    for k, a in enumerate(p["agents"]):
        assert a["valid"]
        np.testing.assert_allclose(a["position"], want[k], atol=1e-6)
    assert set(p["offsets"]) == {"elbow", "wrist"}
    agent = _agent_messages(pipe, out)["wrist"]
    assert agent["name"] == "wrist" and agent["seq"] == 7
    assert agent["position"] == p["agents"][1]["position"]


def test_predictor_reset_policy(pipe: Pipeline) -> None:
    pred = pipe.predictor
    pipe.process(_round(pipe.body, 10, 10.0, (1, 2)), epoch=0)
    before = pred.resets
    pipe.process(_round(pipe.body, 11, 10.01, (1, 2)), epoch=0)
    pipe.process(_round(pipe.body, 13, 10.03, (1, 2)), epoch=0)  # lost frames: coast
    assert pred.resets == before
    out = pipe.process(_round(pipe.body, 14, 11.0, (1, 2)), epoch=0)  # gap > reset_gap_s
    assert out.predictor_reset == "gap" and pred.resets == before + 1
    out = pipe.process(_round(pipe.body, 1, 11.01, (1, 2)), epoch=1)  # hub rebooted
    assert out.predictor_reset == "reboot"
    assert pipe.resets["reboot"] >= 1 and pipe.resets["gap"] >= 1


def test_deadline_budget_follows_the_period(pipe: Pipeline) -> None:
    s = pipe.cfg.solver
    assert pipe.deadline_budget_s(None) == pytest.approx(s.deadline_fraction * s.initial_period_s)
    assert pipe.deadline_budget_s(0.001) == pytest.approx(0.0005)
    assert pipe.deadline_budget_s(1e-6) == s.deadline_min_s
    assert pipe.deadline_budget_s(10.0) == s.deadline_max_s


def test_period_estimator_ignores_gaps() -> None:
    p = PeriodEstimator(max_step_s=0.5)
    for k in range(10):
        p.update(k * 0.01)
    p.update(5.0)  # a gap
    p.update(5.02)  # one lost round
    assert p.period_s == pytest.approx(0.01)


def test_reader_on_simulated_bytes_epochs_and_skips() -> None:
    """The daemon's reader over real simulator bytes, including a reboot: every round
    reaches the hand-off, the reboot bumps the epoch, a busy solver means skips."""
    from sim_device.faults import FaultConfig

    # newest-wins only: the reader sizes the hand-off from the configuration
    cfg = replace(default_config(), handoff_depth=1)
    hub = SimulatedHub(SimConfig(seed=2, rate_hz=100, faults=FaultConfig(reboot_at=(0.5,))))
    data = b"".join(hub.flush() + [w for w, _ in hub.rounds(100)])
    h: NewestWins[RoundItem] = NewestWins()
    reader = Reader(cfg, h, None, threading.Event())
    reader.feed(data, 0, 0.0)
    assert reader.rounds >= 99  # the decoder may need the first frame to synchronise
    assert reader.epoch == 1
    assert h.put_count == reader.rounds and h.skipped == reader.rounds - 1
    item = h.get(0)
    assert item is not None and item.epoch == 1 and item.period_s == pytest.approx(0.01)


def test_reader_sizes_the_handoff_for_the_measured_period() -> None:
    """At 1 kHz the queue must hold every round of the catch-up wait (51), not the
    8 it starts with for the initial 100 Hz guess, or a stall drops rounds by capacity."""
    from gateway.handoff import handoff_limits

    cfg = default_config()
    h: NewestWins[RoundItem] = NewestWins(handoff_limits(cfg, 0.01).capacity)
    assert h.capacity == 8
    hub = SimulatedHub(SimConfig(seed=4, rate_hz=1000))
    reader = Reader(cfg, h, None, threading.Event())
    reader.feed(b"".join(w for w, _ in hub.rounds(60)), 0, 0.0)
    period = reader.period.period_s
    assert period == pytest.approx(0.001, rel=1e-3)
    # 51 at exactly 1 ms; the hub's clock makes the measured period a few ppm off
    assert h.capacity == handoff_limits(cfg, period).capacity in (51, 52)


@pytest.mark.parametrize("hello_lost", [False, True])
def test_a_reboot_costs_no_accuracy_even_when_its_hello_is_lost(hello_lost: bool) -> None:
    """A hub reboot is announced by a HELLO whose seq does not follow (the protocol's
    only signal). When that frame is lost the decoder cannot call it a reboot — it counts
    a seq gap instead — but the poses after the restart must stay as good as with the
    HELLO. Replayed through the daemon's reader and pipeline (gateway.replay)."""
    from gateway.replay import replay
    from sim_device.faults import FaultConfig
    from solver.api import Angles
    from solver.crlb import crlb

    faults = FaultConfig(reboot_at=(1.0,), reboot_gap_s=0.3,
                         at=(("lose_frames", 1.3),) if hello_lost else ())
    hub = SimulatedHub(SimConfig(seed=5, rate_hz=100, faults=faults))
    data, truths = hub.stream(250)
    cfg = default_config()
    poses: list[dict[str, Any]] = []
    encoder = PoseEncoder(cfg.body, cfg.gateway_id)
    stats = replay(cfg, [data], lambda r, dl: poses.append(encoder.pose(r, dl)))
    dec = stats.decoder
    assert dec["hub_reboots"] == (0 if hello_lost else 1)
    assert (dec["seq_gaps"] > 0) is hello_lost  # the lost HELLO shows as a seq gap
    assert len(poses) == len(truths) == 250 and stats.converged == 250
    boot = next(i for i, t in enumerate(truths) if t.boot == 1)
    errors, bounds = [], []
    for t, pose in zip(truths[boot:], poses[boot:], strict=True):
        assert pose["seq"] == t.seq
        est = np.array([a["position"] for a in pose["agents"]])
        errors.append(np.sum((est - t.positions_m) ** 2, axis=1))
        bounds.append(crlb(cfg.body, Angles(t.azimuth, t.polar)).rmse_bound_m ** 2)
    # after the reboot: mean squared error within 3x the bound per agent, as live
    assert np.all(np.mean(errors, axis=0) < 3.0 * np.mean(bounds, axis=0))


def test_a_round_that_breaks_the_loop_costs_only_itself(
        caplog: pytest.LogCaptureFixture) -> None:
    """The daemon's real loop (no Zenoh, no serial: just the hand-off): a round whose
    ranges do not fit the body (3 anchors for a 4-anchor body, as a buggy or mismatched
    source could hand over) makes the solve raise; that is logged with its seq, counted,
    and the next, good round is solved and counted as published."""
    import logging
    import time

    from gateway.daemon import Daemon

    d = Daemon(default_config())
    d.pipeline.warm_up()
    body = d.pipeline.body
    good = _round(body, 8, 0.01, tuple(body.radio_ids))
    bad = replace(good, seq=7, hub_time_s=0.0, ranges_m=good.ranges_m[:, :3],
                  quality=good.quality[:, :3])
    now = time.perf_counter_ns()
    loop = threading.Thread(target=d._serve)
    with caplog.at_level(logging.ERROR, logger="gateway.loop"):
        loop.start()
        d.handoff.put(RoundItem(bad, now, time.time(), 0, 0.01), now)
        d.handoff.put(RoundItem(good, now, time.time(), 0, 0.01), now)
        end = time.monotonic() + 30
        while d.loop.published < 1 and time.monotonic() < end:
            time.sleep(0.01)
        d.request_stop()
        loop.join(10)
    assert not loop.is_alive()
    assert d.loop.published == 1 and d.handoff.taken == 2
    assert d.loop.not_converged >= 1
    assert any("round 7 failed" in r.getMessage() for r in caplog.records)


def test_a_pose_with_a_mirror_twin_does_not_claim_a_small_position_std() -> None:
    """The hardening report's coplanar harness: four anchors in one plane with the
    shoulder in it. Many estimates land on the mirror image; each published
    position_std must then cover that error instead of the 1-2 cm of the local fit."""
    from solver.kinematics import distances, positions

    base = default_config()
    flat = replace(base.body, anchors=tuple(
        replace(a, position_m=(a.position_m[0], a.position_m[1], 0.0))
        for a in base.body.anchors))
    pipe = Pipeline(replace(base, body=flat))
    rng = np.random.default_rng(11)
    sigma = flat.sigma_matrix
    errs, stds = [], []
    for k in range(120):
        az = rng.uniform(-np.pi, np.pi, 2)
        po = np.arccos(rng.uniform(-1, 1, 2))
        truth = positions(flat, az, po)
        d = distances(flat, truth) + rng.normal(0.0, 1.0, sigma.shape) * sigma
        rr = RoundRanges(seq=k, hub_time_s=1.0 * k, agent_ids=flat.radio_ids, ranges_m=d,
                         quality=np.full(d.shape, 200, dtype=np.uint8),
                         groups=tuple(None for _ in flat.radio_ids))
        out = pipe.process(rr)  # 1 s apart: every round a cold start
        est = np.asarray(out.solution.positions_m)
        errs.append(np.linalg.norm(est - truth, axis=1))
        stds.append(out.position_std_m())
    err, std = np.array(errs), np.array(stds, dtype=float)
    wrong = err > 0.05  # in the mirror's basin
    assert wrong.sum() > 20  # the case is real
    # honest: the claimed std is of the order of the error it makes
    assert np.mean(std[wrong] >= 0.3 * err[wrong]) > 0.9


def test_a_round_conflicting_with_an_accepted_seq_is_not_solved_twice() -> None:
    """A rogue frame reusing the seq of a round already solved (other bytes, valid CRC)
    is flagged by the decoder; the reader hands only the first to the solver."""
    from drivers.protocol import encode_frame

    hub = SimulatedHub(SimConfig(seed=3, rate_hz=100))
    wires = [w for w, _ in hub.rounds(6)]
    cfg = default_config()
    h: NewestWins[RoundItem] = NewestWins(64)
    reader = Reader(cfg, h, None, threading.Event())
    reader.feed(b"".join(wires[:4]), 0, 0.0)
    seqs = [item.ranges.seq for item in iter(lambda: h.get(0.0), None)]
    from drivers.decoder import decode_all

    frames, _ = decode_all(wires[3])
    rr = next(d.frame for d in frames if d.frame.__class__.__name__ == "RangingRound")
    rogue = encode_frame(replace(rr, hub_time=rr.hub_time + 1))
    reader.feed(rogue + b"".join(wires[4:]), 0, 0.0)
    later = [item.ranges.seq for item in iter(lambda: h.get(0.0), None)]
    assert rr.seq in seqs and rr.seq not in later and len(later) >= 1
    assert reader.driver.counters()["seq_conflicts"] == 1


def test_the_reader_hands_off_what_the_python_driver_gives() -> None:
    """The reader's compiled driver (drivers.compiled) hands off, round for round, the
    RoundRanges the Python StreamDecoder + RangeConverter give on a damaged stream
    (losses, repeats, reorders, rogue frames, reboots), and counts what they count."""
    from drivers.decoder import StreamDecoder
    from drivers.errors import RangeError
    from drivers.protocol import HubStatus, RangingRound, encode_frame
    from drivers.ranges import RangeConfig, RangeConverter

    hub = SimulatedHub(SimConfig(seed=5, rate_hz=100))
    wires = [w for w, _ in hub.rounds(300)]
    rng = np.random.default_rng(5)
    stream = bytearray()
    for k, w in enumerate(wires):
        fault = rng.integers(0, 12)
        if fault == 0:
            continue  # lost
        stream += w
        if fault == 1:
            stream += w  # repeated
        elif fault == 2:
            bad = bytearray(w)
            bad[rng.integers(0, len(w) - 1)] ^= 0x10
            stream += bad
        elif fault == 3:
            stream += encode_frame(HubStatus((k * 7919) % 65536, 1000, 4, 15, 0, 0))
    class Keep:
        """A sink that keeps every round (a hand-off drops the oldest when full)."""

        capacity = 1

        def __init__(self) -> None:
            self.items: list[RoundItem] = []

        def put(self, item: RoundItem, t_ns: int | None = None) -> bool:
            self.items.append(item)
            return False

    cfg = default_config()
    sink = Keep()
    reader = Reader(cfg, sink, None, threading.Event())
    for a in range(0, len(stream), 1000):
        reader.feed(bytes(stream[a : a + 1000]), 0, 0.0)
    got = [item.ranges for item in sink.items]

    dec = StreamDecoder()
    conv = RangeConverter(RangeConfig.from_body(cfg.body))
    want: list[RoundRanges] = []
    for a in range(0, len(stream), 1000):
        for d in dec.feed(bytes(stream[a : a + 1000])):
            if isinstance(d.frame, RangingRound):
                if not d.conflict:
                    with contextlib.suppress(RangeError):
                        want.append(conv.convert(d.frame, d.reboot, late=d.late))
            else:
                conv.feed(d)
    assert len(got) == len(want) > 200
    for a, b in zip(got, want, strict=True):
        assert (a.seq, a.hub_time_s, a.agent_ids, a.groups, a.clocks, a.late) == \
            (b.seq, b.hub_time_s, b.agent_ids, b.groups, b.clocks, b.late)
        assert a.ranges_m.tobytes() == b.ranges_m.tobytes()
        assert a.quality.tobytes() == b.quality.tobytes()
    assert reader.driver.counters() == dec.counters()
    assert reader.driver.range_counters() == conv.counters()
    assert reader.rounds == len(got)


_INTERIM_SCRIPT = """
import sys
from numba.core import event

compiled = []


class Listener(event.Listener):
    def on_start(self, ev):
        compiled.append(str(ev.data.get("dispatcher")))

    def on_end(self, ev):
        pass


event.register("numba:compile", Listener())
from dataclasses import replace

from drivers.interpreted import InterpretedDriver
from drivers.kernels.layout import EV_ROUND, EV_TYPE
from drivers.ranges import RangeConfig
from gateway.config import default_config
from gateway.messages import Delivery, PoseEncoder
from gateway.pipeline import Pipeline
from sim_device.hub import SimConfig, SimulatedHub

hub = SimulatedHub(SimConfig(body=sys.argv[1], seed=3, rate_hz=100))
cfg = replace(default_config(), body=hub.body)
pipe = Pipeline(cfg, interim=True)
assert pipe.tracker is None and pipe.stage == "interim"
driver = InterpretedDriver(RangeConfig.from_body(cfg.body), skip_conflicts=True)
encoder = PoseEncoder(cfg.body, "t")
res = driver.feed(hub.stream(60)[0])
n = valid = 0
for k, ev in enumerate(res.frames.tolist()):
    if ev[EV_TYPE] == 1 and ev[EV_ROUND] >= 0:
        out = pipe.process(res.round_ranges(k))
        encoder.encode(out, Delivery(skipped=0, latency_us=0.0, wait_us=0.0), None)
        n += 1
        valid += int(out.solution.valid.all())
pipe.model_fit.status()
print(n, valid, len(compiled), compiled[:3])
"""


@pytest.mark.parametrize("body", ["paper_arm", "full_body"])
def test_the_interim_path_runs_without_compiling_anything(body: str, tmp_path: Path) -> None:
    """The first start's interim path (docs/daemon.md) must never wait for numba: in a
    fresh process with an empty cache, decoding, solving, the model fit and encoding
    sixty rounds compile nothing (numba's compile events), and the poses are valid."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "empty"))
    r = subprocess.run([sys.executable, "-c", _INTERIM_SCRIPT, body], env=env,
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    n, valid, n_compiled, _names = r.stdout.split(maxsplit=3)
    assert int(n) == 60 and int(n_compiled) == 0, r.stdout
    assert int(valid) >= 55, r.stdout
