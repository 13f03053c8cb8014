"""The numba options of the driver's compiled kernels, and their on-disk cache key.

numba invalidates a cached function only when *its own* source file changes, but an
entry point carries the code of every kernel it calls from the other modules here. So
each kernel's cache entry is keyed on :data:`SOURCE_STAMP` (name, mtime and size of
every module of this package): editing any of them recompiles all of them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from numba import njit

#: ``cache``: machine code kept on disk (``NUMBA_CACHE_DIR`` is honoured); ``nogil``: the
#: daemon's other threads run while the reader decodes; ``error_model="numpy"``: no
#: Python exception machinery in the loops (every division here has a checked divisor).
KERNEL_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False,
                                  "error_model": "numpy"}

#: (file name, mtime, size) of every module of this package.
SOURCE_STAMP = tuple(
    (p.name, p.stat().st_mtime, p.stat().st_size)
    for p in sorted(Path(__file__).resolve().parent.glob("*.py"))
)


def kernel(fn: Callable[..., Any]) -> Any:
    """A small kernel: inlined into its callers at numba's IR level.

    Why: a separately compiled kernel is compiled once per combination of argument
    types it is called with (a literal ``0`` and an ``int64`` count as two) and each is
    finalised with everything it calls linked in (≈ 1 s of CPU each here; all the
    driver's kernels compiled separately cost ≈ 80 s cold). Inlining is no cure for
    big ones: numba deep-copies the callee's IR, with everything inlined into it, at
    every call site (inlining everything cost more still). So small leaves are
    inlined and a few big ones (:func:`entry`) compiled on their own, each called
    from one place with one set of types. Called from Python a kernel compiles alone.
    """
    return _stamped(njit(**KERNEL_OPTIONS, inline="always")(fn))


def entry(fn: Callable[..., Any]) -> Any:
    """A big kernel, compiled on its own (lazily on its first call, cached on disk keyed
    on :data:`SOURCE_STAMP`): the entry point :func:`drivers.kernels.decoder.feed` and
    the few stages it calls, each from one place (see :func:`kernel`)."""
    return _stamped(njit(**KERNEL_OPTIONS)(fn))


def _stamped(dispatcher: Any) -> Any:
    """Key ``dispatcher``'s cache index on :data:`SOURCE_STAMP` instead of its own file."""
    # numba's cache internals: the index file's source stamp, checked on load
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is not None and hasattr(cache_file, "_source_stamp"):
        cache_file._source_stamp = SOURCE_STAMP
    return dispatcher
