"""Exception tree of the ``solver`` package."""

from __future__ import annotations


class SolverError(Exception):
    """Base of every error raised on purpose by the solver package."""


class BodyError(SolverError):
    """A body definition is invalid; the message names the key (e.g. ``agents[1].parent``)."""


class UnknownSolverError(SolverError):
    """No solver or predictor is registered under the requested name."""
