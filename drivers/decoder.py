"""Streaming decoder of the hub byte stream: framing, validation, counters, seq tracking.

:class:`StreamDecoder` is fed chunks of any size (one byte or megabytes, as they come
off the serial port) and returns the complete, valid frames they finish, each wrapped
in a :class:`DecodedFrame` with the number of frames lost on the link before it and
whether it announces a hub reboot. A valid frame whose seq was already accepted (the
newest one, or one of the :data:`SEQ_WINDOW` before it) is a repeat: counted in
``duplicates``, never returned again, no gap. A frame up to that far behind the newest
whose seq had not been seen arrives ``late``: returned once. Everything that is not a
valid frame is counted by reason (see :data:`COUNTER_KEYS`) and, by default, logged
(rate-limited); with ``strict=True`` the first error is raised instead (pyubx2's
``quitonerror`` idea).

Framing works on whole blocks: ``bytes.split`` finds every 0x00 delimiter of a chunk
at C speed, and only the bytes of the one unfinished frame are kept between calls. A
run of non-zero bytes longer than :data:`drivers.protocol.MAX_ENCODED` cannot be a
frame; it is dropped as it arrives (never buffered whole) and the decoder
resynchronises at the next 0x00. Memory is therefore bounded by
``MAX_ENCODED`` plus the chunk the caller passes in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers import cobs
from drivers.errors import FrameError, OversizeError
from drivers.protocol import MAX_ENCODED, Frame, Hello, HubStatus, RangingRound, parse

_log = logging.getLogger(__name__)

#: Keys of :meth:`StreamDecoder.counters`, in a stable order.
COUNTER_KEYS: tuple[str, ...] = (
    "bytes",  # bytes fed in
    "frames",  # valid frames returned (ranging_round + hub_status + hello)
    "ranging_round",
    "hub_status",
    "hello",
    "unknown_type",  # valid frames of a type this version does not know: skipped
    "cobs_error",
    "crc_error",
    "bad_length",
    "bad_version",
    "bad_field",
    "oversize",  # runs of junk longer than MAX_ENCODED, each counted once
    "seq_gaps",  # frames lost on the link, from seq gaps (16-bit wrap)
    "hub_reboots",  # HELLO frames whose seq did not follow
    "duplicates",  # valid frames whose seq was already accepted: dropped, no gap
    "late",  # frames behind a newer one, not seen before (in seq_gaps already): returned
)

#: Modulus of the 16-bit frame sequence number.
SEQ_MOD = 1 << 16

#: A frame whose seq is this many or fewer behind the newest accepted seq is a repeat or
#: a late arrival (a bridge re-sending its buffer), not a jump forward by ~65,000 frames.
SEQ_WINDOW = 32
_SEEN_MASK = (1 << (SEQ_WINDOW + 1)) - 1

#: Called with the error and the wire bytes of the dropped frame (without delimiter).
ErrorHandler = Callable[[FrameError, bytes], None]


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One valid frame off the wire.

    Attributes:
        frame: the parsed frame (never an :class:`~drivers.protocol.UnknownFrame`).
        lost_before: frames lost on the link between the previous accepted frame and
            this one, from the 16-bit seq (0 for the first frame and after a reboot).
        reboot: this is a HELLO whose seq does not follow the newest accepted frame and
            that does not repeat the last HELLO byte for byte: the hub restarted, seq
            and hub_time start afresh.
        raw: the wire bytes of this frame, COBS-encoded, including the 0x00 delimiter.
        late: the frame arrived after a newer one (within :data:`SEQ_WINDOW` seqs) and
            had not been seen: returned once, out of seq order; it was counted in
            ``seq_gaps`` when the newer one came, and ``lost_before`` is 0.
    """

    frame: Frame
    lost_before: int
    reboot: bool
    raw: bytes
    late: bool = False


class RateLimitedLog:
    """Logs recurring errors: each at DEBUG, and at most one WARNING per interval per
    reason (frame errors here; the gateway's reader uses it for refused rounds).

    A noisy link can produce thousands of errors a second; the warning says how many
    of that reason were suppressed since the last one, so nothing is hidden.
    """

    def __init__(self, logger: logging.Logger, interval_s: float) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, reason: str, message: str) -> None:
        """Log ``message``, one of the errors counted under ``reason``."""
        self._logger.debug("%s", message)
        now = time.monotonic()
        last = self._last.get(reason)
        if last is not None and now - last < self._interval_s:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return
        self._last[reason] = now
        more = self._suppressed.pop(reason, 0)
        suffix = f" ({more} more {reason} since the last report)" if more else ""
        self._logger.warning("%s%s", message, suffix)


