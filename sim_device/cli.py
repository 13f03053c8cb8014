"""``uwb-sim``: a simulated anchor hub on a pty, serial device, TCP port or file.

Stdout carries a small line protocol for programs that start the simulator (each
line flushed as it is written; diagnostics go to stderr):

    pty: /tmp/hub0            the link, once it exists (tcp: 127.0.0.1:PORT,
                              serial: DEV, file: PATH)
    truth: /tmp/truth.jsonl   if --truth was given
    ready                     the link is open; frames follow (for tcp: as soon
                              as the first client connects)
    event: unplug             the pty and its symlink are gone ...
    event: replug             ... and back (followed by the link line again)
    event: reboot_start / event: reboot
    done rounds=N frames=M bytes=B dropped=D sim_s=S

Exit status: 0 at the end of the run or on SIGINT/SIGTERM (the symlink is removed),
2 for bad options or a link that cannot be opened.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import IO

from sim_device.clocks import TYPICAL_OSCILLATOR, ClockSettings, OscillatorSettings
from sim_device.errors import ConfigError, SimError
from sim_device.faults import ALL_FAULTS, FAULT_HELP, FaultConfig
from sim_device.hub import SimConfig, SimulatedHub
from sim_device.links import open_link
from sim_device.motion import MOTIONS
from sim_device.radio import RadioConfig
from sim_device.runner import run
from sim_device.shadowing import ShadowingConfig
from sim_device.wearer import WearerPerturbation
from solver.body import BUILTIN_BODIES, CLOCK_CASES
from solver.body_toml import write_body
from solver.errors import BodyError

_EPILOG = """\
examples:
  uwb-sim --link pty:/tmp/hub0 --truth /tmp/truth.jsonl
      paper arm walking, 100 Hz, in real time on a pty at /tmp/hub0; then
      uwb-gateway run --port /tmp/hub0 (or any serial reader) reads it.
  uwb-sim --body full_body --motion random --clock-case group --link file:cap.bin \\
          --duration 30 --truth cap.truth.jsonl
      a 30 s capture written as fast as possible.
  uwb-sim --link tcp:0 --lose-frames 0.01 --flip-bits 0.01 --reboot-at 5
      a faulty hub for socket://127.0.0.1:PORT (the port is printed).
  uwb-sim --link pty:/tmp/hub0 --unplug-at 3 --unplug-for 2 --duration 10
      the pty and /tmp/hub0 vanish at 3 s and return at 5 s.
  uwb-sim --link pty:/tmp/hub0 --shadowing on --motion random
      the torso blocks the links that cross it: biased, low-quality or missed.

