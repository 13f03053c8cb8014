"""A round as Foxglove messages: the skeleton scene, per-limb frames, the pose and status.

One module for both Foxglove edges: ``replay --output x.mcap`` (:func:`open_mcap_sink`)
and ``run --foxglove`` (:func:`start_live_server`). Everything is built from the typed
:class:`~gateway.result.RoundResult` and the body; only the pose and status channels
carry the JSON text the Zenoh side publishes (so a session shows the same fields as
``uwb/<id>/pose``). Channels, with ``<id>`` the gateway id (``docs/foxglove.md``):

* ``/uwb/<id>/scene`` — ``foxglove.SceneUpdate``: anchors, fixed joints, limbs (lines
  from each agent's parent to the agent) and agents (spheres 2·position_std across);
* ``/uwb/<id>/transforms`` — ``foxglove.FrameTransforms``: ``<id>/body`` → ``<id>/<agent>``
  per valid agent, a limb frame at the limb's proximal end with +z along the limb
  (the agent sits at z = length);
* ``/uwb/<id>/pose`` — JSON, schema ``uwb.Pose``: the ``uwb/<id>/pose`` text;
* ``/uwb/<id>/status`` — JSON, schema ``uwb.Status``: the status text.

Positions are metres in the body frame (``docs/body.md``); times are Unix nanoseconds.

This module imports ``foxglove`` (the optional extra ``uwb-gateway[foxglove]``); the
commands import it lazily through :func:`gateway.cli.replay.import_foxglove_out`, which
names the extra when it is missing.
"""

from __future__ import annotations

import math
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from gateway.errors import GatewayError
from gateway.result import RoundResult
from solver.body import Body

#: Diameter of anchor and joint spheres, m (fixed points: their size means nothing).
FIXED_POINT_SIZE_M = 0.03
#: Smallest agent sphere, m: a converged agent's 2σ is millimetres, invisible at body scale.
MIN_AGENT_SIZE_M = 0.01
#: Thickness of the limb lines, m.
LIMB_THICKNESS_M = 0.008

_ANCHOR = Color(r=0.55, g=0.55, b=0.6, a=1.0)
_JOINT = Color(r=0.2, g=0.45, b=0.9, a=1.0)
_LIMB = Color(r=0.85, g=0.85, b=0.85, a=1.0)
_AGENT = Color(r=1.0, g=0.55, b=0.1, a=0.8)
_AGENT_INVALID = Color(r=0.9, g=0.1, b=0.1, a=0.35)
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

#: JSON schemas of the JSON channels: only a title (Foxglove shows it as the schema
#: name) and where the fields are documented; the fields themselves are the Zenoh API's.
POSE_SCHEMA = {"title": "uwb.Pose", "type": "object",
               "description": "uwb/<id>/pose, see docs/zenoh-api.md"}
STATUS_SCHEMA = {"title": "uwb.Status", "type": "object",
                 "description": "uwb/<id>/status, see docs/zenoh-api.md"}


def topics(gateway_id: str) -> dict[str, str]:
    """The topic of each channel, by kind: ``scene``, ``transforms``, ``pose``, ``status``."""
    base = f"/uwb/{gateway_id}"
    return {k: f"{base}/{k}" for k in ("scene", "transforms", "pose", "status")}


