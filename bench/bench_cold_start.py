#!/usr/bin/env python3
"""From ``uwb-gateway run`` to the first published pose: a fresh install against a warm one.

A simulated hub (the simulator's bytes, generated beforehand) streams at the round rate
into a pseudo-terminal from the moment the daemon is started; the daemon (the real
``uwb-gateway run``, a subprocess) reads it; this process subscribes to its poses.
Measured twice with the same numba cache directory, which starts empty:

* **cold**: a fresh install: every kernel the daemon runs is compiled (on the first start
  by a child process while the interim path serves: docs/daemon.md, "First start");
* **warm** (the baseline): the same start with the cache the cold run wrote.

Printed per run: seconds from the daemon's start to its first pose arriving here and to
the first status saying the compiled path serves (``path``), the daemon's own CPU time
(user + system, /proc) until each, and that of its children (the background compile,
reaped by then); the cold run's children's CPU less the warm run's is the compile work
of a fresh install (the daemon's own CPU meanwhile is the interim path serving).
Targets (lean-real-time-path issue): first pose ≤ 5 s after a cold start, compile CPU
≤ 20 s.

Usage: ``python bench/bench_cold_start.py [--body paper_arm] [--rate 100] [--timeout 600]
[--json FILE]``. Only loopback: this process listens on tcp/127.0.0.1 (a free port,
scouting off) and the daemon connects to it.
"""

from __future__ import annotations

import argparse
import json
import os
import pty
import subprocess
import sys
import tempfile
import threading
import time
import tty
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_e2e import cpu_s, generate, stop_process  # noqa: E402

from gateway.zenoh_io import client_config, free_loopback_port  # noqa: E402

#: The compile work and start-up time the issue asks for (s).
TARGET_FIRST_POSE_S = 5.0
TARGET_COMPILE_CPU_S = 20.0


@dataclass(frozen=True)
class Start:
    """One start of the daemon: which, seconds to the first pose and to the compiled path
    (None: not within the timeout), and the CPU seconds of the daemon and its exited
    children until each (or until the timeout)."""

    name: str
    first_pose_s: float | None
    cpu_s: float
    compiled_s: float | None
    compiled_cpu_s: float
    children_cpu_s: float


def _writer(master: int, rounds: list[bytes], period_s: float, stop: threading.Event) -> None:
    """Write one round per period until told to stop (or out of rounds)."""
    t0 = time.perf_counter()
    for k, data in enumerate(rounds):
        if stop.is_set():
            return
        delay = t0 + k * period_s - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        try:
            os.write(master, data)
        except OSError:
            return


