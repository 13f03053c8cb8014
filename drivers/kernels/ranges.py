"""Timestamps to pseudo-ranges, compiled: ``drivers.ranges.RangeConverter.convert`` and
``GroupClock`` on arrays.

The same method, step for step and in the same floating-point order (see
:mod:`drivers.ranges` for the why of each step): 40-bit wraps, one coarse reference per
clock group from its reference blink, each member referred to that blink's instant at
the group's tracked rate, antenna delays, the implausibility limit, the continuous time
base with reboots and late frames, and the rate trackers with their robust mean (an
exactly rounded sum, as ``math.fsum``). Everything lives in arrays the caller allocated
once (:class:`drivers.compiled.CompiledDriver`); a round writes one row of the outputs.

Tuples the kernels take:

* ``cfg`` = (lut int64[256]: radio id → configured agent or -1, agent_group int64[A]:
  clock group or -1 for synchronised, agent_tx_delay float64[A] ticks, rx_delay
  float64[M] ticks, params float64[9]: see ``P_*``);
* ``clk`` = (rate float64[G], ints int64[G, 3]: observations, rejects, relocks,
  prev_has int64[A], prev_tau int64[A] ticks, prev_ds int64[A, M] ticks, -1 unheard,
  last_ref int64[G, 2]: the previous round's coarse reference and its blink's tau,
  ticks, has_ref int64[G]: 1 where ``last_ref`` holds one);
* ``scr`` = scratch (ds int64[32, M], blinks int64[32, 4], refs int64[G, 3],
  slopes float64[512], devs float64[512], partials float64[513], idevs int64[16]);
* ``out`` = (hub_s float64[R], n_rows int64[R], ids int64[R, K], ranges float64[R, K, M]
  metres, quality uint8[R, K, M], n_unknown int64[R], unknown int64[R, 32],
  rate_ppm float64[R, G], observations int64[R, G], steps float64[R, G]: offset steps,
  metres, NaN where the link is broken or the group has no blink).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.kernels.jit import entry, kernel
from drivers.kernels.layout import (
    LASTRAW,
    R_IMPLAUSIBLE,
    R_MISSING,
    R_REBOOTS,
    R_REJECTS,
    R_RELOCKS,
    R_ROUNDS,
    R_TX_INVALID,
    R_UNKNOWN,
    TOTAL,
)
from drivers.kernels.parse import u40
from drivers.protocol import FLAG_TX_VALID, M_PER_TICK, TICK_S, WRAP40
from drivers.ranges import _FOLLOW_TOL_TICKS

_HALF40 = WRAP40 >> 1
_MASK40 = WRAP40 - 1

# ``params`` slots
P_MAX_TICKS = 0
P_GAIN_MIN = 1
P_MAX_RATE_PPM = 2
P_GATE_PPM = 3
P_RELOCK_AFTER = 4
P_LOCK_OBSERVATIONS = 5
P_OUTLIER_MADS = 6
P_OUTLIER_FLOOR_TICKS = 7
P_MAX_STEP_TICKS = 8  # drivers.ranges.MAX_STEP_GAP_S in ticks
N_PARAMS = 9
# ``blinks`` columns
B_ROW, B_AGENT, B_FIRST_RX, B_TAU = 0, 1, 2, 3
# ``clk`` ints columns
K_OBS, K_REJECTS, K_RELOCKS = 0, 1, 2


@kernel
def wrap40_signed(ticks: int) -> int:
    """``ticks`` modulo 2^40 as a signed value in [-2^39, 2^39)."""
    return ((ticks + _HALF40) & _MASK40) - _HALF40


@kernel
def fsum(values: NDArray[np.float64], n: int, partials: NDArray[np.float64]) -> float:
    """Exactly rounded sum of ``values[:n]``: CPython's ``math.fsum`` (Shewchuk's
    partials, then its round-half-even correction); ``partials`` holds ``n + 1``."""
    m = 0
    for k in range(n):
        x = values[k]
        i = 0
        for j in range(m):
            y = partials[j]
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo != 0.0:
                partials[i] = lo
                i += 1
            x = hi
        m = i
        partials[m] = x
        m += 1
    hi = 0.0
    lo = 0.0
    if m > 0:
        m -= 1
        hi = partials[m]
        while m > 0:
            x = hi
            m -= 1
            y = partials[m]
            hi = x + y
            yr = hi - x
            lo = y - yr
            if lo != 0.0:
                break
        if m > 0 and ((lo < 0.0 and partials[m - 1] < 0.0) or
                      (lo > 0.0 and partials[m - 1] > 0.0)):
            y = lo * 2.0
            x = hi + y
            yr = x - hi
            if y == yr:
                hi = x
    return hi


@kernel
def sort(v: NDArray[Any], n: int) -> None:
    """Sort ``v[:n]`` in place (insertion sort: n is the pairs of one group, tens).

    Why not ``ndarray.sort``: numba compiles its quicksort apart for each dtype, ≈ 4 s
    of CPU each, more than the whole range conversion.
    """
    for k in range(1, n):
        x = v[k]
        j = k - 1
        while j >= 0 and v[j] > x:
            v[j + 1] = v[j]
            j -= 1
        v[j + 1] = x


@kernel
def _median_sorted(v: NDArray[np.float64], n: int) -> float:
    h = n // 2
    return v[h] if n % 2 else 0.5 * (v[h - 1] + v[h])


@kernel
def robust_mean(slopes: NDArray[np.float64], n: int, mads: float, floor: float,
                devs: NDArray[np.float64], partials: NDArray[np.float64]) -> float:
    """Mean of ``slopes[:n]`` within ``max(mads × 1.4826 × MAD, floor)`` of their median
    (sorts ``slopes[:n]`` in place)."""
    s = slopes[:n]
    sort(s, n)
    med = _median_sorted(s, n)
    for k in range(n):
        devs[k] = abs(s[k] - med)
    d = devs[:n]
    sort(d, n)
    mad = _median_sorted(d, n)
    tol = max(mads * 1.4826 * mad, floor)
    lo, hi = med - tol, med + tol
    kept = 0
    for k in range(n):
        if lo <= s[k] <= hi:
            devs[kept] = s[k]
            kept += 1
    return fsum(devs, kept, partials) / kept  # never empty: the median's neighbours


@kernel
def coarse_reference(ds: NDArray[np.int64], m: int, devs: NDArray[np.int64]) -> int:
    """The median rx - tx of a reference blink (ticks, mod 2^40); ``ds[i] < 0``: unheard.

    Taken as signed differences from the first heard value, so that a wrap among the
    anchors' values is harmless.
    """
    piv = -1
    n = 0
    for i in range(m):
        v = ds[i]
        if v >= 0:
            if piv < 0:
                piv = v
            devs[n] = ((v - piv + _HALF40) & _MASK40) - _HALF40
            n += 1
    d = devs[:n]
    sort(d, n)
    return (piv + d[(n - 1) // 2]) & _MASK40


@kernel
def follows(clk: tuple, params: NDArray[np.float64], g: int, a: int, tau: int,
            ds: NDArray[np.int64], m: int) -> int:
    """Whether agent ``a``'s blink continues its previous one at group ``g``'s rate
    (``GroupClock.follows``): 1 yes, 0 no, -1 cannot tell (not locked, no previous
    blink, no common anchor, time not increasing)."""
    rate, ints, prev_has, prev_tau, prev_ds, _last_ref, _has_ref = clk
    if ints[g, K_OBS] < params[P_LOCK_OBSERVATIONS]:
        return -1
    if not prev_has[a]:
        return -1
    dt = tau - prev_tau[a]
    if dt <= 0:
        return -1
    for i in range(m):
        d = ds[i]
        d0 = prev_ds[a, i]
        if d >= 0 and d0 >= 0:
            err = (((d - d0 + _HALF40) & _MASK40) - _HALF40) - rate[g] * dt
            return 1 if abs(err) < _FOLLOW_TOL_TICKS + params[P_GATE_PPM] * 1e-6 * dt else 0
    return -1


@entry
def update(clk: tuple, params: NDArray[np.float64], g: int, scr: tuple, n_blinks: int,
           agent_group: NDArray[np.int64], m: int) -> None:
    """Add one round to group ``g``'s rate tracker (``GroupClock.update``): its blinks
    are the rows of ``scr``'s blinks table whose agent is in ``g``."""
    rate, ints, prev_has, prev_tau, prev_ds, _last_ref, _has_ref = clk
    sds, blinks, _refs, slopes, devs, partials, _idevs = scr
    lim = params[P_MAX_RATE_PPM] * 1e-6
    n = 0
    dt_min = 0
    for b in range(n_blinks):
        a = blinks[b, B_AGENT]
        if agent_group[a] != g or not prev_has[a]:
            continue
        dt = blinks[b, B_TAU] - prev_tau[a]
        if dt <= 0:
            continue
        n0 = n
        row = blinks[b, B_ROW]
        for i in range(m):
            d = sds[row, i]
            d0 = prev_ds[a, i]
            if d >= 0 and d0 >= 0:
                s = (((d - d0 + _HALF40) & _MASK40) - _HALF40) / dt
                if -lim < s < lim:
                    slopes[n] = s
                    n += 1
        if n > n0 and (dt_min == 0 or dt < dt_min):
            dt_min = dt
    # this round's blinks replace the previous round's (agents unheard now are forgotten)
    for a in range(agent_group.shape[0]):
        if agent_group[a] == g:
            prev_has[a] = 0
    for b in range(n_blinks):
        a = blinks[b, B_AGENT]
        if agent_group[a] == g:
            prev_has[a] = 1
            prev_tau[a] = blinks[b, B_TAU]
            row = blinks[b, B_ROW]
            for i in range(m):
                prev_ds[a, i] = sds[row, i]
    if n == 0:
        return
    obs = robust_mean(slopes, n, params[P_OUTLIER_MADS],
                      params[P_OUTLIER_FLOOR_TICKS] / dt_min, devs, partials)
    if ints[g, K_OBS] and ints[g, K_OBS] >= params[P_LOCK_OBSERVATIONS] and \
            abs(obs - rate[g]) > params[P_GATE_PPM] * 1e-6:
        ints[g, K_REJECTS] += 1
        if ints[g, K_REJECTS] < params[P_RELOCK_AFTER]:
            return
        # the clock really changed (or the estimate was wrong): start afresh
        ints[g, K_RELOCKS] += 1
        ints[g, K_OBS] = 0
    ints[g, K_REJECTS] = 0
    ints[g, K_OBS] += 1
    gain = max(1.0 / ints[g, K_OBS], params[P_GAIN_MIN])
    rate[g] += gain * (obs - rate[g])


