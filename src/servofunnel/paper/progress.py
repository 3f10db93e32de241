"""A minimal, thread-safe progress bar for the reproduction's runs."""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """A minimal progress bar on a text stream (thread safe).

    Parameters
    ----------
    total : int
        Number of steps, ``>= 0``.
    label : str
        Text in front of the bar.
    stream : text stream, optional
        Where to draw (default ``sys.stderr``). On a terminal the bar is redrawn in place;
        otherwise a line is written at 0, 25, 50, 75 and 100 %.
    enabled : bool
        ``False`` draws nothing.
    """

    def __init__(self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True):
        if total < 0:
            raise ValueError(f"total: must be >= 0, got {total}")
        self.total, self.label, self.n = int(total), label, 0
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._last = -1.0
        self._quarter = -1
        self._lock = threading.Lock()
        self._draw(force=True)

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = self.n / self.total if self.total else 1.0
        text = (
            f"{self.label} [{'#' * int(28 * frac):<28s}] {self.n}/{self.total} "
            f"{now - self._t0:5.1f} s"
        )
        if self.tty:
            if force or now - self._last >= 0.1 or self.n == self.total:
                self.stream.write("\r" + text)
                self.stream.flush()
                self._last = now
        else:
            q = int(4 * frac)
            if q != self._quarter:
                self.stream.write(text + "\n")
                self.stream.flush()
                self._quarter = q

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` steps.

        Parameters
        ----------
        n : int
            Steps done since the last update.
        """
        with self._lock:
            self.n = min(self.total, self.n + n)
            self._draw()

    def close(self) -> None:
        """Finish the bar (a newline on a terminal)."""
        with self._lock:
            self.n = self.total
            self._draw(force=True)
            if self.enabled and self.tty:
                self.stream.write("\n")
                self.stream.flush()
