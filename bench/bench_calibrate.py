#!/usr/bin/env python3
"""Self-calibration (issue 12): ``uwb-gateway calibrate``'s work against the true body.

Per clock case and seed, the simulated hub (``sim_device``, the bytes a hub sends) makes
two sessions of one simulated wearer (``sim_device.wearer``: limbs ±2 cm, anchors moved
up to 1 cm, receive delays ±25 ticks; with asynchronous clocks transmit delays ±25 ticks
as well, which the agents' offsets absorb), 60 s at 100 Hz each: the first with the arm
moving as the procedure of ``docs/calibration.md`` asks (``--motion calibration``:
raised sideways and forwards above the shoulder, reaching across and out, loops, the
elbow bent and stretched; ``--motion random`` for the simulator's random motion), the
second in ``random`` motion. The first is calibrated
(:func:`gateway.calibration.run_calibration`, exactly what the command runs) from the
nominal ``paper_arm``; the second is tracked through the gateway's replay with the
nominal, the true and the calibrated body.

Printed and checked:

* limb lengths, anchor–anchor and anchor–joint distances (invariant under the rotation
  gauge), receive delays (synchronous: absolute; asynchronous: relative to their mean,
  since the offsets absorb the common part): the calibrated value's error;
* tracking RMSE of elbow and wrist on the second session with each body. The calibrated
  body's frame is the nominal anchors' least-squares alignment (the gauge), which can
  differ from the simulation's by a rotation of a few mrad that no range sees; the RMSE
  is given raw and after the rotation about the shoulder that aligns the calibrated
  anchors with the true ones (``aligned``), which the target uses;
* σ honesty (asynchronous): the share of the gauge-invariant quantities above (lengths,
  distances, relative delays) whose estimate lies within 3 reported σ (propagated from
  the reported covariance) of the truth, pooled over seeds;
* wall time of the calibration (goal ≤ 120 s for 6000 rounds), against the same run's
  baseline: one replay of the session through the daemon's pipeline.

Targets: synchronous: lengths and distances within 5 mm, delays within 1.5 ticks,
calibrated RMSE ≤ 1.15× the true body's; asynchronous: calibrated RMSE ≤ ½ the nominal
body's, ≥ 95 % within 3σ over 20 seeds (``--seeds``; the default runs fewer to save
time and says so).

Usage: ``python bench/bench_calibrate.py [--cases synchronous,asynchronous] [--seeds 3]
[--rounds 6000] [--motion calibration] [--json bench/out/calibrate.json]
[--plot docs/img/calibration-residuals.png]``

The plot: the second session's per-round range residual with the nominal and the
calibrated body (first synchronous wearer).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.calibration import run_calibration  # noqa: E402
from gateway.config import GatewayConfig, default_config  # noqa: E402
from gateway.messages import Delivery  # noqa: E402
from gateway.replay import replay  # noqa: E402
from gateway.result import RoundResult  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402
from sim_device.wearer import WearerPerturbation  # noqa: E402
from solver.body import Body, builtin_body  # noqa: E402
from solver.calibrate import BundleModel  # noqa: E402

#: Rounds dropped at the start of a tracked session (tracks starting).
WARMUP = 100
#: The motion of the session calibrated from: the procedure of docs/calibration.md
#: (``uwb-sim --motion calibration``); the tracked second session is ``random``.
CALIBRATION_MOTION = "calibration"
#: Metres per tick only matter for BundleModel's packing here (θ layout).
_M_PER_TICK = 1.0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _session(case: str, seed: int, wearer_seed: int, rounds: int,
             pert: WearerPerturbation, motion: str) -> tuple[bytes, list[Any], Body]:
    hub = SimulatedHub(SimConfig(body="paper_arm", clock_case=case, motion=motion,
                                 seed=seed, wearer=pert, wearer_seed=wearer_seed))
    data, truths = hub.stream(rounds)
    return data, truths, hub.body


def _track(cfg: GatewayConfig, data: bytes,
           residuals: list[tuple[float, float]] | None = None) -> dict[int, np.ndarray]:
    """Tracked positions by seq (rounds with every agent valid); with ``residuals``, also
    (hub time, mean over agents of the single-round solve's range residual RMS)."""
    out: dict[int, np.ndarray] = {}

    def on_round(r: RoundResult, d: Delivery) -> None:
        if bool(np.all(r.solution.valid)):
            out[r.seq] = np.array(r.solution.positions_m)
            if residuals is not None and r.track is not None:
                residuals.append((r.hub_time_s, float(np.mean(r.track.raw_residual_m))))

    replay(cfg, [data], on_round)
    return out


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation q (about the origin) with q @ a_i ≈ b_i in least squares."""
    u, _, vt = np.linalg.svd(a.T @ b)
    s = np.sign(np.linalg.det(u @ vt))
    return (u @ np.diag([1.0, 1.0, s]) @ vt).T


def _rmse(track: dict[int, np.ndarray], truths: list[Any],
          rot: np.ndarray | None = None) -> list[float]:
    err: list[np.ndarray] = []
    for t in truths[WARMUP:]:
        p = track.get(t.seq)
        if p is None:
            continue
        if rot is not None:
            p = p @ rot.T
        err.append(np.sum((p - t.positions_m) ** 2, axis=1))
    if not err:
        return [math.nan, math.nan]
    return [float(v) for v in np.sqrt(np.mean(np.stack(err), axis=0))]


def _invariants(body: Body, theta: np.ndarray | None = None,
                relative_rx: bool = False) -> tuple[list[str], np.ndarray]:
    """Gauge-invariant quantities of a body (or of θ laid out for it): limb lengths (m),
    anchor–anchor and anchor–joint distances (m), receive delays (ticks; relative to
    their mean when ``relative_rx``)."""
    m = BundleModel(body, _M_PER_TICK)
    th = m.nominal if theta is None else theta
    lengths, anchors, rx, _ = m.unpack(th)
    names = [f"{a.name}.length" for a in body.agents]
    vals = list(lengths)
    pts = [*anchors, *[np.asarray(j.position_m) for j in body.joints]]
    labels = [a.name for a in body.anchors] + [j.name for j in body.joints]
    for i in range(len(body.anchors)):
        for k in range(i + 1, len(pts)):
            names.append(f"|{labels[i]}-{labels[k]}|")
            vals.append(float(np.linalg.norm(pts[i] - pts[k])))
    r = rx - rx.mean() if relative_rx else rx
    names += [f"{a.name}.rx" for a in body.anchors]
    vals += list(r)
    return names, np.asarray(vals, dtype=np.float64)


def _invariant_sigmas(body: Body, theta: np.ndarray, cov: np.ndarray,
                      relative_rx: bool) -> np.ndarray:
    """σ of :func:`_invariants` propagated from the covariance of θ (central
    differences)."""
    base = _invariants(body, theta, relative_rx)[1]
    jac = np.zeros((base.size, theta.size))
    for p in range(theta.size):
        h = 1e-6 * max(1.0, abs(theta[p]))
        d = np.zeros_like(theta)
        d[p] = h
        jac[:, p] = (_invariants(body, theta + d, relative_rx)[1]
                     - _invariants(body, theta - d, relative_rx)[1]) / (2 * h)
    return np.sqrt(np.clip(np.einsum("ip,pq,iq->i", jac, cov, jac), 0.0, None))


def run_case(case: str, seed: int, rounds: int, plot: Path | None = None,
             motion: str = CALIBRATION_MOTION) -> dict[str, Any]:
    """One wearer: calibrate on session 1 (the wearer moving as ``motion``), track
    session 2 (``random`` motion); the figures as a dict. With ``plot``, the second
    session's residuals with the nominal and the calibrated body are drawn there."""
    delays_tx = 25.0 if case != "synchronous" else 0.0
    pert = WearerPerturbation(limbs=0.02, anchors=0.01, rx_delays=25.0, tx_delays=delays_tx)
    nominal = builtin_body("paper_arm").with_clock_case(case)
    cfg = replace(default_config(), body=nominal)
    _log(f"[{case} seed {seed}] simulating two sessions of {rounds} rounds")
    d1, _, true_body = _session(case, 1000 + seed, seed, rounds, pert, motion)
    d2, truths2, _ = _session(case, 2000 + seed, seed, rounds, pert, "random")
    with tempfile.TemporaryDirectory() as tmp:
        cap = Path(tmp) / "session1.bin"
        cap.write_bytes(d1)
        t0 = time.perf_counter()
        replay(cfg, [d1], lambda r, d: None)
        baseline_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        outcome = run_calibration(cfg, [cap], progress=lambda s: _log(f"  {s}"))
        cal_s = time.perf_counter() - t0
    res = outcome.result
    rel = case != "synchronous"
    names, truth = _invariants(true_body, relative_rx=rel)
    est_theta = np.array([p.estimate for p in res.parameters])
    _, estimate = _invariants(nominal, est_theta, rel)
    _, written = _invariants(res.body, relative_rx=rel)
    sig = _invariant_sigmas(nominal, est_theta, res.covariance, rel)
    err_written = written - truth
    err_est = estimate - truth
    within3 = np.abs(err_est) <= 3 * sig
    rot = _kabsch(res.body.anchor_positions, true_body.anchor_positions)
    res_nom: list[tuple[float, float]] = []
    res_cal: list[tuple[float, float]] = []
    rmse = {
        "nominal": _rmse(_track(cfg, d2, res_nom), truths2),
        "true": _rmse(_track(replace(cfg, body=true_body), d2), truths2),
    }
    cal_track = _track(replace(cfg, body=res.body), d2, res_cal)
    if plot is not None:
        _plot(plot, res_nom, res_cal, case, nominal.range_sigma_m)
    rmse["calibrated"] = _rmse(cal_track, truths2)
    rmse["calibrated_aligned"] = _rmse(cal_track, truths2, rot)
    kinds = {"length": [i for i, n in enumerate(names) if n.endswith(".length")],
             "distance": [i for i, n in enumerate(names) if n.startswith("|")],
             "rx": [i for i, n in enumerate(names) if n.endswith(".rx")]}
    return {
        "case": case, "seed": seed, "rounds": rounds, "accepted": outcome.accepted,
        "calibrate_s": cal_s, "replay_baseline_s": baseline_s,
        "max_error": {
            "length_mm": float(np.max(np.abs(err_written[kinds["length"]]))) * 1e3,
            "distance_mm": float(np.max(np.abs(err_written[kinds["distance"]]))) * 1e3,
            "rx_ticks": float(np.max(np.abs(err_written[kinds["rx"]])))},
        "within_3sigma": int(np.sum(within3)), "quantities": int(within3.size),
        "outside_3sigma": [n for n, ok in zip(names, within3, strict=True) if not ok],
        "rmse_m": rmse,
        "fit_m": {"nominal": outcome.fit_nominal_m, "calibrated": outcome.fit_calibrated_m},
    }


def _plot(path: Path, nominal: list[tuple[float, float]], calibrated: list[tuple[float, float]],
          case: str, sigma_m: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axh) = plt.subplots(1, 2, figsize=(11, 3.8), width_ratios=(2.2, 1))
    t0 = min(t for t, _ in nominal + calibrated)
    bins = np.logspace(-4, -0.7, 60)
    for data, label, color in ((nominal, "nominal body", "tab:red"),
                               (calibrated, "calibrated body", "tab:blue")):
        t = np.array([x[0] for x in data]) - t0
        r = np.array([x[1] for x in data])
        ax.plot(t, r * 1e3, ".", ms=1.5, color=color, label=f"{label} (median "
                f"{np.median(r) * 1e3:.1f} mm)")
        axh.hist(r, bins=bins, histtype="step", color=color, label=label)
    for a in (ax,):
        a.axhline(sigma_m * 1e3, color="k", lw=0.8, ls="--", label="ranging σ")
        a.set_yscale("log")
        a.set_xlabel("time in the second session (s)")
        a.set_ylabel("range residual RMS per round (mm)")
        a.legend(loc="upper right", fontsize=8, markerscale=6)
    axh.set_xscale("log")
    axh.set_xlabel("range residual RMS per round (m)")
    axh.set_ylabel("rounds")
    fig.suptitle(f"Tracking a new session of a simulated wearer ({case} clocks): before "
                 "and after uwb-gateway calibrate", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; 0 when every target is met, 1 otherwise."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="synchronous,asynchronous")
    ap.add_argument("--seeds", type=int, default=3,
                    help="wearers per case (the issue's σ-honesty target asks 20)")
    ap.add_argument("--first-seed", type=int, default=1,
                    help="seeds first-seed … first-seed + seeds − 1 (to split a long run)")
    ap.add_argument("--rounds", type=int, default=6000)
    ap.add_argument("--motion", default=CALIBRATION_MOTION,
                    help="the wearer's motion in the session calibrated from (default: "
                         "the documented procedure, 'calibration'; 'random' for the "
                         "simulator's random motion)")
    ap.add_argument("--json", default=str(ROOT / "bench" / "out" / "calibrate.json"))
    ap.add_argument("--plot", default=str(ROOT / "docs" / "img" / "calibration-residuals.png"),
                    help="residual plot of the first synchronous wearer ('' for none)")
    args = ap.parse_args(argv)
    runs = []
    ok = True
    for case in args.cases.split(","):
        case_runs = []
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            plot = Path(args.plot) if (args.plot and seed == 1
                                       and case == "synchronous") else None
            r = run_case(case, seed, args.rounds, plot, args.motion)
            case_runs.append(r)
            rm = r["rmse_m"]
            print(f"{case:12s} seed {seed}: max error length {r['max_error']['length_mm']:.2f} "
                  f"mm, distance {r['max_error']['distance_mm']:.2f} mm, rx "
                  f"{r['max_error']['rx_ticks']:.2f} ticks; RMSE elbow/wrist cm nominal "
                  f"{rm['nominal'][0] * 100:.2f}/{rm['nominal'][1] * 100:.2f}, true "
                  f"{rm['true'][0] * 100:.2f}/{rm['true'][1] * 100:.2f}, calibrated "
                  f"{rm['calibrated'][0] * 100:.2f}/{rm['calibrated'][1] * 100:.2f} "
                  f"(aligned {rm['calibrated_aligned'][0] * 100:.2f}/"
                  f"{rm['calibrated_aligned'][1] * 100:.2f}); within 3σ "
                  f"{r['within_3sigma']}/{r['quantities']}; calibrate {r['calibrate_s']:.1f} s "
                  f"= {r['calibrate_s'] / r['replay_baseline_s']:.1f}x one replay", flush=True)
            sys.stdout.flush()
        runs += case_runs
        ok &= _verdict(case, case_runs, args.seeds)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(runs, indent=1) + "\n", encoding="utf-8")
    print(f"results: {out}")
    return 0 if ok else 1


def _verdict(case: str, runs: list[dict[str, Any]], seeds: int) -> bool:
    worst = {k: max(r["max_error"][k] for r in runs) for k in runs[0]["max_error"]}
    time_ok = max(r["calibrate_s"] for r in runs) <= 120.0
    within = sum(r["within_3sigma"] for r in runs) / sum(r["quantities"] for r in runs)
    if case == "synchronous":
        ratio = max(max(c / t for c, t in zip(r["rmse_m"]["calibrated_aligned"],
                                                r["rmse_m"]["true"], strict=True))
                    for r in runs)
        checks = {"lengths ≤ 5 mm": worst["length_mm"] <= 5.0,
                  "distances ≤ 5 mm": worst["distance_mm"] <= 5.0,
                  "delays ≤ 1.5 ticks": worst["rx_ticks"] <= 1.5,
                  f"RMSE calibrated/true {ratio:.2f} ≤ 1.15": ratio <= 1.15}
    else:
        ratio = max(max(c / n for c, n in zip(r["rmse_m"]["calibrated_aligned"],
                                                r["rmse_m"]["nominal"], strict=True))
                    for r in runs)
        checks = {f"RMSE calibrated/nominal {ratio:.2f} ≤ 0.5": ratio <= 0.5,
                  f"within 3σ {within:.1%} ≥ 95 %"
                  + ("" if seeds >= 20 else f" (over {seeds} seeds, the issue asks 20)"):
                      within >= 0.95}
    checks["calibration ≤ 120 s"] = time_ok
    for name, good in checks.items():
        print(f"{case}: {'PASS' if good else 'FAIL'} {name}")
    return all(checks.values())


if __name__ == "__main__":
    sys.exit(main())