def start_once(name: str, body: str, rate_hz: float, cache_dir: Path, timeout_s: float,
               rounds: list[bytes]) -> Start:
    """Start the daemon with ``cache_dir`` as its numba cache and wait for its first
    pose (progress on stderr every 10 s)."""
    import zenoh

    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    gid = "coldstart"
    session = zenoh.open(client_config(mode="peer", listen=[ep]))
    first: list[float] = []
    compiled: list[float] = []
    sub = session.declare_subscriber(f"uwb/{gid}/pose",
                                     lambda s: first or first.append(time.perf_counter()))

    def on_status(sample: zenoh.Sample) -> None:
        if not compiled and json.loads(sample.payload.to_bytes()).get("path") == "compiled":
            compiled.append(time.perf_counter())

    status_sub = session.declare_subscriber(f"uwb/{gid}/status", on_status)
    master, slave = pty.openpty()
    tty.setraw(slave)
    stop = threading.Event()
    tmp = tempfile.TemporaryDirectory(prefix="uwb-cold-")
    cfg = Path(tmp.name) / "gw.toml"
    cfg.write_text(f'[gateway]\nid = "{gid}"\n[body]\nbuiltin = "{body}"\n')
    argv = [sys.executable, "-m", "gateway.cli", "run", "--config", str(cfg),
            "--port", os.ttyname(slave), "--connect", ep,
            "--listen", f"tcp/127.0.0.1:{free_loopback_port()}", "--log-level", "WARNING"]
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), PYTHONUNBUFFERED="1")
    writer = threading.Thread(target=_writer, args=(master, rounds, 1.0 / rate_hz, stop),
                              daemon=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, cwd=str(REPO), stdin=subprocess.DEVNULL)
    writer.start()
    cpu = cpu_at_compiled = children = 0.0
    try:
        next_report = t0 + 10.0
        while not first and proc.poll() is None and time.perf_counter() - t0 < timeout_s:
            time.sleep(0.02)
            cpu = cpu_s(proc.pid)
            if time.perf_counter() >= next_report:
                print(f"  {name}: {time.perf_counter() - t0:.0f} s, no pose yet, daemon CPU "
                      f"{cpu:.1f} s", file=sys.stderr, flush=True)
                next_report += 10.0
        if first and proc.poll() is None:
            cpu = cpu_s(proc.pid)
            print(f"  {name}: first pose after {first[0] - t0:.2f} s", file=sys.stderr,
                  flush=True)
        while not compiled and proc.poll() is None and time.perf_counter() - t0 < timeout_s:
            time.sleep(0.02)
            cpu_at_compiled = cpu_s(proc.pid)
            if time.perf_counter() >= next_report:
                print(f"  {name}: {time.perf_counter() - t0:.0f} s, serving on the interim "
                      f"path (daemon CPU {cpu_at_compiled:.1f} s) while a child compiles",
                      file=sys.stderr, flush=True)
                next_report += 10.0
        if compiled and proc.poll() is None:
            cpu_at_compiled = cpu_s(proc.pid)
            children = cpu_s(proc.pid, children=True)
    finally:
        stop.set()
        status_sub.undeclare()
        sub.undeclare()
        session.close()
        stop_process(proc)
        writer.join(5)
        os.close(master)
        os.close(slave)
        tmp.cleanup()
    return Start(name, first[0] - t0 if first else None, cpu,
                 compiled[0] - t0 if compiled else None, cpu_at_compiled, children)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--body", default="paper_arm")
    ap.add_argument("--rate", type=float, default=100.0, help="round rate, Hz")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="longest wait for a first pose, s")
    ap.add_argument("--json", type=Path, help="also write the results as JSON")
    args = ap.parse_args()
    n = int(args.rate * (args.timeout + 30.0))
    print(f"generating {n} rounds of {args.body} ...", file=sys.stderr, flush=True)
    rounds = [data for _, data in generate(args.body, args.rate, n, 1)]
    with tempfile.TemporaryDirectory(prefix="uwb-numba-") as cache:
        runs = []
        for name in ("cold", "warm"):
            print(f"{name} start ...", file=sys.stderr, flush=True)
            runs.append(start_once(name, args.body, args.rate, Path(cache), args.timeout,
                                   rounds))
    def cell(s: float | None) -> str:
        return "none" if s is None else f"{s:.2f}"

    print(f"\n{'start':<6} {'first pose s':>13} {'CPU s':>7} {'compiled path s':>16} "
          f"{'CPU s':>7} {'children CPU s':>15}")
    for r in runs:
        print(f"{r.name:<6} {cell(r.first_pose_s):>13} {r.cpu_s:7.2f} "
              f"{cell(r.compiled_s):>16} {r.compiled_cpu_s:7.2f} {r.children_cpu_s:15.2f}")
    cold, warm = runs
    compile_cpu = cold.children_cpu_s - warm.children_cpu_s
    print(f"\ncompile CPU of a fresh install (children, cold − warm): {compile_cpu:.1f} s "
          f"(target ≤ {TARGET_COMPILE_CPU_S:g} s): "
          f"{'met' if compile_cpu <= TARGET_COMPILE_CPU_S else 'NOT met'}")
    ok = cold.first_pose_s is not None and cold.first_pose_s <= TARGET_FIRST_POSE_S

    def shown(s: float | None) -> str:
        return "none" if s is None else f"{s:.1f} s"

    print(f"first pose after a cold start: {shown(cold.first_pose_s)} (target ≤ "
          f"{TARGET_FIRST_POSE_S:g} s): {'met' if ok else 'NOT met'}; after a warm start: "
          f"{shown(warm.first_pose_s)}")
    print(f"compiled path serving after a cold start: {shown(cold.compiled_s)}; after a "
          f"warm start: {shown(warm.compiled_s)}")
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in runs], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
