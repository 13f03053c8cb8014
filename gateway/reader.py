"""The reader stage: serial bytes → decoded frames → ranges → rounds for the solver loop.

:class:`Reader` runs in its own thread (``uwb-reader``). It only reads the serial port,
records the raw bytes (before decoding, so a record holds everything received), decodes,
converts to pseudo-ranges, estimates the update period and puts each round, as a
:class:`RoundItem`, into the hand-off. It never waits for the solver. ``replay`` drives
the same :meth:`Reader.feed` with a capture's bytes, so both paths decode alike.

Decoding and range conversion are one compiled call per chunk
(:class:`drivers.compiled.CompiledDriver`, the Python ``StreamDecoder`` and
``RangeConverter`` in compiled kernels, same counters); the daemon compiles it at
start-up with the solver (:func:`drivers.compiled.warm_up`). On a first start the
reader begins with the interpreted driver (:class:`drivers.interpreted.
InterpretedDriver`) and the daemon hands it a compiled one once that is ready
(:meth:`Reader.hand_over`).
"""

from __future__ import annotations

import logging
import statistics
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from drivers.compiled import CompiledDriver
from drivers.decoder import RateLimitedLog
from drivers.errors import DriverError, PortSettingsError, TransportError
from drivers.interpreted import Driver, InterpretedDriver
from drivers.kernels.layout import EV_REBOOT, EV_ROUND, EV_TYPE, NOT_CONVERTED, REFUSED
from drivers.protocol import FrameType, Hello, HubStatus
from drivers.ranges import RangeConfig, RoundRanges
from drivers.transport import Transport
from gateway.config import GatewayConfig
from gateway.handoff import handoff_limits
from gateway.recorder import Recorder
from gateway.threadname import name_native_thread

_log = logging.getLogger(__name__)

#: Back-off between attempts to open an absent device, seconds.
REOPEN_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)
#: Seconds between two warnings about rounds the range conversion refuses.
RANGE_WARN_PERIOD_S = 10.0


@dataclass(frozen=True)
class RoundItem:
    """A converted round on its way from the reader to the solver loop.

    Attributes:
        ranges: the driver's pseudo-ranges.
        received_ns: ``time.perf_counter_ns()`` when the read that completed the frame
            returned (the start of the latency measurement).
        received_unix_s: Unix time at receipt, seconds.
        epoch: increments at every hub reboot the reader saw (survives skipped rounds).
        period_s: the update period measured by the reader so far (None until known).
    """

    ranges: RoundRanges
    received_ns: int
    received_unix_s: float
    epoch: int = 0
    period_s: float | None = None


class RoundSink(Protocol):
    """Where the reader puts its rounds: the daemon's hand-off, or replay's direct call."""

    capacity: int

    def put(self, item: RoundItem, t_ns: int | None = None) -> bool:
        """Offer a round received at ``t_ns``; True when an older one was dropped."""
        ...


#: Opens the serial transport: ``factory(port, baudrate, on_state=callback)``, the
#: signature of :func:`drivers.transport.open_transport`.
TransportFactory = Callable[..., Transport]


class PeriodEstimator:
    """Update period of the rounds, seconds: the median of recent hub-time steps.

    Steps that are not positive or longer than ``max_step_s`` (gaps, reboots) are ignored;
    a median is robust to the odd lost round doubling one step.
    """

    def __init__(self, window: int = 64, max_step_s: float = 1.0) -> None:
        self._steps: deque[float] = deque(maxlen=window)
        self._last: float | None = None
        self._max = max_step_s
        self._value: float | None = None

    def update(self, t_s: float) -> float | None:
        """Note a round at hub time ``t_s``; returns the current estimate."""
        if self._last is not None:
            dt = t_s - self._last
            if 0.0 < dt <= self._max:
                self._steps.append(dt)
                if len(self._steps) >= 3:
                    self._value = statistics.median(self._steps)
        self._last = t_s
        return self._value

    @property
    def period_s(self) -> float | None:
        """Current estimate, or None until three steps were seen."""
        return self._value


