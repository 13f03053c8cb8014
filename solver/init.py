"""Global initialisation for cold starts and lost tracks, and the lost-track threshold.

The search itself runs compiled (:func:`solver.kernels.global_init.init_comp`); this
module holds the pieces that are plain numerics:

* :func:`fibonacci_sphere` — the grid of candidate limb directions;
* :func:`chi2_quantile` — exact χ² quantiles (regularised incomplete gamma, no scipy at
  start-up) for the residual test that declares a warm-started solution lost.

Cold-start angles for one frame are ``ProductionSolver(body).solve(Measurements(r))``.

Method (details in ``docs/solver.md``): the body splits into independent components
(agents linked by the kinematic chain or a shared clock). In each, agents are placed
parents first; every kept partial solution is extended by every grid direction for the
next agent and scored by the variable-projected cost of the ranges placed so far (each
clock offset eliminated as the weighted mean of its placed members' residuals). A beam
of the best mutually distinct candidates survives each level; the best few complete
candidates are refined by Levenberg–Marquardt and the lowest cost wins.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from solver.errors import OptionError

FloatArray = NDArray[np.float64]


def fibonacci_sphere(n: int) -> FloatArray:
    """``n`` nearly uniform unit vectors (Fibonacci lattice), shape (n, 3).

    Raises:
        OptionError: ``n`` < 2 (a ``ValueError`` too).
    """
    if n < 2:
        raise OptionError(f"fibonacci_sphere: n={n} must be at least 2")
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    rho = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))  # golden angle
    return np.ascontiguousarray(np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1))


def grid_spacing_rad(n: int) -> float:
    """Typical angular spacing of an ``n``-point Fibonacci sphere, sqrt(4π/n) rad."""
    return math.sqrt(4.0 * math.pi / n)


def _reg_lower_gamma(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) (series / Lentz continued fraction)."""
    if x <= 0.0:
        return 0.0
    lg = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = 1.0 / a
        total = term
        ap = a
        for _ in range(10000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return min(1.0, total * math.exp(lg))
    # Q(a, x) by the modified Lentz continued fraction
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        if abs(d) < tiny:
            d = tiny
        c = b + an / c
        if abs(c) < tiny:
            c = tiny
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(lg) * h)


@lru_cache(maxsize=4096)
def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the χ² distribution with ``dof`` degrees of freedom.

    Newton iteration on the regularised incomplete gamma function from the
    Wilson–Hilferty start, safeguarded by bisection; relative accuracy ~1e-12.

    Raises:
        OptionError: ``p`` not in (0, 1) or ``dof`` < 1 (a ``ValueError`` too).
    """
    if not 0.0 < p < 1.0:
        raise OptionError(f"chi2_quantile: probability {p} must be in (0, 1)")
    if dof < 1:
        raise OptionError(f"chi2_quantile: dof={dof} must be at least 1")
    k = float(dof)
    a = 0.5 * k
    # Wilson–Hilferty start, z from a rational approximation of the normal quantile.
    t = math.sqrt(-2.0 * math.log(min(p, 1.0 - p)))
    z = t - (2.515517 + 0.802853 * t + 0.010328 * t * t) / (
        1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t ** 3)
    if p < 0.5:
        z = -z
    c = 2.0 / (9.0 * k)
    x = max(1e-8, k * (1.0 - c + z * math.sqrt(c)) ** 3)
    lo, hi = 0.0, max(2.0 * x, k + 40.0 * math.sqrt(k) + 100.0)
    for _ in range(200):
        f = _reg_lower_gamma(a, 0.5 * x) - p
        if f > 0.0:
            hi = x
        else:
            lo = x
        dens = math.exp((a - 1.0) * math.log(0.5 * x) - 0.5 * x - math.lgamma(a)) * 0.5
        nx = x - f / dens if dens > 0.0 else 0.5 * (lo + hi)
        if not lo < nx < hi:
            nx = 0.5 * (lo + hi)
        if abs(nx - x) <= 1e-13 * max(1.0, x):
            return nx
        x = nx
    return x


def lost_threshold_table(p: float, max_dof: int) -> FloatArray:
    """``table[dof] = chi2_quantile(p, dof) / dof`` for dof 1..max_dof (table[0] = inf)."""
    out = np.full(max_dof + 1, np.inf)
    for k in range(1, max_dof + 1):
        out[k] = chi2_quantile(p, k) / k
    return out