def _timestamp(time_ns: int) -> Timestamp:
    sec, nsec = divmod(time_ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def _limb_rotation(azimuth: float, polar: float) -> Quaternion:
    """The rotation taking +z onto the limb direction u(θ, φ) = [cos θ sin φ, sin θ sin φ,
    cos φ] (``docs/body.md``): Rz(θ)·Ry(φ), as a unit quaternion."""
    ch, sh = math.cos(azimuth / 2), math.sin(azimuth / 2)
    cp, sp = math.cos(polar / 2), math.sin(polar / 2)
    # (ch + sh·k)(cp + sp·j) = ch·cp + ch·sp·j + sh·cp·k − sh·sp·i
    return Quaternion(x=-sh * sp, y=ch * sp, z=sh * cp, w=ch * cp)


class FoxgloveOut:
    """The Foxglove channels of one gateway on one SDK context, and the messages of a
    round.

    Args:
        body: the body (anchors, joints, agents and their parents, in body order).
        gateway_id: names the topics and frames.
        context: the SDK context the channels belong to (its sinks — an MCAP writer, a
            WebSocket server — receive what is logged); a fresh one by default.
    """

    def __init__(self, body: Body, gateway_id: str,
                 context: foxglove.Context | None = None) -> None:
        self.body = body
        self.gateway_id = gateway_id
        self.context = context if context is not None else foxglove.Context()
        self.topics = topics(gateway_id)
        #: The root frame (the body frame) and each agent's limb frame.
        self.body_frame = f"{gateway_id}/body"
        self.limb_frames = tuple(f"{gateway_id}/{a}" for a in body.agent_names)
        ctx = self.context
        self.scene_channel = SceneUpdateChannel(self.topics["scene"], context=ctx)
        self.transforms_channel = FrameTransformsChannel(self.topics["transforms"], context=ctx)
        self.pose_channel = foxglove.Channel(self.topics["pose"], schema=POSE_SCHEMA,
                                             context=ctx)
        self.status_channel = foxglove.Channel(self.topics["status"], schema=STATUS_SCHEMA,
                                               context=ctx)
        # The fixed points never move: their primitives are built once and reused.
        self._fixed = [
            *(SpherePrimitive(pose=self._at(p), size=self._size(FIXED_POINT_SIZE_M),
                              color=_ANCHOR) for p in body.anchor_positions.tolist()),
            *(SpherePrimitive(pose=self._at(j.position_m), size=self._size(FIXED_POINT_SIZE_M),
                              color=_JOINT) for j in body.joints),
        ]
        self._parents = body.parent_index.tolist()
        self._bases = body.base_points.tolist()
        self._lengths = body.lengths.tolist()

    @staticmethod
    def _at(p: tuple[float, float, float] | list[float]) -> Pose:
        return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=_IDENTITY)

    @staticmethod
    def _size(d: float) -> Vector3:
        return Vector3(x=d, y=d, z=d)

    # --- messages -----------------------------------------------------------------------
    def _proximal(self, k: int, pos: list[list[float]]) -> list[float]:
        """Where agent k's limb starts: its fixed joint, or its parent agent's position."""
        p = self._parents[k]
        return self._bases[k] if p < 0 else pos[p]

    def scene(self, result: RoundResult, time_ns: int) -> SceneUpdate:
        """The skeleton of a round: one entity ``skeleton`` in the body frame holding the
        fixed points, the limbs whose ends are finite and the agents' spheres (diameter
        2·position_std, at least :data:`MIN_AGENT_SIZE_M`; red and faint when not
        valid)."""
        sol = result.solution
        pos = np.asarray(sol.positions_m, dtype=np.float64).tolist()
        valid = np.asarray(sol.valid, dtype=bool).tolist()
        std = result.position_std_m()
        isfinite = math.isfinite
        spheres = list(self._fixed)
        limb_points: list[Point3] = []
        for k, (p, v, sd) in enumerate(zip(pos, valid, std, strict=True)):
            if not all(isfinite(x) for x in p):
                continue
            d = 2.0 * sd if isfinite(sd) else 0.0
            spheres.append(SpherePrimitive(pose=self._at(p),
                                           size=self._size(max(d, MIN_AGENT_SIZE_M)),
                                           color=_AGENT if v else _AGENT_INVALID))
            q = self._proximal(k, pos)
            if all(isfinite(x) for x in q):
                limb_points.append(Point3(x=q[0], y=q[1], z=q[2]))
                limb_points.append(Point3(x=p[0], y=p[1], z=p[2]))
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._at((0, 0, 0)),
                               thickness=LIMB_THICKNESS_M, points=limb_points, color=_LIMB)]
        entity = SceneEntity(timestamp=_timestamp(time_ns), frame_id=self.body_frame,
                             id="skeleton", spheres=spheres, lines=lines)
        return SceneUpdate(entities=[entity])

    def transforms(self, result: RoundResult, time_ns: int) -> FrameTransforms:
        """Body frame → each valid agent's limb frame: translation the limb's proximal
        end, rotation +z onto the limb (agents with non-finite angles are left out)."""
        sol = result.solution
        pos = np.asarray(sol.positions_m, dtype=np.float64).tolist()
        az = np.asarray(sol.angles.azimuth, dtype=np.float64).tolist()
        po = np.asarray(sol.angles.polar, dtype=np.float64).tolist()
        valid = np.asarray(sol.valid, dtype=bool).tolist()
        ts = _timestamp(time_ns)
        isfinite = math.isfinite
        out = []
        for k, (a, b, v) in enumerate(zip(az, po, valid, strict=True)):
            q = self._proximal(k, pos)
            if not (v and isfinite(a) and isfinite(b) and all(isfinite(x) for x in q)):
                continue
            out.append(FrameTransform(timestamp=ts, parent_frame_id=self.body_frame,
                                      child_frame_id=self.limb_frames[k],
                                      translation=Vector3(x=q[0], y=q[1], z=q[2]),
                                      rotation=_limb_rotation(a, b)))
        return FrameTransforms(transforms=out)

    # --- logging ------------------------------------------------------------------------
    def log_round(self, result: RoundResult, pose_json: str | None, time_ns: int) -> None:
        """Log a round on every channel that has a sink (none: nothing is built).

        Args:
            result: the round.
            pose_json: its ``uwb/<id>/pose`` text; None leaves the pose channel out.
            time_ns: the messages' log time and timestamps, Unix ns.
        """
        if self.scene_channel.has_sinks():
            self.scene_channel.log(self.scene(result, time_ns), log_time=time_ns)
        if self.transforms_channel.has_sinks():
            self.transforms_channel.log(self.transforms(result, time_ns), log_time=time_ns)
        if pose_json is not None and self.pose_channel.has_sinks():
            self.pose_channel.log(pose_json, log_time=time_ns)

    def log_status(self, status_json: str, time_ns: int) -> None:
        """Log a status text (``uwb/<id>/status`` JSON) at ``time_ns`` (Unix ns)."""
        self.status_channel.log(status_json, log_time=time_ns)

    def close(self) -> None:
        """Close the channels (a live server unadvertises them)."""
        for ch in (self.scene_channel, self.transforms_channel, self.pose_channel,
                   self.status_channel):
            ch.close()


