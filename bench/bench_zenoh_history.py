"""CPU per pose of the advanced pose publisher (history cache, miss detection) against a
plain publisher, in the same run.

Both publishers are declared on one session exactly as :class:`gateway.zenoh_io.
GatewayZenoh` declares the pose publisher (JSON, congestion control drop, express), on
two keys; the advanced one adds the cache (:func:`gateway.zenoh_io.pose_cache_size` at
100 Hz: 100 poses), miss detection with the sporadic heartbeat and publisher detection.
Each key has a subscriber in a second session (the advanced key an advanced subscriber
with history, as ``subscribe(history=True)``), so every sample really goes out. Rounds
alternate between the two publishers, each ``put`` of a paper-arm pose (≈ 700 bytes)
timed with ``time.thread_time_ns``, in two regimes: back to back (hot) and paced at
100 Hz (one put every 10 ms, alternating), as the daemon publishes.

Usage: .venv/bin/python bench/bench_zenoh_history.py [--rounds N] [--quick]
Only loopback: the sessions meet on tcp/127.0.0.1 on a free port, scouting off.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402
import zenoh.ext  # noqa: E402
from pacing import Pacer  # noqa: E402

from gateway.messages import dumps  # noqa: E402
from gateway.zenoh_io import (  # noqa: E402
    POSE_HEARTBEAT_S,
    POSE_HISTORY_S,
    client_config,
    free_loopback_port,
    pose_cache_size,
)

PACE_S = 0.01


def pose_text(seq: int) -> str:
    """A paper-arm pose of the usual size and fields."""
    agent = {"id": 1, "name": "elbow", "position": [0.0123456789, 0.2987654321, -0.0456789],
             "azimuth": 1.23456789, "polar": 1.6789012, "valid": True,
             "position_std": 0.00123456}
    return dumps({"gateway": "bench", "seq": seq % 65536, "hub_time": seq * 0.01,
                  "time": time.time(), "agents": [agent, {**agent, "id": 2, "name": "wrist"}],
                  "offsets": {"elbow": 0.012345, "wrist": -0.0234567}, "iterations": 3,
                  "converged": True, "status": "ok", "residual_rms": 0.00231,
                  "chi2_per_dof": 0.98765, "warm_start": True, "solve_us": 123.4,
                  "skipped": 0, "wait_us": 12.3, "latency_us": 234.5})


def measure(pubs: dict[str, object], n: int, pace_s: float) -> dict[str, list[float]]:
    """µs of thread CPU per put, per publisher, alternating."""
    per: dict[str, list[float]] = {k: [] for k in pubs}
    tt = time.thread_time_ns
    pacer = Pacer(pace_s)
    names = list(pubs)
    for k in range(2 * n):
        name = names[k % 2]
        text = pose_text(k)
        pacer.wait()
        t0 = tt()
        pubs[name].put(text)  # type: ignore[attr-defined]
        t1 = tt()
        if k >= 40:
            per[name].append((t1 - t0) / 1e3)
    return per


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2000, help="puts per publisher and regime")
    ap.add_argument("--quick", action="store_true", help="300 puts (a smoke run)")
    args = ap.parse_args()
    n = 300 if args.quick else args.rounds
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    a = zenoh.open(client_config(listen=[ep], shared_memory=False))
    b = zenoh.open(client_config(connect=[ep], shared_memory=False))
    enc, drop = zenoh.Encoding.APPLICATION_JSON, zenoh.CongestionControl.DROP
    got = {"plain": 0, "advanced": 0}

    def count(name: str) -> object:
        return lambda _s: got.__setitem__(name, got[name] + 1)

    cache = pose_cache_size(PACE_S)
    pubs = {
        "plain": a.declare_publisher("bench/plain/pose", encoding=enc, congestion_control=drop,
                                     express=True),
        "advanced": zenoh.ext.declare_advanced_publisher(
            a, "bench/adv/pose", encoding=enc, congestion_control=drop, express=True,
            cache=zenoh.ext.CacheConfig(cache),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(
                heartbeat=None, sporadic_heartbeat=POSE_HEARTBEAT_S),
            publisher_detection=True),
    }
    subs = [b.declare_subscriber("bench/plain/pose", count("plain")),
            zenoh.ext.declare_advanced_subscriber(
                b, "bench/adv/pose", count("advanced"), history=zenoh.ext.HistoryConfig(
                    detect_late_publishers=True, max_age=POSE_HISTORY_S))]
    misses = [0]
    listener = subs[1].sample_miss_listener(
        lambda m: misses.__setitem__(0, misses[0] + m.nb))
    time.sleep(1.0)  # the subscriptions reach the publishers
    try:
        hot = measure(pubs, n, 0.0)
        paced = measure(pubs, n, PACE_S)
        time.sleep(0.5)
    finally:
        listener.undeclare()
        for s in subs:
            s.undeclare()
        for p in pubs.values():
            p.undeclare()
        b.close()
        a.close()
    print(f"\nCPU per put, µs ({n} puts per publisher and regime, alternating; cache "
          f"{cache} poses; received {got}, missed {misses[0]})")
    print(f"{'publisher':<10s} {'hot median':>11s} {'hot mean':>9s} {'paced median':>13s} "
          f"{'paced mean':>11s}")
    for k in pubs:
        print(f"{k:<10s} {statistics.median(hot[k]):11.1f} {statistics.fmean(hot[k]):9.1f} "
              f"{statistics.median(paced[k]):13.1f} {statistics.fmean(paced[k]):11.1f}")
    for regime, r in (("hot", hot), ("paced", paced)):
        d = statistics.median(r["advanced"]) - statistics.median(r["plain"])
        print(f"advanced − plain, {regime}: {d:+.1f} µs per pose (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
