"""The experiments: seeded Monte-Carlo trials and trajectory runs, one :class:`Row` per solve.

Experiments (``experiment`` column of the CSV):

* ``arm``: the paper's arm, Monte-Carlo over random poses, clock cases of Fig. 2;
  Figs. 2 and 3 are views of it.
* ``full_body``: the full body in its own partial group synchronous grouping
  (four limb clock groups; the head on the anchors' clock), Fig. 2's partial case.
* ``trajectory``: the Fig. 4 arm motion, asynchronous, paper budget of iterations.
* ``iterations``: the same motion in each clock case with a high iteration cap, to
  count iterations to convergence per method, clock case and start.

A run is a ``method@start`` pair. Starts: ``own`` (``initial=None``: the solver's own
cold start, used for ML), ``random`` (the trial's random guess), ``true``, ``predicted``
(the known-path predictor applied to the previous estimate) and ``previous``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from experiments import ExperimentError, config
from experiments.config import Settings
from experiments.progress import Progress
from experiments.records import Row
from experiments.sampling import draw_trial, simulate_ranges, trial_rng, true_positions
from experiments.solvers import crlb_rmse, make
from experiments.trajectory import KnownPathPredictor, WaveTrajectory
from solver.api import Angles, Measurements, Solver, SolveResult
from solver.body import Body, builtin_body

#: Names accepted on the command line.
FIGURES = ("fig2", "fig3", "fig4", "iterations")
MONTE_CARLO_STARTS = ("own", "random", "true")
TRAJECTORY_STARTS = ("random", "predicted", "previous", "true", "own")


@dataclass(frozen=True)
class Run:
    """One estimator configuration: a method name, a start, optionally only some cases.

    ``cases`` None: every clock case of the experiment; else only those listed.
    """

    method: str
    start: str
    cases: tuple[str, ...] | None = None

    def runs_in(self, case: str) -> bool:
        """Whether this run is solved in clock case ``case``."""
        return self.cases is None or case in self.cases

    @property
    def label(self) -> str:
        """``method@start``."""
        return f"{self.method}@{self.start}"


def parse_run(text: str) -> Run:
    """``"paper@random"`` → Run("paper", "random"); ``"m@true:asynchronous"`` limits the
    run to the listed (comma-separated) clock cases.

    Raises:
        ExperimentError: not of the form ``method@start[:cases]`` with a known start.
    """
    spec, _, cases = text.partition(":")
    method, sep, start = spec.partition("@")
    if not sep or not method or start not in TRAJECTORY_STARTS:
        raise ExperimentError(
            f"run {text!r}: expected METHOD@START[:CASES] with START one of "
            f"{', '.join(TRAJECTORY_STARTS)}"
        )
    return Run(method, start, tuple(cases.split(",")) if cases else None)


#: Runs of each figure (the union is run when several are chosen).
ARM_RUNS = {
    "fig2": ("ml@own", "paper@random", "production@random", "production@own",
             "production_local@random"),
    "fig3": ("ml@own", "paper@random", "paper@true", "production@random", "production@true",
             "production_local@random", "paper_converged@true:asynchronous"),
}
FULL_BODY_RUNS = ("ml@own", "paper@random", "production@random", "production@own")
TRAJECTORY_RUNS = (
    "paper@random", "paper@predicted", "paper@previous",
    "production@random", "production@predicted", "production@previous",
    "production_local@random",
)

ProgressFactory = Callable[[str, int], Progress]


#: Method names of the rows → (registered solver name, options). ``production_local``
#: is the production solver without its global re-initialisation (``reinitialise=False``):
#: from a bad start it shows the local algorithm alone, not the rescue.
#: ``paper_converged`` is the paper's TS iterated to its threshold (cap 5000): what the
#: 100-iteration estimate would become, to tell the estimator from its start.
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "ml": ("ml", {}),
    "paper": ("paper", {}),
    "production": ("production", {}),
    "production_local": ("production", {"reinitialise": False}),
    "paper_converged": ("paper", {"max_iterations": 5000}),
}


def _options(method: str, settings: Settings, cap: int) -> dict[str, Any]:
    # Only the paper's method gets the paper's budget and threshold; the production
    # solver runs with the defaults it ships with, ML with its own global search.
    if method == "paper":
        return {"max_iterations": cap, "step_tol_rad": settings.paper_step_tol_rad}
    options = dict(METHODS[method][1]) if method in METHODS else {}
    if method in METHODS and METHODS[method][0] == "paper":
        options["step_tol_rad"] = settings.paper_step_tol_rad
    return options


def _make(method: str, body: Body, **options: Any) -> Solver:
    return make(METHODS[method][0] if method in METHODS else method, body, **options)


#: Solvers holding a random generator (ML's extra random starts); rebuilt per frame with
#: a seed derived from the frame's key, so a frame's result does not depend on which
#: frames were solved before it.
_SEEDED = frozenset({"ml"})


class _Solvers:
    """The solvers of one experiment, one per (clock case, method)."""

    def __init__(self, bodies: dict[str, Body], runs: Sequence[Run], settings: Settings,
                 cap: int) -> None:
        self._bodies = bodies
        self._settings = settings
        self._cap = cap
        self._fixed = {
            (case, run.method): _make(run.method, b, **_options(run.method, settings, cap))
            for case, b in bodies.items() for run in runs if run.method not in _SEEDED
        }

    def get(self, case: str, method: str, frame_key: int) -> Solver:
        if method in _SEEDED:
            seed = int(np.random.SeedSequence([self._settings.seed, frame_key])
                       .generate_state(1)[0])
            return _make(method, self._bodies[case], seed=seed,
                        **_options(method, self._settings, self._cap))
        return self._fixed[(case, method)]


def _solve(
    solver: Solver, run: Run, ranges: np.ndarray, initial: Angles | None, cap: int,
    where: str,
) -> SolveResult:
    try:
        return solver.solve(
            Measurements(ranges_m=ranges), initial,
            max_iterations=cap if run.method == "paper" else None,
        )
    except Exception as exc:
        # Solvers must not raise for data; if one does, say exactly where.
        raise ExperimentError(
            f"{run.label} raised on {where}: {type(exc).__name__}: {exc}"
        ) from exc


def _rows(
    experiment: str, body: Body, case: str, trial: int, step: int, time_s: float, run: Run,
    result: SolveResult, truth_m: np.ndarray, bound_m: np.ndarray,
) -> list[Row]:
    est = np.asarray(result.positions_m, dtype=np.float64)
    out = []
    for j, name in enumerate(body.agent_names):
        e = est[j] if est.shape == truth_m.shape else np.full(3, np.nan)
        err = float(np.linalg.norm(e - truth_m[j])) if np.all(np.isfinite(e)) else float("nan")
        out.append(Row(
            experiment=experiment, body=body.name, clock_case=case, trial=trial, step=step,
            time_s=time_s, method=run.method, start=run.start, agent=name, error_m=err,
            crlb_m=float(bound_m[j]), iterations=int(result.iterations),
            converged=bool(result.converged), valid=bool(np.asarray(result.valid)[j]),
            status=str(result.status),
            true_x_m=float(truth_m[j, 0]), true_y_m=float(truth_m[j, 1]),
            true_z_m=float(truth_m[j, 2]),
            est_x_m=float(e[0]), est_y_m=float(e[1]), est_z_m=float(e[2]),
        ))
    return out


def run_monte_carlo(
    experiment: str, body: Body, cases: Sequence[str], runs: Sequence[Run], trials: int,
    settings: Settings, progress: Progress | None = None,
) -> list[Row]:
    """Monte-Carlo trials: random pose, noise, offsets and random start per trial.

    Every trial's draws come from ``trial_rng(seed, experiment, trial)``, shared by all
    clock cases and runs (common random numbers, see :mod:`.sampling`).

    Raises:
        ExperimentError: a start is not a Monte-Carlo start, a solver is missing or raised.
    """
    for run in runs:
        if run.start not in MONTE_CARLO_STARTS:
            raise ExperimentError(
                f"run {run.label}: Monte-Carlo starts are {', '.join(MONTE_CARLO_STARTS)}"
            )
    cap = settings.paper_max_iterations
    bodies = {case: body.with_clock_case(case) for case in cases}
    solvers = _Solvers(bodies, runs, settings, cap)
    rows: list[Row] = []
    for trial in range(trials):
        draw = draw_trial(body, trial_rng(settings.seed, experiment, trial),
                          settings.polar_margin_rad)
        truth_m = true_positions(body, draw.truth)
        for case in cases:
            b = bodies[case]
            ranges = simulate_ranges(b, draw, settings.offset_max_m)
            bound = crlb_rmse(b, draw.truth)
            for run in runs:
                if not run.runs_in(case):
                    continue
                initial = {"own": None, "random": draw.initial, "true": draw.truth}[run.start]
                result = _solve(solvers.get(case, run.method, trial), run, ranges, initial,
                                cap, f"{experiment} {case} trial {trial}")
                rows.extend(_rows(experiment, b, case, trial, 0, 0.0, run, result,
                                  truth_m, bound))
            if progress is not None:
                progress.update()
    return rows


def run_trajectory(
    experiment: str, body: Body, cases: Sequence[str], runs: Sequence[Run], steps: int,
    n_runs: int, cap: int, settings: Settings, progress: Progress | None = None,
    trajectory: WaveTrajectory | None = None,
) -> list[Row]:
    """Frames along the known arm motion at ``settings.rate_hz``, warm starts carried over.

    ``predicted`` and ``previous`` start frame 0 from the known starting pose of the
    trajectory (a priori knowledge); afterwards from the run's own previous estimate
    (kept from the last frame whose estimate was finite). ``random`` draws a fresh
    guess every frame. The frame draws come from ``trial_rng(seed, "trajectory",
    run * steps + step)`` whatever the clock case, so the cases see the same noise.

    Raises:
        ExperimentError: the body is not a two-agent chain, a solver is missing or raised.
    """
    traj = WaveTrajectory() if trajectory is None else trajectory
    WaveTrajectory.check_body(body)
    bodies = {case: body.with_clock_case(case) for case in cases}
    solvers = _Solvers(bodies, runs, settings, cap)
    predictors = {run.label: KnownPathPredictor(body, traj, settings.rate_hz)
                  for run in runs if run.start == "predicted"}
    rows: list[Row] = []
    for case in cases:
        b = bodies[case]
        for index in range(n_runs):
            known_start = traj.angles(0.0)
            last: dict[str, SolveResult | None] = {run.label: None for run in runs}
            for p in predictors.values():
                p.reset(0.0)
            for step in range(steps):
                t_s = step / settings.rate_hz
                truth = traj.angles(t_s)
                draw = draw_trial(body, trial_rng(settings.seed, "trajectory",
                                                  index * steps + step),
                                  settings.polar_margin_rad, truth=truth)
                truth_m = true_positions(body, truth)
                ranges = simulate_ranges(b, draw, settings.offset_max_m)
                bound = crlb_rmse(b, truth)
                for run in runs:
                    if not run.runs_in(case):
                        continue
                    prev = last[run.label]
                    initial: Angles | None
                    if run.start == "random":
                        initial = draw.initial
                    elif run.start == "true":
                        initial = truth
                    elif run.start == "own":
                        initial = None
                    elif prev is None:
                        initial = known_start
                    elif run.start == "previous":
                        initial = prev.angles
                    else:
                        initial = predictors[run.label].predict(
                            np.asarray(prev.positions_m, dtype=np.float64))
                    result = _solve(solvers.get(case, run.method, index * steps + step), run,
                                    ranges, initial, cap,
                                    f"{experiment} {case} run {index} step {step}")
                    if np.all(np.isfinite(result.positions_m)) and np.all(
                            np.isfinite(result.angles.azimuth)) and np.all(
                            np.isfinite(result.angles.polar)):
                        last[run.label] = result
                    rows.extend(_rows(experiment, b, case, index, step, t_s, run, result,
                                      truth_m, bound))
                if progress is not None:
                    progress.update()
    return rows


def plan_sizes(figures: Iterable[str], settings: Settings) -> dict[str, int]:
    """Units of progress per experiment for the chosen figures."""
    chosen = set(figures)
    s = settings.sizes
    out: dict[str, int] = {}
    arm_cases = _arm_cases(chosen)
    if arm_cases:
        out["arm"] = s.arm_trials * len(arm_cases)
    if "fig2" in chosen:
        out["full_body"] = s.full_body_trials
    if "fig4" in chosen:
        out["trajectory"] = s.trajectory_steps * s.trajectory_runs
    if "iterations" in chosen:
        out["iterations"] = s.iteration_steps * s.iteration_runs * len(config.ARM_CASES)
    return out


def _arm_cases(chosen: set[str]) -> tuple[str, ...]:
    if "fig2" in chosen:
        return config.ARM_CASES
    if "fig3" in chosen:
        return ("asynchronous",)
    return ()


def run_figures(
    figures: Iterable[str], settings: Settings,
    progress: ProgressFactory | None = None,
) -> list[Row]:
    """Run what the chosen figures need, each experiment once, and return all rows.

    Raises:
        ExperimentError: an unknown figure name, or a solver problem.
    """
    chosen = set(figures)
    unknown = sorted(chosen - set(FIGURES))
    if unknown:
        raise ExperimentError(
            f"unknown experiment {unknown[0]!r}; choose from {', '.join(FIGURES)}"
        )
    sizes = plan_sizes(chosen, settings)

    @contextmanager
    def bar(name: str) -> Iterator[Progress | None]:
        p = progress(name, sizes[name]) if progress is not None else None
        try:
            yield p
        finally:
            if p is not None:
                p.close()

    rows: list[Row] = []
    arm = builtin_body("paper_arm")
    arm_cases = _arm_cases(chosen)
    if arm_cases:
        labels: list[str] = []
        for fig in ("fig2", "fig3"):
            if fig in chosen:
                labels += [r for r in ARM_RUNS[fig] if r not in labels]
        with bar("arm") as p:
            rows += run_monte_carlo("arm", arm, arm_cases, [parse_run(r) for r in labels],
                                    settings.sizes.arm_trials, settings, p)
    if "fig2" in chosen:
        full = builtin_body("full_body")
        with bar("full_body") as p:
            rows += run_monte_carlo("full_body", full, (config.FULL_BODY_CASE,),
                                    [parse_run(r) for r in FULL_BODY_RUNS],
                                    settings.sizes.full_body_trials, settings, p)
    if "fig4" in chosen:
        with bar("trajectory") as p:
            rows += run_trajectory("trajectory", arm, ("asynchronous",),
                                   [parse_run(r) for r in TRAJECTORY_RUNS],
                                   settings.sizes.trajectory_steps, settings.sizes.trajectory_runs,
                                   settings.paper_max_iterations, settings, p)
    if "iterations" in chosen:
        with bar("iterations") as p:
            rows += run_trajectory("iterations", arm, config.ARM_CASES,
                                   [parse_run(r) for r in TRAJECTORY_RUNS],
                                   settings.sizes.iteration_steps, settings.sizes.iteration_runs,
                                   settings.iterations_cap, settings, p)
    return rows
