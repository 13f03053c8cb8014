"""End-to-end benchmark of the gateway on loopback: pty write → Zenoh subscriber callback.

For each scenario the simulated hub's bytes (generated beforehand, so the simulator costs
nothing during the run) are written round by round, paced at the round rate, to the
master side of a pseudo-terminal; the real daemon (``uwb-gateway run``, a subprocess)
reads the slave side; this process subscribes to ``uwb/<id>/pose`` and notes when each
round's pose arrives. Reported per scenario:

* latency from the write of a round to the arrival of its pose: p50 / p99 / max;
* rounds written, poses received, rounds the daemon skipped (newest-wins hand-off);
* CPU of the daemon process per round (user + system, from /proc) and in % of one core,
  and per round for its busiest threads by name (``main``: the loop; ``uwb-reader``;
  Zenoh's ``tx-0`` …).

Baselines, measured in the same run: a bare relay (read the pty, publish each chunk on
Zenoh; no decoding, no solving) over the same path at 1 kHz and at 100 Hz, so
``p50/base`` and ``cpu/base`` = the daemon's latency and CPU per round over that floor
of pty + Zenoh on this machine, at the same rate where there is a relay run for it.

Goals (issue 5): paper's arm at 1 kHz for 60 s with no skipped round and p99 ≤ 2 ms;
CPU ≤ 5 % of a core at 100 Hz. Goals of the lean real-time path (issue 13): CPU per
round at 100 Hz ≤ 1.5 × the relay's (paper arm) and ≤ 3 × (full body, against a relay
of the full body's frames), p50 ≤ the relay's + 150 µs (paper arm, 100 Hz).
``--quick`` shortens every scenario (not the goal run).
Only loopback: every endpoint is tcp/127.0.0.1 on a free port, multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
import os
import pty
import subprocess
import sys
import tempfile
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from gateway.zenoh_io import client_config  # noqa: E402
from gateway.zenoh_io import free_loopback_port as free_port  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")



def cpu_s(pid: int, *, children: bool = False) -> float:
    """User + system CPU seconds of a process (``children``: of the children it has
    reaped instead)."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    k = 13 if children else 11
    return (int(fields[k]) + int(fields[k + 1])) / CLK_TCK


