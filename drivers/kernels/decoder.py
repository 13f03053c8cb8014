"""The stream decoder, compiled: ``StreamDecoder.feed`` with the range conversion of
each round it returns, on arrays (the hot path of :class:`drivers.compiled.CompiledDriver`).

Framing, bounded memory, resync, error reasons, the seq window with repeats, late
frames and conflicts, far-off frames held until confirmed, reboots and periodic HELLOs:
every rule of :mod:`drivers.decoder`, in its order, under the names of its methods.
The one difference is the bounded storage of the window: a ring slot keeps the accepted
frame and at most :data:`~drivers.kernels.layout.RING_VERSIONS` - 1 frames that
conflicted with it (the Python decoder keeps them all).

Where the Python decoder recurses (a confirmed jump accepts the held frame, then places
the other held frames and the confirming one again), this one pushes them on a small
stack and places them in the same order. Frames are returned as rows of ``ev`` (and,
for rounds, rows of the range outputs, see :mod:`drivers.kernels.ranges`); dropped
frames as rows of ``err``.

Tuples the kernels take, besides those of :mod:`drivers.kernels.ranges`:

* ``dec`` = (ist int64[IST_LEN], store uint8[N_ROWS, MAX_ENCODED], slen int64[N_ROWS],
  ringn int64[RING], cmeta int64[MAX_CANDIDATES, 4], info int64[INFO_LEN],
  seen int64[257], smode int64[N_STACK]) — see :mod:`drivers.kernels.layout`;
* ``res`` = (ev int64[E, EV_COLS], err int64[X, ER_COLS]).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.decoder import (
    _SEEN_MASK,
    HUB_TIME_MOD,
    MAX_CANDIDATES,
    MAX_FRAME_SPACING_S,
    OVERRULED_AFTER,
    SEQ_MOD,
    SEQ_WINDOW,
)
from drivers.kernels.cobs import decode
from drivers.kernels.jit import entry, kernel
from drivers.kernels.layout import (
    BUFLEN,
    C_COBS,
    C_CONFLICTS,
    C_DUPLICATES,
    C_FRAMES,
    C_GAPS,
    C_HELLO,
    C_LATE,
    C_OUTLIERS,
    C_OVERSIZE,
    C_REBOOTS,
    C_ROUND,
    C_STATUS,
    C_UNKNOWN,
    CM_HUB,
    CM_OVERRULED,
    CM_SEQ,
    CM_TYPE,
    CONFIRMED,
    CONVERT,
    DISCARD,
    ER_A,
    ER_B,
    ER_C,
    ER_COUNTER,
    ER_KIND,
    EV_CONFLICT,
    EV_F0,
    EV_HUB,
    EV_LATE,
    EV_LOST,
    EV_REBOOT,
    EV_ROUND,
    EV_SEQ,
    EV_TYPE,
    K_COBS,
    K_OVERSIZE,
    LASTHUB,
    LASTSEQ,
    N_ERR,
    N_EV,
    N_ROUNDS,
    NCAND,
    NOT_CONVERTED,
    PARTIAL,
    REFUSED,
    RING,
    RING_VERSIONS,
    ROW_BUF,
    ROW_CAND,
    ROW_DEC,
    ROW_HELLO,
    ROW_RING,
    ROW_STACK,
    SEEN,
    SKIP_CONFLICTS,
    STACK,
)
from drivers.kernels.parse import I_F0, I_HUB, I_SEQ, I_TYPE, parse
from drivers.kernels.ranges import convert, note_hub_time
from drivers.protocol import MAX_ENCODED, TICK_S

#: ``smode`` of a queued frame: place it by its seq, or accept it as a confirmed jump.
PLACE = 0
JUMP = 1


@kernel
def _same(store: NDArray[np.uint8], slen: NDArray[np.int64], row: int,
          enc: NDArray[np.uint8], n: int) -> bool:
    """Whether ``store[row]`` holds exactly the ``n`` bytes ``enc[:n]``."""
    if slen[row] != n:
        return False
    for k in range(n):  # noqa: SIM110 (numba compiles no generator into all())
        if store[row, k] != enc[k]:
            return False
    return True


@kernel
def _put(store: NDArray[np.uint8], slen: NDArray[np.int64], row: int,
         enc: NDArray[np.uint8], n: int) -> None:
    """Copy ``enc[:n]`` into ``store[row]``.

    An element loop, not a slice assignment: numba's array-to-array assignment carries
    a shape check whose error message (string formatting) costs seconds of compile.
    """
    for k in range(n):
        store[row, k] = enc[k]
    slen[row] = n


@kernel
def _emit(enc: NDArray[np.uint8], elen: int, lost: int, reboot: bool, late: bool,
          conflict: bool, dec: tuple, res: tuple, cfg: tuple, clk: tuple, scr: tuple,
          out: tuple) -> None:
    """Count an accepted frame by type and its gap; return it (a row of ``ev``, a round
    converted) unless of unknown type (``StreamDecoder._emit`` + ``RangeConverter.feed``).
    The frame's header is in ``info``, its payload in ``store[ROW_DEC]``."""
    ist, store, slen, _ringn, _cmeta, info, _seen, _smode = dec
    ev, _err = res
    ist[C_GAPS] += lost
    t = info[I_TYPE]
    if t == 1:
        ist[C_ROUND] += 1
    elif t == 2:
        ist[C_STATUS] += 1
    elif t == 3:
        ist[C_HELLO] += 1
        _put(store, slen, ROW_HELLO, enc, elen)
        if reboot:
            ist[C_REBOOTS] += 1
    else:
        # a newer hub's frame type: its seq still counts, the frame is skipped
        ist[C_UNKNOWN] += 1
        return
    ist[C_FRAMES] += 1
    e = ist[N_EV]
    ist[N_EV] = e + 1
    ev[e, EV_TYPE] = t
    ev[e, EV_SEQ] = info[I_SEQ]
    ev[e, EV_HUB] = info[I_HUB]
    ev[e, EV_LOST] = lost
    ev[e, EV_REBOOT] = reboot
    ev[e, EV_LATE] = late
    ev[e, EV_CONFLICT] = conflict
    ev[e, EV_ROUND] = NOT_CONVERTED
    for k in range(4):
        ev[e, EV_F0 + k] = info[I_F0 + k]
    if t == 1:
        if ist[CONVERT] and not (conflict and ist[SKIP_CONFLICTS]):
            r = ist[N_ROUNDS]
            if convert(store[ROW_DEC], info[I_HUB], reboot, late, r, ist, cfg, clk, scr, out):
                ev[e, EV_ROUND] = r
                ist[N_ROUNDS] = r + 1
            else:
                ev[e, EV_ROUND] = REFUSED
    elif ist[CONVERT]:
        note_hub_time(ist, info[I_HUB], reboot and t == 3, late, clk)


