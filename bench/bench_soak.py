#!/usr/bin/env python3
"""Soak run of the gateway against the faulty simulator (issue 14, item 7).

The real ``uwb-sim`` (``python -m sim_device``) runs on a pty link in real time with every
fault kind at a low rate, several hub reboots and several unplug/replug cycles, writing
its ground truth (``--truth``); the real daemon (``python -m gateway.cli run``) reads the
pty and publishes on a loopback Zenoh endpoint. This process:

* subscribes through :func:`gateway.client.subscribe` for the whole run and records every
  pose's seq / hub_time / receive time and the latest status;
* runs a second subscriber that comes and goes (its own session: open, subscribe for a
  few seconds, close, pause, again);
* reads the daemon's VmRSS from ``/proc/<pid>/status`` every few seconds.

At the end it prints the RSS at warm-up and at the end (growth, least-squares slope),
the intact rounds the simulator wrote (truth file: ``delivered`` true), the poses
received, the intact rounds that were not published (by cause where the timeline tells
it), and every decoder counter of the daemon's last status beside the count expected
from the simulator's fault log. The simulator's CLI writes only the rounds' faults to
the truth file; the full per-frame fault log (status and HELLO frames, garbage bytes,
unknown-type frames, late-burst holds) is its ``SimulatedHub.fault_log``, obtained by
replaying the very same options in-process (same seed: identical frames and faults),
checked round by round against the truth file before it is used.

Targets: RSS growth ≤ 2 MB after warm-up; every intact round published; every counter
equal to the simulator's log. Each prints a PASS/FAIL line; the exit status is 0 when
the run completed (whatever the verdict), 2 when the run itself broke (a process died,
no liveliness, ...). Only loopback: tcp/127.0.0.1 on a free port, multicast scouting
off. Usage: ``python bench/bench_soak.py [--minutes 30] [--rate 100] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_e2e import stop_process  # noqa: E402

from gateway.client import Pose, Status, subscribe  # noqa: E402
from gateway.zenoh_io import client_config, free_loopback_port  # noqa: E402
from sim_device.faults import ALL_FAULTS  # noqa: E402

GID = "soak"
#: Per-frame faults after which a frame does not arrive intact (as sim_device.hub).
DESTRUCTIVE = ("flip_bits", "drop_bytes", "insert_bytes", "truncate", "lose_frames")
DAMAGING = ("flip_bits", "drop_bytes", "insert_bytes", "truncate")  # arrive, but broken
#: Reboots and unplugs as fractions of the run (kept apart from each other).
REBOOT_FRACTIONS = (0.15, 0.40, 0.65, 0.88)
UNPLUG_FRACTIONS = (0.27, 0.52, 0.77, 0.95)
UNPLUG_FOR_S = 2.0
#: Windows (s of simulation time) that attribute a missing round to an event.
AFTER_REPLUG_S = 3.0
BEFORE_UNPLUG_S = 0.5
AFTER_REBOOT_S = 3.0
#: How far after a rise of a pose's `skipped` counter its skipped rounds may lie, s.
SKIP_CREDIT_S = 2.0


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class MemSample:
    """One look at the daemon: s since the simulator started, VmRSS and its anonymous
    and file-backed parts (kB), open file descriptors, threads."""

    t_s: float
    rss_kb: int
    anon_kb: int
    file_kb: int
    fds: int
    threads: int


def mem_sample(pid: int, t_s: float) -> MemSample | None:
    """Read /proc/<pid>/status and /proc/<pid>/fd (None once the process is gone)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            st = {k: v.split() for k, _, v in (ln.partition(":") for ln in fh)}
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    return MemSample(t_s, int(st["VmRSS"][0]), int(st["RssAnon"][0]), int(st["RssFile"][0]),
                     fds, int(st["Threads"][0]))


def smaps_classes(pid: int) -> dict[str, int] | None:
    """Resident kB of the daemon's writable memory by kind of mapping, to tell where
    growth is: ``heap`` (brk: the main thread's malloc arena), ``anon_arena``
    (anonymous mappings starting on a 64 MiB boundary: glibc's malloc arenas of the
    other threads, Zenoh's and the reader's), ``anon_other`` (other anonymous mappings:
    CPython's obmalloc arenas, large mallocs, numba), ``file`` and the kernel's own
    (``stack``, ...); read-only and reserved mappings are left out."""
    out: dict[str, int] = defaultdict(int)
    try:
        with open(f"/proc/{pid}/smaps") as fh:
            kind: str | None = None
            for line in fh:
                head = line.split()
                if not head:
                    continue
                if "-" in head[0] and not head[0].endswith(":"):
                    lo, hi = (int(x, 16) for x in head[0].split("-"))
                    name = head[5] if len(head) > 5 else ""
                    if "w" not in head[1]:
                        kind = None
                    elif name == "[heap]":
                        kind = "heap"
                    elif name.startswith("["):
                        kind = name.strip("[]")
                    elif name:
                        kind = "file"
                    elif lo % (64 * 2**20) == 0 and hi - lo <= 64 * 2**20:
                        kind = "anon_arena"
                    else:
                        kind = "anon_other"
                elif head[0] == "Rss:" and kind is not None:
                    out[kind] += int(head[1])
    except OSError:
        return None
    return dict(out)


# --- the run ----------------------------------------------------------------------------

