"""CPU per round of ``run --foxglove``: the real-time loop's round with the Foxglove sink
off, on with no client, and on with a client subscribed to every channel.

Each mode runs the daemon's own per-round code (:meth:`gateway.loop.RoundLoop.handle`:
solve, encode, publish on a real loopback Zenoh session, and the Foxglove sink) on the
simulated hub's rounds (paper arm, 100 Hz), paced at 100 Hz as in the daemon, with a
fresh pipeline per mode so every mode sees the same work:

  off       ``loop.sink`` is None (the daemon without ``--foxglove``)
  idle      a :class:`gateway.foxglove_out.FoxgloveOut` on a live server, no client:
            each channel's ``has_sinks()`` is checked, nothing is built
  watched   the same with a Foxglove client (a subprocess, so its CPU is not counted)
            subscribed to the scene, transforms, pose and status channels

Reported per mode: the loop thread's CPU per round (``time.thread_time_ns`` around
``handle``; median and mean) and the whole process's CPU per round (``time.process_time``
over the mode: adds Zenoh's and the Foxglove server's threads, which encode and send on
the WebSocket). ``off`` is the baseline; the modes run off, idle, watched, off again, so
drift shows as a difference between the two ``off`` runs.

Usage: .venv/bin/python bench/bench_foxglove.py [--rounds N] [--quick]
Only loopback: Zenoh on tcp/127.0.0.1 on a free port (scouting off), the Foxglove server
on 127.0.0.1 on a free port.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import struct
import subprocess
import sys
import time
import timeit
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pacing import Pacer  # noqa: E402

from drivers.decoder import StreamDecoder  # noqa: E402
from drivers.protocol import RangingRound  # noqa: E402
from drivers.ranges import RangeConfig, RangeConverter, RoundRanges  # noqa: E402
from gateway.config import GatewayConfig, default_config  # noqa: E402
from gateway.handoff import NewestWins  # noqa: E402
from gateway.loop import RoundLoop  # noqa: E402
from gateway.pipeline import Pipeline  # noqa: E402
from gateway.reader import RoundItem  # noqa: E402
from gateway.zenoh_io import GatewayZenoh  # noqa: E402
from gateway.zenoh_io import free_loopback_port as free_port  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402

PACE_S = 0.01
WARM_ROUNDS = 20  # the first rounds start the predictor and fill the caches


def client(port: int, seconds: float) -> int:
    """A Foxglove client: subscribe to every advertised channel, read for ``seconds`` or
    until SIGTERM, print the message counts per topic as JSON."""
    import signal

    from websockets.sync.client import connect

    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    counts: dict[str, int] = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        topics: dict[int, str] = {}
        subscribed: set[int] = set()
        end = time.monotonic() + seconds
        while time.monotonic() < end and not stop:
            try:
                data = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(data, str):
                m = json.loads(data)
                if m.get("op") == "advertise":
                    new = [c for c in m["channels"] if c["id"] not in subscribed]
                    topics.update({c["id"]: c["topic"] for c in new})
                    subscribed.update(c["id"] for c in new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": c["id"], "channelId": c["id"]} for c in new]}))
                continue
            _, sub, _ = struct.unpack_from("<BIQ", data)
            topic = topics.get(sub, "?")
            counts[topic] = counts.get(topic, 0) + 1
    print(json.dumps(counts))
    return 0


def rounds_of(cfg: GatewayConfig, n: int) -> list[RoundRanges]:
    """``n`` simulated rounds through the daemon's decoder and range converter."""
    hub = SimulatedHub(SimConfig(body="paper_arm", rate_hz=100.0, seed=1))
    dec = StreamDecoder()
    conv = RangeConverter(RangeConfig.from_body(cfg.body))
    out = []
    for wire, _ in hub.rounds(n + 1):
        for d in dec.feed(wire):
            rr = conv.feed(d)
            if isinstance(d.frame, RangingRound) and rr is not None:
                out.append(rr)
    return out


