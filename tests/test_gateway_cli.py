"""The command line: check-config, bad options, and the run/replay error paths."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from gateway_helpers import gateway_argv, subprocess_env

from gateway.cli import COMMANDS, build_parser


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(gateway_argv(*args), env=subprocess_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_registered_commands_are_kept() -> None:
    assert {"decode", "run", "replay", "watch", "check-config", "demo",
            "experiments"} <= set(COMMANDS)
    assert build_parser().prog == "uwb-gateway"


def test_check_config_ok_and_errors(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('[gateway]\nid = "left"\n[body]\nbuiltin = "full_body"\n')
    r = _run("check-config", str(good))
    assert r.returncode == 0, r.stderr
    assert "OK" in r.stdout and "full_body" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[serial]\nbaudrate = "fast"\n')
    r = _run("check-config", str(bad))
    assert r.returncode == 2
    assert f"{bad}: serial.baudrate" in r.stderr
    shipped = tmp_path / "shipped.toml"
    r = _run("check-config", "--default")
    assert r.returncode == 0 and "[solver]" in r.stdout
    shipped.write_text(r.stdout)
    assert _run("check-config", str(shipped)).returncode == 0


def test_run_with_bad_config_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[solver]\nname = "oracle"\n')
    r = _run("run", "--config", str(bad))
    assert r.returncode == 2
    assert "solver.name" in r.stderr


def test_check_config_catches_what_run_would_trip_over(tmp_path: Path) -> None:
    """Errors that used to pass check-config and then fail (or trace back) in run:
    each is now exit 2 with the file and the key named."""
    body = tmp_path / "nan_body.toml"
    body.write_text('name = "x"\n[[anchors]]\nname = "a0"\nposition_m = [0.0, 0.0, 0.0]\n'
                    "rx_delay_ticks = nan\n")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[gateway]\n")
    cases = [
        ("[solver]\noptions = { bogus = 1 }\n", "solver.options: solver 'production' has no "
                                                  "option 'bogus'"),
        ('[solver]\noptions = { robust = "nope" }\n', "solver.options: robust: 'nope'"),
        (f'[body]\nfile = "{body}"\n', "rx_delay_ticks: nan must be a finite number"),
        ('[zenoh]\nlisten = ["tcp/nonsense"]\n', "zenoh.listen[0]: 'tcp/nonsense': a tcp "
                                                  "address is host:port"),
        ('[zenoh]\nconnect = ["udp/127.0.0.1:99999"]\n', "zenoh.connect[0]"),
        ('[body]\nbuiltin = "paper_arm"\nbogus = 1\n', "body: bogus: not allowed next to "
                                                       "builtin"),
    ]
    for k, (text, needle) in enumerate(cases):
        f = tmp_path / f"case{k}.toml"
        f.write_text(text)
        r = _run("check-config", str(f))
        assert r.returncode == 2 and f"{f}: " in r.stderr and needle in r.stderr, (text, r)
        assert "Traceback" not in r.stderr
    r = _run("check-config", str(binary))
    assert r.returncode == 2 and "not a UTF-8 text file (byte 0xff at offset 0)" in r.stderr
    good = tmp_path / "good_ep.toml"
    good.write_text('[zenoh]\nlisten = ["tcp/[::1]:7447", "tcp/127.0.0.1:7447#iface=lo"]\n')
    assert _run("check-config", str(good)).returncode == 0


def test_run_on_a_port_that_can_never_open_exits_1_and_says_why() -> None:
    """A missing device is retried; a URL scheme pyserial does not know cannot appear
    later, so the reader stops and the daemon exits 1 with the reason (not a silent
    retry loop)."""
    from gateway_helpers import free_port

    r = _run("run", "--port", "bogus://x", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 1, r.stderr
    assert "bad serial URL 'bogus://x'" in r.stderr
    assert "the serial reader stopped" in r.stderr
    assert "Traceback" not in r.stderr


def test_replay_missing_capture_exits_2(tmp_path: Path) -> None:
    r = _run("replay", str(tmp_path / "nothing.bin"))
    assert r.returncode == 2
    assert "no such capture" in r.stderr


def test_replay_of_a_simulated_capture(tmp_path: Path) -> None:
    """A capture written by the simulator replays to one pose per intact round."""
    import json
    import sys

    cap, truth = tmp_path / "cap.bin", tmp_path / "truth.jsonl"
    sim = subprocess.run([sys.executable, "-m", "sim_device", "--link", f"file:{cap}",
                          "--truth", str(truth), "--rounds", "60", "--flip-bits", "0.05",
                          "--seed", "5"], env=subprocess_env(), capture_output=True,
                         text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    out = tmp_path / "poses.jsonl"
    r = _run("replay", str(cap), "--output", str(out), timeout=600)
    assert r.returncode == 0, r.stderr
    poses = [json.loads(line) for line in out.read_text().splitlines()]
    rounds = [json.loads(line) for line in truth.read_text().splitlines()]
    intact = [d["seq"] for d in rounds if "agents" in d and d["delivered"]]
    # The decoder may need the first frame to resynchronise; every other intact round counts.
    assert [p["seq"] for p in poses] == intact[len(intact) - len(poses):]
    assert len(poses) >= len(intact) - 1
    assert json.loads(r.stderr.strip().splitlines()[-1])["rounds"] == len(poses)

    # Paced replay gives the same poses (the pipeline is deterministic given the bytes).
    paced = tmp_path / "paced.jsonl"
    r = _run("replay", str(cap), "--output", str(paced), "--realtime", "--speed", "20",
             timeout=600)
    assert r.returncode == 0, r.stderr
    again = [json.loads(line) for line in paced.read_text().splitlines()]
    assert [p["seq"] for p in again] == [p["seq"] for p in poses]
    for a, b in zip(poses, again, strict=True):
        assert [x["position"] for x in a["agents"]] == [x["position"] for x in b["agents"]]

    # A configuration that does not fit the capture (8 anchors against the hub's 4)
    # refuses every round: said once, counted, and not a success.
    fb = tmp_path / "full_body.toml"
    fb.write_text('[body]\nbuiltin = "full_body"\n')
    r = _run("replay", str(cap), "--config", str(fb), "--output", str(tmp_path / "x.jsonl"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("has 4 anchors, the configuration has 8") == 1, r.stderr
    summary = json.loads(next(ln for ln in r.stderr.splitlines() if ln.startswith("{")))
    assert summary["rounds"] == 0 and summary["range_errors"] >= len(intact) - 1
    assert "none of the capture's" in r.stderr


def _body_toml(anchors: list[tuple[float, float, float]]) -> str:
    lines = ["[body]", 'name = "test_harness"']
    for k, p in enumerate(anchors):
        lines += ["[[body.anchors]]", f'name = "R{k + 1}"', f"position_m = {list(p)}"]
    lines += ["[[body.joints]]", 'name = "shoulder"', "position_m = [0.0, 0.0, 0.0]",
              "[[body.agents]]", 'name = "elbow"', "radio_id = 1", 'parent = "shoulder"',
              "length_m = 0.3", "[[body.agents]]", 'name = "wrist"', "radio_id = 2",
              'parent = "elbow"', "length_m = 0.3"]
    return "\n".join(lines) + "\n"


def test_check_config_refuses_a_harness_whose_anchors_coincide(tmp_path: Path) -> None:
    """The hardening report's four identical anchors: every round would be unobservable."""
    f = tmp_path / "same.toml"
    f.write_text(_body_toml([(0.0, 0.1, 0.05)] * 4))
    r = _run("check-config", str(f))
    assert r.returncode == 2, r.stderr
    assert "body: cannot be tracked: anchors R1, R2, R3 and R4 are at the same point" \
        in r.stderr
    assert "agent wrist is unobservable in 100 %" in r.stderr
    assert "Traceback" not in r.stderr


def test_check_config_warns_of_coplanar_anchors_with_numbers(tmp_path: Path) -> None:
    f = tmp_path / "flat.toml"
    f.write_text(_body_toml([(0.1, 0.05, 0.0), (-0.1, 0.1, 0.0), (0.05, 0.25, 0.0),
                             (-0.05, 0.35, 0.0)]))
    r = _run("check-config", str(f))
    assert r.returncode == 0, r.stderr
    assert "warning: body: the anchors lie within 0.0 mm (RMS) of a plane" in r.stderr
    assert re.search(r"agent wrist: \d+ % of its reachable poses have a mirror twin",
                     r.stderr)
