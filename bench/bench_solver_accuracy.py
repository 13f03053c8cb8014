#!/usr/bin/env python3
"""Accuracy and convergence of the warm-started production solver vs the CRLB, ML and the paper.

Scenario: the paper's arm (Section V) following smooth random motions sampled at
100 Hz (each angle a sum of three sinusoids, 0.15-0.9 Hz, polar kept in 0.35..π−0.35;
azimuth swings up to ±0.9 rad, polar ±0.45 rad around a random centre: peak angular
speeds of 1-4 rad/s, i.e. ordinary reaching/gesturing speeds of a human arm, with
no pose held still for long). One 5 s motion is a small, correlated sample: the
efficiency of the same estimator ranges over ±10 % from motion to motion, and a motion
may pass poses where the bound is huge. So each case runs ``--motions`` independent
motions (seeds ``seed`` .. ``seed + motions − 1``; motion 0 is the single motion of the
earlier versions) and the tables pool their frames, with the per-motion ratios listed;
frames whose CRLB RMSE bound exceeds ILL_POSED_BOUND_M (10 cm, a third of the limb)
are ill-posed there, counted, and left out of the efficiency columns (the ratio over
all frames is printed beside). The ranges carry N(0, σ²) noise (σ = 0.3162 cm)
and one constant random clock offset per group (N(0, 0.3 m)). For each clock case:

* ``production`` (solver.registry.make_solver("production")), warm-started from the
  predictor — by default the gateway's default (``gateway.config.PredictorConfig``,
  ``previous``: the last estimate, the paper's Fig. 4c) — first frame cold;
* ``paper`` (solver.paper.PaperSolver, max 100 iterations, step 1e-6 rad), warm-started
  the same way from its own estimates;
* ``ml``: the ML estimate, i.e. the global minimiser of the cost (eq. 5 with the
  offsets eliminated) found as well as we can: per frame, the lowest-cost of three
  candidates, each a solver.ml.MlSolver estimate — refined from the true pose
  (``global_search=False``), its global search (cold), and refined from the production
  solver's estimate (``global_search=False``). The efficiency baseline the production
  solver is compared with (target ≤ 2 % above). The table also lists the candidates'
  own MSEs ("ml@truth", "ml glob") and how often each candidate was the lowest;
* ``ml glob``: MlSolver with its global search every frame (cold). In the
  asynchronous case the wrist is ambiguous at some poses (a mirror solution fits the
  noisy ranges better than the truth), so the single-frame global ML is sometimes in
  the wrong basin where a tracker is not; the count of such frames is printed;
* the CRLB (solver.crlb) at the true pose of each frame.

Printed per case and agent: mean squared position error (cm²) of each solver, the mean
CRLB trace, production/CRLB (target ≤ 1.10) and production/ML (target ≤ 1.02) — with a
filtering predictor (``--predictor alpha_beta`` or ``kalman``) also that of the filter's
estimate (``Predictor.smoothed()``); and the
warm-started iteration counts to a 1e-6 rad step (target median ≤ 3, p99 ≤ 6), with the
paper method's beside them.

Clock cases: synchronous, group and asynchronous on the arm. "partial" (several groups)
needs more agents than the arm's two — on the arm any grouping of two agents is one of
group/asynchronous — so partial is run on ``full_body`` (four limb groups, the head on
the anchors' clock) with fewer frames; its table lists the per-agent mean over all 16
agents and the worst agent.

Usage: ``python bench/bench_solver_accuracy.py [--frames 500] [--full-body-frames 100]
[--motions 5] [--seed 1] [--predictor previous] [--workers 2]``. Seeded; the (case,
motion) runs go to ``--workers`` processes (the figures are counts and errors, not times,
so running them in parallel changes nothing); about 6 minutes on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.config import PredictorConfig
from solver import kinematics
from solver.api import Angles, Measurements, Solver, SolveResult
from solver.body import Body, builtin_body
from solver.crlb import crlb
from solver.ml import MlSolver, ml_cost
from solver.paper import PaperSolver
from solver.predict import make_predictor
from solver.registry import make_solver

#: Predictors that filter: their ``smoothed()`` is an estimate of its own.
FILTERING_PREDICTORS = frozenset({"alpha_beta", "kalman"})

RATE_HZ = 100.0


def smooth_motion(body: Body, n_frames: int, rng: np.random.Generator) -> list[Angles]:
    """A smooth random motion: each angle a sum of three sinusoids (0.15-0.9 Hz)."""
    t = np.arange(n_frames) / RATE_HZ
    n = body.n_agents
    out_az = np.zeros((n_frames, n))
    out_po = np.zeros((n_frames, n))
    for j in range(n):
        for series, centre, amp in ((out_az, rng.uniform(-np.pi, np.pi), 0.9),
                                    (out_po, rng.uniform(1.0, 2.1), 0.45)):
            f = rng.uniform(0.15, 0.9, 3)
            ph = rng.uniform(0, 2 * np.pi, 3)
            a = rng.uniform(0.3, 1.0, 3)
            a *= amp / a.sum()
            series[:, j] = centre + np.sum(a * np.sin(2 * np.pi * f * t[:, None] + ph), axis=1)
    out_po = np.clip(out_po, 0.35, np.pi - 0.35)
    return [Angles(np.angle(np.exp(1j * out_az[k])), out_po[k]) for k in range(n_frames)]


def frames_for(body: Body, poses: list[Angles], rng: np.random.Generator) -> list[Measurements]:
    """Noisy pseudo-ranges with one constant offset per clock group."""
    offs = rng.normal(0.0, 0.3, body.n_groups)
    per_agent = np.where(body.group_index >= 0, np.append(offs, 0.0)[body.group_index], 0.0)
    out = []
    for p in poses:
        d = kinematics.distances(body, kinematics.positions(body, p.azimuth, p.polar))
        d = d + per_agent[:, None] + rng.normal(0.0, 1.0, d.shape) * body.sigma_matrix
        out.append(Measurements(ranges_m=d))
    return out


@dataclass
class Run:
    sq_err: np.ndarray  # (n_frames, n_agents) m²
    iterations: np.ndarray  # (n_frames,)
    converged: np.ndarray  # (n_frames,)
    statuses: dict[str, int]
    estimates: list[Angles]
    start_rad: np.ndarray  # (warm frames,) start-to-estimate rotation, largest limb
    smoothed_sq_err: np.ndarray | None  # (n_frames, n_agents) m², of a filter's estimate


def run_tracked(solver: Solver, body: Body, poses: list[Angles], frames: list[Measurements],
                predictor: str, label: str) -> Run:
    """Solve every frame, warm-started from the predictor (cold on the first frame)."""
    pred = make_predictor(predictor, body)
    filtering = predictor in FILTERING_PREDICTORS
    sq, its, conv, sm = [], [], [], []
    dist: list[float] = []
    est: list[Angles] = []
    statuses: dict[str, int] = {}
    for k, (p, m) in enumerate(zip(poses, frames, strict=True)):
        t = k / RATE_HZ
        start = pred.predict(t)
        res: SolveResult = solver.solve(m, start)
        pred.update(t, res)
        if start is not None:  # largest limb rotation from the warm start to the estimate
            u0, u1 = unit(start), unit(res.angles)
            dist.append(float(np.max(np.arccos(np.clip(np.sum(u0 * u1, axis=-1), -1, 1)))))
        truth = kinematics.positions(body, p.azimuth, p.polar)
        sq.append(np.sum((res.positions_m - truth) ** 2, axis=1))
        est_s = pred.smoothed() if filtering else None
        if est_s is not None:
            pos_s = kinematics.positions(body, est_s.azimuth, est_s.polar)
            sm.append(np.sum((pos_s - truth) ** 2, axis=1))
        its.append(res.iterations)
        conv.append(res.converged)
        est.append(res.angles)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        progress(label, k + 1, len(frames))
    return Run(np.array(sq), np.array(its), np.array(conv), statuses, est, np.array(dist),
               np.array(sm) if filtering and len(sm) == len(sq) else None)


@dataclass
class MlRun:
    sq_err: np.ndarray  # (n_frames, n_agents) m²
    cost: np.ndarray  # (n_frames,) χ² (ml_cost)


def run_ml(solver: MlSolver, body: Body, poses: list[Angles], frames: list[Measurements],
           starts: list[Angles] | None, label: str) -> MlRun:
    """MlSolver on every frame, refined from ``starts`` (None: cold, global search)."""
    w = 1.0 / body.sigma_matrix**2  # every range present in this scenario
    sq, cost = [], []
    for k, (p, m) in enumerate(zip(poses, frames, strict=True)):
        res = solver.solve(m, None if starts is None else starts[k])
        truth = kinematics.positions(body, p.azimuth, p.polar)
        sq.append(np.sum((res.positions_m - truth) ** 2, axis=1))
        cost.append(ml_cost(body, m.ranges_m, w, res.angles.azimuth, res.angles.polar))
        progress(label, k + 1, len(frames))
    return MlRun(np.array(sq), np.array(cost))


def lowest_cost(runs: list[MlRun]) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the candidate of lowest cost: (squared errors, index of the winner)."""
    costs = np.stack([r.cost for r in runs])
    best = np.argmin(costs, axis=0)
    sq = np.stack([r.sq_err for r in runs])[best, np.arange(best.size)]
    return sq, best


