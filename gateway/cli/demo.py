"""``uwb-gateway demo``: simulated hub on a pty → the daemon → the live watch view.

Starts ``uwb-sim`` on a pseudo-terminal (with its ground-truth file; body shadowing on
unless ``--shadowing off``, so the torso blocks links as it would on a wearer) and
``uwb-gateway run`` on that pty, both as subprocesses, on a free loopback Zenoh port; shows the live
poses with their error against the simulator's truth for ``--duration`` seconds, then
stops both (SIGTERM) and prints a summary: RMSE per agent next to its Cramér–Rao bound,
iterations, latency and drops. With ``--view`` it also serves the browser view
(:mod:`gateway.view`) on loopback, prints its URL and runs until Ctrl-C unless a
``--duration`` is given.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from gateway.child import ChildProcess
from gateway.cli.view import DEFAULT_HTTP
from gateway.config import KNOWN_PREDICTORS

if TYPE_CHECKING:
    from gateway.view.server import ViewServer
    from solver.body import Body


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``demo``."""
    p.add_argument("--duration", type=float,
                   help="seconds of live view once poses flow (default 12; with --view "
                        "until Ctrl-C)")
    p.add_argument("--rate", type=float, default=100.0, help="round rate, Hz (default 100)")
    p.add_argument("--body", default="paper_arm", help="built-in body (default paper_arm)")
    p.add_argument("--motion", default="walk", help="simulated motion (default walk)")
    p.add_argument("--clock-case", help="clock case of the simulation and the solver")
    p.add_argument("--seed", type=int, default=1, help="simulation seed")
    p.add_argument("--shadowing", choices=("on", "off"), default="on",
                   help="the simulator's body shadowing: the torso blocks the links that "
                        "cross it (biased, lower quality, sometimes missed; default on, "
                        "docs/sim.md)")
    p.add_argument("--predictor", choices=KNOWN_PREDICTORS,
                   help="warm-start predictor of the gateway's single-round solve, with "
                        "--no-tracker (default: the configuration's, previous)")
    p.add_argument("--no-tracker", action="store_true",
                   help="publish the single-round solve instead of the tracked pose "
                        "([tracker] enabled = false)")
    p.add_argument("--startup-timeout", type=float, default=300.0,
                   help="seconds to wait for the first pose (the first start compiles "
                        "the solver)")
    p.add_argument("--view", nargs="?", const=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"also serve the live view in the browser (default {DEFAULT_HTTP})")


def _crlb_reference(body: Body, truth_file: Path, every: int = 10) -> dict[str, float]:
    """RMS over the run of each agent's Cramér–Rao position bound at the true poses, m."""
    import json

    import numpy as np

    from solver.api import Angles
    from solver.crlb import crlb

    acc: dict[str, list[float]] = {n: [] for n in body.agent_names}
    with open(truth_file, encoding="utf-8") as fh:
        for i, line in enumerate(fh):
            if i % every:
                continue
            d = json.loads(line)
            if "agents" not in d or "azimuth" not in d:
                continue
            sigma = np.repeat(np.array([a["sigma_m"] for a in d["agents"]])[:, None],
                              body.n_anchors, axis=1)
            r = crlb(body, Angles(np.array(d["azimuth"]), np.array(d["polar"])), sigma)
            for k, n in enumerate(body.agent_names):
                acc[n].append(float(r.rmse_bound_m[k]))
    return {n: float(np.sqrt(np.mean(np.square(v)))) for n, v in acc.items() if v}


def _start_view(address: str, endpoint: str) -> ViewServer | None:
    """The browser view of the demo's gateway, serving; None (reason printed) if it
    cannot start, e.g. the address is in use."""
    from gateway.errors import GatewayError
    from gateway.view.server import ViewServer, parse_http_address
    from gateway.zenoh_io import client_config

    try:
        host, port = parse_http_address(address)
        view = ViewServer(host, port, ["demo"], client_config(connect=[endpoint],
                                                              shared_memory=False))
    except GatewayError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return None
    view.start()
    print(f"demo: live view at {view.url} (open it in a browser)", flush=True)
    return view