@kernel
def _advance(enc: NDArray[np.uint8], elen: int, seq: int, hub: int, ahead: int,
             dec: tuple) -> None:
    """Make ``seq`` the newest accepted seq, ``ahead`` after the previous newest (0 after
    a reboot, anything above SEQ_WINDOW forgets the window)."""
    ist, store, slen, ringn, _cmeta, _info, _seen, _smode = dec
    ist[LASTSEQ] = seq
    ist[LASTHUB] = hub
    if 0 < ahead <= SEQ_WINDOW:
        ist[SEEN] = ((ist[SEEN] << ahead) | 1) & _SEEN_MASK
    else:
        ist[SEEN] = 1
    slot = seq % RING
    _put(store, slen, ROW_RING + slot * RING_VERSIONS, enc, elen)
    ringn[slot] = 1


@kernel
def _drop_candidate(dec: tuple, c: int) -> None:
    """Remove held frame ``c``, keeping the order of the others."""
    ist, store, slen, _ringn, cmeta, _info, _seen, _smode = dec
    n = ist[NCAND]
    for k in range(c, n - 1):
        _put(store, slen, ROW_CAND + k, store[ROW_CAND + k + 1], slen[ROW_CAND + k + 1])
        for col in range(cmeta.shape[1]):
            cmeta[k, col] = cmeta[k + 1, col]
    ist[NCAND] = n - 1


@kernel
def _continued(dec: tuple) -> None:
    """A new frame near the newest seq: the newest seq no longer rests on one frame
    alone, and every held far-off frame loses a vote; one that lost OVERRULED_AFTER is
    dropped (``seq_outliers``)."""
    ist, _store, _slen, _ringn, cmeta, _info, _seen, _smode = dec
    ist[CONFIRMED] = 1
    c = 0
    while c < ist[NCAND]:
        if cmeta[c, CM_OVERRULED] + 1 < OVERRULED_AFTER:
            cmeta[c, CM_OVERRULED] += 1
            c += 1
        else:
            ist[C_OUTLIERS] += 1
            _drop_candidate(dec, c)


