"""Streaming decoder of the hub byte stream: framing, validation, counters, seq tracking.

:class:`StreamDecoder` is fed chunks of any size (one byte or megabytes, as they come
off the serial port) and returns the complete, valid frames they finish, each wrapped
in a :class:`DecodedFrame` with the number of frames lost on the link before it and
whether it announces a hub reboot. A valid frame whose seq was already accepted (the
newest one, or one of the :data:`SEQ_WINDOW` before it) with the same bytes is a repeat:
counted in ``duplicates``, never returned again, no gap; with other bytes one of the two
is not the hub's (``seq_conflicts``): it is returned, flagged, so the hub's frame is
never the one dropped. A frame up to that far behind the newest whose seq had not been
seen arrives ``late``: returned once. A frame whose seq is far from the newest (more
than :data:`SEQ_WINDOW` + 1 ahead or :data:`SEQ_WINDOW` behind) is held until the next
frame confirms the jump (then the gap is counted once); a single frame the stream does
not confirm is dropped and counted in ``seq_outliers``, so one rogue valid-CRC frame
cannot claim 65,535 lost frames. Everything that is not a valid frame is counted by
reason (see :data:`COUNTER_KEYS`) and, by default, logged (rate-limited); with
``strict=True`` the first error is raised instead (pyubx2's ``quitonerror`` idea).

Framing works on whole blocks: ``bytes.split`` finds every 0x00 delimiter of a chunk
at C speed, and only the bytes of the one unfinished frame are kept between calls. A
run of non-zero bytes longer than :data:`drivers.protocol.MAX_ENCODED` cannot be a
frame; it is dropped as it arrives (never buffered whole) and the decoder
resynchronises at the next 0x00. Memory is therefore bounded by
``MAX_ENCODED`` plus the chunk the caller passes in (plus at most
:data:`MAX_CANDIDATES` held frames and the references to the window's frames).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers import cobs
from drivers.errors import FrameError, OversizeError
from drivers.protocol import (
    MAX_ENCODED,
    TICK_S,
    WRAP40,
    Frame,
    Hello,
    HubStatus,
    RangingRound,
    parse,
)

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
    "duplicates",  # valid frames repeating an accepted one byte for byte: dropped, no gap
    "late",  # frames behind a newer one, not seen before (in seq_gaps already): returned
    "seq_conflicts",  # frames with an accepted seq but other bytes: returned, conflict=True
    "seq_outliers",  # frames with a far-off seq the next frames did not confirm: dropped
)

#: Modulus of the 16-bit frame sequence number.
SEQ_MOD = 1 << 16

#: A frame whose seq is this many or fewer behind the newest accepted seq is a repeat or
#: a late arrival (a bridge re-sending its buffer), not a jump forward by ~65,000 frames.
SEQ_WINDOW = 32
_SEEN_MASK = (1 << (SEQ_WINDOW + 1)) - 1
#: Slots of the ring of the window's wire bytes (a power of two > SEQ_WINDOW + 1).
_RING = 64

#: At most this many frames with a far-off seq are held at once, waiting for a frame
#: that confirms one of them. One rogue frame right after a real jump needs two.
MAX_CANDIDATES = 3
#: Largest hub time per seq between two frames of one boot, s: a HELLO a few seqs
#: ahead within this of the newest frame continues the boot (1 s: any round rate from
#: 1 Hz; a reboot restarts seq and hub_time, so landing there by chance is ~1e-4).
MAX_FRAME_SPACING_S = 1.0
#: Modulus of the 40-bit hub_time counter, ticks.
HUB_TIME_MOD = WRAP40
#: A held frame is dropped (``seq_outliers``) once this many frames have continued the
#: accepted stream after it: one rogue frame near the stream cannot overrule a real jump.
OVERRULED_AFTER = 2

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
            ``seq_gaps`` when the newer one came, and ``lost_before`` is 0. Also set
            for a ``conflict`` frame, so consumers keep it off their time base.
        conflict: a frame with this seq was already accepted with other bytes: one of
            the two is not the hub's (a rogue or corrupt frame whose CRC happened to
            pass) and the decoder cannot tell which, so it returns both rather than
            drop the hub's; counted in ``seq_conflicts``, ``late`` is set,
            ``lost_before`` is 0.
    """

    frame: Frame
    lost_before: int
    reboot: bool
    raw: bytes
    late: bool = False
    conflict: bool = False


