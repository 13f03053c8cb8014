"""The solver interface every estimator implements, and its value types.

A solver is built for one :class:`~solver.body.Body` and then called once per
frame with the measured pseudo-ranges. It never raises for bad data: missing or
non-finite ranges, too few measurements, degenerate geometry all come back as a
result with ``valid`` False for the agents concerned (and ``converged`` False).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Angles:
    """Limb orientations: azimuth θ and polar φ per agent, radians, shape (n_agents,)."""

    azimuth: FloatArray
    polar: FloatArray


@dataclass(frozen=True)
class Measurements:
    """One frame's pseudo-ranges as the solver sees them.

    ``ranges_m``: shape (n_agents, n_anchors) in body agent order, metres, NaN where
    missing; each contains the true distance plus the agent's clock-group offset
    (after the driver's coarse reference removal) plus noise.
    ``quality``: optional first-path quality bytes 0..255, same shape (0 = missing).
    ``sigma_m``: optional per-measurement standard deviation overriding the body's.
    """

    ranges_m: FloatArray
    quality: NDArray[np.uint8] | None = None
    sigma_m: FloatArray | None = None


@dataclass(frozen=True)
class SolveResult:
    """Everything a solve returns.

    Attributes:
        angles: estimated orientations (rad).
        positions_m: agent positions, shape (n_agents, 3), metres, body frame.
        offsets_m: estimated range offset per clock group (metres), keyed by group name.
        iterations: iterations used.
        converged: the step fell below the threshold within the caps.
        residual_rms_m: weighted-fit residual RMS over the used measurements, metres.
        covariance_m2: position covariance estimate, shape (n_agents, 3, 3), m².
        valid: per agent, observable and finite.
        chi2_per_dof: normalised chi-square of the fit (≈1 when the model fits), NaN if no dof.
        status: short machine-readable reason ("ok", "max_iterations", "deadline",
            "unobservable", "lost", ...).
    """

    angles: Angles
    positions_m: FloatArray
    offsets_m: dict[str, float]
    iterations: int
    converged: bool
    residual_rms_m: float
    covariance_m2: FloatArray
    valid: BoolArray
    chi2_per_dof: float
    status: str = "ok"


class Solver(Protocol):
    """One estimator for one body. Implementations register themselves by name."""

    name: str

    def solve(
        self,
        measurements: Measurements,
        initial: Angles | None = None,
        *,
        max_iterations: int | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """Estimate the pose of one frame.

        Args:
            measurements: the frame's pseudo-ranges.
            initial: warm start; None means a cold start (global initialiser).
            max_iterations: iteration cap overriding the solver's default.
            deadline: ``time.perf_counter()`` value after which the solver stops and
                returns its best estimate with ``status == "deadline"``.
        """
        ...


def fast_constructor(cls: type[Any]) -> Any:
    """``cls.__new__`` bound to ``cls``, for building a plain frozen dataclass by filling
    its ``__dict__`` directly: frozen dataclasses set every field through
    ``object.__setattr__`` (≈ 0.3 µs a field), which matters for the values built every
    round. The caller must set every field.

    Raises:
        TypeError: ``cls`` validates (``__post_init__``) or uses slots.
    """
    if hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        raise TypeError(f"{cls.__name__} validates or uses slots: build it with __init__")
    return functools.partial(object.__new__, cls)