@kernel
def _hold(enc: NDArray[np.uint8], elen: int, seq: int, ftype: int, hub: int,
          dec: tuple) -> None:
    """Hold a far-off frame that confirms nothing (the oldest held one goes when full)."""
    ist, store, slen, _ringn, cmeta, _info, _seen, _smode = dec
    if ist[NCAND] == MAX_CANDIDATES:
        _drop_candidate(dec, 0)
        ist[C_OUTLIERS] += 1
    c = ist[NCAND]
    _put(store, slen, ROW_CAND + c, enc, elen)
    cmeta[c, CM_SEQ] = seq
    cmeta[c, CM_TYPE] = ftype
    cmeta[c, CM_HUB] = hub
    cmeta[c, CM_OVERRULED] = 0
    ist[NCAND] = c + 1


@kernel
def _push(dec: tuple, enc: NDArray[np.uint8], elen: int, mode: int) -> None:
    """Queue a frame for placement (it is placed before everything queued earlier);
    ``mode`` :data:`PLACE` (by its seq) or :data:`JUMP` (a confirmed held frame)."""
    ist, store, slen, _ringn, _cmeta, _info, _seen, smode = dec
    d = ist[STACK]
    _put(store, slen, ROW_STACK + d, enc, elen)
    smode[d] = mode
    ist[STACK] = d + 1


@kernel
def _confirm(enc: NDArray[np.uint8], elen: int, seq: int, beat: int, dec: tuple) -> bool:
    """Confirm a held frame with this one; True when this frame was dealt with.

    A held frame is confirmed by a later frame 1..SEQ_WINDOW+1 (and fewer than ``beat``)
    seqs after it: it is queued to be accepted (the jump counted once), then the other
    held frames and this one to be placed after it, in this order.
    """
    ist, store, slen, _ringn, cmeta, _info, _seen, _smode = dec
    n = ist[NCAND]
    for c in range(n):
        d = (seq - cmeta[c, CM_SEQ]) % SEQ_MOD
        if d == 0 and _same(store, slen, ROW_CAND + c, enc, elen):
            ist[C_DUPLICATES] += 1  # a repeat of a held frame: it stays held
            return True
        if 1 <= d <= SEQ_WINDOW + 1 and d < beat:
            # queued: this frame, the other held ones, then c, so c is taken first and
            # the others follow in their order (one _push call site: it is inlined)
            for step in range(n + 1):
                src, size, mode = enc, elen, PLACE
                if step == n:
                    src, size, mode = store[ROW_CAND + c], slen[ROW_CAND + c], JUMP
                elif step:
                    o = n - step  # the others, last first, c skipped
                    if o <= c:
                        o -= 1
                    src, size = store[ROW_CAND + o], slen[ROW_CAND + o]
                _push(dec, src, size, mode)
            ist[NCAND] = 0
            return True
    return False


@kernel
def _accept_jump(enc: NDArray[np.uint8], elen: int,
                 dec: tuple) -> tuple[bool, int, bool, bool, bool]:
    """Accept a held frame (header in ``info``) that a later one confirmed: count the
    jump to it once. Returns what :func:`_emit` is to be called with (see :func:`_seq`)."""
    ist, _store, _slen, _ringn, _cmeta, info, _seen, _smode = dec
    seq = info[I_SEQ]
    if info[I_TYPE] == 3:
        reboot, lost = True, 0  # a HELLO that does not follow: the hub restarted
    elif ist[CONFIRMED]:
        reboot, lost = False, (seq - ist[LASTSEQ] - 1) % SEQ_MOD
    else:
        # the newest seq rested on one frame that nothing followed: that frame is the
        # odd one, not a sign of lost frames; the stream re-bases here
        reboot, lost = False, 0
    ist[CONFIRMED] = 1
    _advance(enc, elen, seq, info[I_HUB], SEQ_MOD, dec)
    return True, lost, reboot, False, False


