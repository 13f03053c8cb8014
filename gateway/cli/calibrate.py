"""``uwb-gateway calibrate CAPTURE… --output BODY.toml``: the wearer's body from sessions.

Progress goes to stderr, the summary table (each parameter: nominal, estimate, 1σ,
change, verdict) to stdout, the body to ``--output`` in the ``docs/body.md`` schema,
the details to ``--report`` as JSON. See ``docs/calibration.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from gateway.cli.options import config_from_args
from gateway.errors import GatewayError

if TYPE_CHECKING:
    from solver.calibrate import Parameter


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``calibrate``."""
    p.add_argument("captures", nargs="+", metavar="CAPTURE",
                   help="capture files or --record directories of the same wearer")
    p.add_argument("--config", "-c", metavar="FILE",
                   help="configuration TOML whose body is the nominal one (default: the "
                        "shipped paper-arm configuration)")
    p.add_argument("--output", "-o", required=True, metavar="BODY.toml",
                   help="where to write the calibrated body")
    p.add_argument("--report", metavar="REPORT.json",
                   help="also write every parameter, its sigma and verdict, the weak "
                        "combinations, correlations and residuals as JSON")


def main(args: argparse.Namespace) -> int:
    """Calibrate; 0 on success, 2 on bad inputs or a calibration that cannot run."""
    from gateway.calibration import report_dict, run_calibration
    from solver.body_toml import write_body
    from solver.errors import BodyError

    try:
        for cap in args.captures:
            if not Path(cap).exists():
                raise GatewayError(f"{cap}: no such capture file or directory")
        out = Path(args.output)
        if out.is_dir():
            raise GatewayError(f"--output {out}: is a directory; give a file name")
        if not out.parent.exists():
            raise GatewayError(f"--output {out}: directory {out.parent} does not exist")
        cfg = config_from_args(args)
        outcome = run_calibration(cfg, args.captures,
                                  progress=lambda line: print(line, file=sys.stderr,
                                                              flush=True))
        header = [f"Calibrated by uwb-gateway calibrate from {', '.join(args.captures)}",
                  f"(nominal body {cfg.body.name}; {outcome.result.rounds} rounds)."]
        if not outcome.accepted:
            header.append("The calibration did not track the sessions better: nominal values.")
        write_body(outcome.body, out, header)
        if args.report:
            Path(args.report).write_text(
                json.dumps(_clean(report_dict(outcome, args.captures)), indent=1,
                           allow_nan=False) + "\n", encoding="utf-8")
    except (GatewayError, BodyError, OSError, ValueError) as exc:
        print(f"uwb-gateway calibrate: {exc}", file=sys.stderr)
        return 2
    print(_table(outcome.result.parameters))
    print(f"residual RMS {outcome.result.residual_rms_before_m * 1e3:.2f} mm -> "
          f"{outcome.result.residual_rms_after_m * 1e3:.2f} mm; tracking median residual "
          f"{outcome.fit_nominal_m * 1e3:.2f} mm -> {outcome.fit_calibrated_m * 1e3:.2f} mm; "
          f"written: {args.output} ({'calibrated' if outcome.accepted else 'nominal'})")
    for w in outcome.result.weak:
        print(f"not determined: {', '.join(f'{k} {v:+.2f}' for k, v in w.loadings.items())}"
              f": {w.advice}")
    return 0


def _clean(v: object) -> object:
    """``v`` with every non-finite float as None (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _table(params: tuple[Parameter, ...]) -> str:
    rows = [("parameter", "nominal", "estimate", "1 sigma", "change", "verdict")]
    for p in params:
        scale, unit = (1e3, "mm") if p.unit == "m" else (1.0, "ticks")
        rows.append((p.name, f"{p.nominal * scale:.2f}", f"{p.estimate * scale:.2f}",
                     f"{p.sigma * scale:.2f}" if math.isfinite(p.sigma) else "-",
                     f"{p.change * scale:+.2f} {unit}", p.verdict))
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
