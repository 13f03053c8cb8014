"""Decoded frames and pseudo-ranges as plain JSON-ready records.

Every field under its name in the protocol spec (``shared/hub-protocol.md``), timestamps
as integer ticks; used by ``uwb-gateway decode`` and the test vectors.
"""

from __future__ import annotations

import math
from typing import Any

from drivers.decoder import DecodedFrame
from drivers.protocol import FrameType, Hello, HubStatus, RangingRound
from drivers.ranges import RoundRanges


def frame_record(df: DecodedFrame, *, raw: bool = False) -> dict[str, Any]:
    """The JSON object of one decoded frame (field names as in the protocol spec)."""
    f = df.frame
    rec: dict[str, Any] = {
        "version": f.version,
        "type": int(f.type),
        "type_name": FrameType(f.type).name,
        "seq": f.seq,
        "hub_time": f.hub_time,
    }
    if isinstance(f, RangingRound):
        rec["n_anchors"] = f.n_anchors
        rec["n_agents"] = f.n_agents
        rec["agents"] = [
            {
                "agent_id": a.agent_id,
                "flags": a.flags,
                "tx_time": a.tx_time,
                "rx": [
                    {"rx_time": t, "quality": q}
                    for t, q in zip(a.rx_times, a.qualities, strict=True)
                ],
            }
            for a in f.agents
        ]
    elif isinstance(f, HubStatus):
        rec["n_anchors"] = f.n_anchors
        rec["anchor_ok"] = f.anchor_ok
        rec["blinks_lost"] = f.blinks_lost
        rec["temperature"] = f.temperature
    elif isinstance(f, Hello):
        rec["hub_serial"] = f.hub_serial
        rec["firmware_version"] = f.firmware_version
        rec["n_anchors"] = f.n_anchors
    rec["lost_before"] = df.lost_before
    rec["reboot"] = df.reboot
    if raw:
        rec["raw"] = df.raw.hex()
    return rec


def ranges_record(rr: RoundRanges) -> dict[str, Any]:
    """The JSON object of one round's pseudo-ranges (NaN as null)."""

    def num(v: float) -> float | None:
        return None if math.isnan(v) else round(float(v), 6)

    return {
        "hub_time_s": round(rr.hub_time_s, 9),
        "agent_ids": list(rr.agent_ids),
        "groups": list(rr.groups),
        "ranges_m": [[num(v) for v in row] for row in rr.ranges_m.tolist()],
        "clocks": {
            g: {"rate_ppm": round(c.rate_ppm, 4), "locked": c.locked}
            for g, c in rr.clocks.items()
        },
        "unknown_agents": list(rr.unknown_agents),
    }
