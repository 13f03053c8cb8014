"""The gateway daemon: serial reader → decoder → ranges → hand-off → solver loop → Zenoh.

Threads and why:

* the **reader** thread only reads the serial port, records the raw bytes (before
  decoding, so the record holds everything received), decodes, converts to ranges and
  puts each round into the newest-wins hand-off. It never waits for the solver.
* the **real-time loop** (the thread calling :meth:`Daemon.run`, normally the main
  thread) takes the newest round, solves it with the predictor's warm start under the
  iteration cap and a deadline derived from the measured period, publishes, keeps the
  statistics, publishes status about once a second and pets the systemd watchdog: if
  this loop stalls, systemd notices.
* Zenoh's own threads run the ``info`` queryable callback, which only returns text
  prepared by the loop.

Start in order (notifier, Zenoh, recorder, reader), stop in reverse; SIGTERM/SIGINT set
the stop event and the daemon is down within the read timeout plus Zenoh's close.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

from drivers.decoder import RateLimitedLog, StreamDecoder
from drivers.errors import DriverError, PortSettingsError, RangeError, TransportError
from drivers.protocol import Hello, HubStatus, RangingRound
from drivers.ranges import RangeConfig, RangeConverter
from gateway import __version__
from gateway.config import GatewayConfig
from gateway.errors import RecordError
from gateway.handoff import HandoffLimits, LoadTracker, NewestWins
from gateway.pipeline import PeriodEstimator, Pipeline, RoundItem
from gateway.recorder import Recorder
from gateway.sd_notify import Notifier, StartupExtension
from gateway.stats import CpuMeter, RateMeter, SlidingWindow
from gateway.threadname import name_native_thread
from gateway.zenoh_io import GatewayZenoh, dumps

_log = logging.getLogger(__name__)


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


#: Bits on the wire per byte: the hub's serial framing is 8N1 (start, 8 data, stop).
BITS_PER_BYTE = 10
#: Share of the serial line's capacity above which the daemon warns: the hub then has
#: no room left for retries or bursts, and its frames queue up or are lost.
LINE_USE_WARN = 0.9

#: Back-off between attempts to open an absent device, seconds.
REOPEN_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)
#: Seconds between two warnings about rounds the range conversion refuses.
RANGE_WARN_PERIOD_S = 10.0


class Reader:
    """The serial side: transport, recorder, decoder, range converter, period estimate.

    Runs in its own thread; everything it shares with the loop is either the hand-off or
    plain counters read without locking (a slightly stale counter in a status message is
    harmless).
    """

    def __init__(self, cfg: GatewayConfig, handoff: NewestWins[RoundItem],
                 recorder: Recorder | None, stop: threading.Event,
                 transport_factory: Callable[..., Any] | None = None) -> None:
        self.cfg = cfg
        self.handoff = handoff
        self.recorder = recorder
        self.stop = stop
        self.decoder = StreamDecoder()
        self.converter = RangeConverter(RangeConfig.from_body(cfg.body))
        self.period = PeriodEstimator(max_step_s=max(cfg.predictor.reset_gap_s, 0.05))
        self._limits_period: float | None = None  # the period the hand-off limits are for
        self.epoch = 0
        self.state = "starting"
        self.state_changes = 0
        self.last_error: str | None = None
        self.range_errors = 0
        # every round of a hub whose anchor count does not fit the body is refused:
        # that must show in the log, but not as a line per round
        self._range_log = RateLimitedLog(_log, RANGE_WARN_PERIOD_S)
        self.feed_errors = 0
        self.hub_status: HubStatus | None = None
        self.hub_status_unix_s: float | None = None
        self.hello: Hello | None = None
        self.rounds = 0
        self.last_round_unix_s: float | None = None
        self._factory = transport_factory
        self._transport: Any = None
        self.thread = threading.Thread(target=self._run, name="uwb-reader", daemon=True)

    def _on_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self.state_changes += 1
            if state == "connected":
                # A partial frame from before the outage would only be junk.
                self.decoder.resync()

    def _open(self) -> Any:
        factory = self._factory
        if factory is None:
            from drivers.transport import open_transport

            factory = open_transport
        attempt = 0
        while not self.stop.is_set():
            try:
                t = factory(self.cfg.serial.port, self.cfg.serial.baudrate,
                            on_state=self._on_state)
                state = getattr(t, "state", "connected")
                self._on_state(state)
                return t
            except PortSettingsError as exc:
                # no retry can help: end the reader, so the daemon exits and says why
                self.last_error = str(exc)
                self.state = "failed"
                _log.error("serial port %s: %s", self.cfg.serial.port, exc)
                return None
            except (TransportError, OSError) as exc:
                self.last_error = str(exc)
                self._on_state("absent")
                delay = REOPEN_BACKOFF_S[min(attempt, len(REOPEN_BACKOFF_S) - 1)]
                attempt += 1
                self.stop.wait(delay)
        return None

    def start(self) -> None:
        """Start the reader thread."""
        self.thread.start()

    def wake(self) -> None:
        """Close the transport so a read blocked in it returns now (call after setting
        the stop event): shutdown does not wait for the read timeout."""
        t = self._transport
        if t is not None:
            try:
                t.close()
            except Exception as exc:  # shutdown must go on
                _log.warning("closing the serial port: %s", exc)

    def _run(self) -> None:
        name_native_thread("uwb-reader")
        try:
            self._transport = self._open()
            if self._transport is None:
                return
            timeout = self.cfg.serial.read_timeout_s
            while not self.stop.is_set():
                try:
                    chunk = self._transport.read(timeout)
                except (DriverError, OSError) as exc:
                    if self.stop.is_set():
                        break  # closed by :meth:`wake` at shutdown
                    # The transport reconnects by itself; a raise here means a hard error.
                    self.last_error = str(exc)
                    self._on_state("absent")
                    self.stop.wait(0.2)
                    continue
                if chunk:
                    try:
                        self.feed(chunk, time.perf_counter_ns(), time.time())
                    except Exception:
                        # A bug triggered by some bytes must cost only those bytes.
                        self.feed_errors += 1
                        _log.exception("processing %d received bytes failed", len(chunk))
                        self.decoder.resync()
        except Exception:
            _log.exception("serial reader crashed")
            self.last_error = "reader crashed: " + repr(sys.exc_info()[1])
            self.state = "failed"
        finally:
            if self._transport is not None:
                try:
                    self._transport.close()
                except Exception as exc:  # shutdown must go on
                    _log.warning("closing the serial port: %s", exc)
            if self.state != "failed":  # a crash stays visible in the status
                self.state = "closed"

    def feed(self, chunk: bytes, received_ns: int, received_unix_s: float) -> int:
        """Record, decode and convert one chunk; rounds go to the hand-off. Returns the
        number of rounds handed off."""
        handed = 0
        if self.recorder is not None:
            self.recorder.write(chunk)
        for d in self.decoder.feed(chunk):
            frame = d.frame
            if isinstance(frame, RangingRound):
                try:
                    rr = self.converter.feed(d)
                except RangeError as exc:
                    self.range_errors += 1
                    self.last_error = str(exc)
                    self._range_log("refused rounds", f"{exc}; the round is dropped")
                    continue
                if rr is None:
                    continue
                self.rounds += 1
                self.last_round_unix_s = received_unix_s
                period = self.period.update(rr.hub_time_s)
                if period is not None and period != self._limits_period:
                    # The loop sets the wait per round (it knows whether it keeps up);
                    # the capacity must be right before the put.
                    self._limits_period = period
                    self.handoff.capacity = handoff_limits(self.cfg, period).capacity
                self.handoff.put(RoundItem(rr, received_ns, received_unix_s, self.epoch, period),
                                 received_ns)
                handed += 1
            else:
                if d.reboot:
                    self.epoch += 1
                self.converter.feed(d)
                if isinstance(frame, HubStatus):
                    self.hub_status = frame
                    self.hub_status_unix_s = received_unix_s
                elif isinstance(frame, Hello):
                    self.hello = frame
        return handed


class _StopDuringStartup(BaseException):
    """Raised by the signal handler while the solver loads or compiles, so a stop does
    not wait for a compilation that can take minutes. A BaseException, as
    KeyboardInterrupt is: the compiler must not take it for a compile error."""


class Daemon:
    """The whole gateway for one hub.

    Args:
        cfg: validated configuration.
        notifier: systemd notifier (from the environment by default).
        transport_factory: replaces ``drivers.transport.open_transport`` (same signature).
        pipeline: pre-built pipeline (built from ``cfg`` by default).
    """

    def __init__(self, cfg: GatewayConfig, *, notifier: Notifier | None = None,
                 transport_factory: Callable[..., Any] | None = None,
                 pipeline: Pipeline | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.stop_event = threading.Event()
        self._limits_period = cfg.solver.initial_period_s
        self._limits = handoff_limits(cfg, self._limits_period)
        self.handoff: NewestWins[RoundItem] = NewestWins(self._limits.capacity,
                                                         self._limits.catch_up_ns)
        self.load = LoadTracker()
        self.pipeline = pipeline or Pipeline(cfg)
        self._transport_factory = transport_factory
        self.recorder: Recorder | None = None
        self.reader: Reader | None = None
        self.zenoh: GatewayZenoh | None = None
        n = cfg.stats_window
        self.latency_us = SlidingWindow(n)
        self.solve_us = SlidingWindow(n)
        self.iterations = SlidingWindow(n)
        self.published = 0
        self.not_converged = 0
        self.deadline_misses = 0
        self.invalid_agents = 0
        self.started_unix_s = time.time()
        self._started = time.monotonic()
        self._byte_rate = RateMeter()
        self.cpu = CpuMeter()
        self._line_warned = False
        self._info_text = dumps({"version": __version__, "gateway": cfg.gateway_id,
                                 "config": cfg.to_dict(), "status": None})
        # The info reply is this text with the latest status in place of the null: built by
        # concatenation once a second instead of re-encoding the configuration each time.
        assert self._info_text.endswith('"status":null}')
        self._info_prefix = self._info_text[: -len("null}")]
        self._last_status: dict[str, Any] | None = None
        self._last_seq: int | None = None
        # True while run() loads the solver: a stop signal then interrupts it
        self._starting = False

    # --- status ---------------------------------------------------------------------------
    def info_text(self) -> str:
        """The ``info`` reply (prepared by the loop; called from Zenoh's thread)."""
        return self._info_text

    def status(self) -> dict[str, Any]:
        """The status message as plain data (see docs/zenoh-api.md)."""
        r = self.reader
        dec = r.decoder.counters() if r else {}
        frames = {k: dec.get(k, 0) for k in ("ranging_round", "hub_status", "hello",
                                              "unknown_type")}
        errors = {k: dec.get(k, 0) for k in ("cobs_error", "crc_error", "bad_length",
                                              "bad_version", "bad_field", "oversize")}
        hub: dict[str, Any] | None = None
        if r is not None and r.hub_status is not None:
            hs = r.hub_status
            hub = {
                "n_anchors": hs.n_anchors,
                "anchor_ok": hs.anchor_ok,
                "anchors_healthy": [i for i in range(hs.n_anchors) if hs.anchor_ok >> i & 1],
                "blinks_lost": hs.blinks_lost,
                "temperature_c": hs.temperature_c,
                "age_s": None if r.hub_status_unix_s is None
                else round(time.time() - r.hub_status_unix_s, 3),
            }
        hello = None
        if r is not None and r.hello is not None:
            hello = {"hub_serial": r.hello.hub_serial,
                     "firmware_version": r.hello.firmware_version,
                     "n_anchors": r.hello.n_anchors}
        period = r.period.period_s if r else None
        line_use = self._line_use(dec.get("bytes", 0))
        return {
            "gateway": self.cfg.gateway_id,
            "version": __version__,
            "time": time.time(),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "serial": {
                "port": self.cfg.serial.port,
                "state": r.state if r else "starting",
                "state_changes": r.state_changes if r else 0,
                "last_error": r.last_error if r else None,
                "bytes": dec.get("bytes", 0),
                "bytes_per_s": None if self._byte_rate.rate is None
                else round(self._byte_rate.rate, 1),
                "line_use": None if line_use is None else round(line_use, 4),
            },
            "frames": frames,
            "decoder_errors": errors,
            "decoder": dec,
            "seq_gaps": dec.get("seq_gaps", 0),
            "hub_reboots": dec.get("hub_reboots", 0),
            "ranges": r.converter.counters() if r else {},
            "range_errors": r.range_errors if r else 0,
            "feed_errors": r.feed_errors if r else 0,
            "rounds": {
                "received": r.rounds if r else 0,
                "solved": self.handoff.taken,
                "skipped": self.handoff.skipped,
                "published": self.published,
                "not_converged": self.not_converged,
                "deadline_misses": self.deadline_misses,
                "keeping_up": self.keeping_up,
                "loop_busy_us": round(self.load.busy_s * 1e6, 1),
                "max_wait_s": self.handoff.max_wait_ns / 1e9
                if self.handoff.max_wait_ns is not None else None,
            },
            "skipped_rounds": self.handoff.skipped,
            "deadline_misses": self.deadline_misses,
            "period_s": period,
            "deadline_s": self.pipeline.deadline_budget_s(period),
            "predictor_resets": dict(self.pipeline.resets),
            "latency_us": self.latency_us.summary(),
            "solve_us": self.solve_us.summary(),
            "iterations": self.iterations.summary(),
            "hub": hub,
            "hello": hello,
            "record": self.recorder.stats() if self.recorder else None,
            "zenoh": {"publish_errors": self.zenoh.publish_errors if self.zenoh else 0,
                      "queries": self.zenoh.queries if self.zenoh else 0},
            "notify_errors": self.notifier.errors,
            "cpu": self.cpu.last,
        }

    def _line_use(self, total_bytes: int) -> float | None:
        """Share of the serial line's capacity the received bytes use (None until known);
        warns once each time it rises above LINE_USE_WARN."""
        rate = self._byte_rate.update(total_bytes, time.monotonic())
        if rate is None:
            return None
        use = rate * BITS_PER_BYTE / self.cfg.serial.baudrate
        if use > LINE_USE_WARN and not self._line_warned:
            self._line_warned = True
            _log.warning("the serial link carries %.0f %% of %d baud (%.0f bytes/s): frames "
                         "will queue up or be lost; raise the hub's and [serial] baudrate "
                         "or lower the round rate", 100 * use, self.cfg.serial.baudrate, rate)
        elif use < 0.8 * LINE_USE_WARN:
            self._line_warned = False
        return use

    @staticmethod
    def summary_line(st: dict[str, Any]) -> str:
        """One-line health summary for systemd's STATUS=."""
        lat = st["latency_us"]
        p99 = lat.get("p99")
        rounds = st["rounds"]
        return (
            f"serial {st['serial']['state']}; rounds {rounds['published']} published, "
            f"{rounds['skipped']} skipped, {rounds['deadline_misses']} late; "
            f"latency p99 {'-' if p99 is None else f'{p99:.0f} us'}; "
            f"frame errors {sum(st['decoder_errors'].values())}, gaps {st['seq_gaps']}"
            + (f"; serial link {100 * use:.0f} % full"
               if (use := st["serial"].get("line_use")) is not None and use > LINE_USE_WARN
               else "")
        )

    def _publish_status(self) -> None:
        r = self.reader
        received = r.rounds if r else 0
        self.cpu.update({"process": received, "reader": received, "loop": self.handoff.taken},
                        time.monotonic())
        st = self.status()
        self._last_status = st
        text = dumps(st)
        self._info_text = self._info_prefix + text + "}"
        if self.zenoh is not None:
            self.zenoh.publish_status(text)
        self.notifier.status(self.summary_line(st))

    # --- the loop -------------------------------------------------------------------------
    def _handle(self, item: RoundItem) -> None:
        budget = self.pipeline.deadline_budget_s(item.period_s)
        received = item.received_ns / 1e9
        now = time.perf_counter()
        wait_us = (now - received) * 1e6
        # The deadline counts from receipt, so time spent waiting is part of the budget;
        # but a solve always gets at least the minimum budget.
        deadline = max(received + budget, now + self.cfg.solver.deadline_min_s)
        out = self.pipeline.process(item.ranges, epoch=item.epoch, deadline=deadline,
                                    received_unix_s=item.received_unix_s)
        res = out.result
        pose = out.pose
        if res.status == "deadline":
            self.deadline_misses += 1
        if not res.converged:
            self.not_converged += 1
        self.invalid_agents += sum(1 for a in pose["agents"] if not a["valid"])
        pose["skipped"] = self.handoff.skipped
        pose["wait_us"] = round(wait_us, 1)
        latency_us = (time.perf_counter_ns() - item.received_ns) / 1e3
        pose["latency_us"] = round(latency_us, 1)
        text = dumps(pose)
        zn = self.zenoh
        if zn is not None:
            agents = {a["name"]: dumps(Pipeline.agent_message(pose, a)) for a in pose["agents"]
                      if zn.agent_wanted(a["name"])} if zn.any_agent_wanted else {}
            zn.publish_pose(text, agents)
        self.published += 1
        self.latency_us.add((time.perf_counter_ns() - item.received_ns) / 1e3)
        self.solve_us.add(out.solve_s * 1e6)
        self.iterations.add(float(res.iterations))

    def request_stop(self) -> None:
        """Ask the daemon to stop (thread- and signal-safe)."""
        self.stop_event.set()
        self.handoff.close()

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT stop the daemon cleanly (main thread only)."""
        def handler(signum: int, frame: FrameType | None) -> None:
            # Only the event: the handler runs in the main thread, possibly while that
            # thread holds the hand-off's lock, so taking it here could deadlock. The loop
            # sees the event within one hand-off wait (<= 0.1 s).
            self.stop_event.set()
            if self._starting:
                raise _StopDuringStartup

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def run(self) -> int:
        """Run until stopped; returns the exit status (0 on a clean stop).

        Raises:
            gateway.errors.ZenohError: the Zenoh session cannot be opened.
            gateway.errors.RecordError: the record directory is unusable.
        """
        cfg = self.cfg
        # Shorter GIL slices: the reader must get the interpreter quickly when bytes arrive.
        sys.setswitchinterval(0.0005)
        # Compile / load the solver before anything is announced, so the first rounds
        # are not skipped behind the JIT. The first start compiles (no cache yet), which
        # can take longer than systemd's start timeout on a small box: keep extending it.
        # A stop signal meanwhile ends the start-up at once (see install_signal_handlers).
        _log.info("loading the solver %s (the first start compiles it: a minute or more)",
                  cfg.solver.name)
        try:
            self._starting = True
            if not self.stop_event.is_set():
                with StartupExtension(self.notifier, "compiling the solver (first start; "
                                                     "cached for the next ones)"):
                    warm_s = self.pipeline.warm_up()
        except _StopDuringStartup:
            pass  # the stop event is set: handled just below
        finally:
            self._starting = False
        if self.stop_event.is_set():
            _log.info("stopped before the solver was ready")
            self.notifier.close()
            return 0
        _log.info("solver %s ready in %.2f s", cfg.solver.name, warm_s)
        # Everything allocated so far (modules, compiled code, configuration) lives for the
        # whole run: keep it out of the collector's way so full collections stay short.
        gc.collect()
        gc.freeze()
        self.zenoh = GatewayZenoh(cfg, info=self.info_text)
        try:
            if cfg.record.dir is not None:
                self.recorder = Recorder(cfg.record.dir, prefix=cfg.gateway_id,
                                         max_file_bytes=cfg.record.max_file_bytes,
                                         max_files=cfg.record.max_files)
            self.reader = Reader(cfg, self.handoff, self.recorder, self.stop_event,
                                 self._transport_factory)
            self.reader.start()
            self.cpu.watch("reader", self.reader.thread.ident)
            self.cpu.watch("loop", threading.get_ident())
            self._publish_status()
            self.notifier.ready(self.summary_line(self._last_status or self.status()))
            _log.info("gateway %s running on %s", cfg.gateway_id, cfg.serial.port)
            rc = self._loop()
        finally:
            self.notifier.stopping()
            self._shutdown()
        return rc

    def _loop(self) -> int:
        period = self.cfg.status_period_s
        wd = self.notifier.watchdog_interval_s
        wait = 0.1 if wd is None else max(0.001, min(0.1, wd / 4))
        next_status = time.monotonic() + period
        while not self.stop_event.is_set():
            item = self.handoff.get(wait)
            if item is not None:
                t0 = time.perf_counter()
                try:
                    self._handle(item)
                except Exception:
                    # Bad data costs only itself: log it, count it, keep the loop alive.
                    _log.exception("round %s failed", item.ranges.seq)
                    self.not_converged += 1
                self._track_load(item.period_s, time.perf_counter() - t0)
            now = time.monotonic()
            if self.reader is not None and not self.reader.thread.is_alive() \
                    and not self.stop_event.is_set():
                # Without its reader the daemon is useless: fail, so systemd restarts it
                # (and stop petting the watchdog).
                _log.error("the serial reader stopped: %s", self.reader.last_error)
                return 1
            self.notifier.watchdog(now)
            if now >= next_status:
                next_status = max(next_status + period, now + period / 2)
                self._publish_status()
        return 0

    @property
    def keeping_up(self) -> bool:
        """Whether the loop keeps up with the rounds (see gateway.handoff.LoadTracker)."""
        return self.load.up

    def _track_load(self, period_s: float | None, busy_s: float) -> None:
        """Choose the hand-off's wait from whether the loop keeps up with the rounds."""
        if period_s is not None and period_s != self._limits_period:
            self._limits_period = period_s
            self._limits = handoff_limits(self.cfg, period_s)
        was_up = self.load.up
        up = self.load.add(busy_s, self._limits_period)
        if up != was_up:
            _log.info("the loop %s (%.0f us per round of %.0f us)",
                      "keeps up again" if up else "is behind the rounds",
                      self.load.busy_s * 1e6, self._limits_period * 1e6)
        lim = self._limits
        self.handoff.max_wait_ns = lim.catch_up_ns if up else lim.wait_ns

    def _shutdown(self) -> None:
        self.stop_event.set()
        self.handoff.close()
        if self.reader is not None and self.reader.thread.is_alive():
            self.reader.wake()
            self.reader.thread.join(2.0)
        if self.recorder is not None:
            self.recorder.close()
        if self.zenoh is not None:
            try:
                self._publish_status()
            except Exception as exc:
                _log.warning("final status: %s", exc)
            self.zenoh.close()
        self.notifier.close()


def run_daemon(cfg: GatewayConfig) -> int:
    """Build, install signal handlers, run; errors that stop start-up are reported.

    Returns:
        0 after a clean stop; 1 when start-up failed (message on stderr).
    """
    from gateway.errors import GatewayError

    try:
        daemon = Daemon(cfg)
    except Exception as exc:
        print(f"uwb-gateway: cannot build the pipeline: {exc}", file=sys.stderr)
        return 1
    daemon.install_signal_handlers()
    try:
        return daemon.run()
    except (GatewayError, RecordError) as exc:
        print(f"uwb-gateway: {exc}", file=sys.stderr)
        return 1
