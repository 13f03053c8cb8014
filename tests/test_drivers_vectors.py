"""Golden vectors (tests/data/*.bin + *.jsonl) and the ``decode`` command line."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from drivers.decoder import StreamDecoder
from drivers.records import frame_record

DATA = Path(__file__).resolve().parent / "data"
ROOT = DATA.parents[1]
VECTORS = sorted(p.stem for p in DATA.glob("*.bin"))


def _make_vectors() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_vectors", DATA / "make_vectors.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["make_vectors"] = mod  # dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules["make_vectors"]
    return mod


def _decode_lines(stream: bytes, chunk: int) -> str:
    dec = StreamDecoder()
    lines = []
    for k in range(0, len(stream), chunk):
        lines += [json.dumps(frame_record(d)) for d in dec.feed(stream[k : k + chunk])]
    lines.append(json.dumps({"counters": dec.counters()}))
    return "".join(line + "\n" for line in lines)


def test_every_kind_of_vector_is_there() -> None:
    expected = {"valid_round", "valid_round_8x16", "valid_status", "valid_hello", "unknown_type",
                "keepalive", "bad_crc", "truncated", "bad_length", "bad_version", "bad_field",
                "junk", "oversize", "seq_gap_reboot", "duplicate", "capture"}
    assert expected <= set(VECTORS)


def test_committed_vectors_are_what_the_generator_makes() -> None:
    built = _make_vectors().build()
    assert sorted(built) == VECTORS
    for name, (stream, text) in built.items():
        assert (DATA / f"{name}.bin").read_bytes() == stream, name
        assert (DATA / f"{name}.jsonl").read_text() == text, name


@pytest.mark.parametrize("name", VECTORS)
@pytest.mark.parametrize("chunk", [1, 7, 1 << 20])
def test_decoder_output_matches_the_vector(name: str, chunk: int) -> None:
    stream = (DATA / f"{name}.bin").read_bytes()
    assert _decode_lines(stream, chunk) == (DATA / f"{name}.jsonl").read_text()


def test_damaged_vectors_count_exactly_their_damage() -> None:
    def counters(name: str) -> dict[str, int]:
        last = (DATA / f"{name}.jsonl").read_text().splitlines()[-1]
        return dict(json.loads(last)["counters"])

    assert counters("bad_crc")["crc_error"] == 1
    assert counters("bad_version")["bad_version"] == 1
    assert counters("bad_length")["bad_length"] == 3
    assert counters("bad_field")["bad_field"] == 3
    assert counters("oversize")["oversize"] == 2
    assert counters("truncated")["crc_error"] == counters("truncated")["cobs_error"] == 1
    assert counters("seq_gap_reboot")["hub_reboots"] == 1
    assert counters("seq_gap_reboot")["seq_gaps"] == 3
    dup = counters("duplicate")
    assert (dup["duplicates"], dup["late"], dup["seq_gaps"], dup["hub_reboots"]) == (7, 1, 1, 2)
    assert dup["seq_conflicts"] == 1 and dup["seq_outliers"] == 0
    # every valid frame lands in exactly one counter; only the printed ones in "frames"
    for name in VECTORS:
        c = counters(name)
        assert c["frames"] == c["ranging_round"] + c["hub_status"] + c["hello"], name
        lines = (DATA / f"{name}.jsonl").read_text().splitlines()
        assert c["frames"] == len(lines) - 1, name


def test_cli_prints_a_repeated_round_once() -> None:
    res = _cli(str(DATA / "duplicate.bin"))
    assert res.returncode == 0, res.stderr
    recs = [json.loads(x) for x in res.stdout.decode().splitlines()]
    seqs = [r["seq"] for r in recs[:-1]]
    assert seqs == [0, 1, 2, 3, 4, 5, 6, 6, 7, 8, 10, 9, 11, 0, 0, 1]  # 6 twice: a conflict
    assert [r["reboot"] for r in recs[:-1]].count(True) == 2
    assert [r["lost_before"] for r in recs[:-1]].count(1) == 1
    assert recs[-1]["counters"]["frames"] == len(seqs)


def _cli(*args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "gateway.cli", "decode", *args],
        input=stdin, capture_output=True, env=env, cwd=ROOT, timeout=60, check=False,
    )


def test_cli_on_a_corrupted_capture_prints_every_intact_frame_and_exact_counters() -> None:
    res = _cli(str(DATA / "capture.bin"))
    assert res.returncode == 0, res.stderr
    assert res.stdout.decode() == (DATA / "capture.jsonl").read_text()
    lines = [json.loads(x) for x in res.stdout.decode().splitlines()]
    counters = lines[-1]["counters"]
    assert counters["frames"] == len(lines) - 1 == 39
    assert (counters["crc_error"], counters["cobs_error"], counters["seq_gaps"]) == (1, 2, 2)
    assert b"crc_error" in res.stderr  # the damage was logged


def test_cli_reads_stdin_and_adds_ranges() -> None:
    stream = (DATA / "valid_round.bin").read_bytes()
    res = _cli("-", "--ranges", "--body", "paper_arm", stdin=stream)
    assert res.returncode == 0, res.stderr
    lines = [json.loads(x) for x in res.stdout.decode().splitlines()]
    assert len(lines) == 4
    first = lines[0]["ranges"]
    assert first["agent_ids"] == [1, 2]
    assert first["groups"] == ["elbow", "wrist"]
    # the anchor that missed the wrist's blink (quality 0) is null
    assert first["ranges_m"][1][3] is None
    assert all(isinstance(v, float) for v in first["ranges_m"][0])
    assert lines[-1]["range_counters"]["rounds"] == 3
    assert lines[-1]["range_counters"]["missing"] == 3


def test_cli_strict_stops_at_the_first_bad_frame() -> None:
    res = _cli("--strict", str(DATA / "bad_crc.bin"))
    assert res.returncode == 1
    lines = res.stdout.decode().splitlines()
    assert len(lines) == 2 and json.loads(lines[-1])["counters"]["crc_error"] == 1
    assert b"crc_error" in res.stderr


def test_cli_reports_a_missing_file_clearly() -> None:
    res = _cli(str(DATA / "no_such_capture.bin"))
    assert res.returncode == 2
    assert b"no such file" in res.stderr


def test_cli_raw_adds_the_wire_bytes() -> None:
    res = _cli("--raw", str(DATA / "valid_status.bin"))
    rec = json.loads(res.stdout.decode().splitlines()[0])
    assert bytes.fromhex(rec["raw"]) == (DATA / "valid_status.bin").read_bytes()
