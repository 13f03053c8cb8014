"""Frames written out by hand from ``shared/hub-protocol.md``, byte by byte.

The golden captures in ``tests/data`` are made by the project's own encoder, so they
check the parser against the encoder; a wire-layout mistake both shared (field order,
the 40-bit split, the CRC's span or byte order, COBS block codes) would pass them. These
vectors do not come from the project's code: the payload bytes are typed from the spec's
tables, the CRC-32 (zlib's, little-endian, over the payload) and the COBS bytes were
worked out independently and are literals here.
"""

from __future__ import annotations

import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import cobs
from drivers.decoder import StreamDecoder
from drivers.errors import FieldError, LengthError
from drivers.protocol import AgentBlock, Hello, HubStatus, RangingRound, encode_frame, parse

# RANGING_ROUND: version 1, type 1, seq 0x1234, hub_time 0x0102030405, 1 anchor, 1 agent:
# agent_id 7, flags 1 (tx valid), tx_time 0x0000FF0000 (zero bytes for COBS to stuff),
# rx_time 0x1122334455, quality 200.
ROUND_PAYLOAD = bytes.fromhex("01 01 3412 0504030201 01 01 07 01 0000ff0000 5544332211 c8")
ROUND_WIRE = bytes.fromhex(
    "0e 01 01 34 12 05 04 03 02 01 01 01 07 01"  # code 14: 13 bytes, then a zero
    " 01"  # code 1: the second zero of tx_time
    " 02 ff"  # code 2: 0xff, then a zero
    " 01"  # code 1: another zero
    " 0b 55 44 33 22 11 c8 75 ab 22 5c"  # code 11: rx, quality, CRC 0x5c22ab75
    " 00")  # frame end
ROUND = RangingRound(seq=0x1234, hub_time=0x0102030405, n_anchors=1, agents=(
    AgentBlock(agent_id=7, flags=1, tx_time=0x0000FF0000, rx_times=(0x1122334455,),
               qualities=(200,)),))

# HUB_STATUS: seq 0x1235, hub_time 0x0102030406, 4 anchors, anchor_ok 0b1011, 7 blinks
# lost, temperature -12.34 °C (i16 -1234).
STATUS_PAYLOAD = bytes.fromhex("01 02 3512 0604030201 04 0b00 07000000 2efb")
STATUS_WIRE = bytes.fromhex(
    "0c 01 02 35 12 06 04 03 02 01 04 0b 02 07 01 01 07 2e fb 35 21 70 ff 00")
STATUS = HubStatus(seq=0x1235, hub_time=0x0102030406, n_anchors=4, anchor_ok=0b1011,
                   blinks_lost=7, temperature=-1234)

# HELLO: seq 0, hub_time 0, serial 0xDEADBEEF, firmware 0x0102, 4 anchors.
HELLO_PAYLOAD = bytes.fromhex("01 03 0000 0000000000 efbeadde 0201 04")
HELLO_WIRE = bytes.fromhex("03 01 03 01 01 01 01 01 01 0c ef be ad de 02 01 04 fd a0 48 d5 00")
HELLO = Hello(seq=0, hub_time=0, hub_serial=0xDEADBEEF, firmware_version=0x0102,
              n_anchors=4)

VECTORS = [("ranging round", ROUND_PAYLOAD, ROUND_WIRE, ROUND),
           ("hub status", STATUS_PAYLOAD, STATUS_WIRE, STATUS),
           ("hello", HELLO_PAYLOAD, HELLO_WIRE, HELLO)]


@pytest.mark.parametrize(("name", "payload", "wire", "frame"), VECTORS,
                         ids=[v[0] for v in VECTORS])
def test_hand_written_frames_parse_encode_and_decode(name: str, payload: bytes, wire: bytes,
                                                     frame: object) -> None:
    # the spec's lengths: 11 + n × (7 + 6 m) for a round, 18 and 16 for the others
    assert len(payload) == {"ranging round": 24, "hub status": 18, "hello": 16}[name]
    decoded = cobs.decode(wire[:-1])
    assert decoded[:-4] == payload  # COBS( payload || crc32 ), the CRC last
    assert parse(decoded) == frame
    assert encode_frame(frame) == wire  # type: ignore[arg-type]
    out = StreamDecoder().feed(b"\x00" + wire)  # a leading delimiter, as mid-stream
    assert [d.frame for d in out] == [frame]
    if isinstance(frame, HubStatus):
        assert frame.temperature_c == pytest.approx(-12.34)  # i16, 0.01 °C


def test_hand_written_stream_with_one_corrupted_byte_costs_that_frame_only() -> None:
    bad = bytearray(STATUS_WIRE)
    bad[11] ^= 0x40  # anchor_ok's low byte (a data byte, not a COBS code): the CRC fails
    dec = StreamDecoder()
    # the HELLO (a reboot: seq 0 far from 0x1234) is returned once the next frame
    # confirms the jump (drivers/decoder.py: one far-off frame alone is not trusted)
    nxt = HubStatus(seq=1, hub_time=1, n_anchors=4, anchor_ok=0b1011, blinks_lost=0,
                    temperature=0)
    out = dec.feed(ROUND_WIRE + bytes(bad) + HELLO_WIRE + encode_frame(nxt))
    assert [d.frame for d in out] == [ROUND, HELLO, nxt] and out[1].reboot
    assert dec.counters()["crc_error"] == 1


# --- COBS on its own ----------------------------------------------------------------------
@settings(max_examples=300)
@given(st.one_of(
    st.binary(max_size=1200),
    # runs of non-zero bytes around the 254-byte block limit, with zeros between
    st.lists(st.sampled_from([253, 254, 255, 508, 509]), min_size=1, max_size=3).map(
        lambda ns: b"\x00".join(bytes([7]) * n for n in ns)),
    st.binary(max_size=20).map(lambda b: b + b"\x00")))  # a trailing zero
def test_cobs_round_trip_has_no_zero_and_respects_the_bound(data: bytes) -> None:
    enc = cobs.encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= cobs.max_encoded_len(len(data))
    assert cobs.decode(enc) == data


# --- fields the spec bounds --------------------------------------------------------------
def _round_payload(n_anchors: int, agent_ids: list[int]) -> bytes:
    head = bytes.fromhex("01 01 0100 0000000000") + bytes([n_anchors, len(agent_ids)])
    block = bytes(6) + bytes([0, 0, 0, 0, 0, 1]) * n_anchors  # flags 0, tx 0, rx 0, q 1
    return head + b"".join(bytes([a]) + block for a in agent_ids)


@pytest.mark.parametrize(("payload", "error", "needle"), [
    (_round_payload(1, [255]), FieldError, "agent_id 255"),
    (_round_payload(1, [3, 3]), FieldError, "appears twice"),
    (_round_payload(1, [])[:11], FieldError, "n_agents 0"),
    (_round_payload(17, [1]), FieldError, "n_anchors 17"),
    (_round_payload(0, [1]), FieldError, "n_anchors 0"),
    (_round_payload(2, [1])[:-1], LengthError, "must be"),
])
def test_out_of_range_fields_are_refused_by_name(payload: bytes, error: type[Exception],
                                                  needle: str) -> None:
    with pytest.raises(error, match=needle):
        parse(payload + zlib.crc32(payload).to_bytes(4, "little"))
