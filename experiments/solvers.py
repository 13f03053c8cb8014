"""Access to the estimators under test and the CRLB, with clear errors when missing.

The solvers are looked up through :func:`solver.registry.make_solver` by name, so the
experiments run exactly what the gateway runs. Imports happen on first use: the rest
of the harness (sampling, statistics, plots) works without them.
"""

from __future__ import annotations

import importlib
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from experiments import ExperimentError
from solver.api import Angles, Solver
from solver.body import Body
from solver.errors import SolverError

FloatArray = NDArray[np.float64]


def _module(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ExperimentError(
            f"{name} is not available ({exc}); the experiments need the solver package's "
            "registry and CRLB modules"
        ) from exc


def make(name: str, body: Body, **options: Any) -> Solver:
    """The registered solver ``name`` for ``body`` with ``options``.

    Raises:
        ExperimentError: the registry is missing or does not know ``name``.
    """
    registry = _module("solver.registry")
    try:
        return cast(Solver, registry.make_solver(name, body, **options))
    except (SolverError, ValueError, TypeError) as exc:
        raise ExperimentError(f"cannot build solver {name!r}: {exc}") from exc


def crlb_rmse(body: Body, truth: Angles) -> FloatArray:
    """Per-agent CRLB on the position RMSE at the true pose, m (clock case from ``body``)."""
    result = _module("solver.crlb").crlb(body, truth)
    return np.asarray(result.rmse_bound_m, dtype=np.float64)
