"""Tables and the paper's six findings, computed from the rows (never typed in).

:func:`summarise` gives the median and 90th percentile of the position error per
experiment, clock case, ``method@start`` and agent; :func:`findings` checks each of the
paper's six qualitative findings (``../shared/paper-notes.md``) with an explicit,
documented criterion and returns the numbers behind the verdict; :func:`render_markdown`
writes both as the ``summary.md`` of a run.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from experiments import config
from experiments.records import Row
from experiments.stats import failure_fraction, percentile

#: "Close" (findings 1, 6): the larger median is at most this times the smaller one.
CLOSE_RATIO = 1.25
#: "Clearly worse" / "large gain" (findings 4, 5): 90th percentiles differ by this factor.
CLEAR_RATIO = 1.5
#: Finding 6: a start "cannot follow" when its median error is this many times larger.
FOLLOW_RATIO = 3.0
#: Finding 6, reported alongside: a frame is "off the path" beyond this wrist error, m.
OFF_PATH_M = 0.05


@dataclass(frozen=True)
class SummaryLine:
    """Error statistics of one group of rows; lengths in metres."""

    experiment: str
    clock_case: str
    label: str
    agent: str
    n: int
    median_m: float
    p90_m: float
    failed: float
    crlb_median_m: float
    iterations_median: float
    converged: float


Key = tuple[str, str, str, str]


def group_rows(rows: Iterable[Row]) -> dict[Key, list[Row]]:
    """Rows by (experiment, clock_case, method@start, agent), in first-seen order."""
    out: dict[Key, list[Row]] = defaultdict(list)
    for r in rows:
        out[(r.experiment, r.clock_case, r.label, r.agent)].append(r)
    return dict(out)


def summarise(rows: Iterable[Row]) -> list[SummaryLine]:
    """One :class:`SummaryLine` per group of :func:`group_rows`."""
    lines = []
    for (exp, case, label, agent), group in group_rows(rows).items():
        err = [r.error_m for r in group]
        lines.append(SummaryLine(
            experiment=exp, clock_case=case, label=label, agent=agent, n=len(group),
            median_m=percentile(err, 50), p90_m=percentile(err, 90),
            failed=failure_fraction(err),
            crlb_median_m=float(np.median([r.crlb_m for r in group])),
            iterations_median=float(np.median([r.iterations for r in group])),
            converged=float(np.mean([r.converged for r in group])),
        ))
    return lines


@dataclass(frozen=True)
class Finding:
    """One of the paper's findings with our verdict.

    ``verdict`` is ``reproduced``, ``partly reproduced``, ``not reproduced`` or
    ``not run`` (the experiment behind it was not part of this run).
    """

    number: int
    claim: str
    verdict: str
    evidence: str


_CLAIMS = {
    1: "TS is close to ML for the elbow in every clock case.",
    2: "Errors grow from synchronous to group to asynchronous, for both ML and TS.",
    3: "The wrist is worse than the elbow.",
    4: "With random starts and 100 iterations TS is clearly worse than ML for the wrist.",
    5: "Starting from the true position gives a large gain (Fig. 3).",
    6: "Random starts cannot follow the trajectory; predicted and previous-estimate "
       "starts both can, and they are nearly equal.",
}


class _Stats:
    def __init__(self, rows: Iterable[Row]) -> None:
        self._groups = group_rows(rows)

    def off_path(self, exp: str, case: str, label: str) -> float:
        group = self._groups.get((exp, case, label, "wrist"), [])
        if not group:
            return math.nan
        return sum(not r.error_m <= OFF_PATH_M for r in group) / len(group)

    def get(self, exp: str, case: str, label: str, agent: str, q: float) -> float | None:
        group = self._groups.get((exp, case, label, agent))
        if not group:
            return None
        return percentile([r.error_m for r in group], q)


def _cm(x: float) -> str:
    return "inf" if math.isinf(x) else f"{100 * x:.2f}"


def _ratio(a: float, b: float) -> float:
    if b == 0:
        return math.inf if a > 0 else 1.0
    return a / b if math.isfinite(a) or math.isfinite(b) else 1.0


def _verdict(oks: Sequence[bool]) -> str:
    if not oks:
        return "not run"
    if all(oks):
        return "reproduced"
    return "partly reproduced" if any(oks) else "not reproduced"


def findings(rows: Iterable[Row]) -> list[Finding]:
    """Check the paper's six findings on these rows.

    Criteria (TS = ``paper@random`` unless said otherwise, ML = ``ml@own``, medians
    unless said otherwise, the paper's arm):
    1. per clock case, elbow TS median ≤ ``CLOSE_RATIO`` × ML median;
    2. per method and agent, medians strictly increase synchronous < group < asynchronous;
    3. per case and method, wrist median > elbow median;
    4. per case, wrist TS p90 ≥ ``CLEAR_RATIO`` × ML p90;
    5. asynchronous wrist, ``paper@random`` p90 ≥ ``CLEAR_RATIO`` × ``paper@true`` p90;
    6. Fig. 4 wrist: ``paper@random`` median ≥ ``FOLLOW_RATIO`` × each warm start's
       median, and the two warm-start medians within ``CLOSE_RATIO`` of each other.
    """
    s = _Stats(rows)
    out = []
    cases = config.ARM_CASES
    ml, ts = "ml@own", "paper@random"

    # 1
    oks, ev = [], []
    for case in cases:
        a, b = s.get("arm", case, ts, "elbow", 50), s.get("arm", case, ml, "elbow", 50)
        if a is None or b is None:
            continue
        oks.append(_ratio(a, b) <= CLOSE_RATIO)
        ev.append(f"{case}: TS {_cm(a)} vs ML {_cm(b)} cm (x{_ratio(a, b):.2f})")
    out.append(Finding(1, _CLAIMS[1], _verdict(oks), "; ".join(ev)))

    # 2
    oks, ev = [], []
    for label in (ml, ts):
        for agent in ("elbow", "wrist"):
            med = [s.get("arm", case, label, agent, 50) for case in cases]
            if any(m is None for m in med):
                continue
            vals = [float(m) for m in med if m is not None]
            oks.append(vals[0] < vals[1] < vals[2])
            ev.append(f"{label} {agent}: " + " < ".join(_cm(v) for v in vals) + " cm"
                      + ("" if oks[-1] else " (not increasing)"))
    out.append(Finding(2, _CLAIMS[2], _verdict(oks), "; ".join(ev)))

    # 3
    oks, ev = [], []
    for label in (ml, ts):
        for case in cases:
            e, w = s.get("arm", case, label, "elbow", 50), s.get("arm", case, label, "wrist", 50)
            if e is None or w is None:
                continue
            oks.append(w > e)
            ev.append(f"{label} {case}: wrist {_cm(w)} vs elbow {_cm(e)} cm")
    out.append(Finding(3, _CLAIMS[3], _verdict(oks), "; ".join(ev)))

    # 4
    oks, ev = [], []
    for case in cases:
        a, b = s.get("arm", case, ts, "wrist", 90), s.get("arm", case, ml, "wrist", 90)
        am, bm = s.get("arm", case, ts, "wrist", 50), s.get("arm", case, ml, "wrist", 50)
        if a is None or b is None or am is None or bm is None:
            continue
        oks.append(_ratio(a, b) >= CLEAR_RATIO)
        ev.append(f"{case}: p90 TS {_cm(a)} vs ML {_cm(b)} cm (x{_ratio(a, b):.2f}), "
                  f"median {_cm(am)} vs {_cm(bm)} cm")
    out.append(Finding(4, _CLAIMS[4], _verdict(oks), "; ".join(ev)))

    # 5
    oks, ev = [], []
    a = s.get("arm", "asynchronous", ts, "wrist", 90)
    b = s.get("arm", "asynchronous", "paper@true", "wrist", 90)
    if a is not None and b is not None:
        am = s.get("arm", "asynchronous", ts, "wrist", 50)
        bm = s.get("arm", "asynchronous", "paper@true", "wrist", 50)
        oks.append(_ratio(a, b) >= CLEAR_RATIO)
        ev.append(f"asynchronous wrist p90: random {_cm(a)} vs true {_cm(b)} cm "
                  f"(x{_ratio(a, b):.2f}); median {_cm(am or 0)} vs {_cm(bm or 0)} cm")
        cm = s.get("arm", "asynchronous", "paper_converged@true", "wrist", 50)
        cp = s.get("arm", "asynchronous", "paper_converged@true", "wrist", 90)
        if cm is not None and cp is not None:
            ev.append(f"true start iterated to convergence: median {_cm(cm)}, p90 {_cm(cp)} cm")
    out.append(Finding(5, _CLAIMS[5], _verdict(oks), "; ".join(ev)))

    # 6
    oks, ev = [], []
    r = s.get("trajectory", "asynchronous", "paper@random", "wrist", 50)
    p = s.get("trajectory", "asynchronous", "paper@predicted", "wrist", 50)
    v = s.get("trajectory", "asynchronous", "paper@previous", "wrist", 50)
    if r is not None and p is not None and v is not None:
        oks.append(_ratio(r, p) >= FOLLOW_RATIO and _ratio(r, v) >= FOLLOW_RATIO)
        oks.append(max(_ratio(p, v), _ratio(v, p)) <= CLOSE_RATIO)
        ev.append(f"wrist median: random {_cm(r)}, predicted {_cm(p)}, previous {_cm(v)} cm "
                  f"(random/predicted x{_ratio(r, p):.1f}, predicted/previous "
                  f"x{_ratio(p, v):.2f}); frames off the path (wrist error > "
                  f"{_cm(OFF_PATH_M)} cm): " + ", ".join(
                      f"{start} {100 * s.off_path('trajectory', 'asynchronous', label):.1f}%"
                      for start, label in (("random", "paper@random"),
                                           ("predicted", "paper@predicted"),
                                           ("previous", "paper@previous"))))
    out.append(Finding(6, _CLAIMS[6], _verdict(oks), "; ".join(ev)))
    return out


def _fmt_cm(x: float) -> str:
    return "∞" if math.isinf(x) else f"{100 * x:.3f}"


def compact_error_table(rows: Sequence[Row], experiment: str,
                        agents: Sequence[str]) -> list[str]:
    """Markdown table: per clock case and method@start, median / p90 per agent (cm)."""
    lines = summarise([r for r in rows if r.experiment == experiment and r.agent in agents])
    if not lines:
        return []
    by = {(sl.clock_case, sl.label, sl.agent): sl for sl in lines}
    keys = list(dict.fromkeys((sl.clock_case, sl.label) for sl in lines))
    head = " | ".join(f"{a} median | {a} p90" for a in agents)
    out = [f"| clock case | method@start | {head} | CRLB median ({', '.join(agents)}) |",
           "|---|---|" + "---:|---:|" * len(agents) + "---:|"]
    for case, label in keys:
        cells = []
        bounds = []
        for a in agents:
            sl = by.get((case, label, a))
            cells += ([_fmt_cm(sl.median_m), _fmt_cm(sl.p90_m)] if sl else ["", ""])
            bounds.append(_fmt_cm(sl.crlb_median_m) if sl else "")
        out.append(f"| {case} | {label} | " + " | ".join(cells) + f" | {' / '.join(bounds)} |")
    return out


def iterations_table(rows: Sequence[Row], experiment: str = "iterations") -> list[str]:
    """Markdown table: iterations per clock case and method@start (one row per frame).

    Medians and 90th percentiles count frames that did not converge as infinite.
    """
    frames = [r for r in rows if r.experiment == experiment and r.agent == rows_first_agent(
        rows, experiment)]
    if not frames:
        return []
    out = ["| clock case | method@start | frames | converged | iterations median | "
           "iterations p90 |", "|---|---|---:|---:|---:|---:|"]
    for (_, case, label, _), group in group_rows(frames).items():
        its = [float(r.iterations) if r.converged else math.nan for r in group]
        med, p90 = percentile(its, 50), percentile(its, 90)
        conv = sum(r.converged for r in group) / len(group)
        out.append(f"| {case} | {label} | {len(group)} | {100 * conv:.1f}% | "
                   f"{'∞' if math.isinf(med) else f'{med:.0f}'} | "
                   f"{'∞' if math.isinf(p90) else f'{p90:.0f}'} |")
    return out


def large_error_table(rows: Sequence[Row], experiment: str = "arm",
                      threshold_m: float = OFF_PATH_M) -> list[str]:
    """Markdown table: share of trials with an error above ``threshold_m`` per agent,
    and the share that did so although the solver reported convergence (wrong minimum)."""
    sel = [r for r in rows if r.experiment == experiment]
    if not sel:
        return []
    agents = list(dict.fromkeys(r.agent for r in sel))[:2]
    lim = f"{100 * threshold_m:g} cm"
    head = " | ".join(f"{a} > {lim}" for a in agents)
    out = [f"| clock case | method@start | {head} | {agents[-1]} > {lim} and converged |",
           "|---|---|" + "---:|" * (len(agents) + 1)]
    groups = group_rows(sel)
    keys = list(dict.fromkeys((k[1], k[2]) for k in groups))
    for case, label in keys:
        cells = []
        for a in agents:
            g = groups.get((experiment, case, label, a), [])
            cells.append(f"{100 * sum(not r.error_m <= threshold_m for r in g) / len(g):.1f}%"
                         if g else "")
        g = groups.get((experiment, case, label, agents[-1]), [])
        wrong = sum(r.converged and not r.error_m <= threshold_m for r in g)
        cells.append(f"{100 * wrong / len(g):.1f}%" if g else "")
        out.append(f"| {case} | {label} | " + " | ".join(cells) + " |")
    return out


def rows_first_agent(rows: Sequence[Row], experiment: str) -> str:
    """The first agent named in an experiment's rows (iterations are per frame)."""
    return next((r.agent for r in rows if r.experiment == experiment), "")


def render_markdown(rows: Sequence[Row], header: str = "") -> str:
    """``summary.md``: the per-group table (cm) and the findings with their evidence."""
    lines = [f"# Experiment summary\n\n{header}".rstrip() + "\n"]
    for title, exp, agents in (
        ("Paper arm, Monte Carlo (Figs. 2, 3)", "arm", ("elbow", "wrist")),
        ("Full body, partial group synchronous", "full_body", ("left_elbow", "left_wrist")),
        ("Trajectory (Fig. 4)", "trajectory", ("elbow", "wrist")),
        ("Trajectory, iterations experiment", "iterations", ("elbow", "wrist")),
    ):
        table = compact_error_table(rows, exp, agents)
        if table:
            lines += [f"## {title}: position error (cm)\n", *table, ""]
    table = iterations_table(rows)
    if table:
        lines += ["## Iterations to convergence (trajectory, per frame)\n", *table, ""]
    table = large_error_table(rows)
    if table:
        lines += [f"## Large errors, paper arm (share of trials above {100 * OFF_PATH_M:g} cm)\n",
                  *table, ""]
    lines.append("## Position error per method and case (cm)\n")
    lines.append("| experiment | clock case | method@start | agent | n | median | p90 | "
                 "failed | CRLB median | iterations (median) | converged |")
    lines.append("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for sl in summarise(rows):
        if sl.experiment == "full_body" and sl.agent not in ("left_elbow", "left_wrist"):
            continue
        lines.append(
            f"| {sl.experiment} | {sl.clock_case} | {sl.label} | {sl.agent} | {sl.n} | "
            f"{_fmt_cm(sl.median_m)} | {_fmt_cm(sl.p90_m)} | {100 * sl.failed:.1f}% | "
            f"{_fmt_cm(sl.crlb_median_m)} | {sl.iterations_median:.0f} | "
            f"{100 * sl.converged:.0f}% |"
        )
    lines.append("\n## The paper's findings\n")
    for f in findings(rows):
        lines.append(f"{f.number}. **{f.claim}** — {f.verdict}. {f.evidence}")
    return "\n".join(lines) + "\n"
