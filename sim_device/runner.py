"""Pump a :class:`~sim_device.hub.SimulatedHub` into a link, paced or as fast as possible.

Real-time pacing follows the hub clock: bytes made at simulation time t leave at
``start + t`` on the monotonic wall clock (``start`` is when the run begins, after the
link is ready). A run that falls behind sends immediately and never skips frames.
Fault events drive the link: ``unplug`` → :meth:`Link.unplug`, ``replug`` →
:meth:`Link.replug`. The ground truth goes line by line (JSON) to ``truth``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

from sim_device.hub import SimulatedHub
from sim_device.links import Link

#: Longest single sleep while pacing, s (keeps stop requests responsive).
_SLEEP_SLICE_S = 0.05


@dataclass(frozen=True)
class RunStats:
    """What a run did: rounds and frames made, bytes written/dropped, simulated seconds."""

    rounds: int
    frames: int
    bytes_written: int
    bytes_dropped: int
    sim_time_s: float
    stopped: bool


def run(
    hub: SimulatedHub,
    link: Link,
    *,
    realtime: bool,
    duration_s: float | None = None,
    n_rounds: int | None = None,
    truth: IO[str] | None = None,
    say: Callable[[str], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> RunStats:
    """Run ``hub`` into ``link`` until ``duration_s`` of simulation time, ``n_rounds``
    rounds, or ``should_stop()``; whichever comes first (neither limit: until stopped).

    ``say`` receives the stdout protocol lines for events (``event: unplug`` ...).
    """
    start = time.monotonic()
    t_s = 0.0
    stopped = False
    rounds = 0

    def emit_line(obj: dict[str, Any]) -> None:
        if truth is not None:
            truth.write(json.dumps(obj, separators=(",", ":")) + "\n")

    for em in hub.emissions():
        if should_stop():
            stopped = True
            break
        if duration_s is not None and em.t_s > duration_s:
            break
        t_s = em.t_s
        if realtime:
            while True:
                wait = start + em.t_s - time.monotonic()
                if wait <= 0 or should_stop():
                    break
                time.sleep(min(wait, _SLEEP_SLICE_S))
            if should_stop():
                stopped = True
                break
        if em.event is not None:
            emit_line(em.event)
            kind = em.event["event"]
            if kind == "unplug":
                link.unplug()
            elif kind == "replug":
                link.replug()
            if say is not None:
                say(f"event: {kind}")
                if kind == "replug":
                    say(link.description)
        if em.wire:
            link.write(em.wire)
        if em.truth is not None:
            emit_line(em.truth.to_dict())
            rounds += 1
            if n_rounds is not None and rounds >= n_rounds:
                break
    for chunk in hub.flush():
        link.write(chunk)
    return RunStats(rounds=rounds, frames=hub.frames_sent, bytes_written=link.bytes_written,
                    bytes_dropped=link.bytes_dropped, sim_time_s=t_s, stopped=stopped)
