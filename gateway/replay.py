"""The daemon's pipeline run over a capture, without threads, skipping nothing.

The bytes go through exactly the reader's code (:meth:`gateway.reader.Reader.feed`:
decoder, range converter, period estimate, reboot epochs) and every round through the
same :class:`~gateway.pipeline.Pipeline`, so a record made by ``run --record`` replays
to the poses ``run`` published (up to rounds the live solver skipped or cut short at a
deadline, which the replay solves in full).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from gateway.config import GatewayConfig
from gateway.messages import Delivery
from gateway.pipeline import Pipeline
from gateway.reader import Reader, RoundItem
from gateway.result import RoundResult


@dataclass
class ReplayStats:
    """What a replay did."""

    bytes: int = 0
    rounds: int = 0
    converged: int = 0
    wall_s: float = 0.0
    decoder: dict[str, int] = field(default_factory=dict)
    #: ranging rounds the range conversion refused (e.g. an anchor count unlike the body's)
    range_errors: int = 0


class _Direct:
    """Takes the reader's hand-off puts and processes each round at once."""

    def __init__(self, fn: Callable[[RoundItem], None]) -> None:
        self._fn = fn
        self.skipped = 0
        self.capacity = 1  # the reader sizes it when the period is known; unused here

    def put(self, item: RoundItem, t_ns: int | None = None) -> bool:
        self._fn(item)
        return False


def replay(cfg: GatewayConfig, chunks: Iterable[bytes],
           on_round: Callable[[RoundResult, Delivery], None], *, realtime: bool = False,
           use_deadline: bool = False, pipeline: Pipeline | None = None,
           speed: float = 1.0) -> ReplayStats:
    """Decode and solve a byte stream, calling ``on_round`` with each round's result.

    Args:
        cfg: configuration (body, solver, predictor...).
        chunks: the capture's bytes (e.g. :func:`gateway.recorder.read_capture`).
        on_round: receives each result and its delivery figures (latency: the round's
            processing time; nothing skipped), e.g. to encode with
            :class:`gateway.messages.PoseEncoder`.
        realtime: pace the rounds by their hub time (``speed`` × real time).
        use_deadline: apply the daemon's deadline too (default: solve every round in full).
    """
    pipe = pipeline or Pipeline(cfg)
    stats = ReplayStats()
    t0_wall = time.perf_counter()
    pace: list[float] = []  # [wall start, hub time start]

    def handle(item: RoundItem) -> None:
        if realtime:
            t = item.ranges.hub_time_s
            if not pace:
                pace.extend((time.perf_counter(), t))
            target = pace[0] + (t - pace[1]) / speed
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        start = time.perf_counter()
        deadline = None
        if use_deadline:
            deadline = start + pipe.deadline_budget_s(item.period_s)
        out = pipe.process(item.ranges, epoch=item.epoch, deadline=deadline,
                           received_unix_s=time.time())
        stats.rounds += 1
        stats.converged += int(out.solution.converged)
        on_round(out, Delivery(skipped=0, latency_us=(time.perf_counter() - start) * 1e6))

    reader = Reader(cfg, _Direct(handle), None, threading.Event())
    for chunk in chunks:
        stats.bytes += len(chunk)
        now = time.perf_counter_ns()
        reader.feed(chunk, now, time.time())
    stats.decoder = reader.driver.counters()
    stats.range_errors = reader.range_errors
    stats.wall_s = time.perf_counter() - t0_wall
    return stats
