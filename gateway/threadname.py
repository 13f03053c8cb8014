"""Name the calling OS thread, so that ``top -H``, ``ps -L`` and /proc show which thread
of the daemon uses the CPU (Python's thread names are not passed to the OS)."""

from __future__ import annotations

import ctypes
import sys

_PR_SET_NAME = 15  # linux/prctl.h
_MAX_BYTES = 15  # the kernel keeps 16 bytes including the terminating NUL


def name_native_thread(name: str) -> None:
    """Set the calling thread's kernel name (``comm``) to ``name``, cut to 15 bytes.

    Best effort: on systems without ``prctl`` (not Linux) nothing happens, since a missing
    thread name costs only diagnostics.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_NAME, name.encode()[:_MAX_BYTES], 0, 0, 0)
    except (OSError, AttributeError):
        return