def stop_process(proc: subprocess.Popen[Any], grace_s: float = 15.0) -> None:
    """Ask a child process to stop (SIGTERM), kill it after ``grace_s`` seconds, reap
    it; nothing to do when it has exited already."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU seconds per thread name of a process ("main" for the main
    thread; threads of one name, such as Zenoh's workers, summed)."""
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                text = fh.read()
        except OSError:
            continue  # the thread ended while we looked
        name = "main" if tid == str(pid) else text[text.index("(") + 1:text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


@dataclass
class Result:
    name: str
    rate_hz: float
    written: int
    received: int
    skipped: int
    p50_us: float
    p99_us: float
    max_us: float
    cpu_us_per_round: float
    cpu_pct: float
    daemon_p99_us: float | None = None  # p99 of the daemon's latency_us (read → about to publish)
    daemon_wait_p99_us: float | None = None  # p99 of its wait_us (read → the loop takes the round)
    #: CPU µs per round of the daemon's busiest threads, by thread name
    threads_us_per_round: dict[str, float] | None = None
    #: seqs written whose pose never arrived (skipped ones included)
    missing: tuple[int, ...] = ()
    #: the daemon's last status message (None for the relay)
    status: dict[str, Any] | None = None
    #: the daemon's own CPU accounting (status "cpu") of its last status period with rounds
    daemon_cpu: dict[str, Any] | None = None
    #: the built-in body of the run
    body: str = ""


def generate(body: str, rate_hz: float, n_rounds: int, seed: int) -> list[tuple[int, bytes]]:
    """(seq, bytes to write) per round, the status/hello frames riding along."""
    hub = SimulatedHub(SimConfig(body=body, rate_hz=rate_hz, seed=seed))
    return [(truth.seq, wire) for wire, truth in hub.rounds(n_rounds)]


def _wait_ready(session: Any, key: str, timeout_s: float) -> None:
    seen: list[Any] = []
    sub = session.liveliness().declare_subscriber(key, seen.append, history=True)
    end = time.monotonic() + timeout_s
    try:
        while not seen and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        sub.undeclare()
    if not seen:
        raise SystemExit(f"no liveliness token {key} within {timeout_s} s")


def run_scenario(name: str, body: str, rate_hz: float, duration_s: float, *,
                 relay: bool = False, seed: int = 1, predictor: str | None = None,
                 gateway: dict[str, float] | None = None,
                 zenoh_config: str | None = None) -> Result:
    """One timed run; ``relay`` runs the bare baseline instead of the daemon.

    ``gateway``: [gateway] settings for the daemon's configuration (key -> value)."""
    import zenoh

    n = int(rate_hz * duration_s)
    rounds = generate(body, rate_hz, n, seed)
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    gid = "bench"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    tmp = tempfile.TemporaryDirectory(prefix="uwb-bench-")
    if relay:
        argv = [sys.executable, __file__, "--relay", path, ep]
    else:
        cfg = Path(tmp.name) / "gw.toml"
        extra = "".join(f"{k} = {v}\n" for k, v in (gateway or {}).items())
        cfg.write_text(f'[gateway]\nid = "{gid}"\n{extra}[body]\nbuiltin = "{body}"\n'
                       + (f'[predictor]\nname = "{predictor}"\n' if predictor else ""))
        argv = [sys.executable, "-m", "gateway.cli", "run", "--config", str(cfg),
                "--port", path, "--listen", ep, "--log-level", "WARNING"]
        if zenoh_config:
            argv += ["--zenoh-config", zenoh_config]
    proc = subprocess.Popen(argv, env=env, cwd=str(REPO), stdin=subprocess.DEVNULL)
    arrivals: list[tuple[float, bytes]] = []
    session = zenoh.open(client_config(connect=[ep], shared_memory=False))
    try:
        _wait_ready(session, f"uwb/{gid}", 600.0)
        sub = session.declare_subscriber(
            f"uwb/{gid}/pose", lambda s: arrivals.append((time.perf_counter(),
                                                          s.payload.to_bytes())))
        statuses: list[bytes] = []
        sub_status = None if relay else session.declare_subscriber(
            f"uwb/{gid}/status", lambda s: statuses.append(s.payload.to_bytes()))
        time.sleep(1.0)  # let the subscription propagate
        written: dict[int, float] = {}
        period = 1.0 / rate_hz
        c0 = cpu_s(proc.pid)
        th0 = thread_cpu_s(proc.pid)
        t0 = time.perf_counter()
        for k, (seq, data) in enumerate(rounds):
            target = t0 + k * period
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            written[seq] = time.perf_counter()
            os.write(master, data)
        wall = time.perf_counter() - t0
        time.sleep(1.0)
        c1 = cpu_s(proc.pid)
        th1 = thread_cpu_s(proc.pid)
        sub.undeclare()
        if sub_status is not None:
            time.sleep(1.1)  # one more status, sent after the last round
            sub_status.undeclare()
    finally:
        session.close()
        stop_process(proc)
        os.close(master)
        os.close(slave)
        tmp.cleanup()

    lat: list[float] = []
    skipped = 0
    daemon_lat: list[float] = []
    daemon_wait: list[float] = []
    seqs = set()
    for t_arr, payload in arrivals:
        if relay:
            seq = int.from_bytes(payload[:2], "little")
        else:
            msg = json.loads(payload)
            seq = int(msg["seq"])
            skipped = max(skipped, int(msg.get("skipped", 0)))
            daemon_lat.append(float(msg["latency_us"]))
            daemon_wait.append(float(msg.get("wait_us", 0.0)))
        if seq in written and seq not in seqs:
            seqs.add(seq)
            lat.append((t_arr - written[seq]) * 1e6)
    a = np.array(lat) if lat else np.array([np.nan])
    cpu = c1 - c0
    return Result(
        name=name, body=body, rate_hz=rate_hz, written=len(rounds), received=len(seqs),
        skipped=skipped if not relay else len(rounds) - len(seqs),
        p50_us=float(np.percentile(a, 50)), p99_us=float(np.percentile(a, 99)),
        max_us=float(np.max(a)), cpu_us_per_round=cpu / max(1, len(rounds)) * 1e6,
        cpu_pct=100.0 * cpu / wall,
        daemon_p99_us=float(np.percentile(daemon_lat, 99)) if daemon_lat else None,
        daemon_wait_p99_us=float(np.percentile(daemon_wait, 99)) if daemon_wait else None,
        threads_us_per_round={k: (v - th0.get(k, 0.0)) / max(1, len(rounds)) * 1e6
                              for k, v in th1.items() if v - th0.get(k, 0.0) > 0},
        missing=tuple(sorted(set(written) - seqs)),
        status=json.loads(statuses[-1]) if statuses else None,
        daemon_cpu=_last_cpu(statuses),
    )


def _last_cpu(statuses: list[bytes]) -> dict[str, Any] | None:
    """The status "cpu" block of the last full status period of the stream: the last
    with the most rounds (the first and the last period hold part of the stream only)."""
    blocks = [c for c in (json.loads(raw).get("cpu") for raw in statuses)
              if c and c["per_round_us"].get("loop") is not None]
    if not blocks:
        return None
    most = max(c["rounds"] / c["interval_s"] for c in blocks)
    return dict(next(c for c in reversed(blocks) if c["rounds"] / c["interval_s"] >= 0.9 * most))


def relay_main(path: str, ep: str) -> int:
    """The baseline: read the pty, publish each frame's seq + bytes on Zenoh, nothing else."""
    import signal

    import zenoh

    from drivers import cobs

    session = zenoh.open(client_config(listen=[ep], shared_memory=False))
    pub = session.declare_publisher("uwb/bench/pose", express=True)
    tok = session.liveliness().declare_token("uwb/bench")
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.__setitem__(0, False))
    fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
    buf = b""
    import select

    while running[0]:
        r, _, _ = select.select([fd], [], [], 0.1)
        if not r:
            continue
        buf += os.read(fd, 65536)
        *frames, buf = buf.split(b"\x00")
        for f in frames:
            if not f:
                continue
            try:
                payload = cobs.decode(f)
            except Exception:
                continue
            # seq sits at offset 2 of the payload header
            pub.put(payload[2:4] + payload)
    os.close(fd)
    tok.undeclare()
    session.close()
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    ap.add_argument("--relay", nargs=2, metavar=("PTY", "ENDPOINT"), help=argparse.SUPPRESS)
    ap.add_argument("--only", help="run only scenarios whose name contains this")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--predictor", help="override the configuration's predictor")
    ap.add_argument("--handoff-max-wait", type=float, metavar="PERIODS",
                    help="override [gateway] handoff_max_wait (periods a round may wait)")
    ap.add_argument("--zenoh-config", metavar="FILE.json5",
                    help="the daemon's Zenoh configuration file (as `run --zenoh-config`)")
    ap.add_argument("--handoff-catch-up", type=float, metavar="S",
                    help="override [gateway] handoff_catch_up_s (wait while keeping up)")
    args = ap.parse_args()
    if args.relay:
        return relay_main(*args.relay)
    q = args.quick
    scenarios = [
        ("baseline relay, paper arm 1 kHz", "paper_arm", 1000.0, 5.0 if q else 20.0, True),
        ("baseline relay, paper arm 100 Hz", "paper_arm", 100.0, 5.0 if q else 20.0, True),
        ("gateway, paper arm 100 Hz", "paper_arm", 100.0, 5.0 if q else 20.0, False),
        ("gateway, paper arm 1 kHz", "paper_arm", 1000.0, 5.0 if q else 60.0, False),
        ("baseline relay, full body 100 Hz", "full_body", 100.0, 5.0 if q else 20.0, True),
        ("gateway, full body 100 Hz", "full_body", 100.0, 5.0 if q else 20.0, False),
        ("gateway, full body 200 Hz", "full_body", 200.0, 5.0 if q else 20.0, False),
    ]
    gateway = {k: v for k, v in (("handoff_max_wait", args.handoff_max_wait),
                                 ("handoff_catch_up_s", args.handoff_catch_up))
               if v is not None}
    results: list[Result] = []
    for name, body, rate, dur, relay in scenarios:
        if args.only and args.only not in name:
            continue
        print(f"running: {name}, {dur:g} s ...", flush=True)
        results.append(run_scenario(name, body, rate, dur, relay=relay,
                                    predictor=args.predictor,
                                    gateway=gateway, zenoh_config=args.zenoh_config))
    # the baseline of a scenario: the bare relay with the same body at the same rate,
    # else the relay at the same rate, else the first relay
    bases = {(r.body, r.rate_hz): r for r in results if r.name.startswith("baseline")}
    by_rate = {rate: r for (_, rate), r in reversed(list(bases.items()))}
    first = next(iter(bases.values()), None)

    def base_of(r: Result) -> Result | None:
        return bases.get((r.body, r.rate_hz), by_rate.get(r.rate_hz, first))

    print()
    print(f"{'scenario':<34} {'rounds':>7} {'poses':>7} {'skip':>5} {'p50 us':>8} "
          f"{'p99 us':>8} {'max us':>8} {'cpu us/r':>9} {'cpu %':>6} {'p50/base':>9} "
          f"{'cpu/base':>9}")
    for r in results:
        base = base_of(r)
        own = base is None or r.name.startswith("baseline")
        ratio = f"{'-':>9}" if own else f"{r.p50_us / base.p50_us:9.2f}"
        cpu_ratio = f"{'-':>9}" if own else f"{r.cpu_us_per_round / base.cpu_us_per_round:9.2f}"
        print(f"{r.name:<34} {r.written:7d} {r.received:7d} {r.skipped:5d} {r.p50_us:8.0f} "
              f"{r.p99_us:8.0f} {r.max_us:8.0f} {r.cpu_us_per_round:9.0f} {r.cpu_pct:6.1f} "
              f"{ratio} {cpu_ratio}")
    print()
    for r in results:
        if r.threads_us_per_round:
            top = sorted(r.threads_us_per_round.items(), key=lambda kv: -kv[1])[:4]
            print(f"{r.name}: CPU per round by thread: "
                  + ", ".join(f"{k} {v:.0f} us" for k, v in top))
        if r.daemon_p99_us is not None:
            print(f"{r.name}: inside the daemon, p99 read → about to publish "
                  f"{r.daemon_p99_us:.0f} us; p99 read → the loop takes the round (decode, "
                  f"ranges, hand-off) {r.daemon_wait_p99_us:.0f} us")
        if r.daemon_cpu is not None:
            pr = r.daemon_cpu["per_round_us"]
            rest = (pr["process"] - pr["reader"] - pr["loop"]
                    if None not in (pr["process"], pr["reader"], pr["loop"]) else None)
            print(f"{r.name}: the daemon's own CPU figures (status 'cpu', its last full "
                  f"{r.daemon_cpu['interval_s']:.1f} s): {r.daemon_cpu['process_pct']:.1f} % "
                  "of a core, per round "
                  f"process {pr['process']} us = reader {pr['reader']} + loop {pr['loop']} + "
                  f"Zenoh and the rest {'-' if rest is None else f'{rest:.0f}'} us")
    for r in results:
        st = r.status or {}
        skipped = (st.get("rounds") or {}).get("skipped", r.skipped)
        lost = len(r.missing) - skipped
        if not r.name.startswith("baseline") and lost:
            # neither delivered nor skipped by the hand-off: lost on the serial side (the
            # status' decoder counters say) or between the daemon and here
            print(f"{r.name}: {lost} poses not received and not skipped (written seqs "
                  f"{', '.join(map(str, r.missing[:12]))}{' ...' if len(r.missing) > 12 else ''})")
            print(f"  the daemon's last status: rounds {st.get('rounds')}, decoder errors "
                  f"{st.get('decoder_errors')}, seq gaps {st.get('seq_gaps')}, zenoh "
                  f"{st.get('zenoh')}")
    print()
    for r in results:
        if r.name == "gateway, paper arm 1 kHz":
            ok = r.skipped == 0 and not r.missing and r.p99_us <= 2000
            print(f"goal 1 kHz paper arm (every round's pose arrives, p99 <= 2000 us): "
                  f"{'met' if ok else 'NOT met'} (skipped {r.skipped}, missing "
                  f"{len(r.missing)}, p99 {r.p99_us:.0f} us)")
        if r.name == "gateway, paper arm 100 Hz":
            print(f"goal CPU at 100 Hz <= 5 % of a core: "
                  f"{'met' if r.cpu_pct <= 5 else 'NOT met'} ({r.cpu_pct:.1f} %)")
        # the lean-real-time-path issue: CPU per round against the same body's relay
        # (paper arm 1.5 x, full body 3 x), the paper arm's p50 within 150 us of its relay
        limit = {"gateway, paper arm 100 Hz": 1.5, "gateway, full body 100 Hz": 3.0}.get(r.name)
        base = base_of(r)
        if limit is not None and base is not None and base.body == r.body:
            ratio = r.cpu_us_per_round / base.cpu_us_per_round
            print(f"goal {r.name}: CPU per round <= {limit:g} x the relay's: "
                  f"{'met' if ratio <= limit else 'NOT met'} ({ratio:.2f} x: "
                  f"{r.cpu_us_per_round:.0f} against {base.cpu_us_per_round:.0f} us)")
        if r.name == "gateway, paper arm 100 Hz" and base is not None:
            extra = r.p50_us - base.p50_us
            print(f"goal {r.name}: p50 latency <= the relay's + 150 us: "
                  f"{'met' if extra <= 150 else 'NOT met'} (+{extra:.0f} us: "
                  f"{r.p50_us:.0f} against {base.p50_us:.0f} us)")
    if args.json:
        Path(args.json).write_text(json.dumps([r.__dict__ for r in results], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
