"""Compiled (numba) inner loops of the production solver and its tracker, split by
algorithm.

Everything one frame needs happens inside one compiled call: measurement weights,
forward kinematics, the full kinematic-chain Jacobian in tangent-plane coordinates,
exact elimination of the clock offsets (weighted variable projection), normal
equations, a small Cholesky solve, the Levenberg–Marquardt update on the sphere, the
observability check, the covariance and, for cold starts or lost tracks, the global
initialiser (beam search over a Fibonacci sphere followed by LM refinement).

Modules, in call order from the bottom up:

* :mod:`~solver.kernels.status` — the status table (codes, names, priority); no numba;
* :mod:`~solver.kernels.common` — the named records (packed body, settings, frame data,
  workspace, outputs) and the statistics/summary columns; no numba;
* :mod:`~solver.kernels.jit` — the jit options of every kernel;
* :mod:`~solver.kernels.geometry` — sphere geometry, kinematics, residuals, normal
  equations, second-order terms, small dense solves;
* :mod:`~solver.kernels.workspace` — allocation of a solve's scratch arrays;
* :mod:`~solver.kernels.lm` — the LM/Newton iteration on one component;
* :mod:`~solver.kernels.global_init` — the global initialiser and the lost-track test;
* :mod:`~solver.kernels.finalize` — observability, covariance, statistics, summary;
* :mod:`~solver.kernels.clock` — the monotonic clock inside compiled code (deadlines);
* :mod:`~solver.kernels.frame` — the phases of a frame and the single-frame entry point;
  with or without a deadline;
* :mod:`~solver.kernels.batch` — the batch entry points (serial and threaded);
* :mod:`~solver.kernels.track` — the tracker's prediction and robust MAP update
  (:mod:`solver.track`);
* :mod:`~solver.kernels.diagnostics` — entry points for tests.

Nothing is compiled at import time: numba compiles on the first call (or loads the
on-disk cache; numba honours ``NUMBA_CACHE_DIR``). Importing this package imports no
numba; the modules that compile do.
"""