@kernel
def _hello_continues(hub: int, ahead: int, ist: NDArray[np.int64]) -> bool:
    """A HELLO a few seqs ahead whose hub_time goes on from the newest frame's is the
    hub's periodic HELLO after lost frames, not a reboot."""
    if not 1 < ahead <= SEQ_WINDOW + 1 or ist[LASTHUB] < 0:
        return False
    dt = (hub - ist[LASTHUB]) % HUB_TIME_MOD
    return 0 < dt * TICK_S <= ahead * MAX_FRAME_SPACING_S


@entry
def _seq(enc: NDArray[np.uint8], elen: int, dec: tuple) -> tuple[bool, int, bool, bool, bool]:
    """Place a valid frame (header in ``info``) by its seq: return it, hold it, or count
    it as dropped (``StreamDecoder._seq``).

    Returns:
        (whether it is returned, and then its lost_before, reboot, late, conflict):
        the arguments of its one :func:`_emit` (one call site keeps the inlined code
        small).
    """
    ist, store, slen, ringn, _cmeta, info, _seen, _smode = dec
    seq = info[I_SEQ]
    ftype = info[I_TYPE]
    hub = info[I_HUB]
    last = ist[LASTSEQ]
    # one call site of each inlined kernel: the branches only say what happens
    lost, reboot, late, conflict = 0, False, False, False
    advance = -1  # how far the newest seq moves (see _advance); -1: it stays
    if last < 0:
        # the first frame: nothing to compare it with, so it is taken as it is
        advance = 1
    else:
        ahead = (seq - last) % SEQ_MOD
        far = SEQ_WINDOW + 1 < ahead < SEQ_MOD - SEQ_WINDOW
        if ist[NCAND]:
            if far or not ist[CONFIRMED]:
                beat = SEQ_MOD
            elif ahead <= SEQ_WINDOW + 1:
                beat = ahead
            else:
                beat = 0  # a repeat or late frame of the accepted stream
            if beat and _confirm(enc, elen, seq, beat, dec):
                return False, 0, False, False, False
        if far:
            _hold(enc, elen, seq, ftype, hub, dec)
            return False, 0, False, False, False
        is_hello = ftype == 3
        if ahead > SEQ_WINDOW + 1 or ahead == 0:
            # the newest seq again or a few behind it: a repeat, a late frame or a conflict
            behind = (SEQ_MOD - ahead) % SEQ_MOD
            bit = np.int64(1) << behind
            was_seen = (ist[SEEN] & bit) != 0
            if is_hello:
                if was_seen and _same(store, slen, ROW_HELLO, enc, elen):
                    ist[C_DUPLICATES] += 1
                    return False, 0, False, False, False
            else:
                slot = seq % RING
                base = ROW_RING + slot * RING_VERSIONS
                if not was_seen:
                    # behind a newer frame and not seen before: returned once, out of
                    # order, the newest seq stays
                    ist[SEEN] |= bit
                    row = base
                    ringn[slot] = 1
                    ist[C_LATE] += 1
                else:
                    for v in range(ringn[slot]):
                        if _same(store, slen, base + v, enc, elen):
                            ist[C_DUPLICATES] += 1
                            return False, 0, False, False, False
                    # same seq, other bytes: one of the two is not the hub's; both are
                    # returned, flagged late (off the consumers' time base)
                    if ringn[slot] < RING_VERSIONS:
                        row = base + ringn[slot]
                        ringn[slot] += 1
                    else:  # keep the accepted one and the newest others
                        for v in range(1, RING_VERSIONS - 1):
                            _put(store, slen, base + v, store[base + v + 1],
                                 slen[base + v + 1])
                        row = base + RING_VERSIONS - 1
                    ist[C_CONFLICTS] += 1
                    conflict = True
                late = True
                _put(store, slen, row, enc, elen)
        _continued(dec)
        if not late:
            if is_hello and ahead != 1 and not _hello_continues(hub, ahead, ist):
                # the hub restarted: seq starts afresh, nothing was lost
                reboot = True
                advance = 0
            else:
                lost = ahead - 1
                advance = ahead
    if advance >= 0:
        _advance(enc, elen, seq, hub, advance, dec)
    return True, lost, reboot, late, conflict


@kernel
def _oversize(n: int, dec: tuple, res: tuple) -> None:
    """Count a junk run of at least ``n`` non-zero bytes."""
    ist = dec[0]
    err = res[1]
    e = ist[N_ERR]
    err[e, ER_COUNTER] = C_OVERSIZE
    err[e, ER_KIND] = K_OVERSIZE
    err[e, ER_A] = n
    ist[C_OVERSIZE] += 1
    ist[N_ERR] = e + 1


