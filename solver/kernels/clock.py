"""The monotonic clock inside compiled code, for the deadline of a single-call solve.

:func:`monotonic_s` reads ``clock_gettime(CLOCK_MONOTONIC)``, the clock of Python's
``time.perf_counter()`` and ``time.monotonic()`` on Linux, so a deadline computed in
Python as ``time.perf_counter() + budget`` can be checked between LM iterations without
leaving the compiled call. The C function is declared by name and resolved when the
machine code is linked (libc is in every Python process), not embedded as an address as
a ctypes pointer would be: the kernels that use it stay cacheable on disk. About 50 ns a
reading. ``tests/test_solver_prod_api.py`` checks it against ``time.perf_counter()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from solver.kernels.jit import kernel

#: Linux's CLOCK_MONOTONIC.
CLOCK_MONOTONIC = 1


@intrinsic
def _clock_gettime(typingctx: Any, clock_id: Any, buf: Any) -> Any:
    """``clock_gettime(clock_id, buf)`` with ``buf`` an int64[2] array (s, ns)."""
    sig = types.int32(types.int32, buf)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        clk, arr = args
        ary = context.make_array(signature.args[1])(context, builder, arr)
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32), i8p])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        return builder.call(fn, [clk, builder.bitcast(ary.data, i8p)])

    return sig, codegen


@kernel
def monotonic_s() -> float:
    """Seconds of CLOCK_MONOTONIC (``time.perf_counter()``'s clock on Linux)."""
    buf = np.empty(2, dtype=np.int64)
    _clock_gettime(np.int32(CLOCK_MONOTONIC), buf)  # type: ignore[call-arg]  # (typingctx is numba's)
    return float(buf[0]) + float(buf[1]) * 1e-9
