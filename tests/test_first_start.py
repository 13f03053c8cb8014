"""``python -m gateway.first_start``, the compile child of a first start (docs/daemon.md):
what it refuses. The compile itself and the daemon's use of it are checked with real
daemons in ``tests/test_gateway_systemd.py``."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from gateway.first_start import main, stamp_key


def test_the_child_refuses_a_file_that_is_not_a_configuration(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "cfg.pickle"
    bad.write_bytes(pickle.dumps({"solver": "production"}))
    assert main([str(bad)]) == 2
    assert f"{bad}: not a gateway configuration" in capsys.readouterr().err


def test_the_child_refuses_more_than_one_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["a.pickle", "b.pickle"]) == 2
    assert "usage: python -m gateway.first_start" in capsys.readouterr().err


def test_the_stamp_key_names_what_the_compiled_code_depends_on() -> None:
    """numba's cache is keyed on the kernels' sources, numba and the CPU: the stamp must
    change with each (a stamp outliving its cache would make a start wait for the
    compiler again, not serve stale code, but it must not claim a cache it has not)."""
    key = stamp_key()
    assert set(key) == {"numba", "python", "cpu", "kernels"}
    names = {k[0] for k in key["kernels"]}  # type: ignore[union-attr]
    assert {"track.py", "decoder.py", "ranges.py", "lm.py"} <= names
