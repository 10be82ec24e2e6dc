"""A plain-text progress bar for long work on the command line (stderr, no dependencies)."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """``bar = ProgressBar("rendering", total, unit="positions"); bar(done, total)`` updates the line."""

    def __init__(self, label: str, total: int, unit: str = "", stream=None, width: int = 30):
        self.label, self.total, self.unit, self.width = label, max(1, int(total)), unit, width
        self.stream = sys.stderr if stream is None else stream
        self._t0 = time.monotonic()
        self._last = -1.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, done: int, total: int | None = None) -> None:
        if total:
            self.total = max(1, int(total))
        now = time.monotonic()
        final = done >= self.total
        if not final and now - self._last < (0.1 if self._tty else 2.0):
            return
        self._last = now
        frac = min(1.0, done / self.total)
        filled = int(round(frac * self.width))
        elapsed = now - self._t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        text = (f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} {self.unit}"
                f" {elapsed:5.1f} s" + ("" if final else f", ~{eta:.0f} s left"))
        if self._tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
