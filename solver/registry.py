"""Solvers by name.

``make_solver("production", body)`` is the daemon's default. Implementations are
imported lazily by module path, so the registry works even when an optional solver's
module is absent (asking for it then raises :class:`UnknownSolverError` naming it) and
importing the registry compiles and imports nothing heavy.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from solver.api import Solver
from solver.body import Body
from solver.errors import UnknownSolverError

#: Registered solver names → "module:Class"; each class is built as ``Class(body, **options)``.
SOLVERS: dict[str, str] = {
    "production": "solver.production:ProductionSolver",
    "paper": "solver.paper:PaperSolver",
    "ml": "solver.ml:MlSolver",
}

#: The name used when none is configured.
DEFAULT_SOLVER = "production"


def solver_class(name: str) -> type[Any]:
    """The class registered under ``name`` (imported on first use).

    Raises:
        UnknownSolverError: no such name, or its module/class cannot be imported; the
            message lists the registered names.
    """
    try:
        target = SOLVERS[name]
    except KeyError:
        raise UnknownSolverError(
            f"no solver named {name!r}; choose one of {', '.join(sorted(SOLVERS))}"
        ) from None
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module_name.startswith(exc.name):
            raise UnknownSolverError(
                f"solver {name!r} ({target}) is not available: module {exc.name!r} is missing"
                f"; registered: {', '.join(sorted(SOLVERS))}"
            ) from exc
        raise
    try:
        cls = getattr(module, class_name)
    except AttributeError as exc:
        raise UnknownSolverError(
            f"solver {name!r}: {module_name} has no class {class_name!r}"
        ) from exc
    return cls


def make_solver(name: str, body: Body, **options: Any) -> Solver:
    """Build the solver registered as ``name`` for ``body``.

    Raises:
        UnknownSolverError: ``name`` is not registered or not importable.
        ValueError: an option the solver does not accept (named), or a bad option value.
    """
    cls = solver_class(name)
    accepted = _keyword_options(cls)
    if accepted is not None:
        for key in options:
            if key not in accepted:
                raise ValueError(
                    f"solver {name!r} has no option {key!r}; options: "
                    f"{', '.join(sorted(accepted)) or '(none)'}"
                )
    try:
        solver: Solver = cls(body, **options)
    except TypeError as exc:
        raise ValueError(f"solver {name!r}: bad options {sorted(options)}: {exc}") from exc
    return solver


def _keyword_options(cls: type[Any]) -> set[str] | None:
    """Keyword options of ``cls.__init__`` after ``body``; None if it takes **kwargs."""
    params = list(inspect.signature(cls.__init__).parameters.values())[2:]
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params
            if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)}
