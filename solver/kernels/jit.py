"""The one set of numba options every solver kernel is compiled with, and the on-disk
cache keyed on the whole kernel package.

numba invalidates a cached function only when *its own* source file changes, but a
compiled entry point contains the code of every kernel it calls, from other modules of
this package. So every kernel's cache entry is stamped with :data:`SOURCE_STAMP`
(name, mtime and size of every module here): editing any kernel module recompiles all
of them, as when they were one file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from numba import njit

#: The options of :func:`kernel` (``parallel=True`` added by :func:`parallel_kernel`).
KERNEL_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False,
                                  "error_model": "numpy"}

#: (file name, mtime, size) of every module of the kernel package.
SOURCE_STAMP = tuple(
    (p.name, p.stat().st_mtime, p.stat().st_size)
    for p in sorted(Path(__file__).resolve().parent.glob("*.py"))
)


def _package_stamped(dispatcher: Any) -> Any:
    """Key ``dispatcher``'s cache index on :data:`SOURCE_STAMP` instead of its own file.

    Uses numba's cache internals (the index file's source stamp, checked on load and
    written on save); ``tests/test_solver_prod_api.py`` checks that it took effect, so
    a numba release that changes them fails loudly instead of serving stale code.
    """
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is not None and hasattr(cache_file, "_source_stamp"):
        cache_file._source_stamp = SOURCE_STAMP
    return dispatcher


def kernel(fn: Callable[..., Any]) -> Any:
    """Compile ``fn`` the way every solver kernel is compiled (lazily, on first call).

    ``cache=True``: the machine code is kept on disk (numba honours ``NUMBA_CACHE_DIR``),
    keyed on the whole package (see the module docstring); ``nogil``: the daemon's other
    threads run during a solve; ``fastmath=False``: IEEE arithmetic, so results do not
    depend on how LLVM vectorises a loop; ``error_model="numpy"``: a division by zero
    gives inf/NaN (handled by the callers) instead of raising.
    """
    return _package_stamped(njit(**KERNEL_OPTIONS)(fn))


def inline_kernel(fn: Callable[..., Any]) -> Any:
    """:func:`kernel` inlined into its callers at numba's IR level (``inline="always"``):
    for a middle level with one caller (or two) that itself calls big kernels, e.g.
    ``finalize_comp``, ``sweep_comp``, ``research_comp``.

    Why: numba finalises every compiled function with all the code it calls linked in,
    and LLVM optimises and emits that whole closure again; a separately compiled middle
    level costs the compile of everything below it once more (measured against the
    single-module kernels, alternated: a cold ``warmup(paper_arm)`` 3 % slower with no
    kernel inlined, 13 % faster with these 15 middle levels inlined). Not a run-time
    tool: an inlined kernel's arguments are reference-counted as a call's are (see
    :mod:`solver.kernels.common`). Called from Python it still compiles on its own.
    """
    return _package_stamped(njit(**KERNEL_OPTIONS, inline="always")(fn))


def parallel_kernel(fn: Callable[..., Any]) -> Any:
    """:func:`kernel` with ``parallel=True`` (``prange`` loops run on numba's threads)."""
    return _package_stamped(njit(**KERNEL_OPTIONS, parallel=True)(fn))
