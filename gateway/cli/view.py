"""``uwb-gateway view``: the live view in the browser (``docs/view.md``)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from types import FrameType
from typing import Any

from gateway.cli.options import add_zenoh_options

#: Where the page is served unless ``--http`` says otherwise: loopback only.
DEFAULT_HTTP = "127.0.0.1:8080"
#: When to note "still no gateway" while nothing arrives: after this many seconds, then
#: every minute.
WAITING_NOTE_S = 10.0


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``view``."""
    p.add_argument("--id", dest="gateway_ids", action="append", metavar="ID",
                   help="gateway id or glob to show (repeatable; default every gateway, '*')")
    p.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"where to serve the page (default {DEFAULT_HTTP}; port 0: any free "
                        "port; a non-loopback host makes the view reachable from the network)")
    p.add_argument("--max-hz", type=float, default=30.0,
                   help="most frames per second pushed to each browser (default 30); poses "
                        "in between are coalesced into the newest")
    add_zenoh_options(p)
    p.add_argument("--duration", type=float, help="stop after this many seconds")


def view_zenoh_config(zenoh_config: str | None, mode: str | None, listen: list[str] | None,
                      connect: list[str] | None) -> Any:
    """The viewer's session: the user's Zenoh file if any, then the command-line keys;
    connecting to ``tcp/127.0.0.1:7447`` (a gateway's default) when nothing says where,
    listening nowhere unless asked, multicast scouting and shared memory off.

    Raises:
        gateway.errors.ZenohError: the file cannot be loaded or a key is rejected.
    """
    from gateway.config import ZenohConfig
    from gateway.zenoh_io import session_config

    if connect is None and listen is None and zenoh_config is None:
        connect = ["tcp/127.0.0.1:7447"]
    conf = session_config(ZenohConfig(
        config_file=zenoh_config, mode=mode, listen=tuple(listen or ()),
        connect=None if connect is None else tuple(connect)))
    # The view's samples are small JSON texts: Zenoh's shared-memory segment buys nothing.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def main(args: argparse.Namespace) -> int:
    """Serve the view until interrupted (SIGINT/SIGTERM) or ``--duration``; 0 on a clean
    stop, 2 when it cannot start (the reason on stderr)."""
    from gateway.errors import GatewayError
    from gateway.view.server import ViewServer, is_loopback, parse_http_address

    logging.basicConfig(level=logging.INFO, format="view: %(message)s")
    if not args.max_hz > 0:
        print("uwb-gateway view: --max-hz must be positive", file=sys.stderr)
        return 2
    if args.mode == "router":
        print("uwb-gateway view: --mode router is not for a viewer (peer or client)",
              file=sys.stderr)
        return 2
    try:
        host, port = parse_http_address(args.http)
        conf = view_zenoh_config(args.zenoh_config, args.mode, args.listen, args.connect)
        server = ViewServer(host, port, args.gateway_ids or ["*"], conf, max_hz=args.max_hz)
    except GatewayError as exc:
        print(f"uwb-gateway view: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.start()
        if not is_loopback(server.host):
            print(f"view: WARNING: serving on {server.host}, reachable from the network",
                  file=sys.stderr)
        print(f"view: serving {server.url} (gateways {', '.join(server.gateways)}; "
              f"Ctrl-C to stop)", flush=True)
        waited = 0.0
        while not stop.wait(1.0):
            waited += 1.0
            if args.duration is not None and waited >= args.duration:
                break
            state = server.state()
            if not state["gateways"] and (waited == WAITING_NOTE_S or waited % 60 == 0):
                where = ", ".join(args.connect or args.listen or ["the Zenoh config's"])
                print(f"view: no gateway seen yet on {where} after {waited:.0f} s; "
                      "still listening", flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        state = server.state()
        server.close()
    print("view: stopped; " + json.dumps({g: s["poses"] for g, s in state["gateways"].items()})
          + f" poses, {state['malformed']} malformed samples skipped", flush=True)
    return 0