@kernel
def frame_ticks(ist: NDArray[np.int64], hub_time: int, reboot: bool, late: bool,
                clk: tuple) -> tuple[int, bool]:
    """Continuous ticks of a frame and whether it is a late frame behind the time base
    (``RangeConverter._frame_ticks``; the time base moves unless it is)."""
    last = ist[LASTRAW]
    if late and last >= 0 and not reboot:
        back = wrap40_signed(hub_time - last)
        if back < 0:
            return ist[TOTAL] + back, True
    if last < 0:
        ist[TOTAL] = hub_time
    elif reboot:
        ist[TOTAL] += hub_time
        ist[R_REBOOTS] += 1
        clk[2][:] = 0  # the anchors' clock restarted: forget the pairs, keep the rates,
        clk[6][:] = 0  # and the references the offset steps start from
    else:
        ist[TOTAL] += (hub_time - last) % WRAP40
    ist[LASTRAW] = hub_time
    return ist[TOTAL], False


@kernel
def note_hub_time(ist: NDArray[np.int64], hub_time: int, reboot: bool, late: bool,
                  clk: tuple) -> float:
    """Advance the continuous time base with a frame's hub_time; returns it in seconds
    (``RangeConverter.note_hub_time``)."""
    return frame_ticks(ist, hub_time, reboot, late, clk)[0] * TICK_S


