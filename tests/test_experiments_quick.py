"""``uwb-gateway experiments all --quick``, run once with a fixed seed, checked end to end.

The orderings the paper reports and the production-vs-paper comparison are asserted on
the CSV the command writes. The quick sizes and tolerances were checked over many seeds
(``docs/results.md``); with the fixed seed they hold with margin, and a broken solver,
noise model or harness breaks them.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pytest
import test_experiments_helpers as checks

from experiments import cli
from experiments.config import QUICK_SIZES
from experiments.records import Row, read_csv
from gateway.cli import main as gateway_main

SEED = 1


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Row]]:
    # Module scope: one quick run (about 30 s) serves every test here. It also loads
    # numba's compiled kernels and matplotlib's fonts, which stay open by design, before
    # the per-test leak check starts counting descriptors.
    out = tmp_path_factory.mktemp("quick")
    status = gateway_main(["experiments", "all", "--quick", "--seed", str(SEED),
                           "--out", str(out), "--no-progress"])
    assert status == 0
    return out, read_csv(out / "trials.csv")


def test_outputs_are_written(quick_run: tuple[Path, list[Row]]) -> None:
    out, rows = quick_run
    for name in ("trials.csv", "summary.md", "fig2.png", "fig2_paper_style.png",
                 "fig2_partial.png", "fig3.png", "fig4.png", "iterations.png"):
        assert (out / name).stat().st_size > 1000, name
    s = QUICK_SIZES
    arm = [r for r in rows if r.experiment == "arm"]
    # (3 cases x 7 runs + the asynchronous-only converged TS) x 2 agents per trial
    assert len(arm) == s.arm_trials * (3 * 7 + 1) * 2
    full = [r for r in rows if r.experiment == "full_body"]
    assert len(full) == s.full_body_trials * 4 * 16
    assert {r.clock_case for r in full} == {"partial"}
    traj = [r for r in rows if r.experiment == "trajectory"]
    assert len(traj) == s.trajectory_steps * s.trajectory_runs * 7 * 2
    summary = (out / "summary.md").read_text()
    assert "## The paper's findings" in summary and "| arm | asynchronous | ml@own |" in summary


def test_every_solve_produced_a_finite_estimate(quick_run: tuple[Path, list[Row]]) -> None:
    _, rows = quick_run
    failed = [r for r in rows if not math.isfinite(r.error_m)]
    assert not failed, failed[:3]
    assert all(math.isfinite(r.crlb_m) and r.crlb_m > 0 for r in rows)


def test_ml_errors_grow_synchronous_group_asynchronous(
        quick_run: tuple[Path, list[Row]]) -> None:
    assert checks.ml_grows_with_clock_case(quick_run[1]) == []


def test_wrist_is_worse_than_elbow(quick_run: tuple[Path, list[Row]]) -> None:
    assert checks.wrist_worse_than_elbow(quick_run[1]) == []


def test_random_start_ts_is_worse_than_ml_for_the_wrist(
        quick_run: tuple[Path, list[Row]]) -> None:
    assert checks.random_ts_worse_than_ml_for_wrist(quick_run[1]) == []


def test_true_start_ts_matches_ml(quick_run: tuple[Path, list[Row]]) -> None:
    assert checks.true_start_ts_matches_ml(quick_run[1]) == []


def test_production_at_least_as_accurate_as_paper_ts(
        quick_run: tuple[Path, list[Row]]) -> None:
    rows = quick_run[1]
    assert checks.production_at_least_as_accurate(rows) == []
    assert checks.production_vs_true_start_ts(rows) == []


def test_ml_is_near_the_crlb(quick_run: tuple[Path, list[Row]]) -> None:
    # An efficient estimator's RMSE is near the bound; the median error of a 3-D
    # Gaussian error is below its RMSE. Large factors would mean a broken noise model
    # or bound; ML's rare mirror-image solutions are excluded by the median.
    rows = quick_run[1]
    for case in checks.CASES:
        for agent in checks.AGENTS:
            ml = checks.error_stat(rows, "arm", case, "ml@own", agent, 50)
            sel = sorted(r.crlb_m for r in rows if r.experiment == "arm"
                         and r.clock_case == case and r.label == "ml@own" and r.agent == agent)
            bound = sel[len(sel) // 2]
            assert 0.5 * bound < ml < 1.2 * bound, (case, agent, ml, bound)


def test_report_redraws_from_the_csv(quick_run: tuple[Path, list[Row]]) -> None:
    out, _ = quick_run
    before = (out / "summary.md").read_text()
    parser = argparse.ArgumentParser()
    cli.configure(parser)
    # the plots were checked above; redrawing them again would only cost time
    args = parser.parse_args(["report", "--out", str(out), "--no-progress", "--no-plots"])
    assert cli.main(args) == 0
    after = (out / "summary.md").read_text()
    # same tables and findings; the header keeps the run's description from run.md
    assert before.split("\n## ", 1)[1] == after.split("\n## ", 1)[1]
    run = (out / "run.md").read_text().strip()
    assert run.startswith("`uwb-gateway experiments all` with seed 1")
    # the package versions that can move the numbers are recorded with the source
    import numpy

    assert f"numpy {numpy.__version__}" in run and "scipy " in run and "numba " in run
    assert run in after and "Redrawn from `trials.csv`" in after


def test_same_seed_same_csv(quick_run: tuple[Path, list[Row]], tmp_path: Path) -> None:
    # fig3 alone re-runs the asynchronous arm trials: identical rows for the shared runs
    _, rows = quick_run
    status = gateway_main(["experiments", "fig3", "--quick", "--trials", "10", "--seed",
                           str(SEED), "--out", str(tmp_path), "--no-progress", "--no-plots"])
    assert status == 0
    again = {(r.trial, r.label, r.agent): r.error_m for r in read_csv(tmp_path / "trials.csv")}
    first = {(r.trial, r.label, r.agent): r.error_m for r in rows
             if r.experiment == "arm" and r.clock_case == "asynchronous" and r.trial < 10}
    shared = set(again) & set(first)
    assert len(shared) == 10 * 7 * 2
    assert all(again[k] == first[k] for k in shared)


def test_without_matplotlib_csv_and_summary_are_still_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if the extra were absent
    status = gateway_main(["experiments", "fig3", "--quick", "--trials", "3", "--out",
                           str(tmp_path), "--no-progress"])
    assert status == 0
    assert "uwb-gateway[plots]" in capsys.readouterr().err
    assert len(read_csv(tmp_path / "trials.csv")) == 3 * 7 * 2
    assert (tmp_path / "summary.md").exists() and not list(tmp_path.glob("*.png"))