@dataclass
class Recording:
    """What the run observed."""

    #: seq, hub_time, time, skipped (cumulative) of every pose, in arrival order
    poses: list[tuple[int, float, float, int]] = field(default_factory=list)
    statuses: int = 0
    last_status: dict[str, Any] | None = None
    mem: list[MemSample] = field(default_factory=list)
    #: (s since the simulator started, resident kB by kind of mapping), every minute
    smaps: list[tuple[float, dict[str, int]]] = field(default_factory=list)
    sim_lines: list[tuple[float, str]] = field(default_factory=list)  # unix time, line
    ready_unix: float | None = None
    sim_end_s: float | None = None  # s since the simulator started
    #: second subscriber: start (s since the simulator started), length, poses, bad samples
    second_sessions: list[tuple[float, float, int, int]] = field(default_factory=list)
    sub_counts: dict[str, Any] = field(default_factory=dict)


def sim_argv(args: argparse.Namespace, link: str, truth: Path) -> list[str]:
    """The simulator's options (without the interpreter): also used for the replay."""
    duration = args.minutes * 60.0
    argv = ["--link", link, "--truth", str(truth), "--duration", f"{duration:g}",
            "--rate", f"{args.rate:g}", "--seed", str(args.seed),
            "--body", "paper_arm", "--unplug-for", f"{UNPLUG_FOR_S:g}"]
    for name in ALL_FAULTS:
        argv += [f"--{name.replace('_', '-')}", f"{args.fault_rate:g}"]
    for f in REBOOT_FRACTIONS:
        argv += ["--reboot-at", f"{round(f * duration, 1):g}"]
    for f in UNPLUG_FRACTIONS:
        argv += ["--unplug-at", f"{round(f * duration, 1):g}"]
    return argv


def _note_seq(into: list[int], _key: str, pose: Pose) -> None:
    into.append(pose.seq)


def second_subscriber(ep: str, stop: threading.Event, rec: Recording, on_s: float,
                      off_s: float, t_start: float) -> None:
    """A subscriber that comes and goes: its own session each time."""
    while not stop.is_set():
        got: list[int] = []
        t0 = time.monotonic()
        try:
            sub = subscribe(GID, functools.partial(_note_seq, got),
                            config=client_config(connect=[ep], shared_memory=False))
        except Exception as exc:  # counted as a session with no poses
            log(f"second subscriber: {exc}")
            stop.wait(off_s)
            continue
        stop.wait(on_s)
        sub.close()
        rec.second_sessions.append((t0 - t_start, time.monotonic() - t0, len(got),
                                    sub.counts.malformed + sub.counts.callback_errors))
        stop.wait(off_s)


