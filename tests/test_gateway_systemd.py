"""The systemd unit: `systemd-analyze verify` is silent, and the hardening is in place."""

from __future__ import annotations

import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "uwb-gateway@.service"
RULES = Path(__file__).resolve().parent.parent / "systemd" / "99-uwb-hub.rules"


def _directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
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


def test_a_first_start_compiling_the_solver_extends_the_timeout_and_stops_promptly(
        tmp_path: Path) -> None:
    """With an empty numba cache the daemon compiles the solver (a minute or more):
    meanwhile systemd gets EXTEND_TIMEOUT_USEC with a STATUS saying why, and a SIGTERM
    ends it at once with exit 0 and no READY (it never was)."""

    from gateway_helpers import Gateway, free_port

    gw = Gateway(tmp_path, tmp_path / "no-hub", "cold", "--listen",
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
