#!/usr/bin/env python3
"""Robust tracking: the published pose against the truth under NLOS, missed receptions
and brisk motion, for every clock case, with the single-round solve beside it.

Each scenario is a capture made by the simulated hub (``sim_device``, the same bytes a
hub would send) and replayed through the gateway's own reader and pipeline
(``gateway.replay``): once with the default configuration (the tracker on; its
per-agent ``raw`` is the single-round solve) and once with ``[tracker] enabled = false``
(today's production solve, warm-started by the default predictor) as the CPU baseline
of the same run. Printed per scenario and agent:

* ``trk/CRLB``: RMSE of the published position over the RMS of the single-frame CRLB at
  the same true poses with clean, complete ranges (the issue's figure);
  ``raw/CRLB`` the same for the single-round solve;
* ``trk/PCRLB``: the RMSE over the posterior CRLB of the tracker's motion model
  (``solver.crlb.posterior_crlb``) with the density that the true motion has
  (``solver.crlb.motion_psd``);
* ``p99`` (cm), ``worst/bound`` (the largest error over its own pose's single-frame
  bound), ``invalid`` (share of rounds published not valid), ``valid cm`` (the RMSE of
  the published position over the rounds published valid: what a consumer that honours
  ``valid`` sees), ``rejected`` (ranges the tracker rejected as NLOS, of the NLOS
  receptions the truth has);
* ``cpu×``: the tracked pipeline's CPU per round over the baseline's (``Pipeline.process``,
  median per round, each replayed twice in alternation, the lower median kept).

Targets (robust-tracking issue): clean, brisk swings (``uwb-sim --motion swing``) and a
clock frequency random walk of 2e-9/√s ≤ 1.05 and no error over 6× its bound; 5 % NLOS
with low quality ≤ 1.3; 5 % NLOS with line-of-sight quality ≤ 2.0; 5 % missed ≤ 1.2 with
≤ 2 % invalid; CPU ≤ 1.5×. The simulator's body shadowing (the demo's default) has no
target; it is reported. Results in ``bench/out/robust.json`` and the plot
``docs/img/robust-nlos.png`` (error over time, async 5 % NLOS, raw against tracked, NLOS
receptions marked).

Usage: ``python bench/bench_robust.py [--rounds 3000] [--cases synchronous,group,asynchronous]
[--scenarios clean,nlos,nlos_uninformative,missing,brisk,clock_rw,shadowing] [--seed 1]
[--no-plot]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.config import GatewayConfig, default_config  # noqa: E402
from gateway.pipeline import Pipeline  # noqa: E402
from gateway.replay import replay  # noqa: E402
from gateway.result import RoundResult  # noqa: E402
from sim_device.clocks import ClockSettings, OscillatorSettings  # noqa: E402
from sim_device.hub import SimConfig, SimulatedHub  # noqa: E402
from sim_device.radio import RadioConfig  # noqa: E402
from sim_device.shadowing import ShadowingConfig  # noqa: E402
from solver.api import Angles  # noqa: E402
from solver.body import builtin_body  # noqa: E402
from solver.crlb import crlb, motion_psd, posterior_crlb  # noqa: E402

#: Rounds left out at the start of every capture (the tracks' start), as the issue does.
SETTLE_ROUNDS = 50


@dataclass(frozen=True)
class Scenario:
    """A capture's radio faults and motion; ``target`` the trk/CRLB goal."""

    name: str
    radio: RadioConfig
    target: float | None
    motion: str = "random"
    invalid_target: float | None = None
    clocks: ClockSettings = field(default_factory=ClockSettings)
    shadowing: ShadowingConfig = field(default_factory=ShadowingConfig)


SCENARIOS = {
    "clean": Scenario("clean", RadioConfig(), 1.05),
    "nlos": Scenario("nlos", RadioConfig(nlos_prob=0.05, nlos_bias_m=(0.03, 0.15),
                                         nlos_quality=(20, 90)), 1.3),
    "nlos_uninformative": Scenario(
        "nlos_uninformative", RadioConfig(nlos_prob=0.05, nlos_bias_m=(0.03, 0.15),
                                          nlos_quality=(200, 255)), 2.0),
    "missing": Scenario("missing", RadioConfig(miss_prob=0.05), 1.2, invalid_target=0.02),
    # brisk swings (the 2.5-3.5 Hz; uwb-sim's swing: wrist peaks at 6-7 m/s)
    "brisk": Scenario("brisk", RadioConfig(), 1.05, motion="swing"),
    # clock frequency random walk: 2e-9 per sqrt(s) (Allan deviation at 1 s)
    "clock_rw": Scenario("clock_rw", RadioConfig(), 1.05, clocks=ClockSettings(
        oscillator=OscillatorSettings(white_phase_s=2e-12, freq_rw_adev_1s=2e-9))),
    # the simulator's body shadowing (uwb-sim --shadowing on, the demo's default):
    # no target in the issue; reported
    "shadowing": Scenario("shadowing", RadioConfig(), None,
                          shadowing=ShadowingConfig(enabled=True)),
}