def run(args: argparse.Namespace, out: Path) -> tuple[Recording, list[str], int]:
    """Start daemon, subscribers and simulator; return what was seen, the simulator's
    options and the simulator's exit status. Raises SystemExit(2) when the run breaks."""
    port = free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    link_path = out / "hub0"
    truth = out / "truth.jsonl"
    cfg = out / "gw.toml"
    cfg.write_text(f'[gateway]\nid = "{GID}"\n[body]\nbuiltin = "paper_arm"\n')
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    rec = Recording()
    dlog = open(out / "daemon.log", "w")  # noqa: SIM115
    slog = open(out / "sim.stderr", "w")  # noqa: SIM115
    daemon = subprocess.Popen(
        [sys.executable, "-m", "gateway.cli", "run", "--config", str(cfg), "--port",
         str(link_path), "--listen", ep, "--log-level", "WARNING"],
        env=env, cwd=str(REPO), stdin=subprocess.DEVNULL, stdout=dlog, stderr=dlog)
    sim: subprocess.Popen[str] | None = None
    stop = threading.Event()
    subs: list[Any] = []
    second: threading.Thread | None = None
    argv = sim_argv(args, f"pty:{link_path}", truth)
    try:
        alive = threading.Event()

        def on_pose(_key: str, p: Pose) -> None:
            rec.poses.append((p.seq, p.hub_time_s, p.time_unix_s, p.skipped or 0))

        def on_status(_key: str, s: Status) -> None:
            rec.statuses += 1
            rec.last_status = dict(s.fields)

        def on_alive(_key: str, up: bool) -> None:
            if up:
                alive.set()

        log(f"soak: daemon pid {daemon.pid} on {ep}; waiting for its liveliness "
            "(the first start compiles the solver)")
        main_sub = subscribe(GID, on_pose, on_status=on_status, on_liveliness=on_alive,
                             config=client_config(connect=[ep], shared_memory=False))
        subs.append(main_sub)
        t_wait = time.monotonic()
        while not alive.is_set():
            if daemon.poll() is not None:
                raise SystemExit(f"soak: the daemon exited ({daemon.returncode}) before it "
                                 f"was up; see {out / 'daemon.log'}")
            if time.monotonic() - t_wait > 900:
                raise SystemExit("soak: no liveliness token within 900 s")
            time.sleep(0.2)
        time.sleep(1.0)  # let the subscription propagate
        sim = subprocess.Popen([sys.executable, "-m", "sim_device", *argv], env=env,
                               cwd=str(REPO), stdin=subprocess.DEVNULL,
                               stdout=subprocess.PIPE, stderr=slog, text=True)
        lines: queue.Queue[str] = queue.Queue()

        def read_sim(stdout: IO[str]) -> None:
            for line in stdout:
                now = time.time()
                line = line.rstrip("\n")
                rec.sim_lines.append((now, line))
                if line == "ready":
                    rec.ready_unix = now
                lines.put(line)

        assert sim.stdout is not None
        threading.Thread(target=read_sim, args=(sim.stdout,), daemon=True).start()
        while rec.ready_unix is None:
            if sim.poll() is not None:
                raise SystemExit(f"soak: the simulator exited ({sim.returncode}) before "
                                 f"'ready'; see {out / 'sim.stderr'}")
            with contextlib.suppress(queue.Empty):
                lines.get(timeout=0.5)
        t0 = time.monotonic()
        log(f"soak: simulator running: uwb-sim {' '.join(argv)}")
        second = threading.Thread(target=second_subscriber,
                                  args=(ep, stop, rec, args.sub_on, args.sub_off, t0),
                                  daemon=True)
        second.start()
        duration = args.minutes * 60.0
        next_rss = 0.0
        next_log = 0.0
        next_smaps = 0.0
        while sim.poll() is None:
            el = time.monotonic() - t0
            if daemon.poll() is not None:
                raise SystemExit(f"soak: the daemon died ({daemon.returncode}) at {el:.0f} s;"
                                 f" see {out / 'daemon.log'}")
            if el >= next_rss:
                m = mem_sample(daemon.pid, el)
                if m is not None:
                    rec.mem.append(m)
                next_rss += args.rss_every
            if el >= next_smaps:
                sm = smaps_classes(daemon.pid)
                if sm is not None:
                    rec.smaps.append((el, sm))
                next_smaps += 60.0
            if el >= next_log:
                kb = rec.mem[-1].rss_kb if rec.mem else 0
                base = next((m.rss_kb for m in rec.mem if m.t_s >= args.warmup), None)
                growth = "" if base is None else f" ({(kb - base) / 1024:+.2f} MB since warm-up)"
                log(f"[{el:6.0f}/{duration:.0f} s] poses {len(rec.poses)}, statuses "
                    f"{rec.statuses}, RSS {kb / 1024:.1f} MB{growth}, second subscriber "
                    f"{len(rec.second_sessions)} sessions")
                next_log += args.progress_every
            time.sleep(0.2)
        rec.sim_end_s = time.monotonic() - t0
        if sim.returncode != 0:
            raise SystemExit(f"soak: the simulator failed ({sim.returncode}); see "
                             f"{out / 'sim.stderr'}")
        # let the daemon drain, and take one more RSS sample and one more status
        time.sleep(2.0)
        m = mem_sample(daemon.pid, time.monotonic() - t0)
        if m is not None:
            rec.mem.append(m)
        sm = smaps_classes(daemon.pid)
        if sm is not None:
            rec.smaps.append((time.monotonic() - t0, sm))
        n_status = rec.statuses
        end = time.monotonic() + 5.0
        while rec.statuses == n_status and time.monotonic() < end:
            time.sleep(0.1)
        stop.set()
        if second is not None:
            second.join(args.sub_on + 10)
        if daemon.poll() is not None:
            raise SystemExit(f"soak: the daemon died ({daemon.returncode}) at the end")
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(30)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
            raise SystemExit("soak: the daemon did not stop within 30 s of SIGTERM") from None
        time.sleep(1.0)  # the status sent at shutdown
        c = main_sub.counts
        rec.sub_counts = {"poses": c.poses, "statuses": c.statuses, "malformed": c.malformed,
                          "callback_errors": c.callback_errors, "last_error": c.last_error}
        return rec, argv, sim.returncode
    finally:
        stop.set()
        for s in subs:
            try:
                s.close()
            except Exception as exc:
                log(f"closing a subscription: {exc}")
        for p in (sim, daemon):
            if p is not None:
                stop_process(p)
        dlog.close()
        slog.close()


# --- the simulator's log ------------------------------------------------------------------

@dataclass
class TruthRound:
    round: int
    boot: int
    seq: int
    hub_time_s: float
    t_s: float
    faults: tuple[str, ...]
    delivered: bool
    lost: str | None


def load_truth(path: Path) -> tuple[list[TruthRound], list[dict[str, Any]]]:
    """Rounds (the few fields needed) and event lines of a truth file, streamed (a
    30-minute file holds 180,000 lines of ≈ 1 kB; sim_device.truth keeps them all)."""
    rounds: list[TruthRound] = []
    events: list[dict[str, Any]] = []
    with open(path, "rb") as fh:
        for line in fh:
            if not line.endswith(b"\n"):
                break
            d = orjson.loads(line)
            if "event" in d:
                if d["event"] != "start":
                    events.append(d)
                continue
            rounds.append(TruthRound(d["round"], d["boot"], d["seq"], d["hub_time_s"],
                                     d["t_s"], tuple(d["faults"]), d["delivered"], d["lost"]))
    return rounds, events


@dataclass
class Frame:
    """One frame the replayed hub made (plus the unknown-type frame sent before it)."""

    seq: int
    boot: int
    t_s: float
    kind: str  # RangingRound, HubStatus, Hello
    faults: tuple[str, ...]
    stream: tuple[str, ...]
    unknown_seq: int | None
    unplugged: bool  # made while the link was unplugged (truth: lost "unplugged")
    garbage_pieces: int  # 0x00-separated non-empty pieces of its garbage burst
    reboot_hello: bool = False
    held: bool = False  # held back by a late burst (released with a later frame)
    sent: bool = False  # its bytes reached the link
    overtaken: bool = False  # an unknown-type frame left while it was held back

    @property
    def intact(self) -> bool:
        return self.sent and not any(k in DESTRUCTIVE for k in self.faults)


