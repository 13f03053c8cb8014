"""Exception tree of the ``solver`` package."""

from __future__ import annotations


class SolverError(Exception):
    """Base of every error raised on purpose by the solver package."""


class BodyError(SolverError):
    """A body definition is invalid; the message names the key (e.g. ``agents[1].parent``)."""


class UnknownSolverError(SolverError):
    """No solver or predictor is registered under the requested name."""


class OptionError(SolverError, ValueError):
    """A solver option is out of range; the message names the option.

    Also a :class:`ValueError`, so callers written against ``except ValueError`` keep
    working.
    """


class ShapeError(SolverError, ValueError):
    """An input array does not have the shape the body requires (a caller bug, not bad
    data); the message names the argument. Also a :class:`ValueError`."""