@dataclass
class Run:
    """One scenario in one clock case: per-round errors and figures."""

    case: str
    scenario: Scenario
    agents: tuple[str, ...]
    err_trk: np.ndarray
    err_raw: np.ndarray
    bound: np.ndarray
    pcrlb_rms: np.ndarray
    invalid: np.ndarray
    rejected: int
    nlos_truth: int
    nlos_rounds: np.ndarray
    cpu_trk_us: float
    cpu_base_us: float

    def row(self) -> dict[str, object]:
        crlb_rms = np.sqrt(np.mean(self.bound ** 2, axis=0))
        rmse_t = np.sqrt(np.nanmean(self.err_trk ** 2, axis=0))
        rmse_r = np.sqrt(np.nanmean(self.err_raw ** 2, axis=0))
        ok = ~self.invalid
        rmse_v = np.sqrt(np.array([np.nanmean(self.err_trk[ok[:, k], k] ** 2) if ok[:, k].any()
                                   else np.nan for k in range(ok.shape[1])]))
        return {
            "case": self.case, "scenario": self.scenario.name, "agents": list(self.agents),
            "target": self.scenario.target,
            "rmse_trk_cm": (100 * rmse_t).round(3).tolist(),
            "rmse_raw_cm": (100 * rmse_r).round(3).tolist(),
            "rmse_trk_valid_cm": (100 * rmse_v).round(3).tolist(),
            "trk_over_crlb": (rmse_t / crlb_rms).round(3).tolist(),
            "raw_over_crlb": (rmse_r / crlb_rms).round(3).tolist(),
            "trk_over_pcrlb": (rmse_t / self.pcrlb_rms).round(3).tolist(),
            "p99_trk_cm": (100 * np.nanpercentile(self.err_trk, 99, axis=0)).round(2).tolist(),
            "worst_over_bound": np.nanmax(self.err_trk / self.bound, axis=0).round(2).tolist(),
            "invalid_share": self.invalid.mean(axis=0).round(4).tolist(),
            "rejected": self.rejected, "nlos_receptions": self.nlos_truth,
            "cpu_trk_us": round(self.cpu_trk_us, 1), "cpu_base_us": round(self.cpu_base_us, 1),
            "cpu_ratio": round(self.cpu_trk_us / self.cpu_base_us, 2),
        }


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _replay(cfg: GatewayConfig, data: bytes) -> tuple[list[RoundResult], float]:
    """Every round's result and the pipeline's median CPU per round (µs, thread time;
    the median, because a preempted or page-faulting round says nothing about the
    estimator)."""
    pipe = Pipeline(cfg)
    pipe.warm_up()
    out: list[RoundResult] = []
    cpu: list[int] = []
    orig = pipe.process

    def timed(rr, **kw):  # type: ignore[no-untyped-def]
        c0 = time.thread_time_ns()
        r = orig(rr, **kw)
        cpu.append(time.thread_time_ns() - c0)
        return r

    pipe.process = timed  # type: ignore[method-assign]
    replay(cfg, [data], lambda r, d: out.append(r), pipeline=pipe)
    return out, float(np.median(cpu)) / 1e3 if cpu else math.nan


def run_one(case: str, sc: Scenario, rounds: int, seed: int) -> Run:
    """Simulate, replay (tracked and baseline), and compare with the truth."""
    sim = SimConfig(body="paper_arm", motion=sc.motion, clock_case=case, seed=seed,
                    radio=sc.radio, clocks=sc.clocks, shadowing=sc.shadowing)
    hub = SimulatedHub(sim)
    data, truths = hub.stream(rounds)
    body = builtin_body("paper_arm").with_clock_case(case)
    base = default_config()
    cfg = dataclasses.replace(base, body=body)
    off = dataclasses.replace(cfg, tracker=dataclasses.replace(cfg.tracker, enabled=False))
    # alternated, each twice, the lower median kept: the machine's speed drifts
    results, cpu_trk = _replay(cfg, data)
    _, cpu_base = _replay(off, data)
    cpu_trk = min(cpu_trk, _replay(cfg, data)[1])
    cpu_base = min(cpu_base, _replay(off, data)[1])
    truth = {t.seq: t for t in truths}
    keep = [r for r in results if r.seq in truth][SETTLE_ROUNDS:]
    tr = [truth[r.seq] for r in keep]
    pos_true = np.array([t.positions_m for t in tr])
    pos_trk = np.array([r.solution.positions_m for r in keep])
    pos_raw = np.array([r.track.raw.positions_m if r.track else r.solution.positions_m
                        for r in keep])
    valid = np.array([r.solution.valid for r in keep])
    err_t = np.linalg.norm(pos_trk - pos_true, axis=2)
    err_r = np.linalg.norm(pos_raw - pos_true, axis=2)
    az = np.array([t.azimuth for t in tr])
    po = np.array([t.polar for t in tr])
    bound = np.array([crlb(body, Angles(az[k], po[k])).rmse_bound_m for k in range(len(tr))])
    dt = 1.0 / sim.rate_hz
    q = motion_psd(az, po, dt)
    pb = posterior_crlb(body, az, po, dt, q)
    nlos_counts = np.array([int(np.count_nonzero(t.nlos)) for t in tr])
    rejected = int(sum(int(r.track.ranges_rejected.sum()) for r in keep if r.track))
    return Run(case, sc, body.agent_names, err_t, err_r, bound, pb.rms_m(), ~valid, rejected,
               int(nlos_counts.sum()), nlos_counts, cpu_trk, cpu_base)


