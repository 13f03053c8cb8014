"""``uwb-gateway replay CAPTURE``: the daemon's pipeline on a capture or record directory."""

from __future__ import annotations

import argparse
import json
import sys
import time
from types import ModuleType
from typing import TYPE_CHECKING, Any, TextIO

from gateway.cli.options import config_from_args
from gateway.errors import GatewayError

if TYPE_CHECKING:
    from gateway.config import GatewayConfig
    from gateway.messages import Delivery
    from gateway.replay import ReplayStats
    from gateway.result import RoundResult

#: Hub time between two status messages in an MCAP, s (the daemon's status period).
MCAP_STATUS_PERIOD_S = 1.0


def import_foxglove_out(option: str) -> ModuleType:
    """:mod:`gateway.foxglove_out`, for the command-line ``option`` that needs it.

    Raises:
        GatewayError: the ``foxglove`` extra is not installed (the message says how to
            install it).
    """
    try:
        from gateway import foxglove_out
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "foxglove":
            raise  # another module is missing: a broken install, not the optional extra
        raise GatewayError(f"{option} needs the foxglove extra: "
                           "pip install 'uwb-gateway[foxglove]'") from exc
    return foxglove_out


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``replay``."""
    p.add_argument("capture", help="capture file (raw hub bytes) or a --record directory")
    p.add_argument("--config", "-c", metavar="FILE",
                   help="configuration TOML (default: the shipped paper-arm configuration)")
    p.add_argument("--id", dest="gateway_id", help="gateway id written in the poses")
    p.add_argument("--output", "-o", metavar="FILE",
                   help="write the poses here: JSON lines (default: stdout), or with a .mcap "
                        "extension an MCAP file for Foxglove (scene, frame transforms, pose "
                        "and status channels; needs the foxglove extra)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the rounds by their hub time instead of as fast as possible")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: time factor")
    p.add_argument("--deadline", action="store_true",
                   help="apply the daemon's per-round deadline (default: solve in full)")


def main(args: argparse.Namespace) -> int:
    """Replay; 0 on success, 2 on a bad configuration or capture."""
    from gateway.messages import PoseEncoder
    from gateway.recorder import read_capture
    from gateway.replay import replay

    mcap = args.output is not None and args.output.lower().endswith(".mcap")
    try:
        cfg = config_from_args(args)
        if not args.speed > 0:
            raise GatewayError(f"--speed: {args.speed} must be positive")
        if mcap:
            return _replay_to_mcap(args, cfg)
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
    return _summarise(stats)


def _summary(stats: ReplayStats) -> dict[str, Any]:
    return {"rounds": stats.rounds, "converged": stats.converged, "bytes": stats.bytes,
            "wall_s": round(stats.wall_s, 3), "decoder": stats.decoder,
            "range_errors": stats.range_errors}


def _summarise(stats: ReplayStats) -> int:
    """Print the replay's summary line; 2 when no round fitted the configuration."""
    print(json.dumps(_summary(stats)), file=sys.stderr)
    if stats.rounds == 0 and stats.range_errors:
        # every round refused: the configuration does not fit the capture (e.g. the
        # body's anchor count); the warning above says how
        print(f"uwb-gateway replay: none of the capture's {stats.range_errors} ranging "
              "rounds fits the configuration", file=sys.stderr)
        return 2
    return 0


def _replay_to_mcap(args: argparse.Namespace, cfg: GatewayConfig) -> int:
    """Replay into an MCAP file: every round on the scene, transforms and pose channels,
    a status about once a second of hub time and a last one with the replay's summary
    (:mod:`gateway.foxglove_out`). Log times follow the hub's clock from the replay's
    start, so Foxglove plays the session at its recorded pace.

    Raises:
        GatewayError: the extra is missing, the capture or configuration is unusable.
        OSError: the MCAP file cannot be written.
    """
    from gateway.messages import PoseEncoder, dumps
    from gateway.recorder import read_capture
    from gateway.replay import replay

    fo = import_foxglove_out("--output .mcap")
    out = fo.FoxgloveOut(cfg.body, cfg.gateway_id)
    encoder = PoseEncoder(cfg.body, cfg.gateway_id)
    clock = fo.HubClock(time.time())
    counts = {"rounds": 0, "converged": 0}
    last_status_hub: list[float] = []  # hub time of the latest status
    last_round_hub: list[float] = []

    def status(extra: dict[str, Any], time_ns: int) -> None:
        # The fields every status has (gateway, time) and what a replay knows; the
        # daemon's serial/rounds sections have no meaning offline.
        out.log_status(dumps({"gateway": cfg.gateway_id, "time": time_ns / 1e9,
                              "source": "replay", "capture": args.capture, **extra}),
                       time_ns)

    def write(result: RoundResult, delivery: Delivery) -> None:
        t = clock.time_ns(result.hub_time_s)
        counts["rounds"] += 1
        counts["converged"] += int(result.solution.converged)
        out.log_round(result, encoder.encode(result, delivery)[0], t)
        hub = result.hub_time_s
        last_round_hub[:] = [hub]
        if not last_status_hub or not 0 <= hub - last_status_hub[0] < MCAP_STATUS_PERIOD_S:
            last_status_hub[:] = [hub]
            status({"rounds": dict(counts)}, t)

    writer = fo.open_mcap_sink(args.output, out)
    try:
        stats = replay(cfg, read_capture(args.capture), write, realtime=args.realtime,
                       use_deadline=args.deadline, speed=args.speed)
        # at the last round's hub time, which the clock moves one period on
        status({"rounds": dict(counts), "summary": _summary(stats)},
               clock.time_ns(last_round_hub[0] if last_round_hub else 0.0))
    finally:
        writer.close()
        out.close()
    return _summarise(stats)

