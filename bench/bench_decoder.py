"""Throughput of the hub driver: stream decoding plus range conversion, on one core.

Setups:
  * paper: 4 anchors, 2 agents (elbow synchronised with the anchors, wrist on its own
    clock), the paper's experiment;
  * full: 8 anchors × 16 agents in 4 clock groups plus synchronised agents.

For each it prints rounds/s and MB/s of the decoder alone and of decoder + range
conversion, for the Python driver (``StreamDecoder`` + ``RangeConverter``) and the
compiled one (``drivers.compiled.CompiledDriver``, which must give the same output:
checked here on the benchmark's stream), and compares them, as ratios, with baselines
measured or computed in the same run:
  * "python": the Python driver, the baseline of the compiled one;
  * "link": what a 921,600 baud 8N1 line can carry (bytes/s ÷ 10 bits per byte ÷ wire
    bytes per round);
  * "naive": a straightforward per-byte Python decoder (the usual first implementation:
    a byte loop doing COBS, then the same CRC check and parser).

Goals (issue 13): compiled decode + ranges ≥ 200,000 rounds/s for the paper setup and
≥ 30,000 for the full body; the Python driver's old goal was ≥ 20,000 (paper).

Usage: .venv/bin/python bench/bench_decoder.py [--rounds N] [--repeat K] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from drivers_helpers import HubModel, SimClock, paper_distances, random_distances  # noqa: E402

from drivers import cobs  # noqa: E402
from drivers.compiled import CompiledDriver  # noqa: E402
from drivers.decoder import StreamDecoder  # noqa: E402
from drivers.protocol import RangingRound, encode_frame, parse  # noqa: E402
from drivers.ranges import RangeConfig, RangeConverter  # noqa: E402

BAUD = 921_600
GOAL_ROUNDS_S = 20_000.0  # the Python driver, paper setup
#: the compiled driver (issue 13, item 4), decode + ranges, rounds/s
COMPILED_GOALS = {"paper": 200_000.0, "full": 30_000.0}
CHUNK = 4096  # bytes per feed(): what a serial read at this rate typically returns


def paper_hub() -> HubModel:
    return HubModel(paper_distances(), [1, 2], [None, "wrist"],
                    {"wrist": SimClock(3.1e11, 15e-6)}, period_s=0.01, blink_spacing_s=0.002,
                    noise_ticks=0.7)


def full_hub() -> HubModel:
    groups: list[str | None] = [None, None, None, None]
    for g in ("left_arm", "right_arm", "left_leg", "right_leg"):
        groups += [g, g, g]
    clocks = {g: SimClock(1e11 * (k + 1), (k - 2) * 7e-6) for k, g in
              enumerate(("left_arm", "right_arm", "left_leg", "right_leg"))}
    return HubModel(random_distances(16, 8), list(range(1, 17)), groups, clocks,
                    period_s=0.02, blink_spacing_s=0.001, noise_ticks=0.7)


def make_stream(hub: HubModel, n_rounds: int) -> bytes:
    """n rounds, with a HUB_STATUS every 100 rounds, as the hub would send them."""
    parts = []
    for k in range(n_rounds):
        parts.append(encode_frame(hub.round()))
        if k % 100 == 99:
            parts.append(encode_frame(hub.status()))
    return b"".join(parts)


def naive_decode(stream: bytes, parse_frames: bool = True) -> int:
    """Per-byte COBS state machine + the same parser: the baseline to beat."""
    frames = 0
    out = bytearray()
    code = 0
    left = 0
    for byte in stream:
        if byte == 0:
            if out and left == 0:
                try:
                    if parse_frames:
                        parse(bytes(out))
                    frames += 1
                except Exception:
                    pass
            out = bytearray()
            code = left = 0
            continue
        if left == 0:
            if code and code != 0xFF:
                out.append(0)
            code = byte
            left = byte - 1
        else:
            out.append(byte)
            left -= 1
    return frames


def timed(fn: Callable[[], int], repeat: int, label: str) -> tuple[float, int]:
    """Best wall time of ``repeat`` runs (seconds) and the function's result."""
    best = float("inf")
    result = 0
    for k in range(repeat):
        print(f"  {label}: run {k + 1}/{repeat}...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def bench(name: str, hub: HubModel, n_rounds: int, repeat: int) -> dict[str, float]:
    print(f"[{name}] building {n_rounds} rounds...", file=sys.stderr, flush=True)
    config = hub.config()
    stream = make_stream(hub, n_rounds)
    chunks = [stream[k : k + CHUNK] for k in range(0, len(stream), CHUNK)]
    bytes_per_round = len(stream) / n_rounds

    def decode_only() -> int:
        dec = StreamDecoder()
        n = 0
        for c in chunks:
            n += len(dec.feed(c))
        return n

    def decode_and_range(pieces: list[bytes]) -> int:
        dec = StreamDecoder()
        conv = RangeConverter(config)
        n = 0
        for c in pieces:
            for df in dec.feed(c):
                if isinstance(df.frame, RangingRound):
                    conv.convert(df.frame, df.reboot)
                    n += 1
                else:
                    conv.feed(df)
        return n

    def block_framing() -> int:
        # what StreamDecoder does before parsing: split at 0x00, COBS-decode each piece
        n = 0
        tail = b""
        for c in chunks:
            parts = (tail + c).split(b"\x00")
            tail = parts.pop()
            for p in parts:
                if p:
                    cobs.decode(p)
                    n += 1
        return n

    def compiled(convert: bool) -> Callable[[], int]:
        def run() -> int:
            drv = CompiledDriver(config, convert=convert)
            n = 0
            for c in chunks:
                n += drv.feed(c).frames.shape[0]
            return n
        return run

    # the first call compiles or loads the kernels from numba's cache
    t0 = time.process_time()
    CompiledDriver(config).feed(chunks[0])
    first_call_cpu_s = time.process_time() - t0
    _check_same(config, chunks[:50])

    # one round per feed, as at the daemon's rate, each round made a RoundRanges
    frames = [f for f in stream.split(b"\x00") if f][: max(500, n_rounds // 20)]
    frames = [f + b"\x00" for f in frames]

    def paced_compiled() -> int:
        drv = CompiledDriver(config)
        n = 0
        for f in frames:
            res = drv.feed(f)
            for k in range(res.frames.shape[0]):
                if res.frames[k, 0] == 1:
                    res.round_ranges(k)
                    n += 1
        return n

    t_dec, n_dec = timed(decode_only, repeat, "decode")
    t_all, n_all = timed(lambda: decode_and_range(chunks), repeat, "decode+ranges")
    t_cdec, n_cdec = timed(compiled(False), repeat, "compiled decode")
    t_call, n_call = timed(compiled(True), repeat, "compiled decode+ranges")
    t_ppy, n_ppy = timed(lambda: decode_and_range(frames), repeat,
                         "one round per feed, python")
    t_pc, n_pc = timed(paced_compiled, repeat, "one round per feed, compiled")
    assert n_ppy == n_pc
    assert n_cdec == n_call == n_dec
    n_naive = max(200, n_rounds // 10)
    naive_stream = stream[: int(n_naive * bytes_per_round)]
    t_naive, n_naive_frames = timed(lambda: naive_decode(naive_stream), repeat, "naive baseline")
    t_nframe, _ = timed(lambda: naive_decode(naive_stream, False), repeat, "naive framing")
    t_frame, _ = timed(block_framing, repeat, "block framing")
    assert n_all == n_rounds and n_dec >= n_rounds
    assert n_naive_frames == len(StreamDecoder().feed(naive_stream)), "naive baseline is wrong"
    link_rounds_s = BAUD / 10 / bytes_per_round
    naive_rounds_s = n_naive / t_naive
    res = {
        "bytes_per_round": bytes_per_round,
        "decode_rounds_s": n_rounds / t_dec,
        "decode_mb_s": len(stream) / t_dec / 1e6,
        "total_rounds_s": n_rounds / t_all,
        "total_mb_s": len(stream) / t_all / 1e6,
        "link_rounds_s": link_rounds_s,
        "naive_rounds_s": naive_rounds_s,
        "us_per_round": t_all / n_rounds * 1e6,
        "framing_mb_s": len(stream) / t_frame / 1e6,
        "naive_framing_mb_s": len(naive_stream) / t_nframe / 1e6,
        "c_decode_rounds_s": n_rounds / t_cdec,
        "c_total_rounds_s": n_rounds / t_call,
        "c_total_mb_s": len(stream) / t_call / 1e6,
        "c_us_per_round": t_call / n_rounds * 1e6,
    }
    print(f"\n{name}: {hub.n_anchors} anchors x {len(hub.agent_ids)} agents, "
          f"{bytes_per_round:.1f} wire bytes per round, {n_rounds} rounds")
    print(f"  decoder only           {res['decode_rounds_s']:>10,.0f} rounds/s "
          f"{res['decode_mb_s']:>7.2f} MB/s")
    print(f"  decoder + ranges       {res['total_rounds_s']:>10,.0f} rounds/s "
          f"{res['total_mb_s']:>7.2f} MB/s  ({res['us_per_round']:.1f} µs per round)")
    print(f"  baseline link 921600 baud {link_rounds_s:>7,.0f} rounds/s  -> decoder+ranges "
          f"is {res['total_rounds_s'] / link_rounds_s:.1f}x the link")
    print(f"  baseline naive per-byte   {naive_rounds_s:>7,.0f} rounds/s  -> decoder "
          f"is {res['decode_rounds_s'] / naive_rounds_s:.1f}x naive")
    print(f"  framing only (split + block COBS) {res['framing_mb_s']:>6.1f} MB/s vs naive per-byte "
          f"{res['naive_framing_mb_s']:.1f} MB/s -> "
          f"{res['framing_mb_s'] / res['naive_framing_mb_s']:.1f}x")
    print(f"  compiled decoder only  {res['c_decode_rounds_s']:>10,.0f} rounds/s  -> "
          f"{res['c_decode_rounds_s'] / res['decode_rounds_s']:.1f}x the Python decoder")
    print(f"  compiled dec. + ranges {res['c_total_rounds_s']:>10,.0f} rounds/s "
          f"{res['c_total_mb_s']:>7.2f} MB/s  ({res['c_us_per_round']:.2f} µs per round) -> "
          f"{res['c_total_rounds_s'] / res['total_rounds_s']:.1f}x the Python driver, "
          f"{res['c_total_rounds_s'] / link_rounds_s:.0f}x the link")
    py_us, c_us = t_ppy / n_ppy * 1e6, t_pc / n_pc * 1e6
    print(f"  one round per feed (the daemon's case), with its RoundRanges: Python "
          f"{py_us:.1f} µs, compiled {c_us:.1f} µs per round -> {py_us / c_us:.1f}x")
    print(f"  compiled first call (compile or cache load) {first_call_cpu_s:.2f} s CPU")
    goal = COMPILED_GOALS[name]
    print(f"  goal: compiled decode + ranges >= {goal:,.0f} rounds/s: "
          f"{'met' if res['c_total_rounds_s'] >= goal else 'NOT met'} "
          f"({res['c_total_rounds_s'] / goal:.2f}x the goal)")
    return res


def _check_same(config: RangeConfig, chunks: list[bytes]) -> None:
    """The compiled driver's rounds are the Python driver's, bit for bit."""
    dec = StreamDecoder()
    conv = RangeConverter(config)
    drv = CompiledDriver(config)
    for c in chunks:
        want = [conv.convert(d.frame) for d in dec.feed(c) if isinstance(d.frame, RangingRound)]
        res = drv.feed(c)
        have = [res.round_ranges(k) for k in range(res.frames.shape[0])
                if res.frames[k, 0] == 1]
        assert len(have) == len(want)
        for a, b in zip(have, want, strict=True):
            assert a.ranges_m.tobytes() == b.ranges_m.tobytes() and a.clocks == b.clocks
    assert drv.counters() == dec.counters()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=40_000, help="rounds of the paper setup")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (best kept)")
    ap.add_argument("--quick", action="store_true", help="small run (smoke test)")
    args = ap.parse_args()
    n = 4000 if args.quick else args.rounds
    repeat = 1 if args.quick else args.repeat
    paper = bench("paper", paper_hub(), n, repeat)
    bench("full", full_hub(), max(500, n // 10), repeat)
    ok = paper["total_rounds_s"] >= GOAL_ROUNDS_S
    print(f"\ngoal: paper setup decoder + ranges >= {GOAL_ROUNDS_S:,.0f} rounds/s on one core: "
          f"{paper['total_rounds_s']:,.0f} -> {'met' if ok else 'NOT met'} "
          f"({paper['total_rounds_s'] / GOAL_ROUNDS_S:.2f}x the goal)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
