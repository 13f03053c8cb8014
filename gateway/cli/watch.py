"""``uwb-gateway watch``: live poses and health from Zenoh in the terminal."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from types import FrameType


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``watch``."""
    p.add_argument("--id", dest="gateway_id", default="*",
                   help="gateway id to watch (default: every gateway, '*')")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of a gateway or router (default tcp/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (peers may connect to the watcher)")
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh mode")
    p.add_argument("--truth", metavar="FILE",
                   help="simulator truth file (JSON lines) to show errors against")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")


def main(args: argparse.Namespace) -> int:
    """Watch until interrupted or ``--duration``; prints a summary; 0 if poses were seen."""
    from gateway.cli.watcher import Watcher, format_summary
    from gateway.errors import GatewayError

    connect = args.connect if args.connect else ([] if args.listen else ["tcp/127.0.0.1:7447"])
    try:
        w = Watcher(args.gateway_id, connect=connect, listen=args.listen or [],
                    mode=args.mode, truth=args.truth)
    except GatewayError as exc:
        print(f"uwb-gateway watch: {exc}", file=sys.stderr)
        return 2
    stop = {"now": False}

    def handler(signum: int, frame: FrameType | None) -> None:
        stop["now"] = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    try:
        w.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        summary = w.summary()
        w.close()
    print(format_summary(summary))
    if args.summary_json:
        with open(args.summary_json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    return 0 if any(s["poses"] for s in summary.values()) else 1
