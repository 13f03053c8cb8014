"""The wire format of poses: a :class:`~gateway.result.RoundResult` as JSON.

This is one of the gateway's two edges (the other is the serial side): the loop and
``replay --output`` hand a typed result and the delivery's timings to
:class:`PoseEncoder` and get back the text of ``uwb/<id>/pose`` and of each wanted
``uwb/<id>/agent/<name>/position`` (schemas in ``docs/zenoh-api.md``). NaN and infinite
values are written as null.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from gateway.result import RoundResult
from solver.body import Body

#: One encoder for every message: ``json.dumps`` with options builds a new one per call.
# orjson: the same compact text as json's C encoder, byte for byte on our messages, in
# 1.3 µs instead of 12.5 µs per pose (the pose is encoded every round). Non-string keys
# become strings, as with json (0.4 µs of that).
_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def dumps(obj: Any) -> str:
    """Compact JSON for the wire (UTF-8 text). NaN and infinities, which JSON cannot
    express, become null (callers map them to null themselves where it matters).

    Raises:
        TypeError: ``obj`` holds something JSON cannot express.
    """
    try:
        return orjson.dumps(obj, option=_OPTIONS).decode()
    except orjson.JSONEncodeError as exc:  # a TypeError subclass; keep the message
        raise TypeError(f"cannot encode as JSON: {exc}") from exc


def _num(x: float) -> float | None:
    """A float for JSON: NaN and infinities become null."""
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class Delivery:
    """How a round reached the publisher: the edge's own figures.

    Attributes:
        skipped: rounds the hand-off has skipped so far (0 in a replay).
        latency_us: receipt of the frame to encoding of its pose, µs.
        wait_us: time the round waited for the loop, µs (None: not measured, replay).
    """

    skipped: int
    latency_us: float
    wait_us: float | None = None


#: The per-agent fields repeated in the agent's own position message.
_AGENT_FIELDS = ("id", "name", "position", "azimuth", "polar", "valid")
#: ... and those of the tracker, when it is on.
_TRACK_FIELDS = ("position_std", "track", "coasting")


class PoseEncoder:
    """Builds the pose and per-agent messages of one gateway.

    Args:
        body: the body (agent radio ids and names, in body order).
        gateway_id: the ``gateway`` field of every message.
    """

    def __init__(self, body: Body, gateway_id: str) -> None:
        self.gateway_id = gateway_id
        self._ids = body.radio_ids
        self._names = body.agent_names

    def pose(self, result: RoundResult, delivery: Delivery) -> dict[str, Any]:
        """The ``uwb/<id>/pose`` sample as plain data."""
        sol = result.solution
        agents = self._agents(result)
        pose: dict[str, Any] = {
            "gateway": self.gateway_id,
            "seq": int(result.seq),
            "hub_time": float(result.hub_time_s),
            "time": float(result.received_unix_s),
            "agents": agents,
            "offsets": {g: _num(float(v)) for g, v in sol.offsets_m.items()},
            "iterations": int(sol.iterations),
            "converged": bool(sol.converged),
            "status": str(sol.status),
            "residual_rms": _num(float(sol.residual_rms_m)),
            "chi2_per_dof": _num(float(sol.chi2_per_dof)),
            "warm_start": result.warm_start,
            "solve_us": round(result.solve_s * 1e6, 1),
            "skipped": delivery.skipped,
        }
        if delivery.wait_us is not None:
            pose["wait_us"] = round(delivery.wait_us, 1)
        pose["latency_us"] = round(delivery.latency_us, 1)
        return pose

    def encode(self, result: RoundResult, delivery: Delivery,
               agent_wanted: Callable[[str], bool] | None = None
               ) -> tuple[str, dict[str, str]]:
        """The pose's JSON text, and the position message's text of every agent for
        which ``agent_wanted(name)`` is true (none when it is None)."""
        pose = self.pose(result, delivery)
        if agent_wanted is None:
            return dumps(pose), {}
        head = {k: pose[k] for k in ("gateway", "seq", "hub_time", "time")}
        per_agent = {}
        for a in pose["agents"]:
            if agent_wanted(a["name"]):
                msg = {**head, **{k: a[k] for k in _AGENT_FIELDS}}
                if "track" in a:
                    msg.update({k: a[k] for k in _TRACK_FIELDS})
                per_agent[a["name"]] = dumps(msg)
        return dumps(pose), per_agent

    def _agents(self, result: RoundResult) -> list[dict[str, Any]]:
        # This runs per round: one conversion to Python floats per array (not per
        # element), then plain loops; numpy calls on 2-16 agents cost more in overhead
        # than work.
        sol = result.solution
        pos = np.asarray(sol.positions_m, dtype=np.float64).tolist()
        az = np.asarray(sol.angles.azimuth, dtype=np.float64).tolist()
        po = np.asarray(sol.angles.polar, dtype=np.float64).tolist()
        valid = np.asarray(sol.valid, dtype=bool).tolist()
        std = result.position_std_m()
        isfinite = math.isfinite
        agents = [
            {
                "id": rid,
                "name": name,
                "position": [x if isfinite(x) else None for x in pk],
                "azimuth": a if isfinite(a) else None,
                "polar": b if isfinite(b) else None,
                "valid": v,
                "position_std": sd if isfinite(sd) else None,
            }
            for rid, name, pk, a, b, v, sd in zip(self._ids, self._names, pos, az, po, valid,
                                                   std, strict=True)
        ]
        tr = result.track
        if tr is not None:
            self._add_track(agents, result)
        return agents

    @staticmethod
    def _add_track(agents: list[dict[str, Any]], result: RoundResult) -> None:
        """The tracker's per-agent fields: the full position covariance, the track's
        state, coasting, the ranges it used, and the single-round solve as ``raw``."""
        tr = result.track
        assert tr is not None
        raw = tr.raw
        rpos = np.asarray(raw.positions_m, dtype=np.float64).tolist()
        rvalid = np.asarray(raw.valid, dtype=bool).tolist()
        rres = tr.raw_residual_m.tolist()
        cov = np.asarray(result.solution.covariance_m2, dtype=np.float64).tolist()
        coasting = tr.coasting.tolist()
        used = tr.ranges_used.tolist()
        rejected = tr.ranges_rejected.tolist()
        isfinite = math.isfinite
        for agent, pk, v, res, ck, co, n_used, n_rej, st in zip(
                agents, rpos, rvalid, rres, cov, coasting, used, rejected, tr.state,
                strict=True):
            agent["position_cov"] = ([[x if isfinite(x) else None for x in row] for row in ck]
                                     if st != "none" else None)
            agent["track"] = st
            agent["coasting"] = co
            agent["ranges_used"] = n_used
            agent["ranges_rejected"] = n_rej
            agent["raw"] = {"position": [x if isfinite(x) else None for x in pk],
                            "valid": v, "residual": res if isfinite(res) else None}

