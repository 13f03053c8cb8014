"""Unit tests of the experiment harness pieces that need no solver: sampling, noise,
trajectory and predictor, statistics, CSV, progress bar, findings logic, plots, CLI errors."""

from __future__ import annotations

import argparse
import io
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments import ExperimentError, cli, config
from experiments.progress import Progress
from experiments.records import COLUMNS, Row, read_csv, write_csv
from experiments.report import findings, render_markdown, summarise
from experiments.runner import parse_run, plan_sizes
from experiments.sampling import (
    draw_trial,
    group_offsets,
    sample_angles,
    simulate_ranges,
    trial_rng,
    true_positions,
)
from experiments.stats import ecdf, failure_fraction, percentile
from experiments.trajectory import KnownPathPredictor, WaveTrajectory
from solver import kinematics
from solver.api import Angles
from solver.body import builtin_body

ARM = builtin_body("paper_arm")
FULL = builtin_body("full_body")


# --- sampling --------------------------------------------------------------------------

def test_trial_rng_is_a_function_of_seed_stream_and_index() -> None:
    a = trial_rng(3, "arm", 7).standard_normal(4)
    assert np.array_equal(a, trial_rng(3, "arm", 7).standard_normal(4))
    assert not np.array_equal(a, trial_rng(3, "arm", 8).standard_normal(4))
    assert not np.array_equal(a, trial_rng(4, "arm", 7).standard_normal(4))
    assert not np.array_equal(a, trial_rng(3, "trajectory", 7).standard_normal(4))
    with pytest.raises(ValueError, match="non-negative"):
        trial_rng(-1, "arm", 0)


def test_sampled_angles_respect_the_pose_distribution() -> None:
    ang = sample_angles(trial_rng(1, "t", 0), 20000, 0.2)
    assert ang.azimuth.min() >= -np.pi and ang.azimuth.max() < np.pi
    assert ang.polar.min() >= 0.2 and ang.polar.max() <= np.pi - 0.2
    # uniform in both: the quartiles sit where a uniform distribution puts them
    assert np.quantile(ang.azimuth, 0.25) == pytest.approx(-np.pi / 2, abs=0.08)
    assert np.median(ang.polar) == pytest.approx(np.pi / 2, abs=0.05)


def test_noise_free_ranges_are_distances_plus_the_group_offsets() -> None:
    draw = draw_trial(ARM, trial_rng(1, "t", 1), 0.2)
    silent = replace(draw, unit_noise=np.zeros_like(draw.unit_noise))
    d = kinematics.distances(ARM, true_positions(ARM, draw.truth))
    sync = simulate_ranges(ARM.with_clock_case("synchronous"), silent, 3.0)
    np.testing.assert_allclose(sync, d, atol=1e-15)
    grp = simulate_ranges(ARM.with_clock_case("group"), silent, 3.0) - d
    np.testing.assert_allclose(grp, 3.0 * draw.unit_offsets[0], atol=1e-12)
    asy = simulate_ranges(ARM.with_clock_case("asynchronous"), silent, 3.0) - d
    np.testing.assert_allclose(asy, np.repeat(3.0 * draw.unit_offsets[:, None], 4, axis=1),
                               atol=1e-12)
    assert abs(asy[0, 0] - asy[1, 0]) > 1e-6  # two different clocks


def test_partial_case_of_the_full_body_leaves_the_head_on_the_anchor_clock() -> None:
    draw = draw_trial(FULL, trial_rng(1, "t", 2), 0.2)
    silent = replace(draw, unit_noise=np.zeros_like(draw.unit_noise))
    d = kinematics.distances(FULL, true_positions(FULL, draw.truth))
    extra = simulate_ranges(FULL, silent, 2.0) - d
    offsets = group_offsets(FULL, draw.unit_offsets, 2.0)
    assert FULL.clock_case == "partial" and len(offsets) == 4
    for j, k in enumerate(FULL.group_index):
        expected = 0.0 if k < 0 else offsets[k]
        np.testing.assert_allclose(extra[j], expected, atol=1e-12)
    assert any(k < 0 for k in FULL.group_index)


