"""``uwb-gateway run``: the daemon (one hub, one Zenoh session). See docs/daemon.md."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys

from gateway.cli.options import add_config_options, config_from_args
from gateway.errors import ConfigError


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``run``."""
    add_config_options(p)
    p.add_argument("--record", metavar="DIR",
                   help="keep the raw bytes received in rotating files under DIR")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")


def main(args: argparse.Namespace) -> int:
    """Run the daemon until SIGTERM/SIGINT; 0 on a clean stop, 2 on a bad configuration."""
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"uwb-gateway run: {exc}", file=sys.stderr)
        return 2
    from gateway.daemon import run_daemon

    # `kill -USR1 <pid>` dumps every thread's stack to stderr (the journal): a hung daemon
    # can be diagnosed without a debugger.
    faulthandler.register(signal.SIGUSR1, all_threads=True)

    return run_daemon(cfg)
