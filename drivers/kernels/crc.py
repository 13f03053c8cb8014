"""CRC-32 of zlib (CRC-32/ISO-HDLC), compiled, table-driven (what ``zlib.crc32`` computes)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.kernels.jit import kernel


def _table() -> NDArray[np.uint32]:
    """The 256-entry table of the reflected polynomial 0xEDB88320."""
    t = np.zeros(256, dtype=np.uint32)
    for b in range(256):
        c = b
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        t[b] = c
    return t


#: Frozen into the compiled code as a constant.
_TABLE = _table()


@kernel
def crc32(data: NDArray[np.uint8], n: int) -> int:
    """CRC-32 of ``data[:n]``: init and xorout 0xFFFFFFFF, reflected; as an int."""
    c = np.uint32(0xFFFFFFFF)
    for i in range(n):
        c = _TABLE[(c ^ data[i]) & np.uint32(0xFF)] ^ (c >> np.uint32(8))
    return int(c ^ np.uint32(0xFFFFFFFF))
