"""Shared helpers of the simulator tests: run a hub, decode with the real driver.

Everything here goes through the production decoder (:class:`StreamDecoder`) and
range converter (:class:`RangeConverter`), so the tests check the simulator against
the gateway's own reading of the protocol.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from drivers.decoder import DecodedFrame, StreamDecoder
from drivers.protocol import M_PER_TICK, WRAP40, RangingRound
from drivers.ranges import RangeConfig, RangeConverter, RoundRanges
from sim_device.hub import RoundTruth, SimConfig, SimulatedHub

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Decoded:
    """A stream decoded by the driver: frames, counters, ranges and matching truths."""

    frames: list[DecodedFrame]
    counters: dict[str, int]
    ranges: list[RoundRanges]
    truths: list[RoundTruth]  # the truth of each element of ``ranges`` (same order)
    all_truths: list[RoundTruth]  # every round the hub made, delivered or not
    hub: SimulatedHub


def decode_stream(data: bytes, hub: SimulatedHub, truths: list[RoundTruth]) -> Decoded:
    """Decode ``data`` with StreamDecoder + RangeConverter and pair rounds with truths."""
    dec = StreamDecoder()
    frames = dec.feed(data)
    conv = RangeConverter(RangeConfig.from_body(hub.body))
    by_key = {(t.boot, t.seq): t for t in truths}
    ranges: list[RoundRanges] = []
    matched: list[RoundTruth] = []
    boot = 0
    for df in frames:
        if df.reboot:
            boot += 1
        rr = conv.feed(df)
        if rr is not None:
            ranges.append(rr)
            matched.append(by_key[(boot, rr.seq)])
    return Decoded(frames, dec.counters(), ranges, matched, truths, hub)


def run_decoded(n_rounds: int, **config: object) -> Decoded:
    """Simulate ``n_rounds`` with ``SimConfig(**config)`` and decode the bytes."""
    hub = SimulatedHub(SimConfig(**config))  # type: ignore[arg-type]
    data, truths = hub.stream(n_rounds)
    return decode_stream(data, hub, truths)


def residuals(d: Decoded, skip: int = 20) -> tuple[NDArray[np.float64], list[NDArray[np.float64]]]:
    """Range errors after removing each clock group's mean per round.

    Returns the pooled residuals (scaled by sqrt(n/(n−1)) per group so their std
    estimates σ) and, per round, the per-agent mean errors minus their group's mean
    (which must be ≈ 0 when the group offset is really shared).
    """
    pooled: list[NDArray[np.float64]] = []
    agent_dev: list[NDArray[np.float64]] = []
    for rr, tr in zip(d.ranges[skip:], d.truths[skip:], strict=True):
        err = rr.ranges_m - tr.distances_m
        dev = np.zeros(err.shape[0])
        for g in set(tr.agent_groups):
            rows = [j for j, gg in enumerate(tr.agent_groups) if gg == g]
            e = err[rows]
            ok = np.isfinite(e)
            if g is None:
                pooled.append(e[ok])
                continue
            n = int(ok.sum())
            if n < 2:
                continue
            off = float(e[ok].mean())
            pooled.append((e[ok] - off) * np.sqrt(n / (n - 1)))
            dev[rows] = np.nanmean(e, axis=1) - off
        agent_dev.append(dev)
    return np.concatenate(pooled), agent_dev


def raw_pseudo_ranges(frame: RangingRound) -> NDArray[np.float64]:
    """c·T·wrap40(rx − tx) per (agent, anchor), no delays, no reference removal (m)."""
    out = np.full((len(frame.agents), frame.n_anchors), np.nan)
    for j, blk in enumerate(frame.agents):
        for i, (rx, q) in enumerate(zip(blk.rx_times, blk.qualities, strict=True)):
            if q:
                out[j, i] = ((rx - blk.tx_time + WRAP40 // 2) % WRAP40 - WRAP40 // 2) * M_PER_TICK
    return out


def sim_command(*args: str) -> list[str]:
    """The argv to start the simulator CLI as a subprocess (``python -m sim_device``)."""
    return [sys.executable, "-m", "sim_device", *args]


def sim_env() -> dict[str, str]:
    """Environment for a simulator subprocess: the repository on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def wait_for(pred: object, timeout_s: float = 10.0, step_s: float = 0.02) -> bool:
    """Poll ``pred()`` until true or ``timeout_s`` passes; returns the last value."""
    assert callable(pred)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())


def stop_process(proc: subprocess.Popen[str]) -> int:
    """Terminate a child that is still running and reap it; returns its exit status."""
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=10)
    finally:
        for s in (proc.stdout, proc.stderr, proc.stdin):
            if s is not None:
                s.close()


def seqs(frames: Iterable[DecodedFrame]) -> list[int]:
    """The seq of each decoded frame."""
    return [f.frame.seq for f in frames]
