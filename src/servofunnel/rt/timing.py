"""Per-cycle timing of a real-time run and a ``cyclictest``-like summary.

The loops record raw monotonic timestamps (``time.perf_counter_ns``, relative to the
start of the run) into preallocated arrays; everything derived (lateness, period error,
percentiles, histogram, missed deadlines) is computed after the run by the functions
here, so nothing inside the loop allocates or prints.

Quantities (all in microseconds in the summaries):

* **compute** - from the return of ``recv`` with the measurement to the end of the
  safety layer, i.e. the moment the reply is packed: parsing (and, authenticated, the tag
  check), the status bits, the safety checks and the controller's ``step``;
* **latency** - receive-to-send: from the return of ``recv`` with the measurement to the
  return of ``send`` with the command;
* **lateness** - how late a cycle started against its ideal instant ``T0 + k dt``
  (self-clocked: the wake-up after the absolute deadline; bench-clocked: the arrival of
  measurement ``k`` against the earliest arrival pattern ``min_j(arrival_j - j dt)``,
  i.e. network plus bench jitter; always >= 0 in that case);
* **period error** - ``(start_k - start_{k-1}) - dt (k - k_prev)``;
* a cycle **misses its deadline** when its command is sent after the ideal start of the
  next cycle, ``T0 + (k + 1) dt``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "HIST_EDGES_US",
    "TimingArrays",
    "format_summary",
    "histogram",
    "summarize",
    "timing_report",
]

HIST_EDGES_US: tuple[float, ...] = (0, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000)
"""Histogram bin edges in microseconds (the last bin is open: ``>= 10 ms``)."""


class TimingArrays:
    """Preallocated per-cycle timestamps (int64 ns since the start of the run).

    Parameters
    ----------
    n : int
        Capacity in cycles (>= 1).

    Attributes
    ----------
    seq : numpy.ndarray of int64
        Sample index of each cycle.
    start, recv, compute_end, send : numpy.ndarray of int64
        Cycle start (deadline wake-up or measurement arrival), measurement receipt, end of
        the controller computation, return of ``send``.
    count : int
        Cycles recorded.
    """

    FIELDS = ("seq", "start", "recv", "compute_end", "send")

    def __init__(self, n: int):
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"n: must be an integer >= 1 (cycles), got {n!r}")
        self.n = int(n)
        for f in self.FIELDS:
            setattr(self, f, np.zeros(self.n, dtype=np.int64))
        self.count = 0


def summarize(values_us: np.ndarray) -> dict[str, float]:
    """Min, median, p99, p99.9, max, mean and count of a sample.

    Parameters
    ----------
    values_us : array_like
        Values in microseconds; NaNs are ignored.

    Returns
    -------
    dict
        ``n, min, median, p99, p999, max, mean`` (NaN for an empty sample).
    """
    v = np.asarray(values_us, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {
            "n": 0,
            **{k: float("nan") for k in ("min", "median", "p99", "p999", "max", "mean")},
        }
    p = np.percentile(v, [50, 99, 99.9])
    return {
        "n": int(v.size),
        "min": float(v.min()),
        "median": float(p[0]),
        "p99": float(p[1]),
        "p999": float(p[2]),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def histogram(values_us: np.ndarray, edges: tuple[float, ...] = HIST_EDGES_US) -> list[int]:
    """Counts per bin ``[edges[i], edges[i+1])``, the last bin open to the right.

    Parameters
    ----------
    values_us : array_like
        Values in microseconds (NaNs ignored; values below ``edges[0]`` go to bin 0).
    edges : tuple of float
        Increasing bin edges.

    Returns
    -------
    list of int
        ``len(edges)`` counts.
    """
    v = np.asarray(values_us, dtype=float)
    v = v[np.isfinite(v)]
    idx = np.clip(
        np.searchsorted(np.asarray(edges, dtype=float), v, side="right") - 1, 0, len(edges) - 1
    )
    return [int(c) for c in np.bincount(idx, minlength=len(edges))]


def timing_report(ta: TimingArrays, dt: float, *, self_clocked: bool) -> dict[str, np.ndarray]:
    """Derived per-cycle quantities in microseconds from raw timestamps.

    Parameters
    ----------
    ta : TimingArrays
        The recorded timestamps (first ``ta.count`` cycles are used).
    dt : float
        Sampling period in s.
    self_clocked : bool
        Whether ``start`` holds wake-ups after absolute deadlines ``k dt`` (self-clocked)
        or measurement arrivals (bench-clocked).

    Returns
    -------
    dict of numpy.ndarray
        ``compute_us``, ``latency_us``, ``lateness_us``, ``period_error_us`` and
        ``missed`` (bool) per cycle.
    """
    n = ta.count
    seq = ta.seq[:n].astype(float)
    start = ta.start[:n].astype(float)
    dt_ns = dt * 1e9
    compute = (ta.compute_end[:n] - ta.recv[:n]) / 1e3
    latency = (ta.send[:n] - ta.recv[:n]) / 1e3
    ideal = seq * dt_ns
    if not self_clocked and n:
        ideal = ideal + np.min(start - ideal)
    lateness = (start - ideal) / 1e3
    period = np.full(n, np.nan)
    if n > 1:
        period[1:] = (np.diff(start) - dt_ns * np.diff(seq)) / 1e3
    missed = ta.send[:n] > ideal + dt_ns
    return {
        "compute_us": compute,
        "latency_us": latency,
        "lateness_us": lateness,
        "period_error_us": period,
        "missed": missed,
    }


def format_summary(per_cycle: Mapping[str, np.ndarray], title: str = "timing") -> str:
    """A ``cyclictest``-like text table of the per-cycle quantities.

    Parameters
    ----------
    per_cycle : mapping
        Names ending in ``_us`` -> values in microseconds; an entry ``missed`` (bool) is
        counted.
    title : str
        First line.

    Returns
    -------
    str
        Lines ``name: min median p99 p99.9 max`` and a histogram row per quantity.
    """
    lines = [f"{title} (us)     n      min   median      p99    p99.9      max"]
    head = "histogram edges (us): " + " ".join(f"{e:g}" for e in HIST_EDGES_US) + "+"
    hist_lines = [head]
    for name, v in per_cycle.items():
        if not name.endswith("_us"):
            continue
        s = summarize(np.abs(v) if name == "period_error_us" else v)
        label = name[:-3] + (" |.|" if name == "period_error_us" else "")
        lines.append(
            f"  {label:18s} {s['n']:7d} {s['min']:8.1f} {s['median']:8.1f} {s['p99']:8.1f} "
            f"{s['p999']:8.1f} {s['max']:8.1f}"
        )
        hist_lines.append(
            f"  {label:18s} "
            + " ".join(str(c) for c in histogram(np.abs(v) if name == "period_error_us" else v))
        )
    if "missed" in per_cycle:
        lines.append(f"  missed deadlines: {int(np.sum(per_cycle['missed']))}")
    return "\n".join(lines + hist_lines) + "\n"
