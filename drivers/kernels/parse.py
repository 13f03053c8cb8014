"""Validation and field extraction of one decoded frame (compiled ``drivers.protocol.parse``).

The checks and their order are those of :func:`drivers.protocol.parse`, so a frame is
refused for the same reason; instead of frame objects it fills an int64 header vector
(the agent blocks stay in the payload bytes, read in place by the range kernel).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.kernels.crc import crc32
from drivers.kernels.jit import entry, kernel
from drivers.kernels.layout import (
    C_CRC,
    C_FIELD,
    C_LENGTH,
    C_VERSION,
    ER_A,
    ER_B,
    ER_C,
    ER_COUNTER,
    ER_KIND,
    K_AGENT_255,
    K_AGENT_TWICE,
    K_CRC,
    K_HELLO_LEN,
    K_LONG,
    K_N_AGENTS,
    K_N_ANCHORS,
    K_ROUND_HEAD,
    K_ROUND_LEN,
    K_SHORT,
    K_STATUS_LEN,
    K_VERSION,
)
from drivers.protocol import HEADER_LEN, MAX_AGENTS, MAX_ANCHORS, MAX_FRAME, VERSION

# ``info`` slots filled by :func:`parse`
I_TYPE = 0
I_SEQ = 1
I_HUB = 2  # hub_time, ticks
I_LEN = 3  # payload length (without the CRC)
I_F0 = 4  # HUB_STATUS: n_anchors anchor_ok blinks_lost temperature; HELLO: hub_serial
#           firmware_version n_anchors; RANGING_ROUND: n_anchors n_agents
INFO_LEN = 8


@kernel
def u40(data: NDArray[np.uint8], off: int) -> int:
    """The little-endian 40-bit unsigned integer at ``data[off:off + 5]``."""
    v = 0
    for k in range(4, -1, -1):
        v = (v << 8) | int(data[off + k])
    return v


@kernel
def _le(data: NDArray[np.uint8], off: int, size: int) -> int:
    """The little-endian unsigned integer of ``size`` (≤ 4) bytes at ``off``."""
    v = 0
    for k in range(size - 1, -1, -1):
        v = (v << 8) | int(data[off + k])
    return v


@kernel
def _fail(erow: NDArray[np.int64], counter: int, kind: int, a: int, b: int, c: int) -> int:
    """Fill the error row; returns 0 (the refusal)."""
    erow[ER_COUNTER] = counter
    erow[ER_KIND] = kind
    erow[ER_A] = a
    erow[ER_B] = b
    erow[ER_C] = c
    return 0


@entry
def parse(data: NDArray[np.uint8], n: int, info: NDArray[np.int64],
          erow: NDArray[np.int64], seen: NDArray[np.int64]) -> int:
    """Check one decoded frame ``data[:n]`` (payload, then its CRC-32 little-endian).

    Validates what :func:`drivers.protocol.parse` validates, in its order: length
    bounds, CRC, version, each type's exact length, n_anchors 1..16, n_agents 1..32,
    agent ids 0..254 and unique (``seen``: 257 int64 of scratch).

    Returns:
        the frame type byte (> 0; unknown types too) with ``info`` filled, or 0 with
        ``erow`` naming the counter and the failed check (the Python parser's
        ``CrcError``, ``LengthError``, ``VersionError`` or ``FieldError``).
    """
    if n < HEADER_LEN + 4:
        return _fail(erow, C_LENGTH, K_SHORT, n, 0, 0)
    if n > MAX_FRAME:
        return _fail(erow, C_LENGTH, K_LONG, n, 0, 0)
    p = n - 4
    said = _le(data, p, 4)
    actual = crc32(data, p)
    if said != actual:
        return _fail(erow, C_CRC, K_CRC, said, actual, 0)
    version = int(data[0])
    if version != VERSION:
        return _fail(erow, C_VERSION, K_VERSION, version, 0, 0)
    ftype = int(data[1])
    info[I_TYPE] = ftype
    info[I_SEQ] = _le(data, 2, 2)
    info[I_HUB] = u40(data, 4)
    info[I_LEN] = p
    if ftype == 1:
        if p < 11:
            return _fail(erow, C_LENGTH, K_ROUND_HEAD, p, 0, 0)
        m = int(data[9])
        k = int(data[10])
        if not 1 <= m <= MAX_ANCHORS:
            return _fail(erow, C_FIELD, K_N_ANCHORS, m, 0, 0)
        if not 1 <= k <= MAX_AGENTS:
            return _fail(erow, C_FIELD, K_N_AGENTS, k, 0, 0)
        if p != 11 + k * (7 + 6 * m):
            return _fail(erow, C_LENGTH, K_ROUND_LEN, m, k, p)
        # ids seen in this frame are stamped with a count kept in seen[256]: no clearing
        stamp = int(seen[256]) + 1
        seen[256] = stamp
        for j in range(k):
            aid = int(data[11 + j * (7 + 6 * m)])
            if aid == 255:
                return _fail(erow, C_FIELD, K_AGENT_255, 0, 0, 0)
            if seen[aid] == stamp:
                return _fail(erow, C_FIELD, K_AGENT_TWICE, aid, 0, 0)
            seen[aid] = stamp
        info[I_F0] = m
        info[I_F0 + 1] = k
        return ftype
    if ftype == 2:
        if p != 18:
            return _fail(erow, C_LENGTH, K_STATUS_LEN, p, 0, 0)
        m = int(data[9])
        if not 1 <= m <= MAX_ANCHORS:
            return _fail(erow, C_FIELD, K_N_ANCHORS, m, 0, 0)
        info[I_F0] = m
        info[I_F0 + 1] = _le(data, 10, 2)
        info[I_F0 + 2] = _le(data, 12, 4)
        t = _le(data, 16, 2)
        info[I_F0 + 3] = t - 65536 if t >= 32768 else t
        return ftype
    if ftype == 3:
        if p != 16:
            return _fail(erow, C_LENGTH, K_HELLO_LEN, p, 0, 0)
        m = int(data[15])
        if not 1 <= m <= MAX_ANCHORS:
            return _fail(erow, C_FIELD, K_N_ANCHORS, m, 0, 0)
        info[I_F0] = _le(data, 9, 4)
        info[I_F0 + 1] = _le(data, 13, 2)
        info[I_F0 + 2] = m
        return ftype
    return ftype
