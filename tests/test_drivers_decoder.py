"""StreamDecoder: framing, counters, seq gaps, reboots, strict mode; property tests."""

from __future__ import annotations

import itertools
import logging
import zlib

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from drivers import cobs
from drivers.decoder import (
    COUNTER_KEYS,
    MAX_CANDIDATES,
    SEQ_MOD,
    SEQ_WINDOW,
    StreamDecoder,
    decode_all,
)
from drivers.errors import CrcError, FrameError, OversizeError
from drivers.protocol import (
    MAX_ENCODED,
    TICK_S,
    WRAP40,
    AgentBlock,
    Frame,
    Hello,
    HubStatus,
    RangingRound,
    UnknownFrame,
    encode_frame,
    encode_payload,
    with_crc,
)

u40 = st.integers(0, WRAP40 - 1)


@st.composite
def rounds(draw: st.DrawFn, seq: int = 0) -> RangingRound:
    n_an = draw(st.integers(1, 16))
    ids = draw(st.lists(st.integers(0, 254), min_size=1, max_size=6, unique=True))
    agents = tuple(
        AgentBlock(
            aid,
            draw(st.integers(0, 255)),
            draw(u40),
            tuple(draw(st.lists(u40, min_size=n_an, max_size=n_an))),
            tuple(draw(st.lists(st.integers(0, 255), min_size=n_an, max_size=n_an))),
        )
        for aid in ids
    )
    return RangingRound(seq, draw(u40), n_an, agents)


@st.composite
def frames(draw: st.DrawFn, seq: int = 0) -> Frame:
    kind = draw(st.sampled_from(["round", "round", "status", "hello"]))
    if kind == "round":
        return draw(rounds(seq))
    if kind == "status":
        return HubStatus(seq, draw(u40), draw(st.integers(1, 16)), draw(st.integers(0, 0xFFFF)),
                         draw(st.integers(0, 2**32 - 1)), draw(st.integers(-(2**15), 2**15 - 1)))
    return Hello(seq, draw(u40), draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 0xFFFF)),
                 draw(st.integers(1, 16)))


@st.composite
def frame_lists(draw: st.DrawFn, max_size: int = 8) -> list[Frame]:
    """Consecutive seqs (from a random start, so the 16-bit wrap occurs)."""
    n = draw(st.integers(1, max_size))
    start = draw(st.integers(0, 65535))
    return [draw(frames((start + k) % 65536)) for k in range(n)]


def _status(seq: int, t: int = 1000) -> HubStatus:
    return HubStatus(seq, t, 4, 15, 0, 2000)


# --- properties -----------------------------------------------------------------------
@given(frame_lists())
@settings(max_examples=150, deadline=None)
def test_encode_decode_round_trip(fs: list[Frame]) -> None:
    wire = [encode_frame(f) for f in fs]
    out, counts = decode_all(b"".join(wire), strict=True)
    assert [d.frame for d in out] == fs
    assert [d.raw for d in out] == wire
    assert all(d.lost_before == 0 and not d.reboot for d in out)
    assert counts["frames"] == len(fs) and counts["seq_gaps"] == 0


@st.composite
def noisy_streams(draw: st.DrawFn) -> bytes:
    """Valid frames mixed with keep-alives, junk, oversize runs, damaged and repeated frames."""
    parts: list[bytes] = []
    for f in draw(frame_lists(6)):
        parts.append(encode_frame(f))
        extra = draw(st.sampled_from(["", "", "keepalive", "junk", "oversize", "damaged",
                                      "repeat"]))
        if extra == "repeat":
            parts.append(encode_frame(f))
        elif extra == "keepalive":
            parts.append(b"\x00" * draw(st.integers(1, 3)))
        elif extra == "junk":
            parts.append(draw(st.binary(max_size=40)))
        elif extra == "oversize":
            parts.append(b"\x5a" * draw(st.integers(MAX_ENCODED + 1, MAX_ENCODED + 300)) + b"\x00")
        elif extra == "damaged":
            w = bytearray(encode_frame(f))
            w[draw(st.integers(0, len(w) - 2))] ^= draw(st.integers(1, 255))
            parts.append(bytes(w))
    return b"".join(parts)


@given(noisy_streams(), st.lists(st.integers(0, 10_000), max_size=12), st.booleans())
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_any_split_decodes_the_same(stream: bytes, cuts: list[int], byte_wise: bool) -> None:
    whole, counts = decode_all(stream)
    dec = StreamDecoder()
    got = []
    if byte_wise and len(stream) < 3000:
        for k in range(len(stream)):
            got += dec.feed(stream[k : k + 1])
    else:
        points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
        for a, b in itertools.pairwise(points):
            got += dec.feed(stream[a:b])
            got += dec.feed(b"")  # empty chunks change nothing
    assert got == whole
    assert dec.counters() == counts
    assert dec.buffered <= MAX_ENCODED


