"""Generate the golden vectors of the hub protocol decoder: ``NAME.bin`` + ``NAME.jsonl``.

Each vector is a byte stream (as captured from a hub) and the exact output
``uwb-gateway decode NAME.bin`` must print for it: one JSON line per valid frame,
then the counters line. The expected output is written from what this script *put
into* the stream (the frames it encoded, the damage it did and the counter that damage
must land in), never by running the decoder, so the vectors check the decoder.

Run from the repository root to regenerate after a deliberate format change:

    .venv/bin/python tests/data/make_vectors.py

``tests/test_drivers_vectors.py`` fails when the committed files differ from what this
script produces, or when the decoder's output differs from the committed ``.jsonl``.
"""

from __future__ import annotations

import json
import random
import struct
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from drivers import cobs  # noqa: E402
from drivers.decoder import COUNTER_KEYS, DecodedFrame  # noqa: E402
from drivers.protocol import (  # noqa: E402
    MAX_ENCODED,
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
from drivers.records import frame_record  # noqa: E402


@dataclass
class Vector:
    """A stream under construction with its expected decoder output."""

    stream: bytearray = field(default_factory=bytearray)
    lines: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_KEYS, 0))

    def frame(self, f: Frame, lost_before: int = 0, reboot: bool = False,
              late: bool = False, conflict: bool = False) -> None:
        """A valid frame: it must come out as written (``conflict``: its seq was already
        accepted with other bytes; returned, counted in ``seq_conflicts``)."""
        wire = encode_frame(f)
        self.stream += wire
        self.counts["late"] += late
        self.counts["seq_conflicts"] += conflict
        if isinstance(f, UnknownFrame):
            self.counts["unknown_type"] += 1
        else:
            self.counts["frames"] += 1
            self.counts[{RangingRound: "ranging_round", HubStatus: "hub_status",
                         Hello: "hello"}[type(f)]] += 1
            self.lines.append(json.dumps(frame_record(DecodedFrame(f, lost_before, reboot, wire))))
        self.counts["seq_gaps"] += lost_before
        self.counts["hub_reboots"] += reboot

    def repeat(self, wire: bytes) -> None:
        """Wire bytes of a valid frame that is a repeat: counted, never printed, no gap."""
        self.stream += wire
        self.counts["duplicates"] += 1

    def bad(self, wire: bytes, reason: str) -> None:
        """Damaged bytes (with their 0x00) that must cost exactly one ``reason``."""
        self.stream += wire
        self.counts[reason] += 1

    def raw(self, wire: bytes) -> None:
        """Bytes that must cost nothing (keep-alives)."""
        self.stream += wire

    def output(self) -> tuple[bytes, str]:
        self.counts["bytes"] = len(self.stream)
        return bytes(self.stream), "".join(
            line + "\n" for line in [*self.lines, json.dumps({"counters": self.counts})]
        )


def _wire(payload: bytes) -> bytes:
    """A frame with a correct CRC around any payload (valid framing, maybe invalid content)."""
    return cobs.encode(with_crc(payload)) + b"\x00"


def paper_round(seq: int, hub_time: int, rng: random.Random) -> RangingRound:
    """4 anchors, elbow (id 1) and wrist (id 2); one missed blink, timestamps near the wrap."""
    agents = []
    for aid in (1, 2):
        tx = rng.randrange(WRAP40)
        base = (hub_time - 2_000_000 * (3 - aid)) % WRAP40
        rx = tuple((base + rng.randrange(20, 300)) % WRAP40 for _ in range(4))
        q = tuple(rng.randrange(1, 256) for _ in range(4))
        agents.append(AgentBlock(aid, 1, tx, rx, q))
    e = agents[1]
    agents[1] = AgentBlock(e.agent_id, e.flags, e.tx_time, e.rx_times, (*e.qualities[:3], 0))
    return RangingRound(seq, hub_time, 4, tuple(agents))


def big_round(seq: int, hub_time: int, rng: random.Random) -> RangingRound:
    """8 anchors × 16 agents, one agent with tx_time flagged invalid."""
    agents = tuple(
        AgentBlock(
            aid, 0 if aid == 7 else 1, rng.randrange(WRAP40),
            tuple(rng.randrange(WRAP40) for _ in range(8)),
            tuple(rng.randrange(256) for _ in range(8)),
        )
        for aid in range(1, 17)
    )
    return RangingRound(seq, hub_time, 8, agents)


def status(seq: int, hub_time: int) -> HubStatus:
    return HubStatus(seq, hub_time, 4, 0b1011, 1234567, -1250)