def run_mode(cfg: GatewayConfig, gz: GatewayZenoh, rounds: list[RoundRanges],
             sink: object | None, label: str) -> dict[str, float]:
    """Loop-thread and process CPU per round of ``RoundLoop.handle`` with ``sink``."""
    pipe = Pipeline(cfg)
    pipe.warm_up()
    loop = RoundLoop(cfg, pipe, NewestWins(), gz)
    loop.sink = sink  # type: ignore[assignment]
    tt = time.thread_time_ns
    per: list[float] = []
    pacer = Pacer(PACE_S)
    p0 = 0.0
    for k, rr in enumerate(rounds):
        pacer.wait()
        if k == WARM_ROUNDS:
            p0 = time.process_time()
        item = RoundItem(rr, time.perf_counter_ns(), time.time(), 0, PACE_S)
        t0 = tt()
        loop.handle(item)
        t1 = tt()
        if k >= WARM_ROUNDS:
            per.append((t1 - t0) / 1e3)
    proc_us = (time.process_time() - p0) / (len(rounds) - WARM_ROUNDS) * 1e6
    print(f"  {label} done", file=sys.stderr, flush=True)
    return {"median": statistics.median(per), "mean": statistics.fmean(per),
            "process": proc_us}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1000, help="rounds per mode")
    ap.add_argument("--quick", action="store_true", help="200 rounds (a smoke run)")
    ap.add_argument("--client", type=int, metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client is not None:
        return client(args.client, args.seconds)
    from gateway.foxglove_out import FoxgloveOut, start_live_server

    n = 200 if args.quick else args.rounds
    base = default_config()
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = dataclasses.replace(base, zenoh=dataclasses.replace(base.zenoh, listen=(ep,)))
    rounds = rounds_of(cfg, n + WARM_ROUNDS)
    gz = GatewayZenoh(cfg, info=lambda: "{}")
    out = FoxgloveOut(cfg.body, cfg.gateway_id)
    server = start_live_server(out, "127.0.0.1", 0)
    results: dict[str, dict[str, float]] = {}
    received = ""
    try:
        results["off"] = run_mode(cfg, gz, rounds, None, "off")
        results["idle"] = run_mode(cfg, gz, rounds, out, "idle")
        watch_s = (len(rounds) + 200) * PACE_S + 20.0  # warm-up (JIT cache load) included
        cl = subprocess.Popen([sys.executable, __file__, "--client", str(server.port),
                               "--seconds", str(watch_s)], stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not out.scene_channel.has_sinks() and time.monotonic() < deadline:
            time.sleep(0.05)
        results["watched"] = run_mode(cfg, gz, rounds, out, "watched")
        cl.terminate()
        received = cl.communicate(timeout=30)[0].strip()
        results["off again"] = run_mode(cfg, gz, rounds, None, "off again")
    finally:
        server.stop()
        out.close()
        gz.close()

    # What --foxglove off adds to a round: one attribute load and an `is not None`.
    # (timeit's own loop, timed on an empty statement, is taken off)
    holder = type("L", (), {"sink": None})()
    def best(stmt: str) -> float:
        return min(timeit.repeat(stmt, globals={"h": holder}, number=1_000_000, repeat=5))
    branch_ns = (best("s = h.sink\nif s is not None: pass") - best("pass")) * 1e3
    print(f"\nCPU per round, µs ({n} rounds per mode at 100 Hz; paper arm; RoundLoop.handle "
          "with a real Zenoh publisher)")
    print(f"{'mode':<10s} {'loop median':>12s} {'loop mean':>10s} {'process':>9s}")
    for k, r in results.items():
        print(f"{k:<10s} {r['median']:12.1f} {r['mean']:10.1f} {r['process']:9.1f}")
    off = (results["off"]["median"] + results["off again"]["median"]) / 2
    off_p = (results["off"]["process"] + results["off again"]["process"]) / 2
    for k in ("idle", "watched"):
        print(f"{k} − off: loop {results[k]['median'] - off:+.1f} µs (median), process "
              f"{results[k]['process'] - off_p:+.1f} µs per round")
    print(f"the off branch itself: {branch_ns:.0f} ns per round (timeit)")
    print(f"the client received: {received}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