def _crc_ok(raw: bytes) -> bool:
    data = cobs.decode(raw[:-1])
    return int.from_bytes(data[-4:], "little") == zlib.crc32(data[:-4])


@given(frame_lists(10), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                 min_size=1, max_size=6))
@settings(max_examples=200, deadline=None)
def test_random_corruption_costs_only_what_it_touched(
    fs: list[Frame], hits: list[tuple[int, int]]
) -> None:
    wire = [encode_frame(f) for f in fs]
    stream = bytearray(b"".join(wire))
    touched_pos = set()
    for pos, value in hits:
        p = pos % len(stream)
        if stream[p] != value:
            stream[p] = value
            touched_pos.add(p)
    out, counts = decode_all(bytes(stream))  # must not raise
    assert all(_crc_ok(d.raw) for d in out)
    originals = {w: f for w, f in zip(wire, fs, strict=True)}
    assert all(originals.get(d.raw) == d.frame for d in out)  # nothing invented
    # frame k is intact when neither its bytes nor the delimiter before it were touched
    start = 0
    intact = []
    for w, f in zip(wire, fs, strict=True):
        span = set(range(max(0, start - 1), start + len(w)))
        if not span & touched_pos:
            intact.append(f)
        start += len(w)
    got = [d.frame for d in out]
    assert all(f in got for f in intact)
    errors = sum(counts[k] for k in ("cobs_error", "crc_error", "bad_length", "bad_version",
                                      "bad_field", "oversize"))
    assert len(out) + counts["unknown_type"] + errors >= len(intact)
    assert len(out) >= len(fs) - 2 * len(touched_pos)


@st.composite
def repeated_streams(draw: st.DrawFn) -> tuple[list[Frame], bytes, int]:
    """Consecutive frames, each followed by repeats of recently sent ones.

    Returns the frames, the stream and the number of repeats. A HELLO is only repeated
    while it is the newest HELLO (an older HELLO that is not the last one is a reboot by
    design).
    """
    fs = draw(frame_lists(12))
    parts: list[bytes] = []
    n = 0
    for k, f in enumerate(fs):
        parts.append(encode_frame(f))
        newest_hello = max((j for j in range(k + 1) if isinstance(fs[j], Hello)), default=-1)
        for _ in range(draw(st.integers(0, 2))):
            j = draw(st.integers(max(0, k - SEQ_WINDOW), k))
            if isinstance(fs[j], Hello) and j != newest_hello:
                continue
            parts.append(encode_frame(fs[j]))
            n += 1
    return fs, b"".join(parts), n


@given(repeated_streams(), st.integers(1, 400))
@settings(max_examples=150, deadline=None)
def test_repeated_frames_are_returned_once_without_gap_or_reboot(
    case: tuple[list[Frame], bytes, int], chunk: int
) -> None:
    fs, stream, n = case
    dec = StreamDecoder()
    out = []
    for k in range(0, len(stream), chunk):
        out += dec.feed(stream[k : k + chunk])
    c = dec.counters()
    assert [d.frame for d in out] == fs
    assert all(d.lost_before == 0 and not d.reboot and not d.late for d in out)
    assert c["duplicates"] == n
    assert c["seq_gaps"] == 0 and c["hub_reboots"] == 0 and c["late"] == 0
    assert c["frames"] == len(fs) == c["ranging_round"] + c["hub_status"] + c["hello"]


@given(frame_lists(12), st.data())
@settings(max_examples=150, deadline=None)
def test_frames_overtaken_within_the_window_are_returned_once(
    fs: list[Frame], data: st.DataObject
) -> None:
    """Non-HELLO frames swapped with a later neighbour, and repeated: each returned once."""
    order = list(range(len(fs)))
    for k in range(1, len(fs) - 1):  # never the first: it sets the start
        hello = any(isinstance(fs[j], Hello) for j in (k, k + 1))
        if data.draw(st.booleans()) and not hello and order[k] == k:  # not moved yet
            order[k], order[k + 1] = order[k + 1], order[k]
    wire = b"".join(encode_frame(fs[j]) for j in order) + b"".join(
        encode_frame(fs[j]) for j in order if not isinstance(fs[j], Hello))
    out, c = decode_all(wire)
    swapped = sum(1 for k, j in enumerate(order) if j < k)  # those that came after a newer one
    assert [d.frame for d in out] == [fs[j] for j in order]
    assert [d.late for d in out] == [j < k for k, j in enumerate(order)]
    assert c["late"] == swapped == c["seq_gaps"]  # overtaken: counted lost, then late
    assert c["hub_reboots"] == 0
    assert c["duplicates"] == sum(1 for f in fs if not isinstance(f, Hello))


