"""Pacing for the benchmarks that run rounds at the hub's rate (a helper, not a bench)."""

from __future__ import annotations

import time


class Pacer:
    """Sleeps until the next tick of a fixed period, so work runs at a steady rate
    (a late tick is not made up with a burst beyond the schedule's own catch-up).

    Args:
        period_s: the tick period, s; 0 never sleeps (back to back).
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = time.perf_counter()

    def wait(self) -> None:
        """Sleep until the next tick."""
        if not self.period_s:
            return
        self._next += self.period_s
        delay = self._next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
