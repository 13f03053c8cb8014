"""End to end: the real simulator on a pty → the real daemon (subprocess) → Zenoh → this test.

Waits are generous (a loaded 2-core machine); nothing here asserts on wall-clock speed.
"""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gateway_helpers import (
    EVENT_TIMEOUT_S,
    Collector,
    Gateway,
    Sim,
    crlb_rms,
    endpoint,
    free_port,
    gateway_argv,
    open_test_session,
    pose_errors,
    subprocess_env,
    warm_solver_cache,  # noqa: F401 - session fixture
    zenoh_runtime,  # noqa: F401 - session fixture
)

from gateway.config import default_config

pytestmark = pytest.mark.usefixtures("warm_solver_cache")


def _poses(items: list[tuple[str, Any, float]], gid: str) -> list[dict[str, Any]]:
    return [v for k, v, _ in items if k == f"uwb/{gid}/pose"]


def _statuses(items: list[tuple[str, Any, float]], gid: str) -> list[dict[str, Any]]:
    return [v for k, v, _ in items if k == f"uwb/{gid}/status"]


def _settle(col: Collector, got: list[tuple[str, Any, float]], quiet_s: float = 2.0,
            limit_s: float = EVENT_TIMEOUT_S) -> None:
    """Collect samples until no pose arrived for ``quiet_s`` (the daemon caught up)."""
    end = time.monotonic() + limit_s
    last = time.monotonic()
    while time.monotonic() < end:
        new = col.drain()
        got.extend(new)
        if any(k.endswith("/pose") for k, _, _ in new):
            last = time.monotonic()
        elif time.monotonic() - last > quiet_s:
            return
        time.sleep(0.1)


def _tear_down(sim: Any, gw: Any, subs: list[Any], session: Any) -> None:
    """Stop the simulator and (if still running) the daemon, undeclare the test's
    subscribers and close its session; any of them may not have been created."""
    if sim is not None:
        sim.stop()
    if gw is not None and gw.proc.p.poll() is None:
        gw.stop()
    for sub in subs:
        sub.undeclare()
    if session is not None:
        session.close()


