"""Running statistics for the status messages: percentiles over a sliding window.

Values are appended from the real-time loop (O(1), a preallocated ``array('d')`` ring:
storing a float into it costs a fraction of storing into a numpy array element, and numpy
views it without a copy); percentiles are computed only when a status message is built,
about once a second.
"""

from __future__ import annotations

import contextlib
import threading
import time
from array import array
from typing import Any

import numpy as np

#: Percentiles reported in status messages.
PERCENTILES = (50.0, 90.0, 99.0)


class SlidingWindow:
    """The last ``size`` values of one quantity (e.g. latency in µs).

    Raises:
        ValueError: ``size`` < 1.
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"window size must be at least 1, got {size}")
        self._buf = array("d", bytes(8 * size))
        self._size = size
        self._n = 0  # values ever added
        self._lock = threading.Lock()
        self.total = 0.0
        self.maximum = float("-inf")

    def __len__(self) -> int:
        return min(self._n, self._size)

    @property
    def count(self) -> int:
        """Values added since creation (not only those still in the window)."""
        return self._n

    def add(self, value: float) -> None:
        """Append one value, evicting the oldest when the window is full."""
        with self._lock:
            self._buf[self._n % self._size] = value
            self._n += 1
            self.total += value
            if value > self.maximum:
                self.maximum = value

    def values(self) -> np.ndarray:
        """A copy of the values in the window (order not guaranteed)."""
        with self._lock:
            return np.frombuffer(self._buf, dtype=np.float64, count=len(self)).copy()

    def percentiles(self, qs: tuple[float, ...] = PERCENTILES) -> dict[str, float | None]:
        """``{"p50": ..., "p99": ..., "max": ..., "mean": ...}`` over the window; None if empty."""
        v = self.values()
        if v.size == 0:
            return {**{f"p{q:g}": None for q in qs}, "max": None, "mean": None}
        # One sort and numpy's default ("linear") interpolation by hand: np.percentile's
        # generality costs ~100 µs per call, and this runs in the real-time loop.
        v.sort()
        vals = v.tolist()
        last = len(vals) - 1
        out: dict[str, float | None] = {}
        for q in qs:
            pos = q / 100.0 * last
            lo = int(pos)
            hi = min(lo + 1, last)
            frac = pos - lo
            out[f"p{q:g}"] = vals[lo] + (vals[hi] - vals[lo]) * frac if frac else vals[lo]
        out["max"] = vals[-1]
        out["mean"] = float(v.mean())
        return out

    def summary(self, qs: tuple[float, ...] = PERCENTILES) -> dict[str, Any]:
        """Percentiles plus the lifetime count and maximum."""
        out: dict[str, Any] = dict(self.percentiles(qs))
        out["count"] = self._n
        out["max_ever"] = None if self._n == 0 else self.maximum
        return out


class RateMeter:
    """Rate of a growing total (e.g. bytes received), per second, over windows of at
    least ``min_s`` seconds, so that extra readings in between do not make it noisy.

    ``rate`` is None until the first full window. A total that went backwards (a
    counter reset) restarts the window.
    """

    __slots__ = ("_n0", "_t0", "min_s", "rate")

    def __init__(self, min_s: float = 0.5) -> None:
        self.min_s = min_s
        self._t0: float | None = None
        self._n0 = 0.0
        self.rate: float | None = None

    def update(self, total: float, t_s: float) -> float | None:
        """Note ``total`` at time ``t_s`` (s, monotonic); returns the current rate."""
        if self._t0 is None or total < self._n0:
            self._t0, self._n0 = t_s, total
        elif t_s - self._t0 >= self.min_s:
            self.rate = (total - self._n0) / (t_s - self._t0)
            self._t0, self._n0 = t_s, total
        return self.rate


class CpuMeter:
    """CPU time of the process and of named threads, per second and per round, over the
    interval between two :meth:`update` calls (the status period).

    Reads the kernel's per-thread CPU clocks (``pthread_getcpuclockid``), so it costs
    nothing per round; a thread is added once it runs (``watch``) and reports None after
    it has ended.
    """

    def __init__(self) -> None:
        self._clocks: dict[str, int] = {}
        self._prev: tuple[float, dict[str, float | None], dict[str, int]] | None = None
        self.last: dict[str, Any] | None = None

    def watch(self, name: str, thread_ident: int | None) -> None:
        """Measure a thread (by ``threading`` ident) under ``name`` from now on; an ident
        of None (a thread not started) is ignored."""
        if thread_ident is None:
            return
        # not Linux (no per-thread clocks), or the thread is already gone: not measured
        with contextlib.suppress(OSError, AttributeError):
            self._clocks[name] = time.pthread_getcpuclockid(thread_ident)

    def _read(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {"process": time.process_time()}
        for name, clk in self._clocks.items():
            try:
                out[name] = time.clock_gettime(clk)
            except OSError:  # the thread ended
                out[name] = None
        return out

    def update(self, rounds: dict[str, int], now_s: float) -> dict[str, Any] | None:
        """Note the CPU clocks at ``now_s`` (monotonic s); ``rounds`` maps each clock name
        to its round count so far (``process`` and every watched thread; a name missing
        here gets no per-round figure). Returns (and keeps as :attr:`last`)
        ``{"process_pct": % of one core, "per_round_us": {name: µs or None},
        "interval_s": s, "rounds": process rounds in it}`` for the interval since the
        previous call, or None on the first call."""
        cpu = self._read()
        prev = self._prev
        self._prev = (now_s, cpu, dict(rounds))
        if prev is None or now_s <= prev[0]:
            return self.last
        t0, cpu0, rounds0 = prev
        dt = now_s - t0
        per_round: dict[str, float | None] = {}
        for name, c1 in cpu.items():
            c0 = cpu0.get(name)
            dn = rounds.get(name, 0) - rounds0.get(name, 0)
            per_round[name] = (round((c1 - c0) / dn * 1e6, 1)
                               if c1 is not None and c0 is not None and dn > 0 else None)
        c_proc = cpu["process"]
        c_proc0 = cpu0["process"]
        assert c_proc is not None and c_proc0 is not None
        self.last = {"process_pct": round(100.0 * (c_proc - c_proc0) / dt, 2),
                     "per_round_us": per_round, "interval_s": round(dt, 3),
                     "rounds": rounds.get("process", 0) - rounds0.get("process", 0)}
        return self.last
