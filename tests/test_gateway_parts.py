"""The daemon's building blocks: notify protocol, newest-wins hand-off, statistics, recorder."""

from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

import numpy as np
import pytest
from gateway_helpers import NotifySocket
from hypothesis import given
from hypothesis import strategies as st

from gateway.config import default_config
from gateway.daemon import Daemon
from gateway.errors import CaptureError, RecordError
from gateway.handoff import HandoffLimits, LoadTracker, NewestWins, handoff_limits
from gateway.recorder import Recorder, capture_files, read_capture
from gateway.sd_notify import ExtensionTiming, Notifier, StartupExtension, watchdog_interval_s
from gateway.stats import CpuMeter, RateMeter, SlidingWindow


def test_a_long_start_up_step_keeps_extending_systemds_start_timeout(tmp_path: Path) -> None:
    """While the step runs: EXTEND_TIMEOUT_USEC (longer than the resend interval) with a
    STATUS saying why; a short step sends nothing; past the limit the extensions stop."""
    import time

    sock = NotifySocket(tmp_path)
    try:
        n = Notifier({"NOTIFY_SOCKET": sock.address})
        with StartupExtension(n, "compiling", ExtensionTiming(0.05, 0.5, 60)) as ext:
            time.sleep(0.3)
        assert ext.sent >= 3
        msg = sock.wait_for("EXTEND_TIMEOUT_USEC=500000", timeout_s=5)
        assert msg == "EXTEND_TIMEOUT_USEC=500000\nSTATUS=compiling"
        time.sleep(0.2)
        count = sum("EXTEND_TIMEOUT_USEC" in m for _, m in sock.messages)
        assert count == ext.sent  # none after the step ended

        with StartupExtension(n, "quick", ExtensionTiming(0.5, 1.0)) as quick:
            pass
        assert quick.sent == 0

        with StartupExtension(n, "hung", ExtensionTiming(0.05, 0.5, 0.12)) as hung:
            time.sleep(0.4)
        assert 1 <= hung.sent <= 3  # stopped at the limit, though the step went on
        n.close()
    finally:
        sock.close()


def test_startup_extension_is_a_no_op_outside_systemd_and_checks_its_intervals() -> None:
    with StartupExtension(Notifier({}), "x", ExtensionTiming(0.01, 0.1)) as ext:
        import time

        time.sleep(0.05)
    assert ext.sent == 0
    with pytest.raises(ValueError, match="extend_s"):
        ExtensionTiming(every_s=10, extend_s=10)
    with pytest.raises(ValueError, match="every_s"):
        ExtensionTiming(every_s=0, extend_s=10)


@pytest.mark.parametrize("abstract", [False, True])
def test_notify_reaches_socket(tmp_path: Path, abstract: bool) -> None:
    sock = NotifySocket(tmp_path, abstract=abstract)
    try:
        n = Notifier({"NOTIFY_SOCKET": sock.address, "WATCHDOG_USEC": "200000"})
        assert n.enabled
        assert n.watchdog_interval_s == pytest.approx(0.2)
        assert n.ready(status="starting")
        assert sock.wait_for("READY=1", timeout_s=5) == "READY=1\nSTATUS=starting"
        assert n.watchdog(now=100.0)
        assert not n.watchdog(now=100.05)  # not due before half the interval
        assert n.watchdog(now=100.11)
        sock.wait_for("WATCHDOG=1", timeout_s=5)
        n.status("line one\nline two")
        assert sock.wait_for("STATUS=line one line two", timeout_s=5)
        n.close()
        assert not n.ready()
    finally:
        sock.close()


def test_notify_without_socket_is_a_noop() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog()
    n.close()