def _round(seq: int, t: int = 5000) -> RangingRound:
    return RangingRound(seq, t, 1, (AgentBlock(1, 1, t, (t + 7,), (200,)),))


def test_a_repeated_round_is_a_duplicate_not_65535_lost_frames() -> None:
    r = _round(9)
    out, c = decode_all(encode_frame(_status(8)) + encode_frame(r) * 3 + encode_frame(_status(10)))
    assert [d.frame.seq for d in out] == [8, 9, 10]
    assert [d.lost_before for d in out] == [0, 0, 0]
    assert c["duplicates"] == 2 and c["seq_gaps"] == 0 and c["ranging_round"] == 1
    # same seq, other contents: not a newer frame and not a repeat either. One of the two
    # is not the hub's; both are returned, the second flagged, and no gap is counted
    other = _round(9, t=6000)
    out, c = decode_all(encode_frame(r) + encode_frame(other) + encode_frame(other)
                        + encode_frame(r) + encode_frame(_status(10)))
    assert [(d.frame, d.late, d.conflict) for d in out] == [
        (r, False, False), (other, True, True), (_status(10), False, False)]
    assert c["seq_conflicts"] == 1 and c["duplicates"] == 2 and c["late"] == 0
    assert c["seq_gaps"] == 0 and c["frames"] == 3


def test_window_boundary() -> None:
    run = b"".join(encode_frame(_status(s)) for s in range(50, 101))
    for behind, repeat in ((1, True), (SEQ_WINDOW, True), (SEQ_WINDOW + 1, False)):
        out, c = decode_all(run + encode_frame(_status(100 - behind)))
        if repeat:
            assert len(out) == 51 and c["duplicates"] == 1 and c["seq_gaps"] == 0, behind
        else:  # too far behind to be a repeat: held until a later frame tells
            assert len(out) == 51 and c["seq_gaps"] == 0 and c["duplicates"] == 0
    # frames that follow it (and are not within the window themselves): a real jump
    # forward across the wrap, counted once
    behind = SEQ_WINDOW + 8
    out, c = decode_all(run + encode_frame(_status(100 - behind))
                        + encode_frame(_status(102 - behind)))
    assert out[-2].lost_before == SEQ_MOD - behind - 1 and out[-1].lost_before == 1
    assert c["seq_gaps"] == SEQ_MOD - behind and not out[-2].late
    assert c["duplicates"] == 0 and c["seq_outliers"] == 0
    # ahead: a gap of SEQ_WINDOW frames is counted at once, one more waits for the next
    for lost, at_once in ((SEQ_WINDOW, True), (SEQ_WINDOW + 1, False)):
        dec = StreamDecoder()
        assert len(dec.feed(run + encode_frame(_status(101 + lost)))) == 51 + at_once
        assert dec.pending == (not at_once)
        out = dec.feed(encode_frame(_status(102 + lost)))
        assert [d.lost_before for d in out] == [lost, 0][at_once:]
        assert dec.counters()["seq_gaps"] == lost and dec.pending == 0


def test_a_late_frame_after_a_gap_is_returned_once() -> None:
    stream = b"".join(encode_frame(_status(s)) for s in (1, 2, 4, 3, 5, 3))
    out, c = decode_all(stream)
    assert [(d.frame.seq, d.lost_before, d.late) for d in out] == [
        (1, 0, False), (2, 0, False), (4, 1, False), (3, 0, True), (5, 0, False)]
    assert c["late"] == 1 and c["seq_gaps"] == 1 and c["duplicates"] == 1


def test_unknown_type_repeat_is_a_duplicate() -> None:
    u = encode_frame(UnknownFrame(2, 5, 0x42, b"x"))
    out, c = decode_all(encode_frame(_status(1)) + u + u + encode_frame(_status(3)))
    assert [d.frame.seq for d in out] == [1, 3]
    assert c["unknown_type"] == 1 and c["duplicates"] == 1 and c["seq_gaps"] == 0


