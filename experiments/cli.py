"""``uwb-gateway experiments``: run the paper's experiments, write CSV, summary and plots.

Usage::

    uwb-gateway experiments [fig2|fig3|fig4|iterations|all|report] --out DIR
                            [--quick] [--trials N] [--seed S] [--no-plots] [--no-progress]

Writes ``DIR/trials.csv`` (one row per solve and agent), ``DIR/run.md`` (how it was
made), ``DIR/summary.md`` (median and
90th percentile per method and case, and the paper's findings checked) and the PNG
figures. ``report`` redraws the summary and figures from an existing ``trials.csv``.
Exit status: 0 on success (also when only the plots were skipped because matplotlib is
missing, which is reported on stderr), 2 on bad options or a failed experiment.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import solver
from experiments import ExperimentError
from experiments.config import DEFAULT_SIZES, QUICK_SIZES, Settings
from experiments.progress import Progress
from experiments.records import read_csv, write_csv
from experiments.report import render_markdown
from experiments.runner import FIGURES, run_figures

CHOICES = (*FIGURES, "all", "report")
CSV_NAME = "trials.csv"
SUMMARY_NAME = "summary.md"
#: How the CSV of the folder was made (command, seed, sizes, time, source), for ``report``.
RUN_NAME = "run.md"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the sub-command's arguments to ``parser``."""
    parser.add_argument("what", nargs="?", default="all", choices=CHOICES,
                        help="which experiment to run (default: all); 'report' redraws "
                             "summary and plots from DIR/trials.csv")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="folder for trials.csv, summary.md and the PNG plots")
    parser.add_argument("--quick", action="store_true",
                        help="small sizes (seconds; for tests), instead of the defaults")
    parser.add_argument("--trials", type=int, metavar="N",
                        help="Monte-Carlo trials per clock case on the arm (full-body "
                             "trials scale alongside)")
    parser.add_argument("--seed", type=int, default=1, metavar="S",
                        help="seed of every random draw (default 1)")
    parser.add_argument("--no-plots", action="store_true", help="write CSV and summary only")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar on stderr")


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The run's :class:`Settings` from parsed arguments.

    Raises:
        ExperimentError: a bad ``--trials`` or ``--seed``.
    """
    if args.seed < 0:
        raise ExperimentError(f"--seed: {args.seed} must be a non-negative integer")
    sizes = QUICK_SIZES if args.quick else DEFAULT_SIZES
    if args.trials is not None:
        sizes = sizes.with_trials(args.trials)
    return replace(Settings(), seed=args.seed, sizes=sizes)


def source_version() -> str:
    """The commit the code comes from and whether ``solver/`` or ``experiments/`` has
    uncommitted edits.

    Both packages shape the numbers: ``solver/`` the estimators and the bound,
    ``experiments/`` the sampling, noise and trajectory. ``"<git describe> (solver/ and
    experiments/ clean)"``, ``"... (solver/ and experiments/ modified)"``, or "unknown"
    outside a git checkout (or when the two packages are not in the same checkout).
    """
    packages = [Path(solver.__file__).resolve().parent, Path(__file__).resolve().parent]
    try:
        desc = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=packages[1], capture_output=True,
            text=True, timeout=10, check=True,
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "status", "--porcelain", "--", *map(str, packages)], cwd=packages[1],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if not desc:
        return "unknown"
    return f"{desc} (solver/ and experiments/ {'modified' if changed else 'clean'})"


#: Packages whose versions can change the numbers (seen: two rows of the paper method
#: from random starts moved with the virtualenv alone), recorded in run.md beside the
#: source.
RECORDED_PACKAGES = ("numpy", "scipy", "numba")


def environment_versions() -> str:
    """``"Python 3.11.7, numpy 2.4.6, ..."`` for the packages that shape the results."""
    parts = [f"Python {platform.python_version()}"]
    for name in RECORDED_PACKAGES:
        try:
            parts.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            parts.append(f"{name} not installed")
    return ", ".join(parts)


def main(args: argparse.Namespace) -> int:
    """Run the chosen experiments; returns the exit status."""
    try:
        return _main(args)
    except ExperimentError as exc:
        print(f"uwb-gateway experiments: error: {exc}", file=sys.stderr)
        return 2


def _main(args: argparse.Namespace) -> int:
    out: Path = args.out
    settings = settings_from_args(args)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExperimentError(f"--out {out}: cannot create folder: {exc.strerror or exc}") \
            from exc
    csv_path = out / CSV_NAME
    started = time.monotonic()
    source = source_version()  # before the run: the code that produced the numbers
    run_path = out / RUN_NAME
    if args.what == "report":
        rows = read_csv(csv_path)
        try:
            run = run_path.read_text(encoding="utf-8").strip()
        except OSError:
            run = "(no run.md: how the CSV was made is not recorded)"
        header = f"{run}\n\nRedrawn from `{csv_path.name}` ({len(rows)} rows)."
    else:
        figures = FIGURES if args.what == "all" else (args.what,)

        def bar(label: str, total: int) -> Progress:
            return Progress(label, total, enabled=not args.no_progress)

        rows = run_figures(figures, settings, progress=bar)
        write_csv(csv_path, rows)
        s = settings.sizes
        header = (
            f"`uwb-gateway experiments {args.what}` with seed {settings.seed}; sizes: "
            f"{s.arm_trials} arm trials per case, {s.full_body_trials} full-body trials, "
            f"trajectory {s.trajectory_runs}x{s.trajectory_steps} frames, iterations "
            f"{s.iteration_runs}x{s.iteration_steps} frames per case at "
            f"{settings.rate_hz:g} Hz; paper TS ≤{settings.paper_max_iterations} iterations "
            f"(iterations experiment ≤{settings.iterations_cap}), step threshold "
            f"{settings.paper_step_tol_rad:g} rad; {len(rows)} rows; "
            f"{time.monotonic() - started:.0f} s; source `{source}`; "
            f"{environment_versions()}."
        )
        print(f"wrote {csv_path} ({len(rows)} rows)")
        try:
            run_path.write_text(header + "\n", encoding="utf-8")
        except OSError as exc:
            raise ExperimentError(f"{run_path}: cannot write: {exc.strerror or exc}") from exc
    summary = out / SUMMARY_NAME
    try:
        summary.write_text(render_markdown(rows, header), encoding="utf-8")
    except OSError as exc:
        raise ExperimentError(f"{summary}: cannot write: {exc.strerror or exc}") from exc
    print(f"wrote {summary}")
    if not args.no_plots:
        from experiments.plots import plot_all

        try:
            for path in plot_all(rows, out):
                print(f"wrote {path}")
        except ExperimentError as exc:
            if "matplotlib" not in str(exc):
                raise
            print(f"uwb-gateway experiments: {exc}", file=sys.stderr)
    return 0
