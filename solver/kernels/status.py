"""The one table of solve statuses: code, name and summary priority.

The compiled kernels use the ``ST_*`` codes; :data:`STATUS_NAMES` maps a code to the
string published in :attr:`solver.api.SolveResult.status`; :data:`STATUS_PRIORITY` decides
which component status a whole frame reports (higher wins). All three derive from
:data:`STATUSES`, so a new status is one row here. No numba import: the names are
needed without compiling anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StatusInfo:
    """One status: its kernel code, published name, and summary priority (higher wins)."""

    code: int
    name: str
    priority: int
    meaning: str


#: Every status, in code order. A frame reports the highest-priority status of its
#: components (a component without data counts as "unobservable" unless all have none).
STATUSES = (
    StatusInfo(0, "ok", 0, "converged"),
    StatusInfo(1, "max_iterations", 2, "iteration cap reached before convergence"),
    StatusInfo(2, "reinitialised", 1, "the global search replaced the warm solution"),
    StatusInfo(3, "lost", 5, "the kept solution fails the χ² residual test"),
    StatusInfo(4, "unobservable", 4, "an agent's direction or position is not determined"),
    StatusInfo(5, "no_data", 6, "no usable range in any component"),
    StatusInfo(6, "deadline", 3, "still iterating when the deadline passed"),
)
if [s.code for s in STATUSES] != list(range(len(STATUSES))):
    raise AssertionError("STATUSES must be listed in code order 0, 1, …")

_CODE = {s.name: s.code for s in STATUSES}

#: Status strings by code.
STATUS_NAMES = tuple(s.name for s in STATUSES)
#: Summary priority by code (int64, read by the compiled summary).
STATUS_PRIORITY = np.array([s.priority for s in STATUSES], dtype=np.int64)

# Plain module-level ints: numba freezes them as compile-time constants.
ST_OK = _CODE["ok"]
ST_MAX_ITER = _CODE["max_iterations"]
ST_REINIT = _CODE["reinitialised"]
ST_LOST = _CODE["lost"]
ST_UNOBSERVABLE = _CODE["unobservable"]
ST_NO_DATA = _CODE["no_data"]
ST_DEADLINE = _CODE["deadline"]
