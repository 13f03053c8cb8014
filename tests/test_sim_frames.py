"""Frames: exactly the protocol (decoded by the driver), seq and timing, reproducibility."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sim_helpers import decode_stream, run_decoded, seqs

from drivers.decoder import decode_all
from drivers.protocol import FLAG_TX_VALID, TICK_S, Hello, HubStatus, RangingRound
from sim_device.errors import ConfigError
from sim_device.faults import FaultConfig
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.radio import RadioConfig
from solver.kinematics import positions

CLEAN_ERRORS = ("unknown_type", "cobs_error", "crc_error", "bad_length", "bad_version",
                "bad_field", "oversize", "seq_gaps", "hub_reboots")


def test_a_clean_stream_decodes_without_a_single_error() -> None:
    d = run_decoded(500, seed=1, body="full_body", motion="random", hello_every_s=2.0,
                    status_every_s=0.25)  # 5 s
    c = d.counters
    assert all(c[k] == 0 for k in CLEAN_ERRORS), c
    assert c["ranging_round"] == 500
    assert c["hello"] == 3  # at boot, 2 s, 4 s
    assert c["hub_status"] == 19  # 0.25 s .. 4.75 s (the last round ends just before 5 s)
    first = d.frames[0].frame
    assert isinstance(first, Hello) and first.n_anchors == 8
    assert first.hub_serial == 0x51D0_0001 and first.firmware_version == 0x0100
    for df in d.frames:
        f = df.frame
        if isinstance(f, RangingRound):
            assert f.n_anchors == 8 and [a.agent_id for a in f.agents] == list(d.hub.body.radio_ids)
            assert all(a.flags == FLAG_TX_VALID for a in f.agents)
        if isinstance(f, HubStatus):
            assert f.anchor_ok == 0xFF and f.blinks_lost == 0
            assert 30.0 < f.temperature_c < 40.0
    assert [t.seq for t in d.truths] == [r.seq for r in d.ranges]


def test_seq_increments_over_every_frame_and_wraps() -> None:
    d = run_decoded(300, seed=2, start_seq=65530)
    s = seqs(d.frames)
    assert s[0] == 65530
    assert all((b - a) % 65536 == 1 for a, b in itertools.pairwise(s))
    assert 65535 in s and 0 in s
    assert d.counters["seq_gaps"] == 0


def test_frames_are_in_time_order_and_hello_status_interleave() -> None:
    d = run_decoded(1200, seed=3)
    # hub_time in seconds, unwrapped by the driver, never goes backwards
    conv_t = [r.hub_time_s for r in d.ranges]
    assert all(b > a for a, b in itertools.pairwise(conv_t))
    kinds = [type(f.frame).__name__ for f in d.frames]
    assert kinds[0] == "Hello" and kinds.count("Hello") == 2 and kinds.count("HubStatus") == 11
    # round period: consecutive round frames exactly 1/rate apart on the hub clock
    dt = np.diff([t.hub_time_s for t in d.truths])
    np.testing.assert_allclose(dt, 0.01, atol=TICK_S)


def test_truth_geometry_matches_forward_kinematics() -> None:
    hub = SimulatedHub(SimConfig(seed=4, body="full_body", motion="walk"))
    _, truths = hub.stream(20)
    body = hub.body
    for tr in truths:
        for j in range(body.n_agents):
            # each agent's pose at its own blink instant
            az, po = hub.motion.evaluate(np.array([tr.blink_t_s[j]]))
            pose = positions(body, az[0], po[0])
            np.testing.assert_allclose(pose[j], tr.positions_m[j])
            assert tr.azimuth[j] == az[0, j] and tr.polar[j] == po[0, j]
            # independent of how positions() computes it: the agent hangs at its limb's
            # length from its parent, in the direction its two angles give
            k = body.parent_index[j]
            base = body.base_points[j] if k < 0 else pose[k]
            u = np.array([np.sin(po[0, j]) * np.cos(az[0, j]),
                          np.sin(po[0, j]) * np.sin(az[0, j]), np.cos(po[0, j])])
            np.testing.assert_allclose(tr.positions_m[j], base + body.lengths[j] * u,
                                       atol=1e-12)
        d = np.linalg.norm(tr.positions_m[:, None, :] - body.anchor_positions[None], axis=-1)
        np.testing.assert_allclose(d, tr.distances_m, rtol=1e-12)


def test_seeded_runs_are_reproducible_byte_for_byte() -> None:
    cfg = SimConfig(seed=5, motion="random", radio=RadioConfig(nlos_prob=0.05, miss_prob=0.02),
                    faults=FaultConfig(rates={"flip_bits": 0.02, "garbage": 0.02}))
    a, ta = SimulatedHub(cfg).stream(400)
    b, tb = SimulatedHub(cfg).stream(400)
    assert a == b
    assert [t.to_dict() for t in ta] == [t.to_dict() for t in tb]
    c, _ = SimulatedHub(SimConfig(seed=6, motion="random")).stream(400)
    assert c != a


def test_faults_do_not_change_the_physics() -> None:
    clean, tc = SimulatedHub(SimConfig(seed=7)).stream(300)
    faulty, tf = SimulatedHub(SimConfig(seed=7, faults=FaultConfig(
        rates={"lose_frames": 0.1, "flip_bits": 0.05}))).stream(300)
    frames_clean = {f.frame.seq: f.raw for f in decode_all(clean)[0]}
    frames_faulty = decode_all(faulty)[0]
    assert 200 < len(frames_faulty) < 300
    for f in frames_faulty:
        assert frames_clean[f.frame.seq] == f.raw
    np.testing.assert_array_equal(tc[-1].distances_m, tf[-1].distances_m)


def test_rounds_iterator_splits_the_stream_per_round() -> None:
    hub = SimulatedHub(SimConfig(seed=8))
    chunks = list(hub.rounds(30))
    assert len(chunks) == 30
    assert chunks[0][0].count(b"\x00") == 2  # HELLO then the first round
    assert all(w.endswith(b"\x00") for w, _ in chunks)
    data = b"".join(w for w, _ in chunks)
    assert data == SimulatedHub(SimConfig(seed=8)).stream(30)[0]
    with pytest.raises(Exception, match="runs once"):
        list(hub.rounds(1))


def test_config_errors_name_the_setting() -> None:
    with pytest.raises(ConfigError, match="rate_hz"):
        SimConfig(rate_hz=0.0)
    with pytest.raises(ConfigError, match="clock_case"):
        SimConfig(clock_case="sometimes")
    with pytest.raises(ConfigError, match="start_seq"):
        SimConfig(start_seq=70000)
    with pytest.raises(ConfigError, match="body: no built-in body 'torso'"):
        SimulatedHub(SimConfig(body="torso"))


def test_clock_cases_regroup_the_body() -> None:
    for case, groups in (("synchronous", 0), ("group", 1), ("asynchronous", 16),
                         ("partial", 4)):
        hub = SimulatedHub(SimConfig(body="full_body", clock_case=case))
        assert hub.body.n_groups == groups and len(hub.group_clocks) == groups


def test_decoding_one_byte_at_a_time_gives_the_same_frames() -> None:
    hub = SimulatedHub(SimConfig(seed=9))
    data, truths = hub.stream(50)
    from drivers.decoder import StreamDecoder
    dec = StreamDecoder()
    out = []
    for k in range(len(data)):
        out.extend(dec.feed(data[k:k + 1]))
    assert [f.raw for f in out] == [f.raw for f in decode_stream(data, hub, truths).frames]
