"""The systemd unit: `systemd-analyze verify` is silent, the hardening is in place and
`systemd-analyze security` rates its exposure at most 1.5."""

from __future__ import annotations

import configparser
import itertools
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from gateway_helpers import zenoh_runtime  # noqa: F401 - session fixture

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "uwb-gateway@.service"
RULES = Path(__file__).resolve().parent.parent / "systemd" / "99-uwb-hub.rules"
LOOPBACK = Path(__file__).resolve().parent.parent / "systemd" / "loopback-only.conf"
#: The exposure the unit must not exceed (issue 14; systemd rates 0 = best .. 10).
MAX_EXPOSURE = 1.5


def _directives(path: Path = UNIT) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def test_unit_has_the_required_settings() -> None:
    d = _directives()
    assert d["Type"] == ["notify"]
    assert d["DynamicUser"] == ["yes"]
    assert d["SupplementaryGroups"] == ["dialout"]
    assert "char-ttyUSB rw" in d["DeviceAllow"]
    assert d["DevicePolicy"] == ["closed"]
    assert d["ProtectSystem"] == ["strict"]
    assert d["Restart"] == ["on-failure"]
    assert "WatchdogSec" in d and "StateDirectory" in d and "CacheDirectory" in d
    assert any(v.startswith("NUMBA_CACHE_DIR=%C/") for v in d["Environment"])
    exec_start = d["ExecStart"][0]
    assert " run " in exec_start and "--record ${STATE_DIRECTORY}" in exec_start
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.read_string(UNIT.read_text().replace("%", "%%"))
    assert set(cp.sections()) == {"Unit", "Service", "Install"}


def test_unit_has_the_hardening_of_issue_14() -> None:
    d = _directives()
    assert d["ProtectProc"] == ["invisible"] and d["ProcSubset"] == ["pid"]
    assert d["PrivateMounts"] == ["yes"] and d["UMask"] == ["0077"]
    assert d["SystemCallFilter"] == ["@system-service", "~@privileged @resources"]
    # OpenBLAS (numpy) calls mbind, in @resources: denied calls fail instead of killing
    assert d["SystemCallErrorNumber"] == ["EPERM"]
    # numba writes and runs machine code: W^X must stay off
    assert "MemoryDenyWriteExecute" not in d
    # the default unit lets the gateway reach a Zenoh router on another host ...
    assert not any(k.startswith("IPAddress") for k in d)
    # ... and the opt-in drop-in restricts it to loopback
    drop = _directives(LOOPBACK)
    assert drop == {"IPAddressDeny": ["any"], "IPAddressAllow": ["localhost"]}
    assert "[Service]" in LOOPBACK.read_text().splitlines()


def _exposure(unit: Path) -> tuple[float, str]:
    """``systemd-analyze security --offline=true`` of a unit file: (overall exposure, report).

    Skips the test where the tool or its offline mode (systemd 250+) is missing.
    """
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze missing")
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
                       capture_output=True, text=True, timeout=120)
    text = r.stdout + r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", text)
    if m is None:
        if "offline" in text and ("unrecognized" in text or "unknown" in text.lower()):
            pytest.skip(f"systemd-analyze has no --offline: {text.strip()[:200]}")
        pytest.fail(f"no exposure in the output of systemd-analyze security: {text[-2000:]}")
    return float(m.group(1)), text


def test_systemd_analyze_security_exposure_is_at_most_1_5(tmp_path: Path) -> None:
    unit = tmp_path / "uwb-gateway@left.service"
    shutil.copy(UNIT, unit)
    exposure, report = _exposure(unit)
    assert exposure <= MAX_EXPOSURE, report
    for item in ("SystemCallFilter=~@privileged", "SystemCallFilter=~@resources",
                 "ProtectProc=", "ProcSubset=", "UMask=", "PrivateMounts="):
        line = next(x for x in report.splitlines() if item in x)
        assert line.lstrip().startswith("✓"), line
    # with the loopback drop-in merged in, the IP allow list counts too
    merged = tmp_path / "loopback" / "uwb-gateway@left.service"
    merged.parent.mkdir()
    merged.write_text(UNIT.read_text() + "\n" + LOOPBACK.read_text())
    with_drop_in, report = _exposure(merged)
    assert with_drop_in < exposure
    assert "only localhost entries" in next(x for x in report.splitlines() if "IPAddressDeny=" in x)


def test_udev_rule_names_hubs() -> None:
    text = RULES.read_text()
    assert 'SYMLINK+="uwb-left"' in text and 'SUBSYSTEM=="tty"' in text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze missing")
