"""The bounded hand-off between the serial reader and the solver loop: newest wins.

The reader must never block on the solver, and a solver that falls behind should work on
the freshest data rather than a backlog. So the hand-off holds one item: ``put`` replaces
a pending item (counting it as skipped) and never blocks; ``get`` waits for an item.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class NewestWins(Generic[T]):
    """A one-slot mailbox; ``skipped`` counts items replaced before they were taken."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._item: T | None = None
        self._has = False
        self._closed = False
        self.put_count = 0
        self.taken = 0
        self.skipped = 0

    def put(self, item: T) -> bool:
        """Offer an item; returns True when it replaced one not yet taken. Never blocks
        beyond the lock's few instructions."""
        with self._cond:
            replaced = self._has
            if replaced:
                self.skipped += 1
            self._item = item
            self._has = True
            self.put_count += 1
            self._cond.notify()
        return replaced

    def get(self, timeout_s: float | None = None) -> T | None:
        """The newest item, or None after ``timeout_s`` seconds (or once closed and empty)."""
        with self._cond:
            if not self._has and not self._closed:
                self._cond.wait(timeout_s)
            if not self._has:
                return None
            item = self._item
            self._item = None
            self._has = False
            self.taken += 1
            return item

    def close(self) -> None:
        """Wake any waiting ``get``; later gets return what is pending, then None at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def pending(self) -> bool:
        """True when an item is waiting."""
        with self._cond:
            return self._has
