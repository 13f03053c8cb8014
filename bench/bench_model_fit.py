#!/usr/bin/env python3
"""``model_fit`` (issue 12): false alarms on a correct body over 10 minutes, and how soon
a 1 cm anchor displacement is flagged, on simulated sessions replayed through the
daemon's pipeline (hub time: the status is read once per simulated second, as the
daemon publishes it; no wall clock decides anything).

Printed: per clock case, the correct body's alarms over ``--minutes`` (target 0) and
the window ratio χ²/expected (≈ 1); per displaced anchor (each anchor, moved 1 cm along
x, y and z in turn), the first status that names it (target ≤ 10 s), which anchors
were named at some point, and the first suspect of the last status with its estimated
displacement; the cost of ``ModelFit.update`` per round against the whole
``Pipeline.process`` in the same run (the baseline).

Usage: ``python bench/bench_model_fit.py [--minutes 10] [--cases asynchronous,synchronous]``
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.calibration import model_fit_checks  # noqa: E402
from gateway.config import default_config  # noqa: E402
from gateway.pipeline import Pipeline  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402
from solver.body import Body, builtin_body  # noqa: E402


def _moved(body: Body, anchor: int, axis: int, shift_m: float) -> Body:
    def move(a: Any) -> Any:
        p = list(a.position_m)
        p[axis] += shift_m
        return replace(a, position_m=(p[0], p[1], p[2]))

    return replace(body, anchors=tuple(move(a) if i == anchor else a
                                       for i, a in enumerate(body.anchors)))


def _session(nominal: Body, simulated: Body, seconds: float, seed: int,
             motion: str) -> tuple[list[tuple[float, dict[str, Any]]], float, float]:
    """Status checks once per simulated second, and the seconds spent in
    ``ModelFit.update`` and in ``Pipeline.process`` altogether."""
    hub = SimulatedHub(SimConfig(body=simulated, motion=motion, seed=seed))
    data, _ = hub.stream(int(seconds * 100))
    cfg = replace(default_config(), body=nominal)
    pipe = Pipeline(cfg)
    spent = {"fit": 0.0, "all": 0.0}
    update = pipe.model_fit.update
    process = pipe.process

    def timed_update(*a: Any, **k: Any) -> None:
        t = time.perf_counter()
        update(*a, **k)
        spent["fit"] += time.perf_counter() - t

    def timed_process(*a: Any, **k: Any) -> Any:
        t = time.perf_counter()
        out = process(*a, **k)
        spent["all"] += time.perf_counter() - t
        return out

    pipe.model_fit.update = timed_update  # type: ignore[method-assign]
    pipe.process = timed_process  # type: ignore[method-assign]
    checks = model_fit_checks(cfg, [data], pipeline=pipe)
    return checks, spent["fit"], spent["all"]


def main(argv: list[str] | None = None) -> int:
    """Run; 0 when every target is met."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--cases", default="asynchronous,synchronous")
    ap.add_argument("--motion", default="walk")
    args = ap.parse_args(argv)
    ok = True
    for case in args.cases.split(","):
        body = builtin_body("paper_arm").with_clock_case(case)
        checks, fit_s, all_s = _session(body, body, args.minutes * 60, 21, args.motion)
        alarms = [t for t, st in checks if not st["ok"]]
        ratios = [st["ratio"] for _, st in checks[10:] if st["ratio"] is not None]
        print(f"{case}: correct body, {args.minutes:g} min of {args.motion}: "
              f"{len(alarms)} alarms in {len(checks)} checks; window χ²/expected "
              f"{min(ratios):.3f}..{max(ratios):.3f}; model_fit {fit_s / all_s:.1%} of "
              f"the pipeline's time per round", flush=True)
        ok &= not alarms
        worst = 0.0
        tops: list[bool] = []
        for anchor, a in enumerate(body.anchors):
            for axis in range(3):
                checks, _, _ = _session(body, _moved(body, anchor, axis, 0.01), 30.0,
                                        22 + anchor, args.motion)
                first = next((t for t, st in checks if a.name in st["suspect_anchors"]),
                             None)
                named = sorted({n for _, st in checks for n in st["suspect_anchors"]})
                last = checks[-1][1]
                top = last["suspect_anchors"][0] if last["suspect_anchors"] else None
                est = ("" if top is None else " (estimated shift " + ", ".join(
                    f"{1e3 * v:+.1f}" for v in last["per_anchor"][top]["shift_m"]) + " mm)")
                tops.append(top == a.name)
                print(f"{case}: {a.name} moved 1 cm along {'xyz'[axis]}: flagged at "
                      f"{'never' if first is None else f'{first:.0f} s'}; named over 30 s: "
                      f"{', '.join(named) or 'none'}; first suspect at 30 s: "
                      f"{top or 'none'}{est}", flush=True)
                worst = max(worst, first if first is not None else float("inf"))
        good = worst <= 10.0
        print(f"{case}: {'PASS' if good else 'FAIL'} every 1 cm displacement flagged "
              f"within 10 s (worst {worst:.0f} s); {'PASS' if not alarms else 'FAIL'} no "
              f"alarm on the correct body over {args.minutes:g} min; the moved anchor "
              f"named first in {sum(tops)} of {len(tops)}")
        ok &= good
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
