#!/usr/bin/env python3
"""How fast the serial transport is back after a replug, and what it loses meanwhile.

A real pseudo-terminal stands for the USB adapter (``tests/drivers_helpers.PtyHub``:
the test writes to the master side, the transport opens a stable symlink), read by a
thread as the daemon's reader does. Each cycle unplugs it (master closed, link
removed), waits 0.5-1.5 × ``--away`` seconds (random, so the plug does not line up
with the transport's looks), plugs a new pty behind the same link and writes a marker
at once; the figure is the time from the plug to the marker read. Two transports in the
same run:

* ``node watch``: :class:`drivers.transport.SerialDeviceTransport` as shipped, which
  looks for the device node every ``PRESENCE_POLL_S`` while it is absent;
* ``backoff only`` (the baseline): the same class with the node watch turned off, so
  it reopens only at its backoff attempts (0.1 s doubling to 2 s, the defaults).

Printed: p50 / p90 / max reconnect time of each, their ratio, and the marker bytes each
lost (0: the bytes written right after the plug are kept, not flushed by the open).
Usage: ``python bench/bench_reconnect.py [--cycles 20] [--away 1.0]``.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from drivers_helpers import PtyHub  # noqa: E402

from drivers.errors import TransportError  # noqa: E402
from drivers.transport import SerialDeviceTransport  # noqa: E402


class _BackoffOnly(SerialDeviceTransport):
    """The shipped transport without the node watch: the baseline."""

    def _present(self) -> None:  # type: ignore[override]
        return None


def cycle_times(cls: type[SerialDeviceTransport], cycles: int, away_s: float,
                label: str) -> tuple[list[float], int]:
    """Reconnect times (s) over ``cycles`` replugs, and the marker bytes lost.

    A reader thread reads the transport the whole time, as the daemon's does, so the
    plug happens while it sleeps in ``read``."""
    times: list[float] = []
    lost = 0
    rng = random.Random(1)
    got = bytearray()
    cond = threading.Condition()
    stop = threading.Event()
    with tempfile.TemporaryDirectory() as tmp:
        hub = PtyHub(str(Path(tmp) / "usb-hub"))
        t = cls(hub.link)

        def reader() -> None:
            while not stop.is_set():
                try:
                    data = t.read(0.5)
                except TransportError:
                    return  # closed
                if data:
                    with cond:
                        got.extend(data)
                        cond.notify_all()

        th = threading.Thread(target=reader, name="bench-reader")
        th.start()
        try:
            for k in range(cycles):
                hub.unplug()
                # a random phase: a whole number of 50 ms looks would line the plug up
                # with the transport's next look and flatter it
                time.sleep(away_s * rng.uniform(0.5, 1.5))
                marker = f"<{k:04d}>".encode()
                hub.plug()
                t0 = time.monotonic()
                hub.write(marker)
                with cond:
                    ok = cond.wait_for(lambda m=marker: m in got, timeout=10.0)
                    dt = time.monotonic() - t0
                    got.clear()
                if ok:
                    times.append(dt)
                else:
                    lost += len(marker)
                print(f"\r  {label:<13s} {k + 1:3d}/{cycles}", end="", file=sys.stderr,
                      flush=True)
        finally:
            stop.set()
            t.close()
            th.join(5.0)
            hub.close()
    print(file=sys.stderr)
    return times, lost


def _pct(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20, help="replugs per transport")
    ap.add_argument("--away", type=float, default=1.0, help="seconds unplugged per cycle")
    args = ap.parse_args()
    rows = {}
    for label, cls in (("node watch", SerialDeviceTransport),
                       ("backoff only", _BackoffOnly)):
        rows[label] = cycle_times(cls, args.cycles, args.away, label)
    print(f"reconnect after a replug ({args.cycles} cycles, {args.away:.1f} s unplugged)")
    print(f"{'transport':<14s} {'p50 ms':>8s} {'p90 ms':>8s} {'max ms':>8s} {'lost B':>7s}")
    for label, (times, lost) in rows.items():
        if not times:
            print(f"{label:<14s} {'-':>8s} {'-':>8s} {'-':>8s} {lost:7d}")
            continue
        print(f"{label:<14s} {1e3 * statistics.median(times):8.1f} "
              f"{1e3 * _pct(times, 90):8.1f} {1e3 * max(times):8.1f} {lost:7d}")
    watch, base = rows["node watch"][0], rows["backoff only"][0]
    if watch and base:
        print(f"p50 ratio node watch / backoff only: "
              f"{statistics.median(watch) / statistics.median(base):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
