"""A Zenoh client that shows live poses and health, optionally against ground truth.

:class:`Watcher` subscribes (:func:`gateway.client.subscribe`) to ``uwb/<id>/pose``,
``uwb/<id>/status`` and the liveliness tokens ``uwb/<id>`` (``id`` may be ``*``). Every
sample is validated there: a malformed or forged one is counted and skipped, so no peer
can stop the watcher. Zenoh callbacks only put samples into a queue; the watcher's own
loop folds them into per-gateway state and redraws the terminal a few times a second.
With a truth file (the simulator's ``--truth`` JSON lines, read as it grows) each pose
is matched by seq and its error shown, and the summary gives the RMSE per agent.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from gateway.client import AgentPose, Pose, Status, key_gateway, subscribe
from gateway.stats import SlidingWindow
from gateway.zenoh_io import PREFIX, client_config

#: How long a pose waits for its truth line before it counts as unmatched, s.
MATCH_WAIT_S = 5.0


class TruthTail:
    """Reads a truth file (JSON lines with ``seq`` and ``agents[].position_m``) as it grows.

    Keeps the latest ``keep`` rounds by seq (seq wraps at 65536 and restarts at a hub
    reboot, so only recent lines are meaningful for matching).
    """

    def __init__(self, path: str | Path, keep: int = 20000) -> None:
        self.path = Path(path)
        self._fh: TextIO | None = None
        self._partial = ""
        self._by_seq: OrderedDict[int, dict[str, list[float]]] = OrderedDict()
        self._keep = keep
        self.lines = 0

    def poll(self) -> None:
        """Read whatever was appended since the last call."""
        if self._fh is None:
            try:
                self._fh = open(self.path, encoding="utf-8")  # noqa: SIM115 - tailed
            except OSError:
                return
        data = self._fh.read()
        if not data:
            return
        data = self._partial + data
        lines = data.split("\n")
        self._partial = lines.pop()
        for line in lines:
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                seq = int(d["seq"])
                pos = {a["name"]: a["position_m"] for a in d["agents"]}
            except (ValueError, KeyError, TypeError):
                continue
            self.lines += 1
            self._by_seq[seq] = pos
            self._by_seq.move_to_end(seq)
            while len(self._by_seq) > self._keep:
                self._by_seq.popitem(last=False)

    def get(self, seq: int) -> dict[str, list[float]] | None:
        """True positions (m) by agent name for a seq, if read."""
        return self._by_seq.get(seq)

    def close(self) -> None:
        """Close the file."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


@dataclass
class AgentTrack:
    """Per-agent running state."""

    position: tuple[float, float, float] | None = None
    valid: bool = False
    error_m: float | None = None
    sq_sum: float = 0.0
    n_err: int = 0
    n_valid: int = 0
    n: int = 0
    raw_sq_sum: float = 0.0  # of the single-round solve (``raw``), with the tracker on
    n_raw: int = 0

    @property
    def rmse_m(self) -> float | None:
        """RMSE against truth over the matched valid poses, metres."""
        return math.sqrt(self.sq_sum / self.n_err) if self.n_err else None

    @property
    def raw_rmse_m(self) -> float | None:
        """RMSE against truth of the single-round solve (the pose's ``raw``) over the
        same rounds, metres (None: the gateway publishes none, tracker off)."""
        return math.sqrt(self.raw_sq_sum / self.n_raw) if self.n_raw else None


@dataclass
class GatewayView:
    """What the watcher knows about one gateway."""

    gateway: str
    alive: bool = False
    poses: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    converged: int = 0
    first_t: float | None = None
    last_t: float | None = None
    agents: dict[str, AgentTrack] = field(default_factory=dict)
    latency_us: SlidingWindow = field(default_factory=lambda: SlidingWindow(100_000))
    iterations: SlidingWindow = field(default_factory=lambda: SlidingWindow(100_000))
    status: Status | None = None
    unmatched: int = 0

    def rate_hz(self) -> float | None:
        """Pose rate over the watch, Hz."""
        if self.first_t is None or self.last_t is None or self.last_t <= self.first_t:
            return None
        return (self.poses - 1) / (self.last_t - self.first_t)


