#!/usr/bin/env python3
"""What a thread wake-up costs on this machine: the floor under the daemon's CPU at 100 Hz.

The gateway's work per round is small (tens of µs hot), but every round wakes threads
that were idle: the reader (its ``poll`` returns), the real-time loop (the hand-off's
condition) and Zenoh's transmit thread. On a virtual machine an idle vCPU is descheduled
by the host, and each wake-up costs CPU time of its own — kernel scheduling, the exits
and cold caches — that grows with the idle time between rounds. This script measures
that cost without any gateway code, at the daemon's rates:

* ``sleep``: one thread sleeping until each period (the pacing alone, the baseline);
* ``condition``: the same, and each period it notifies a second thread waiting on a
  ``threading.Condition`` (the hand-off's wake-up);
* ``pipe``: the same, but the second thread is woken by bytes on a pipe, read by a third
  thread that then notifies it (the reader → loop path of the daemon, on a pipe instead
  of a pty).

Printed: process CPU µs per period for each, and the extra CPU per woken thread over the
``sleep`` baseline measured in the same run. Usage: ``python bench/bench_wakeups.py
[--seconds 5]``.
"""

from __future__ import annotations

import argparse
import os
import threading
import time


def run(mode: str, period_s: float, n: int) -> float:
    """Process CPU seconds per period of ``mode`` at ``period_s``."""
    cond = threading.Condition()
    box: list[int] = []
    done = threading.Event()
    r, w = os.pipe()

    def waiter() -> None:
        while not done.is_set():
            with cond:
                while not box and not done.is_set():
                    cond.wait(0.1)
                box.clear()

    def reader() -> None:
        while os.read(r, 64) and not done.is_set():
            with cond:
                box.append(1)
                cond.notify()

    threads = []
    if mode != "sleep":
        threads.append(threading.Thread(target=waiter))
    if mode == "pipe":
        threads.append(threading.Thread(target=reader))
    for t in threads:
        t.start()
    c0 = time.process_time()
    t0 = time.perf_counter()
    for k in range(n):
        delay = t0 + k * period_s - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        if mode == "pipe":
            os.write(w, b"x")
        elif mode == "condition":
            with cond:
                box.append(1)
                cond.notify()
    cpu = time.process_time() - c0
    done.set()
    with cond:
        cond.notify_all()
    os.write(w, b"x")
    os.close(w)
    for t in threads:
        t.join()
    os.close(r)
    return cpu / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of each run")
    args = ap.parse_args()
    print(f"{'rate':>8} {'sleep':>10} {'condition':>10} {'pipe':>10} "
          f"{'per wake (condition)':>21} {'per wake (pipe, 2)':>19}")
    for rate in (100.0, 1000.0):
        n = int(rate * args.seconds)
        us = {m: run(m, 1.0 / rate, n) * 1e6 for m in ("sleep", "condition", "pipe")}
        print(f"{rate:6.0f} Hz {us['sleep']:8.1f} µs {us['condition']:8.1f} µs "
              f"{us['pipe']:8.1f} µs {us['condition'] - us['sleep']:18.1f} µs "
              f"{(us['pipe'] - us['sleep']) / 2:16.1f} µs", flush=True)
    print("process CPU per period; 'per wake' = extra CPU per woken thread over the "
          "sleep-only baseline of the same run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