def unit(a: Angles) -> np.ndarray:
    """Limb unit vectors (..., n_agents, 3) of ``a``."""
    az, po = np.asarray(a.azimuth), np.asarray(a.polar)
    return np.stack([np.sin(po) * np.cos(az), np.sin(po) * np.sin(az), np.cos(po)], axis=-1)


def angular_speed(poses: list[Angles]) -> np.ndarray:
    """Per frame and agent, the limb direction's angular speed (rad/s)."""
    u = unit(Angles(np.array([p.azimuth for p in poses]), np.array([p.polar for p in poses])))
    cosang = np.clip(np.sum(u[1:] * u[:-1], axis=-1), -1.0, 1.0)
    return np.arccos(cosang) * RATE_HZ


_last_progress = [0.0]
_show_progress = [True]  # off in worker processes: their lines would interleave


def progress(label: str, done: int, total: int) -> None:
    now = time.monotonic()
    if _show_progress[0] and (done == total or now - _last_progress[0] > 0.5):
        _last_progress[0] = now
        end = "\n" if done == total else ""
        print(f"\r  {label:<40s} {done:5d}/{total}", end=end, file=sys.stderr, flush=True)


#: A frame whose CRLB RMSE bound for an agent exceeds this (m) is ill-posed for that agent:
#: the linearised bound no longer describes any estimator there (errors are confined to
#: the limb's sphere, and the ML estimate is biased), so it is left out of the efficiency
#: ratio and counted instead. A third of the paper's 30 cm limb; the arm's median bounds
#: are 0.7-3 cm.
ILL_POSED_BOUND_M = 0.10

