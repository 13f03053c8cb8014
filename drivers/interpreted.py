"""The driver's interpreted path: :class:`~drivers.compiled.CompiledDriver`'s interface on
the Python :class:`~drivers.decoder.StreamDecoder` and :class:`~drivers.ranges.RangeConverter`.

Why it exists: the compiled driver needs numba's compiler the first time it runs on a
machine (about 15 s of CPU). While that compiles in the background the daemon serves
with this one (``docs/daemon.md``, "First start"), which needs no compiler, then hands
the stream over to a compiled driver (:meth:`CompiledDriver.continue_from
<drivers.compiled.CompiledDriver.continue_from>`) between two chunks.

A feed returns the same table of frames (``EV_*`` columns of
:mod:`drivers.kernels.layout`) and answers the same questions as
:class:`~drivers.compiled.FeedResult`, so the reader drives both alike; the objects
behind it are the Python classes' own (each round is the ``RoundRanges`` that
``RangeConverter.convert`` returned). It is also the reader's contract written out: a
compiled driver and this one give the same frames for the same bytes
(``tests/test_drivers_compiled.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from drivers.decoder import StreamDecoder
from drivers.errors import RangeError
from drivers.kernels import layout as L
from drivers.protocol import Hello, HubStatus, RangingRound
from drivers.ranges import (
    ClockEstimate,
    ClockTrackerConfig,
    RangeConfig,
    RangeConverter,
    RoundRanges,
)

_T = TypeVar("_T")


class Feed(Protocol):
    """What one driver ``feed`` returns (``FeedResult`` or :class:`InterpretedFeed`)."""

    @property
    def frames(self) -> NDArray[np.int64]:
        """(n_frames, EV_COLS) int64, one row per valid frame (``EV_*`` columns)."""
        ...

    def round_ranges(self, k: int) -> RoundRanges:
        """Frame row ``k``, a converted round, as ``RoundRanges``."""
        ...

    def hub_status(self, k: int) -> HubStatus:
        """Frame row ``k``, a HUB_STATUS."""
        ...

    def hello(self, k: int) -> Hello:
        """Frame row ``k``, a HELLO."""
        ...

    def range_error(self, k: int) -> RangeError:
        """The error of frame row ``k``, a round the configuration refused."""
        ...


class Driver(Protocol):
    """Bytes in, frames and ranges out: what the reader needs of a driver."""

    def feed(self, chunk: bytes | bytearray | memoryview) -> Feed:
        """Consume ``chunk``; the valid frames it completes (nothing raised)."""
        ...

    def counters(self) -> dict[str, int]:
        """The decoder's counters (``drivers.decoder.COUNTER_KEYS``)."""
        ...

    def range_counters(self) -> dict[str, int]:
        """The converter's counters (``drivers.ranges.RANGE_COUNTER_KEYS``)."""
        ...

    def resync(self) -> None:
        """Drop the unfinished frame (after the port was reopened)."""
        ...


@dataclass(frozen=True, slots=True)
class InterpretedFeed:
    """What one :meth:`InterpretedDriver.feed` returned.

    Attributes:
        frames: (n_frames, EV_COLS) int64 as :attr:`FeedResult.frames
            <drivers.compiled.FeedResult.frames>`; a converted round's ``EV_ROUND`` is its
            row index (≥ 0).
        items: per frame, its object: ``RoundRanges`` (converted round), ``RangeError``
            (refused round), ``HubStatus``, ``Hello``, or None (a conflict not converted).
    """

    frames: NDArray[np.int64]
    items: tuple[RoundRanges | RangeError | HubStatus | Hello | None, ...]

    def _item(self, k: int, kind: type[_T], what: str) -> _T:
        item = self.items[k]
        if not isinstance(item, kind):
            raise ValueError(f"frame {k} of this feed is not {what}")
        return item

    def round_ranges(self, k: int) -> RoundRanges:
        """Frame row ``k`` (a converted round) as ``RangeConverter.convert`` returned it.

        Raises:
            ValueError: frame ``k`` is not a converted round.
        """
        return self._item(k, RoundRanges, "a converted round")

    def hub_status(self, k: int) -> HubStatus:
        """Frame row ``k`` (a HUB_STATUS).

        Raises:
            ValueError: frame ``k`` is not a HUB_STATUS.
        """
        return self._item(k, HubStatus, "a HUB_STATUS")

    def hello(self, k: int) -> Hello:
        """Frame row ``k`` (a HELLO).

        Raises:
            ValueError: frame ``k`` is not a HELLO.
        """
        return self._item(k, Hello, "a HELLO")

    def range_error(self, k: int) -> RangeError:
        """The error of frame row ``k``, a round the configuration refused.

        Raises:
            ValueError: frame ``k`` is not a refused round.
        """
        return self._item(k, RangeError, "a refused round")