See docs/sim.md for the truth-file format, the noise model and the faults."""


def _fault_at(text: str) -> tuple[str, float]:
    name, sep, t = text.partition("@")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KIND@SECONDS, e.g. flip_bits@2.5")
    name = name.replace("-", "_")
    if name not in ALL_FAULTS:
        raise argparse.ArgumentTypeError(
            f"{name!r}: unknown fault; choose one of {', '.join(ALL_FAULTS)}"
        )
    try:
        return name, float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {t!r} is not a number of seconds") from None


def build_parser() -> argparse.ArgumentParser:
    """The ``uwb-sim`` argument parser."""
    p = argparse.ArgumentParser(
        prog="uwb-sim",
        description="Simulated UWB anchor hub speaking hub protocol v1: a moving body, "
        "clocks, ranging noise and optional faults, on a pty, serial device, TCP port "
        "or capture file, with the ground truth alongside.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("body and motion")
    g.add_argument("--body", default="paper_arm",
                   help=f"built-in body ({', '.join(BUILTIN_BODIES)}) or a TOML file "
                   "(default paper_arm)")
    g.add_argument("--motion", default="walk", choices=MOTIONS,
                   help="built-in motion (default walk)")
    g.add_argument("--motion-file", metavar="FILE",
                   help="replay joint angles from CSV (t_s, az, polar per agent) or JSON lines "
                   "(a --truth file works); overrides --motion")
    g.add_argument("--clock-case", choices=CLOCK_CASES,
                   help="regroup the agents' clocks (default: the body's own grouping)")
    g.add_argument("--rate", type=float, default=100.0, metavar="HZ",
                   help="ranging rounds per second (default 100)")
    g.add_argument("--wearer-perturb", metavar="SPEC",
                   help="simulate a wearer that differs from the body file, e.g. "
                   "limbs=0.02,anchors=0.01,delays=25: limb lengths +-0.02 m, anchors moved "
                   "up to 0.01 m, antenna delays +-25 ticks (rx_delays=, tx_delays= "
                   "separately); the gateway keeps the file's body (docs/sim.md)")
    g.add_argument("--wearer-seed", type=int, metavar="N",
                   help="seed of the wearer's draw (default: --seed)")
    g.add_argument("--wearer-out", metavar="FILE",
                   help="write the simulated (true) body as a body TOML file")
    g.add_argument("--blink-spacing", type=float, metavar="S",
                   help="time between two agents' blinks in a round (default 1 ms, less if "
                   "the round would not fit)")

    g = p.add_argument_group("output")
    g.add_argument("--link", required=True, metavar="SPEC",
                   help="pty:PATH (symlink to a new pty), serial:DEVICE, tcp:PORT "
                   "(127.0.0.1; 0 = any free port) or file:PATH")
    g.add_argument("--baudrate", type=int, default=921_600,
                   help="line rate of the hub's UART (default 921600): serial: opens the port "
                   "at it; pty: frames are paced to it in real time (10 bits per byte); "
                   "0 = unlimited")
    g.add_argument("--truth", metavar="FILE", help="write the ground truth as JSON lines")
    g.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds of simulation time")
    g.add_argument("--rounds", type=int, metavar="N", help="stop after N ranging rounds")
    g.add_argument("--fast", action="store_true",
                   help="as fast as possible instead of real time (file: is always fast)")
    g.add_argument("--seed", type=int, default=0, help="random seed (default 0); equal "
                   "options and seed give identical bytes")
    g.add_argument("--start-seq", type=int, default=65_000,
                   help="first frame's seq (default 65000: the 16-bit wrap comes within "
                   "seconds)")

    g = p.add_argument_group("radio and clocks")
    g.add_argument("--sigma-m", type=float, metavar="M",
                   help="total ranging std incl. tick rounding, m (default: the body's, "
                   "0.0031623)")
    g.add_argument("--no-quantisation-compensation", action="store_true",
                   help="draw the Gaussian with the full sigma; rounding then adds "
                   "4.69 mm/sqrt(12) on top")
    g.add_argument("--nlos-prob", type=float, default=0.0, metavar="P",
                   help="probability per reception of a multipath/NLOS bias (low quality)")
    g.add_argument("--nlos-bias", type=float, nargs=2, default=(0.05, 0.5),
                   metavar=("LO_M", "HI_M"), help="NLOS bias range, m (default 0.05 0.5)")
    g.add_argument("--miss-prob", type=float, default=0.0, metavar="P",
                   help="probability per reception of a miss (quality 0)")
    g.add_argument("--drift-ppm", type=float, default=20.0, metavar="PPM",
                   help="agent clock rate errors uniform in +-PPM (default 20)")
    g.add_argument("--jitter-s", type=float, default=0.0, metavar="S",
                   help="std of the agents' transmit-instant jitter, s (default 0)")
    g.add_argument("--dead-anchor", type=int, action="append", default=[], metavar="I",
                   help="anchor index I hears nothing and is reported unhealthy (repeatable)")
    g.add_argument("--clock-start", choices=("near_wrap", "random"), default="near_wrap",
                   help="counters start within seconds of the 40-bit wrap (default) or "
                   "anywhere")
    g.add_argument("--oscillator", choices=("ideal", "typical"), default="ideal",
                   help="agent clock groups' oscillator noise: ideal (default) or typical "
                   f"of a UWB radio's crystal (white phase {TYPICAL_OSCILLATOR.white_phase_s:g} "
                   f"s, random-walk frequency with Allan deviation "
                   f"{TYPICAL_OSCILLATOR.freq_rw_adev_1s:g} at 1 s)")
    g.add_argument("--phase-noise-s", type=float, metavar="S",
                   help="white phase noise of the group oscillators, std per reading, s "
                   "(default: the --oscillator preset's)")
    g.add_argument("--freq-rw-adev", type=float, metavar="ADEV",
                   help="random-walk frequency noise of the group oscillators, as its Allan "
                   "deviation at 1 s (grows as sqrt(tau); default: the --oscillator preset's)")

    sh = ShadowingConfig()
    g = p.add_argument_group("body shadowing (the body's [torso] blocks the links that cross "
                             "it; docs/sim.md)")
    g.add_argument("--shadowing", choices=("on", "off"), default="off",
                   help="decide line of sight geometrically every round (default off)")
    g.add_argument("--shadow-bias-m", type=float, default=sh.bias_mean_m, metavar="M",
                   help="mean extra range of a shadowed reception, log-normal, m "
                   f"(default {sh.bias_mean_m:g})")
    g.add_argument("--shadow-bias-sigma", type=float, default=sh.bias_sigma_ln,
                   metavar="S", help="standard deviation of the bias's logarithm "
                   f"(default {sh.bias_sigma_ln:g}: 90 %% within 0.4..2x the mean)")
    g.add_argument("--shadow-quality", type=int, nargs=2, default=sh.quality,
                   metavar=("LO", "HI"), help="quality byte of shadowed receptions, uniform "
                   f"(default {sh.quality[0]} {sh.quality[1]}; line of sight: 200 255)")
    g.add_argument("--shadow-miss-prob", type=float, default=sh.miss_prob, metavar="P",
                   help="probability that a shadowed reception is missed (quality 0) "
                   f"(default {sh.miss_prob:g})")

    g = p.add_argument_group("faults (rates are probabilities per frame)")
    for name in ALL_FAULTS:
        g.add_argument(f"--{name.replace('_', '-')}", type=float, default=0.0, metavar="RATE",
                       dest=f"fault_{name}", help=FAULT_HELP[name])
    g.add_argument("--late-burst-frames", type=int, default=5, metavar="N",
                   help="frames held back and sent together by a late burst (default 5)")
    g.add_argument("--fault-at", type=_fault_at, action="append", default=[],
                   metavar="KIND@S", help="one fault at a time, e.g. flip_bits@2.5 "
                   "(repeatable)")
    g.add_argument("--reboot-at", type=float, action="append", default=[], metavar="S",
                   help="hub reboot at S seconds (repeatable)")
    g.add_argument("--reboot-gap", type=float, default=0.5, metavar="S",
                   help="a rebooting hub is silent this long (default 0.5)")
    g.add_argument("--unplug-at", type=float, action="append", default=[], metavar="S",
                   help="unplug the link at S seconds (repeatable)")
    g.add_argument("--unplug-for", type=float, default=2.0, metavar="S",
                   help="how long the link stays unplugged (default 2)")
    g.add_argument("--unplug-reboots", action="store_true",
                   help="the hub loses power while unplugged and reboots on replug")
    return p


def _oscillator(args: argparse.Namespace) -> OscillatorSettings:
    """The preset of ``--oscillator``, with ``--phase-noise-s`` / ``--freq-rw-adev``
    replacing its values where given."""
    preset = TYPICAL_OSCILLATOR if args.oscillator == "typical" else OscillatorSettings()
    return OscillatorSettings(
        white_phase_s=(preset.white_phase_s if args.phase_noise_s is None
                       else args.phase_noise_s),
        freq_rw_adev_1s=(preset.freq_rw_adev_1s if args.freq_rw_adev is None
                         else args.freq_rw_adev),
    )


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """The :class:`SimConfig` the options describe.

    Raises:
        SimError: an option value is out of range.
    """
    rates = {name: getattr(args, f"fault_{name}") for name in ALL_FAULTS
             if getattr(args, f"fault_{name}")}
    return SimConfig(
        body=args.body,
        motion=args.motion,
        motion_file=args.motion_file,
        clock_case=args.clock_case,
        rate_hz=args.rate,
        seed=args.seed,
        blink_spacing_s=args.blink_spacing,
        start_seq=args.start_seq,
        clocks=ClockSettings(drift_ppm=args.drift_ppm, start=args.clock_start,
                             oscillator=_oscillator(args)),
        radio=RadioConfig(
            sigma_m=args.sigma_m,
            compensate_quantisation=not args.no_quantisation_compensation,
            nlos_prob=args.nlos_prob,
            nlos_bias_m=tuple(args.nlos_bias),
            miss_prob=args.miss_prob,
            jitter_s=args.jitter_s,
            dead_anchors=tuple(args.dead_anchor),
        ),
        shadowing=ShadowingConfig(
            enabled=args.shadowing == "on",
            bias_mean_m=args.shadow_bias_m,
            bias_sigma_ln=args.shadow_bias_sigma,
            quality=(args.shadow_quality[0], args.shadow_quality[1]),
            miss_prob=args.shadow_miss_prob,
        ),
        wearer=(None if args.wearer_perturb is None
                else WearerPerturbation.parse(args.wearer_perturb)),
        wearer_seed=args.wearer_seed,
        faults=FaultConfig(
            rates=rates,
            at=tuple(args.fault_at),
            reboot_at=tuple(args.reboot_at),
            reboot_gap_s=args.reboot_gap,
            unplug_at=tuple(args.unplug_at),
            unplug_for_s=args.unplug_for,
            unplug_reboots=args.unplug_reboots,
            late_burst_frames=args.late_burst_frames,
        ),
    )


def _write_wearer(hub: SimulatedHub, args: argparse.Namespace) -> None:
    """Write the simulated body to ``--wearer-out``.

    Raises:
        ConfigError: the file cannot be written.
    """
    seed = args.seed if args.wearer_seed is None else args.wearer_seed
    try:
        write_body(hub.body, args.wearer_out, header=(
            f"The true body of a uwb-sim session: {hub.nominal_body.name} perturbed by "
            f"{args.wearer_perturb or 'nothing'}, wearer seed {seed}.",))
    except BodyError as exc:
        raise ConfigError(f"--wearer-out: {exc}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``uwb-sim``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.duration is not None and args.duration < 0:
        parser.error("--duration must be >= 0")
    if args.rounds is not None and args.rounds < 0:
        parser.error("--rounds must be >= 0")
    if args.baudrate < 0:
        parser.error("--baudrate must be >= 0")
    stop = {"flag": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop["flag"] = True

    quiet = {"stdout_gone": False}

    def say(line: str) -> None:
        # A parent that stopped reading must not kill the hub (or leave its symlink).
        if quiet["stdout_gone"]:
            return
        try:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()
        except (BrokenPipeError, ValueError, OSError):
            quiet["stdout_gone"] = True
            with contextlib.suppress(OSError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    truth: IO[str] | None = None
    try:
        try:
            hub = SimulatedHub(config_from_args(args))
            if args.wearer_out:
                _write_wearer(hub, args)
            link = open_link(args.link, args.baudrate or 921_600)
        except SimError as exc:
            print(f"uwb-sim: error: {exc}", file=sys.stderr)
            return 2
        with link:
            if args.truth:
                try:
                    truth = open(Path(args.truth), "w", encoding="utf-8", buffering=1)  # noqa: SIM115
                except OSError as exc:
                    print(f"uwb-sim: error: --truth {args.truth}: {exc.strerror or exc}",
                          file=sys.stderr)
                    return 2
                truth.write(json.dumps(hub.start_record(args.motion_file or args.motion)) + "\n")
            say(link.description)
            if args.truth:
                say(f"truth: {args.truth}")
            say("ready")
            print(f"uwb-sim: body {hub.body.name} ({hub.body.clock_case} clocks), "
                  f"{args.rate:g} Hz, seed {args.seed}", file=sys.stderr)
            link.wait_reader(lambda: stop["flag"])
            realtime = link.realtime_default and not args.fast
            try:
                stats = run(hub, link, realtime=realtime, duration_s=args.duration,
                            n_rounds=args.rounds, truth=truth, say=say,
                            should_stop=lambda: stop["flag"],
                            baudrate=args.baudrate if link.models_uart else None,
                            warn=lambda msg: print(f"uwb-sim: warning: {msg}",
                                                   file=sys.stderr))
            except SimError as exc:
                print(f"uwb-sim: error: {exc}", file=sys.stderr)
                return 2
        say(f"done rounds={stats.rounds} frames={stats.frames} bytes={stats.bytes_written} "
            f"dropped={stats.bytes_dropped} sim_s={stats.sim_time_s:.3f}")
        return 0
    finally:
        if truth is not None:
            truth.close()
        for s, h in old.items():
            signal.signal(s, h)