def main(args: argparse.Namespace) -> int:
    """Run the demo; 0 when poses flowed and everything stopped cleanly."""
    from gateway.cli.watcher import Watcher, format_summary
    from solver.body import builtin_body

    body = builtin_body(args.body)
    if args.clock_case:
        body = body.with_clock_case(args.clock_case)
    from gateway.zenoh_io import free_loopback_port

    port = free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    view = _start_view(args.view, ep) if args.view else None
    if args.view and view is None:
        return 2
    duration = args.duration if args.duration is not None else (None if view else 12.0)
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        env.pop(k, None)
    interrupted = {"yes": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        interrupted["yes"] = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    with tempfile.TemporaryDirectory(prefix="uwb-demo-") as tmp:
        link = Path(tmp) / "hub0"
        truth = Path(tmp) / "truth.jsonl"
        cfg = Path(tmp) / "gateway.toml"
        cfg.write_text(
            f'[gateway]\nid = "demo"\n[body]\nbuiltin = "{args.body}"\n'
            + (f'clock_case = "{args.clock_case}"\n' if args.clock_case else "")
            + (f'[predictor]\nname = "{args.predictor}"\n' if args.predictor else "")
            + ("[tracker]\nenabled = false\n" if args.no_tracker else ""),
            encoding="utf-8",
        )
        sim_argv = [sys.executable, "-m", "sim_device", "--link", f"pty:{link}",
                    "--truth", str(truth), "--rate", str(args.rate), "--body", args.body,
                    "--motion", args.motion, "--seed", str(args.seed),
                    "--shadowing", args.shadowing]
        if args.clock_case:
            sim_argv += ["--clock-case", args.clock_case]
        print(f"demo: simulated hub ({args.body}, {args.motion}, {args.rate:g} Hz, body "
              f"shadowing {args.shadowing}) on a pty, gateway on it, Zenoh on {ep}")
        sim: ChildProcess | None = None
        gw: ChildProcess | None = None
        watcher: Watcher | None = None
        summary: dict[str, Any] = {}
        ok = False
        try:
            # The gateway first, the hub once it is ready (its liveliness token): as when
            # a hub is plugged in, so a first start's compile does not leave minutes of
            # the hub's frames unread (the port keeps what it can; the rest are lost)
            gw = ChildProcess([sys.executable, "-m", "gateway.cli", "run", "--config", str(cfg),
                               "--port", str(link), "--listen", ep], env, "gateway")
            watcher = Watcher("demo", connect=[ep], truth=truth)
            print("demo: waiting for the gateway...")
            t_wait = time.monotonic()
            end = t_wait + args.startup_timeout
            next_note = t_wait + 10.0

            def waiting(done: Callable[[], bool]) -> bool:
                """Pump the watcher until ``done()``, the start-up timeout or the gateway's
                exit; a line every 10 s, else a first start is a silent minute."""
                nonlocal next_note
                while time.monotonic() < end and not done():
                    watcher.pump(timeout_s=0.2)
                    if gw.p.poll() is not None:
                        return False
                    if time.monotonic() >= next_note:
                        next_note += 10.0
                        print(f"demo: ... {time.monotonic() - t_wait:.0f} s", flush=True)
                return done()

            if not waiting(lambda: any(v.alive for v in watcher.views.values())):
                print(f"demo: the gateway did not start:\n{gw.tail()}", file=sys.stderr)
                return 1
            sim = ChildProcess(sim_argv, env, "sim")
            if not sim.wait_line("ready", 60):
                print(f"demo: the simulator did not start:\n{sim.tail()}", file=sys.stderr)
                return 1
            if not waiting(lambda: any(v.poses for v in watcher.views.values())):
                print(f"demo: no pose from the gateway:\n{gw.tail()}", file=sys.stderr)
                return 1
            watcher.started = time.monotonic()
            if view is not None:
                print(f"demo: live view at {view.url}" + (" (Ctrl-C to stop)"
                      if duration is None else f" for {duration:g} s"), flush=True)
            watcher.run(duration)
            ok = True
        except KeyboardInterrupt:
            ok = any(v.poses for v in watcher.views.values()) if watcher else False
        finally:
            if watcher is not None:
                watcher.pump()
                summary = watcher.summary()
            gw_rc = gw.stop() if gw is not None else 0
            sim_rc = sim.stop() if sim is not None else 0
            if watcher is not None:
                watcher.close()
            if view is not None:
                view.close()
        print()
        print("summary")
        print(format_summary(summary))
        try:
            bound = _crlb_reference(body, truth)
            if bound:
                print("  Cramér–Rao bound (RMS over the run): " + ", ".join(
                    f"{n} {b * 100:.2f} cm" for n, b in bound.items()))
        except (OSError, ValueError) as exc:
            print(f"  (no CRLB reference: {exc})")
        first_start = gw is not None and any("first start:" in line for line in gw.lines)
        if args.shadowing == "on" and not args.no_tracker and not first_start:
            # what the numbers above mean: heavy shadowing is where the tracker stops
            print("  note: with body shadowing the torso blocks most links to the front "
                  "anchors; there the tracked pose is known to be worse than the "
                  "single-round solve and most rounds are marked not valid (docs/"
                  "tracking.md, 'Where it stops'); --shadowing off shows clear links")
        if first_start and gw is not None:
            swapped = any("the compiled path serves" in line for line in gw.lines)
            print("  note: the gateway's first start on this machine served the interim path "
                  "(no tracker) while the solver compiled in the background"
                  + ("; the compiled path took over during the run" if swapped else
                     ". The compile stops with the gateway and goes on at its next start "
                     "(numba keeps what it finished): a run with --duration 150, or "
                     "python -m gateway.first_start beforehand, shows the compiled path")
                  + " (docs/daemon.md, 'First start')")
        print(f"  processes: gateway exit {gw_rc}, simulator exit {sim_rc}")
        if view is None:
            print("  (the same in the browser: uwb-gateway demo --view, or make demo-view)")
        if gw_rc != 0 and gw is not None:
            print(gw.tail(), file=sys.stderr)
    return 0 if ok and gw_rc == 0 and not interrupted["yes"] else 1
