"""The gateway daemon: serial reader → decoder → ranges → hand-off → solver loop → Zenoh.

Threads and why:

* the **reader** thread (:mod:`gateway.reader`) only reads the serial port, records the
  raw bytes, decodes, converts to ranges and puts each round into the hand-off
  (:mod:`gateway.handoff`). It never waits for the solver.
* the **real-time loop** (the thread calling :meth:`Daemon.run`, normally the main
  thread) takes the next round and has :class:`gateway.loop.RoundLoop` solve it
  (:mod:`gateway.pipeline`) under a deadline and publish it (:mod:`gateway.messages`,
  :mod:`gateway.zenoh_io`); between rounds it publishes the status about once a second
  and pets the systemd watchdog: if this loop stalls, systemd notices.
* Zenoh's own threads run the ``info`` queryable callback, which only returns text
  prepared by the loop.

Start in order (notifier, Zenoh, recorder, reader), stop in reverse; SIGTERM/SIGINT set
the stop event and the daemon is down within the read timeout plus Zenoh's close.
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
import threading
import time
from types import FrameType
from typing import TYPE_CHECKING, Any

from gateway import __version__
from gateway.config import GatewayConfig
from gateway.errors import RecordError
from gateway.first_start import (
    BackgroundCompile,
    compiled_ready,
    is_full_set,
    mark_compiled,
    warm_up,
)
from gateway.handoff import NewestWins
from gateway.loop import RoundLoop
from gateway.messages import dumps
from gateway.pipeline import Pipeline
from gateway.reader import Reader, RoundItem, TransportFactory
from gateway.recorder import Recorder
from gateway.sd_notify import Notifier, StartupExtension
from gateway.stats import CpuMeter, RateMeter
from gateway.zenoh_io import GatewayZenoh

if TYPE_CHECKING:  # the foxglove extra is optional: imported only by --foxglove
    from foxglove.websocket import WebSocketServer

    from gateway.foxglove_out import FoxgloveOut

_log = logging.getLogger(__name__)


#: Bits on the wire per byte: the hub's serial framing is 8N1 (start, 8 data, stop).
BITS_PER_BYTE = 10
#: Share of the serial line's capacity above which the daemon warns: the hub then has
#: no room left for retries or bursts, and its frames queue up or are lost.
LINE_USE_WARN = 0.9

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
        foxglove: ``(host, port)`` of a Foxglove WebSocket server to serve the rounds and
            the status on (``run --foxglove``; needs the foxglove extra); None: none.
    """

    def __init__(self, cfg: GatewayConfig, *, notifier: Notifier | None = None,
                 transport_factory: TransportFactory | None = None,
                 pipeline: Pipeline | None = None,
                 foxglove: tuple[str, int] | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.stop_event = threading.Event()
        self.handoff: NewestWins[RoundItem] = NewestWins()
        self.pipeline = pipeline or Pipeline(cfg)
        self.loop = RoundLoop(cfg, self.pipeline, self.handoff)
        self.handoff.capacity = self.loop.limits.capacity
        self.handoff.max_wait_ns = self.loop.limits.catch_up_ns
        self._transport_factory = transport_factory
        self.recorder: Recorder | None = None
        self.reader: Reader | None = None
        self.zenoh: GatewayZenoh | None = None
        self._foxglove_addr = foxglove
        # the first start's interim path (docs/daemon.md, "First start"): the compiled
        # pipeline waiting for its background compile, the compile child, the thread that
        # then loads it from the cache, and what the status says of it
        self._given_pipeline = pipeline is not None
        self._compiled: Pipeline | None = None
        self._compile: BackgroundCompile | None = None
        self._loader: threading.Thread | None = None
        self._load_result: float | BaseException | None = None
        self.first_start: dict[str, Any] | None = None
        self.foxglove: FoxgloveOut | None = None
        self._foxglove_server: WebSocketServer | None = None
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
        lp = self.loop
        dec = r.driver.counters() if r else {}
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
            "ranges": r.driver.range_counters() if r else {},
            "range_errors": r.range_errors if r else 0,
            "feed_errors": r.feed_errors if r else 0,
            "rounds": {
                "received": r.rounds if r else 0,
                "solved": self.handoff.taken,
                "skipped": self.handoff.skipped,
                "published": lp.published,
                "not_converged": lp.not_converged,
                "deadline_misses": lp.deadline_misses,
                "keeping_up": lp.keeping_up,
                "loop_busy_us": round(lp.load.busy_s * 1e6, 1),
                "max_wait_s": self.handoff.max_wait_ns / 1e9
                if self.handoff.max_wait_ns is not None else None,
            },
            "skipped_rounds": self.handoff.skipped,
            "deadline_misses": lp.deadline_misses,
            "period_s": period,
            "deadline_s": self.pipeline.deadline_budget_s(period),
            "path": self.pipeline.stage,
            "first_start": None if self.first_start is None else dict(self.first_start),
            "predictor_resets": dict(self.pipeline.resets),
            "tracker": self.pipeline.tracker_status(),
            "model_fit": self.pipeline.model_fit.status(),
            "latency_us": lp.latency_us.summary(),
            "solve_us": lp.solve_us.summary(),
            "iterations": lp.iterations.summary(),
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
        fs = st.get("first_start")
        return (
            ("interim path while the solver compiles (first start); "
             if st.get("path") == "interim" else "")
            + (f"compiling failed ({fs['error']}); "
               if fs is not None and fs.get("state") == "failed" else "")
            + f"serial {st['serial']['state']}; rounds {rounds['published']} published, "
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
        if self.foxglove is not None:
            self.foxglove.log_status(text, round(st["time"] * 1e9))
        self.notifier.status(self.summary_line(st))

    # --- the loop -------------------------------------------------------------------------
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
        from solver.observability import body_geometry

        for finding in body_geometry(cfg.body).findings:  # errors refused by the config
            _log.warning("body %s: %s", cfg.body.name, finding.message)
        # The compiled path is loaded before anything is announced, so the first rounds
        # are not skipped behind the JIT. A first start (nothing in numba's cache yet)
        # serves the interim path at once while a child compiles it (docs/daemon.md,
        # "First start"); with [solver] interim = false it waits for the child, telling
        # systemd to extend its start timeout, and a stop signal ends the wait at once.
        if cfg.solver.interim and not self._given_pipeline and not compiled_ready():
            self._start_interim()
        if self._compile is None:
            warm_s = self._warm_up_compiled()
            if warm_s is None:
                return 0
            _log.info("solver %s ready in %.2f s", cfg.solver.name, warm_s)
        # Everything allocated so far (modules, compiled code, configuration) lives for the
        # whole run: keep it out of the collector's way so full collections stay short.
        gc.collect()
        gc.freeze()
        self.zenoh = GatewayZenoh(cfg, info=self.info_text)
        self.loop.publisher = self.zenoh
        try:
            if self._foxglove_addr is not None:
                self._start_foxglove(*self._foxglove_addr)
            if cfg.record.dir is not None:
                self.recorder = Recorder(cfg.record.dir, prefix=cfg.gateway_id,
                                         max_file_bytes=cfg.record.max_file_bytes,
                                         max_files=cfg.record.max_files)
            self.reader = Reader(cfg, self.handoff, self.recorder, self.stop_event,
                                 self._transport_factory,
                                 interpreted=self.pipeline.stage == "interim")
            self.reader.start()
            self.cpu.watch("reader", self.reader.thread.ident)
            self.cpu.watch("loop", threading.get_ident())
            self._publish_status()
            self.notifier.ready(self.summary_line(self._last_status or self.status()))
            _log.info("gateway %s running on %s", cfg.gateway_id, cfg.serial.port)
            rc = self._serve()
        finally:
            self.notifier.stopping()
            self._shutdown()
        return rc

    def _start_interim(self) -> None:
        """Serve with the interim path while a child compiles the compiled one (see
        :mod:`gateway.first_start`). A child that cannot be started leaves the compile to
        :meth:`_warm_up_compiled` (logged)."""
        try:
            self._compile = BackgroundCompile(self.cfg)
        except OSError as exc:
            _log.warning("cannot compile in the background (%s): compiling before serving",
                         exc)
            return
        _log.info("first start: the compiled path of solver %s is not in numba's cache; "
                  "serving with the interim path while a child process compiles it",
                  self.cfg.solver.name)
        self._compiled = self.pipeline
        self.pipeline = Pipeline(self.cfg, interim=True)
        self.loop.pipeline = self.pipeline
        self.first_start = {"state": "compiling", "interim_rounds": 0, "compile_s": None,
                            "load_s": None, "error": None}

    def _warm_up_compiled(self) -> float | None:
        """Compile or load the compiled path before serving; the seconds it took, or None
        when a stop came first. A cold cache is compiled by the child process of the
        interim path, waited for here (so a stop ends it at once: the compile is in the
        child), then loaded; a cache whose stamp says it is compiled is loaded here."""
        cfg = self.cfg
        _log.info("loading the solver %s (the first start compiles it: a minute or more)",
                  cfg.solver.name)
        status = "compiling the solver (first start; cached for the next ones)"
        warm_s = 0.0
        if not self._given_pipeline and not compiled_ready():
            with StartupExtension(self.notifier, status):
                # None: a stop ended the child; the stop event is set, handled below
                warm_s += self._compile_in_child() or 0.0
        try:
            self._starting = True
            if not self.stop_event.is_set():
                with StartupExtension(self.notifier, status):
                    warm_s += warm_up(self.pipeline)
        except _StopDuringStartup:
            pass  # the stop event is set: handled just below
        except Exception:
            # The interrupt can land inside numba's own error handling or cache saving,
            # which then fails with an error of its own ("no compiled object yet"): once
            # a stop was asked for, that is the stop, not a broken solver.
            if not self.stop_event.is_set():
                raise
        finally:
            self._starting = False
        if self.stop_event.is_set():
            _log.info("stopped before the solver was ready")
            self.notifier.close()
            return None
        if not self._given_pipeline and is_full_set(cfg):
            mark_compiled(warm_s)
        return warm_s

    def _compile_in_child(self) -> float | None:
        """Run the background compile and wait for it; its seconds, or None after a stop
        (the child is ended). A child that cannot start or fails leaves the compile to
        the warm-up in this process (logged), which then reports any real error."""
        try:
            child = BackgroundCompile(self.cfg)
        except OSError as exc:
            _log.warning("cannot compile in a child process (%s): compiling here", exc)
            return 0.0
        while child.poll() == "running":
            if self.stop_event.wait(0.2):
                child.stop()
                return None
        if child.poll() == "failed":
            _log.warning("compiling in a child process failed; compiling here. Its last "
                         "output:\n%s", child.error())
        return child.seconds or 0.0

    def _advance_first_start(self) -> None:
        """Between rounds on the interim path: once the child has compiled, load the
        compiled path from the cache in a thread; once loaded, swap it in (the pipeline
        here, the driver in the reader before its next chunk)."""
        c = self._compile
        fs = self.first_start
        assert c is not None and fs is not None
        fs["interim_rounds"] = self.loop.published
        state = c.poll()
        if state == "running":
            return
        if state == "failed":
            if fs["state"] != "failed":
                fs.update(state="failed", compile_s=round(c.seconds or 0.0, 2),
                          error=(c.error().splitlines() or ["no output"])[-1])
                _log.error("compiling the solver in the background failed; the interim "
                           "path goes on serving. The child's last output:\n%s", c.error())
            return
        if self._loader is None:
            fs.update(state="loading", compile_s=round(c.seconds or 0.0, 2))
            self._loader = threading.Thread(target=self._load_compiled, name="uwb-load",
                                            daemon=True)
            self._loader.start()
            return
        if self._loader.is_alive():
            return
        result = self._load_result
        if isinstance(result, BaseException):
            self._compile = None
            fs.update(state="failed", error=f"loading the compiled path: {result!r}")
            _log.error("loading the compiled path failed (%r); the interim path goes on "
                       "serving", result)
            return
        compiled = self._compiled
        assert compiled is not None and isinstance(result, float)
        for reason, n in self.pipeline.resets.items():
            compiled.resets[reason] += n
        self.pipeline = compiled
        self.loop.pipeline = compiled
        if self.reader is not None:
            self.reader.hand_over()
        self._compile = None
        self._compiled = None
        gc.freeze()  # the compiled path's objects live for the run, as at a normal start
        fs.update(state="done", load_s=round(result, 2))
        _log.info("the compiled path serves from round %d on (compiled in the background "
                  "in %.1f s, loaded in %.2f s)", self.loop.published + 1, c.seconds or 0.0,
                  result)

    def _load_compiled(self) -> None:
        """The loader thread: the compiled path from numba's cache (what the child put
        there), its seconds or the exception in :attr:`_load_result`."""
        try:
            assert self._compiled is not None
            self._load_result = warm_up(self._compiled)
        except BaseException as exc:  # reported by the loop, which keeps serving
            self._load_result = exc

    def _start_foxglove(self, host: str, port: int) -> None:
        """Serve the rounds and the status on a Foxglove WebSocket (docs/foxglove.md).

        Raises:
            gateway.errors.GatewayError: the server cannot bind.
        """
        from gateway import foxglove_out

        out = foxglove_out.FoxgloveOut(self.cfg.body, self.cfg.gateway_id)
        try:
            server = foxglove_out.start_live_server(out, host, port)
        except Exception:
            out.close()
            raise
        self._foxglove_server = server
        self.foxglove = out
        self.loop.sink = out
        _log.info("Foxglove WebSocket on ws://%s:%d", host, server.port)

    def _serve(self) -> int:
        """The main thread's loop: rounds, the reader's health, watchdog, status."""
        period = self.cfg.status_period_s
        wd = self.notifier.watchdog_interval_s
        wait = 0.1 if wd is None else max(0.001, min(0.1, wd / 4))
        next_status = time.monotonic() + period
        while not self.stop_event.is_set():
            item = self.handoff.get(wait)
            if item is not None:
                self.loop.run_one(item)
            if self._compile is not None:
                self._advance_first_start()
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

    def _shutdown(self) -> None:
        self.stop_event.set()
        self.handoff.close()
        if self._compile is not None:
            self._compile.stop()
        if self._loader is not None:
            self._loader.join(10.0)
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
        if self._foxglove_server is not None:
            self.loop.sink = None
            self._foxglove_server.stop()
        if self.foxglove is not None:
            self.foxglove.close()
        self.notifier.close()


def run_daemon(cfg: GatewayConfig, *, foxglove: tuple[str, int] | None = None) -> int:
    """Build, install signal handlers, run; errors that stop start-up are reported.

    Args:
        cfg: the configuration.
        foxglove: ``(host, port)`` of a Foxglove WebSocket to serve too (see Daemon).

    Returns:
        0 after a clean stop; 1 when start-up failed (message on stderr).
    """
    from gateway.errors import GatewayError

    try:
        daemon = Daemon(cfg, foxglove=foxglove)
    except Exception as exc:
        print(f"uwb-gateway: cannot build the pipeline: {exc}", file=sys.stderr)
        return 1
    daemon.install_signal_handlers()
    try:
        return daemon.run()
    except (GatewayError, RecordError) as exc:
        print(f"uwb-gateway: {exc}", file=sys.stderr)
        return 1
