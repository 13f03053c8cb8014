"""``uwb-gateway decode [PATH|URL|-]``: hub frames to JSON lines.

Reads a capture file, a serial device / pyserial URL, or stdin (``-``) and prints one
JSON object per valid frame, every field under its name in the protocol spec
(timestamps as integer ticks), then one final line ``{"counters": {...}}``. With
``--ranges`` each ranging round also carries its pseudo-ranges for a body definition.
See ``docs/decode.md``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterator
from types import FrameType as _PyFrame
from typing import IO, Any

from drivers.decoder import DecodedFrame, StreamDecoder
from drivers.errors import DriverError, FrameError, RangeError
from drivers.ranges import RangeConfig, RangeConverter
from drivers.records import frame_record, ranges_record
from drivers.transport import BAUD_MAX, BAUD_MIN, is_url, open_transport

_log = logging.getLogger("uwb-gateway.decode")

#: Bytes read from a file or stdin per call.
CHUNK = 1 << 20


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``decode`` options to ``parser``."""
    parser.add_argument(
        "source", nargs="?", default="-",
        help="capture file, serial device (/dev/ttyUSB0, /dev/serial/by-id/...), "
        "pyserial URL (socket://host:port, rfc2217://, spy://...) or - for stdin "
        "(default)",
    )
    parser.add_argument("--baud", type=int, default=921600,
                        help="serial line rate, bit/s (default 921600)")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first invalid frame (exit status 1)")
    parser.add_argument("--ranges", action="store_true",
                        help="add the pseudo-ranges of each ranging round")
    parser.add_argument("--body", default="paper_arm", metavar="NAME|FILE",
                        help="body definition for --ranges: a built-in name or a TOML "
                        "file (default paper_arm)")
    parser.add_argument("--raw", action="store_true",
                        help="add each frame's wire bytes as hex")
    parser.add_argument("--max-idle", type=float, default=None, metavar="S",
                        help="serial sources: stop after S seconds without data")


def _chunks_from_file(stream: IO[bytes]) -> Iterator[bytes]:
    read = getattr(stream, "read1", stream.read)
    while True:
        data = read(CHUNK)
        if not data:
            return
        yield data


def _chunks_from_port(port: str, baud: int, max_idle_s: float | None,
                      stop: threading.Event) -> Iterator[bytes]:
    def on_state(state: str) -> None:
        _log.warning("%s: %s", port, state)

    transport = open_transport(port, baud, on_state=on_state)
    try:
        idle_since = time.monotonic()
        # Ctrl-C / SIGTERM set ``stop`` instead of raising inside the transport (an
        # exception raised in its read or its presence watch could leave its lock held
        # and the close below waiting on it); the 0.25 s reads notice within a read.
        while not stop.is_set():
            data = transport.read(0.25)
            if data:
                idle_since = time.monotonic()
                yield data
            elif max_idle_s is not None and time.monotonic() - idle_since >= max_idle_s:
                return
    finally:
        transport.close()


def _is_port(source: str) -> bool:
    if is_url(source):
        return True
    try:
        return stat.S_ISCHR(os.stat(source).st_mode)
    except FileNotFoundError:
        return source.startswith("/dev/")  # a device not plugged in yet: wait for it


def _range_converter(spec: str) -> RangeConverter:
    # solver is imported only here: plain decoding never pays for it
    from solver.body import resolve_body

    return RangeConverter(RangeConfig.from_body(resolve_body(spec)))


def main(args: argparse.Namespace) -> int:
    """Run ``decode``; returns the exit status (0 ok, 1 strict error, 2 bad input)."""
    logging.basicConfig(level=logging.WARNING, format="decode: %(levelname)s %(message)s")
    try:
        converter = _range_converter(args.body) if args.ranges else None
    except Exception as exc:  # BodyError or a bad file: report, do not trace back
        print(f"decode: cannot load body {args.body!r}: {exc}", file=sys.stderr)
        return 2
    if not BAUD_MIN <= args.baud <= BAUD_MAX:
        print(f"decode: --baud {args.baud} outside {BAUD_MIN}..{BAUD_MAX}", file=sys.stderr)
        return 2
    if args.max_idle is not None and not (math.isfinite(args.max_idle) and args.max_idle > 0):
        print(f"decode: --max-idle {args.max_idle} must be a number of seconds > 0",
              file=sys.stderr)
        return 2
    source: str = args.source
    port = source != "-" and _is_port(source)
    if not port and source != "-" and not os.path.exists(source):
        print(f"decode: no such file: {source}", file=sys.stderr)
        return 2
    out = sys.stdout
    decoder = StreamDecoder(strict=args.strict)
    if port:
        decoder.resync()  # opened mid-stream: the first partial frame is no error
    emit = _emitter(out, converter, args.raw, flush=port or source == "-")
    status = 0
    stop = threading.Event()

    def on_signal(signum: int, frame: _PyFrame | None) -> None:
        if port:
            stop.set()  # the port loop ends at its next read (≤ 0.25 s)
        else:
            raise KeyboardInterrupt  # a blocking file or pipe read: interrupt it

    previous = signal.signal(signal.SIGTERM, on_signal)
    previous_int = signal.signal(signal.SIGINT, on_signal)
    try:
        if port:
            chunks = _chunks_from_port(source, args.baud, args.max_idle, stop)
        elif source == "-":
            chunks = _chunks_from_file(sys.stdin.buffer)
        else:
            chunks = _chunks_from_file(open(source, "rb"))  # noqa: SIM115 - closed below
        try:
            for chunk in chunks:
                for df in decoder.feed(chunk):
                    emit(df)
        finally:
            close = getattr(chunks, "close", None)
            if close is not None:
                close()
    except FrameError as exc:
        for df in decoder.drain():
            emit(df)
        print(f"decode: invalid frame ({exc.reason}): {exc}", file=sys.stderr)
        status = 1
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:
        # the reader went away (e.g. `| head`): nothing more to say
        sys.stderr.close()
        return 0
    except (DriverError, OSError) as exc:
        print(f"decode: {source}: {exc}", file=sys.stderr)
        status = 2
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
    final: dict[str, Any] = {"counters": decoder.counters()}
    if converter is not None:
        final["range_counters"] = converter.counters()
    out.write(json.dumps(final) + "\n")
    out.flush()
    return status


def _emitter(
    out: IO[str], converter: RangeConverter | None, raw: bool, flush: bool
) -> Callable[[DecodedFrame], None]:
    def emit(df: DecodedFrame) -> None:
        rec = frame_record(df, raw=raw)
        if converter is not None:
            try:
                rr = converter.feed(df)
            except RangeError as exc:
                rec["ranges_error"] = str(exc)
            else:
                if rr is not None:
                    rec["ranges"] = ranges_record(rr)
        out.write(json.dumps(rec) + "\n")
        if flush:
            out.flush()

    return emit
