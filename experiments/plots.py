"""PNG figures from the rows (matplotlib is the optional ``plots`` extra, imported lazily).

Every figure is drawn only from the rows it needs; a figure whose rows are absent is
skipped. Errors are in centimetres on a log axis (random starts range over decades).
A CDF that stops below 1 has failed solves (non-finite estimates) in its sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments import ExperimentError, config
from experiments.records import Row
from experiments.report import group_rows
from experiments.stats import ecdf

#: Colours of the clock cases, after the paper's Fig. 2 (black, green, yellow).
CASE_COLOURS = {"synchronous": "black", "group": "tab:green", "asynchronous": "goldenrod",
                "partial": "tab:purple"}
#: Line style of each method@start.
STYLES: dict[str, dict[str, Any]] = {
    "ml@own": {"color": "black", "linestyle": "-", "label": "ML"},
    "paper@random": {"color": "tab:orange", "linestyle": "--", "label": "paper TS, random start"},
    "paper@true": {"color": "tab:blue", "linestyle": "-", "label": "paper TS, true start"},
    "paper_converged@true": {"color": "tab:blue", "linestyle": ":",
                             "label": "paper TS, true start, iterated to convergence"},
    "paper@predicted": {"color": "tab:green", "linestyle": "--",
                        "label": "paper TS, predicted start"},
    "paper@previous": {"color": "tab:olive", "linestyle": ":",
                       "label": "paper TS, previous estimate"},
    "production@random": {"color": "tab:red", "linestyle": "-.",
                          "label": "production, random start"},
    "production_local@random": {"color": "navy", "linestyle": (0, (5, 2, 1, 2)),
                                "label": "production without re-init., random start"},
    "production@own": {"color": "tab:purple", "linestyle": ":",
                       "label": "production, own cold start"},
    "production@true": {"color": "tab:cyan", "linestyle": "-.",
                        "label": "production, true start"},
    "production@predicted": {"color": "tab:pink", "linestyle": "-.",
                              "label": "production, predicted start"},
    "production@previous": {"color": "tab:brown", "linestyle": ":",
                            "label": "production, previous estimate"},
}
CRLB_STYLE: dict[str, Any] = {"color": "grey", "linestyle": (0, (1, 1)), "linewidth": 2.0,
                              "label": "CRLB (RMSE bound)"}


def _pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend.

    Raises:
        ExperimentError: matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ExperimentError(
            "plots need matplotlib, which is not installed: install the optional extra "
            "with `pip install 'uwb-gateway[plots]'` (the CSV and summary were written "
            "without it)"
        ) from exc
    return plt


def _cdf(ax: Any, values: Sequence[float], **style: Any) -> None:
    x, y = ecdf(values)
    if x.size:
        ax.step(100.0 * x, y, where="post", **style)


def _style_cdf_axes(ax: Any, title: str) -> None:
    ax.set_xscale("log")
    ax.set_xlim(0.05, 100.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("position error (cm)")
    ax.set_ylabel("CDF")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)


def _error_panel(
    ax: Any, groups: dict[tuple[str, str, str, str], list[Row]], exp: str, case: str,
    agent: str, labels: Sequence[str], title: str,
) -> bool:
    drawn = False
    bound: list[float] | None = None
    for label in labels:
        rows = groups.get((exp, case, label, agent))
        if not rows:
            continue
        _cdf(ax, [r.error_m for r in rows], **STYLES[label])
        bound = [r.crlb_m for r in rows]
        drawn = True
    if bound is not None:
        _cdf(ax, bound, **CRLB_STYLE)
    _style_cdf_axes(ax, title)
    return drawn


def _legend_below(fig: Any, ax: Any, ncol: int) -> None:
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=ncol,
               fontsize=9, frameon=False)


def _save(fig: Any, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot write plot: {exc.strerror or exc}") from exc
    finally:
        fig.clf()
    return path


def plot_fig2(rows: Sequence[Row], out: Path) -> list[Path]:
    """Fig. 2 two ways: paper style (ML vs TS, colours by case) and per case with all methods.

    Also the full body's partial group synchronous case when its rows are present.
    """
    plt = _pyplot()
    g = group_rows(rows)
    written = []
    # Fig. 2 needs all three clock cases (a fig3-only run has the asynchronous one only)
    if all(("arm", case, "paper@random", "wrist") in g for case in config.ARM_CASES):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
        for ax, agent, title in zip(axes, ("elbow", "wrist"), ("(a) Elbow", "(b) Wrist"),
                                    strict=True):
            for case in config.ARM_CASES:
                for label, ls in (("ml@own", "-"), ("paper@random", "--")):
                    r = g.get(("arm", case, label, agent))
                    if r:
                        name = "ML" if label == "ml@own" else "TS, random start, ≤100 it."
                        _cdf(ax, [x.error_m for x in r], color=CASE_COLOURS[case],
                             linestyle=ls, label=f"{name}, {case}")
            _style_cdf_axes(ax, title)
        axes[1].legend(fontsize=7, loc="lower right")
        fig.suptitle("Fig. 2 (paper style): ML vs the paper's TS, paper arm", fontsize=11)
        fig.tight_layout()
        written.append(_save(fig, out / "fig2_paper_style.png"))
        plt.close(fig)

        labels: tuple[str, ...] = ("ml@own", "paper@random", "production@random",
                                   "production_local@random", "production@own")
        fig, axes = plt.subplots(2, 3, figsize=(14, 8), sharey=True)
        for i, agent in enumerate(("elbow", "wrist")):
            for k, case in enumerate(config.ARM_CASES):
                _error_panel(axes[i, k], g, "arm", case, agent, labels, f"{agent}, {case}")
        fig.suptitle("Fig. 2 with the production solver and the CRLB, paper arm", fontsize=11)
        fig.tight_layout()
        _legend_below(fig, axes[0, 0], ncol=3)
        written.append(_save(fig, out / "fig2.png"))
        plt.close(fig)

    if any(k[0] == "full_body" for k in g):
        labels = ("ml@own", "paper@random", "production@random", "production@own")
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), sharey=True)
        for ax, agent in zip(axes, ("left_elbow", "left_wrist"), strict=True):
            _error_panel(ax, g, "full_body", config.FULL_BODY_CASE, agent, labels,
                         f"full body, partial group synchronous: {agent}")
        fig.tight_layout()
        _legend_below(fig, axes[0], ncol=3)
        written.append(_save(fig, out / "fig2_partial.png"))
        plt.close(fig)
    return written


def plot_fig3(rows: Sequence[Row], out: Path) -> list[Path]:
    """Fig. 3: asynchronous wrist, true vs random start (paper TS and production), ML, CRLB."""
    g = group_rows(rows)
    if ("arm", "asynchronous", "paper@true", "wrist") not in g:
        return []
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.6))
    _error_panel(ax, g, "arm", "asynchronous", "wrist",
                 ("paper@true", "paper_converged@true", "paper@random", "production@true",
                  "production@random", "production_local@random", "ml@own"),
                 "Fig. 3: asynchronous wrist, ≤100 iterations, true vs random start")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = _save(fig, out / "fig3.png")
    plt.close(fig)
    return [path]


def plot_fig4(rows: Sequence[Row], out: Path) -> list[Path]:
    """Fig. 4: the wrist path (x–y, truth every 4th frame as in the paper) with every
    frame's estimate per start, and the wrist error over time (run 0)."""
    wrist = [r for r in rows if r.experiment == "trajectory" and r.agent == "wrist"
             and r.trial == 0]
    if not wrist:
        return []
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    truth = sorted({(r.step, r.true_x_m, r.true_y_m) for r in wrist})
    tx = np.array([t[1] for t in truth]) * 100
    ty = np.array([t[2] for t in truth]) * 100
    for ax, method in zip(axes[:2], ("paper", "production"), strict=True):
        ax.plot(tx, ty, color="0.6", linewidth=1.0)
        ax.plot(tx[::4], ty[::4], "s", mfc="none", color="black", markersize=6,
                label="true wrist (every 4th frame)")
        for start, marker in (("predicted", "o"), ("previous", "+"), ("random", "x")):
            est = sorted((r.step, r.est_x_m, r.est_y_m) for r in wrist
                         if r.method == method and r.start == start)
            if not est:
                continue
            # every frame, so the off-path frames of a random start are all visible
            ex = np.array([e[1] for e in est]) * 100
            ey = np.array([e[2] for e in est]) * 100
            style = STYLES[f"{method}@{start}"]
            ax.plot(ex, ey, marker, color=style["color"], markersize=4, linestyle="none",
                    label=f"{style['label']} (every frame)")
        ax.set_xlim(tx.min() - 15, tx.max() + 15)
        ax.set_ylim(ty.max() + 15, ty.min() - 15)  # y points down the torso
        ax.set_aspect("equal")
        ax.set_xlabel("x (cm, to the body's left)")
        ax.set_ylabel("y (cm, down the torso)")
        ax.set_title(f"{method}: wrist estimates, asynchronous", fontsize=10)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13))
        ax.grid(True, alpha=0.3)
    ax = axes[2]
    for method in ("paper", "production"):
        for start in ("random", "predicted", "previous"):
            series = sorted((r.time_s, r.error_m) for r in wrist
                            if r.method == method and r.start == start)
            if series:
                ax.plot([e[0] for e in series], [100 * e[1] for e in series],
                        **STYLES[f"{method}@{start}"])
    bound = sorted({(r.time_s, r.crlb_m) for r in wrist})
    ax.plot([b[0] for b in bound], [100 * b[1] for b in bound], **CRLB_STYLE)
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("wrist position error (cm)")
    ax.set_title("wrist error along the trajectory (run 0)", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = _save(fig, out / "fig4.png")
    plt.close(fig)
    return [path]


def plot_iterations(rows: Sequence[Row], out: Path) -> list[Path]:
    """CDF of iterations to convergence per method, clock case and start.

    One row per solve (the elbow's row; iterations are per frame). A solve that did
    not converge within the cap counts as never converging, so its curve ends below 1.
    """
    it = [r for r in rows if r.experiment == "iterations" and r.agent == "elbow"]
    if not it:
        return []
    plt = _pyplot()
    g = group_rows(it)
    most = max(r.iterations for r in it)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6), sharey=True)
    for ax, case in zip(axes, config.ARM_CASES, strict=True):
        for label, style in STYLES.items():
            group = g.get(("iterations", case, label, "elbow"))
            if not group:
                continue
            vals = [float(r.iterations) if r.converged else float("nan") for r in group]
            x, y = ecdf(vals)
            if x.size:
                ax.step(x, y, where="post", **style)
            else:
                ax.plot([], [], **style)
        ax.set_xscale("log")
        ax.set_xlim(0.8, most * 1.5)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("iterations to convergence (curve below 1: rest not converged)")
        ax.set_title(f"trajectory, {case}", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("CDF (frames converged)")
    fig.tight_layout()
    _legend_below(fig, axes[0], ncol=4)
    path = _save(fig, out / "iterations.png")
    plt.close(fig)
    return [path]


def plot_all(rows: Sequence[Row], out: Path) -> list[Path]:
    """Every figure the rows allow, into ``out``; returns the files written.

    Raises:
        ExperimentError: matplotlib is missing or a file cannot be written.
    """
    written: list[Path] = []
    for fn in (plot_fig2, plot_fig3, plot_fig4, plot_iterations):
        written += fn(rows, out)
    return written