class InterpretedDriver:
    """Stream decoder and range converter in Python, with the compiled driver's interface.

    Args:
        config: anchors' and agents' delays and clock groups.
        tracker: tuning of the per-group rate trackers.
        max_abs_range_m: a pseudo-range of larger magnitude is NaN, ``implausible``.
        skip_conflicts: True: a round returned as a seq conflict is not converted (what
            the gateway's reader does); it is still in ``frames``.
        logger: where dropped frames are logged.
        log_interval_s: at most one WARNING per reason per this many seconds.
    """

    def __init__(self, config: RangeConfig, *, tracker: ClockTrackerConfig | None = None,
                 max_abs_range_m: float = 100.0, skip_conflicts: bool = False,
                 logger: logging.Logger | None = None, log_interval_s: float = 5.0) -> None:
        self.config = config
        self.tracker = tracker or ClockTrackerConfig()
        self.max_abs_range_m = max_abs_range_m
        self.skip_conflicts = skip_conflicts
        self.decoder = StreamDecoder(logger=logger, log_interval_s=log_interval_s)
        self.converter = RangeConverter(config, tracker=self.tracker,
                                        max_abs_range_m=max_abs_range_m)

    def feed(self, chunk: bytes | bytearray | memoryview) -> InterpretedFeed:
        """Consume ``chunk``: its valid frames, rounds converted (nothing raised: a
        corrupt frame costs that frame only, counted and logged by the decoder)."""
        decoded = self.decoder.feed(chunk)
        ev = np.zeros((len(decoded), L.EV_COLS), np.int64)
        items: list[RoundRanges | RangeError | HubStatus | Hello | None] = []
        conv = self.converter
        for k, d in enumerate(decoded):
            f = d.frame
            row = ev[k]
            row[L.EV_TYPE] = int(f.type)
            row[L.EV_SEQ] = f.seq
            row[L.EV_HUB] = f.hub_time
            row[L.EV_LOST] = d.lost_before
            row[L.EV_REBOOT] = d.reboot
            row[L.EV_LATE] = d.late
            row[L.EV_CONFLICT] = d.conflict
            row[L.EV_ROUND] = L.NOT_CONVERTED
            item: RoundRanges | RangeError | HubStatus | Hello | None = None
            if isinstance(f, RangingRound):
                if not (d.conflict and self.skip_conflicts):
                    try:
                        item = conv.convert(f, d.reboot, late=d.late)
                        row[L.EV_ROUND] = k
                    except RangeError as exc:
                        item = exc
                        row[L.EV_ROUND] = L.REFUSED
                        row[L.EV_F0] = f.n_anchors
            elif isinstance(f, HubStatus):
                conv.feed(d)
                item = f
                row[L.EV_F0: L.EV_F0 + 4] = (f.n_anchors, f.anchor_ok, f.blinks_lost,
                                             f.temperature)
            elif isinstance(f, Hello):
                conv.feed(d)
                item = f
                row[L.EV_F0: L.EV_F0 + 3] = (f.hub_serial, f.firmware_version, f.n_anchors)
            items.append(item)
        return InterpretedFeed(ev, tuple(items))

    def counters(self) -> dict[str, int]:
        """The decoder's counters (``StreamDecoder.counters``)."""
        return self.decoder.counters()

    def range_counters(self) -> dict[str, int]:
        """The converter's counters (``RangeConverter.counters``)."""
        return self.converter.counters()

    def clock(self, group: str) -> ClockEstimate:
        """Current rate estimate of one clock group.

        Raises:
            KeyError: no such group in the configuration.
        """
        return self.converter.clock(group)

    @property
    def clocks(self) -> Mapping[str, ClockEstimate]:
        """Every group's current estimate."""
        return {g: self.clock(g) for g in self.config.groups}

    @property
    def hub_time_s(self) -> float | None:
        """Continuous hub time of the latest frame, seconds (None before the first)."""
        return self.converter.hub_time_s

    def resync(self) -> None:
        """As ``StreamDecoder.resync``."""
        self.decoder.resync()

    def reset_seq(self) -> None:
        """As ``StreamDecoder.reset_seq``."""
        self.decoder.reset_seq()

    @property
    def pending(self) -> int:
        """Valid frames with a far-off seq held until a later frame confirms them."""
        return self.decoder.pending

    @property
    def buffered(self) -> int:
        """Bytes of the unfinished frame currently held."""
        return self.decoder.buffered
