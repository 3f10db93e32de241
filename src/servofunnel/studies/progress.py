"""A one-line progress bar with rate and ETA for studies (no dependency)."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Progress"]


class Progress:
    """A one-line progress bar with rate and ETA on stderr (no dependency).

    Parameters
    ----------
    total : int
        Runs to compute.
    done : int
        Runs already in the store (shown, not counted in the rate).
    stream : file-like, optional
        Where to write (default ``sys.stderr``); ``None`` disables output.
    min_interval : float
        Seconds between redraws.
    clock : callable
        Seconds, monotonic (default :func:`time.perf_counter`; tests pass a fake one).
    """

    def __init__(
        self, total: int, done: int = 0, stream: Any = sys.stderr, min_interval: float = 0.2,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.clock = clock
        self.total = int(total)
        self.skipped = int(done)
        self.count = 0
        self.failed = 0
        self.stream = stream
        self.min_interval = float(min_interval)
        self.t0 = clock()
        self._last = 0.0
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, n: int, failed: int = 0) -> None:
        """Count ``n`` finished runs (``failed`` of them failed) and redraw.

        Parameters
        ----------
        n : int
            Runs finished.
        failed : int
            Of these, runs with status ``error`` or ``invalid``.
        """
        self.count += n
        self.failed += failed
        now = self.clock()
        if now - self._last >= self.min_interval or self.count >= self.total:
            self._last = now
            self._draw(final=False)

    def line(self) -> str:
        """The current progress line.

        Returns
        -------
        str
        """
        el = self.clock() - self.t0
        rate = self.count / el if el > 0 else 0.0
        left = self.total - self.count
        eta = left / rate if rate > 0 else math.inf
        width = 24
        frac = self.count / self.total if self.total else 1.0
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        extra = f", {self.skipped} already done" if self.skipped else ""
        fail = f", {self.failed} failed" if self.failed else ""
        return (
            f"[{bar}] {self.count}/{self.total} runs{extra}{fail}  {rate:.1f} runs/s  "
            f"ETA {_fmt_time(eta)}  elapsed {_fmt_time(el)}"
        )

    def _draw(self, final: bool) -> None:
        if self.stream is None:
            return
        if self._tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
        elif final or self.count >= self.total:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final line."""
        if self.stream is not None and self._tty:
            self._draw(final=True)
        elif self.stream is not None and self.count < self.total:
            self._draw(final=True)


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = round(s)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"