class StreamDecoder:
    """Incremental decoder of ``COBS(payload || crc32) 0x00`` frames.

    Args:
        strict: raise the first :class:`~drivers.errors.FrameError` instead of counting
            and logging it. The error is counted first; the frames decoded before it in
            the same chunk and the bytes after it are kept: ``feed(b"")`` afterwards
            returns those frames and carries on where the error stopped, and
            :meth:`drain` returns just those frames.
        on_error: called with every error and the dropped frame's bytes, before the
            logging / raising (e.g. to save bad frames for a bug report).
        logger: where errors are logged (DEBUG each, WARNING rate-limited).
        log_interval_s: at most one WARNING per reason per this many seconds.
    """

    def __init__(
        self,
        *,
        strict: bool = False,
        on_error: ErrorHandler | None = None,
        logger: logging.Logger | None = None,
        log_interval_s: float = 5.0,
    ) -> None:
        self.strict = strict
        self._on_error = on_error
        self._log = RateLimitedLog(logger or _log, log_interval_s)
        self._counts = dict.fromkeys(COUNTER_KEYS, 0)
        self._buf = bytearray()  # the unfinished frame: at most MAX_ENCODED bytes
        self._discarding = False  # inside an oversize run or a resync: drop to next 0x00
        self._last_seq: int | None = None  # seq of the newest accepted frame
        self._seen = 0  # bit k: seq (newest - k) was accepted, k = 0..SEQ_WINDOW
        self._last_hello = b""  # wire bytes of the last accepted HELLO: tells a repeat
        # strict mode: the rest of the chunk after the frame that raised
        self._carry: tuple[list[tuple[list[bytes], int]], bytes] | None = None
        self._carry_frames: list[DecodedFrame] = []

    # --- public ----------------------------------------------------------------------
    def feed(self, chunk: bytes | bytearray | memoryview) -> list[DecodedFrame]:
        """Consume ``chunk`` and return the valid frames it completes, in wire order.

        Raises:
            FrameError: only with ``strict=True``, for the first invalid frame.
        """
        self._counts["bytes"] += len(chunk)
        out = self._carry_frames
        self._carry_frames = []
        if self._carry is not None:
            # strict mode: finish what followed the error before the new bytes
            runs, tail = self._carry
            self._carry = None
            if chunk:
                parts = (tail + bytes(chunk)).split(b"\x00")
                tail = parts.pop()
                runs.append((parts, 0))
        elif chunk:
            parts = bytes(chunk).split(b"\x00")
            tail = parts.pop()  # bytes after the last delimiter: an unfinished frame
            runs = [(parts, 0)]
        else:
            return out
        self._run(runs, tail, out)
        return out

    def _run(self, runs: list[tuple[list[bytes], int]], tail: bytes,
             out: list[DecodedFrame]) -> None:
        """Complete every ``parts[start:]`` of ``runs`` (each ended by a 0x00), buffer ``tail``."""
        for r, (parts, start) in enumerate(runs):
            for k in range(start, len(parts)):
                try:
                    self._frame_end(parts[k], out)
                except FrameError:
                    # strict: keep what is decoded and what follows, by reference (no
                    # copy, so resuming after each of many errors stays linear)
                    self._carry_frames = out
                    self._carry = ([(parts, k + 1), *runs[r + 1 :]], tail)
                    raise
        try:
            self._extend(tail)
        except FrameError:
            self._carry_frames = out  # an oversize tail: it is dropped, the frames are not
            raise

    def drain(self) -> list[DecodedFrame]:
        """After a strict error: the frames decoded before it, without decoding further.

        The bytes after the error stay queued for the next :meth:`feed`.
        """
        out, self._carry_frames = self._carry_frames, []
        return out

    def counters(self) -> dict[str, int]:
        """A copy of the counters, keys as in :data:`COUNTER_KEYS`."""
        return dict(self._counts)

    def resync(self) -> None:
        """Drop the unfinished frame and ignore bytes up to the next 0x00, uncounted.

        Call it after (re)opening a port, where the first bytes are usually the tail of
        a frame sent before the port was opened; they then cost no error count.
        """
        self._buf.clear()
        self._discarding = True

    def reset_seq(self) -> None:
        """Forget the last seq, so the next frame counts no gap (e.g. after a reconnect)."""
        self._last_seq = None
        self._seen = 0
        self._last_hello = b""

    @property
    def buffered(self) -> int:
        """Bytes of the unfinished frame currently held (≤ MAX_ENCODED)."""
        return len(self._buf)

    # --- internals -------------------------------------------------------------------
    def _extend(self, tail: bytes) -> None:
        """Append bytes of the unfinished frame; drop them once they are too long."""
        if self._discarding or not tail:
            return
        n = len(self._buf) + len(tail)
        if n > MAX_ENCODED:
            self._buf.clear()
            self._discarding = True  # the rest of the run goes up to the next 0x00
            self._oversize(n)
            return
        self._buf += tail

    def _oversize(self, n: int) -> None:
        self._error(
            OversizeError(
                f"run of more than {MAX_ENCODED} non-zero bytes (at least {n}): "
                "junk, dropped up to the next 0x00"
            ),
            b"",
        )

    def _frame_end(self, part: bytes, out: list[DecodedFrame]) -> None:
        """A 0x00 arrived: ``part`` are the bytes between it and the previous one."""
        if self._discarding:
            self._discarding = False
            self._buf.clear()
            return
        if self._buf:
            n = len(self._buf) + len(part)
            enc = bytes(self._buf) + part if n <= MAX_ENCODED else b""
            self._buf.clear()
        else:
            n = len(part)
            enc = part
        if n > MAX_ENCODED:
            # a junk run that ends at this 0x00; counted once, never buffered beyond the limit
            self._oversize(n)
            return
        if not enc:
            return  # keep-alive / flush: not a frame
        try:
            frame = parse(cobs.decode(enc))
        except FrameError as err:
            self._error(err, enc)
            return
        counts = self._counts
        seq = frame.seq
        last = self._last_seq
        ahead = 1 if last is None else (seq - last) % SEQ_MOD
        is_hello = isinstance(frame, Hello)
        late = False
        bit = 0
        if ahead > SEQ_MOD - 1 - SEQ_WINDOW or ahead == 0:
            # the newest seq again or a few behind it: hubs and USB bridges can repeat a
            # frame or re-send a few. Counting that as a gap would claim ~65,000 lost
            # frames; returning a repeat would make the solver solve a round twice. A
            # HELLO is a repeat only if byte-identical to the last accepted HELLO; any
            # other HELLO that does not follow is a reboot (below).
            bit = 1 << ((SEQ_MOD - ahead) % SEQ_MOD)
            if is_hello:
                repeat = enc == self._last_hello and bool(self._seen & bit)
            else:
                repeat = bool(self._seen & bit)
                late = not repeat
            if repeat:
                counts["duplicates"] += 1
                _log.debug("frame seq %d after seq %s: a repeat, dropped", seq, last)
                return
        if late:
            # behind a newer frame and not seen before (counted in seq_gaps when the newer
            # one came): returned once, out of order, without moving the newest seq
            self._seen |= bit
            counts["late"] += 1
            lost = 0
        elif is_hello and ahead != 1:
            # the hub restarted: seq starts afresh, nothing was lost
            self._last_seq = seq
            self._seen = 1
            lost = 0
        else:
            self._last_seq = seq
            self._seen = (self._seen << ahead | 1) & _SEEN_MASK if ahead <= SEQ_WINDOW else 1
            lost = ahead - 1
        reboot = False
        if isinstance(frame, RangingRound):
            counts["ranging_round"] += 1
        elif isinstance(frame, HubStatus):
            counts["hub_status"] += 1
        elif isinstance(frame, Hello):
            counts["hello"] += 1
            self._last_hello = enc
            if ahead != 1:
                reboot = True
                counts["hub_reboots"] += 1
        else:
            # a newer hub's frame type: its seq still counts, the frame is skipped
            counts["unknown_type"] += 1
            counts["seq_gaps"] += lost
            return
        counts["frames"] += 1
        counts["seq_gaps"] += lost
        out.append(DecodedFrame(frame, lost, reboot, enc + b"\x00", late))

    def _error(self, err: FrameError, enc: bytes) -> None:
        self._counts[err.reason] += 1
        if self._on_error is not None:
            self._on_error(err, enc)
        if self.strict:
            raise err
        self._log(err.reason, f"dropped frame ({err.reason}): {err}")


def decode_all(data: bytes, *, strict: bool = False) -> tuple[list[DecodedFrame], dict[str, int]]:
    """Decode a complete capture in one go; returns the frames and the final counters.

    Raises:
        FrameError: only with ``strict=True``.
    """
    dec = StreamDecoder(strict=strict)
    frames = dec.feed(data)
    return frames, dec.counters()
