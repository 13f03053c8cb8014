"""COBS decoding into a preallocated buffer (compiled ``drivers.cobs.decode``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.kernels.jit import kernel


@kernel
def decode(enc: NDArray[np.uint8], n: int, out: NDArray[np.uint8]) -> int:
    """Decode the COBS block sequence ``enc[:n]`` (delimiter removed) into ``out``.

    ``enc[:n]`` must be non-empty and free of 0x00 (the framing guarantees both) and
    ``out`` at least ``n`` bytes long (a decoding is never longer than its input).

    Returns:
        the decoded length, or ``-1 - i`` when the code byte at offset ``i`` runs past
        the end of the frame (``drivers.cobs.decode`` raises ``CobsError`` there).
    """
    i = 0
    o = 0
    while i < n:
        code = int(enc[i])
        j = i + code
        if j > n:
            return -1 - i
        for k in range(i + 1, j):
            out[o] = enc[k]
            o += 1
        if code != 0xFF and j < n:
            out[o] = 0
            o += 1
        i = j
    return o
