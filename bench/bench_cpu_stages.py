"""CPU per round of each stage of the gateway's per-round work, hot and paced.

The stages are the daemon's own code, run in this process on the simulated hub's rounds
(paper arm, 100 Hz, asynchronous wrist), in the daemon's order:

  driver   ``CompiledDriver.feed`` on one round's bytes (COBS, CRC, parse, timestamps →
           pseudo-ranges, clock tracking: one compiled call) and the round's
           ``RoundRanges``, as the reader does
  pipeline ``Pipeline.process``: measurements, tracker prediction, production solve,
           tracker update -> RoundResult
  (solve)  the solve and the tracker's share of it (``solve_us`` is wall time: preempted
           or not, this is what the loop waited for)
  encode   ``PoseEncoder.encode``: the pose message from the result, then orjson
  publish  ``GatewayZenoh.publish_pose`` on a real session (loopback, one subscriber in
           this process, so the sample really goes out)

Each stage's CPU time (``time.thread_time_ns``) is measured per round in two regimes:

  hot     rounds back to back: the baseline, every cache and branch predictor warm;
  paced   one round every 10 ms, as at 100 Hz: between two rounds the thread sleeps and
          other work (other threads, other processes, the VM's neighbours) takes the
          caches over.

The paced/hot ratio is what a round costs at 100 Hz over what a hot loop suggests; the
paced total is set against the issue-5 budget (5 % of a core at 100 Hz = 500 µs per
round, all threads). Thread wake-ups, the serial read and Zenoh's own transmit thread
come on top of these stages; ``bench_e2e.py`` measures the whole daemon and
``bench_wakeups.py`` the wake-up floor.

Usage: .venv/bin/python bench/bench_cpu_stages.py [--rounds N] [--quick]
Only loopback: the Zenoh session listens on tcp/127.0.0.1 on a free port, scouting off.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from drivers.compiled import CompiledDriver  # noqa: E402
from drivers.kernels.layout import EV_ROUND  # noqa: E402
from drivers.ranges import RangeConfig  # noqa: E402
from gateway.config import GatewayConfig, default_config  # noqa: E402
from gateway.messages import Delivery, PoseEncoder  # noqa: E402
from gateway.pipeline import Pipeline  # noqa: E402
from gateway.zenoh_io import GatewayZenoh, client_config  # noqa: E402
from gateway.zenoh_io import free_loopback_port as free_port  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402

STAGES = ("driver", "pipeline", "(solve)", "encode", "publish")
BUDGET_US = 500.0  # 5 % of a core at 100 Hz
PACE_S = 0.01



def run(wires: list[bytes], cfg: GatewayConfig, gz: GatewayZenoh, pace_s: float,
        label: str) -> dict[str, float]:
    """Median CPU µs per round of every stage over ``wires`` (fresh driver and
    pipeline, so both regimes see the same work)."""
    drv = CompiledDriver(RangeConfig.from_body(cfg.body), skip_conflicts=True)
    pipe = Pipeline(cfg)
    pipe.warm_up()
    encoder = PoseEncoder(cfg.body, cfg.gateway_id)
    tt = time.thread_time_ns
    per: dict[str, list[float]] = {s: [] for s in STAGES}
    n = len(wires)
    next_t = time.perf_counter()
    for k, wire in enumerate(wires):
        if pace_s:
            next_t += pace_s
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        t0 = tt()
        res = drv.feed(wire)
        rounds = [res.round_ranges(i) for i, ev in enumerate(res.frames.tolist())
                  if ev[EV_ROUND] >= 0]
        t2 = tt()
        for rr in rounds:
            out = pipe.process(rr, epoch=0)
            t3 = tt()
            text, _ = encoder.encode(out, Delivery(skipped=0, latency_us=0.0))
            t4 = tt()
            gz.publish_pose(text, {})
            t5 = tt()
            if k >= 20:  # the first rounds start the predictor and fill the caches
                for s, v in (("driver", t2 - t0), ("pipeline", t3 - t2),
                             ("(solve)", out.solve_s * 1e9), ("encode", t4 - t3),
                             ("publish", t5 - t4)):
                    per[s].append(v / 1e3)
        if k % 100 == 99 or k == n - 1:
            print(f"\r  {label:<8s} {k + 1:5d}/{n}", end="\n" if k == n - 1 else "",
                  file=sys.stderr, flush=True)
    return {s: statistics.median(v) for s, v in per.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1000, help="rounds per regime")
    ap.add_argument("--quick", action="store_true", help="200 rounds (a smoke run)")
    args = ap.parse_args()
    n = 200 if args.quick else args.rounds
    hub = SimulatedHub(SimConfig(body="paper_arm", rate_hz=100.0, seed=1))
    wires = [w for w, _ in hub.rounds(n + 20)]
    base = default_config()
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = dataclasses.replace(base, zenoh=dataclasses.replace(base.zenoh, listen=(ep,)))
    import zenoh

    gz = GatewayZenoh(cfg, info=lambda: "{}")
    sub_session = zenoh.open(client_config(connect=[ep], shared_memory=False))
    got = [0]
    sub = sub_session.declare_subscriber(f"uwb/{cfg.gateway_id}/pose",
                                         lambda _s: got.__setitem__(0, got[0] + 1))
    time.sleep(1.0)  # let the subscription reach the publisher
    try:
        hot = run(wires, cfg, gz, 0.0, "hot")
        paced = run(wires, cfg, gz, PACE_S, "paced")
    finally:
        sub.undeclare()
        sub_session.close()
        gz.close()
    print(f"\nCPU per round, µs (median over {n} rounds; paper arm, asynchronous wrist; "
          f"{got[0]} poses reached the subscriber)")
    print(f"{'stage':<10s} {'hot':>8s} {'paced 100 Hz':>13s} {'paced/hot':>10s}")
    tot_hot = tot_paced = 0.0
    for s in STAGES:
        h, p = hot[s], paced[s]
        if not s.startswith("("):
            tot_hot += h
            tot_paced += p
        print(f"{s:<10s} {h:8.1f} {p:13.1f} {p / h:10.2f}")
    print(f"{'sum':<10s} {tot_hot:8.1f} {tot_paced:13.1f} {tot_paced / tot_hot:10.2f}  "
          "(without '(solve)', a part of 'pipeline')")
    print(f"\nissue-5 budget at 100 Hz (5 % of a core, every thread): {BUDGET_US:.0f} µs per "
          f"round; these stages alone use {tot_paced:.0f} µs paced ({tot_paced / BUDGET_US:.2f}× "
          "the budget), before the serial read, the thread wake-ups and Zenoh's transmit "
          "thread")
    return 0


if __name__ == "__main__":
    sys.exit(main())
