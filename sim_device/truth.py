"""Reading a ``--truth`` file back: the start line, the rounds and the events.

The file is JSON lines (see ``docs/sim.md``): one ``{"event": "start", ...}`` line, then
one line per ranging round and ``{"event": ...}`` lines for reboots and unplugs. A file
that the simulator is still writing may end in a partial line; :func:`load_truth`
ignores an unterminated last line so it can be polled while a run goes on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim_device.errors import SimError


@dataclass
class Truth:
    """A parsed truth file: ``start`` (the first line), ``rounds`` and ``events`` in order."""

    start: dict[str, Any]
    rounds: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    def by_key(self) -> dict[tuple[int, int], dict[str, Any]]:
        """Rounds keyed by (boot, seq), the key that matches decoded frames.

        Count ``DecodedFrame.reboot`` flags to know a decoded frame's boot.
        """
        return {(r["boot"], r["seq"]): r for r in self.rounds}


def load_truth(path: str | Path) -> Truth:
    """Parse a truth file.

    Raises:
        SimError: the file cannot be read, a complete line is not JSON, or the first
            line is not the ``start`` record (file and line named).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SimError(f"{p}: cannot read truth file: {exc.strerror or exc}") from exc
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # still being written: the last line is incomplete
    truth: Truth | None = None
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SimError(f"{p}:{lineno}: not valid JSON: {exc.msg}") from exc
        if truth is None:
            if not isinstance(rec, dict) or rec.get("event") != "start":
                raise SimError(f"{p}:{lineno}: the first line must be the start record")
            truth = Truth(start=rec)
        elif "event" in rec:
            truth.events.append(rec)
        else:
            truth.rounds.append(rec)
    if truth is None:
        raise SimError(f"{p}: no start record (empty truth file)")
    return truth