class Watcher:
    """Subscribe and keep per-gateway state.

    Args:
        gateway_id: which gateway (``*`` = all).
        connect, listen, mode: the Zenoh session (multicast scouting is always off).
        truth: optional truth file to compare against.

    Raises:
        gateway.errors.ZenohError: the session cannot be opened.
    """

    def __init__(self, gateway_id: str = "*", *, connect: list[str] | None = None,
                 listen: list[str] | None = None, mode: str = "peer",
                 truth: str | Path | None = None) -> None:
        self.gateway_id = gateway_id
        self._q: queue.Queue[tuple[str, Pose | Status | bool]] = queue.Queue()
        conf = client_config(mode=mode, connect=connect or [], listen=listen or [],
                             shared_memory=False)
        # Zenoh threads: enqueue and return.
        self.subscription = subscribe(
            gateway_id, lambda key, pose: self._q.put((key, pose)),
            on_status=lambda key, st: self._q.put((key, st)),
            on_liveliness=lambda key, alive: self._q.put((key, alive)), config=conf)
        self.views: dict[str, GatewayView] = {}
        self.truth = TruthTail(truth) if truth is not None else None
        self._pending: list[tuple[float, GatewayView, int, tuple[AgentPose, ...]]] = []
        self.started = time.monotonic()

    @property
    def malformed(self) -> int:
        """Samples refused so far because they did not follow the schema."""
        return self.subscription.counts.malformed

    def _view(self, gid: str) -> GatewayView:
        v = self.views.get(gid)
        if v is None:
            v = self.views[gid] = GatewayView(gid)
        return v

    def pump(self, timeout_s: float = 0.0) -> int:
        """Fold queued samples into the views; returns how many were handled."""
        if self.truth is not None:
            self.truth.poll()
            self._match_pending()
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                left = deadline - time.monotonic()
                key, item = (self._q.get(timeout=left) if left > 0 and n == 0
                             else self._q.get_nowait())
            except queue.Empty:
                return n
            n += 1
            view = self._view(key_gateway(key))
            if isinstance(item, bool):
                view.alive = item
            elif isinstance(item, Status):
                view.status = item
            else:
                self._pose(view, item)

    def _pose(self, v: GatewayView, pose: Pose) -> None:
        now = time.monotonic()
        v.poses += 1
        v.alive = True
        seq = pose.seq
        if v.first_seq is None:
            v.first_seq = seq
            v.first_t = now
        v.last_seq = seq
        v.last_t = now
        v.converged += pose.converged
        if pose.latency_us is not None:
            v.latency_us.add(pose.latency_us)
        v.iterations.add(float(pose.iterations))
        for a in pose.agents:
            tr = v.agents.setdefault(a.name, AgentTrack())
            tr.n += 1
            tr.position = a.position_m
            tr.valid = a.valid
            if tr.valid:
                tr.n_valid += 1
        if self.truth is not None:
            # The truth file may lag the poses (the simulator writes it as it goes):
            # match when its line has been read, or give up after a while.
            self._pending.append((now, v, seq, pose.agents))

    def _match_pending(self, final: bool = False) -> None:
        if self.truth is None:
            return
        now = time.monotonic()
        keep = []
        for item in self._pending:
            t_arr, v, seq, agents = item
            truth = self.truth.get(seq)
            if truth is None:
                if final or now - t_arr > MATCH_WAIT_S:
                    v.unmatched += 1
                else:
                    keep.append(item)
                continue
            for a in agents:
                tr = v.agents.setdefault(a.name, AgentTrack())
                true_pos = truth.get(a.name)
                if a.valid and true_pos is not None and a.position_m is not None:
                    err = float(np.linalg.norm(np.subtract(a.position_m, true_pos)))
                    tr.error_m = err
                    tr.sq_sum += err * err
                    tr.n_err += 1
                    raw = a.raw_position_m
                    if raw is not None:
                        e_r = float(np.linalg.norm(np.subtract(raw, true_pos)))
                        tr.raw_sq_sum += e_r * e_r
                        tr.n_raw += 1
        self._pending = keep

    # --- presentation ------------------------------------------------------------------
    def render(self) -> str:
        """The live view as text."""
        lines = [f"uwb-gateway watch  {PREFIX}/{self.gateway_id}  "
                 f"({time.monotonic() - self.started:5.1f} s)"]
        if not self.views:
            lines.append("  waiting for a gateway...")
        for gid, v in sorted(self.views.items()):
            rate = v.rate_hz()
            lat = v.latency_us.percentiles()
            st = v.status
            serial = (st.serial_state if st is not None else None) or "?"
            lines.append(
                f"[{gid}] {'alive' if v.alive else 'GONE '}  serial {serial}  "
                f"seq {v.last_seq}  {v.poses} poses"
                + (f" @ {rate:6.1f} Hz" if rate else "")
                + (f"  latency p50 {lat['p50']:.0f} us p99 {lat['p99']:.0f} us"
                   if lat["p50"] is not None else "")
            )
            for name, tr in v.agents.items():
                p = tr.position
                ptxt = ("  ".join(f"{x:+.3f}" for x in p) if p is not None
                        else "   -      -      -  ")
                etxt = "" if tr.error_m is None else f"  err {tr.error_m * 100:6.2f} cm"
                rtxt = "" if tr.rmse_m is None else f"  rmse {tr.rmse_m * 100:6.2f} cm"
                srm = tr.raw_rmse_m
                if srm is not None:
                    rtxt += f"  raw {srm * 100:6.2f} cm"
                lines.append(f"    {name:<12} {'ok ' if tr.valid else 'inv'}  "
                             f"[{ptxt}] m{etxt}{rtxt}")
            if st is not None:
                # the loop is too slow for the round rate: it skips rounds to stay fresh
                behind = "  BEHIND" if st.keeping_up is False else ""
                # a first start: poses from the interim path until the compiled one serves
                interim = ("  INTERIM PATH (first start, compiling)"
                           if st.fields.get("path") == "interim" else "")
                lines.append(
                    f"    skipped {st.skipped or 0}  late {st.deadline_misses or 0}  "
                    f"frame errors {st.frame_errors or 0}  seq gaps {st.seq_gaps or 0}  "
                    f"reboots {st.hub_reboots or 0}{behind}{interim}"
                )
        if self.malformed:
            lines.append(f"  malformed samples skipped: {self.malformed} (last: "
                         f"{self.subscription.counts.last_error})")
        return "\n".join(lines)

    def summary(self) -> dict[str, Any]:
        """Per gateway: counts, rates, RMSE per agent, iterations, latency, drops."""
        if self.truth is not None:
            self.truth.poll()
            self._match_pending(final=True)
        out: dict[str, Any] = {}
        for gid, v in sorted(self.views.items()):
            st = v.status
            out[gid] = {
                "poses": v.poses,
                "rate_hz": v.rate_hz(),
                "converged": v.converged,
                "rmse_m": {n: tr.rmse_m for n, tr in v.agents.items()},
                "raw_rmse_m": {n: tr.raw_rmse_m for n, tr in v.agents.items()},
                "matched": {n: tr.n_err for n, tr in v.agents.items()},
                "valid": {n: tr.n_valid for n, tr in v.agents.items()},
                "iterations": v.iterations.percentiles(),
                "latency_us": v.latency_us.percentiles(),
                "skipped": None if st is None else st.skipped,
                "deadline_misses": None if st is None else st.deadline_misses,
                "seq_gaps": None if st is None else st.seq_gaps,
                "frame_errors": None if st is None else st.frame_errors,
                "malformed": self.malformed,
                "first_seq": v.first_seq,
                "last_seq": v.last_seq,
            }
        return out

    def run(self, duration_s: float | None, out: TextIO = sys.stdout,
            refresh_s: float = 0.25, live: bool | None = None) -> None:
        """Pump and redraw until ``duration_s`` elapsed (None = until interrupted)."""
        tty = out.isatty() if live is None else live
        end = None if duration_s is None else time.monotonic() + duration_s
        next_draw = 0.0
        last_plain = 0.0
        while end is None or time.monotonic() < end:
            self.pump(timeout_s=0.05)
            now = time.monotonic()
            if now >= next_draw:
                next_draw = now + refresh_s
                if tty:
                    out.write("\x1b[H\x1b[J" + self.render() + "\n")
                    out.flush()
                elif now - last_plain >= 1.0:
                    last_plain = now
                    out.write(self.render() + "\n")
                    out.flush()
        self.pump()

    def close(self) -> None:
        """Undeclare and close the session."""
        self.subscription.close()
        if self.truth is not None:
            self.truth.close()


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable summary of :meth:`Watcher.summary`."""
    lines = []
    for gid, s in summary.items():
        rate = s["rate_hz"]
        lines.append(f"gateway {gid}: {s['poses']} poses"
                     + (f" at {rate:.1f} Hz" if rate else "")
                     + f", {s['converged']} converged")
        for name, rmse in s["rmse_m"].items():
            r = "n/a (no truth)" if rmse is None else f"{rmse * 100:.2f} cm"
            srm = s.get("raw_rmse_m", {}).get(name)
            raw = "" if srm is None else f", single-round solve {srm * 100:.2f} cm"
            lines.append(f"  {name:<12} RMSE {r}{raw}  ({s['matched'][name]} matched, "
                         f"{s['valid'][name]} valid)")
        it = s["iterations"]
        lat = s["latency_us"]
        if it["p50"] is not None:
            lines.append(f"  iterations   mean {it['mean']:.1f}  p99 {it['p99']:.0f}  "
                         f"max {it['max']:.0f}")
        if lat["p50"] is not None:
            lines.append(f"  latency      p50 {lat['p50']:.0f} us  p99 {lat['p99']:.0f} us  "
                         f"max {lat['max']:.0f} us (frame received -> published)")
        lines.append(f"  drops        skipped rounds {s['skipped']}, deadline misses "
                     f"{s['deadline_misses']}, seq gaps {s['seq_gaps']}, "
                     f"frame errors {s['frame_errors']}")
    return "\n".join(lines) if lines else "no gateway seen"
