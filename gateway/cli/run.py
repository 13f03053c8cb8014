"""``uwb-gateway run``: the daemon (one hub, one Zenoh session). See docs/daemon.md."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys

from gateway.cli.options import add_config_options, config_from_args
from gateway.errors import ConfigError, GatewayError

#: ``--foxglove`` without an address: loopback only, Foxglove's usual port.
FOXGLOVE_DEFAULT = "127.0.0.1:8765"


def foxglove_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``, on loopback) of ``--foxglove`` as (host, port); port 0
    lets the system choose.

    Raises:
        GatewayError: not of that form or the port is out of range.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", text
    host = host.strip("[]")  # an IPv6 literal, [::1]:8765
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not host or not 0 <= port <= 65535:
        raise GatewayError(f"--foxglove {text!r}: expected HOST:PORT, e.g. {FOXGLOVE_DEFAULT}")
    return host, port


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``run``."""
    add_config_options(p)
    p.add_argument("--record", metavar="DIR",
                   help="keep the raw bytes received in rotating files under DIR")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")
    p.add_argument("--foxglove", nargs="?", const=FOXGLOVE_DEFAULT, metavar="HOST:PORT",
                   help="also serve the skeleton, limb frames, poses and status on a Foxglove "
                        f"WebSocket (default {FOXGLOVE_DEFAULT}; needs the foxglove extra; "
                        "see docs/foxglove.md)")


def main(args: argparse.Namespace) -> int:
    """Run the daemon until SIGTERM/SIGINT; 0 on a clean stop, 2 on a bad configuration."""
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(args)
        foxglove = None
        if args.foxglove is not None:
            from gateway.cli.replay import import_foxglove_out

            foxglove = foxglove_address(args.foxglove)
            import_foxglove_out("--foxglove")
    except (ConfigError, GatewayError) as exc:
        print(f"uwb-gateway run: {exc}", file=sys.stderr)
        return 2
    from gateway.daemon import run_daemon

    # `kill -USR1 <pid>` dumps every thread's stack to stderr (the journal): a hung daemon
    # can be diagnosed without a debugger.
    faulthandler.register(signal.SIGUSR1, all_threads=True)

    return run_daemon(cfg, foxglove=foxglove)