def test_hello_repeat_versus_reboot() -> None:
    h = Hello(0, 700, 1, 1, 4)
    # the boot HELLO twice (a bridge repeated it): one HELLO, no reboot
    out, c = decode_all(encode_frame(h) * 2 + encode_frame(_status(1)))
    assert [(d.frame.seq, d.reboot) for d in out] == [(0, False), (1, False)]
    assert c["duplicates"] == 1 and c["hub_reboots"] == 0
    # the last HELLO again after other frames, byte for byte: a repeat, not a reboot
    out, c = decode_all(encode_frame(h) + encode_frame(_status(1)) + encode_frame(h))
    assert len(out) == 2 and c["duplicates"] == 1 and c["hub_reboots"] == 0
    # seq 0 again with another hub_time: the hub restarted right after booting
    out, c = decode_all(encode_frame(h) + encode_frame(Hello(0, 900, 1, 1, 4)))
    assert [d.reboot for d in out] == [False, True] and c["duplicates"] == 0
    # a HELLO a few seqs behind that repeats nothing: a reboot as well
    out, c = decode_all(b"".join(encode_frame(_status(s)) for s in range(1, 6))
                        + encode_frame(Hello(0, 900, 1, 1, 4)) + encode_frame(_status(1)))
    assert [(d.frame.seq, d.reboot, d.lost_before) for d in out][-2:] == [(0, True, 0),
                                                                           (1, False, 0)]
    assert c["hub_reboots"] == 1 and c["duplicates"] == 0 and c["seq_gaps"] == 0


def test_reboot_with_lost_hello_just_after_boot_costs_a_bounded_run() -> None:
    # the hub restarts 21 frames after booting and its HELLO is lost: the new frames
    # 1..20 reuse the old seqs with other bytes; they are returned flagged as conflicts
    # (not dropped), a run bounded by the window; then the stream continues
    old = [encode_frame(_status(s, t=1000 * s)) for s in range(21)]
    new = [encode_frame(_status(s, t=1000 * s + 7)) for s in range(1, 60)]
    out, c = decode_all(b"".join(old + new))
    assert c["seq_conflicts"] == 20 <= SEQ_WINDOW + 1 and c["duplicates"] == 0
    assert len(out) == 21 + 59
    assert [d.conflict for d in out] == [False] * 21 + [True] * 20 + [False] * 39
    assert all(d.late for d in out[21:41]) and out[41].frame.seq == 21
    assert c["seq_gaps"] == 0


def test_reset_seq_forgets_the_last_hello() -> None:
    h = encode_frame(Hello(3, 700, 1, 1, 4))
    dec = StreamDecoder()
    assert len(dec.feed(h)) == 1
    dec.reset_seq()
    out = dec.feed(h)  # after a reconnect the first frame is taken as it is
    assert len(out) == 1 and not out[0].reboot and dec.counters()["duplicates"] == 0


# --- one rogue valid-CRC frame ------------------------------------------------------------
#: The rogue's mark: no frame of the clean streams below has these bytes.
ROGUE_MARK = 0xDEADBEEF


def _rogue(seq: int, t: int = 4242) -> HubStatus:
    return HubStatus(seq, t, 4, 15, ROGUE_MARK, 1234)


def _is_rogue(f: Frame) -> bool:
    return isinstance(f, HubStatus) and f.blinks_lost == ROGUE_MARK


#: A real gap between two consecutive delivered frames: none, a few, about a window,
#: or a long outage (anything up to the largest gap that is not read as a repeat).
_gaps = st.one_of(st.just(0), st.just(0), st.just(0), st.integers(1, 5),
                  st.integers(SEQ_WINDOW - 2, SEQ_WINDOW + 6),
                  st.integers(SEQ_WINDOW + 7, SEQ_MOD - 2 * SEQ_WINDOW - 16))


@st.composite
def lossy_streams_with_a_rogue(draw: st.DrawFn) -> tuple[list[Frame], int, list[bytes]]:
    """A hub's frames (rounds and statuses) with random real losses, and one rogue
    valid-CRC frame with any seq inserted anywhere in the wire order.

    Returns the delivered real frames, the real losses and the wire frames. What the
    decoder cannot tell from a rogue frame is left out, as documented in docs/driver.md:
    a gap of more than SEQ_WINDOW + 1 right after the first frame (it is not counted),
    and a frame alone between two such gaps (the next frame must confirm it).
    """
    n = draw(st.integers(2, 30))
    gaps = [draw(_gaps) for _ in range(n - 1)]
    far = [g > SEQ_WINDOW for g in gaps]
    assume(not far[0])
    assume(not any(a and b for a, b in itertools.pairwise(far)))
    # the stream goes on for a window and more after the rogue, without losses: the
    # frames a rogue ahead of the stream claims as lost have come (late) by then
    gaps += [0] * (SEQ_WINDOW + 2)
    seq = draw(st.integers(0, SEQ_MOD - 1))
    real: list[Frame] = []
    for k in range(len(gaps) + 1):
        # rounds and statuses (a HELLO after a gap is a reboot by design: not here)
        t = draw(st.integers(0, WRAP40 - 8))
        f = _round(seq, t) if draw(st.booleans()) else _status(seq, t)
        real.append(f)
        if k < len(gaps):
            seq = (seq + 1 + gaps[k]) % SEQ_MOD
    rogue = _rogue(draw(st.integers(0, SEQ_MOD - 1)), draw(u40))
    assume(rogue not in real)
    wire = [encode_frame(f) for f in real]
    wire.insert(draw(st.integers(0, n)), encode_frame(rogue))  # before the tail
    return real, sum(gaps), wire


