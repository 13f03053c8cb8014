"""Pump a :class:`~sim_device.hub.SimulatedHub` into a link, paced or as fast as possible.

Real-time pacing follows the hub clock: bytes made at simulation time t leave at
``start + t`` on the monotonic wall clock (``start`` is when the run begins, after the
link is ready). A run that falls behind sends immediately and never skips frames.
With ``baudrate`` the hub's UART is modelled too: a frame occupies the line for
10 bits per byte (8N1), frames queue behind each other, and each is written when its
last byte would have left the hub, so a reader sees it no earlier than real hardware
would deliver it. A full body at 100 Hz (≈ 90 kB/s) nearly fills 921600 baud; when
the backlog passes :data:`BACKLOG_WARN_S` a warning is printed (once).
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
#: UART backlog (s) beyond which the run warns that the data rate exceeds the baud rate.
BACKLOG_WARN_S = 0.5


@dataclass(frozen=True)
class RunStats:
    """What a run did: rounds and frames made, bytes written/dropped, simulated seconds."""

    rounds: int
    frames: int
    bytes_written: int
    bytes_dropped: int
    sim_time_s: float
    stopped: bool
    max_backlog_s: float = 0.0


def uart_schedule(t_s: float, n_bytes: int, line_free_s: float,
                  byte_s: float) -> tuple[float, float]:
    """When a frame made at ``t_s`` has left a UART that is busy until ``line_free_s``.

    Args:
        t_s: simulation time the frame is ready (s).
        n_bytes: its length on the wire (bytes).
        line_free_s: simulation time the UART finishes what it was sending (s).
        byte_s: time per byte on the line (s), 10 / baudrate for 8N1.

    Returns:
        (time its last byte leaves = the new ``line_free_s``, how long it queued) in s.
    """
    begin = max(t_s, line_free_s)
    return begin + n_bytes * byte_s, begin - t_s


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
    baudrate: int | None = None,
    warn: Callable[[str], None] | None = None,
) -> RunStats:
    """Run ``hub`` into ``link`` until ``duration_s`` of simulation time, ``n_rounds``
    rounds, or ``should_stop()``; whichever comes first (neither limit: until stopped).

    ``say`` receives the stdout protocol lines for events (``event: unplug`` ...);
    ``baudrate`` (real time only) models the hub's UART, see the module docstring;
    ``warn`` receives a diagnostic when the UART backlog grows too long.
    """
    start = time.monotonic()
    t_s = 0.0
    stopped = False
    rounds = 0
    byte_s = 10.0 / baudrate if (realtime and baudrate) else 0.0
    line_free = 0.0  # simulation time at which the UART has sent everything so far
    max_backlog = 0.0
    warned = False

    def emit_line(obj: dict[str, Any]) -> None:
        if truth is not None:
            truth.write(json.dumps(obj, separators=(",", ":")) + "\n")

    if n_rounds is not None and n_rounds <= 0:
        return RunStats(rounds=0, frames=0, bytes_written=link.bytes_written,
                        bytes_dropped=link.bytes_dropped, sim_time_s=0.0, stopped=False)
    for em in hub.emissions():
        if should_stop():
            stopped = True
            break
        if duration_s is not None and em.t_s > duration_s:
            break
        t_s = em.t_s
        due = em.t_s
        if byte_s and em.wire:
            due, backlog = uart_schedule(em.t_s, len(em.wire), line_free, byte_s)
            line_free = due
            max_backlog = max(max_backlog, backlog)
            if backlog > BACKLOG_WARN_S and not warned and warn is not None:
                warned = True
                warn(f"the hub's data rate exceeds {baudrate} baud: frames queue "
                     f"{backlog:.2f} s behind (lower --rate, raise --baudrate)")
        if realtime:
            while True:
                wait = start + due - time.monotonic()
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
                    bytes_dropped=link.bytes_dropped, sim_time_s=t_s, stopped=stopped,
                    max_backlog_s=max_backlog)
