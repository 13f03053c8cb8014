"""The real-time loop's work on one round: deadline, solve, publish, statistics.

:class:`RoundLoop` is what the daemon's main thread does with each round it takes from
the hand-off: give the solve a deadline counted from the frame's receipt, run the
pipeline, encode and publish the result, and keep the counters and sliding windows the
status reports. It also decides how long a queued round may wait, from whether it keeps
up with the rounds (:class:`gateway.handoff.LoadTracker`).
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

from gateway.config import GatewayConfig
from gateway.handoff import LoadTracker, NewestWins, handoff_limits
from gateway.messages import Delivery, PoseEncoder
from gateway.pipeline import Pipeline
from gateway.reader import RoundItem
from gateway.result import RoundResult
from gateway.stats import SlidingWindow

_log = logging.getLogger(__name__)


class PosePublisher(Protocol):
    """Where poses go (:class:`gateway.zenoh_io.GatewayZenoh`)."""

    #: True while any per-agent key has a subscriber (the loop's cheap check).
    any_agent_wanted: bool

    def agent_wanted(self, name: str) -> bool:
        """True while some subscriber wants agent ``name``'s position messages."""
        ...

    def publish_pose(self, pose_json: str, agents_json: dict[str, str]) -> None:
        """Publish one round's pose and its per-agent messages."""
        ...


class RoundOutput(Protocol):
    """A second place rounds go, besides the publisher (:class:`gateway.foxglove_out.
    FoxgloveOut` for ``run --foxglove``)."""

    def log_round(self, result: RoundResult, pose_json: str | None, time_ns: int) -> None:
        """Take one round, its pose text (None: not encoded) and its receipt time, Unix
        ns."""
        ...


class RoundLoop:
    """Solves and publishes the rounds the hand-off gives, and counts what happened.

    Args:
        cfg: the configuration (deadline settings, statistics window, hand-off sizing).
        pipeline: solver, predictor and body order.
        handoff: the reader → loop hand-off (its wait is set here, per round).
        publisher: where poses go; None publishes nothing (counted all the same).

    ``sink``, None by default, is where else each round goes (set by ``run --foxglove``);
    while it is None the round costs one comparison more than without it.
    """

    def __init__(self, cfg: GatewayConfig, pipeline: Pipeline,
                 handoff: NewestWins[RoundItem], publisher: PosePublisher | None = None) -> None:
        self.cfg = cfg
        self.pipeline = pipeline
        self.handoff = handoff
        self.publisher = publisher
        self.sink: RoundOutput | None = None
        self.encoder = PoseEncoder(cfg.body, cfg.gateway_id)
        self.load = LoadTracker()
        self._limits_period = cfg.solver.initial_period_s
        self.limits = handoff_limits(cfg, self._limits_period)
        n = cfg.stats_window
        self.latency_us = SlidingWindow(n)
        self.solve_us = SlidingWindow(n)
        self.iterations = SlidingWindow(n)
        self.published = 0
        self.not_converged = 0
        self.deadline_misses = 0
        self.invalid_agents = 0

    def run_one(self, item: RoundItem) -> None:
        """Handle one round; a round whose handling raises costs only itself (logged,
        counted as not converged)."""
        t0 = time.perf_counter()
        try:
            self.handle(item)
        except Exception:
            # Bad data costs only itself: log it, count it, keep the loop alive.
            _log.exception("round %s failed", item.ranges.seq)
            self.not_converged += 1
        self.track_load(item.period_s, time.perf_counter() - t0)

    def handle(self, item: RoundItem) -> None:
        """Solve, publish and count one round."""
        budget = self.pipeline.deadline_budget_s(item.period_s)
        received = item.received_ns / 1e9
        now = time.perf_counter()
        wait_us = (now - received) * 1e6
        # The deadline counts from receipt, so time spent waiting is part of the budget;
        # but a solve always gets at least the minimum budget.
        deadline = max(received + budget, now + self.cfg.solver.deadline_min_s)
        out = self.pipeline.process(item.ranges, epoch=item.epoch, deadline=deadline,
                                    received_unix_s=item.received_unix_s)
        sol = out.solution
        if sol.status == "deadline":
            self.deadline_misses += 1
        if not sol.converged:
            self.not_converged += 1
        self.invalid_agents += out.n_invalid
        latency_us = (time.perf_counter_ns() - item.received_ns) / 1e3
        delivery = Delivery(skipped=self.handoff.skipped, latency_us=latency_us,
                            wait_us=wait_us)
        pub = self.publisher
        text = None
        if pub is not None:
            wanted = pub.agent_wanted if pub.any_agent_wanted else None
            text, agents = self.encoder.encode(out, delivery, wanted)
            pub.publish_pose(text, agents)
        sink = self.sink
        if sink is not None:
            sink.log_round(out, text, round(out.received_unix_s * 1e9))
        self.published += 1
        self.latency_us.add((time.perf_counter_ns() - item.received_ns) / 1e3)
        self.solve_us.add(out.solve_s * 1e6)
        self.iterations.add(float(sol.iterations))

    @property
    def keeping_up(self) -> bool:
        """Whether the loop keeps up with the rounds (see gateway.handoff.LoadTracker)."""
        return self.load.up

    def track_load(self, period_s: float | None, busy_s: float) -> None:
        """Choose the hand-off's wait from whether the loop keeps up with the rounds."""
        if period_s is not None and period_s != self._limits_period:
            self._limits_period = period_s
            self.limits = handoff_limits(self.cfg, period_s)
        was_up = self.load.up
        up = self.load.add(busy_s, self._limits_period)
        if up != was_up:
            _log.info("the loop %s (%.0f us per round of %.0f us)",
                      "keeps up again" if up else "is behind the rounds",
                      self.load.busy_s * 1e6, self._limits_period * 1e6)
        lim = self.limits
        self.handoff.max_wait_ns = lim.catch_up_ns if up else lim.wait_ns