def open_mcap_sink(path: str | Path, out: FoxgloveOut) -> foxglove.mcap.MCAPWriter:
    """An MCAP writer at ``path`` (replaced if it exists) receiving ``out``'s channels;
    close it to finish the file.

    Raises:
        OSError: the file cannot be created (the SDK's own error, re-raised as one).
    """
    try:
        return foxglove.open_mcap(path, allow_overwrite=True, context=out.context)
    except Exception as exc:  # the SDK raises its own FoxgloveError
        raise OSError(f"{path}: cannot write MCAP: {exc}") from exc


def start_live_server(out: FoxgloveOut, host: str, port: int
                      ) -> foxglove.websocket.WebSocketServer:
    """Serve ``out``'s channels on a Foxglove WebSocket at ``host:port`` (port 0: any
    free one; ``server.port`` tells). Stop it with ``server.stop()``.

    Raises:
        GatewayError: the server cannot bind.
    """
    try:
        return foxglove.start_server(name=f"uwb-gateway {out.gateway_id}", host=host,
                                     port=port, context=out.context)
    except Exception as exc:
        raise GatewayError(f"--foxglove {host}:{port}: cannot start the server: {exc}"
                           ) from exc


class HubClock:
    """Log times for a replay, Unix ns: the rounds' hub time from a start time, so an MCAP
    plays back at the pace it was recorded however fast the replay ran. A hub time going
    back (a hub reboot) continues one period after the previous round instead.

    Args:
        start_unix_s: the log time of the first round, s.
    """

    def __init__(self, start_unix_s: float) -> None:
        self._start_ns = round(start_unix_s * 1e9)
        self._base_ns: int | None = None  # log time of hub time 0 in the current epoch
        self._last_ns: int | None = None
        self._last_step_ns = 1_000_000

    def time_ns(self, hub_time_s: float) -> int:
        """The log time of a round of hub time ``hub_time_s``, Unix ns (strictly
        increasing)."""
        hub_ns = round(hub_time_s * 1e9)
        if self._base_ns is None:
            self._base_ns = self._start_ns - hub_ns
        t = self._base_ns + hub_ns
        last = self._last_ns
        if last is not None:
            if t <= last:
                t = last + self._last_step_ns
                self._base_ns = t - hub_ns
            else:
                self._last_step_ns = t - last
        self._last_ns = t
        return t