def replay(argv: list[str]) -> tuple[list[Frame], list[dict[str, Any]], Any]:
    """Run the simulator's options again in-process, as fast as possible, up to the
    same end as the real run (sim_device.runner stops at the first emission after
    ``--duration``), and note every frame's fate from the hub's fault log and its fault
    injector (late-burst holds). Returns the frames, the hub's fault log and the hub."""
    import sim_device.hub as hub_mod
    from sim_device.cli import build_parser, config_from_args

    args = build_parser().parse_args(argv)
    hub = hub_mod.SimulatedHub(config_from_args(args))
    inj = hub.faults
    frames: list[Frame] = []
    pending: list[Frame] = []  # frames whose bytes are held back right now
    last_ff: list[Any] = [None]
    last_type: list[str] = [""]
    orig_decide = inj.decide
    orig_send = hub._send
    orig_encode = hub_mod.encode_frame

    def decide(t_s: float) -> Any:
        ff = orig_decide(t_s)
        last_ff[0] = ff
        return ff

    def encode(frame: Any) -> bytes:
        last_type[0] = type(frame).__name__
        return orig_encode(frame)

    def send(make: Any, s: int, truth_parts: Any = None) -> Any:
        hold_before = inj._hold_left
        n_log = len(hub.fault_log)
        for em in orig_send(make, s, truth_parts):
            ff = last_ff[0]
            entry = hub.fault_log[n_log] if len(hub.fault_log) > n_log else None
            unplugged = entry is not None and entry["lost"] == "unplugged"
            pieces = 0
            if "garbage" in ff.stream:
                pieces = sum(1 for p in ff.before[0].split(b"\x00") if p)
            fr = Frame(seq=(hub._seq - 1) & 0xFFFF, boot=hub._boot_index, t_s=em.t_s,
                       kind=last_type[0], faults=tuple(ff.kinds), stream=tuple(ff.stream),
                       unknown_seq=entry["unknown_seq"] if entry else None,
                       unplugged=unplugged, garbage_pieces=pieces)
            if ff.unknown_type and not unplugged:
                for p in pending:  # the unknown frame leaves ahead of them
                    p.overtaken = True
            in_burst = hold_before > 0 or "late_burst" in ff.kinds
            if in_burst and inj._hold_left > 0:
                fr.held = True
                pending.append(fr)
            elif in_burst:  # this frame releases the burst (unless the link is away)
                for p in [*pending, fr]:
                    p.sent = not unplugged and "lose_frames" not in p.faults
                pending.clear()
            else:
                fr.sent = not unplugged and "lose_frames" not in fr.faults
            frames.append(fr)
            yield em

    inj.decide = decide  # type: ignore[method-assign]
    hub._send = send  # type: ignore[method-assign]
    hub_mod.encode_frame = encode
    duration = float(args.duration)
    try:
        for em in hub.emissions():
            if em.t_s > duration:
                break
    finally:
        hub_mod.encode_frame = orig_encode
    frames = [f for f in frames if f.t_s <= duration]
    for p in pending:  # flushed at the end of the run
        if p.t_s <= duration:
            p.sent = "lose_frames" not in p.faults
    seen_boot = -1
    for f in frames:
        if f.boot != seen_boot:
            f.reboot_hello = f.boot > 0 and f.kind == "Hello"
            seen_boot = f.boot
    return frames, [e for e in hub.fault_log if e["t_s"] <= duration], hub


@dataclass
class Expected:
    counters: dict[str, int]
    notes: list[str]
    unseen_gaps: int


def expected_counters(frames: list[Frame], n_reboots: int) -> Expected:
    """Decoder counters the fault log implies, and notes on cases the decoder is known to
    read differently (a HELLO right after a lost frame looks like a reboot)."""
    c: Counter[str] = Counter()
    notes: list[str] = []
    by_boot: dict[int, list[tuple[int, bool]]] = defaultdict(list)  # (seq order, ok)
    prev: Frame | None = None
    for f in frames:
        if f.unknown_seq is not None:
            by_boot[f.boot].append((f.unknown_seq, not f.unplugged))
            if not f.unplugged:
                c["unknown_type"] += 1
        by_boot[f.boot].append((f.seq, f.intact))
        if not f.unplugged:
            c["oversize"] += "oversize" in f.stream
            c["errors"] += f.garbage_pieces
        if f.sent and any(k in DAMAGING for k in f.faults):
            c["errors"] += 2 if "duplicate" in f.faults else 1
        if f.intact:
            c[{"RangingRound": "ranging_round", "HubStatus": "hub_status",
               "Hello": "hello"}[f.kind]] += 1
            c["duplicates"] += "duplicate" in f.faults
            if f.overtaken:
                c["late"] += 1
                if f.kind == "Hello":
                    notes.append(f"HELLO seq {f.seq} (boot {f.boot}) arrives late, after a "
                                 "newer frame: the decoder reads it as a reboot")
        if (f.kind == "Hello" and not f.reboot_hello and f.intact and prev is not None
                and not prev.intact):
            notes.append(f"periodic HELLO seq {f.seq} (boot {f.boot}, t {f.t_s:.2f} s) follows "
                         f"lost frame seq {prev.seq}: the same boot (a gap, not a reboot)")
        if f.reboot_hello and not f.intact:
            notes.append(f"the HELLO of boot {f.boot} did not arrive intact: the decoder "
                         "cannot see that reboot")
        prev = f
    gaps = 0
    unseen = 0
    for seqs in by_boot.values():
        ok = [i for i, (_s, good) in enumerate(seqs) if good]
        if not ok:
            continue
        lo, hi = ok[0], ok[-1]
        gaps += sum(1 for _s, good in seqs[lo:hi + 1] if not good)
        unseen += sum(1 for _s, good in seqs[:lo] if not good)
        unseen += sum(1 for _s, good in seqs[hi + 1:] if not good)
    c["seq_gaps"] = gaps + c["late"]  # counted as a gap first, then as late
    c["hub_reboots"] = n_reboots
    c["frames"] = c["ranging_round"] + c["hub_status"] + c["hello"]
    return Expected(dict(c), notes, unseen)