def hello(seq: int, hub_time: int) -> Hello:
    return Hello(seq, hub_time, 0xDEADBEEF, 0x0103, 4)


def build() -> dict[str, tuple[bytes, str]]:
    """Every vector by name: (stream bytes, expected decode output)."""
    rng = random.Random(20261213)
    t = WRAP40 - 30_000_000  # close to the wrap: hub_time wraps inside some vectors
    step = 10_000_000_000 % WRAP40
    vectors: dict[str, Vector] = {}

    def vec(name: str) -> Vector:
        vectors[name] = Vector()
        return vectors[name]

    def tick() -> int:
        nonlocal t
        t = (t + step) % WRAP40
        return t

    v = vec("valid_round")
    for s in range(3):
        v.frame(paper_round(s, tick(), rng))

    v = vec("valid_round_8x16")
    v.frame(big_round(65534, tick(), rng))
    v.frame(big_round(65535, tick(), rng))
    v.frame(big_round(0, tick(), rng))  # seq wraps: no gap

    v = vec("valid_status")
    v.frame(status(10, tick()))

    v = vec("valid_hello")
    v.frame(hello(0, tick()))

    v = vec("unknown_type")
    v.frame(paper_round(1, tick(), rng))
    v.frame(UnknownFrame(2, tick(), 0x7F, b"future stuff \x00\x01"))
    v.frame(paper_round(3, tick(), rng))  # the unknown frame's seq counts: no gap

    v = vec("keepalive")
    v.raw(b"\x00\x00")
    v.frame(status(5, tick()))
    v.raw(b"\x00")
    v.frame(status(6, tick()))
    v.raw(b"\x00\x00\x00")

    v = vec("bad_crc")
    v.frame(paper_round(0, tick(), rng))
    good = with_crc(encode_payload(paper_round(1, tick(), rng)))
    v.bad(cobs.encode(good[:-1] + bytes([good[-1] ^ 0x40])) + b"\x00", "crc_error")
    v.frame(paper_round(2, tick(), rng), lost_before=1)

    v = vec("truncated")
    v.frame(hello(0, tick()))
    whole = encode_frame(paper_round(1, tick(), rng))
    # cut in the middle: the remaining bytes still decode as COBS, the CRC cannot match
    n = next(n for n in range(40, 14, -1) if _crc_only(whole[:n]))
    cut = whole[:n]
    v.bad(cut + b"\x00", "crc_error")
    v.frame(paper_round(2, tick(), rng), lost_before=1)
    # a cut that leaves a code byte pointing past the end: a COBS error
    enc = cobs.encode(with_crc(encode_payload(status(3, tick()))))
    v.bad(enc[:1] + bytes([0xF0]) + enc[2:8] + b"\x00", "cobs_error")
    v.frame(status(4, tick()), lost_before=1)

    v = vec("bad_length")
    v.frame(status(0, tick()))
    v.bad(_wire(encode_payload(paper_round(1, tick(), rng)) + b"\x07"), "bad_length")
    v.bad(_wire(encode_payload(status(2, tick()))[:-1]), "bad_length")
    v.bad(_wire(b"\x01\x02\x03"), "bad_length")  # shorter than header + CRC: no seq
    v.frame(status(3, tick()), lost_before=2)

    v = vec("bad_version")
    v.frame(status(0, tick()))
    v.bad(_wire(b"\x02" + encode_payload(status(1, tick()))[1:]), "bad_version")
    v.frame(status(2, tick()), lost_before=1)

    v = vec("bad_field")
    v.frame(hello(0, tick()))
    p = bytearray(encode_payload(status(1, tick())))
    p[9] = 0  # n_anchors 0
    v.bad(_wire(bytes(p)), "bad_field")
    r = paper_round(2, tick(), rng)
    dup = RangingRound(r.seq, r.hub_time, 4, (r.agents[0], r.agents[0]))
    v.bad(_wire(encode_payload(dup)), "bad_field")  # the same agent_id twice
    p = bytearray(encode_payload(r))
    p[10] = 40  # n_agents 40 > 32
    v.bad(_wire(bytes(p)), "bad_field")
    v.frame(status(3, tick()), lost_before=2)

    v = vec("junk")
    v.frame(status(0, tick()))
    v.bad(b"\x05ABC\x00", "cobs_error")  # code byte runs past the end
    v.bad(b"\x01" * 20 + b"\x00", "crc_error")  # decodes to zeros, CRC 0 does not match
    v.bad(b"\xffjunk\x00", "cobs_error")
    v.frame(status(1, tick()))

    v = vec("oversize")
    v.frame(status(0, tick()))
    junk = bytes(rng.randrange(1, 256) for _ in range(MAX_ENCODED + 500))
    v.bad(junk + b"\x00", "oversize")
    v.frame(status(1, tick()))
    # a stream that ends inside a junk run: counted once, as soon as it is too long
    v.bad(bytes(rng.randrange(1, 256) for _ in range(MAX_ENCODED + 1)), "oversize")

    v = vec("seq_gap_reboot")
    v.frame(hello(65533, tick()))
    v.frame(paper_round(65534, tick(), rng))
    v.frame(paper_round(1, tick(), rng), lost_before=2)  # 65535 and 0 lost across the wrap
    v.frame(status(2, tick()))
    t = 123_456  # the hub restarted: seq and hub_time start afresh
    v.frame(hello(0, t), reboot=True)
    v.frame(paper_round(1, tick(), rng))
    v.frame(paper_round(3, tick(), rng), lost_before=1)
    v.frame(hello(4, tick()))  # the periodic HELLO follows: no reboot

    # A capture as the CLI test uses it: mostly good, damaged here and there.
    v = vec("capture")
    v.frame(hello(0, tick()))
    s = 1
    for k in range(40):
        if k % 10 == 9:
            v.frame(status(s, tick()))
        elif k == 7:
            good = with_crc(encode_payload(paper_round(s, tick(), rng)))
            v.bad(cobs.encode(good[:30] + b"\x55" + good[31:]) + b"\x00", "crc_error")
            s += 1
            continue
        elif k == 21:
            whole = encode_frame(paper_round(s, tick(), rng))
            v.bad(whole[:25] + b"\x00", "crc_error" if _crc_only(whole[:25]) else "cobs_error")
            s += 1
            continue
        elif k == 30:
            v.bad(b"\x03\x01\x02\x03noise\x00", "cobs_error")
            v.raw(b"\x00")
        lost = 1 if k in (8, 22) else 0
        if k % 10 != 9:
            v.frame(paper_round(s, tick(), rng), lost_before=lost)
        s += 1

    # Repeats: a hub or USB bridge sends a frame twice, or re-sends a few older ones.
    v = vec("duplicate")
    h0 = hello(0, tick())
    v.frame(h0)
    v.repeat(encode_frame(h0))  # the boot HELLO twice: no reboot
    r1 = paper_round(1, tick(), rng)
    v.frame(r1)
    v.repeat(encode_frame(r1))  # the same round twice: solved once
    v.frame(status(2, tick()))
    r3, r4 = paper_round(3, tick(), rng), paper_round(4, tick(), rng)
    v.frame(r3)
    v.frame(r4)
    v.frame(paper_round(5, tick(), rng))
    v.repeat(encode_frame(r3))  # a bridge re-sends what it buffered
    v.repeat(encode_frame(r4))
    v.frame(paper_round(6, tick(), rng))  # follows 5: no gap
    # the same seq with other contents is no newer round and no repeat: one of the two
    # is not the hub's, so it is returned too (flagged), never counted as a gap
    v.frame(paper_round(6, tick(), rng), conflict=True)
    h7 = hello(7, tick())
    v.frame(h7)  # the periodic HELLO
    v.repeat(encode_frame(h7))
    v.frame(status(8, tick()))
    v.repeat(encode_frame(h7))  # the last HELLO again, byte for byte: a repeat
    r9 = paper_round(9, tick(), rng)
    v.frame(paper_round(10, tick(), rng), lost_before=1)  # 9 overtaken ...
    v.frame(r9, late=True)  # ... arrives late: returned once, in the order received
    v.repeat(encode_frame(r9))
    v.frame(paper_round(11, tick(), rng))
    t = 77_000  # the hub restarts, and again right after its boot HELLO
    v.frame(hello(0, t), reboot=True)
    t = 91_000
    v.frame(hello(0, t), reboot=True)  # seq 0 again, other hub_time: a reboot, no repeat
    v.frame(paper_round(1, tick(), rng))
    return {name: vec.output() for name, vec in vectors.items()}


def _crc_only(enc: bytes) -> bool:
    """True when ``enc`` is valid COBS (so the damage shows up as a CRC error)."""
    try:
        data = cobs.decode(enc)
    except Exception:
        return False
    return len(data) >= 13 and struct.unpack_from("<I", data, len(data) - 4)[0] != zlib.crc32(
        data[:-4]
    )


def main() -> None:
    for name, (stream, expected) in build().items():
        (HERE / f"{name}.bin").write_bytes(stream)
        (HERE / f"{name}.jsonl").write_text(expected)
        print(f"{name}: {len(stream)} bytes, {expected.count(chr(10)) - 1} frames")


if __name__ == "__main__":
    main()
