"""A small progress bar on stderr (no dependency).

On a terminal it redraws one line at most ten times a second; elsewhere (logs, CI,
tests) it prints a line at every tenth of the work so the output stays short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Counts ``total`` units of work labelled ``label`` and shows the bar on ``stream``."""

    def __init__(
        self, label: str, total: int, stream: TextIO | None = None, enabled: bool = True,
        width: int = 30,
    ) -> None:
        if total < 0:
            raise ValueError(f"progress total {total} must be >= 0")
        self.label = label
        self.total = total
        self.done = 0
        self._stream = sys.stderr if stream is None else stream
        self._enabled = enabled
        self._width = width
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._start = time.monotonic()
        self._last_draw = -1.0
        self._last_decile = -1
        self._closed = False

    def update(self, n: int = 1) -> None:
        """Record ``n`` more units done and redraw if due."""
        self.done = min(self.total, self.done + n)
        if not self._enabled:
            return
        if self._tty:
            now = time.monotonic()
            if now - self._last_draw >= 0.1 or self.done == self.total:
                self._last_draw = now
                self._stream.write("\r" + self.render())
                self._stream.flush()
        else:
            decile = (10 * self.done) // self.total if self.total else 10
            if decile > self._last_decile:
                self._last_decile = decile
                self._stream.write(self.render() + "\n")
                self._stream.flush()

    def render(self) -> str:
        """The bar as text: label, bar, percentage, count, elapsed and remaining time."""
        frac = self.done / self.total if self.total else 1.0
        filled = round(frac * self._width)
        elapsed = time.monotonic() - self._start
        eta = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
        eta_text = f"{eta:5.0f}s" if eta == eta else "    ?s"
        return (
            f"{self.label:<28} [{'#' * filled}{'.' * (self._width - filled)}] "
            f"{100 * frac:5.1f}% {self.done}/{self.total} {elapsed:5.0f}s elapsed, "
            f"{eta_text} left"
        )

    def close(self) -> None:
        """Finish the line on a terminal."""
        if self._closed:
            return
        self._closed = True
        if self._enabled and self._tty:
            self._stream.write("\n")
            self._stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