# --- the analysis --------------------------------------------------------------------------

def fmt_seqs(items: list[TruthRound], n: int = 12) -> str:
    s = ", ".join(f"{r.boot}:{r.seq}@{r.t_s:.2f}s" for r in items[:n])
    return s + (f", … ({len(items) - n} more)" if len(items) > n else "")


def analyse(args: argparse.Namespace, out: Path, rec: Recording, argv: list[str]) -> list[str]:
    """The report lines (and the PASS/FAIL verdicts), also written to summary.txt."""
    lines: list[str] = []
    say = lines.append
    verdicts: list[str] = []
    duration = args.minutes * 60.0
    st = rec.last_status or {}
    say(f"soak: {args.minutes:g} min at {args.rate:g} Hz, paper arm, seed {args.seed}, every "
        f"fault kind at {args.fault_rate:g} per frame, reboots at "
        f"{[round(f * duration, 1) for f in REBOOT_FRACTIONS]} s, unplugs at "
        f"{[round(f * duration, 1) for f in UNPLUG_FRACTIONS]} s for {UNPLUG_FOR_S:g} s")
    say(f"output directory: {out}")
    done = next((ln for _t, ln in rec.sim_lines if ln.startswith("done ")), "(no done line)")
    say(f"simulator: {done}")

    # --- memory
    say("")
    say("== daemon memory (VmRSS from /proc/<pid>/status, every "
        f"{args.rss_every:g} s) ==")
    mem = rec.mem
    rss = [(m.t_s, m.rss_kb) for m in mem]
    warm = next((m for m in mem if m.t_s >= args.warmup), None)
    growth_mb = float("nan")
    if warm is None or len(mem) < 3:
        say("not enough RSS samples after warm-up")
    else:
        end = mem[-1]
        growth_mb = (end.rss_kb - warm.rss_kb) / 1024
        after = [m for m in mem if m.t_s >= warm.t_s]

        def slope(values: list[float]) -> float:
            if len(after) < 3:
                return float("nan")
            return float(np.polyfit([m.t_s for m in after], values, 1)[0]) * 3600 / 1024

        say(f"RSS at start {mem[0].rss_kb / 1024:.2f} MB ({mem[0].t_s:.0f} s), at warm-up "
            f"{warm.rss_kb / 1024:.2f} MB ({warm.t_s:.0f} s), at the end "
            f"{end.rss_kb / 1024:.2f} MB ({end.t_s:.0f} s), max "
            f"{max(m.rss_kb for m in mem) / 1024:.2f} MB")
        say(f"growth after warm-up {growth_mb:+.3f} MB; least-squares slope "
            f"{slope([m.rss_kb for m in after]):+.3f} MB/h over {len(after)} samples")
        last = [m for m in after if m.t_s >= end.t_s - (end.t_s - warm.t_s) / 3]
        if len(last) >= 3:
            s_last = float(np.polyfit([m.t_s for m in last], [m.rss_kb for m in last],
                                      1)[0]) * 3600 / 1024
            say(f"  slope over the last third ({last[0].t_s:.0f}..{end.t_s:.0f} s) "
                f"{s_last:+.3f} MB/h (a leak keeps the whole run's slope; a growth that "
                "levels off falls towards 0)")
        say(f"  anonymous {warm.anon_kb / 1024:.2f} -> {end.anon_kb / 1024:.2f} MB (slope "
            f"{slope([m.anon_kb for m in after]):+.3f} MB/h), file-backed "
            f"{warm.file_kb / 1024:.2f} -> {end.file_kb / 1024:.2f} MB; open fds "
            f"{warm.fds} -> {end.fds} (max {max(m.fds for m in mem)}), threads "
            f"{warm.threads} -> {end.threads} (max {max(m.threads for m in mem)})")
        sw = next((x for x in rec.smaps if x[0] >= args.warmup), None)
        if sw is not None and len(rec.smaps) >= 2:
            se = rec.smaps[-1]
            keys = sorted(set(sw[1]) | set(se[1]), key=lambda k: -se[1].get(k, 0))
            say(f"  by mapping, {sw[0]:.0f} s -> {se[0]:.0f} s (MB): " + ", ".join(
                f"{k} {sw[1].get(k, 0) / 1024:.2f} -> {se[1].get(k, 0) / 1024:.2f}"
                f" ({(se[1].get(k, 0) - sw[1].get(k, 0)) / 1024:+.2f})" for k in keys))
    verdicts.append(f"{'PASS' if growth_mb <= 2.0 else 'FAIL'}  RSS growth after warm-up "
                    f"{growth_mb:+.3f} MB (target ≤ 2 MB)")
    with open(out / "rss.csv", "w") as fh:
        fh.write("t_s,rss_kb,anon_kb,file_kb,fds,threads\n")
        fh.writelines(f"{m.t_s:.1f},{m.rss_kb},{m.anon_kb},{m.file_kb},{m.fds},{m.threads}\n"
                      for m in mem)

    # --- the simulator's log
    rounds, events = load_truth(out / "truth.jsonl")
    frames, fault_log, _hub = replay(argv)
    rr = [f for f in frames if f.kind == "RangingRound"]
    same = len(rr) == len(rounds) and all(
        (f.boot, f.seq, f.faults, f.unplugged) == (r.boot, r.seq, r.faults, r.lost == "unplugged")
        for f, r in zip(rr, rounds, strict=False))
    reboots = [e for e in events if e["event"] == "reboot"]
    unplugs = [e for e in events if e["event"] == "unplug"]
    replugs = [e for e in events if e["event"] == "replug"]
    say("")
    say("== the simulator's log (baseline) ==")
    say(f"truth file: {len(rounds)} rounds, events: {len(reboots)} reboots, {len(unplugs)} "
        f"unplugs, {len(replugs)} replugs")
    say(f"replayed fault log (same options in-process): {len(frames)} frames, "
        f"{len(fault_log)} fault-log entries; matches the truth file round by round: "
        f"{'yes' if same else 'NO: the counter baseline below is unreliable'}")
    kinds = Counter(k for e in fault_log for k in e["kinds"] + e["stream"])
    say("faults applied: " + ", ".join(f"{k} {kinds.get(k, 0)}" for k in ALL_FAULTS))
    intact = [r for r in rounds if r.delivered]
    lost_fault = sum(r.lost == "fault" for r in rounds)
    lost_unplug = sum(r.lost == "unplugged" for r in rounds)
    say(f"rounds written intact (truth delivered=true) {len(intact)}; destroyed by a fault "
        f"{lost_fault}; swallowed by an unplug {lost_unplug}")
    # the replay's rounds line up with the truth's one by one (checked above)
    frame_of = dict(enumerate(rr)) if same else {}
    not_sent = [r for i, r in enumerate(rounds) if r.delivered and i in frame_of
                and not frame_of[i].sent]
    truth_lost_but_sent = [f for f in rr if f.unplugged and f.sent]
    if not_sent:
        say(f"  of those, {len(not_sent)} never left the simulator (held by a late burst that "
            f"was released while unplugged): {fmt_seqs(not_sent)}")
    if truth_lost_but_sent:
        say(f"  {len(truth_lost_but_sent)} rounds marked lost 'unplugged' were sent after the "
            "replug (held by a late burst across it)")

    # --- poses against the truth
    say("")
    say("== rounds published ==")
    t0 = rec.ready_unix or 0.0
    by_seq: dict[int, list[int]] = defaultdict(list)
    for i, r in enumerate(rounds):
        by_seq[r.seq].append(i)
    matched: dict[int, int] = {}
    unmatched = 0
    repeats = 0
    offsets: dict[int, list[float]] = defaultdict(list)
    arrivals: list[tuple[int, int]] = []  # (truth index, cumulative skipped) per pose
    for seq, hub_time, t_unix, skipped in rec.poses:
        est = t_unix - t0
        cands = by_seq.get(seq, [])
        if not cands:
            unmatched += 1
            continue
        i = min(cands, key=lambda j: abs(rounds[j].t_s - est))
        if abs(rounds[i].t_s - est) > 60.0:
            unmatched += 1
            continue
        if i in matched:
            repeats += 1
        matched[i] = matched.get(i, 0) + 1
        arrivals.append((i, skipped))
        offsets[rounds[i].boot].append(hub_time - rounds[i].hub_time_s)
    rounds_st = st.get("rounds", {})
    say(f"poses received by the subscriber {len(rec.poses)} (daemon: received "
        f"{rounds_st.get('received')}, solved {rounds_st.get('solved')}, published "
        f"{rounds_st.get('published')}, skipped {rounds_st.get('skipped')}, not converged "
        f"{rounds_st.get('not_converged')}, deadline misses {rounds_st.get('deadline_misses')})")
    say(f"poses matched to truth rounds {sum(matched.values())} (distinct rounds "
        f"{len(matched)}, published twice {repeats}, no truth round {unmatched})")
    spread = {b: (max(v) - min(v)) for b, v in offsets.items() if v}
    say("check of the match, pose hub_time − truth hub_time_s per boot (max − min, s): "
        + ", ".join(f"boot {b}: {s:.2e}" for b, s in sorted(spread.items())))
    got_destroyed = [rounds[i] for i in matched if not rounds[i].delivered]
    if got_destroyed:
        say(f"poses for rounds the truth calls lost: {len(got_destroyed)}: "
            f"{fmt_seqs(got_destroyed)}")
    missing = [(i, r) for i, r in enumerate(rounds) if r.delivered and i not in matched]
    first_pose_t = min((rounds[i].t_s for i in matched), default=0.0)
    # Rounds the hand-off skipped: a pose's cumulative `skipped` rises by the rounds
    # skipped since the previous pose. The rise can come a little before the gap (the
    # counter moves when the reader replaces a queued round, while the loop still
    # publishes older ones), so a rise is credit for the missing rounds of its own gap
    # and of the following SKIP_CREDIT_S seconds.
    missing_set = {i for i, _r in missing}
    skipped_idx: set[int] = set()
    credits: list[list[float]] = []  # [sim time of the pose, rounds not yet attributed]
    for (i_a, k_a), (i_b, k_b) in itertools.pairwise(arrivals):
        if k_b > k_a:
            credits.append([rounds[i_a].t_s, float(k_b - k_a)])
        if i_b <= i_a + 1:
            continue
        for j in range(i_a + 1, i_b):
            if j not in missing_set:
                continue
            credits = [c for c in credits if c[1] > 0
                       and rounds[j].t_s - c[0] <= SKIP_CREDIT_S]
            if credits:
                credits[0][1] -= 1
                skipped_idx.add(j)
    # The first frame the simulator sent after each (re)open of the pty (start, replugs)
    opens = [0.0] + [e["t_s"] for e in replugs]
    first_after_open: list[Frame] = []
    for t_open in opens:
        f_first = next((f for f in frames if f.t_s >= t_open and f.sent), None)
        if f_first is not None:
            first_after_open.append(f_first)
    first_keys = {(f.boot, f.seq, f.t_s) for f in first_after_open}
    say("first frame sent after each (re)open of the pty (start, replugs): "
        + ", ".join(f"{f.kind} {f.boot}:{f.seq}@{f.t_s:.2f}s" for f in first_after_open))
    causes: dict[str, list[TruthRound]] = defaultdict(list)
    for i, r in missing:
        f = frame_of.get(i)
        if f is not None and not f.sent:
            causes["never sent by the simulator (late burst released while unplugged)"].append(r)
        elif f is not None and f.overtaken:
            causes["arrived late (overtaken in a late burst)"].append(r)
        elif i in skipped_idx:
            causes["skipped by the daemon's hand-off (the poses' 'skipped' counter rose "
                   f"within {SKIP_CREDIT_S:g} s before)"].append(r)
        elif (r.boot, r.seq, r.t_s) in first_keys:
            causes["the first frame after the pty was (re)opened"].append(r)
        elif r.t_s < first_pose_t:
            causes["before the daemon's first pose (start-up)"].append(r)
        elif any(e["t_s"] <= r.t_s < e["t_s"] + AFTER_REPLUG_S for e in replugs):
            causes[f"within {AFTER_REPLUG_S:g} s after a replug"].append(r)
        elif any(e["t_s"] - BEFORE_UNPLUG_S <= r.t_s < e["t_s"] for e in unplugs):
            causes[f"within {BEFORE_UNPLUG_S:g} s before an unplug"].append(r)
        elif any(e["t_s"] <= r.t_s < e["t_s"] + AFTER_REBOOT_S for e in reboots):
            causes[f"within {AFTER_REBOOT_S:g} s after a reboot"].append(r)
        else:
            causes["elsewhere (published but not delivered to the subscriber, or lost "
                   "in the daemon)"].append(r)
    say(f"intact rounds not published (no pose received): {len(missing)} of {len(intact)}")
    for cause, items in sorted(causes.items(), key=lambda kv: -len(kv[1])):
        say(f"  {len(items):6d}  {cause}: {fmt_seqs(items)}  (boot:seq@t)")
    pub = rounds_st.get("published")
    say(f"  daemon's own counts: rounds received {rounds_st.get('received')} (intact rounds "
        f"written {len(intact)}: {len(intact) - (rounds_st.get('received') or 0)} never "
        f"reached the solver loop), skipped by the newest-wins hand-off "
        f"{rounds_st.get('skipped')}, published {pub}, of which not received by the "
        f"subscriber {None if pub is None else pub - len(rec.poses)}")
    verdicts.append(f"{'PASS' if not missing else 'FAIL'}  intact rounds published: "
                    f"{len(intact) - len(missing)} of {len(intact)} (target: all)")

    # --- counters
    say("")
    say("== daemon counters (last uwb/soak/status) against the simulator's fault log ==")
    exp = expected_counters(frames, len(reboots))
    dec = st.get("decoder", {})
    errs = st.get("decoder_errors", {})
    got_errors = sum(dec.get(k, 0) for k in ("cobs_error", "crc_error", "bad_length",
                                              "bad_version", "bad_field"))
    rows = [
        ("seq_gaps", dec.get("seq_gaps"), exp.counters.get("seq_gaps", 0),
         "frames lost (fault/unplug) between two arrived frames of a boot, + late"),
        ("hub_reboots", dec.get("hub_reboots"), exp.counters.get("hub_reboots", 0),
         "reboot events"),
        ("duplicates", dec.get("duplicates"), exp.counters.get("duplicates", 0),
         "intact frames sent twice"),
        ("late", dec.get("late"), exp.counters.get("late", 0),
         "held frames overtaken by an unknown-type frame"),
        ("oversize", dec.get("oversize"), exp.counters.get("oversize", 0),
         "oversize bursts sent"),
        ("unknown_type", dec.get("unknown_type"), exp.counters.get("unknown_type", 0),
         "unknown-type frames sent"),
        ("frame errors", got_errors, exp.counters.get("errors", 0),
         "damaged frames sent (×2 if duplicated) + garbage pieces; cobs+crc+length+"
         "version+field"),
        ("ranging_round", dec.get("ranging_round"), exp.counters.get("ranging_round", 0),
         "rounds sent intact"),
        ("hub_status", dec.get("hub_status"), exp.counters.get("hub_status", 0),
         "status frames sent intact"),
        ("hello", dec.get("hello"), exp.counters.get("hello", 0), "HELLOs sent intact"),
    ]
    say(f"{'counter':<14} {'daemon':>8} {'sim log':>8} {'diff':>6} {'ratio':>7}  baseline")
    all_equal = True
    for name, got, want, what in rows:
        if got is None:
            all_equal = False
            say(f"{name:<14} {'-':>8} {want:8d}  (not in the status)")
            continue
        diff = got - want
        ratio = f"{got / want:7.3f}" if want else f"{'-':>7}"
        all_equal &= diff == 0
        say(f"{name:<14} {got:8d} {want:8d} {diff:+6d} {ratio}  {what}")
    say("frame errors by reason (daemon): " + ", ".join(f"{k} {v}" for k, v in errs.items()))
    say(f"frames lost out of any gap's sight (before a boot's first / after its last arrived "
        f"frame): {exp.unseen_gaps}")
    for note in exp.notes:
        say(f"note: {note}")
    other = {k: st.get(k) for k in ("range_errors", "feed_errors", "notify_errors")}
    say(f"other: {other}, ranges {st.get('ranges')}, predictor resets "
        f"{st.get('predictor_resets')}, serial state changes "
        f"{st.get('serial', {}).get('state_changes')}, zenoh {st.get('zenoh')}")
    verdicts.append(f"{'PASS' if all_equal else 'FAIL'}  daemon counters equal to the "
                    "simulator's fault log")

    # --- subscribers
    say("")
    say("== subscribers ==")
    say(f"main subscriber: {rec.sub_counts}")
    end_s = rec.sim_end_s or float("inf")
    ses = [x for x in rec.second_sessions if x[0] + x[1] <= end_s]  # within the run
    per = [n for _t, _d, n, _e in ses]
    say(f"second subscriber (comes and goes, {args.sub_on:g} s on / {args.sub_off:g} s off): "
        f"{len(ses)} sessions within the run, {sum(per)} poses, per session min "
        f"{min(per, default=0)} / "
        f"median {int(np.median(per)) if per else 0} / max {max(per, default=0)}, "
        f"sessions with no pose {sum(1 for n in per if n == 0)}, bad samples "
        f"{sum(e for *_x, e in ses)}")

    plot(out, rss, args.warmup, reboots, unplugs)
    say(f"RSS plot: {out / 'rss.png'}; samples: {out / 'rss.csv'}")
    say("")
    say("== verdict ==")
    lines.extend(verdicts)
    return lines