@given(lossy_streams_with_a_rogue(), st.integers(1, 300))
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
def test_one_rogue_frame_anywhere_drops_no_real_frame_and_costs_at_most_one_gap(
    case: tuple[list[Frame], int, list[bytes]], chunk: int
) -> None:
    real, lost, wire = case
    stream = b"".join(wire)
    dec = StreamDecoder()
    out = []
    for k in range(0, len(stream), chunk):
        out += dec.feed(stream[k : k + chunk])
    c = dec.counters()
    got = [d.frame for d in out]
    # every real frame is returned, once and in order; the rogue at most once
    assert [f for f in got if not _is_rogue(f)] == real
    assert sum(map(_is_rogue, got)) <= 1
    net = c["seq_gaps"] - c["late"]  # frames lost net of those that came late
    if _is_rogue(got[0]):
        # the rogue came first: nothing to check it against. It is returned, and a real
        # stream more than a window from it re-bases without a gap; one within the
        # window counts from it: off by at most the window either way
        assert abs(net - lost) <= SEQ_WINDOW + 1
    else:
        # it took the place of one lost frame (returned late, or as the next frame), or
        # cost nothing (dropped as an outlier, or returned as a conflict)
        assert lost - 1 <= net <= lost
    assert c["seq_gaps"] <= lost + SEQ_WINDOW  # never the 65,535 of a bogus wrap
    assert c["hub_reboots"] == 0 and c["duplicates"] == 0
    # the rogue may still be held (the stream ended before two frames overruled it)
    assert dec.pending <= 1
    # every valid frame lands in exactly one counter, or is still held
    assert (c["frames"] + c["unknown_type"] + c["duplicates"] + c["seq_outliers"]
            + dec.pending == len(wire))


def test_one_far_off_rogue_frame_is_dropped_without_a_gap() -> None:
    """The issue's case: a valid frame far ahead or far behind (also a HELLO) between two
    that follow each other is dropped, counted in seq_outliers; no gap, no reboot."""
    for bad in (_rogue(50 + SEQ_WINDOW + 3), _rogue(50 - SEQ_WINDOW - 1), _rogue(30_000),
                Hello(40_000, 99, 7, 1, 4), Hello(0, 99, 7, 1, 4)):
        stream = b"".join(encode_frame(_status(s)) for s in range(40, 51))
        stream += encode_frame(bad) + b"".join(encode_frame(_status(s)) for s in range(51, 60))
        out, c = decode_all(stream)
        assert [d.frame.seq for d in out] == list(range(40, 60)), bad
        assert all(d.lost_before == 0 and not d.reboot for d in out)
        assert c["seq_gaps"] == 0 and c["hub_reboots"] == 0 and c["seq_outliers"] == 1


def test_a_rogue_that_takes_the_next_seq_does_not_drop_the_real_frame() -> None:
    """A rogue with the seq the hub sends next: the hub's frame with that seq then
    conflicts with it and is returned anyway (flagged), and the stream goes on."""
    real = [_status(s, t=100 * s) for s in range(10, 16)]
    for ahead in (1, 3):
        wire = [encode_frame(f) for f in real]
        wire.insert(2, encode_frame(_rogue(11 + ahead)))  # after seq 11
        out, c = decode_all(b"".join(wire))
        got = [d.frame for d in out if not _is_rogue(d.frame)]
        assert got == real
        hub_frame = next(d for d in out if d.frame == real[1 + ahead])
        assert hub_frame.conflict and hub_frame.late and hub_frame.lost_before == 0
        assert c["seq_conflicts"] == 1 and c["duplicates"] == 0
        # the rogue claimed ahead - 1 lost frames; they came late: net nothing lost
        assert c["seq_gaps"] == ahead - 1 == c["late"]


