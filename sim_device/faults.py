"""Link and hub faults, each opt-in with a rate (probability per frame) or a schedule.

Per-frame faults (:data:`FRAME_FAULTS`) damage or reorder the bytes of one frame that
the hub sent (its seq is used up either way, so the decoder sees a seq gap for every
frame that does not arrive whole):

* ``flip_bits``: one bit of one encoded byte is inverted (never into 0x00, so the
  frame stays one frame): the decoder files it under ``crc_error`` or ``cobs_error``.
* ``drop_bytes``: one encoded byte (not the delimiter) is lost.
* ``insert_bytes``: one random non-zero byte is inserted into the frame.
* ``truncate``: the frame is cut short; the delimiter still follows.
* ``lose_frames``: the frame is not delivered at all (a clean seq gap).
* ``duplicate``: the frame is delivered twice.
* ``late_burst``: this frame and the next ``late_burst_frames − 1`` are held back and
  delivered together with the last of them (several frames at once).

Stream faults (:data:`STREAM_FAULTS`) add bytes before a frame:

* ``garbage``: a burst of random bytes (zeros included) ending in 0x00, so the
  following frame is intact; the decoder counts some errors and loses no frame.
* ``oversize``: a run of more than MAX_ENCODED non-zero bytes then 0x00: ``oversize``.
* ``unknown_type``: a valid frame of an unknown type (0x40..0xFE): ``unknown_type``.
  The hub builds it with its own seq number, as a newer firmware would.

Hub events (scheduled in seconds of simulation time): ``reboot_at`` (seq and the
anchors' clock restart, a HELLO follows) and ``unplug_at`` with ``unplug_for_s`` (the
link disappears and returns; the hub keeps running and its frames meanwhile are
lost, or, with ``unplug_reboots``, the hub restarts when it is plugged back in).

All randomness comes from one seeded generator, separate from the physics, so
switching a fault on does not change the measurements.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from drivers.protocol import MAX_ENCODED
from sim_device.errors import ConfigError

FRAME_FAULTS = ("flip_bits", "drop_bytes", "insert_bytes", "truncate", "lose_frames",
                "duplicate", "late_burst")
STREAM_FAULTS = ("garbage", "oversize", "unknown_type")
ALL_FAULTS = FRAME_FAULTS + STREAM_FAULTS
#: One line per fault for ``--help``.
FAULT_HELP = {
    "flip_bits": "flip one bit of a frame (decoder: crc_error or cobs_error)",
    "drop_bytes": "lose one byte of a frame",
    "insert_bytes": "insert one random byte into a frame",
    "truncate": "cut a frame short",
    "lose_frames": "lose a whole frame (decoder: seq_gaps)",
    "duplicate": "send a frame twice",
    "late_burst": "hold frames back and send several at once (--late-burst-frames)",
    "garbage": "a burst of random bytes between frames",
    "oversize": "a run of junk longer than any frame (decoder: oversize)",
    "unknown_type": "a valid frame of an unknown type (decoder: unknown_type)",
}


@dataclass(frozen=True)
class FaultConfig:
    """Which faults happen, how often, and when.

    ``rates``: fault name → probability per frame (0..1). ``at``: one-shot faults as
    (name, t_s): applied to the first frame made at or after t_s (simulation seconds).
    ``reboot_at`` / ``unplug_at``: times (s) of hub reboots and unplugs;
    ``unplug_for_s``: how long the link stays away (s); ``reboot_gap_s``: how long a
    rebooting hub is silent (s).

    Raises:
        ConfigError: unknown fault name, rate outside 0..1, negative time.
    """

    rates: Mapping[str, float] = field(default_factory=dict)
    at: tuple[tuple[str, float], ...] = ()
    reboot_at: tuple[float, ...] = ()
    unplug_at: tuple[float, ...] = ()
    unplug_for_s: float = 2.0
    unplug_reboots: bool = False
    reboot_gap_s: float = 0.5
    late_burst_frames: int = 5
    garbage_len: tuple[int, int] = (8, 64)

    def __post_init__(self) -> None:
        for name, rate in self.rates.items():
            if name not in ALL_FAULTS:
                raise ConfigError(f"fault {name!r} unknown; choose one of {', '.join(ALL_FAULTS)}")
            if not (math.isfinite(rate) and 0.0 <= rate <= 1.0):
                raise ConfigError(f"fault {name}: rate {rate} must be a probability in 0..1")
        for name, t in self.at:
            if name not in ALL_FAULTS:
                raise ConfigError(f"fault {name!r} unknown; choose one of {', '.join(ALL_FAULTS)}")
            if not (math.isfinite(t) and t >= 0):
                raise ConfigError(f"fault {name}@{t}: time must be >= 0 s")
        for what, times in (("reboot_at", self.reboot_at), ("unplug_at", self.unplug_at)):
            for t in times:
                if not (math.isfinite(t) and t >= 0):
                    raise ConfigError(f"{what}: {t} must be a time >= 0 s")
        for what, v in (("unplug_for_s", self.unplug_for_s), ("reboot_gap_s", self.reboot_gap_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{what}: {v} must be a duration >= 0 s")
        if not 2 <= self.late_burst_frames <= 1000:
            raise ConfigError(f"late_burst_frames: {self.late_burst_frames} must be 2..1000")
        lo, hi = self.garbage_len
        if not 1 <= lo <= hi <= 100_000:
            raise ConfigError(f"garbage_len: {self.garbage_len} must be 1 <= low <= high")

    @property
    def any_byte_faults(self) -> bool:
        """True when any per-frame or stream fault can happen."""
        return any(r > 0 for r in self.rates.values()) or bool(self.at)


@dataclass
class FrameFaults:
    """What the injector decided for one frame (see :meth:`FaultInjector.decide`)."""

    kinds: list[str]  # per-frame faults applied to this frame
    stream: list[str]  # stream faults inserted before it
    before: list[bytes]  # garbage / oversize bytes to send before the frame
    unknown_type: bool  # insert an unknown-type frame before this one


class FaultInjector:
    """Applies a :class:`FaultConfig` frame by frame with its own generator."""

    def __init__(self, config: FaultConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self._pending = sorted(((t, name) for name, t in config.at), key=lambda x: x[0])
        self._held: list[bytes] = []
        self._hold_left = 0

    def _fires(self, name: str, due: set[str]) -> bool:
        if name in due:
            return True
        rate = self.config.rates.get(name, 0.0)
        return rate > 0.0 and bool(self.rng.random() < rate)

    def decide(self, t_s: float) -> FrameFaults:
        """Faults for the next frame, made at simulation time ``t_s`` (s)."""
        due: set[str] = set()
        while self._pending and self._pending[0][0] <= t_s:
            due.add(self._pending.pop(0)[1])
        kinds = [k for k in ALL_FAULTS if self._fires(k, due)]
        before: list[bytes] = []
        if "garbage" in kinds:
            lo, hi = self.config.garbage_len
            n = int(self.rng.integers(lo, hi + 1))
            before.append(self.rng.integers(0, 256, size=n, dtype=np.uint8).tobytes() + b"\x00")
        if "oversize" in kinds:
            n = MAX_ENCODED + 1 + int(self.rng.integers(0, 512))
            before.append(self.rng.integers(1, 256, size=n, dtype=np.uint8).tobytes() + b"\x00")
        return FrameFaults(kinds=[k for k in kinds if k in FRAME_FAULTS],
                           stream=[k for k in kinds if k in STREAM_FAULTS], before=before,
                           unknown_type="unknown_type" in kinds)

    def unknown_body(self) -> tuple[int, bytes]:
        """Type byte (0x40..0xFE) and body bytes of an unknown-type frame."""
        ftype = int(self.rng.integers(0x40, 0xFF))
        body = self.rng.integers(0, 256, size=int(self.rng.integers(0, 33)),
                                 dtype=np.uint8).tobytes()
        return ftype, body

    def damage(self, wire: bytes, kinds: list[str]) -> list[bytes]:
        """The byte chunks to deliver now for one encoded frame ``wire`` (incl. 0x00).

        Returns an empty list when the frame is lost or held back for a late burst.
        """
        rng = self.rng
        if "lose_frames" in kinds:
            out: list[bytes] = []
        else:
            body = bytearray(wire[:-1])
            if "flip_bits" in kinds and body:
                k = int(rng.integers(0, len(body)))
                bits = [b for b in range(8) if body[k] ^ (1 << b)]
                body[k] ^= 1 << bits[int(rng.integers(0, len(bits)))]
            if "drop_bytes" in kinds and len(body) > 1:
                del body[int(rng.integers(0, len(body)))]
            if "insert_bytes" in kinds:
                body.insert(int(rng.integers(0, len(body) + 1)), int(rng.integers(1, 256)))
            if "truncate" in kinds and len(body) > 1:
                body = body[: int(rng.integers(1, len(body)))]
            frame = bytes(body) + b"\x00"
            out = [frame, frame] if "duplicate" in kinds else [frame]
        if "late_burst" in kinds and self._hold_left == 0:
            self._hold_left = self.config.late_burst_frames
        if self._hold_left > 0:
            self._held.extend(out)
            self._hold_left -= 1
            if self._hold_left > 0:
                return []
            out, self._held = self._held, []
        return out

    def flush(self) -> list[bytes]:
        """Frames still held back for a late burst (delivered at the end of a run)."""
        out, self._held, self._hold_left = self._held, [], 0
        return out
