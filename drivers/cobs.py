"""Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999).

Pure functions; the encoded form contains no 0x00 byte, so 0x00 can delimit frames.
The implementation works on whole blocks (slices), not byte by byte, which keeps it
fast enough in CPython for tens of thousands of frames per second.
"""

from __future__ import annotations

from drivers.errors import CobsError

#: Longest run of data bytes a single COBS block can carry.
_BLOCK = 254


def max_encoded_len(n: int) -> int:
    """Largest possible COBS encoding of ``n`` bytes (without the 0x00 delimiter)."""
    return n + n // _BLOCK + 1


def encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (canonical form, no trailing delimiter)."""
    out = bytearray()
    segments = data.split(b"\x00")
    last = len(segments) - 1
    for idx, seg in enumerate(segments):
        start = 0
        n = len(seg)
        while n - start >= _BLOCK:
            out.append(0xFF)
            out += seg[start : start + _BLOCK]
            start += _BLOCK
        if idx == last and start == n and n > 0:
            # A final maximal block needs no empty code byte after it.
            break
        out.append(n - start + 1)
        out += seg[start:]
    return bytes(out)


def decode(encoded: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS block sequence (delimiter already removed).

    Raises:
        CobsError: a 0x00 byte inside, or a code byte pointing past the end.
    """
    enc = bytes(encoded)
    n = len(enc)
    if n == 0:
        raise CobsError("empty COBS frame")
    if b"\x00" in enc:
        raise CobsError("0x00 byte inside a COBS frame")
    out = bytearray()
    i = 0
    while i < n:
        code = enc[i]
        j = i + code
        if j > n:
            raise CobsError(
                f"COBS code byte {code} at offset {i} runs past the end of the {n}-byte frame"
            )
        out += enc[i + 1 : j]
        if code != 0xFF and j < n:
            out.append(0)
        i = j
    return bytes(out)