def test_notify_to_vanished_socket_counts_error(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready()
    assert n.errors == 1
    n.close()


def test_watchdog_interval_rules() -> None:
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "x"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000"}) == 5.0
    pid = str(os.getpid())
    assert watchdog_interval_s({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": pid}) == 0.001
    assert watchdog_interval_s({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}) is None


def test_handoff_newest_wins_and_counts() -> None:
    h: NewestWins[int] = NewestWins()
    assert h.get(timeout_s=0.0) is None
    assert not h.put(1)
    assert h.put(2)
    assert h.put(3)
    assert h.get(0.0) == 3
    assert h.get(0.0) is None
    assert (h.put_count, h.taken, h.skipped) == (3, 1, 2)


def test_handoff_wakes_getter_and_close() -> None:
    h: NewestWins[str] = NewestWins()
    got: list[str | None] = []
    t = threading.Thread(target=lambda: got.append(h.get(timeout_s=30)))
    t.start()
    h.put("x")
    t.join(30)
    assert got == ["x"]
    t = threading.Thread(target=lambda: got.append(h.get(timeout_s=30)))
    t.start()
    h.close()
    t.join(30)
    assert got == ["x", None]


@given(st.lists(st.integers(0, 3), min_size=1, max_size=200), st.integers(1, 5),
       st.one_of(st.none(), st.integers(0, 5)))
def test_handoff_accounting_property(ops: list[int], capacity: int,
                                     max_wait: int | None) -> None:
    """Every item put is taken, skipped or still pending; order is kept; nothing taken is
    older than allowed while a newer one waited; the bound holds. Checked step by step
    against a plain model of the rule: a put beyond the capacity drops the oldest; a get
    drops items older than max_wait while a newer one waits, then takes the oldest."""
    h: NewestWins[int] = NewestWins(capacity, max_wait)
    model: list[tuple[int, int]] = []  # (put time, item), oldest first
    skipped_model = 0
    last_taken = -1
    for i, op in enumerate(ops):
        clock = i + 1
        if op == 0:
            expect = None
            if model:
                while max_wait is not None and len(model) > 1 and clock - model[0][0] > max_wait:
                    model.pop(0)
                    skipped_model += 1
                expect = model.pop(0)[1]
            item = h.get(0.0, now_ns=clock)
            assert item == expect
            if item is not None:
                assert item > last_taken
                last_taken = item
        else:
            if len(model) >= capacity:
                model.pop(0)
                skipped_model += 1
            model.append((clock, i))
            h.put(i, t_ns=clock)
        assert h.pending == len(model) <= capacity
        assert h.skipped == skipped_model
    assert h.put_count == h.taken + h.skipped + h.pending


def test_handoff_limits_cover_a_stall_at_any_rate() -> None:
    cfg = default_config()  # wait 3 periods, at least 10 ms; 50 ms catching up; depth 8
    # 1 kHz: three periods are 3 ms, the floor makes it 10 ms; the queue holds the 51
    # rounds of the catch-up wait
    assert handoff_limits(cfg, 0.001) == HandoffLimits(10_000_000, 50_000_000, 51)
    # 100 Hz: three periods (30 ms) exceed the floor; 6 rounds fit in depth 8
    assert handoff_limits(cfg, 0.01) == HandoffLimits(30_000_000, 50_000_000, 8)
    # a catch-up wait shorter than the plain one is the plain one
    slow = dataclasses.replace(cfg, handoff_catch_up_s=0.0)
    assert handoff_limits(slow, 0.01) == HandoffLimits(30_000_000, 30_000_000, 8)
    newest = dataclasses.replace(cfg, handoff_depth=1)
    assert handoff_limits(newest, 0.001).capacity == 1
    h: NewestWins[int] = NewestWins(capacity=4)
    for k in range(4):
        h.put(k, t_ns=k)
    h.capacity = 2  # lowered at run time: the next put trims to the new size
    h.put(9, t_ns=9)
    assert h.pending == 2 and h.skipped == 3
    assert [h.get(0.0), h.get(0.0)] == [3, 9]


def test_handoff_queue_absorbs_a_hiccup_then_jumps_to_newest() -> None:
    h: NewestWins[int] = NewestWins(capacity=4, max_wait_ns=10)
    h.put(1, t_ns=100)
    h.put(2, t_ns=105)
    # Both fresh: taken in order, nothing lost.
    assert h.get(0.0, now_ns=108) == 1
    assert h.get(0.0, now_ns=108) == 2
    for k in range(6):
        h.put(10 + k, t_ns=200 + k)  # capacity 4: the two oldest go at once
    assert h.skipped == 2
    # Much later: the stale ones are skipped, the newest is taken.
    assert h.get(0.0, now_ns=300) == 15
    assert h.skipped == 5 and h.pending == 0
    with pytest.raises(ValueError):
        NewestWins(0)


def test_load_tracker_ignores_a_stall_but_not_a_slow_loop() -> None:
    period = 0.001
    load = LoadTracker()
    for _ in range(200):
        assert load.add(0.0002, period)  # 0.2 ms per 1 ms round: keeps up
    assert load.add(0.020, period)  # the thread descheduled for 20 ms: still keeps up
    assert load.add(0.016, period)
    slow = [load.add(0.0012, period) for _ in range(60)]  # really slower than the rounds
    assert not slow[-1]
    first_behind = slow.index(False)
    assert 10 < first_behind < 40  # a few dozen rounds, not one and not hundreds
    recovered = [load.add(0.0002, period) for _ in range(100)]
    assert recovered[-1]
    # near the threshold there is hysteresis: 0.45 of a period keeps a loop that keeps
    # up where it is, and one that is behind behind (no flip at every round)
    near = LoadTracker()
    assert all(near.add(0.00045, period) for _ in range(300))
    for _ in range(100):
        near.add(0.002, period)
    assert not any(near.add(0.00045, period) for _ in range(300))


def test_loop_works_off_a_stall_only_while_it_keeps_up() -> None:
    """Daemon wiring: 20 ms without the loop at 1 kHz skips nothing when it keeps up;
    a loop slower than the rounds is put back on the short wait and skips."""
    cfg = default_config()
    d = Daemon(cfg)
    d.handoff.capacity = handoff_limits(cfg, 0.001).capacity  # as the reader sets it
    for _ in range(30):
        d.loop.track_load(0.001, 0.0002)
    assert d.loop.keeping_up and d.handoff.max_wait_ns == 50_000_000
    ms = 1_000_000
    for k in range(20):  # rounds arrive every ms while the loop is stalled
        d.handoff.put(k, t_ns=k * ms)
    taken = [d.handoff.get(0.0, now_ns=(20 + k) * ms) for k in range(20)]
    assert taken == list(range(20)) and d.handoff.skipped == 0
    for _ in range(100):
        d.loop.track_load(0.001, 0.002)
    assert not d.loop.keeping_up and d.handoff.max_wait_ns == 10_000_000
    for k in range(20):
        d.handoff.put(k, t_ns=k * ms)
    assert d.handoff.get(0.0, now_ns=20 * ms) == 10  # older than 10 ms: skipped
    assert d.handoff.skipped == 10
    st = d.status()["rounds"]
    assert st["keeping_up"] is False and st["max_wait_s"] == 0.01


@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=300), st.integers(1, 50))
def test_sliding_window_matches_numpy(values: list[float], size: int) -> None:
    w = SlidingWindow(size)
    for v in values:
        w.add(v)
    window = np.array(values[-size:])
    p = w.percentiles()
    assert p["p50"] == pytest.approx(float(np.percentile(window, 50)))
    assert p["p99"] == pytest.approx(float(np.percentile(window, 99)))
    assert p["max"] == max(values[-size:])
    s = w.summary()
    assert s["count"] == len(values)
    assert s["max_ever"] == max(values)


def test_sliding_window_empty_and_bad_size() -> None:
    assert SlidingWindow(3).percentiles()["p50"] is None
    with pytest.raises(ValueError):
        SlidingWindow(0)


def test_recorder_rotates_keeps_every_byte_and_prunes(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "rec", prefix="hub0", max_file_bytes=100, max_files=0)
    data = bytes(range(256)) * 10
    for i in range(0, len(data), 37):
        rec.write(data[i:i + 37])
    rec.close()
    files = capture_files(tmp_path / "rec")
    assert len(files) > 1
    assert b"".join(read_capture(tmp_path / "rec", chunk_bytes=13)) == data
    assert rec.stats()["bytes"] == len(data)

    rec = Recorder(tmp_path / "few", prefix="hub0", max_file_bytes=100, max_files=3)
    for i in range(0, len(data), 50):
        rec.write(data[i:i + 50])
    rec.close()
    assert len(capture_files(tmp_path / "few")) == 3


def test_recorder_on_a_full_disk_keeps_its_files_counts_the_loss_and_recovers(
        tmp_path: Path) -> None:
    """The disk fills (here: a file size limit, RLIMIT_FSIZE, in a child process, so the
    kernel really refuses the writes, EFBIG, as a full disk does with ENOSPC). The
    recorder must keep its one file open instead of opening a new one per chunk (which
    made max_files prune the good records for empty ones), count every byte it could
    not record, log the episode once, and write again once space is back."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import logging, resource, signal, sys, time
        from pathlib import Path
        from gateway.recorder import Recorder, capture_files
        logging.basicConfig(level=logging.WARNING, stream=sys.stdout,
                            format="%(levelname)s %(message)s")
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
        d = Path({str(tmp_path / "rec")!r})
        old = d / "hub0-19700101T000000Z-0001.bin"  # an earlier record, must survive
        d.mkdir()
        old.write_bytes(b"x" * 10)
        rec = Recorder(d, prefix="hub0", max_file_bytes=1 << 20, max_files=2,
                       retry_s=0.05)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1000, resource.RLIM_INFINITY))
        for _ in range(40):            # 4000 bytes against a 1000-byte limit
            rec.write(b"y" * 100)
            time.sleep(0.005)
        resource.setrlimit(resource.RLIMIT_FSIZE,
                           (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        time.sleep(0.06)
        rec.write(b"z" * 100)          # space is back
        rec.close()
        st = rec.stats()
        files = capture_files(d)
        print("RESULT", st["bytes"], st["bytes_lost"], st["files"], st["errors"] > 0,
              len(files), old.exists(), files[-1].read_bytes().endswith(b"z" * 100))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    result = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")).split()[1:]
    written, lost, opened, had_errors, n_files, old_kept, recovered = result
    assert int(written) == 1000 + 100  # up to the limit, then the chunk after recovery
    assert int(lost) == 4000 - 1000  # every byte refused or skipped is counted
    assert opened == "1" and n_files == "2" and old_kept == "True"  # no churn, no pruning
    assert had_errors == "True" and recovered == "True"
    logs = [ln for ln in r.stdout.splitlines() if ln.startswith("WARNING")]
    assert len(logs) == 2, logs  # the failure once, the recovery once
    assert "failed" in logs[0] and "3000 bytes were not recorded" in logs[1]


def test_recorder_refuses_a_file_where_its_directory_should_be(tmp_path: Path) -> None:
    f = tmp_path / "capture.bin"
    f.write_bytes(b"keep me")
    with pytest.raises(RecordError, match="exists and is not a directory"):
        Recorder(f)
    assert f.read_bytes() == b"keep me"


def test_capture_errors(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="no such capture"):
        capture_files(tmp_path / "nope.bin")
    with pytest.raises(CaptureError, match=r"no \.bin record files"):
        capture_files(tmp_path)


def test_native_thread_name_shows_in_proc() -> None:
    from gateway.threadname import name_native_thread

    seen: list[str] = []

    def body() -> None:
        name_native_thread("uwb-test-thread-long-name")
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as fh:
            seen.append(fh.read().strip())

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == ["uwb-test-thread"]  # cut to the kernel's 15 bytes


def test_rate_meter_windows_and_reset() -> None:
    m = RateMeter(min_s=0.5)
    assert m.update(100, 10.0) is None  # the first reading starts the window
    assert m.update(150, 10.2) is None  # too soon for a rate
    assert m.update(600, 11.0) == pytest.approx(500.0)  # (600 - 100) / 1 s
    assert m.update(700, 11.1) == pytest.approx(500.0)  # kept between windows
    assert m.update(10, 12.0) == pytest.approx(500.0)  # counter reset: a new window
    assert m.update(310, 12.5) == pytest.approx(600.0)


def test_cpu_meter_charges_each_thread_its_own_cpu_per_round() -> None:
    """A thread that burns CPU gets it per round; an idle one next to it gets ~nothing;
    the process figure covers both; a thread that has ended reports None."""
    import time

    go, done = threading.Event(), threading.Event()
    spent: list[float] = []

    def burn() -> None:
        go.wait()
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.2:
            pass
        spent.append(time.thread_time() - t0)
        done.set()

    busy = threading.Thread(target=burn)
    idle = threading.Thread(target=done.wait)
    busy.start()
    idle.start()
    m = CpuMeter()
    m.watch("busy", busy.ident)
    m.watch("idle", idle.ident)
    m.watch("never started", None)  # ignored
    assert m.update({"process": 0, "busy": 0, "idle": 0}, time.monotonic()) is None
    t0 = time.monotonic()
    go.set()
    done.wait(10)
    busy.join()
    idle.join()
    time.sleep(0.05)
    out = m.update({"process": 100, "busy": 100, "idle": 100}, time.monotonic())
    assert out is not None and m.last is out
    assert out["rounds"] == 100 and out["interval_s"] >= 0.2
    per_round = out["per_round_us"]
    assert set(per_round) == {"process", "busy", "idle"}
    # both threads have ended by now, so their clocks are gone
    assert per_round["busy"] is None and per_round["idle"] is None
    assert per_round["process"] == pytest.approx(spent[0] / 100 * 1e6, rel=0.5)
    assert out["process_pct"] == pytest.approx(
        100 * spent[0] / (time.monotonic() - t0), rel=0.5)


def test_cpu_meter_per_round_of_live_threads() -> None:
    """Per round = the thread's CPU in the interval over its rounds in the interval."""
    import time

    stop = threading.Event()
    m = CpuMeter()
    m.watch("me", threading.get_ident())
    idle = threading.Thread(target=stop.wait)
    idle.start()
    m.watch("idle", idle.ident)
    try:
        m.update({"me": 10, "idle": 0}, time.monotonic())
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.1:
            pass
        used = time.thread_time() - t0
        out = m.update({"me": 60, "idle": 0}, time.monotonic())
    finally:
        stop.set()
        idle.join()
    assert out is not None
    assert out["per_round_us"]["me"] == pytest.approx(used / 50 * 1e6, rel=0.2)
    assert out["per_round_us"]["idle"] is None  # no rounds in the interval
    assert out["per_round_us"]["process"] is None  # no count given for it


def test_status_reports_the_serial_line_use_and_warns_when_full(
        caplog: pytest.LogCaptureFixture) -> None:
    """Bytes received per second against the configured baud (8N1: 10 bits per byte);
    a link over 90 % full is logged once and shown in systemd's one-line status."""
    import logging
    import threading
    import time

    from gateway.reader import Reader
    from sim_device.hub import SimConfig, SimulatedHub

    base = default_config()
    cfg = dataclasses.replace(base, serial=dataclasses.replace(base.serial, baudrate=9600))
    d = Daemon(cfg)
    d.reader = Reader(cfg, d.handoff, None, threading.Event())
    assert d.status()["serial"]["line_use"] is None  # no rate before a full window
    data = b"".join(w for w, _ in SimulatedHub(SimConfig(seed=1)).rounds(30))
    t0 = time.monotonic()
    d.reader.feed(data, 0, 0.0)
    time.sleep(0.6)
    with caplog.at_level(logging.WARNING, logger="gateway.daemon"):
        st = d.status()
        d.status()
    elapsed = time.monotonic() - t0
    rate = st["serial"]["bytes_per_s"]
    assert len(data) / (elapsed + 0.05) < rate <= len(data) / 0.6
    assert st["serial"]["line_use"] == pytest.approx(rate * 10 / 9600, rel=1e-3)
    assert st["serial"]["line_use"] > 0.9
    assert sum("serial link carries" in r.getMessage() for r in caplog.records) == 1
    assert "serial link" in Daemon.summary_line(st)


def test_a_crashed_reader_stays_failed_in_the_status() -> None:
    """A bug escaping the reader's loop (here: a transport whose read raises something
    that is not a driver error) ends the thread as "failed" with the error, and keeps
    saying so after the port is closed, so the status and the exit tell why."""
    from gateway.reader import Reader

    class Buggy:
        state = "connected"

        def read(self, timeout_s: float) -> bytes:
            raise RuntimeError("a bug in the transport")

        def close(self) -> None:
            pass

    cfg = default_config()
    r = Reader(cfg, NewestWins(4), None, threading.Event(),
               transport_factory=lambda *a, **k: Buggy())
    r.start()
    r.thread.join(5)
    assert not r.thread.is_alive()
    assert r.state == "failed"
    assert r.last_error is not None and "a bug in the transport" in r.last_error
