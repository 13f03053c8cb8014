"""The runner: UART timing model and runs into real links (no wall-clock assertions)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from drivers.decoder import decode_all
from drivers.protocol import RangingRound
from sim_device.errors import SimError
from sim_device.faults import FaultConfig
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.links import FileLink
from sim_device.runner import run as run_hub
from sim_device.runner import uart_schedule
from sim_device.truth import load_truth


def test_uart_schedule_queues_frames_behind_each_other() -> None:
    byte_s = 10 / 921_600
    # an idle line: the frame is out after its own length
    due, backlog = uart_schedule(1.0, 900, 0.0, byte_s)
    assert due == pytest.approx(1.0 + 900 * byte_s) and backlog == 0.0
    # the next frame is ready before the line is free: it waits
    due2, backlog2 = uart_schedule(1.005, 900, due, byte_s)
    assert backlog2 == pytest.approx(due - 1.005)
    assert due2 == pytest.approx(due + 900 * byte_s)


def test_full_body_at_100_hz_nearly_fills_921600_baud() -> None:
    hub = SimulatedHub(SimConfig(body="full_body", seed=60))
    data, _ = hub.stream(200)  # 2 s
    rate = len(data) / 2.0
    assert 0.9 * 92_160 < rate < 92_160  # bytes/s vs 921600 baud at 10 bits per byte
    line, worst = 0.0, 0.0
    for wire, truth in SimulatedHub(SimConfig(body="full_body", seed=60)).rounds(200):
        line, backlog = uart_schedule(truth.t_s, len(wire), line, 10 / 921_600)
        worst = max(worst, backlog)
    assert worst < 0.01  # it still keeps up: never a whole period behind


def test_run_into_a_file_writes_everything_and_the_truth(tmp_path: Path) -> None:
    hub = SimulatedHub(SimConfig(seed=61))
    truth = io.StringIO()
    with FileLink(tmp_path / "cap.bin") as link:
        stats = run_hub(hub, link, realtime=False, duration_s=1.0, truth=truth)
    _frames, counters = decode_all((tmp_path / "cap.bin").read_bytes())
    assert stats.rounds == 100 == counters["ranging_round"]
    assert stats.bytes_written == (tmp_path / "cap.bin").stat().st_size
    lines = [json.loads(x) for x in truth.getvalue().splitlines()]
    assert len(lines) == 100 and lines[-1]["t_s"] <= 1.0
    assert not stats.stopped and stats.max_backlog_s == 0.0


def test_run_stops_when_asked(tmp_path: Path) -> None:
    hub = SimulatedHub(SimConfig(seed=62))
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 50

    with FileLink(tmp_path / "cap.bin") as link:
        stats = run_hub(hub, link, realtime=False, should_stop=stop)
    assert stats.stopped and 0 < stats.rounds < 50


def test_zero_rounds_sends_nothing(tmp_path: Path) -> None:
    with FileLink(tmp_path / "cap.bin") as link:
        stats = run_hub(SimulatedHub(SimConfig()), link, realtime=False, n_rounds=0)
    assert stats.rounds == 0 and (tmp_path / "cap.bin").read_bytes() == b""


def test_truth_files_load_back_even_while_being_written(tmp_path: Path) -> None:
    p = tmp_path / "truth.jsonl"
    hub = SimulatedHub(SimConfig(seed=63, faults=FaultConfig(reboot_at=(0.3,))))
    with FileLink(tmp_path / "cap.bin") as link, open(p, "w") as f:
        f.write(json.dumps(hub.start_record()) + "\n")
        run_hub(hub, link, realtime=False, n_rounds=60, truth=f)
    t = load_truth(p)
    assert t.start["motion"] == "walk" and t.start["agent_names"] == ["elbow", "wrist"]
    assert len(t.rounds) == 60 and [e["event"] for e in t.events] == ["reboot_start", "reboot"]
    keys = t.by_key()
    assert len(keys) == 60 and {k[0] for k in keys} == {0, 1}
    frames, _ = decode_all((tmp_path / "cap.bin").read_bytes())
    boot = 0
    for df in frames:
        boot += df.reboot
        if isinstance(df.frame, RangingRound):
            assert keys[(boot, df.frame.seq)]["hub_time"] == df.frame.hub_time
    # a partial last line (the simulator still writing) is ignored
    with open(p, "a") as f:
        f.write('{"round": 60, "bo')
    assert len(load_truth(p).rounds) == 60
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"round": 1}\n')
    with pytest.raises(SimError, match=r"bad\.jsonl:1: the first line must be the start"):
        load_truth(bad)
    bad.write_text('{"event": "start"}\nnot json\n')
    with pytest.raises(SimError, match=r":2: not valid JSON"):
        load_truth(bad)
