"""The bounded hand-off between the serial reader and the solver loop.

The reader must never block on the solver, and a solver that falls behind should work on
fresh data rather than a backlog. The hand-off holds at most ``capacity`` items:

* ``put`` never blocks: when full it drops the oldest item (counted as skipped);
* ``get`` returns the oldest item that is still fresh. An item is stale when a newer one
  is waiting and it has waited longer than ``max_wait_ns``; stale items are dropped
  (counted as skipped), so a solver that fell behind jumps to the newest round.

``capacity=1`` is the pure newest-wins slot. A small capacity with ``max_wait_ns`` of
about one round period absorbs a momentary hiccup (a page fault, another process taking
the core) without losing a round, while bounding the extra latency to that wait.

How long a round may wait depends on whether the consumer keeps up (:class:`LoadTracker`):
one that normally needs a fraction of the period per round works off a backlog in a
few periods, so after a stall it may take older rounds (:attr:`HandoffLimits.catch_up_ns`)
than one that is really too slow, which must jump to the newest
(:attr:`HandoffLimits.wait_ns`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:
    from gateway.config import GatewayConfig

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class HandoffLimits:
    """How long a queued round may wait before it is skipped, and how many are queued.

    Attributes:
        wait_ns: the wait while the consumer is behind (it cannot keep up), ns.
        catch_up_ns: the wait while it keeps up (a backlog is a stall it will work off),
            ns; at least ``wait_ns``.
        capacity: rounds held, enough for every round within the longer wait.
    """

    wait_ns: int
    catch_up_ns: int
    capacity: int


class LoadTracker:
    """Whether a consumer keeps up with items arriving every ``period_s``.

    It keeps an exponential average of the time spent per item with each sample clamped
    to one period: one long stall (the thread descheduled for 20 ms) then moves the
    average by at most ``gain`` periods, while a consumer that really needs a period or
    more per item takes it past ``fraction`` of the period within a few dozen items.
    Below that fraction it works off a backlog by at least one item per period. Once
    behind, it counts as keeping up again only below ``resume`` × ``fraction``, so a
    consumer near the threshold does not flip at every item.

    Args:
        fraction: keeping up means an average below this fraction of the period.
        gain: weight of the newest sample.
        resume: hysteresis factor (< 1) for returning to keeping up.
    """

    __slots__ = ("busy_s", "fraction", "gain", "resume", "up")

    def __init__(self, fraction: float = 0.5, gain: float = 0.02, resume: float = 0.8) -> None:
        self.fraction = fraction
        self.gain = gain
        self.resume = resume
        self.busy_s = 0.0
        self.up = True

    def add(self, busy_s: float, period_s: float) -> bool:
        """Add one item's handling time (s); returns whether the consumer keeps up."""
        self.busy_s += self.gain * (min(busy_s, period_s) - self.busy_s)
        limit = self.fraction * period_s
        self.up = self.busy_s < (limit if self.up else self.resume * limit)
        return self.up


class NewestWins(Generic[T]):
    """Bounded mailbox; ``skipped`` counts items dropped before they were taken.

    Args:
        capacity: most items held (>= 1).
        max_wait_ns: an item older than this is dropped at ``get`` when a newer one
            waits (None: never, only capacity drops). Can be changed at run time, as
            can ``capacity`` (keep it ≥ 1).

    Raises:
        ValueError: capacity < 1.
    """

    def __init__(self, capacity: int = 1, max_wait_ns: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self._cond = threading.Condition(threading.Lock())
        self._items: deque[tuple[int, T]] = deque()
        self.capacity = capacity
        self.max_wait_ns = max_wait_ns
        self._closed = False
        self.put_count = 0
        self.taken = 0
        self.skipped = 0

    def put(self, item: T, t_ns: int | None = None) -> bool:
        """Offer an item received at ``t_ns`` (``perf_counter_ns``, default now); returns
        True when an older item had to be dropped. Never blocks beyond the lock."""
        t = time.perf_counter_ns() if t_ns is None else t_ns
        with self._cond:
            dropped = False
            while len(self._items) >= self.capacity:  # the capacity may have been lowered
                self._items.popleft()
                self.skipped += 1
                dropped = True
            self._items.append((t, item))
            self.put_count += 1
            self._cond.notify()
        return dropped

    def get(self, timeout_s: float | None = None, now_ns: int | None = None) -> T | None:
        """The oldest fresh item, or None after ``timeout_s`` (or once closed and empty)."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout_s)
            if not self._items:
                return None
            limit = self.max_wait_ns
            if limit is not None and len(self._items) > 1:
                now = time.perf_counter_ns() if now_ns is None else now_ns
                while len(self._items) > 1 and now - self._items[0][0] > limit:
                    self._items.popleft()
                    self.skipped += 1
            _, item = self._items.popleft()
            self.taken += 1
            return item

    def close(self) -> None:
        """Wake any waiting ``get``; later gets return what is pending, then None at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def pending(self) -> int:
        """Number of items waiting."""
        with self._cond:
            return len(self._items)


def handoff_limits(cfg: GatewayConfig, period_s: float) -> HandoffLimits:
    """The hand-off's waits and capacity for rounds every ``period_s`` seconds.

    A queued round may wait ``handoff_max_wait`` periods, but at least
    ``handoff_min_wait_s`` (at 1 kHz three periods are shorter than the OS scheduling
    stalls of a busy machine); while the loop keeps up it may wait up to
    ``handoff_catch_up_s`` (a stall it will work off). The queue holds at least
    ``handoff_depth`` rounds and every round still within the longer wait (up to 10,000
    rounds), so a stall does not drop fresh rounds by capacity.
    """
    wait_s = max(period_s * cfg.handoff_max_wait, cfg.handoff_min_wait_s)
    catch_up_s = max(wait_s, cfg.handoff_catch_up_s)
    capacity = max(cfg.handoff_depth, min(math.ceil(catch_up_s / period_s) + 1, 10_000))
    if cfg.handoff_depth == 1:
        capacity = 1  # pure newest-wins, as configured
    return HandoffLimits(int(wait_s * 1e9), int(catch_up_s * 1e9), capacity)
