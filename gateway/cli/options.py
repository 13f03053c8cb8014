"""Command-line options shared by the sub-commands, and turning them into a configuration."""

from __future__ import annotations

import argparse

from gateway.config import (
    ZENOH_MODES,
    GatewayConfig,
    default_config,
    load_config,
    with_overrides,
)


def add_config_options(p: argparse.ArgumentParser, *, serial: bool = True) -> None:
    """``--config`` and the overrides of the common cases."""
    p.add_argument("--config", "-c", metavar="FILE",
                   help="configuration TOML (default: the shipped paper-arm configuration)")
    if serial:
        p.add_argument("--port", "-p", help="serial device, /dev/serial/by-id link or URL")
        p.add_argument("--baud", type=int, help="serial baud rate")
    p.add_argument("--id", dest="gateway_id", help="gateway id (Zenoh key uwb/<id>/...)")
    add_zenoh_options(p)


def add_zenoh_options(p: argparse.ArgumentParser) -> None:
    """Zenoh session options."""
    p.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="Zenoh's own configuration file (routers, TLS, access control)")
    p.add_argument("--mode", choices=ZENOH_MODES, help="Zenoh mode")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable)")


def config_from_args(args: argparse.Namespace) -> GatewayConfig:
    """The configuration file (or the default) with the command-line overrides applied.

    Raises:
        gateway.errors.ConfigError: invalid file or option (the key is named).
    """
    cfg = load_config(args.config) if args.config else default_config()
    return with_overrides(
        cfg,
        port=getattr(args, "port", None),
        baudrate=getattr(args, "baud", None),
        gateway_id=getattr(args, "gateway_id", None),
        zenoh_config=getattr(args, "zenoh_config", None),
        mode=getattr(args, "mode", None),
        listen=getattr(args, "listen", None),
        connect=getattr(args, "connect", None),
        record_dir=getattr(args, "record", None),
    )