def report(runs: list[Run]) -> list[dict[str, object]]:
    rows = [r.row() for r in runs]
    print(f"{'case':13s} {'scenario':19s} {'agent':6s} {'trk/CRLB':>8s} {'target':>6s} "
          f"{'raw/CRLB':>8s} {'trk/PCRLB':>9s} {'p99 cm':>7s} {'worst/b':>7s} "
          f"{'invalid':>7s} {'valid cm':>8s} {'rejected/NLOS':>13s} {'cpu×':>5s}")
    for row in rows:
        for k, name in enumerate(row["agents"]):  # type: ignore[arg-type]
            ratio = row["trk_over_crlb"][k]  # type: ignore[index]
            target = row["target"]
            ok = "-" if target is None else ("ok" if ratio <= target else "MISS")  # type: ignore[operator]
            ttxt = "   -  " if target is None else f"{target:6.2f}"
            print(f"{row['case']:13s} {row['scenario']:19s} {name:6s} {ratio:8.3f} "
                  f"{ttxt} {row['raw_over_crlb'][k]:8.3f} "  # type: ignore[index]
                  f"{row['trk_over_pcrlb'][k]:9.3f} {row['p99_trk_cm'][k]:7.2f} "  # type: ignore[index]
                  f"{row['worst_over_bound'][k]:7.2f} "  # type: ignore[index]
                  f"{100 * row['invalid_share'][k]:6.2f}% "  # type: ignore[index]
                  f"{row['rmse_trk_valid_cm'][k]:8.2f} "  # type: ignore[index]
                  f"{row['rejected']:>6}/{row['nlos_receptions']:<6} "
                  f"{row['cpu_ratio']:5.2f} {ok}")
    return rows


def plot(run: Run, path: Path) -> None:
    """Error over time of raw and tracked wrist (and elbow), NLOS rounds marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = run.err_trk.shape[0]
    t = np.arange(n) / 100.0
    fig, axes = plt.subplots(len(run.agents), 1, figsize=(10, 5.5), sharex=True)
    for k, (ax, name) in enumerate(zip(np.atleast_1d(axes), run.agents, strict=True)):
        ax.plot(t, 100 * run.err_raw[:, k], lw=0.6, color="tab:orange",
                label="single-round solve (raw)")
        ax.plot(t, 100 * run.err_trk[:, k], lw=0.8, color="tab:blue", label="tracked (published)")
        ax.plot(t, 100 * run.bound[:, k], lw=0.6, color="k", ls="--",
                label="single-frame CRLB at the pose")
        marks = np.nonzero(run.nlos_rounds > 0)[0]
        ax.plot(t[marks], np.full(marks.size, 0.013), "|", color="tab:red", ms=5,
                label="round with an NLOS reception")
        # log scale: the tracked error (mm) and the raw outliers (dm) in one panel
        ax.set_yscale("log")
        ax.set_ylabel(f"{name} error (cm)")
        ax.set_ylim(0.01, max(3.0, 1.5 * float(np.nanmax(100 * run.err_raw[:, k]))))
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8, ncol=2)
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.suptitle(f"paper arm, {run.case} clocks, {run.scenario.name}: "
                 "5 % of receptions NLOS (+3…15 cm)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3000)
    ap.add_argument("--cases", default="synchronous,group,asynchronous")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "out" / "robust.json")
    args = ap.parse_args()
    names = args.scenarios.split(",")
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        ap.error(f"--scenarios: unknown {unknown[0]!r}; choose from {', '.join(SCENARIOS)}")
    runs = []
    jobs = [(c, n) for c in args.cases.split(",") for n in names]
    for i, (case, name) in enumerate(jobs, 1):
        t0 = time.perf_counter()
        runs.append(run_one(case, SCENARIOS[name], args.rounds, args.seed))
        _progress(f"[{i}/{len(jobs)}] {case} {name}: {time.perf_counter() - t0:.1f} s")
    rows = report(runs)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=1))
    print(f"results: {args.json}")
    if not args.no_plot:
        pick = [r for r in runs if r.case == "asynchronous" and r.scenario.name == "nlos"]
        if pick:
            out = ROOT / "docs" / "img" / "robust-nlos.png"
            plot(pick[0], out)
            print(f"plot: {out}")
    failed = sum(1 for row in rows if row["target"] is not None
                 for v in row["trk_over_crlb"]  # type: ignore[attr-defined]
                 if v > row["target"])  # type: ignore[operator]
    print(f"{failed} agent-scenario figures above their target")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