@dataclass(frozen=True, slots=True)
class DecoderState:
    """What a :class:`StreamDecoder` carries from one chunk to the next, as plain values:
    what another decoder needs to continue the same stream (:meth:`StreamDecoder.state`,
    ``drivers.compiled.CompiledDriver.continue_from``).

    Attributes:
        counters: the counters, keys as in :data:`COUNTER_KEYS`.
        unfinished: the wire bytes of the unfinished frame (no delimiter yet).
        discarding: inside an oversize run (dropped up to the next 0x00).
        partial_ok: after a resync: the first frame may be a tail.
        last_seq, last_hub_ticks: seq and hub_time (ticks) of the newest accepted frame,
            None before the first.
        confirmed: the newest seq rests on more than the first frame.
        seen: bit k: seq (newest - k) was accepted, k = 0..SEQ_WINDOW.
        ring: slot ``seq % RING``: the wire bytes accepted with that seq (valid while its
            bit of ``seen`` is set), the accepted frame first.
        held: the far-off frames held for confirmation, oldest first, each as
            ``(seq, frame type, hub_time ticks, frames that overruled it, wire bytes)``.
        last_hello: the wire bytes of the last accepted HELLO.
    """

    counters: dict[str, int]
    unfinished: bytes
    discarding: bool
    partial_ok: bool
    last_seq: int | None
    last_hub_ticks: int | None
    confirmed: bool
    seen: int
    ring: tuple[tuple[bytes, ...], ...]
    held: tuple[tuple[int, int, int, int, bytes], ...]
    last_hello: bytes


