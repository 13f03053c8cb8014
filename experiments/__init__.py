"""Reproduction of the paper's simulation experiments (Section V, Figs. 2–4) and more.

``uwb-gateway experiments`` runs seeded Monte-Carlo trials and trajectory runs on the
built-in bodies, solves every frame with the registered solvers (``ml``, ``paper``,
``production``), writes one CSV row per trial, agent and method, and draws the CDF
plots with the CRLB (matplotlib is an optional extra). Every choice the paper leaves
open is a named constant in :mod:`experiments.config` and is documented in
``docs/experiments.md``.

Research beside the product, not part of it: the package uses the solvers only through
their public interface (:mod:`solver.registry`, :mod:`solver.api`, :mod:`solver.crlb`,
:mod:`solver.body`, :mod:`solver.kinematics`, :mod:`solver.errors`), and nothing in
``solver/`` imports it.

Modules: ``config`` (sizes and settings), ``sampling`` (poses, noise, offsets, starts),
``trajectory`` (the Fig. 4 arm motion and the known-path predictor), ``records`` (CSV),
``stats`` (CDFs, percentiles), ``runner`` (the experiments), ``report`` (tables and
the paper's findings), ``plots`` (PNG figures), ``progress`` (stderr bar), ``cli``.
"""

from __future__ import annotations

from solver.errors import SolverError


class ExperimentError(SolverError):
    """An experiment cannot run: bad size or option, missing solver or plotting library."""
