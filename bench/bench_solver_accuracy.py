#!/usr/bin/env python3
"""Accuracy and convergence of the warm-started production solver vs the CRLB, ML and the paper.

Scenario: the paper's arm (Section V) following a smooth random motion sampled at
100 Hz (each angle a sum of three sinusoids, 0.15-0.9 Hz, polar kept in 0.35..π−0.35;
azimuth swings up to ±0.9 rad, polar ±0.45 rad around a random centre: peak angular
speeds of 1-4 rad/s, i.e. ordinary reaching/gesturing speeds of a human arm, with
no pose held still for long),
ranges with N(0, σ²) noise (σ = 0.3162 cm) and one constant random clock offset per
group (N(0, 0.3 m)). For each clock case:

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
estimate the gateway publishes as ``agents[].smoothed``; and the
warm-started iteration counts to a 1e-6 rad step (target median ≤ 3, p99 ≤ 6), with the
paper method's beside them.

Clock cases: synchronous, group and asynchronous on the arm. "partial" (several groups)
needs more agents than the arm's two — on the arm any grouping of two agents is one of
group/asynchronous — so partial is run on ``full_body`` (four limb groups, the head on
the anchors' clock) with fewer frames; its table lists the per-agent mean over all 16
agents and the worst agent.

Usage: ``python bench/bench_solver_accuracy.py [--frames 500] [--full-body-frames 100]
[--seed 1] [--predictor previous]``. Seeded; a few minutes on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.config import PredictorConfig
from gateway.pipeline import SMOOTHING_PREDICTORS
from solver import kinematics
from solver.api import Angles, Measurements, Solver, SolveResult
from solver.body import Body, builtin_body
from solver.crlb import crlb
from solver.ml import MlSolver, ml_cost
from solver.paper import PaperSolver
from solver.predict import make_predictor
from solver.registry import make_solver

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
    filtering = predictor in SMOOTHING_PREDICTORS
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


def progress(label: str, done: int, total: int) -> None:
    now = time.monotonic()
    if done == total or now - _last_progress[0] > 0.5:
        _last_progress[0] = now
        end = "\n" if done == total else ""
        print(f"\r  {label:<40s} {done:5d}/{total}", end=end, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="frames per arm case (100 Hz)")
    ap.add_argument("--full-body-frames", type=int, default=100,
                    help="frames of the full-body partial case (0 to skip)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--predictor", default=PredictorConfig.name,
                    choices=("previous", "constant_velocity", "alpha_beta", "kalman"))
    args = ap.parse_args(argv)

    arm = builtin_body("paper_arm")
    cases: list[tuple[str, Body, int]] = [
        (c, arm.with_clock_case(c), args.frames) for c in ("synchronous", "group", "asynchronous")
    ]
    if args.full_body_frames > 0:
        cases.append(("partial (full_body)", builtin_body("full_body"), args.full_body_frames))

    acc_rows, conv_rows = [], []
    smooth_rows: list[tuple[str, str, float, float]] = []
    ambiguous: list[tuple[str, int, int]] = []
    winners: list[tuple[str, np.ndarray, int, int, int, float, float]] = []
    tails: list[tuple[str, list[tuple[str, int, float, float]]]] = []
    starts: list[tuple[str, np.ndarray, np.ndarray]] = []
    t_start = time.perf_counter()
    for ci, (case, body, n) in enumerate(cases):
        rng = np.random.default_rng([args.seed, ci])
        poses = smooth_motion(body, n, rng)
        frames = frames_for(body, poses, rng)
        print(f"{case}: {n} frames, {body.n_agents} agents", file=sys.stderr)
        prod = make_solver("production", body)
        prod.solve(frames[0])  # compile / load the kernels outside the figures
        r_prod = run_tracked(prod, body, poses, frames, args.predictor, "production (warm)")
        r_paper = run_tracked(PaperSolver(body, max_iterations=100, step_tol_rad=1e-6), body,
                              poses, frames, args.predictor, "paper (warm, cap 100)")
        ml_truth = run_ml(MlSolver(body, global_search=False), body, poses, frames, poses,
                          "ml (refined from truth)")
        ml_glob = run_ml(MlSolver(body, seed=args.seed), body, poses, frames, None,
                         "ml (global search)")
        ml_prod = run_ml(MlSolver(body, global_search=False), body, poses, frames,
                         r_prod.estimates, "ml (refined from production)")
        sq_ml, best = lowest_cost([ml_truth, ml_glob, ml_prod])
        sq_mlt, sq_mlg = ml_truth.sq_err, ml_glob.sq_err
        # production's own cost against the ML minimum: > 0 means it is not at the minimum
        w = 1.0 / body.sigma_matrix**2
        c_prod = np.array([ml_cost(body, m.ranges_m, w, e.azimuth, e.polar)
                           for m, e in zip(frames, r_prod.estimates, strict=True)])
        c_ml = np.stack([ml_truth.cost, ml_glob.cost, ml_prod.cost]).min(axis=0)
        # > 0: production stopped short of the minimum of its own basin
        short = int(np.sum(c_prod > ml_prod.cost + 1e-6))
        winners.append((case, np.bincount(best, minlength=3), int(np.sum(c_prod > c_ml + 1e-6)),
                        short, n, float(np.median(angular_speed(poses))),
                        float(np.percentile(angular_speed(poses), 99))))
        # where the excess over the bound comes from: frames with a production error > 5 cm
        big = r_prod.sq_err > 0.05**2
        tails.append((case, [(names_j, int(big[:, j].sum()),
                              float(r_prod.sq_err[big[:, j], j].sum() / r_prod.sq_err[:, j].sum()),
                              float(sq_ml[big[:, j], j].sum() / sq_ml[:, j].sum()))
                             for j, names_j in enumerate(body.agent_names)
                             if body.n_agents <= 2]))
        far = int(np.sum(np.any(sq_mlg > 0.1**2, axis=1)))
        ambiguous.append((case, far, n))
        bound = np.array([crlb(body, p).rmse_bound_m ** 2 for p in poses])

        names = list(body.agent_names)
        sel: list[tuple[str, np.ndarray]]
        if body.n_agents <= 2:
            sel = [(nm, np.array([j])) for j, nm in enumerate(names)]
        else:
            sel = [("mean of all agents", np.arange(body.n_agents))]
        for label, idx in sel:
            b = bound[:, idx].mean()
            p, m = r_prod.sq_err[:, idx].mean(), sq_ml[:, idx].mean()
            q = r_paper.sq_err[:, idx].mean()
            g = sq_mlg[:, idx].mean()
            t = sq_mlt[:, idx].mean()
            acc_rows.append((case, label, b, p, m, t, g, q, p / b, p / m))
            if r_prod.smoothed_sq_err is not None:
                smooth_rows.append((case, label, b, r_prod.smoothed_sq_err[:, idx].mean()))
        if body.n_agents > 2:
            ratio = r_prod.sq_err.mean(axis=0) / bound.mean(axis=0)
            j = int(np.argmax(ratio))
            acc_rows.append((case, f"worst: {names[j]}", bound[:, j].mean(),
                             r_prod.sq_err[:, j].mean(), sq_ml[:, j].mean(),
                             sq_mlt[:, j].mean(), sq_mlg[:, j].mean(),
                             r_paper.sq_err[:, j].mean(), ratio[j],
                             r_prod.sq_err[:, j].mean() / sq_ml[:, j].mean()))
        warm = slice(1, None)  # the first frame is a cold start
        starts.append((case, r_prod.start_rad, r_prod.iterations[warm]))
        conv_rows.append((case, r_prod.iterations[warm], r_prod.converged[warm],
                          r_paper.iterations[warm], r_paper.converged[warm],
                          r_prod.statuses, r_paper.statuses))

    print()
    print(f"Accuracy: mean squared position error, cm² (predictor {args.predictor!r}, "
          f"seed {args.seed}); baselines CRLB and ML measured in this run")
    hdr = (f"{'case':<22s} {'agent':<20s} {'CRLB':>8s} {'prod':>8s} {'ml':>8s} {'ml@truth':>9s}"
           f" {'ml glob':>9s}"
           f" {'paper':>9s} {'prod/CRLB':>10s} {'prod/ml':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for case, label, b, p, m, t, g, q, rb, rm in acc_rows:
        print(f"{case:<22s} {label:<20s} {b * 1e4:8.3f} {p * 1e4:8.3f} {m * 1e4:8.3f} "
              f"{t * 1e4:9.3f} {g * 1e4:9.3f} {q * 1e4:9.3f} {rb:10.3f} {rm:8.3f}")
    print("targets: prod/CRLB <= 1.10, prod/ml <= 1.02")
    for case, label, b, s_err in smooth_rows:
        print(f"  smoothed ({args.predictor}'s estimate, published as agents[].smoothed) "
              f"{case} {label}: {s_err * 1e4:.3f} cm², {s_err / b:.3f} × CRLB")
    print("ml = per frame the lowest-cost of: ML refined from truth / ML global search / "
          "ML refined from production")
    for case, cnt, worse, short, n, vmed, v99 in winners:
        print(f"  {case}: lowest from truth/global/production {cnt[0]}/{cnt[1]}/{cnt[2]}; "
              f"production cost above the ML minimum (> 1e-6) in {worse}/{n} frames, above "
              f"the minimum of its own basin in {short}/{n}; "
              f"limb angular speed median {vmed:.2f} rad/s, p99 {v99:.2f} rad/s")
    for case, rows in tails:
        for nm, nbig, share, share_ml in rows:
            print(f"  {case} {nm}: production error > 5 cm in {nbig} frames, holding "
                  f"{100 * share:.0f} % of its squared error (the same frames: {100 * share_ml:.0f}"
                  " % of ml's)")
    for case, far, n in ambiguous:
        print(f"  global ML > 10 cm from the truth (another basin) in {far}/{n} frames: {case}")
    print()
    print("Convergence, warm-started frames (iterations to a 1e-6 rad step)")
    hdr = (f"{'case':<22s} {'prod med':>8s} {'p99':>5s} {'max':>5s} {'conv%':>6s}   "
           f"{'paper med':>9s} {'p99':>5s} {'max':>5s} {'conv%':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for case, pi, pc, qi, qc, _ps, _qs in conv_rows:
        print(f"{case:<22s} {np.median(pi):8.1f} {np.percentile(pi, 99):5.1f} {pi.max():5d} "
              f"{100 * pc.mean():6.1f}   {np.median(qi):9.1f} {np.percentile(qi, 99):5.1f} "
              f"{qi.max():5d} {100 * qc.mean():6.1f}")
    print("targets: production median <= 3, p99 <= 6")
    for case, d, its in starts:
        print(f"  {case}: warm start {np.median(d):.3f} rad (median; p90 "
              f"{np.percentile(d, 90):.3f}) from the estimate (largest limb); frames within "
              f"3 iterations {100 * np.mean(its <= 3):.0f} %, "
              f"within 4 {100 * np.mean(its <= 4):.0f} %")
    for case, *_, ps, qs in conv_rows:
        print(f"  statuses {case}: production {ps}; paper {qs}")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
