"""``uwb-gateway check-config FILE``: validate a configuration, print the effective one."""

from __future__ import annotations

import argparse
import json
import sys

from gateway.config import load_config
from gateway.errors import ConfigError


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``check-config``."""
    p.add_argument("file", nargs="?", help="configuration TOML to validate")
    p.add_argument("--default", action="store_true",
                   help="print the shipped configuration (the paper's arm) and exit")
    p.add_argument("--print", action="store_true", dest="print_config",
                   help="print the effective configuration as JSON")


def main(args: argparse.Namespace) -> int:
    """Exit 0 when valid, 2 with the key and the problem on stderr otherwise."""
    if args.default:
        from gateway.config import default_config_text

        print(default_config_text(), end="")
        return 0
    if not args.file:
        print("uwb-gateway check-config: give a FILE (or --default)", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"uwb-gateway check-config: {exc}", file=sys.stderr)
        return 2
    from solver.observability import body_geometry

    for finding in body_geometry(cfg.body).findings:  # errors were refused above
        print(f"{args.file}: warning: body: {finding.message}", file=sys.stderr)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
    else:
        print(f"{args.file}: OK (gateway {cfg.gateway_id}, body {cfg.body.name}, "
              f"{cfg.body.n_anchors} anchors, {cfg.body.n_agents} agents, "
              f"solver {cfg.solver.name}, predictor {cfg.predictor.name})")
    return 0