def test_ranging_noise_has_the_body_sigma() -> None:
    body = ARM.with_clock_case("synchronous")
    errs = []
    for i in range(400):
        draw = draw_trial(ARM, trial_rng(5, "noise", i), 0.2)
        d = kinematics.distances(ARM, true_positions(ARM, draw.truth))
        errs.append(simulate_ranges(body, draw, 3.0) - d)
    e = np.concatenate([x.ravel() for x in errs])
    assert np.mean(e) == pytest.approx(0.0, abs=4 * ARM.range_sigma_m / np.sqrt(e.size))
    assert np.std(e) == pytest.approx(ARM.range_sigma_m, rel=0.05)


def test_draws_are_shared_across_clock_cases_and_truth_can_be_imposed() -> None:
    truth = Angles(np.array([0.1, 0.2]), np.array([1.0, 1.2]))
    a = draw_trial(ARM, trial_rng(1, "t", 3), 0.2, truth=truth)
    b = draw_trial(ARM, trial_rng(1, "t", 3), 0.2)
    assert a.truth is truth
    np.testing.assert_array_equal(a.unit_noise, b.unit_noise)
    np.testing.assert_array_equal(a.initial.azimuth, b.initial.azimuth)


# --- trajectory -----------------------------------------------------------------------

def test_trajectory_is_periodic_and_stays_away_from_the_poles() -> None:
    traj = WaveTrajectory()
    a0, a1 = traj.angles(0.3), traj.angles(0.3 + traj.period_s)
    np.testing.assert_allclose(a0.azimuth, a1.azimuth, atol=1e-12)
    polar = np.array([traj.angles(t).polar for t in np.linspace(0, 2, 401)])
    assert polar.min() >= 0.8 - 1e-9 and polar.max() <= 1.6 + 1e-9
    pos = np.array([true_positions(ARM, traj.angles(t)) for t in np.arange(0, 2, 0.01)])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=2) / 0.01
    assert 0.5 < speed[:, 1].max() < 2.0  # wrist: a brisk human arm movement, m/s


def test_trajectory_needs_a_two_agent_chain() -> None:
    with pytest.raises(ExperimentError, match="two chained agents"):
        WaveTrajectory.check_body(FULL)
    with pytest.raises(ExperimentError, match="period_s"):
        WaveTrajectory(period_s=0.0)


def test_known_path_predictor_advances_one_frame_along_the_path() -> None:
    traj = WaveTrajectory()
    pred = KnownPathPredictor(ARM, traj, rate_hz=100.0)
    pred.reset(0.0)
    worst = 0.0
    rng = np.random.default_rng(0)
    for step in range(250):
        t = step / 100.0
        noisy = true_positions(ARM, traj.angles(t)) + rng.normal(0, 0.003, (2, 3))
        nxt = true_positions(ARM, pred.predict(noisy))
        worst = max(worst, float(np.max(np.linalg.norm(
            nxt - true_positions(ARM, traj.angles(t + 0.01)), axis=1))))
    # a 3 mm position error maps to a small phase error; the prediction stays on the path
    assert worst < 0.03
    exact = true_positions(ARM, traj.angles(0.5))
    pred.reset(0.5)
    np.testing.assert_allclose(true_positions(ARM, pred.predict(exact)),
                               true_positions(ARM, traj.angles(0.51)), atol=2e-3)


# --- statistics -----------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=60), st.floats(0, 100))
def test_percentile_matches_numpy_on_finite_samples(xs: list[float], q: float) -> None:
    assert percentile(xs, q) == pytest.approx(float(np.percentile(xs, q)), rel=1e-9, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.floats(0, 10), st.just(math.nan)), min_size=1, max_size=40))
def test_ecdf_counts_failures_but_does_not_plot_them(xs: list[float]) -> None:
    x, y = ecdf(xs)
    n_fail = sum(math.isnan(v) for v in xs)
    assert x.size == len(xs) - n_fail
    assert np.all(np.diff(x) >= 0) and np.all(np.diff(y) > 0)
    if x.size:
        assert y[-1] == pytest.approx((len(xs) - n_fail) / len(xs))
    assert failure_fraction(xs) == pytest.approx(n_fail / len(xs))


