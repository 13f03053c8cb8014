"""Solvers and predictors by name: one lookup mechanism for both.

``make_solver("production", body)`` is the daemon's default solver and
``make_predictor("previous", body)`` (in :mod:`solver.predict`) its default warm start.
A :class:`Registry` maps names to ``"module:Class"`` and imports the class on first use,
so the registry works even when an optional module is absent (asking for it then raises
:class:`UnknownSolverError` naming it) and importing this module (as the configuration
does, for the name lists) compiles and imports nothing heavy.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import MutableMapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from solver.errors import UnknownSolverError

if TYPE_CHECKING:  # types only: the configuration imports this module on every command
    from solver.api import Solver
    from solver.body import Body

#: Registered solver names → "module:Class"; each class is built as ``Class(body, **options)``.
SOLVERS: dict[str, str] = {
    "production": "solver.production:ProductionSolver",
    "paper": "solver.paper:PaperSolver",
    "ml": "solver.ml:MlSolver",
}

#: Registered predictor names → "module:Class", built as ``Class(body, **options)``.
PREDICTORS: dict[str, str] = {
    "previous": "solver.predict:PreviousPredictor",
    "constant_velocity": "solver.predict:ConstantVelocityPredictor",
    "alpha_beta": "solver.predict:AlphaBetaPredictor",
    "kalman": "solver.predict:KalmanPredictor",
}

#: The names used when none is configured.
DEFAULT_SOLVER = "production"
DEFAULT_PREDICTOR = "previous"


@dataclass(frozen=True)
class Registry:
    """Names of one kind of component (``kind``: "solver", "predictor") → "module:Class".

    ``targets`` is the module-level table itself (not a copy), so a name registered
    there later, e.g. by a test or a plug-in, is found too.
    """

    kind: str
    targets: MutableMapping[str, str]

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self.targets)

    def load(self, name: str) -> type[Any]:
        """The class registered under ``name`` (imported on first use).

        Raises:
            UnknownSolverError: no such name, or its module/class cannot be imported;
                the message lists the registered names.
        """
        registered = ", ".join(sorted(self.targets))
        try:
            target = self.targets[name]
        except KeyError:
            raise UnknownSolverError(
                f"no {self.kind} named {name!r}; choose one of {registered}"
            ) from None
        module_name, _, class_name = target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            # Only the registered module (or a parent package) missing means "not
            # available"; a missing dependency deeper inside it is a real bug: re-raise.
            if exc.name is not None and module_name.startswith(exc.name):
                raise UnknownSolverError(
                    f"{self.kind} {name!r} ({target}) is not available: module "
                    f"{exc.name!r} is missing; registered: {registered}"
                ) from exc
            raise
        try:
            cls: type[Any] = getattr(module, class_name)
        except AttributeError as exc:
            raise UnknownSolverError(
                f"{self.kind} {name!r}: {module_name} has no class {class_name!r}"
            ) from exc
        return cls

    def build(self, name: str, body: Body, **options: Any) -> Any:
        """``Class(body, **options)`` for the class registered as ``name``.

        Raises:
            UnknownSolverError: ``name`` is not registered or not importable.
            ValueError: an option the class does not accept (named), or options its
                constructor refuses with a TypeError.
            SolverError: whatever the constructor raises for a bad option value.
        """
        cls = self.load(name)
        accepted = _keyword_options(cls)
        if accepted is not None:
            for key in options:
                if key not in accepted:
                    raise ValueError(
                        f"{self.kind} {name!r} has no option {key!r}; options: "
                        f"{', '.join(sorted(accepted)) or '(none)'}"
                    )
        try:
            return cls(body, **options)
        except TypeError as exc:
            raise ValueError(
                f"{self.kind} {name!r}: bad options {sorted(options)}: {exc}"
            ) from exc


SOLVER_REGISTRY = Registry("solver", SOLVERS)
PREDICTOR_REGISTRY = Registry("predictor", PREDICTORS)


def solver_class(name: str) -> type[Any]:
    """The solver class registered under ``name`` (see :meth:`Registry.load`)."""
    return SOLVER_REGISTRY.load(name)


def make_solver(name: str, body: Body, **options: Any) -> Solver:
    """Build the solver registered as ``name`` for ``body``.

    Raises:
        UnknownSolverError: ``name`` is not registered or not importable.
        ValueError: an option the solver does not accept (named), or a bad option value.
    """
    solver: Solver = SOLVER_REGISTRY.build(name, body, **options)
    return solver


def _keyword_options(cls: type[Any]) -> set[str] | None:
    """Keyword options of ``cls.__init__`` after ``body``; None if it takes **kwargs."""
    params = list(inspect.signature(cls.__init__).parameters.values())[2:]
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params
            if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)}
