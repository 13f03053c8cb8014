#!/usr/bin/env python3
"""Production solver speed and cold-start reliability, against named baselines, same run.

Side by side on the same frames and the same starts (paper's arm, asynchronous, poses
uniform in azimuth and in polar angle 0.2..π−0.2, σ from the body, warm starts 0.05 rad
from the truth):

* scipy.optimize.least_squares(method="lm"): offsets as extra parameters, analytic
  Jacobian from solver.kinematics (the same model);
* a plain numpy Gauss-Newton with the offsets eliminated (variable projection);
* the production solver (one compiled call per frame).

Then: full body p99, batch frames/s, cold-start success against a brute-force
multi-start ML for the four clock cases, and daemon start-up (import + first solve) with
a cold and a warm numba cache in a fresh process (NUMBA_CACHE_DIR honoured).

Usage: bench/bench_solver_speed.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from solver_prod_helpers import brute_force_ml, frame, perturb, random_pose, reference_cost  # noqa: E402

from solver.api import Angles, Measurements  # noqa: E402
from solver.batch import solve_batch  # noqa: E402
from solver.body import ANCHOR_CLOCK, Body, builtin_body  # noqa: E402
from solver.kinematics import distances, group_matrix, positions, range_jacobian  # noqa: E402
from solver.production import ProductionSolver, warmup  # noqa: E402


def say(msg: str) -> None:
    print(msg, flush=True)


# --- baselines ---------------------------------------------------------------------------
def scipy_lm(body: Body, ranges: np.ndarray, start: Angles,
             analytic: bool = True) -> tuple[np.ndarray, int]:
    """least_squares(method="lm") over [θ, φ, …, b_1..b_G]; returns (positions, nfev).

    ``analytic``: Jacobian from solver.kinematics; else MINPACK's finite differences (the
    default of least_squares, and how it is usually called)."""
    from scipy.optimize import least_squares

    na, ng = body.n_agents, body.n_groups
    sig = body.sigma_matrix.ravel()
    G = group_matrix(body)
    d_hat = ranges.ravel()

    def split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return x[0:2 * na:2], x[1:2 * na:2], x[2 * na:]

    def fun(x: np.ndarray) -> np.ndarray:
        az, po, b = split(x)
        return (d_hat - distances(body, positions(body, az, po)).ravel() - G @ b) / sig

    def jac(x: np.ndarray) -> np.ndarray:
        az, po, _ = split(x)
        return -np.hstack([range_jacobian(body, az, po), G]) / sig[:, None]

    # offsets start at their eq.-6 optimum for the start angles (fair to the baseline)
    r0 = d_hat - distances(body, positions(body, start.azimuth, start.polar)).ravel()
    b0 = (G.T @ r0) / np.maximum(G.sum(axis=0), 1)
    x0 = np.empty(2 * na + ng)
    x0[0:2 * na:2] = start.azimuth
    x0[1:2 * na:2] = start.polar
    x0[2 * na:] = b0
    res = least_squares(fun, x0, jac=jac if analytic else "2-point", method="lm", xtol=1e-10,
                        ftol=1e-12, gtol=1e-12)
    az, po, _ = split(res.x)
    return positions(body, az, po), int(res.nfev)


def numpy_gn(body: Body, ranges: np.ndarray, start: Angles, max_iter: int = 20,
             tol: float = 1e-6) -> tuple[np.ndarray, int]:
    """Plain numpy Gauss-Newton on (θ, φ), offsets eliminated by variable projection."""
    w = (1.0 / body.sigma_matrix ** 2).ravel()
    G = group_matrix(body)
    W = np.diag(w)
    P = np.eye(len(w)) - (G @ np.linalg.solve(G.T @ W @ G, G.T @ W) if G.shape[1] else 0.0)
    az = start.azimuth.astype(float).copy()
    po = start.polar.astype(float).copy()
    d_hat = ranges.ravel()
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        r = P @ (d_hat - distances(body, positions(body, az, po)).ravel())
        J = P @ range_jacobian(body, az, po)
        step = np.linalg.solve(J.T @ W @ J, J.T @ W @ r)
        az += step[0::2]
        po += step[1::2]
        if np.abs(step).max() < tol:
            break
    return positions(body, az, po), it


# --- measurements ------------------------------------------------------------------------
def make_frames(body: Body, n: int, seed: int, scale: float) -> tuple[list, list, list]:
    rng = np.random.default_rng(seed)
    frames, starts, truths = [], [], []
    for _ in range(n):
        az, po = random_pose(body, rng)
        frames.append(frame(body, az, po, rng)[0])
        starts.append(perturb(az, po, rng, scale))
        truths.append(positions(body, az, po))
    return frames, starts, truths


CPU_US: dict[int, np.ndarray] = {}


def time_solver(s: ProductionSolver, frames: list, starts: list) -> tuple[np.ndarray, list]:
    """Wall-clock µs per solve (returned) and this thread's CPU µs (in CPU_US[id(s)]): on a
    shared machine the wall-clock tail is mostly the scheduler preempting us."""
    ts = np.empty(len(frames))
    cpu = np.empty(len(frames))
    out = []
    for i, (r, st) in enumerate(zip(frames, starts, strict=True)):
        m = Measurements(r)
        c0 = time.thread_time_ns()
        t0 = time.perf_counter()
        res = s.solve(m, st)
        ts[i] = time.perf_counter() - t0
        cpu[i] = time.thread_time_ns() - c0
        out.append(res)
    CPU_US[id(s)] = cpu / 1e3
    return ts * 1e6, out


def cpu_line(s: ProductionSolver) -> str:
    c = CPU_US[id(s)]
    return (f"               CPU time: median {np.median(c):7.1f} µs  p99 "
            f"{np.percentile(c, 99):7.1f} µs  max {c.max():7.1f} µs")


def partial_arm(body: Body) -> Body:
    """The arm's partial-group case: elbow on the anchors' clock, wrist on its own."""
    a0, a1 = body.agents
    return dataclasses.replace(body, agents=(dataclasses.replace(a0, clock_group=ANCHOR_CLOCK),
                                             dataclasses.replace(a1, clock_group="wrist")))


def cold_success(body: Body, n: int, n_starts: int, seed: int) -> tuple[float, float, float]:
    """Fraction of cold starts reaching the brute-force ML cost; median cold time (µs);
    fraction where the production solver found a lower cost than the brute force."""
    rng = np.random.default_rng(seed)
    s = ProductionSolver(body)
    local = ProductionSolver(body, reinitialise=False)
    ok = better = 0
    ts = []
    for _ in range(n):
        az, po = random_pose(body, rng)
        r, _ = frame(body, az, po, rng)
        t0 = time.perf_counter()
        res = s.solve(Measurements(r), None)
        ts.append(time.perf_counter() - t0)
        c = reference_cost(body, r, res.angles.azimuth, res.angles.polar)
        bp, bc = brute_force_ml(local, body, r, n_starts, rng)
        if c <= bc * (1 + 1e-6) + 1e-9 or np.abs(res.positions_m - bp).max() < 1e-4:
            ok += 1
        if c < bc * (1 - 1e-6) - 1e-9:
            better += 1
    return ok / n, float(np.median(ts) * 1e6), better / n


STARTUP = """
import time, sys
t0 = time.perf_counter()
import numpy as np
from solver.body import builtin_body
from solver.production import ProductionSolver
from solver.api import Measurements
from solver.kinematics import distances, positions
body = builtin_body(sys.argv[1])
s = ProductionSolver(body)
r = distances(body, positions(body, np.full(body.n_agents, 0.3), np.full(body.n_agents, 1.2)))
t1 = time.perf_counter()
res = s.solve(Measurements(r), None)
res = s.solve(Measurements(r), res.angles)
t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f}")
"""


def startup(body_name: str, cache_dir: str) -> tuple[float, float]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", STARTUP, body_name], env=env, check=True,
                         capture_output=True, text=True, timeout=900)
    a, b = out.stdout.split()
    return float(a), float(b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    args = ap.parse_args()
    n = 300 if args.quick else 2000
    n_scipy = 60 if args.quick else 300
    n_cold = 60 if args.quick else 300

    arm = builtin_body("paper_arm").with_clock_case("asynchronous")
    full = builtin_body("full_body")
    say(f"warming up (compile or load the numba cache) … {warmup(arm):.1f} s")
    warmup(full)

    say(f"\n== paper arm, asynchronous: {n} frames, warm starts ±0.05 rad from the truth")
    frames, starts, truths = make_frames(arm, n, 1, 0.05)
    prod = ProductionSolver(arm)
    time_solver(prod, frames[:50], starts[:50])
    t_prod, res_prod = time_solver(prod, frames, starts)
    it_prod = np.array([r.iterations for r in res_prod])
    say(f"production   : median {np.median(t_prod):7.1f} µs  p99 {np.percentile(t_prod, 99):7.1f}"
        f" µs  iterations median {np.median(it_prod):.0f} p99 {np.percentile(it_prod, 99):.0f}")
    say(cpu_line(prod))
    # The solver stops when the next step is predicted below 1e-6 rad (see
    # solver.kernels.lm.CONTRACTION_MAX); check that against fully converged solves.
    tight = ProductionSolver(arm, step_tol_rad=1e-12, decrement_tol=1e-16, max_iterations=50)
    lim = float(arm.lengths.min())
    dist = np.array([np.abs(r.positions_m - tight.solve(Measurements(f), st).positions_m).max()
                     for r, f, st in zip(res_prod, frames, starts, strict=True)]) / lim
    say(f"               distance to the fully converged minimum (|Δpos| / limb length): "
        f"median {np.median(dist):.1e} rad, p99 {np.percentile(dist, 99):.1e}, max "
        f"{dist.max():.1e}; within 1e-6 rad in {(dist <= 1e-6).mean() * 100:.1f} % of frames")

    t_np, d_np, it_np = [], [], []
    for i in range(n_scipy):
        t0 = time.perf_counter()
        p, it = numpy_gn(arm, frames[i], starts[i])
        t_np.append(time.perf_counter() - t0)
        d_np.append(np.abs(p - res_prod[i].positions_m).max())
        it_np.append(it)
    t_np_us = np.array(t_np) * 1e6
    say(f"numpy GN     : median {np.median(t_np_us):7.1f} µs  p99 {np.percentile(t_np_us, 99):7.1f}"
        f" µs  iterations median {np.median(it_np):.0f}; |Δpos| vs production median "
        f"{np.median(d_np):.1e} m, p95 {np.percentile(d_np, 95):.1e} m")

    for analytic in (False, True):
        t_sp, d_sp, nfev, t_pair = [], [], [], []
        for i in range(n_scipy):
            # production re-timed on the same frame right before scipy: on a shared machine
            # the load then hits both sides of this interleaved ratio alike
            m_i = Measurements(frames[i])
            t0 = time.perf_counter()
            prod.solve(m_i, starts[i])
            t_pair.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            p, nf = scipy_lm(arm, frames[i], starts[i], analytic=analytic)
            t_sp.append(time.perf_counter() - t0)
            d_sp.append(np.abs(p - res_prod[i].positions_m).max())
            nfev.append(nf)
        t_sp_us = np.array(t_sp) * 1e6
        d_sp_a = np.array(d_sp)
        same = d_sp_a < 1e-4
        name = "scipy lm, analytic J" if analytic else "scipy lm, 2-point J "
        say(f"{name}: median {np.median(t_sp_us):7.1f} µs  p99 "
            f"{np.percentile(t_sp_us, 99):7.1f} µs  nfev median {np.median(nfev):.0f}; same "
            f"solution (|Δpos| < 0.1 mm) in {same.mean() * 100:.1f} % of frames, |Δpos| median "
            f"{np.median(d_sp_a):.1e} m")
        ratio = np.median(t_sp_us[same]) / np.median(t_prod[:n_scipy][same])
        say(f"  ratio {name.strip()} / production (medians, frames with the same solution): "
            f"{ratio:.0f}×")
        t_pair_us = np.array(t_pair) * 1e6
        pair = np.median(t_sp_us[same]) / np.median(t_pair_us[same])
        say(f"  the same, production timed interleaved with scipy (median "
            f"{np.median(t_pair_us):.1f} µs): {pair:.0f}×")
    say(f"  ratio numpy GN / production: {np.median(t_np_us) / np.median(t_prod[:n_scipy]):.0f}×")
    err = np.array([np.linalg.norm(r.positions_m - t, axis=1)
                    for r, t in zip(res_prod, truths, strict=True)])
    say(f"position error vs truth (production): median elbow {np.median(err[:, 0]) * 100:.2f}"
        f" cm, wrist {np.median(err[:, 1]) * 100:.2f} cm")

    say(f"\n== full body (16 agents, 8 anchors, 4 groups): {n} frames, starts ±0.02 rad")
    ff, fs, _ = make_frames(full, n, 2, 0.02)
    pf = ProductionSolver(full)
    time_solver(pf, ff[:20], fs[:20])
    t_full, res_full = time_solver(pf, ff, fs)
    it_full = np.array([r.iterations for r in res_full])
    say(f"production   : median {np.median(t_full):7.1f} µs  p99 {np.percentile(t_full, 99):7.1f}"
        f" µs  max {t_full.max():7.1f} µs  iterations median {np.median(it_full):.0f} "
        f"p99 {np.percentile(it_full, 99):.0f}; statuses "
        f"{dict(Counter(r.status for r in res_full))}")
    say(cpu_line(pf))

    say("\n== batch (compiled loop over frames), paper arm, warm starts")
    nb = 20000 if not args.quick else 5000
    bf, bs, _ = make_frames(arm, nb, 3, 0.05)
    R = np.stack(bf)
    init = Angles(np.stack([s.azimuth for s in bs]), np.stack([s.polar for s in bs]))
    for threads in (1, 2):
        solve_batch(arm, R[:10], Angles(init.azimuth[:10], init.polar[:10]), threads=threads)
        best = 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            solve_batch(arm, R, init, threads=threads)
            best = max(best, nb / (time.perf_counter() - t0))
        say(f"threads={threads}: {best:,.0f} frames/s")
    # tracking: a smooth 100 Hz trajectory, each frame started from the previous estimate
    rng = np.random.default_rng(6)
    t = np.arange(nb) * 0.01
    az = np.stack([0.5 + 0.8 * np.sin(0.9 * t), -1.0 + 1.5 * np.sin(1.7 * t)], axis=1)
    po = np.stack([1.3 + 0.4 * np.cos(1.1 * t), 1.6 + 0.7 * np.cos(2.3 * t)], axis=1)
    RT = np.stack([frame(arm, az[i], po[i], rng)[0] for i in range(nb)])
    solve_batch(arm, RT[:10], None, tracking=True)
    t0 = time.perf_counter()
    bt = solve_batch(arm, RT, None, tracking=True)
    rate = nb / (time.perf_counter() - t0)
    say(f"tracking a smooth trajectory (100 Hz, previous estimate as start): {rate:,.0f} "
        f"frames/s, iterations median {np.median(bt.iterations[1:]):.0f}")
    say(f"\n== cold start vs brute-force ML (LM from 60 random starts), {n_cold} frames each")
    for label, body in (("synchronous", arm.with_clock_case("synchronous")),
                        ("group", arm.with_clock_case("group")),
                        ("partial (elbow sync, wrist own clock)", partial_arm(arm)),
                        ("asynchronous", arm)):
        ok, tmed, better = cold_success(body, n_cold, 60, 4)
        say(f"paper arm {label:40s}: success {ok * 100:5.1f} %  (found a lower cost than the"
            f" brute force in {better * 100:.1f} %)  cold solve median {tmed:.0f} µs")
    nfb = max(30, n_cold // 5)
    ok, tmed, better = cold_success(full, nfb, 30, 5)
    say(f"full body partial (as defined), {nfb} frames, 30 starts   : success {ok * 100:5.1f} %"
        f"  cold solve median {tmed:.0f} µs")

    say("\n== start-up in a fresh process: import + solver + first two solves")
    with tempfile.TemporaryDirectory() as cache:
        t_imp, t_first = startup("full_body", cache)
        n_files = sum(1 for _ in Path(cache).rglob("*.nbi"))
        say(f"empty NUMBA_CACHE_DIR: import {t_imp:.2f} s, first solves {t_first:.2f} s "
            f"(compiles; {n_files} cache index files written there)")
        t_imp, t_first = startup("full_body", cache)
        say(f"warm NUMBA_CACHE_DIR : import {t_imp:.2f} s, first solves {t_first:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