def test_percentile_is_infinite_when_it_falls_on_failures() -> None:
    xs = [1.0, 2.0, 3.0, math.nan]
    assert percentile(xs, 50) == pytest.approx(2.5)
    assert percentile(xs, 90) == math.inf
    with pytest.raises(ValueError, match="within"):
        percentile(xs, 101)
    with pytest.raises(ValueError, match="empty"):
        percentile([], 50)


# --- records --------------------------------------------------------------------------

def _row(**kw: object) -> Row:
    base: dict[str, object] = dict(
        experiment="arm", body="paper_arm", clock_case="synchronous", trial=0, step=0,
        time_s=0.0, method="ml", start="own", agent="elbow", error_m=0.01, crlb_m=0.01,
        iterations=3, converged=True, valid=True, status="ok", true_x_m=0.1, true_y_m=0.2,
        true_z_m=0.3, est_x_m=0.1, est_y_m=0.2, est_z_m=0.31,
    )
    base.update(kw)
    return Row(**base)  # type: ignore[arg-type]


def test_csv_round_trip_keeps_nan_and_flags(tmp_path: Path) -> None:
    rows = [_row(), _row(error_m=math.nan, est_x_m=math.nan, converged=False, valid=False,
                         status="diverged", time_s=0.123456789012345)]
    path = tmp_path / "t.csv"
    assert write_csv(path, rows) == 2
    back = read_csv(path)
    assert back[0] == rows[0]
    assert math.isnan(back[1].error_m) and back[1].converged is False
    assert back[1].time_s == rows[1].time_s and back[1].status == "diverged"


def test_csv_reader_names_the_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    write_csv(path, [_row()])
    text = path.read_text().splitlines()
    path.write_text("\n".join([text[0], text[1].replace(",3,", ",three,")]) + "\n")
    with pytest.raises(ExperimentError, match=r"t\.csv:2: column iterations"):
        read_csv(path)
    path.write_text("a,b\n")
    with pytest.raises(ExperimentError, match="header"):
        read_csv(path)
    with pytest.raises(ExperimentError, match="cannot read"):
        read_csv(tmp_path / "missing.csv")
    assert COLUMNS[0] == "experiment"


# --- progress -------------------------------------------------------------------------

def test_progress_on_a_non_terminal_prints_a_line_per_tenth() -> None:
    buf = io.StringIO()
    with Progress("arm", 200, stream=buf) as p:
        for _ in range(200):
            p.update()
    lines = buf.getvalue().splitlines()
    assert 10 <= len(lines) <= 11
    assert "100.0% 200/200" in lines[-1] and lines[-1].startswith("arm")
    quiet = io.StringIO()
    q = Progress("arm", 5, stream=quiet, enabled=False)
    q.update(5)
    q.close()
    assert quiet.getvalue() == "" and q.done == 5


# --- findings logic (on hand-made rows, which exercise the criteria, not the solvers) ---

def _case_rows(case: str, label: str, agent: str, scale: float, n: int = 20) -> list[Row]:
    method, start = label.split("@")
    return [_row(clock_case=case, method=method, start=start, agent=agent, trial=i,
                 error_m=scale * (1 + i / n)) for i in range(n)]


def test_findings_follow_their_documented_criteria() -> None:
    rows: list[Row] = []
    for k, case in enumerate(config.ARM_CASES):
        grow = 1.0 + 0.5 * k
        rows += _case_rows(case, "ml@own", "elbow", 0.010 * grow)
        rows += _case_rows(case, "ml@own", "wrist", 0.015 * grow)
        rows += _case_rows(case, "paper@random", "elbow", 0.011 * grow)
        rows += _case_rows(case, "paper@random", "wrist", 0.040 * grow)
    out = {f.number: f for f in findings(rows)}
    assert [out[i].verdict for i in (1, 2, 3, 4)] == ["reproduced"] * 4
    assert out[5].verdict == "not run" and out[6].verdict == "not run"
    # break finding 2 for TS in one agent: group no longer below asynchronous
    rows2 = [r for r in rows if not (r.label == "paper@random" and r.clock_case == "group"
                                     and r.agent == "elbow")]
    rows2 += _case_rows("group", "paper@random", "elbow", 0.05)
    f2 = {f.number: f for f in findings(rows2)}[2]
    assert f2.verdict == "partly reproduced" and "not increasing" in f2.evidence
    md = render_markdown(rows, "hdr")
    assert "| arm | group | paper@random | wrist | 20 |" in md and "hdr" in md
    assert len(summarise(rows)) == 12


