"""Faults: each one shows up in exactly the driver counter it should."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_helpers import decode_stream, residuals

from drivers.protocol import Hello
from sim_device.errors import ConfigError
from sim_device.faults import FaultConfig
from sim_device.hub import SimConfig, SimulatedHub
from solver.body import PAPER_SIGMA_M

ERRORS = ("cobs_error", "crc_error", "bad_length", "bad_version", "bad_field", "oversize")


def _run(n_rounds: int = 400, seed: int = 40, **faults: object):  # type: ignore[no-untyped-def]
    hub = SimulatedHub(SimConfig(seed=seed, faults=FaultConfig(**faults)))  # type: ignore[arg-type]
    data, truths = hub.stream(n_rounds)
    return hub, decode_stream(data, hub, truths)


def _errors(c: dict[str, int]) -> dict[str, int]:
    return {k: c[k] for k in ERRORS if c[k]}


def _damaged(hub: SimulatedHub, kind: str) -> list[int]:
    return [e["seq"] for e in hub.fault_log if kind in e["kinds"]]


@pytest.mark.parametrize("kind", ["flip_bits", "drop_bytes", "insert_bytes", "truncate"])
def test_damaged_frames_are_dropped_whole_and_leave_a_seq_gap(kind: str) -> None:
    hub, d = _run(rates={kind: 0.05})
    n = len(_damaged(hub, kind))
    assert n > 5
    c = d.counters
    # every damaged frame is one bad frame: an error of one reason, never more
    assert sum(c[k] for k in ERRORS) == n, _errors(c)
    if kind == "flip_bits":
        assert set(_errors(c)) <= {"crc_error", "cobs_error"}
    assert c["oversize"] == 0
    # the damaged frames are the lost ones (unless the very last frame was damaged)
    last_seq = d.frames[-1].frame.seq
    assert c["seq_gaps"] == sum(1 for s in _damaged(hub, kind) if s != last_seq + 1)
    delivered = {t.seq for t in d.all_truths if t.delivered}
    assert {r.seq for r in d.ranges} == delivered
    assert c["hub_reboots"] == 0


def test_lost_frames_show_as_seq_gaps_only() -> None:
    hub, d = _run(rates={"lose_frames": 0.05})
    n = len(_damaged(hub, "lose_frames"))
    assert n > 5
    assert d.counters["seq_gaps"] == n
    assert _errors(d.counters) == {}
    assert sum(df.lost_before for df in d.frames) == n


def test_unknown_types_are_counted_not_errors() -> None:
    hub, d = _run(rates={"unknown_type": 0.05})
    n = sum(1 for e in hub.fault_log if "unknown_type" in e["stream"])
    assert n > 5
    c = d.counters
    assert c["unknown_type"] == n and c["seq_gaps"] == 0 and _errors(c) == {}
    assert c["ranging_round"] == 400


def test_oversize_junk_is_counted_once_per_run() -> None:
    hub, d = _run(rates={"oversize": 0.03})
    n = sum(1 for e in hub.fault_log if "oversize" in e["stream"])
    assert n > 3
    c = d.counters
    assert c["oversize"] == n and c["seq_gaps"] == 0 and c["ranging_round"] == 400
    assert _errors(c) == {"oversize": n}


def test_garbage_bursts_cost_no_frame() -> None:
    hub, d = _run(rates={"garbage": 0.1})
    assert sum(1 for e in hub.fault_log if "garbage" in e["stream"]) > 10
    c = d.counters
    assert c["ranging_round"] == 400 and c["seq_gaps"] == 0
    assert sum(c[k] for k in ERRORS) > 0  # the junk itself is counted


def test_scheduled_faults_fire_once_at_their_time() -> None:
    hub, d = _run(at=(("flip_bits", 0.5), ("lose_frames", 1.0), ("lose_frames", 1.0),
                      ("unknown_type", 2.0)))
    log = hub.fault_log
    assert [e["kinds"] + e["stream"] for e in log] == [["flip_bits"], ["lose_frames"],
                                                      ["unknown_type"]]
    assert [round(e["t_s"], 2) for e in log] == [0.5, 1.0, 2.0]
    c = d.counters
    assert c["seq_gaps"] == 2 and c["unknown_type"] == 1
    assert c["crc_error"] + c["cobs_error"] == 1


def test_duplicated_frames_are_not_counted_as_lost() -> None:
    hub, d = _run(rates={"duplicate": 0.05})
    assert len(_damaged(hub, "duplicate")) > 5
    assert d.counters["seq_gaps"] == 0 and d.counters["hub_reboots"] == 0


def test_duplicated_frames_are_counted_not_returned() -> None:
    hub, d = _run(rates={"duplicate": 0.05})
    n = len(_damaged(hub, "duplicate"))
    assert n > 5
    assert d.counters["frames"] == hub.frames_sent
    assert d.counters["duplicates"] == n
    assert _errors(d.counters) == {}


def test_late_bursts_deliver_held_frames_together() -> None:
    hub = SimulatedHub(SimConfig(seed=41, faults=FaultConfig(at=(("late_burst", 0.5),),
                                                             late_burst_frames=4)))
    ems = []
    for em in hub.emissions():
        ems.append(em)
        if em.t_s > 1.0:
            break
    rounds = [em for em in ems if em.truth is not None]
    held = [em for em in rounds if em.t_s >= 0.5 and not em.wire]
    assert len(held) == 3
    burst = next(em for em in rounds if em.t_s > held[-1].t_s)
    assert burst.wire.count(b"\x00") == 4  # four frames at once, at the last one's time
    # nothing is lost or damaged on the wire
    data = b"".join(em.wire for em in ems)
    d = decode_stream(data, hub, [em.truth for em in rounds if em.truth is not None])
    assert d.counters["seq_gaps"] == 0 and _errors(d.counters) == {}
    assert len(d.ranges) == len(rounds)


def test_reboot_restarts_seq_and_clock_and_says_hello() -> None:
    hub, d = _run(n_rounds=400, reboot_at=(1.5,), reboot_gap_s=0.3)
    c = d.counters
    assert c["hub_reboots"] == 1 and c["seq_gaps"] == 0 and _errors(c) == {}
    idx = next(k for k, f in enumerate(d.frames) if f.reboot)
    f = d.frames[idx].frame
    assert isinstance(f, Hello) and f.seq == 0
    events = [e["event"] for e in hub.events]
    assert events == ["reboot_start", "reboot"]
    assert hub.events[1]["t_s"] == pytest.approx(1.8, abs=0.011)
    # 0.3 s of silence: 30 rounds fewer than the 400 the hub would have made
    assert len(d.ranges) == 400 and d.truths[-1].t_s == pytest.approx(4.3, abs=0.011)
    assert {t.boot for t in d.truths} == {0, 1}
    # the driver's time base never runs backwards, and ranges stay right after it
    t = [r.hub_time_s for r in d.ranges]
    assert all(b > a for a, b in itertools.pairwise(t))
    res, _ = residuals(d, skip=200)
    assert abs(res.std() - PAPER_SIGMA_M) < 0.1 * PAPER_SIGMA_M


def test_unplugged_frames_are_lost_then_the_stream_continues() -> None:
    hub, d = _run(n_rounds=300, unplug_at=(1.0,), unplug_for_s=0.5)
    assert [e["event"] for e in hub.events] == ["unplug", "replug"]
    lost = [t for t in d.all_truths if t.lost == "unplugged"]
    assert len(lost) == 50
    lost_frames = sum(1 for e in hub.fault_log if e["lost"] == "unplugged")
    assert d.counters["seq_gaps"] == lost_frames and d.counters["hub_reboots"] == 0


def test_unplug_that_powers_the_hub_down_reboots_it() -> None:
    hub, d = _run(n_rounds=300, unplug_at=(1.0,), unplug_for_s=0.5, unplug_reboots=True)
    assert [e["event"] for e in hub.events] == ["unplug", "replug", "reboot"]
    assert d.counters["hub_reboots"] == 1 and d.counters["seq_gaps"] == 0


def test_physics_is_untouched_by_unplugs() -> None:
    _, clean = _run(n_rounds=200)
    _, faulty = _run(n_rounds=200, unplug_at=(0.5,), unplug_for_s=0.2)
    a = {t.round: t.distances_m for t in clean.truths}
    for t in faulty.truths:
        np.testing.assert_array_equal(a[t.round], t.distances_m)


def test_fault_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="fault 'gremlins' unknown"):
        FaultConfig(rates={"gremlins": 0.1})
    with pytest.raises(ConfigError, match=r"rate 2\.0"):
        FaultConfig(rates={"flip_bits": 2.0})
    with pytest.raises(ConfigError, match="reboot_at"):
        FaultConfig(reboot_at=(-1.0,))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1),
       st.dictionaries(st.sampled_from(["flip_bits", "drop_bytes", "insert_bytes", "truncate",
                                        "lose_frames", "garbage", "oversize", "unknown_type",
                                        "late_burst"]),
                       st.floats(0.0, 0.2), max_size=5))
def test_any_fault_mix_costs_exactly_the_damaged_frames(seed: int,
                                                        rates: dict[str, float]) -> None:
    hub = SimulatedHub(SimConfig(seed=seed, body="paper_arm",
                                 faults=FaultConfig(rates=rates, late_burst_frames=3)))
    data, truths = hub.stream(120)
    d = decode_stream(data, hub, truths)
    # every frame that left intact is decoded, in order, and nothing else
    assert [r.seq for r in d.ranges] == [t.seq for t in truths if t.delivered]
    assert d.counters["unknown_type"] == sum("unknown_type" in e["stream"] for e in hub.fault_log)
    assert d.counters["oversize"] == sum("oversize" in e["stream"] for e in hub.fault_log)
    assert d.counters["hub_reboots"] == 0
