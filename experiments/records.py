"""One CSV row per frame, agent and method: the raw output every table and plot uses."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

from experiments import ExperimentError


@dataclass(frozen=True)
class Row:
    """The outcome of one solve for one agent.

    Attributes:
        experiment: ``arm`` (Figs. 2, 3), ``full_body`` (partial case), ``trajectory``
            (Fig. 4) or ``iterations``.
        body: body name.
        clock_case: ``synchronous``, ``group``, ``partial`` or ``asynchronous``.
        trial: Monte-Carlo trial index, or trajectory run index.
        step: frame index within a trajectory run (0 for Monte-Carlo trials).
        time_s: frame time within a trajectory run, s (0 for Monte-Carlo trials).
        method: solver name (``ml``, ``paper``, ``production``).
        start: initial guess: ``random``, ``true``, ``predicted``, ``previous`` or
            ``own`` (the solver's own cold start: ``initial=None``).
        agent: agent name.
        error_m: Euclidean position error ‖Â − A‖, m; NaN when the solve failed.
        crlb_m: the CRLB on the RMSE of this agent's position at the true pose, m.
        iterations: iterations the solver reported.
        converged: the solver's own convergence flag.
        valid: the solver's own validity flag for this agent.
        status: the solver's status string.
        true_x_m, true_y_m, true_z_m: true position, m.
        est_x_m, est_y_m, est_z_m: estimated position, m (NaN when failed).
    """

    experiment: str
    body: str
    clock_case: str
    trial: int
    step: int
    time_s: float
    method: str
    start: str
    agent: str
    error_m: float
    crlb_m: float
    iterations: int
    converged: bool
    valid: bool
    status: str
    true_x_m: float
    true_y_m: float
    true_z_m: float
    est_x_m: float
    est_y_m: float
    est_z_m: float

    @property
    def label(self) -> str:
        """``method@start``, e.g. ``paper@random``."""
        return f"{self.method}@{self.start}"


COLUMNS = tuple(f.name for f in fields(Row))
_INT = {"trial", "step", "iterations"}
_FLOAT = {"time_s", "error_m", "crlb_m", "true_x_m", "true_y_m", "true_z_m",
          "est_x_m", "est_y_m", "est_z_m"}


def _fmt(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def write_csv(path: Path, rows: Iterable[Row]) -> int:
    """Write ``rows`` with a header; returns the number of rows written.

    Raises:
        ExperimentError: the file cannot be written.
    """
    n = 0
    try:
        with path.open("w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(COLUMNS)
            for row in rows:
                writer.writerow([_fmt(v) for v in astuple(row)])
                n += 1
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot write CSV: {exc.strerror or exc}") from exc
    return n


def read_csv(path: Path) -> list[Row]:
    """Read a CSV written by :func:`write_csv`.

    Raises:
        ExperimentError: missing file, wrong header, or a malformed line (line named).
    """
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None or tuple(header) != COLUMNS:
                raise ExperimentError(f"{path}: header is not {','.join(COLUMNS)}")
            return [_parse(line, path, no) for no, line in enumerate(reader, start=2)]
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read CSV: {exc.strerror or exc}") from exc


def _parse(line: Sequence[str], path: Path, no: int) -> Row:
    if len(line) != len(COLUMNS):
        raise ExperimentError(f"{path}:{no}: {len(line)} fields, expected {len(COLUMNS)}")
    values: dict[str, object] = {}
    for name, text in zip(COLUMNS, line, strict=True):
        try:
            if name in _INT:
                values[name] = int(text)
            elif name in _FLOAT:
                values[name] = float(text)
            elif name in ("converged", "valid"):
                if text not in ("0", "1"):
                    raise ValueError(text)
                values[name] = text == "1"
            else:
                values[name] = text
        except ValueError as exc:
            raise ExperimentError(f"{path}:{no}: column {name}: bad value {text!r}") from exc
    return Row(**values)  # type: ignore[arg-type]