class Reader:
    """The serial side: transport, recorder, decoder, range converter, period estimate.

    Runs in its own thread; everything it shares with the loop is either the hand-off or
    plain counters read without locking (a slightly stale counter in a status message is
    harmless).

    Args:
        cfg: the configuration (serial port, body, hand-off sizing).
        handoff: receives every converted round.
        recorder: gets every received chunk before decoding (None: no record).
        stop: set to end the thread.
        transport_factory: replaces :func:`drivers.transport.open_transport`.
        interpreted: start with the interpreted driver (a first start, before the
            compiled one is ready; see :meth:`hand_over`).
    """

    def __init__(self, cfg: GatewayConfig, handoff: RoundSink,
                 recorder: Recorder | None, stop: threading.Event,
                 transport_factory: TransportFactory | None = None, *,
                 interpreted: bool = False) -> None:
        self.cfg = cfg
        self.handoff = handoff
        self.recorder = recorder
        self.stop = stop
        # a conflicting round (a second frame with a solved seq) is not converted: one
        # of the two is not the hub's, and that seq was solved already (counted in the
        # decoder's seq_conflicts)
        self._ranges = RangeConfig.from_body(cfg.body)
        self.driver: Driver = (InterpretedDriver if interpreted else CompiledDriver)(
            self._ranges, skip_conflicts=True)
        self._next_driver: CompiledDriver | None = None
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
        self._transport: Transport | None = None
        self.thread = threading.Thread(target=self._run, name="uwb-reader", daemon=True)

    def _on_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self.state_changes += 1
            if state == "connected":
                # A partial frame from before the outage would only be junk.
                self.driver.resync()

    def _open(self) -> Transport | None:
        factory = self._factory
        if factory is None:
            from drivers.transport import open_transport

            factory = open_transport
        attempt = 0
        while not self.stop.is_set():
            try:
                t = factory(self.cfg.serial.port, self.cfg.serial.baudrate,
                            on_state=self._on_state)
                self._on_state(getattr(t, "state", "connected"))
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
            self._read_until_stopped(self._transport)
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

    def _read_until_stopped(self, transport: Transport) -> None:
        timeout = self.cfg.serial.read_timeout_s
        while not self.stop.is_set():
            try:
                chunk = transport.read(timeout)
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
                    self.driver.resync()

    def hand_over(self) -> CompiledDriver:
        """Have a compiled driver take the stream over from the interpreted one before
        the next chunk (in the reader's thread, so no chunk is decoded by both or by
        neither; :meth:`CompiledDriver.continue_from`). Returns that driver.

        Raises:
            RuntimeError: the reader's driver is not the interpreted one.
        """
        if not isinstance(self.driver, InterpretedDriver):
            raise RuntimeError("the reader already runs the compiled driver")
        nxt = CompiledDriver(self._ranges, skip_conflicts=True)
        self._next_driver = nxt
        return nxt

    def _take_next_driver(self, nxt: CompiledDriver) -> None:
        old = self.driver
        assert isinstance(old, InterpretedDriver)
        nxt.continue_from(old)
        self.driver = nxt
        self._next_driver = None
        _log.info("the reader runs the compiled driver from byte %d on",
                  nxt.counters()["bytes"])

    def feed(self, chunk: bytes, received_ns: int, received_unix_s: float) -> int:
        """Record, decode and convert one chunk; rounds go to the hand-off. Returns the
        number of rounds handed off."""
        handed = 0
        nxt = self._next_driver
        if nxt is not None:
            self._take_next_driver(nxt)
        if self.recorder is not None:
            self.recorder.write(chunk)
        res = self.driver.feed(chunk)
        for k, ev in enumerate(res.frames.tolist()):
            ftype = ev[EV_TYPE]
            if ftype == FrameType.RANGING_ROUND:
                row = ev[EV_ROUND]
                if row == NOT_CONVERTED:
                    continue  # a conflict (see __init__)
                if row == REFUSED:
                    exc = res.range_error(k)
                    self.range_errors += 1
                    self.last_error = str(exc)
                    self._range_log("refused rounds", f"{exc}; the round is dropped")
                    continue
                self._hand_off(res.round_ranges(k), received_ns, received_unix_s)
                handed += 1
            else:
                if ev[EV_REBOOT]:
                    self.epoch += 1
                if ftype == FrameType.HUB_STATUS:
                    self.hub_status = res.hub_status(k)
                    self.hub_status_unix_s = received_unix_s
                elif ftype == FrameType.HELLO:
                    self.hello = res.hello(k)
        return handed

    def _hand_off(self, rr: RoundRanges, received_ns: int, received_unix_s: float) -> None:
        self.rounds += 1
        self.last_round_unix_s = received_unix_s
        period = self.period.update(rr.hub_time_s)
        if period is not None and period != self._limits_period:
            # The loop sets the wait per round (it knows whether it keeps up); the
            # capacity must be right before the put.
            self._limits_period = period
            self.handoff.capacity = handoff_limits(self.cfg, period).capacity
        self.handoff.put(RoundItem(rr, received_ns, received_unix_s, self.epoch, period),
                         received_ns)