def test_live_pipeline_health_record_replay_shutdown(tmp_path: Path) -> None:
    """Poses for every intact round within 3× the CRLB, corrupted frames cost only
    themselves and show in status, notify protocol, liveliness, info, record → replay,
    SIGTERM → exit 0. The hub is absent when the daemon starts."""
    gid = "e2e"
    test_port, gw_port = free_port(), free_port()
    watcher = open_test_session(listen=[endpoint(test_port)])
    col, alive = Collector(), Collector()
    subs = [watcher.declare_subscriber(f"uwb/{gid}/**", col),
            watcher.liveliness().declare_subscriber(f"uwb/{gid}", alive, history=True)]
    record = tmp_path / "rec"
    gw = sim = None
    try:
        gw = Gateway(tmp_path, tmp_path / "hub", gid, "--listen", endpoint(gw_port),
                     "--connect", endpoint(test_port), "--record", str(record))
        assert "STATUS=serial" in gw.wait_ready()
        key, _ = alive.wait_for(lambda k, v: True)
        assert key == f"uwb/{gid}"
        # No device yet: not fatal, reported.
        col.wait_for(lambda k, v: k.endswith("/status") and v["serial"]["state"] == "absent")

        sim = Sim(tmp_path, "--rate", "100", "--duration", "8", "--seed", "7",
                  "--flip-bits", "0.02", "--garbage", "0.02", "--unknown-type", "0.02")
        sim.wait_ready()
        col.wait_for(lambda k, v: k.endswith("/pose"))
        sim.wait_done()
        got: list[tuple[str, Any, float]] = []
        _settle(col, got)

        # info: version, effective configuration, latest status.
        replies = list(watcher.get(f"uwb/{gid}/info", timeout=20.0))
        info = json.loads(replies[0].ok.payload.to_string())
        assert info["version"] and info["gateway"] == gid
        assert info["config"]["body"]["name"] == "paper_arm"
        assert info["status"]["frames"]["ranging_round"] > 0

        # systemd: READY, WATCHDOG at the requested interval, STATUS lines.
        gw.notify.wait_for("WATCHDOG=1")
        n_wd = sum("WATCHDOG=1" in m for _, m in gw.notify.messages)

        rc, stop_s = gw.stop()
        assert rc == 0, gw.proc.output()[-3000:]
        alive.wait_delete(f"uwb/{gid}")
        got.extend(col.drain())
    finally:
        _tear_down(sim, gw, subs, watcher)

    poses = _poses(got, gid)
    status = _statuses(got, gid)[-1]
    truths = sim.rounds()
    by_seq = {t["seq"]: t for t in truths}
    first = next(i for i, t in enumerate(truths) if t["seq"] == poses[0]["seq"])
    window = truths[first:]
    intact = {t["seq"] for t in window if t["delivered"]}
    corrupted = {t["seq"] for t in window if not t["delivered"]}
    seen = {p["seq"] for p in poses}
    assert corrupted, "the simulator corrupted nothing; the test would prove nothing"
    # Corrupted frames cost only themselves: no pose for them, a pose for every other
    # round unless the solver loop skipped it (counted).
    assert not seen & corrupted
    assert seen <= intact
    missing = intact - seen
    rounds = status["rounds"]
    skipped = rounds["skipped"]
    # The daemon accounts for every round it decoded: published or counted as skipped.
    assert rounds["received"] == rounds["published"] + skipped, rounds
    # Publishing never blocks the loop (congestion control DROP), so a sample can be
    # lost between the daemon and this subscriber when the machine is starved; that loss
    # is measured separately from the daemon's own and must stay rare.
    network_lost = rounds["published"] - len(poses)
    assert 0 <= network_lost <= 0.02 * rounds["published"], (network_lost, rounds)
    assert len(missing) <= skipped + network_lost, (len(missing), skipped, network_lost)
    # On a loaded machine the solver loop may fall behind now and then; it must stay rare.
    assert skipped <= 0.1 * len(intact), (f"{skipped} of {len(intact)} rounds skipped",
                                           status["solve_us"], status["latency_us"])
    errors = status["decoder_errors"]
    assert errors["crc_error"] + errors["cobs_error"] + errors["bad_length"] >= len(corrupted)
    assert status["frames"]["unknown_type"] > 0
    assert status["frames"]["ranging_round"] >= len(seen)
    # CPU per round of the process and of the two Python threads, from the kernel's clocks
    # (per status period: null in one without rounds, such as the last, after the stream)
    timed = [s["cpu"] for s in _statuses(got, gid)
             if s["cpu"] is not None and s["cpu"]["per_round_us"]["loop"] is not None]
    assert timed, "no status with CPU figures"
    cpu = timed[-1]["per_round_us"]
    assert all(cpu[k] is not None and cpu[k] > 0 for k in ("process", "reader", "loop")), cpu
    assert cpu["reader"] + cpu["loop"] <= cpu["process"] * 1.05, cpu
    assert 0 < timed[-1]["process_pct"] < 200

    # Accuracy: per agent within 3× the Cramér–Rao bound at the true poses.
    body = default_config().body
    errs = pose_errors(poses, by_seq)
    bound = crlb_rms(body, [by_seq[s] for s in sorted(seen, key=lambda s: (s - poses[0]["seq"])
                                                      % 65536)])
    for name in body.agent_names:
        rmse = math.sqrt(float(np.mean(np.square(errs[name]))))
        assert rmse <= 3 * bound[name], (name, rmse, bound[name])

    # Pose message schema.
    p = poses[-1]
    for field in ("gateway", "seq", "hub_time", "time", "agents", "offsets", "iterations",
                  "converged", "residual_rms", "solve_us", "latency_us"):
        assert field in p, field
    assert set(p["offsets"]) == {"elbow", "wrist"}
    assert {a["name"] for a in p["agents"]} == {"elbow", "wrist"}
    assert all(len(a["position"]) == 3 for a in p["agents"])
    agent_samples = [v for k, v, _ in got if k == f"uwb/{gid}/agent/wrist/position"]
    assert agent_samples and agent_samples[-1]["name"] == "wrist"

    assert n_wd >= 2
    assert any(m.startswith("STATUS=") for _, m in gw.notify.messages)
    print(f"\ne2e: {len(seen)} poses, {len(corrupted)} corrupted rounds, skipped {skipped}, "
          f"latency p50 {status['latency_us']['p50']:.0f} us p99 "
          f"{status['latency_us']['p99']:.0f} us, SIGTERM -> exit in {stop_s:.2f} s")

    # The record replays to the live poses.
    out = tmp_path / "replay.jsonl"
    r = subprocess.run(gateway_argv("replay", str(record), "--id", gid, "--output", str(out)),
                       env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    replayed = {d["seq"]: d for d in map(json.loads, out.read_text().splitlines())}
    assert seen <= set(replayed)
    compared = 0
    for live in poses:
        rep = replayed[live["seq"]]
        if live["converged"] and rep["converged"]:
            for a, b in zip(live["agents"], rep["agents"], strict=True):
                assert np.allclose(a["position"], b["position"], atol=1e-4), (live, rep)
            compared += 1
    # Rounds cut short by a deadline (a loaded machine) are solved in full by the replay and
    # may differ slightly; every round both solved to convergence must agree.
    assert compared >= 0.5 * len(poses), (compared, len(poses))


def test_unplug_replug_and_hub_reboot_recover(tmp_path: Path) -> None:
    """The pty vanishes and returns, then the hub reboots: the same daemon process keeps
    publishing, and the status tells what happened."""
    gid = "plug"
    gw_port = free_port()
    sim = gw = None
    watcher = None
    col = Collector()
    subs: list[Any] = []
    try:
        sim = Sim(tmp_path, "--rate", "50", "--duration", "9", "--seed", "3",
                  "--unplug-at", "2", "--unplug-for", "1.5", "--reboot-at", "5.5")
        gw = Gateway(tmp_path, sim.link, gid, "--listen", endpoint(gw_port))
        gw.wait_ready()
        watcher = open_test_session(connect=[endpoint(gw_port)])
        subs.append(watcher.declare_subscriber(f"uwb/{gid}/**", col))
        sim.wait_ready()
        sim.proc.wait_line("event: replug")
        sim.proc.wait_line("event: reboot")
        sim.wait_done()
        got: list[tuple[str, Any, float]] = []
        _settle(col, got)
        assert gw.proc.p.poll() is None, "the daemon must survive unplug and reboot"
        rc, _ = gw.stop()
        assert rc == 0
    finally:
        _tear_down(sim, gw, subs, watcher)

    poses = _poses(got, gid)
    status = _statuses(got, gid)[-1]
    truths = sim.rounds()
    # Split the poses by hub boot: the rebooted hub starts again at seq 0, so a pose
    # belongs to the boot whose truth has its seq (the two seq ranges do not overlap here).
    seqs = [{t["seq"] for t in truths if t["boot"] == b} for b in (0, 1)]
    assert seqs[1] and not seqs[0] & seqs[1]
    boots = [[p for p in poses if p["seq"] in seqs[b]] for b in (0, 1)]
    assert boots[0] and boots[1], [len(b) for b in boots]
    last0 = max(i for i, p in enumerate(poses) if p["seq"] in seqs[0])
    first1 = min(i for i, p in enumerate(poses) if p["seq"] in seqs[1])
    assert last0 < first1
    for boot, group in enumerate(boots):
        by_seq = {t["seq"]: t for t in truths if t["boot"] == boot}
        errs = pose_errors(group[5:], by_seq)
        for name, e in errs.items():
            rmse = math.sqrt(float(np.mean(np.square(e))))
            assert rmse < 0.05, (boot, name, rmse)
    # Poses after the replug (t > 3.5 s) and before the reboot exist.
    replug_rounds = {t["seq"] for t in truths if t["boot"] == 0 and 3.7 < t["t_s"] < 5.3}
    assert replug_rounds & {p["seq"] for p in boots[0]}
    assert status["serial"]["state_changes"] >= 3  # connected, absent, connected
    assert status["hub_reboots"] >= 1
    assert status["predictor_resets"]["reboot"] >= 1
    assert boots[1][-1]["hub_time"] > boots[0][-1]["hub_time"]  # time never goes back


def test_three_hubs_behind_one_router(tmp_path: Path) -> None:
    """Three daemons in client mode reach one subscriber on uwb/*/pose via a Zenoh router."""
    router_port = free_port()
    router = open_test_session(listen=[endpoint(router_port)], mode="router")
    sims: list[Sim] = []
    gws: list[Gateway] = []
    col = Collector()
    sub_session = None
    sub = None
    try:
        sub_session = open_test_session(connect=[endpoint(router_port)], mode="client")
        sub = sub_session.declare_subscriber("uwb/*/pose", col)
        ids = ("left", "right", "head")
        for k, gid in enumerate(ids):
            sims.append(Sim(tmp_path, "--rate", "50", "--duration", "30", "--seed", str(k),
                            name=f"hub-{gid}"))
        for s in sims:
            s.wait_ready()
        # Two are told on the command line, the third through Zenoh's own config file.
        zfile = tmp_path / "zenoh.json5"
        zconf = {"mode": "client", "connect": {"endpoints": [endpoint(router_port)]},
                 "scouting": {"multicast": {"enabled": False}}}
        zfile.write_text(json.dumps(zconf))  # JSON is JSON5
        for gid, s in zip(ids, sims, strict=True):
            zenoh_args = (["--zenoh-config", str(zfile)] if gid == "head" else
                          ["--mode", "client", "--connect", endpoint(router_port)])
            gws.append(Gateway(tmp_path, s.link, gid, *zenoh_args))
        for g in gws:
            g.wait_ready()
        seen: dict[str, int] = {}
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while time.monotonic() < deadline and not all(seen.get(g, 0) >= 20 for g in ids):
            for key, value, _ in col.drain():
                seen[key.split("/")[1]] = seen.get(key.split("/")[1], 0) + 1
                assert value["gateway"] == key.split("/")[1]
            time.sleep(0.1)
        assert all(seen.get(g, 0) >= 20 for g in ids), seen
        # Subscribers come and go: the daemons keep running and serve the next one.
        sub.undeclare()
        sub = None
        sub_session.close()
        sub_session = open_test_session(connect=[endpoint(router_port)], mode="client")
        col2 = Collector()
        sub = sub_session.declare_subscriber("uwb/*/pose", col2)
        again: set[str] = set()
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while time.monotonic() < deadline and again != set(ids):
            again |= {k.split("/")[1] for k, _, _ in col2.drain()}
            time.sleep(0.1)
        assert again == set(ids)
        assert all(g.proc.p.poll() is None for g in gws)
        for g in gws:
            rc, _ = g.stop()
            assert rc == 0, g.proc.output()[-2000:]
    finally:
        for g in gws:
            if g.proc.p.poll() is None:
                g.stop()
        for s in sims:
            s.stop()
        if sub is not None:
            sub.undeclare()
        if sub_session is not None:
            sub_session.close()
        router.close()


@pytest.mark.parametrize("variant", ["default", "line_of_sight", "no_tracker"])
def test_demo_runs_and_summarises(variant: str) -> None:
    """The README's main command: simulator, daemon and watch, then a summary; exit 0.
    With the tracker on (the default) the summary also rates the single-round solve.
    The accuracy criterion (issue 5: each agent's RMSE within 3x the bound the summary
    prints, at least 90 % of rounds matched) holds on line of sight; the default's body
    shadowing biases most of the paper arm's ranges, which the bound does not count."""
    extra = {"default": [], "line_of_sight": ["--shadowing", "off"],
             "no_tracker": ["--shadowing", "off", "--no-tracker", "--predictor", "kalman"]}
    r = subprocess.run(gateway_argv("demo", "--duration", "3", *extra[variant]),
                       env=subprocess_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    summary = out[out.index("summary"):]
    assert "elbow" in summary and "wrist" in summary and "RMSE" in summary
    assert "Cramér–Rao bound" in summary
    assert "gateway exit 0" in summary
    rmse_lines = [line for line in summary.splitlines() if "RMSE" in line]
    assert len(rmse_lines) == 2, summary
    if variant == "default":
        # under heavy shadowing an agent may be published invalid for the whole run
        return
    assert all("n/a" not in line for line in rmse_lines), summary
    raw = [line for line in rmse_lines if "single-round solve" in line]
    assert len(raw) == (0 if variant == "no_tracker" else len(rmse_lines)), summary
    import re

    bound_line = next(ln for ln in summary.splitlines() if "Cramér–Rao bound" in ln)
    bounds = {m[0]: float(m[1]) for m in re.findall(r"(\w+) ([\d.]+) cm", bound_line)}
    assert set(bounds) == {"elbow", "wrist"}, bound_line
    for name, b in bounds.items():
        line = next(ln for ln in rmse_lines if ln.split()[0] == name)
        m = re.search(r"RMSE ([\d.]+) cm.*\((\d+) matched, (\d+) valid\)", line)
        assert m, line
        rmse, matched = float(m[1]), int(m[2])
        assert 0 < rmse <= 3 * b, (name, rmse, b)
        assert matched >= 0.9 * 3 * 100, line  # 3 s at 100 Hz
        if variant == "line_of_sight":  # the tracker is below the single-frame bound
            assert rmse < b, (name, rmse, b)
