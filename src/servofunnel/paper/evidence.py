"""What the paper's findings are evaluated on: the runs by name, the finding type, and the
run-level measurements every criterion shares (controller type, rate, exit time, windows).

Pure functions of results, like the findings themselves (:mod:`servofunnel.paper.findings`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servofunnel.sim.metrics import time_outside
from servofunnel.sim.results import Result

__all__ = [
    "COMBINED_RUNS",
    "FALLBACK_FRACTION",
    "FB6_RUNS",
    "FB_RUNS",
    "FFW_RUNS",
    "LAG_WINDOW",
    "MOVED_FRACTION",
    "N_BATCHES",
    "PAPER_RUNS",
    "T_STAT",
    "Finding",
    "FindingsError",
    "controller_type",
    "count_step",
    "exit_time",
    "rate_of",
]


FFW_RUNS: tuple[str, ...] = tuple(f"ffw_P{i}_1kHz" for i in range(1, 6))
"""Feedforward only, online at 1 kHz, P_ffw1 ... P_ffw5."""
FB_RUNS: tuple[str, ...] = tuple(f"fb_P{i}_2kHz" for i in range(1, 6))
"""Feedback only at 2 kHz, P_fb1 ... P_fb5."""
FB6_RUNS: tuple[str, str] = ("fb_P6_1kHz", "fb_P6_2kHz")
"""Feedback only with the aggressive funnel P_fb6 at 1 kHz and 2 kHz."""
COMBINED_RUNS: tuple[str, str] = ("combined_P6_1kHz", "combined_P6_2kHz")
"""P_fb6 + P_ffw5: online feedforward at 1 kHz, lookup table at 2 kHz."""
PAPER_RUNS: tuple[str, ...] = FFW_RUNS + FB_RUNS + FB6_RUNS + COMBINED_RUNS
"""Every run of the paper (the paper's experiments); other shipped experiments go beyond it."""

FALLBACK_FRACTION = 0.1
"""F1: 'falls back towards zero speed' = mean measured speed over the last second of the run
below this fraction of the reference's final value, after having reached at least
:data:`MOVED_FRACTION` of it (so it fell back, rather than never moved)."""
MOVED_FRACTION = 0.25
"""F1: the run must first have reached this fraction of the final reference speed."""
T_STAT = 3.0
"""F3: 'clearly non-zero' steady-state error = |mean e| over the stationary window at least
this many standard errors, the standard error estimated by batch means over
:data:`N_BATCHES` equal blocks (robust against the correlation of the sampled noise)."""
N_BATCHES = 10
"""F3: number of blocks for the batch-means standard error of the stationary mean error."""
LAG_WINDOW = (1.0, 9.0)
"""F3: 'lags behind y_ref' = the mean error of every 1 s block in this part of the transient
(where the reference moves) is negative, i.e. y < y_ref throughout it."""


class FindingsError(ValueError):
    """A finding or table cell cannot be evaluated (a run is missing or lacks a signal)."""


@dataclass(frozen=True)
class Finding:
    """One finding of the paper, evaluated on the runs.

    Attributes
    ----------
    id : str
        Short identifier (``"F1"`` ... ``"F14"``).
    statement : str
        What the paper reports (restated from the paper's experiments).
    holds : bool
        Whether the runs show it, by the criterion in the finding's function.
    evidence : str
        The numbers the verdict rests on.
    runs : tuple of str
        The runs it was evaluated on.
    """

    id: str
    statement: str
    holds: bool
    evidence: str
    runs: tuple[str, ...] = field(default=())

    @property
    def verdict(self) -> str:
        """``"holds"`` or ``"does not hold"``."""
        return "holds" if self.holds else "does not hold"


# -- helpers -------------------------------------------------------------------------------


def _get(results: Mapping[str, Result], name: str) -> Result:
    try:
        return results[name]
    except KeyError:
        known = ", ".join(sorted(results)) or "none"
        raise FindingsError(f"results: run {name!r} missing (have: {known})") from None


def _signal(res: Result, name: str, run: str) -> np.ndarray:
    try:
        arr = np.asarray(res[name], dtype=float)
    except KeyError:
        raise FindingsError(
            f"run {run!r}: signal {name!r} missing (signals: {', '.join(res.names)})"
        ) from None
    return arr.reshape(len(res), -1)[:, 0]


def _config(res: Result) -> dict[str, Any]:
    cfg = res.meta.get("config")
    return cfg if isinstance(cfg, dict) else {}


def controller_type(res: Result) -> str:
    """``"feedforward"``, ``"feedback"`` or ``"combined"``, from the run's resolved config.

    Parameters
    ----------
    res : Result
        A run whose ``meta["config"]`` is the resolved experiment config.

    Returns
    -------
    str
        The controller structure of the run (``"unknown"`` without a config).
    """
    ctrl = _config(res).get("controller") or {}
    ffw, fb = ctrl.get("feedforward") is not None, ctrl.get("feedback") is not None
    if ffw and fb:
        return "combined"
    if ffw:
        return "feedforward"
    if fb:
        return "feedback"
    return "unknown"


def rate_of(res: Result) -> float:
    """The control rate of a run in Hz (``meta["rate"]`` or the config's ``rate``).

    Parameters
    ----------
    res : Result
        A run.

    Returns
    -------
    float
        The rate in Hz; without one in the metadata, ``1 / median(diff(t))`` of its
        samples (NaN for fewer than two samples).
    """
    r = res.meta.get("rate", _config(res).get("rate"))
    if r is None:
        dt = float(np.median(np.diff(res.t))) if len(res) > 1 else math.nan
        return 1.0 / dt
    return float(r)


def exit_time(res: Result) -> float | None:
    """When the measured error first left the funnel, or ``None`` if it never did.

    Parameters
    ----------
    res : Result
        A run.

    Returns
    -------
    float or None
        The earliest of the first ``left_funnel``/``diverged`` event and the first sample
        with ``|e| >= psi`` (if the run logs ``psi``).
    """
    times = [ev.t for ev in res.events if ev.kind in ("left_funnel", "diverged")]
    if "psi" in res.names and "e" in res.names and len(res):
        psi = np.asarray(res["psi"], dtype=float).reshape(len(res), -1)[:, 0]
        if np.all(psi > 0):
            t_out = time_outside(res.t, res["e"], psi)
            if t_out is not None:
                times.append(t_out)
    return float(min(times)) if times else None


def _end_time(res: Result) -> float:
    """How long the run kept the error in the funnel (its exit time, or its last sample)."""
    t = exit_time(res)
    return float(res.t[-1]) if t is None else t


def count_step(config: Mapping[str, Any]) -> float | None:
    """The velocity estimate's jump caused by one encoder count, in rad/s.

    One count in the sampled angle is a one-sample impulse ``2 pi / (counts_per_rev * dt)``
    of the finite-difference velocity; the low-pass filter passes the fraction ``b0`` of it
    in the same sample (``1 - exp(-2 pi f_c dt)`` for ``first_order``, the Butterworth
    ``b0`` for ``butter2``, 1 for ``none``).

    Parameters
    ----------
    config : mapping
        A resolved experiment config (``rate`` and ``bench``).

    Returns
    -------
    float or None
        The jump, or ``None`` if the bench has no encoder.
    """
    bench = config.get("bench") or {}
    if bench.get("sensor") != "encoder":
        return None
    dt = 1.0 / float(config["rate"])
    raw = 2.0 * math.pi / (float(bench["counts_per_rev"]) * dt)
    kind, fc = bench.get("filter"), float(bench.get("cutoff_hz", 0.0))
    if kind == "first_order":
        b0 = 1.0 - math.exp(-2.0 * math.pi * fc * dt)
    elif kind == "butter2":
        k = 1.0 / math.tan(math.pi * fc * dt)
        b0 = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    else:
        b0 = 1.0
    return b0 * raw


def _window(res: Result, a: float, b: float) -> np.ndarray:
    return (res.t >= a) & (res.t <= b)


def _stationary(res: Result) -> tuple[float, float]:
    w = res.meta.get("stationary") or _config(res).get("stationary") or (10.0, 15.0)
    return float(w[0]), float(w[1])


def _transient(res: Result) -> tuple[float, float]:
    w = res.meta.get("transient") or _config(res).get("transient") or (0.0, 10.0)
    return float(w[0]), float(w[1])


def _fmt_t(t: float | None) -> str:
    return "held" if t is None else f"left the funnel at t = {t:.2f} s"


def _num(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.3g}"


def _exit_detail(res: Result, name: str) -> str:
    """Funnel radius and the error's last one-sample jump at the exit."""
    t_out = exit_time(res)
    if t_out is None or "e" not in res.names or "psi" not in res.names:
        return ""
    e, psi = _signal(res, "e", name), _signal(res, "psi", name)
    k = int(np.searchsorted(res.t, t_out))
    k = min(max(k, 1), len(res) - 1)
    return (
        f"at the exit psi = {psi[k]:.3f}, |e| = {abs(e[k]):.3f}, "
        f"one-sample jump of e = {abs(e[k] - e[k - 1]):.3f} rad/s"
    )


