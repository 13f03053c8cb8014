"""``uwb-gateway`` command line: one sub-command per job, each in its own module.

Sub-command modules are imported only when chosen, so ``uwb-gateway decode`` does
not pay for Zenoh or numba start-up. Each module provides ``configure(parser)`` and
``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from gateway import __version__

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "decode": ("gateway.cli.decode", "decode a capture, serial device or stdin to JSON lines"),
    "run": ("gateway.cli.run", "run the daemon on a hub"),
    "replay": ("gateway.cli.replay", "run the pipeline on a capture file"),
    "watch": ("gateway.cli.watch", "show live poses and health from Zenoh"),
    "calibrate": ("gateway.cli.calibrate", "learn the wearer's body from recorded sessions"),
    "check-config": ("gateway.cli.check_config", "validate a configuration file"),
    "view": ("gateway.cli.view", "live view in the browser (HTTP on loopback)"),
    "demo": ("gateway.cli.demo", "simulated hub + daemon + watch, with a summary"),
    "experiments": ("experiments.cli", "reproduce the paper's experiments"),
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every sub-command's options."""
    parser = argparse.ArgumentParser(
        prog="uwb-gateway",
        description="UWB body-worn motion tracking gateway.",
    )
    parser.add_argument("--version", action="version", version=f"uwb-gateway {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = _chosen_command(sys.argv[1:])
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            importlib.import_module(module).configure(p)
    return parser


def _chosen_command(argv: Sequence[str]) -> str | None:
    for arg in argv:
        if arg in COMMANDS:
            return arg
        if not arg.startswith("-"):
            return None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``uwb-gateway`` console script; returns the exit status."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    saved = sys.argv
    sys.argv = [saved[0], *args_list]
    try:
        args = build_parser().parse_args(args_list)
    finally:
        sys.argv = saved
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.main(args))

