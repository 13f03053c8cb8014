"""Empirical CDFs and percentiles that count failures (NaN) as infinitely bad.

A failed solve (non-finite estimate) must not vanish from an error CDF: it is sorted
to the end as +inf, so the curve stops below 1 and high percentiles become inf.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def as_failures_inf(values: Iterable[float]) -> FloatArray:
    """The values as a float array with NaN replaced by +inf."""
    arr = np.asarray(list(values), dtype=np.float64)
    return np.where(np.isnan(arr), np.inf, arr)


def ecdf(values: Iterable[float]) -> tuple[FloatArray, FloatArray]:
    """Sorted finite values and their CDF levels k/n (failures count in n, not in x).

    Raises:
        ValueError: no values.
    """
    arr = np.sort(as_failures_inf(values))
    if arr.size == 0:
        raise ValueError("ecdf of an empty sample")
    levels = np.arange(1, arr.size + 1, dtype=np.float64) / arr.size
    finite = np.isfinite(arr)
    return arr[finite], levels[finite]


def percentile(values: Iterable[float], q: float) -> float:
    """The q-th percentile (0..100, linear interpolation); inf if it falls on a failure.

    Raises:
        ValueError: no values, or ``q`` outside [0, 100].
    """
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile {q} must be within [0, 100]")
    arr = np.sort(as_failures_inf(values))
    if arr.size == 0:
        raise ValueError("percentile of an empty sample")
    pos = (arr.size - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    if not (np.isfinite(arr[lo]) and np.isfinite(arr[hi])):
        return math.inf
    return float(arr[lo] + (arr[hi] - arr[lo]) * (pos - lo))


def failure_fraction(values: Iterable[float]) -> float:
    """Fraction of non-finite values (failed solves); 0 for an empty sample."""
    arr = as_failures_inf(values)
    return float(np.mean(~np.isfinite(arr))) if arr.size else 0.0
