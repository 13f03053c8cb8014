"""Hub serial protocol version 1: typed frames, a pure parser and an encoder.

This module is the contract of ``shared/hub-protocol.md`` in code. It does no I/O:
:func:`parse` maps the bytes of one decoded frame (payload and CRC, COBS already
removed) to a frame object, and :func:`encode_frame` does the reverse, producing
the bytes that go on the wire including the 0x00 delimiter.

Timestamps stay integer ticks (1 tick = :data:`TICK_S` seconds) as on the wire.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

from drivers import cobs
from drivers.errors import CrcError, FieldError, LengthError, VersionError

#: Protocol version this module speaks.
VERSION = 1
#: Tick length in seconds: 1 / (128 × 499.2 MHz) ≈ 15.65 ps.
TICK_S = 1.0 / (128 * 499.2e6)
#: Speed of light in m/s.
C_M_PER_S = 299_792_458.0
#: Metres of range per tick (c × T) ≈ 4.69 mm.
M_PER_TICK = C_M_PER_S * TICK_S
#: Modulus of the 40-bit tick counters (wrap every ≈ 17.21 s).
WRAP40 = 1 << 40
#: Largest decoded frame (payload plus 4-byte CRC), bytes.
MAX_FRAME = 4096
#: Largest COBS encoding of a legal frame; a longer run of non-zero bytes is junk.
MAX_ENCODED = cobs.max_encoded_len(MAX_FRAME)
#: Length of the common header, bytes.
HEADER_LEN = 9
MAX_ANCHORS = 16
MAX_AGENTS = 32
#: flags bit 0 of an agent block: tx_time is valid.
FLAG_TX_VALID = 0x01

_HEADER = struct.Struct("<BBHIB")  # version, type, seq, hub_time low 32, hub_time high 8
_STATUS = struct.Struct("<BHIh")
_HELLO = struct.Struct("<IHB")


class FrameType(IntEnum):
    """Frame type byte of the common header."""

    RANGING_ROUND = 0x01
    HUB_STATUS = 0x02
    HELLO = 0x03


@dataclass(frozen=True, slots=True)
class AgentBlock:
    """One agent's blink as heard by every anchor of a ranging round.

    ``rx_times[i]`` (ticks, anchors' clock) and ``qualities[i]`` belong to anchor i;
    quality 0 means anchor i missed the blink and its rx_time is meaningless.
    ``tx_time`` is in the agent's own clock (ticks).
    """

    agent_id: int
    flags: int
    tx_time: int
    rx_times: tuple[int, ...]
    qualities: tuple[int, ...]

    @property
    def tx_valid(self) -> bool:
        """True when flags bit 0 says tx_time is valid."""
        return bool(self.flags & FLAG_TX_VALID)


@dataclass(frozen=True, slots=True)
class RangingRound:
    """Frame 0x01: every agent blinked once and every anchor timestamped it."""

    seq: int
    hub_time: int
    n_anchors: int
    agents: tuple[AgentBlock, ...]
    version: int = VERSION
    type: int = FrameType.RANGING_ROUND

    @property
    def n_agents(self) -> int:
        """Number of agent blocks in the round."""
        return len(self.agents)


@dataclass(frozen=True, slots=True)
class HubStatus:
    """Frame 0x02, about once a second. ``temperature`` is in units of 0.01 °C."""

    seq: int
    hub_time: int
    n_anchors: int
    anchor_ok: int
    blinks_lost: int
    temperature: int
    version: int = VERSION
    type: int = FrameType.HUB_STATUS

    @property
    def temperature_c(self) -> float:
        """Hub temperature in degrees Celsius."""
        return self.temperature / 100.0


@dataclass(frozen=True, slots=True)
class Hello:
    """Frame 0x03, at hub boot and every 10 s."""

    seq: int
    hub_time: int
    hub_serial: int
    firmware_version: int
    n_anchors: int
    version: int = VERSION
    type: int = FrameType.HELLO


@dataclass(frozen=True, slots=True)
class UnknownFrame:
    """A valid frame of a type this version does not know (skipped, counted, not an error)."""

    seq: int
    hub_time: int
    type: int
    body: bytes
    version: int = VERSION


Frame = RangingRound | HubStatus | Hello | UnknownFrame


def round_payload_len(n_anchors: int, n_agents: int) -> int:
    """Exact payload length of a RANGING_ROUND, bytes (without the CRC)."""
    return 11 + n_agents * (7 + 6 * n_anchors)


@lru_cache(maxsize=256)
def _block_struct(n_anchors: int) -> struct.Struct:
    # agent_id, flags, tx low32, tx high8, then per anchor: rx low32, rx high8, quality
    return struct.Struct("<BBIB" + "IBB" * n_anchors)


def _check_crc(data: bytes) -> bytes:
    if len(data) < HEADER_LEN + 4:
        raise LengthError(f"frame of {len(data)} bytes is shorter than header plus CRC (13)")
    if len(data) > MAX_FRAME:
        raise LengthError(f"frame of {len(data)} bytes exceeds the {MAX_FRAME}-byte maximum")
    payload = data[:-4]
    (crc,) = struct.unpack_from("<I", data, len(data) - 4)
    actual = zlib.crc32(payload)
    if crc != actual:
        raise CrcError(f"CRC mismatch: frame says 0x{crc:08x}, payload gives 0x{actual:08x}")
    return payload


def parse(data: bytes) -> Frame:
    """Parse one decoded frame: payload followed by its CRC-32 (little-endian).

    Validates everything the protocol constrains: CRC, version, the exact length
    of each type, n_anchors 1..16, n_agents 1..32, agent ids 0..254 and unique.

    Raises:
        CrcError, LengthError, VersionError, FieldError: the frame is invalid.
    """
    payload = _check_crc(data)
    version, ftype, seq, t_lo, t_hi = _HEADER.unpack_from(payload, 0)
    if version != VERSION:
        raise VersionError(f"protocol version {version}, expected {VERSION}")
    hub_time = t_lo | (t_hi << 32)
    n = len(payload)
    if ftype == FrameType.RANGING_ROUND:
        return _parse_round(payload, seq, hub_time)
    if ftype == FrameType.HUB_STATUS:
        if n != 18:
            raise LengthError(f"HUB_STATUS payload is {n} bytes, must be 18")
        n_anchors, ok, lost, temp = _STATUS.unpack_from(payload, HEADER_LEN)
        _check_n_anchors(n_anchors)
        return HubStatus(seq, hub_time, n_anchors, ok, lost, temp)
    if ftype == FrameType.HELLO:
        if n != 16:
            raise LengthError(f"HELLO payload is {n} bytes, must be 16")
        serial, fw, n_anchors = _HELLO.unpack_from(payload, HEADER_LEN)
        _check_n_anchors(n_anchors)
        return Hello(seq, hub_time, serial, fw, n_anchors)
    return UnknownFrame(seq, hub_time, ftype, bytes(payload[HEADER_LEN:]))


def _check_n_anchors(n_anchors: int) -> None:
    if not 1 <= n_anchors <= MAX_ANCHORS:
        raise FieldError(f"n_anchors {n_anchors} outside 1..{MAX_ANCHORS}")


def _parse_round(payload: bytes, seq: int, hub_time: int) -> RangingRound:
    n = len(payload)
    if n < 11:
        raise LengthError(f"RANGING_ROUND payload is {n} bytes, shorter than its 11-byte head")
    n_anchors = payload[9]
    n_agents = payload[10]
    _check_n_anchors(n_anchors)
    if not 1 <= n_agents <= MAX_AGENTS:
        raise FieldError(f"n_agents {n_agents} outside 1..{MAX_AGENTS}")
    want = round_payload_len(n_anchors, n_agents)
    if n != want:
        raise LengthError(
            f"RANGING_ROUND with {n_anchors} anchors and {n_agents} agents must be "
            f"{want} bytes, is {n}"
        )
    agents = []
    seen: set[int] = set()
    # one precompiled struct per agent block; rx_time = low 32 bits | high 8 bits << 32
    for v in _block_struct(n_anchors).iter_unpack(memoryview(payload)[11:]):
        agent_id = v[0]
        if agent_id == 255:
            raise FieldError("agent_id 255 is outside 0..254")
        if agent_id in seen:
            raise FieldError(f"agent_id {agent_id} appears twice in one round")
        seen.add(agent_id)
        rx = tuple([lo | (hi << 32) for lo, hi in zip(v[4::3], v[5::3], strict=False)])
        agents.append(AgentBlock(agent_id, v[1], v[2] | (v[3] << 32), rx, v[6::3]))
    return RangingRound(seq, hub_time, n_anchors, tuple(agents))


def _u40(value: int, name: str) -> tuple[int, int]:
    if not 0 <= value < WRAP40:
        raise ValueError(f"{name} {value} does not fit in 40 bits")
    return value & 0xFFFFFFFF, value >> 32


def encode_payload(frame: Frame) -> bytes:
    """Serialise a frame to its payload bytes (no CRC, no COBS).

    Raises:
        ValueError: a field does not fit its wire type or the frame is inconsistent.
    """
    ftype = int(frame.type)
    lo, hi = _u40(frame.hub_time, "hub_time")
    head = _HEADER.pack(frame.version, ftype, frame.seq & 0xFFFF, lo, hi)
    if isinstance(frame, RangingRound):
        parts = [head, bytes((frame.n_anchors, len(frame.agents)))]
        st = _block_struct(frame.n_anchors)
        for a in frame.agents:
            if len(a.rx_times) != frame.n_anchors or len(a.qualities) != frame.n_anchors:
                raise ValueError(f"agent {a.agent_id} has not exactly {frame.n_anchors} anchors")
            vals: list[int] = [a.agent_id, a.flags, *_u40(a.tx_time, "tx_time")]
            for rx, q in zip(a.rx_times, a.qualities, strict=True):
                vals.extend((*_u40(rx, "rx_time"), q))
            parts.append(st.pack(*vals))
        return b"".join(parts)
    if isinstance(frame, HubStatus):
        return head + _STATUS.pack(
            frame.n_anchors, frame.anchor_ok, frame.blinks_lost, frame.temperature
        )
    if isinstance(frame, Hello):
        return head + _HELLO.pack(frame.hub_serial, frame.firmware_version, frame.n_anchors)
    return head + frame.body


def with_crc(payload: bytes) -> bytes:
    """Payload followed by its CRC-32 (zlib), little-endian."""
    return payload + struct.pack("<I", zlib.crc32(payload))


def encode_frame(frame: Frame) -> bytes:
    """Bytes on the wire for one frame: COBS(payload || crc32) followed by 0x00."""
    return cobs.encode(with_crc(encode_payload(frame))) + b"\x00"