ARM_CASES = ("synchronous", "group", "asynchronous")
FULL_BODY_CASE = "partial (full_body)"


@dataclass
class CaseRun:
    """Everything one (clock case, motion) run measured, per frame; picklable."""

    case: str
    motion: int
    agent_names: tuple[str, ...]
    bound: np.ndarray  # (n, agents) CRLB trace, m²
    prod: Run
    paper: Run
    sq_ml: np.ndarray  # (n, agents) lowest-cost ML candidate
    sq_mlt: np.ndarray
    sq_mlg: np.ndarray
    winners: np.ndarray  # (3,) lowest candidate counts truth / global / production
    worse: int  # frames where production's cost is above the ML minimum
    short: int  # frames where it is above the minimum of its own basin
    speed: np.ndarray  # (n - 1, agents) limb angular speed, rad/s


def case_body(case: str) -> Body:
    """The body of a bench case."""
    if case == FULL_BODY_CASE:
        return builtin_body("full_body")
    return builtin_body("paper_arm").with_clock_case(case)


def run_case(case: str, ci: int, motion: int, seed: int, n: int, predictor: str,
             show: bool) -> CaseRun:
    """One clock case on one motion (``seed + motion``): all solvers, per-frame results."""
    _show_progress[0] = show
    body = case_body(case)
    rng = np.random.default_rng([seed + motion, ci])
    poses = smooth_motion(body, n, rng)
    frames = frames_for(body, poses, rng)
    prod = make_solver("production", body)
    prod.solve(frames[0])  # compile / load the kernels outside the figures
    r_prod = run_tracked(prod, body, poses, frames, predictor, "production (warm)")
    r_paper = run_tracked(PaperSolver(body, max_iterations=100, step_tol_rad=1e-6), body,
                          poses, frames, predictor, "paper (warm, cap 100)")
    ml_truth = run_ml(MlSolver(body, global_search=False), body, poses, frames, poses,
                      "ml (refined from truth)")
    ml_glob = run_ml(MlSolver(body, seed=seed + motion), body, poses, frames, None,
                     "ml (global search)")
    ml_prod = run_ml(MlSolver(body, global_search=False), body, poses, frames,
                     r_prod.estimates, "ml (refined from production)")
    sq_ml, best = lowest_cost([ml_truth, ml_glob, ml_prod])
    # production's own cost against the ML minimum: > 0 means it is not at the minimum
    w = 1.0 / body.sigma_matrix**2
    c_prod = np.array([ml_cost(body, m.ranges_m, w, e.azimuth, e.polar)
                       for m, e in zip(frames, r_prod.estimates, strict=True)])
    c_ml = np.stack([ml_truth.cost, ml_glob.cost, ml_prod.cost]).min(axis=0)
    return CaseRun(
        case=case, motion=motion, agent_names=tuple(body.agent_names),
        bound=np.array([crlb(body, p).rmse_bound_m ** 2 for p in poses]),
        prod=r_prod, paper=r_paper, sq_ml=sq_ml, sq_mlt=ml_truth.sq_err,
        sq_mlg=ml_glob.sq_err, winners=np.bincount(best, minlength=3),
        worse=int(np.sum(c_prod > c_ml + 1e-6)),
        # > 0: production stopped short of the minimum of its own basin
        short=int(np.sum(c_prod > ml_prod.cost + 1e-6)),
        speed=angular_speed(poses))