# --- plots ----------------------------------------------------------------------------

def _plot_rows() -> list[Row]:
    rows: list[Row] = []
    for case in config.ARM_CASES:
        for label in ("ml@own", "paper@random", "paper@true"):
            for agent in ("elbow", "wrist"):
                rows += _case_rows(case, label, agent, 0.01)
    for step in range(12):
        for label in ("paper@random", "paper@previous"):
            method, start = label.split("@")
            rows.append(_row(experiment="trajectory", clock_case="asynchronous", step=step,
                             time_s=step / 100, method=method, start=start, agent="wrist"))
            for case in config.ARM_CASES:
                rows.append(_row(experiment="iterations", clock_case=case, step=step,
                                 method=method, start=start, iterations=step + 1,
                                 converged=step < 10))
    return rows


@pytest.fixture(scope="module", autouse=True)
def _matplotlib_fonts_loaded(tmp_path_factory: pytest.TempPathFactory) -> None:
    # matplotlib keeps the font files it has rendered with open for the life of the
    # process (its font cache). Render once before the per-test leak check starts, so
    # that cache is not mistaken for a descriptor leak of the test.
    from experiments.plots import plot_all

    plot_all(_plot_rows(), tmp_path_factory.mktemp("fonts"))


def test_plots_are_written_from_rows(tmp_path: Path) -> None:
    from experiments.plots import plot_all

    written = plot_all(_plot_rows(), tmp_path)
    names = sorted(p.name for p in written)
    assert names == ["fig2.png", "fig2_paper_style.png", "fig3.png", "fig4.png",
                     "iterations.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


def test_missing_matplotlib_gives_a_clear_message(monkeypatch: pytest.MonkeyPatch,
                                                  tmp_path: Path) -> None:
    from experiments import plots

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ExperimentError, match=r"uwb-gateway\[plots\]"):
        plots.plot_fig3(_case_rows("asynchronous", "paper@true", "wrist", 0.01), tmp_path)


# --- configuration and CLI errors -----------------------------------------------------

def test_sizes_and_settings_validate() -> None:
    with pytest.raises(ExperimentError, match="arm_trials"):
        replace(config.QUICK_SIZES, arm_trials=0)
    with pytest.raises(ExperimentError, match="--trials"):
        config.DEFAULT_SIZES.with_trials(0)
    s = config.DEFAULT_SIZES.with_trials(300)
    assert s.arm_trials == 300 and s.full_body_trials == 36
    with pytest.raises(ExperimentError, match="rate_hz"):
        config.Settings(rate_hz=0.0)
    assert plan_sizes(["fig3"], config.Settings(sizes=config.QUICK_SIZES)) == {
        "arm": config.QUICK_SIZES.arm_trials}
    with pytest.raises(ExperimentError, match="METHOD@START"):
        parse_run("paper")
    limited = parse_run("paper_converged@true:asynchronous,group")
    assert limited.cases == ("asynchronous", "group") and limited.label == "paper_converged@true"
    assert limited.runs_in("group") and not limited.runs_in("synchronous")
    assert parse_run("ml@own").runs_in("synchronous")


def _args(tmp_path: Path, *argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.configure(parser)
    return parser.parse_args([*argv, "--out", str(tmp_path), "--no-progress"])


def test_cli_reports_bad_options_and_missing_csv(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(_args(tmp_path, "fig2", "--seed", "-3")) == 2
    assert "--seed" in capsys.readouterr().err
    assert cli.main(_args(tmp_path, "fig2", "--trials", "0")) == 2
    assert "--trials" in capsys.readouterr().err
    assert cli.main(_args(tmp_path, "report")) == 2
    assert "trials.csv: cannot read CSV" in capsys.readouterr().err
