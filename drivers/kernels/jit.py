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
    finalised with everything it calls linked in; all the driver's kernels compiled
    separately cost ≈ 80 s of CPU cold. Inlining is no cure for big ones: numba
    deep-copies the callee's IR, with everything already inlined into it, at every
    call site (everything inlined into :func:`entry` points cost ≈ 30 s, nested
    decoder stages inlined into one another ≈ 45 s). So small kernels are inlined,
    each called from as few places as the code allows, and the six stages of
    :func:`entry` are compiled on their own (≈ 19 s of CPU cold in all, measured with
    an empty cache and numba's compile events on the shared 2-core machine). Called
    from Python a kernel compiles on its own (the tests do that).
    """
    return _stamped(njit(**KERNEL_OPTIONS, inline="always")(fn))


def entry(fn: Callable[..., Any]) -> Any:
    """A stage compiled on its own, lazily on its first call and cached on disk keyed
    on :data:`SOURCE_STAMP`: the entry point :func:`drivers.kernels.decoder.feed` and the
    stages below it (``_frame_end``, ``_seq``, :func:`drivers.kernels.ranges.convert`,
    :func:`drivers.kernels.ranges.update`, :func:`drivers.kernels.parse.parse`), each
    called from one place with one set of argument types (no literal argument: a
    literal ``0`` would compile a second specialisation)."""
    return _stamped(njit(**KERNEL_OPTIONS)(fn))


def _stamped(dispatcher: Any) -> Any:
    """Key ``dispatcher``'s cache index on :data:`SOURCE_STAMP` instead of its own file."""
    # numba's cache internals: the index file's source stamp, checked on load
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is not None and hasattr(cache_file, "_source_stamp"):
        cache_file._source_stamp = SOURCE_STAMP
    return dispatcher
