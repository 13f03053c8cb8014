"""Shared helpers of the experiment tests: the orderings the paper reports, as checks.

Each check returns a list of human-readable violations (empty = the ordering holds), so
a test can assert on it and a seed sweep can count how often each would fail.
"""

from __future__ import annotations

from collections.abc import Sequence

from experiments.records import Row
from experiments.stats import percentile

CASES = ("synchronous", "group", "asynchronous")
AGENTS = ("elbow", "wrist")


def error_stat(rows: Sequence[Row], experiment: str, case: str, label: str, agent: str,
               q: float) -> float:
    """The q-th percentile of the position error of one group of rows (m)."""
    errs = [r.error_m for r in rows if r.experiment == experiment and r.clock_case == case
            and r.label == label and r.agent == agent]
    if not errs:
        raise AssertionError(f"no rows for {experiment} {case} {label} {agent}")
    return percentile(errs, q)


def ml_grows_with_clock_case(rows: Sequence[Row]) -> list[str]:
    """ML median error: synchronous < group < asynchronous, elbow and wrist."""
    bad = []
    for agent in AGENTS:
        m = [error_stat(rows, "arm", c, "ml@own", agent, 50) for c in CASES]
        if not m[0] < m[1] < m[2]:
            bad.append(f"ML {agent} medians {m} not increasing over {CASES}")
    return bad


def wrist_worse_than_elbow(rows: Sequence[Row]) -> list[str]:
    """Per case: ML's wrist median error > its elbow median, and so for the CRLB.

    Random-start TS is not checked: in the group case its elbow is spoiled by
    non-convergence, so its wrist/elbow ratio is close to 1 and the order is not
    statistically safe at the quick size (it holds at the default size; results.md).
    """
    bad = []
    for c in CASES:
        e = error_stat(rows, "arm", c, "ml@own", "elbow", 50)
        w = error_stat(rows, "arm", c, "ml@own", "wrist", 50)
        if not w > e:
            bad.append(f"ML {c}: wrist median {w} <= elbow median {e}")
        bounds = {a: sorted(r.crlb_m for r in rows if r.experiment == "arm"
                            and r.clock_case == c and r.label == "ml@own" and r.agent == a)
                  for a in AGENTS}
        be, bw = (bounds[a][len(bounds[a]) // 2] for a in AGENTS)
        if not bw > be:
            bad.append(f"CRLB {c}: wrist median {bw} <= elbow median {be}")
    return bad


def random_ts_worse_than_ml_for_wrist(rows: Sequence[Row]) -> list[str]:
    """Per case, wrist: random-start TS median > ML median and p90 >= 1.5 x ML p90."""
    bad = []
    for c in CASES:
        for q, factor in ((50, 1.0), (90, 1.5)):
            ts = error_stat(rows, "arm", c, "paper@random", "wrist", q)
            ml = error_stat(rows, "arm", c, "ml@own", "wrist", q)
            if not ts > factor * ml:
                bad.append(f"{c}: TS wrist p{q} {ts} not > {factor} x ML {ml}")
    return bad


def true_start_ts_matches_ml(rows: Sequence[Row], tol: float = 1.75) -> list[str]:
    """Per case and agent, true-start TS median within a factor ``tol`` of ML's.

    Over 20 seeds at the quick size the ratio stayed within 0.75..1.52: the block-diagonal
    Γ costs the elbow accuracy, while in the asynchronous case the unconverged iterate
    keeps the wrist near its (true) start. A diverging or broken TS is off by far more.
    """
    bad = []
    for c in CASES:
        for agent in AGENTS:
            ts = error_stat(rows, "arm", c, "paper@true", agent, 50)
            ml = error_stat(rows, "arm", c, "ml@own", agent, 50)
            if not ml / tol <= ts <= ml * tol:
                bad.append(f"{c} {agent}: true-start TS median {ts} vs ML {ml}")
    return bad


def production_at_least_as_accurate(rows: Sequence[Row], tol: float = 1.10) -> list[str]:
    """Production vs paper TS from the same starts (median and p90, every agent).

    Monte-Carlo random starts and the trajectory's starts (random, predicted, previous).
    Where both converge to nearly the same point (the elbow, warm starts) production may
    exceed paper TS by sampling noise only: at most ``tol`` times. True starts: see
    :func:`production_vs_true_start_ts`.
    """
    bad = []
    for c in CASES:
        for agent in AGENTS:
            for q in (50, 90):
                p = error_stat(rows, "arm", c, "production@random", agent, q)
                t = error_stat(rows, "arm", c, "paper@random", agent, q)
                if not p <= tol * t:
                    bad.append(f"arm {c} {agent} random p{q}: production {p} > "
                               f"{tol} x paper {t}")
    traj = [r for r in rows if r.experiment == "trajectory"]
    for start in ("random", "predicted", "previous"):
        for agent in AGENTS:
            for q in (50, 90):
                p = error_stat(traj, "trajectory", "asynchronous", f"production@{start}",
                               agent, q)
                t = error_stat(traj, "trajectory", "asynchronous", f"paper@{start}", agent, q)
                if not p <= tol * t:
                    bad.append(f"trajectory {start} {agent} p{q}: production {p} > "
                               f"{tol} x paper {t}")
    return bad


def production_vs_true_start_ts(rows: Sequence[Row], tol: float = 1.10) -> list[str]:
    """True starts: production median ≤ paper TS median wherever TS converged in most trials.

    In the asynchronous case TS from the true start mostly stops at the 100-iteration cap
    still near its start, so its error carries the oracle start, not the estimator; there
    only the elbow (whose TS estimate has converged closely) is compared, with the same
    sampling tolerance ``tol`` as :func:`production_at_least_as_accurate`.
    """
    bad = []
    for c in CASES:
        for agent in AGENTS:
            sel = [r for r in rows if r.experiment == "arm" and r.clock_case == c
                   and r.label == "paper@true" and r.agent == agent]
            converged = sum(r.converged for r in sel) / len(sel)
            if converged < 0.5 and agent == "wrist":
                continue
            p = error_stat(rows, "arm", c, "production@true", agent, 50)
            t = error_stat(rows, "arm", c, "paper@true", agent, 50)
            if not p <= tol * t:
                bad.append(f"{c} {agent} true start: production {p} > {tol} x paper {t}")
    return bad


ALL_CHECKS = (ml_grows_with_clock_case, wrist_worse_than_elbow,
              random_ts_worse_than_ml_for_wrist, true_start_ts_matches_ml,
              production_at_least_as_accurate, production_vs_true_start_ts)