def test_systemd_analyze_verify_is_silent(tmp_path: Path) -> None:
    """Verify against a root holding the system's units and the installed executable.

    The unit names /usr/local/bin/uwb-gateway (see docs/deploy.md); verify checks that
    the executable exists, so the root gets a stand-in at that path.
    """
    root = tmp_path / "root"
    units = root / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    shutil.copy(UNIT, units / UNIT.name)
    exe = root / "usr" / "local" / "bin" / "uwb-gateway"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    system_units = next((p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
                         if p.is_dir()), None)
    if system_units is None:
        pytest.skip("no system unit directory to verify against")
    # A copy, not a symlink: verify resolves absolute links inside the root.
    shutil.copytree(system_units, root / "usr" / "lib" / "systemd" / "system", symlinks=True)
    for instance in ("uwb-gateway@.service", "uwb-gateway@left.service"):
        r = subprocess.run(["systemd-analyze", "verify", f"--root={root}", instance],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout == "" and r.stderr == "", (instance, r)
    # the loopback-only drop-in, installed as docs/deploy.md says: still silent
    drop_in = units / "uwb-gateway@.service.d"
    drop_in.mkdir()
    shutil.copy(LOOPBACK, drop_in / LOOPBACK.name)
    r = subprocess.run(["systemd-analyze", "verify", f"--root={root}", "uwb-gateway@left.service"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r


def test_a_first_start_compiling_the_solver_extends_the_timeout_and_stops_promptly(
        tmp_path: Path) -> None:
    """With an empty numba cache and ``[solver] interim = false`` the daemon compiles
    the solver before serving (a minute or more): meanwhile systemd gets
    EXTEND_TIMEOUT_USEC with a STATUS saying why, and a SIGTERM ends it at once with
    exit 0 and no READY (it never was)."""

    from gateway_helpers import Gateway, free_port

    cfg = tmp_path / "gw.toml"
    cfg.write_text("[solver]\ninterim = false\n")
    gw = Gateway(tmp_path, tmp_path / "no-hub", "cold", "--config", str(cfg), "--listen",
                 f"tcp/127.0.0.1:{free_port()}",
                 env={"NUMBA_CACHE_DIR": str(tmp_path / "empty-numba-cache")})
    try:
        gw.proc.wait_line("loading the solver", timeout_s=60)
        msg = gw.notify.wait_for("EXTEND_TIMEOUT_USEC=30000000", timeout_s=30)
        assert "STATUS=compiling the solver" in msg
        assert gw.proc.p.poll() is None, "the start-up ended before the test could stop it"
    finally:
        rc, stop_s = gw.stop()
    assert rc == 0, gw.proc.output()[-2000:]
    assert stop_s < 2.0, stop_s
    assert not any("READY=1" in m.split("\n") for _, m in gw.notify.messages)
    assert "stopped before the solver was ready" in gw.proc.output()


def _processes_with_env(needle: str) -> list[int]:
    """Pids of this user's processes whose environment contains ``needle``."""

    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if needle.encode() in (d / "environ").read_bytes().split(b"\0"):
                    found.append(int(d.name))
            except OSError:
                continue
    return found


@pytest.mark.usefixtures("zenoh_runtime")
def test_a_first_start_serves_at_once_on_the_interim_path_and_a_stop_ends_the_compile(
        tmp_path: Path) -> None:
    """With an empty numba cache (the default ``[solver] interim = true``) the daemon is
    READY and publishes poses from the interim path while a child compiles; the status
    and STATUS= say so; a SIGTERM ends both, with exit 0 and no process left."""
    import json

    from gateway_helpers import Collector, Gateway, Sim, endpoint, free_port, open_test_session

    cache = tmp_path / "empty-numba-cache"
    test_port = free_port()
    watcher = open_test_session(listen=[endpoint(test_port)])
    col = Collector()
    sub = watcher.declare_subscriber("uwb/first/**", col)
    sim = Sim(tmp_path, "--rate", "100", "--seed", "3")
    gw = None
    try:
        sim.wait_ready()
        gw = Gateway(tmp_path, sim.link, "first", "--listen", endpoint(free_port()),
                     "--connect", endpoint(test_port), env={"NUMBA_CACHE_DIR": str(cache)})
        assert "interim path" in gw.wait_ready(timeout_s=120)
        col.wait_for(lambda k, v: k.endswith("/pose"))
        _, st = col.wait_for(lambda k, v: k.endswith("/status") and v["rounds"]["published"])
        assert st["path"] == "interim", st
        assert st["first_start"]["state"] == "compiling", st["first_start"]
        assert st["tracker"] is None
        assert _processes_with_env(f"NUMBA_CACHE_DIR={cache}"), "no compile child running"
    finally:
        rc, stop_s = gw.stop() if gw is not None else (0, 0.0)
        sim.stop()
        sub.undeclare()
        watcher.close()
    assert rc == 0, gw.proc.output()[-2000:] if gw else ""
    assert stop_s < 10.0, stop_s
    assert _processes_with_env(f"NUMBA_CACHE_DIR={cache}") == []
    assert "first start:" in gw.proc.output() if gw else False
    json.dumps(st)  # the status stays plain data


@pytest.mark.usefixtures("zenoh_runtime")
def test_the_compiled_path_takes_over_from_the_interim_one_losing_no_round(
        tmp_path: Path) -> None:
    """A cache that holds the compiled path without its stamp (as after an upgrade):
    the daemon starts on the interim path, its child finds everything in the cache, and
    the compiled path takes over between two rounds. Every round the hub sent is either
    published once or counted as skipped, in seq order; no seq gap, no frame error; the
    tracker's fields appear once the compiled path serves."""
    import os

    from gateway_helpers import (
        Collector,
        Gateway,
        Sim,
        endpoint,
        free_port,
        open_test_session,
        subprocess_env,
        until,
    )

    shared = Path(subprocess_env()["NUMBA_CACHE_DIR"])  # compiled and stamped
    cache = tmp_path / "cache"
    # hard links: numba replaces cache files by renaming, so the shared ones stay intact
    shutil.copytree(shared, cache, copy_function=os.link)
    for stamp in cache.rglob("uwb-gateway-compiled-*.json"):
        stamp.unlink()
    test_port = free_port()
    watcher = open_test_session(listen=[endpoint(test_port)])
    col = Collector()
    sub = watcher.declare_subscriber("uwb/swap/**", col)
    sim = Sim(tmp_path, "--rate", "100", "--seed", "5", "--duration", "30")
    gw = None
    got: list[tuple[str, object, float]] = []
    try:
        sim.wait_ready()
        gw = Gateway(tmp_path, sim.link, "swap", "--listen", endpoint(free_port()),
                     "--connect", endpoint(test_port), env={"NUMBA_CACHE_DIR": str(cache)})
        gw.wait_ready(timeout_s=120)

        def compiled_statuses() -> int:
            got.extend(col.drain())
            return sum(1 for k, v, _ in got if k == "uwb/swap/status"
                       and isinstance(v, dict) and v["path"] == "compiled")

        # the swap, then a few seconds more on the compiled path (a status a second)
        assert until(lambda: compiled_statuses() >= 4, timeout_s=120), \
            gw.proc.output()[-3000:]
        gw.proc.signal()
        gw.proc.p.wait(20)
        got += col.drain()
    finally:
        sim.stop()
        if gw is not None:
            gw.stop()
        sub.undeclare()
        watcher.close()
    poses = [v for k, v, _ in got if k == "uwb/swap/pose"]
    statuses = [v for k, v, _ in got if k == "uwb/swap/status"]
    assert isinstance(poses[0], dict) and isinstance(statuses[-1], dict)
    paths = [s["path"] for s in statuses]  # type: ignore[index]
    assert "interim" in paths and paths[-1] == "compiled", paths
    assert paths.index("compiled") > paths.index("interim")
    last = statuses[-1]
    seqs = [p["seq"] for p in poses]  # type: ignore[index]
    steps = [(b - a) % 65536 for a, b in itertools.pairwise(seqs)]  # 16-bit seq wraps
    assert all(0 < d < 32768 for d in steps), "a round published twice or out of order"
    assert last["seq_gaps"] == 0 and sum(last["decoder_errors"].values()) == 0, last
    rounds = last["rounds"]
    assert rounds["received"] == rounds["solved"] + rounds["skipped"], rounds
    assert rounds["published"] == rounds["solved"], rounds
    tracked = [any("track" in a for a in p["agents"]) for p in poses]  # type: ignore[index]
    assert not tracked[0] and tracked[-1], "interim poses first, tracked ones after"
    k = tracked.index(True)
    assert all(tracked[k:]), "the tracker stopped after the swap"
    assert "the compiled path serves from round" in (gw.proc.output() if gw else "")
