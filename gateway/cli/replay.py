"""``uwb-gateway replay CAPTURE``: the daemon's pipeline on a capture or record directory."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TextIO

from gateway.cli.options import config_from_args
from gateway.errors import GatewayError


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``replay``."""
    p.add_argument("capture", help="capture file (raw hub bytes) or a --record directory")
    p.add_argument("--config", "-c", metavar="FILE",
                   help="configuration TOML (default: the shipped paper-arm configuration)")
    p.add_argument("--id", dest="gateway_id", help="gateway id written in the poses")
    p.add_argument("--output", "-o", metavar="FILE",
                   help="write the poses as JSON lines here (default: stdout)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the rounds by their hub time instead of as fast as possible")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: time factor")
    p.add_argument("--deadline", action="store_true",
                   help="apply the daemon's per-round deadline (default: solve in full)")


def main(args: argparse.Namespace) -> int:
    """Replay; 0 on success, 2 on a bad configuration or capture."""
    from gateway.messages import Delivery, PoseEncoder
    from gateway.recorder import read_capture
    from gateway.replay import replay
    from gateway.result import RoundResult

    try:
        cfg = config_from_args(args)
        if not args.speed > 0:
            raise GatewayError(f"--speed: {args.speed} must be positive")
        out: TextIO = (open(args.output, "w", encoding="utf-8")  # noqa: SIM115
                       if args.output else sys.stdout)
    except (GatewayError, OSError) as exc:
        print(f"uwb-gateway replay: {exc}", file=sys.stderr)
        return 2
    try:
        encoder = PoseEncoder(cfg.body, cfg.gateway_id)

        def write(result: RoundResult, delivery: Delivery) -> None:
            out.write(encoder.encode(result, delivery)[0] + "\n")

        stats = replay(cfg, read_capture(args.capture), write, realtime=args.realtime,
                       use_deadline=args.deadline, speed=args.speed)
    except GatewayError as exc:
        print(f"uwb-gateway replay: {exc}", file=sys.stderr)
        return 2
    finally:
        if out is not sys.stdout:
            out.close()
        else:
            out.flush()
    print(json.dumps({"rounds": stats.rounds, "converged": stats.converged,
                      "bytes": stats.bytes, "wall_s": round(stats.wall_s, 3),
                      "decoder": stats.decoder, "range_errors": stats.range_errors}),
          file=sys.stderr)
    if stats.rounds == 0 and stats.range_errors:
        # every round refused: the configuration does not fit the capture (e.g. the
        # body's anchor count); the warning above says how
        print(f"uwb-gateway replay: none of the capture's {stats.range_errors} ranging "
              "rounds fits the configuration", file=sys.stderr)
        return 2
    return 0