def plot(out: Path, rss: list[tuple[float, int]], warmup: float,
         reboots: list[dict[str, Any]], unplugs: list[dict[str, Any]]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    if not rss:
        return
    fig, ax = plt.subplots(figsize=(9, 4))
    t = np.array([x for x, _ in rss]) / 60
    ax.plot(t, np.array([k for _, k in rss]) / 1024, lw=1, label="daemon VmRSS")
    ax.axvline(warmup / 60, color="grey", ls=":", label="end of warm-up")
    for i, e in enumerate(reboots):
        ax.axvline(e["t_s"] / 60, color="tab:red", ls="--", lw=0.8,
                   label="hub reboot" if i == 0 else None)
    for i, e in enumerate(unplugs):
        ax.axvline(e["t_s"] / 60, color="tab:green", ls="-.", lw=0.8,
                   label="unplug" if i == 0 else None)
    ax.set_xlabel("time since the simulator started (min)")
    ax.set_ylabel("RSS (MB)")
    ax.set_title("uwb-gateway soak: daemon resident memory")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "rss.png", dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="run length (default 30)")
    ap.add_argument("--rate", type=float, default=100.0, help="rounds per second (default 100)")
    ap.add_argument("--fault-rate", type=float, default=3e-4,
                    help="probability per frame of each fault kind (default 3e-4)")
    ap.add_argument("--seed", type=int, default=14, help="simulator seed (default 14)")
    ap.add_argument("--warmup", type=float, default=60.0,
                    help="s after the start when the RSS baseline is taken (default 60; at "
                    "most a quarter of the run)")
    ap.add_argument("--rss-every", type=float, default=5.0, help="RSS sampling period, s")
    ap.add_argument("--progress-every", type=float, default=30.0, help="progress line, s")
    ap.add_argument("--sub-on", type=float, default=4.0,
                    help="the second subscriber stays this long (s)")
    ap.add_argument("--sub-off", type=float, default=3.0,
                    help="and is away this long (s)")
    ap.add_argument("--analyse", action="store_true",
                    help="only analyse the run saved in --out DIR (recording.json, truth)")
    ap.add_argument("--out", metavar="DIR", help="where truth, logs, rss.csv, rss.png and "
                    "summary.txt go (default: a new /tmp/uwb-soak-* directory)")
    args = ap.parse_args()
    args.warmup = min(args.warmup, args.minutes * 60 / 4)
    if args.analyse and not args.out:
        ap.error("--analyse needs --out DIR")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="uwb-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.analyse:
        saved = orjson.loads((out / "recording.json").read_bytes())
        argv = saved.pop("argv")
        for k in ("minutes", "rate", "fault_rate", "seed", "warmup", "rss_every", "sub_on",
                  "sub_off"):
            setattr(args, k, saved.pop(k))
        saved["mem"] = [MemSample(**m) for m in saved["mem"]]
        saved["poses"] = [tuple(p) for p in saved["poses"]]
        saved["sim_lines"] = [tuple(x) for x in saved["sim_lines"]]
        saved["second_sessions"] = [tuple(x) for x in saved["second_sessions"]]
        saved["smaps"] = [tuple(x) for x in saved.get("smaps", [])]
        rec = Recording(**saved)
    else:
        try:
            rec, argv, _rc = run(args, out)
        except SystemExit as exc:
            log(str(exc.code))
            return 2
        keep = {k: getattr(args, k) for k in ("minutes", "rate", "fault_rate", "seed",
                                              "warmup", "rss_every", "sub_on", "sub_off")}
        (out / "recording.json").write_bytes(orjson.dumps(
            {"argv": argv, **keep, **{k: getattr(rec, k) for k in rec.__dataclass_fields__}}))
    log("soak: run complete; replaying the simulator's fault log and analysing")
    lines = analyse(args, out, rec, argv)
    text = "\n".join(lines) + "\n"
    (out / "summary.txt").write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