def _pool(runs: list[CaseRun], get: Any) -> np.ndarray:
    return np.concatenate([get(r) for r in runs])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="frames per arm case and motion")
    ap.add_argument("--full-body-frames", type=int, default=100,
                    help="frames of the full-body partial case per motion (0 to skip)")
    ap.add_argument("--motions", type=int, default=5,
                    help="independent motions per case (seeds seed .. seed + motions - 1)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--predictor", default=PredictorConfig.name,
                    choices=("previous", "constant_velocity", "alpha_beta", "kalman"))
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                    help="processes running (case, motion) pairs in parallel")
    args = ap.parse_args(argv)

    cases: list[tuple[str, int, int]] = [(c, ci, args.frames) for ci, c in enumerate(ARM_CASES)]
    if args.full_body_frames > 0:
        cases.append((FULL_BODY_CASE, len(cases), args.full_body_frames))
    tasks = [(case, ci, k, args.seed, n, args.predictor)
             for k in range(args.motions) for case, ci, n in cases]
    t_start = time.perf_counter()
    results: list[CaseRun] = []
    print(f"{len(tasks)} runs ({len(cases)} cases × {args.motions} motions) on "
          f"{args.workers} worker(s)", file=sys.stderr)
    if args.workers <= 1:
        for t in tasks:
            results.append(run_case(*t, show=True))
            print(f"  [{len(results)}/{len(tasks)}] {t[0]}, motion {t[2]} done "
                  f"({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(args.workers, mp_context=ctx) as ex:
            futs = {ex.submit(run_case, *t, show=False): t for t in tasks}
            for fut in as_completed(futs):
                results.append(fut.result())
                t = futs[fut]
                print(f"  [{len(results)}/{len(tasks)}] {t[0]}, motion {t[2]} done "
                      f"({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
    by_case = {case: sorted((r for r in results if r.case == case), key=lambda r: r.motion)
               for case, _, _ in cases}
    report(by_case, args)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


@dataclass(frozen=True)
class Efficiency:
    """Mean squared errors (m²) of one agent selection pooled over runs, on the
    well-posed frames; ``all_ratio`` is production / CRLB over every frame."""

    bound: float
    prod: float
    ml: float
    ml_truth: float
    ml_glob: float
    paper: float
    ill_posed: int
    all_ratio: float


def efficiency(runs: list[CaseRun], idx: np.ndarray) -> Efficiency:
    """Pool agents ``idx`` of ``runs``; a frame is ill-posed if any of them is."""
    bound = _pool(runs, lambda r: r.bound[:, idx])
    ok = np.all(bound <= ILL_POSED_BOUND_M**2, axis=1)
    prod = _pool(runs, lambda r: r.prod.sq_err[:, idx])

    def mean(get: Any) -> float:
        return float(_pool(runs, get)[ok].mean())

    return Efficiency(
        bound=float(bound[ok].mean()), prod=float(prod[ok].mean()),
        ml=mean(lambda r: r.sq_ml[:, idx]), ml_truth=mean(lambda r: r.sq_mlt[:, idx]),
        ml_glob=mean(lambda r: r.sq_mlg[:, idx]), paper=mean(lambda r: r.paper.sq_err[:, idx]),
        ill_posed=int((~ok).sum()), all_ratio=float(prod.mean() / bound.mean()))


def report(by_case: dict[str, list[CaseRun]], args: argparse.Namespace) -> None:
    """Print the pooled tables, per-motion ratios and the diagnostics."""
    print()
    print(f"Accuracy: mean squared position error, cm², pooled over {args.motions} motions "
          f"(seeds {args.seed}..{args.seed + args.motions - 1}; predictor {args.predictor!r}); "
          "baselines CRLB and ML measured in this run; frames whose bound exceeds "
          f"{ILL_POSED_BOUND_M * 100:.0f} cm are counted as ill-posed and left out of the "
          "columns (their ratio follows under 'all frames')")
    hdr = (f"{'case':<22s} {'agent':<20s} {'CRLB':>8s} {'prod':>8s} {'ml':>8s} {'ml@truth':>9s}"
           f" {'ml glob':>9s} {'paper':>9s} {'prod/CRLB':>10s} {'prod/ml':>8s} {'ill':>5s}"
           f" {'all: prod/CRLB':>15s}")
    print(hdr)
    print("-" * len(hdr))
    per_motion: list[tuple[str, str, list[float]]] = []
    smooth_rows: list[tuple[str, str, float]] = []
    for case, runs in by_case.items():
        names = list(runs[0].agent_names)
        n_ag = len(names)
        sel = ([(nm, np.array([j])) for j, nm in enumerate(names)] if n_ag <= 2
               else [("mean of all agents", np.arange(n_ag))])
        if n_ag > 2:  # the worst agent by the same (well-posed) ratio as the table's
            each_agent = [efficiency(runs, np.array([j])) for j in range(n_ag)]
            j = int(np.argmax([e.prod / e.bound for e in each_agent]))
            sel.append((f"worst: {names[j]}", np.array([j])))
        for label, idx in sel:
            e = efficiency(runs, idx)
            print(f"{case:<22s} {label:<20s} {e.bound * 1e4:8.3f} {e.prod * 1e4:8.3f} "
                  f"{e.ml * 1e4:8.3f} {e.ml_truth * 1e4:9.3f} {e.ml_glob * 1e4:9.3f} "
                  f"{e.paper * 1e4:9.3f} {e.prod / e.bound:10.3f} {e.prod / e.ml:8.3f} "
                  f"{e.ill_posed:5d} {e.all_ratio:15.3f}")
            each = [efficiency([r], idx) for r in runs]
            per_motion.append((case, label, [x.prod / x.bound for x in each]))
            sm = [r.prod.smoothed_sq_err for r in runs]
            if all(x is not None for x in sm):
                sm_all = np.concatenate([x[:, idx] for x in sm if x is not None])
                bound_all = _pool(runs, lambda r, idx=idx: r.bound[:, idx])
                smooth_rows.append((case, label, float(sm_all.mean() / bound_all.mean())))
    print("targets: prod/CRLB <= 1.10, prod/ml <= 1.02")
    for case, label, ratio_s in smooth_rows:
        print(f"  smoothed ({args.predictor}'s estimate, the filter's own estimate) "
              f"{case} {label}: {ratio_s:.3f} × CRLB (all frames)")
    print("ml = per frame the lowest-cost of: ML refined from truth / ML global search / "
          "ML refined from production")
    print("\nprod/CRLB per motion (well-posed frames; the sampling spread of one 5 s motion)")
    for case, label, rs in per_motion:
        print(f"  {case:<22s} {label:<20s} " + " ".join(f"{x:6.3f}" for x in rs))
    print()
    for case, runs in by_case.items():
        n = sum(len(r.bound) for r in runs)
        cnt = sum(r.winners for r in runs)
        speed = _pool(runs, lambda r: r.speed)
        print(f"  {case}: lowest from truth/global/production {cnt[0]}/{cnt[1]}/{cnt[2]}; "
              f"production cost above the ML minimum (> 1e-6) in "
              f"{sum(r.worse for r in runs)}/{n} frames, above the minimum of its own basin in "
              f"{sum(r.short for r in runs)}/{n}; limb angular speed median "
              f"{np.median(speed):.2f} rad/s, p99 {np.percentile(speed, 99):.2f} rad/s")
        far = int(sum(np.sum(np.any(r.sq_mlg > 0.1**2, axis=1)) for r in runs))
        print(f"    global ML > 10 cm from the truth (another basin) in {far}/{n} frames")
        if len(runs[0].agent_names) <= 2:
            for j, nm in enumerate(runs[0].agent_names):
                sq_p = _pool(runs, lambda r, j=j: r.prod.sq_err[:, j])
                sq_m = _pool(runs, lambda r, j=j: r.sq_ml[:, j])
                big = sq_p > 0.05**2
                print(f"    {nm}: production error > 5 cm in {int(big.sum())} frames, holding "
                      f"{100 * sq_p[big].sum() / sq_p.sum():.0f} % of its squared error (the "
                      f"same frames: {100 * sq_m[big].sum() / sq_m.sum():.0f} % of ml's)")
    print()
    print("Convergence, warm-started frames pooled over the motions (iterations to a 1e-6 "
          "rad step)")
    hdr = (f"{'case':<22s} {'prod med':>8s} {'p99':>5s} {'max':>5s} {'conv%':>6s}   "
           f"{'paper med':>9s} {'p99':>5s} {'max':>5s} {'conv%':>6s}   p99 per motion")
    print(hdr)
    print("-" * len(hdr))
    warm = slice(1, None)  # the first frame of each motion is a cold start
    for case, runs in by_case.items():
        pi = _pool(runs, lambda r: r.prod.iterations[warm])
        pc = _pool(runs, lambda r: r.prod.converged[warm])
        qi = _pool(runs, lambda r: r.paper.iterations[warm])
        qc = _pool(runs, lambda r: r.paper.converged[warm])
        each = " ".join(f"{np.percentile(r.prod.iterations[warm], 99):4.1f}" for r in runs)
        print(f"{case:<22s} {np.median(pi):8.1f} {np.percentile(pi, 99):5.1f} {pi.max():5d} "
              f"{100 * pc.mean():6.1f}   {np.median(qi):9.1f} {np.percentile(qi, 99):5.1f} "
              f"{qi.max():5d} {100 * qc.mean():6.1f}   {each}")
    print("targets: production median <= 3, p99 <= 6")
    for case, runs in by_case.items():
        d = _pool(runs, lambda r: r.prod.start_rad)
        its = _pool(runs, lambda r: r.prod.iterations[warm])
        print(f"  {case}: warm start {np.median(d):.3f} rad (median; p90 "
              f"{np.percentile(d, 90):.3f}) from the estimate (largest limb); frames within "
              f"3 iterations {100 * np.mean(its <= 3):.0f} %, "
              f"within 4 {100 * np.mean(its <= 4):.0f} %")
    for case, runs in by_case.items():
        ps: dict[str, int] = {}
        qs: dict[str, int] = {}
        for r in runs:
            for k, v in r.prod.statuses.items():
                ps[k] = ps.get(k, 0) + v
            for k, v in r.paper.statuses.items():
                qs[k] = qs.get(k, 0) + v
        print(f"  statuses {case}: production {ps}; paper {qs}")


if __name__ == "__main__":
    raise SystemExit(main())