def test_a_real_jump_is_counted_once_when_the_next_frame_confirms_it() -> None:
    """An outage of 500 frames, and a hub restart whose HELLO was lost: the first frame
    after the jump is held until the next follows it, then the gap is counted once."""
    dec = StreamDecoder()
    assert len(dec.feed(b"".join(encode_frame(_status(s)) for s in range(100, 110)))) == 10
    assert dec.feed(encode_frame(_status(610))) == [] and dec.pending == 1
    out = dec.feed(encode_frame(_status(612)))
    assert [(d.frame.seq, d.lost_before) for d in out] == [(610, 500), (612, 1)]
    assert dec.counters()["seq_gaps"] == 501 and dec.pending == 0
    # restart without HELLO: seq 1, 2, ... after 612 (a jump forward of 65,460)
    out = dec.feed(encode_frame(_status(1, t=7)) + encode_frame(_status(2, t=8)))
    assert [(d.frame.seq, d.lost_before) for d in out] == [(1, SEQ_MOD - 612), (2, 0)]
    # a reboot HELLO far from the newest seq is held the same way, then resets
    dec.feed(b"".join(encode_frame(_status(s, t=9)) for s in range(3, 100)))
    out = dec.feed(encode_frame(Hello(0, 3, 7, 1, 4)))
    assert out == [] and dec.pending == 1
    out = dec.feed(encode_frame(_status(1, t=9)))
    assert [(d.frame.seq, d.reboot, d.lost_before) for d in out] == [(0, True, 0), (1, False, 0)]
    c = dec.counters()
    assert c["hub_reboots"] == 1 and c["seq_outliers"] == 0 and c["frames"] == 16 + 97


def test_a_held_frame_survives_one_rogue_and_falls_to_two_frames_of_the_stream() -> None:
    base = b"".join(encode_frame(_status(s)) for s in range(100, 110))
    # a real jump to 5000, a rogue near the old stream, then the jump goes on
    out, c = decode_all(base + encode_frame(_status(5000)) + encode_frame(_rogue(111))
                        + encode_frame(_status(5001)))
    assert [d.frame.seq for d in out][-3:] == [111, 5000, 5001]
    assert c["seq_outliers"] == 0 and c["seq_gaps"] == 1 + (5000 - 111 - 1)
    # repeats of the accepted stream tell nothing: they do not outvote a real jump
    out, c = decode_all(base + encode_frame(_status(5000)) + encode_frame(_status(109)) * 3
                        + encode_frame(_status(5001)))
    assert [d.frame.seq for d in out][-2:] == [5000, 5001]
    assert c["duplicates"] == 3 and c["seq_outliers"] == 0 and c["seq_gaps"] == 5000 - 110
    # a far frame the stream goes on without: dropped once two frames continued it
    dec = StreamDecoder()
    dec.feed(base + encode_frame(_rogue(5000)) + encode_frame(_status(110)))
    assert dec.pending == 1
    dec.feed(encode_frame(_status(111)))
    assert dec.pending == 0 and dec.counters()["seq_outliers"] == 1
    # held frames are bounded: the oldest is dropped
    dec = StreamDecoder()
    dec.feed(base + b"".join(encode_frame(_rogue(1000 * k)) for k in range(1, 6)))
    assert dec.pending == MAX_CANDIDATES
    assert dec.counters()["seq_outliers"] == 5 - MAX_CANDIDATES
    # a repeat of a held frame is a duplicate and keeps it held
    dec.feed(encode_frame(_rogue(5000)))
    assert dec.pending == MAX_CANDIDATES and dec.counters()["duplicates"] == 1
    dec.reset_seq()  # forgets held frames, counted as dropped
    assert dec.pending == 0 and dec.counters()["seq_outliers"] == 5


def test_a_rogue_first_frame_does_not_set_the_stream_off() -> None:
    """The first frame has nothing to be checked against, so it is returned; a stream
    that then follows another seq re-bases on it without a gap."""
    out, c = decode_all(encode_frame(_rogue(30_000))
                        + b"".join(encode_frame(_status(s)) for s in range(5, 10)))
    assert [d.frame.seq for d in out] == [30_000, 5, 6, 7, 8, 9]
    assert c["seq_gaps"] == 0 and c["seq_outliers"] == 0


# --- counters and reasons ---------------------------------------------------------------
def test_counter_keys_are_the_published_ones() -> None:
    assert set(StreamDecoder().counters()) == set(COUNTER_KEYS)
    assert set(COUNTER_KEYS) >= {
        "bytes", "frames", "ranging_round", "hub_status", "hello", "unknown_type",
        "cobs_error", "crc_error", "bad_length", "bad_version", "bad_field", "oversize",
        "seq_gaps", "hub_reboots", "duplicates", "late",
    }


def test_unknown_type_is_skipped_but_its_seq_counts() -> None:
    stream = (encode_frame(_status(1)) + encode_frame(UnknownFrame(2, 5, 0x42, b"x"))
              + encode_frame(_status(3)))
    out, c = decode_all(stream)
    assert [d.frame.seq for d in out] == [1, 3]
    assert out[1].lost_before == 0
    assert c["unknown_type"] == 1 and c["frames"] == 2 and c["seq_gaps"] == 0


