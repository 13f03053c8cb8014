"""Sizes and settings of the experiments: every choice the paper leaves open.

The values here are the ones ``docs/experiments.md`` documents; change them there too.
All lengths in metres, angles in radians, times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from experiments import ExperimentError

#: Clock cases of the paper's Fig. 2 (on the two-agent arm "partial" is "asynchronous").
ARM_CASES = ("synchronous", "group", "asynchronous")
#: Clock case of the full-body run: its own four limb groups (partial group synchronous).
FULL_BODY_CASE = "partial"
#: Poses: azimuth uniform in [-π, π), polar angle uniform in [margin, π - margin]; the
#: margin keeps the spherical parametrisation away from its poles (θ undefined there).
POLAR_MARGIN_RAD = 0.2
#: Clock offsets: uniform in [-max, max] per clock group, drawn afresh every frame.
OFFSET_MAX_M = 3.0
#: The paper's iteration budget for its TS method.
PAPER_MAX_ITERATIONS = 100
#: Stopping threshold of the paper's TS method: the largest |δ| of one step, rad. At
#: 0.30 m limbs 1e-6 rad moves an agent by 0.3 µm, four orders below the ranging noise.
PAPER_STEP_TOL_RAD = 1e-6
#: Iteration cap of the iterations-to-convergence experiment (high enough to see the tail).
ITERATIONS_CAP = 1000
#: Trajectory update rate (Hz) of Figs. 4 and the iterations experiment.
RATE_HZ = 100.0


@dataclass(frozen=True)
class Sizes:
    """How many trials and steps each experiment runs.

    Attributes:
        arm_trials: Monte-Carlo trials per clock case on the paper's arm (Figs. 2, 3).
        full_body_trials: Monte-Carlo trials of the full body, partial group case.
        trajectory_steps: frames per Fig. 4 trajectory run (at :data:`RATE_HZ`).
        trajectory_runs: independent noise realisations of the Fig. 4 trajectory.
        iteration_steps: frames per run of the iterations experiment, per clock case.
        iteration_runs: runs of the iterations experiment per clock case.
    """

    arm_trials: int
    full_body_trials: int
    trajectory_steps: int
    trajectory_runs: int
    iteration_steps: int
    iteration_runs: int

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not isinstance(value, int) or value < 1:
                raise ExperimentError(f"sizes.{name}: {value!r} must be a positive integer")

    def with_trials(self, trials: int) -> Sizes:
        """A copy with ``arm_trials`` set and the full-body trials scaled alongside.

        Raises:
            ExperimentError: ``trials`` is not a positive integer.
        """
        if trials < 1:
            raise ExperimentError(f"--trials: {trials} must be at least 1")
        scale = max(1, round(trials * self.full_body_trials / self.arm_trials))
        return replace(self, arm_trials=trials, full_body_trials=scale)


#: Default sizes: the published figures; a few minutes on a 2-core machine.
DEFAULT_SIZES = Sizes(
    arm_trials=500,
    full_body_trials=60,
    trajectory_steps=200,
    trajectory_runs=3,
    iteration_steps=200,
    iteration_runs=1,
)
#: ``--quick`` sizes for the tests; the orderings the tests assert hold with margin here.
QUICK_SIZES = Sizes(
    arm_trials=130,
    full_body_trials=8,
    trajectory_steps=50,
    trajectory_runs=1,
    iteration_steps=30,
    iteration_runs=1,
)


@dataclass(frozen=True)
class Settings:
    """Everything an experiment run depends on besides the solvers themselves."""

    seed: int = 1
    sizes: Sizes = DEFAULT_SIZES
    polar_margin_rad: float = POLAR_MARGIN_RAD
    offset_max_m: float = OFFSET_MAX_M
    paper_max_iterations: int = PAPER_MAX_ITERATIONS
    paper_step_tol_rad: float = PAPER_STEP_TOL_RAD
    iterations_cap: int = ITERATIONS_CAP
    rate_hz: float = RATE_HZ

    def __post_init__(self) -> None:
        if not 0.0 <= self.polar_margin_rad < 1.5:
            raise ExperimentError(
                f"polar_margin_rad: {self.polar_margin_rad} must be in [0, 1.5) rad"
            )
        if not self.offset_max_m >= 0.0:
            raise ExperimentError(f"offset_max_m: {self.offset_max_m} must be >= 0 m")
        if self.paper_max_iterations < 1 or self.iterations_cap < 1:
            raise ExperimentError("iteration caps must be at least 1")
        if not self.paper_step_tol_rad > 0.0:
            raise ExperimentError(f"paper_step_tol_rad: {self.paper_step_tol_rad} must be > 0")
        if not self.rate_hz > 0.0:
            raise ExperimentError(f"rate_hz: {self.rate_hz} must be > 0 Hz")