@dataclass(slots=True)
class _Candidate:
    """A valid frame with a far-off seq, held until a later frame confirms it."""

    frame: Frame
    enc: bytes
    overruled: int = 0  # frames that continued the accepted stream since it came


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
        self._discarding = False  # inside an oversize run: drop to the next 0x00
        self._partial_ok = False  # after a resync: the first frame may be a tail
        self._last_seq: int | None = None  # seq of the newest accepted frame
        self._last_hub_ticks: int | None = None  # its hub_time, ticks
        # False while the newest seq rests on the first frame after start / reset_seq()
        # alone: a confirmed jump away from it then re-bases without counting a gap
        self._confirmed = False
        self._seen = 0  # bit k: seq (newest - k) was accepted, k = 0..SEQ_WINDOW
        # slot seq % _RING: the wire bytes accepted with that seq (valid while its bit
        # of _seen is set); tells a byte-identical repeat from a conflicting frame
        self._raw: list[tuple[bytes, ...]] = [()] * _RING
        self._candidates: list[_Candidate] = []  # far-off frames awaiting confirmation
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

    def state(self) -> DecoderState:
        """What this decoder carries to its next chunk (see :class:`DecoderState`)."""
        return DecoderState(
            counters=self.counters(), unfinished=bytes(self._buf),
            discarding=self._discarding, partial_ok=self._partial_ok,
            last_seq=self._last_seq, last_hub_ticks=self._last_hub_ticks,
            confirmed=self._confirmed, seen=self._seen, ring=tuple(self._raw),
            held=tuple((c.frame.seq, int(c.frame.type), c.frame.hub_time, c.overruled, c.enc)
                       for c in self._candidates),
            last_hello=self._last_hello)

    def resync(self) -> None:
        """Drop the unfinished frame; the bytes up to the next 0x00 are decoded, but if
        they are not a valid frame they are dropped uncounted.

        Call it after (re)opening a port: the first bytes may be the tail of a frame sent
        before the port was opened, which then costs no error count; but the port keeps
        what the hub sent before it opened (no input flush), so they are often a whole,
        valid frame, which is kept.
        """
        self._buf.clear()
        self._discarding = False
        self._partial_ok = True

    def reset_seq(self) -> None:
        """Forget the last seq, so the next frame counts no gap (e.g. after a reconnect).

        Frames still held for confirmation (:attr:`pending`) are dropped and counted in
        ``seq_outliers``.
        """
        self._counts["seq_outliers"] += len(self._candidates)
        self._candidates.clear()
        self._last_seq = None
        self._confirmed = False
        self._seen = 0
        self._last_hello = b""

    @property
    def pending(self) -> int:
        """Valid frames with a far-off seq held until a later frame confirms them.

        They are neither returned nor counted yet; a stream that ends here leaves them
        unreturned (at most :data:`MAX_CANDIDATES`).
        """
        return len(self._candidates)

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
        partial_ok, self._partial_ok = self._partial_ok, False
        try:
            frame = parse(cobs.decode(enc))
        except FrameError as err:
            if partial_ok:
                _log.debug("first bytes after a resync are no frame (%s): dropped", err)
                return
            self._error(err, enc)
            return
        self._seq(frame, enc, out)

    def _seq(self, frame: Frame, enc: bytes, out: list[DecodedFrame]) -> None:
        """Place a valid frame by its seq: return it, hold it, or count it as dropped."""
        counts = self._counts
        seq = frame.seq
        last = self._last_seq
        if last is None:
            # the first frame: nothing to compare it with, so it is taken as it is
            self._advance(frame, enc, 1)
            self._emit(frame, enc, 0, False, out)
            return
        ahead = (seq - last) % SEQ_MOD
        far = SEQ_WINDOW + 1 < ahead < SEQ_MOD - SEQ_WINDOW
        if self._candidates:
            # Which does this frame continue, the accepted stream or a held frame? A far
            # one can only confirm a held frame. While the newest seq rests on the first
            # frame alone, any held frame it confirms wins (that first frame may be the
            # odd one); otherwise a frame a few ahead of the newest continues whichever
            # of the two it follows more closely (a rogue just ahead of the stream must
            # not outvote a real jump the next frame confirms).
            if far or not self._confirmed:
                beat = SEQ_MOD
            elif ahead <= SEQ_WINDOW + 1:
                beat = ahead
            else:
                beat = 0  # a repeat or late frame of the accepted stream
            if beat and self._confirm(frame, enc, out, beat):
                return
        if far:
            self._hold(frame, enc)
            return
        is_hello = isinstance(frame, Hello)
        if ahead > SEQ_WINDOW + 1 or ahead == 0:
            # the newest seq again or a few behind it: hubs and USB bridges can repeat a
            # frame or re-send a few. Counting that as a gap would claim ~65,000 lost
            # frames; returning a repeat would make the solver solve a round twice. A
            # HELLO is a repeat only if byte-identical to the last accepted HELLO; any
            # other HELLO that does not follow is a reboot (below).
            behind = (SEQ_MOD - ahead) % SEQ_MOD
            bit = 1 << behind
            seen = bool(self._seen & bit)
            if is_hello:
                if seen and enc == self._last_hello:
                    counts["duplicates"] += 1
                    return
            else:
                slot = seq % _RING
                if not seen:
                    # behind a newer frame and not seen before (counted in seq_gaps when
                    # the newer one came): returned once, out of order, without moving
                    # the newest seq
                    self._seen |= bit
                    self._raw[slot] = (enc,)
                    counts["late"] += 1
                    self._continued()
                    self._emit(frame, enc, 0, False, out, late=True)
                    return
                if enc in self._raw[slot]:
                    counts["duplicates"] += 1
                    _log.debug("frame seq %d after seq %d: a repeat, dropped", seq, last)
                    return
                # same seq, other bytes: one of the two is not the hub's. Dropping this
                # one would lose the hub's frame whenever the rogue came first, so both
                # are returned; flagged late, it stays off the consumers' time base.
                self._raw[slot] += (enc,)
                counts["seq_conflicts"] += 1
                _log.debug("frame seq %d conflicts with the one accepted", seq)
                self._continued()
                self._emit(frame, enc, 0, False, out, late=True, conflict=True)
                return
        self._continued()
        if is_hello and ahead != 1 and not self._hello_continues(frame, ahead):
            # the hub restarted: seq starts afresh, nothing was lost
            self._advance(frame, enc, 0)
            self._emit(frame, enc, 0, True, out)
            return
        self._advance(frame, enc, ahead)
        self._emit(frame, enc, ahead - 1, False, out)

    def _continued(self) -> None:
        """A new frame near the newest seq (not a byte-identical repeat, which tells
        nothing): the newest seq no longer rests on one frame alone, and every held
        far-off frame loses a vote; one that lost OVERRULED_AFTER is dropped."""
        self._confirmed = True
        if self._candidates:
            kept = [c for c in self._candidates if c.overruled + 1 < OVERRULED_AFTER]
            self._counts["seq_outliers"] += len(self._candidates) - len(kept)
            for c in kept:
                c.overruled += 1
            self._candidates = kept

    def _confirm(self, frame: Frame, enc: bytes, out: list[DecodedFrame], beat: int) -> bool:
        """Confirm a held frame with this one; True when this frame was dealt with.

        A held frame is confirmed by a later frame 1..SEQ_WINDOW+1 (and fewer than
        ``beat``) seqs after it: the stream really jumped (a long outage, or a reboot
        whose HELLO may be lost). The jump is then counted once, from the newest
        accepted seq, and the held frame is returned before this one. The other held
        frames are placed after it as if they came then (so a second frame with the
        same seq is a conflict, returned, not dropped: either may be the hub's).
        """
        seq = frame.seq
        for c in self._candidates:
            d = (seq - c.frame.seq) % SEQ_MOD
            if d == 0 and enc == c.enc:
                self._counts["duplicates"] += 1  # a repeat of a held frame: it stays held
                return True
            if 1 <= d <= SEQ_WINDOW + 1 and d < beat:
                others = [o for o in self._candidates if o is not c]
                self._candidates = []
                self._accept_jump(c.frame, c.enc, out)
                for o in others:
                    self._seq(o.frame, o.enc, out)
                self._seq(frame, enc, out)
                return True
        return False

    def _hold(self, frame: Frame, enc: bytes) -> None:
        """Hold a far-off frame that confirms nothing (the oldest held one goes when full)."""
        if len(self._candidates) == MAX_CANDIDATES:
            self._candidates.pop(0)
            self._counts["seq_outliers"] += 1
        self._candidates.append(_Candidate(frame, enc))
        _log.debug("frame seq %d far from seq %s: held until confirmed", frame.seq,
                   self._last_seq)

    def _accept_jump(self, frame: Frame, enc: bytes, out: list[DecodedFrame]) -> None:
        """Accept a held frame that a later one confirmed: count the jump to it once."""
        assert self._last_seq is not None
        seq = frame.seq
        if isinstance(frame, Hello):
            reboot, lost = True, 0  # a HELLO that does not follow: the hub restarted
        elif self._confirmed:
            reboot, lost = False, (seq - self._last_seq - 1) % SEQ_MOD
        else:
            # the newest seq rested on one frame that nothing followed: that frame is
            # the odd one, not a sign of lost frames; the stream re-bases here
            reboot, lost = False, 0
        self._confirmed = True
        self._advance(frame, enc, SEQ_MOD)
        self._emit(frame, enc, lost, reboot, out)

    def _hello_continues(self, frame: Frame, ahead: int) -> bool:
        """A HELLO a few seqs ahead whose hub_time goes on from the newest frame's is the
        hub's periodic HELLO after lost frames, not a reboot (which starts seq and
        hub_time afresh): at most :data:`MAX_FRAME_SPACING_S` of hub time per seq."""
        if not 1 < ahead <= SEQ_WINDOW + 1 or self._last_hub_ticks is None:
            return False
        dt = (frame.hub_time - self._last_hub_ticks) % HUB_TIME_MOD
        return 0 < dt * TICK_S <= ahead * MAX_FRAME_SPACING_S

    def _advance(self, frame: Frame, enc: bytes, ahead: int) -> None:
        """Make ``frame``'s seq the newest accepted seq, ``ahead`` after the previous
        newest (0 after a reboot, anything above SEQ_WINDOW forgets the window)."""
        seq = frame.seq
        self._last_seq = seq
        self._last_hub_ticks = frame.hub_time
        self._seen = (self._seen << ahead | 1) & _SEEN_MASK if 0 < ahead <= SEQ_WINDOW else 1
        self._raw[seq % _RING] = (enc,)

    def _emit(self, frame: Frame, enc: bytes, lost: int, reboot: bool,
              out: list[DecodedFrame], *, late: bool = False, conflict: bool = False) -> None:
        """Count an accepted frame by type and its gap; return it unless of unknown type."""
        counts = self._counts
        counts["seq_gaps"] += lost
        if isinstance(frame, RangingRound):
            counts["ranging_round"] += 1
        elif isinstance(frame, HubStatus):
            counts["hub_status"] += 1
        elif isinstance(frame, Hello):
            counts["hello"] += 1
            self._last_hello = enc
            if reboot:
                counts["hub_reboots"] += 1
        else:
            # a newer hub's frame type: its seq still counts, the frame is skipped
            counts["unknown_type"] += 1
            return
        counts["frames"] += 1
        out.append(DecodedFrame(frame, lost, reboot, enc + b"\x00", late, conflict))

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