def test_seq_gap_wraps_at_16_bits() -> None:
    out, c = decode_all(encode_frame(_status(65533)) + encode_frame(_status(2)))
    assert out[1].lost_before == 4  # 65534, 65535, 0, 1
    assert c["seq_gaps"] == 4


def test_hello_that_does_not_follow_is_a_reboot_without_gap() -> None:
    stream = (encode_frame(_status(500)) + encode_frame(Hello(0, 7, 1, 1, 4))
              + encode_frame(_status(1)) + encode_frame(Hello(2, 9, 1, 1, 4)))
    out, c = decode_all(stream)
    assert [(d.lost_before, d.reboot) for d in out] == [(0, False), (0, True), (0, False),
                                                         (0, False)]
    assert c["hub_reboots"] == 1 and c["seq_gaps"] == 0


def test_first_frame_has_no_gap_and_reset_seq_forgets() -> None:
    dec = StreamDecoder()
    assert dec.feed(encode_frame(_status(77)))[0].lost_before == 0
    dec.reset_seq()
    assert dec.feed(encode_frame(_status(10)))[0].lost_before == 0
    assert dec.feed(encode_frame(_status(12)))[0].lost_before == 1


def test_oversize_junk_is_never_buffered_whole() -> None:
    dec = StreamDecoder()
    junk = b"\x99" * 65536
    for _ in range(160):  # 10 MiB without a delimiter
        assert dec.feed(junk) == []
        assert dec.buffered <= MAX_ENCODED
    out = dec.feed(b"\x99\x00" + encode_frame(_status(1)))
    assert [d.frame.seq for d in out] == [1]
    c = dec.counters()
    assert c["oversize"] == 1 and c["bytes"] == 160 * 65536 + 2 + len(encode_frame(_status(1)))
    assert sum(c[k] for k in ("cobs_error", "crc_error", "bad_length")) == 0


def test_run_of_exactly_max_encoded_is_not_oversize() -> None:
    out, c = decode_all(b"\x01" * MAX_ENCODED + b"\x00")
    assert out == [] and c["oversize"] == 0 and c["bad_length"] == 1  # 4096 + 1 zeros


def test_resync_drops_the_partial_frame_uncounted() -> None:
    dec = StreamDecoder()
    w = encode_frame(_status(4))
    dec.resync()
    out = dec.feed(w[5:] + w)
    assert [d.frame.seq for d in out] == [4]
    c = dec.counters()
    assert sum(c[k] for k in ("cobs_error", "crc_error", "bad_length", "oversize")) == 0


def test_resync_keeps_a_whole_first_frame_and_counts_later_errors() -> None:
    """Found by the soak: the port keeps what the hub sent before it opened, so the first
    bytes after a (re)open are often a whole frame; resync used to drop it uncounted.
    Only the first frame is forgiven: a corrupt one after it is counted as ever."""
    dec = StreamDecoder()
    w4, w5 = encode_frame(_status(4)), encode_frame(_status(5))
    dec.resync()
    bad = _bad_crc(6)
    out = dec.feed(w4 + w5 + bad)
    assert [d.frame.seq for d in out] == [4, 5]
    assert dec.counters()["crc_error"] == 1


# --- error handling chosen by the caller ------------------------------------------------
def _bad_crc(seq: int) -> bytes:
    p = with_crc(encode_payload(_status(seq)))
    return cobs.encode(p[:-1] + bytes([p[-1] ^ 1])) + b"\x00"


def test_strict_raises_and_loses_nothing_after_it() -> None:
    dec = StreamDecoder(strict=True)
    stream = encode_frame(_status(1)) + _bad_crc(2) + encode_frame(_status(3))
    with pytest.raises(CrcError) as info:
        dec.feed(stream[:-3])
    assert info.value.reason == "crc_error"
    rest = dec.feed(b"") + dec.feed(stream[-3:])
    assert [d.frame.seq for d in rest] == [1, 3]
    c = dec.counters()
    assert c["crc_error"] == 1 and c["bytes"] == len(stream) and c["seq_gaps"] == 1


def test_drain_returns_only_the_frames_before_a_strict_error() -> None:
    dec = StreamDecoder(strict=True)
    with pytest.raises(CrcError):
        dec.feed(encode_frame(_status(1)) + _bad_crc(2) + encode_frame(_status(3)))
    assert [d.frame.seq for d in dec.drain()] == [1]
    assert dec.drain() == []
    assert [d.frame.seq for d in dec.feed(b"")] == [3]