@entry
def convert(p: NDArray[np.uint8], hub_raw: int, reboot: bool, late: bool, r: int,
            ist: NDArray[np.int64], cfg: tuple, clk: tuple, scr: tuple, out: tuple) -> bool:
    """Pseudo-ranges of the round whose payload is ``p`` into row ``r`` of ``out``
    (``RangeConverter.convert``).

    Returns:
        False, with nothing changed, when the round's anchor count differs from the
        configuration's (``RangeConverter.convert`` raises ``RangeError`` there).
    """
    lut, agent_group, agent_txd, rx_delay, params = cfg
    rate, ints, _prev_has, _prev_tau, _prev_ds, last_ref, has_ref = clk
    sds, blinks, refs, _slopes, _devs, _partials, idevs = scr
    (hub_s, n_rows, ids, ranges, quality, n_unknown, unknown, rate_ppm, observations,
     steps) = out
    m = rx_delay.shape[0]
    if np.int64(p[9]) != m:
        return False
    ist[R_ROUNDS] += 1
    hub_total, behind = frame_ticks(ist, hub_raw, reboot, late, clk)
    hub_s[r] = hub_total * TICK_S
    max_ticks = params[P_MAX_TICKS]
    k_agents = np.int64(p[10])
    block = 7 + 6 * m
    refs[:, 0] = 0
    rows = 0
    n_unk = 0
    nb = np.int64(0)  # not a literal 0: update() would compile for both
    missing = 0
    implausible = 0
    for j in range(k_agents):
        off = 11 + j * block
        aid = np.int64(p[off])
        a = lut[aid]
        if a < 0:
            unknown[r, n_unk] = aid
            n_unk += 1
            continue
        row = rows
        rows += 1
        ids[r, row] = aid
        for i in range(m):
            quality[r, row, i] = p[off + 7 + 6 * i + 5]
            ranges[r, row, i] = math.nan
        if not p[off + 1] & FLAG_TX_VALID:
            ist[R_TX_INVALID] += 1
            continue
        tx = u40(p, off + 2)
        g = agent_group[a]
        tx_delay = agent_txd[a]
        if g < 0:
            for i in range(m):
                if p[off + 7 + 6 * i + 5]:
                    rx = u40(p, off + 7 + 6 * i)
                    v = (((rx - tx + _HALF40) & _MASK40) - _HALF40) - rx_delay[i] - tx_delay
                    if -max_ticks < v < max_ticks:
                        ranges[r, row, i] = v
                    else:
                        implausible += 1
                else:
                    missing += 1
            continue
        first_rx = -1
        for i in range(m):
            if p[off + 7 + 6 * i + 5]:
                rx = u40(p, off + 7 + 6 * i)
                sds[row, i] = (rx - tx) & _MASK40
                if first_rx < 0:
                    first_rx = rx
            else:
                sds[row, i] = -1
                missing += 1
        if first_rx < 0:
            continue
        tau = hub_total + (((first_rx - hub_raw + _HALF40) & _MASK40) - _HALF40)
        blinks[nb, B_ROW] = row
        blinks[nb, B_AGENT] = a
        blinks[nb, B_FIRST_RX] = first_rx
        blinks[nb, B_TAU] = tau
        nb += 1
        if not refs[g, 0] and follows(clk, params, g, a, tau, sds[row], m) != 0:
            refs[g, 0] = nb  # the group's reference blink, + 1
    for b in range(nb):
        g = agent_group[blinks[b, B_AGENT]]
        if not refs[g, 0]:  # no member followed its previous blink: take the first
            refs[g, 0] = b + 1
    for g in range(refs.shape[0]):
        if refs[g, 0]:
            b = refs[g, 0] - 1
            refs[g, 1] = coarse_reference(sds[blinks[b, B_ROW]], m, idevs)
            refs[g, 2] = blinks[b, B_FIRST_RX]

    for g in range(rate.shape[0]):
        steps[r, g] = math.nan
    if not behind:  # an older round than the trackers' last leaves their pairs alone
        for g in range(rate.shape[0]):
            if refs[g, 0]:  # the groups with a blink in this round
                rejects, relocks = ints[g, K_REJECTS], ints[g, K_RELOCKS]
                update(clk, params, g, scr, nb, agent_group, m)
                if ints[g, K_REJECTS] > rejects:
                    ist[R_REJECTS] += 1
                if ints[g, K_RELOCKS] > relocks:
                    ist[R_RELOCKS] += 1
                # the offset step from the previous round's reference (RangeConverter)
                tau_ref = blinks[refs[g, 0] - 1, B_TAU]
                dtau = tau_ref - last_ref[g, 1]
                if (has_ref[g] and ints[g, K_RELOCKS] == relocks
                        and ints[g, K_OBS] >= params[P_LOCK_OBSERVATIONS]
                        and 0 < dtau <= params[P_MAX_STEP_TICKS]):
                    dc = ((refs[g, 1] - last_ref[g, 0] + _HALF40) & _MASK40) - _HALF40
                    steps[r, g] = (rate[g] * dtau - dc) * M_PER_TICK
                last_ref[g, 0] = refs[g, 1]
                last_ref[g, 1] = tau_ref
                has_ref[g] = 1

    for b in range(nb):
        a = blinks[b, B_AGENT]
        g = agent_group[a]
        row = blinks[b, B_ROW]
        c_ref = refs[g, 1]
        # refer the blink to the reference blink's instant with the tracked rate
        drift = rate[g] * (((blinks[b, B_FIRST_RX] - refs[g, 2] + _HALF40) & _MASK40) - _HALF40)
        tx_delay = agent_txd[a]
        for i in range(m):
            d = sds[row, i]
            if d >= 0:
                v = (((d - c_ref + _HALF40) & _MASK40) - _HALF40) - drift - rx_delay[i] - tx_delay
                if -max_ticks < v < max_ticks:
                    ranges[r, row, i] = v
                else:
                    implausible += 1
    for row in range(rows):
        for i in range(m):
            ranges[r, row, i] *= M_PER_TICK
    ist[R_MISSING] += missing
    ist[R_IMPLAUSIBLE] += implausible
    ist[R_UNKNOWN] += n_unk
    n_rows[r] = rows
    n_unknown[r] = n_unk
    for g in range(rate.shape[0]):
        rate_ppm[r, g] = -rate[g] * 1e6
        observations[r, g] = ints[g, K_OBS]
    return True
