"""Shared pytest fixtures: every test must leave no threads or file descriptors behind."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator

import pytest


def _open_fds() -> set[int]:
    try:
        return {int(fd) for fd in os.listdir("/proc/self/fd")}
    except OSError:
        return set()


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail a test that leaves Python threads or open file descriptors (ptys, sockets) behind."""
    threads_before = set(threading.enumerate())
    fds_before = _open_fds()
    yield
    deadline = time.monotonic() + 2.0
    while True:
        extra = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        leaked_fds = _open_fds() - fds_before
        if not extra and not leaked_fds:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.05)
    # Descriptors are listed with their targets so the leak is easy to find.
    described = []
    for fd in sorted(leaked_fds):
        try:
            described.append(f"{fd}->{os.readlink(f'/proc/self/fd/{fd}')}")
        except OSError:
            continue  # closed while we looked: not a leak
    if extra or described:
        pytest.fail(
            f"test left behind threads {[t.name for t in extra]} and descriptors {described}",
            pytrace=False,
        )