@given(noisy_streams(), st.one_of(st.integers(1, 500), st.integers(4000, 20000)))
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_strict_mode_resumed_after_every_error_loses_nothing(stream: bytes, chunk: int) -> None:
    whole, counts = decode_all(stream)
    dec = StreamDecoder(strict=True)
    got = []
    for k in range(0, len(stream), chunk):
        piece = stream[k : k + chunk]
        while True:
            try:
                got += dec.feed(piece)
                break
            except FrameError:
                got += dec.drain()
                piece = b""  # the rest of this chunk is kept by the decoder
    got += dec.feed(b"")
    assert got == whole
    assert dec.counters() == counts


def test_strict_new_bytes_after_an_error_come_after_the_kept_ones() -> None:
    dec = StreamDecoder(strict=True)
    a = encode_frame(_status(1)) + _bad_crc(2) + encode_frame(_status(3)) + _bad_crc(4)
    b = encode_frame(_status(5))
    with pytest.raises(CrcError):
        dec.feed(a[:-5])
    with pytest.raises(CrcError):  # the kept bytes run first and hit the second error
        dec.feed(a[-5:] + b)
    assert [d.frame.seq for d in dec.drain()] == [1, 3]
    assert [d.frame.seq for d in dec.feed(b"")] == [5]
    assert dec.counters()["crc_error"] == 2 and dec.counters()["bytes"] == len(a + b)


def test_strict_raises_on_oversize() -> None:
    dec = StreamDecoder(strict=True)
    with pytest.raises(OversizeError):
        dec.feed(encode_frame(_status(8)) + b"\x11" * (MAX_ENCODED + 1))
    assert [d.frame.seq for d in dec.drain()] == [8]
    assert [d.frame.seq for d in dec.feed(b"\x00" + encode_frame(_status(9)))] == [9]


def test_error_handler_and_rate_limited_warnings(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[tuple[str, bytes]] = []
    dec = StreamDecoder(on_error=lambda e, b: seen.append((e.reason, b)), log_interval_s=3600)
    caplog.set_level(logging.DEBUG, logger="drivers.decoder")
    # two frames in a row first: the stream is established before the gap
    out = dec.feed(encode_frame(_status(-1 % SEQ_MOD)) + encode_frame(_status(0))
                   + b"".join(_bad_crc(k) for k in range(1, 51))
                   + encode_frame(_status(51)) + encode_frame(_status(52)))
    assert len(out) == 4 and out[2].lost_before == 50  # a jump > window: confirmed by 52
    assert len(seen) == 50 and all(r == "crc_error" and b for r, b in seen)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    debugs = [r for r in caplog.records
              if r.levelno == logging.DEBUG and "crc_error" in r.getMessage()]
    assert len(warnings) == 1 and len(debugs) == 50


def test_frame_error_is_a_driver_error_with_reason() -> None:
    dec = StreamDecoder(strict=True)
    with pytest.raises(FrameError) as info:
        dec.feed(b"\x05AB\x00")
    assert info.value.reason == "cobs_error"


def test_a_periodic_hello_after_a_lost_frame_is_no_reboot() -> None:
    """Found by the soak: the hub's periodic HELLO (every 10 s) right after a lost frame
    was taken for a reboot, which hid the lost frame and, downstream, restarted the time
    base. A HELLO a few seqs ahead whose hub_time goes on is the same boot; one whose
    hub_time starts afresh is a reboot, as the protocol says."""
    tick_10ms = round(0.01 / TICK_S)
    t0 = 5 * 10**9
    head = b"".join(encode_frame(_status(s, t=t0 + s * tick_10ms)) for s in range(10, 20))
    # seq 20 lost; the HELLO comes with seq 21, 20 ms of hub time after seq 19
    hello = encode_frame(Hello(21, t0 + 21 * tick_10ms, 1, 1, 4))
    tail = encode_frame(_status(22, t=t0 + 22 * tick_10ms))
    out, c = decode_all(head + hello + tail)
    assert [(d.frame.seq, d.lost_before, d.reboot) for d in out[-2:]] == [(21, 1, False),
                                                                          (22, 0, False)]
    assert c["hub_reboots"] == 0 and c["seq_gaps"] == 1
    # the same seq after a restart: hub_time starts near zero again
    out, c = decode_all(head + encode_frame(Hello(21, 1234, 1, 1, 4))
                        + encode_frame(_status(22, t=1234 + tick_10ms)))
    assert [(d.frame.seq, d.reboot) for d in out[-2:]] == [(21, True), (22, False)]
    assert c["hub_reboots"] == 1 and c["seq_gaps"] == 0