@entry
def _frame_end(part: NDArray[np.uint8], plen: int, dec: tuple, res: tuple, cfg: tuple,
               clk: tuple, scr: tuple, out: tuple) -> None:
    """A 0x00 arrived: ``part[:plen]`` are the bytes between it and the previous one."""
    ist, store, slen, _ringn, _cmeta, info, seen, smode = dec
    _ev, err = res
    if ist[DISCARD]:
        ist[DISCARD] = 0
        ist[BUFLEN] = 0
        return
    b = ist[BUFLEN]
    n = b + plen
    if b:
        ist[BUFLEN] = 0
        if n > MAX_ENCODED:
            _oversize(n, dec, res)  # a junk run that ends at this 0x00, counted once
            return
        for k in range(plen):
            store[ROW_BUF, b + k] = part[k]
        enc = store[ROW_BUF]
    else:
        if n > MAX_ENCODED:
            _oversize(n, dec, res)
            return
        enc = part
    if n == 0:
        return  # keep-alive / flush: not a frame
    partial_ok = ist[PARTIAL] != 0
    ist[PARTIAL] = 0
    # This frame, then the frames a confirmed jump queued, in the order the Python
    # decoder recurses into them; one call site of each kernel (they are inlined).
    mode = PLACE
    while True:
        e = ist[N_ERR]
        erow = err[e]
        k = decode(enc, n, store[ROW_DEC])
        if k < 0:
            i = -1 - k
            erow[ER_COUNTER] = C_COBS
            erow[ER_KIND] = K_COBS
            erow[ER_A] = enc[i]
            erow[ER_B] = i
            erow[ER_C] = n
            ok = False
        else:
            ok = parse(store[ROW_DEC], k, info, erow, seen) > 0
        if not ok:  # only the first: queued frames were valid
            if not partial_ok:  # the first bytes after a resync may be a tail: uncounted
                ist[erow[ER_COUNTER]] += 1
                ist[N_ERR] = e + 1
            return
        if mode == JUMP:
            returned, lost, reboot, late, conflict = _accept_jump(enc, n, dec)
        else:
            returned, lost, reboot, late, conflict = _seq(enc, n, dec)
        if returned:
            _emit(enc, n, lost, reboot, late, conflict, dec, res, cfg, clk, scr, out)
        if ist[STACK] == 0:
            return
        d = ist[STACK] - 1
        ist[STACK] = d
        enc = store[ROW_STACK + d]
        n = slen[ROW_STACK + d]
        mode = smode[d]


@entry
def feed(chunk: NDArray[np.uint8], dec: tuple, res: tuple, cfg: tuple, clk: tuple,
         scr: tuple, out: tuple) -> None:
    """Consume ``chunk`` (``StreamDecoder.feed``, and ``RangeConverter.feed`` on every
    frame it returns unless ``ist[CONVERT]`` is 0).

    Appends to ``ev``, ``err`` and the round outputs from row 0 (their counts in
    ``ist[N_EV]``, ``ist[N_ERR]``, ``ist[N_ROUNDS]``); the caller sizes them for the
    chunk (see :meth:`drivers.compiled.CompiledDriver.feed`).
    """
    ist, store, _slen, _ringn, _cmeta, _info, _seen, _smode = dec
    ist[N_EV] = 0
    ist[N_ERR] = 0
    ist[N_ROUNDS] = 0
    n = chunk.shape[0]
    i = 0
    while i < n:
        j = i
        while j < n and chunk[j] != 0:
            j += 1
        if j == n:
            # bytes after the last delimiter: the unfinished frame
            if ist[DISCARD]:
                break
            b = ist[BUFLEN]
            total = b + n - i
            if total > MAX_ENCODED:
                ist[BUFLEN] = 0
                ist[DISCARD] = 1  # the rest of the run goes up to the next 0x00
                _oversize(total, dec, res)
            else:
                for k in range(i, n):
                    store[ROW_BUF, b + k - i] = chunk[k]
                ist[BUFLEN] = total
            break
        _frame_end(chunk[i:j], j - i, dec, res, cfg, clk, scr, out)
        i = j + 1
