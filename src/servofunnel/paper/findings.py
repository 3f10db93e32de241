"""The paper's findings and its qualitative comparison table, evaluated on run results.

Every function here is a pure function of a mapping ``name -> Result`` of the shipped
experiments (``ffw_P1_1kHz`` ... ``combined_P6_2kHz``, see
``servofunnel experiments``): no files, no clock, no plotting. Each finding returns a
:class:`Finding` whose ``holds`` is decided by a criterion stated in its docstring, and
whose ``evidence`` gives the numbers the verdict rests on. The only text written by hand
is the paper's own statements (:data:`PAPER_TABLE` and the ``statement`` of each finding,
quoted or restated from the paper's experiments).

The thresholds of the criteria are module constants, chosen before looking at the runs
from what the paper's sentence means, and documented where they are defined.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servofunnel.sim.metrics import time_outside
from servofunnel.sim.results import Result

__all__ = [
    "COMBINED_RUNS",
    "FB6_RUNS",
    "FB_FUNNELS",
    "FB_RUNS",
    "FFW_RUNS",
    "FINDINGS",
    "PAPER_RUNS",
    "PAPER_TABLE",
    "ROBUST_MIN",
    "ROBUST_SEEDS",
    "Cell",
    "Finding",
    "FindingsError",
    "RobustFinding",
    "compare_table",
    "controller_type",
    "count_step",
    "evaluate_findings",
    "exit_time",
    "finding_combined_best",
    "finding_combined_holds",
    "finding_fb6_alike",
    "finding_fb6_jumps_out",
    "finding_fb6_rates",
    "finding_fb_best_worst",
    "finding_fb_c_clusters",
    "finding_fb_tight_chatter",
    "finding_feedback_lag",
    "finding_ffw_best",
    "finding_ffw_no_friction",
    "finding_stationary_regimes",
    "finding_transient_energy",
    "finding_u_sum_constant",
    "required_runs",
    "robust",
    "robust_findings",
    "robust_from_findings",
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


@dataclass(frozen=True)
class Cell:
    """One cell of the paper's qualitative table rebuilt from the runs.

    Attributes
    ----------
    rate : str
        ``"2 kHz"`` or ``"1 kHz"``.
    column : str
        ``"feedforward only"``, ``"feedback only"`` or ``"combined"``.
    paper : str
        The paper's entry.
    observed : str
        What happened in the runs of this cell (statuses, exit times, stationary metrics).
    agreement : str
        ``"agrees"``, ``"disagrees"`` or ``"not testable"`` (with the reason in ``basis``).
    basis : str
        The criterion the agreement was decided by.
    runs : tuple of str
        The runs of this cell.
    """

    rate: str
    column: str
    paper: str
    observed: str
    agreement: str
    basis: str
    runs: tuple[str, ...] = field(default=())


PAPER_TABLE: dict[tuple[str, str], str] = {
    ("2 kHz", "feedforward only"): "access only via lookup table",
    ("2 kHz", "feedback only"): "stricter performance bounds possible compared to 1 kHz",
    ("2 kHz", "combined"): "robust application possible",
    ("1 kHz", "feedforward only"): "real-time computation possible",
    ("1 kHz", "feedback only"): "unstable for realistic performance bounds",
    ("1 kHz", "combined"): "robust application possible",
}
"""The paper's Table 'comparecontrollers' (verbatim entries)."""

TABLE_RATES: tuple[str, str] = ("2 kHz", "1 kHz")
TABLE_COLUMNS: tuple[str, str, str] = ("feedforward only", "feedback only", "combined")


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
    """The control rate of a run in Hz (``meta["rate"]`` or the config's ``rate``)."""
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


# -- the findings --------------------------------------------------------------------------


def finding_ffw_no_friction(results: Mapping[str, Result]) -> Finding:
    """F1: feedforward with ``f_fric = 0`` (P_ffw1) falls back towards zero speed.

    Criterion: the measured speed ``y`` of ``ffw_P1_1kHz`` reached at least
    :data:`MOVED_FRACTION` of the final reference speed, and its mean over the last second
    of the run is below :data:`FALLBACK_FRACTION` of it.

    Parameters
    ----------
    results : mapping of str to Result
        At least ``ffw_P1_1kHz``.

    Returns
    -------
    Finding
    """
    name = FFW_RUNS[0]
    res = _get(results, name)
    y, yref = _signal(res, "y", name), _signal(res, "y_ref", name)
    yf = float(yref[-1]) if abs(yref[-1]) > 0 else float(np.max(np.abs(yref)))
    k_peak = int(np.argmax(np.abs(y)))
    last = res.t >= res.t[-1] - 1.0
    y_end = float(np.mean(y[last]))
    moved = abs(y[k_peak]) >= MOVED_FRACTION * abs(yf)
    fell = abs(y_end) < FALLBACK_FRACTION * abs(yf)
    ev = (
        f"{name}: peak speed {y[k_peak]:.2f} rad/s at t = {res.t[k_peak]:.2f} s; mean speed over "
        "the "
        f"last second {y_end:.3f} rad/s = {100 * y_end / yf:.1f} % of y_ref = {yf:.2f} rad/s "
        f"(criterion: peak >= {100 * MOVED_FRACTION:.0f} %, end < {100 * FALLBACK_FRACTION:.0f} %)"
    )
    return Finding(
        "F1",
        "Feedforward only with f_fric = 0 (P_ffw1): the velocity falls back to zero "
        "(friction is not compensated).",
        bool(moved and fell),
        ev,
        (name,),
    )


def finding_ffw_best(results: Mapping[str, Result]) -> Finding:
    """F2: P_ffw5 tracks best of P_ffw1 ... P_ffw5.

    Criterion: ``ffw_P5_1kHz`` has the lowest ``e_sum_t + e_sum_s`` of the five
    feedforward-only runs (a NaN metric counts as worst).

    Parameters
    ----------
    results : mapping of str to Result
        At least the five ``ffw_P*_1kHz`` runs.

    Returns
    -------
    Finding
    """
    scores = {}
    for name in FFW_RUNS:
        m = _get(results, name).metrics()
        s = m["e_sum_t"] + m["e_sum_s"]
        scores[name] = s if math.isfinite(s) else math.inf
    best = min(scores, key=scores.__getitem__)
    ev = (
        "e_sum_t + e_sum_s: "
        + ", ".join(f"{n} {_num(v)}" for n, v in scores.items())
        + f"; best: {best}"
    )
    return Finding(
        "F2",
        "P_ffw5 (f_act = 0.08, f_fric = 0.16) tracks best of the feedforward-only runs.",
        best == FFW_RUNS[-1],
        ev,
        FFW_RUNS,
    )


def _batch_t(x: np.ndarray) -> tuple[float, float]:
    """Mean of ``x`` and its batch-means standard error."""
    blocks = np.array_split(x, N_BATCHES)
    means = np.array([b.mean() for b in blocks if b.size])
    sem = float(np.std(means, ddof=1) / math.sqrt(means.size)) if means.size > 1 else math.inf
    return float(np.mean(x)), sem


def finding_feedback_lag(results: Mapping[str, Result]) -> Finding:
    """F3: feedback only (P_fb1 ... P_fb5, 2 kHz) lags behind ``y_ref`` and keeps a
    steady-state error.

    Criterion, for every one of the five runs: (a) the mean error of each 1 s block in
    :data:`LAG_WINDOW` is negative (``y < y_ref`` while the reference rises); (b) the mean
    error over the stationary window is at least :data:`T_STAT` batch-means standard errors
    away from zero.

    Parameters
    ----------
    results : mapping of str to Result
        At least the five ``fb_P*_2kHz`` runs.

    Returns
    -------
    Finding
    """
    parts, ok = [], True
    for name in FB_RUNS:
        res = _get(results, name)
        e = _signal(res, "e", name)
        a, b = LAG_WINDOW
        edges = np.arange(a, b + 1e-9, 1.0)
        block_means = [
            float(np.mean(e[_window(res, lo, hi)]))
            for lo, hi in itertools.pairwise(edges)
            if np.any(_window(res, lo, hi))
        ]
        lag = bool(block_means) and max(block_means) < 0
        s0, s1 = _stationary(res)
        st = _window(res, s0, s1)
        if np.count_nonzero(st) >= 2 * N_BATCHES:
            mean_s, sem = _batch_t(e[st])
            steady = abs(mean_s) >= T_STAT * sem
            tstat = abs(mean_s) / sem if sem > 0 else math.inf
            sdesc = f"stationary mean e = {mean_s:.3f} rad/s ({tstat:.0f} standard errors)"
        else:
            steady, sdesc = False, "no stationary window (run ended early)"
        ok = ok and lag and steady
        parts.append(
            f"{name}: 1 s block means of e in [{a:g}, {b:g}] s between "
            f"{min(block_means, default=math.nan):.3f} "
            f"and {max(block_means, default=math.nan):.3f} rad/s ({'lags' if lag else 'no lag'}); "
            f"{sdesc}"
        )
    return Finding(
        "F3",
        "Feedback only (P_fb1 ... P_fb5 at 2 kHz): the output lags behind y_ref and a "
        "steady-state error remains after 10 s.",
        ok,
        "; ".join(parts),
        FB_RUNS,
    )


def finding_fb6_rates(results: Mapping[str, Result]) -> Finding:
    """F4: feedback only with P_fb6 fails at 1 kHz earlier than at 2 kHz.

    Criterion: both ``fb_P6_1kHz`` and ``fb_P6_2kHz`` leave the funnel, and the 1 kHz run
    leaves first. The paper: after about 5 s (1 kHz) and about 10 s (2 kHz).

    Parameters
    ----------
    results : mapping of str to Result
        At least ``fb_P6_1kHz`` and ``fb_P6_2kHz``.

    Returns
    -------
    Finding
    """
    r1, r2 = (_get(results, n) for n in FB6_RUNS)
    t1, t2 = exit_time(r1), exit_time(r2)
    holds = t1 is not None and t2 is not None and t1 < t2
    parts = []
    for name, res, t in ((FB6_RUNS[0], r1, t1), (FB6_RUNS[1], r2, t2)):
        d = _exit_detail(res, name)
        step = count_step(_config(res))
        s = f"{name}: {_fmt_t(t)}" + (f" ({d})" if d else "")
        if step is not None:
            s += f"; one encoder count moves the filtered velocity by {step:.3f} rad/s"
        parts.append(s)
    parts.append("paper: about 5 s at 1 kHz, about 10 s at 2 kHz")
    return Finding(
        "F4",
        "Feedback only with the aggressive funnel P_fb6 is unstable: it leaves the funnel "
        "after about 5 s at 1 kHz, about 10 s at 2 kHz (1 kHz fails first).",
        holds,
        "; ".join(parts),
        FB6_RUNS,
    )


def finding_combined_holds(results: Mapping[str, Result]) -> Finding:
    """F5: combined P_fb6 + P_ffw5 holds at both rates.

    Criterion: neither ``combined_P6_1kHz`` nor ``combined_P6_2kHz`` leaves the funnel, and
    both end with status ``"ok"``.

    Parameters
    ----------
    results : mapping of str to Result
        At least the two ``combined_P6_*`` runs.

    Returns
    -------
    Finding
    """
    parts, ok = [], True
    for name in COMBINED_RUNS:
        res = _get(results, name)
        t = exit_time(res)
        ok = ok and t is None and res.status == "ok"
        d = _exit_detail(res, name)
        step = count_step(_config(res))
        s = f"{name}: status {res.status}, {_fmt_t(t)}" + (f" ({d})" if d else "")
        if t is not None and step is not None:
            s += f"; one encoder count moves the filtered velocity by {step:.3f} rad/s"
        parts.append(s)
    return Finding(
        "F5",
        "Combined P_fb6 + P_ffw5 (online at 1 kHz, lookup table at 2 kHz) is stable at both "
        "rates: the error stays in the funnel.",
        ok,
        "; ".join(parts),
        COMBINED_RUNS,
    )


def finding_combined_best(results: Mapping[str, Result]) -> Finding:
    """F6: combined control has the lowest stationary variance and error of all runs.

    Criterion: every combined run has (a) a lower ``e_sum_s`` than every other run of the
    paper (:data:`PAPER_RUNS`; runs beyond the paper are not compared) and (b) a lower
    ``sigma2_u_s`` than every such run with feedback. Feedforward-only runs are left
    out of (b): their input is a function of time alone, so its stationary variance is zero
    by construction (the paper: "the feedforward control strategy has no variance").

    Parameters
    ----------
    results : mapping of str to Result
        The runs to compare (at least the two combined runs and one other).

    Returns
    -------
    Finding
    """
    for name in COMBINED_RUNS:
        _get(results, name)
    results = {n: r for n, r in results.items() if n in PAPER_RUNS}
    metrics = {n: r.metrics() for n, r in results.items()}
    kinds = {n: controller_type(r) for n, r in results.items()}

    def val(n: str, key: str) -> float:
        v = metrics[n][key]
        return v if math.isfinite(v) else math.inf

    others_e = [n for n in results if n not in COMBINED_RUNS]
    others_v = [n for n in others_e if kinds[n] in ("feedback", "combined")]
    if not others_e or not others_v:
        raise FindingsError(
            "results: F6 needs runs other than the combined ones, with feedback among them"
        )
    best_e = min(others_e, key=lambda n: val(n, "e_sum_s"))
    best_v = min(others_v, key=lambda n: val(n, "sigma2_u_s"))
    ok, parts = True, []
    for name in COMBINED_RUNS:
        ce, cv = val(name, "e_sum_s"), val(name, "sigma2_u_s")
        a, b = ce < val(best_e, "e_sum_s"), cv < val(best_v, "sigma2_u_s")
        ok = ok and a and b
        parts.append(
            f"{name}: e_sum_s {_num(ce)} ({'lowest' if a else 'not lowest'}), sigma2_u_s "
            f"{_num(cv)} "
            f"({'lowest' if b else 'not lowest'})"
        )
    parts.append(
        f"lowest other e_sum_s: {best_e} {_num(val(best_e, 'e_sum_s'))}; lowest sigma2_u_s of the "
        "other "
        f"runs with feedback: {best_v} {_num(val(best_v, 'sigma2_u_s'))}"
    )
    return Finding(
        "F6",
        "Combined control has the lowest stationary input variance and the lowest stationary "
        "tracking error of all runs (feedforward only: no variance, large error).",
        ok,
        "; ".join(parts),
        tuple(results),
    )


# -- further checkable statements of the paper (section 6) ---------------------------------

FB_FUNNELS: dict[str, tuple[float, float, float]] = {
    "fb_P1_2kHz": (5.0, 0.1, 0.3),
    "fb_P2_2kHz": (1.0, 0.1, 0.5),
    "fb_P3_2kHz": (3.0, 0.1, 0.5),
    "fb_P4_2kHz": (5.0, 0.1, 0.5),
    "fb_P5_2kHz": (8.0, 0.1, 0.5),
}
"""The paper's funnel parameters ``(s, q, c)`` of P_fb1 ... P_fb5 (its Table 'param_fb'),
used when a run's config does not carry them."""

CLOSE_FRACTION = 0.9
"""F8: 'comes very close to the boundary' = ``max |e| / psi`` after the first second at least
this fraction."""
SETTLE_TIME = 1.0
"""F8, F13: the first second (initial transient of the funnel controller) is left out."""
COMPARABLE_FACTOR = 1.5
"""F9: 'smaller or comparable tracking errors' = combined ``e_sum_t`` at most this factor
times the smallest ``e_sum_t`` of the feedback-only runs P_fb1 ... P_fb5."""
ALMOST_CONSTANT = 0.1
"""F10: 'almost constant' = ``(max - min) / mean`` of ``u_sum_t`` over P_fb1 ... P_fb5 at most
this (10 %)."""
ALIKE_FRACTION = 0.25
"""F12: 'the same tracking results' = the 0.25 s block means of ``e`` of the two P_fb6 runs
differ by at most this fraction of the funnel radius of the block."""
ALIKE_BLOCK = 0.25
"""F12: block length in s for comparing the two P_fb6 runs (removes sample noise)."""
JUMP_FRACTION = 0.25
"""F13: 'jumps out of the funnel between two time instances' = the error's change over the
last sample before the exit is at least this fraction of the funnel radius there (a crossing
by slow drift moves ``e`` by a tiny fraction of ``psi`` per sample)."""
ZERO_VARIANCE = 1e-12
"""F14: 'no variance in the control signal' = ``sigma2_u_s`` at most this times
``1 + mean(u^2)`` over the stationary window (rounding level)."""
WIDE_FACTOR = 2.0
"""F14: 'the stationary tracking errors vary in a large region' = the largest ``e_sum_s`` of
P_fb1 ... P_fb5 at least this factor times the smallest."""
ROBUST_SEEDS = 5
"""Noise seeds a finding is evaluated on to call it robust."""
ROBUST_MIN = 4
"""A finding holds robustly if it holds for at least this many of :data:`ROBUST_SEEDS` seeds
(for another number ``n`` of seeds: at least ``ROBUST_MIN / ROBUST_SEEDS`` of them)."""


def _funnel_of(res: Result, name: str) -> tuple[float, float, float]:
    fun = ((_config(res).get("controller") or {}).get("feedback") or {}).get("funnel") or {}
    if fun.get("type") == "exponential":
        return float(fun["s"]), float(fun["q"]), float(fun["c"])
    try:
        return FB_FUNNELS[name]
    except KeyError:
        raise FindingsError(f"run {name!r}: no exponential funnel in its config") from None


def _m(res: Result, key: str) -> float:
    v = res.metrics()[key]
    return v if math.isfinite(v) else math.inf


def _ratio_after(res: Result, name: str, t0: float) -> np.ndarray:
    """``|e| / psi`` from ``t0`` on."""
    e, psi = _signal(res, "e", name), _signal(res, "psi", name)
    w = res.t >= t0
    return np.abs(e[w]) / np.where(psi[w] > 0, psi[w], math.inf)


def _chatter(res: Result, name: str, t0: float) -> float:
    """Mean one-sample change ``|u_k - u_{k-1}|`` from ``t0`` on (input units)."""
    u = _signal(res, "u", name)[res.t >= t0]
    return float(np.mean(np.abs(np.diff(u)))) if u.size > 1 else math.nan


def finding_fb_best_worst(results: Mapping[str, Result]) -> Finding:
    """F7: of the feedback-only runs P_fb1 ... P_fb5, P_fb2 tracks best and P_fb5 worst.

    Criterion: ``fb_P2_2kHz`` has the lowest and ``fb_P5_2kHz`` the highest
    ``e_sum_t + e_sum_s`` of the five runs (a NaN metric counts as worst).

    Parameters
    ----------
    results : mapping of str to Result
        At least the five ``fb_P*_2kHz`` runs.

    Returns
    -------
    Finding
    """
    scores = {n: _m(_get(results, n), "e_sum_t") + _m(_get(results, n), "e_sum_s") for n in FB_RUNS}
    best = min(scores, key=scores.__getitem__)
    worst = max(scores, key=scores.__getitem__)
    ev = (
        "e_sum_t + e_sum_s: "
        + ", ".join(f"{n} {_num(v)}" for n, v in scores.items())
        + f"; best: {best}, worst: {worst}"
    )
    return Finding(
        "F7",
        "Feedback only: P_fb2 is the best and P_fb5 the worst of P_fb1 ... P_fb5.",
        best == FB_RUNS[1] and worst == FB_RUNS[4],
        ev,
        FB_RUNS,
    )


def finding_fb_tight_chatter(results: Mapping[str, Result]) -> Finding:
    """F8: for the tighter funnel (P_fb2 vs P_fb5) the error comes close to the boundary and
    the input chatters.

    Criterion, after the first :data:`SETTLE_TIME` s: (a) ``max |e| / psi`` of
    ``fb_P2_2kHz`` is at least :data:`CLOSE_FRACTION` and exceeds that of ``fb_P5_2kHz``;
    (b) the mean one-sample input change ``|u_k - u_{k-1}|`` of ``fb_P2_2kHz`` exceeds that
    of ``fb_P5_2kHz``.

    Parameters
    ----------
    results : mapping of str to Result
        At least ``fb_P2_2kHz`` and ``fb_P5_2kHz``.

    Returns
    -------
    Finding
    """
    tight, wide = FB_RUNS[1], FB_RUNS[4]
    rt, rw = _get(results, tight), _get(results, wide)
    close_t = float(np.max(_ratio_after(rt, tight, SETTLE_TIME), initial=0.0))
    close_w = float(np.max(_ratio_after(rw, wide, SETTLE_TIME), initial=0.0))
    ch_t, ch_w = _chatter(rt, tight, SETTLE_TIME), _chatter(rw, wide, SETTLE_TIME)
    close = close_t >= CLOSE_FRACTION and close_t > close_w
    chatters = math.isfinite(ch_t) and math.isfinite(ch_w) and ch_t > ch_w
    ev = (
        f"max |e|/psi after {SETTLE_TIME:g} s: {tight} {close_t:.3f}, {wide} {close_w:.3f} "
        f"(criterion: {tight} >= {CLOSE_FRACTION:g} and above {wide}); mean |u_k - u_k-1|: "
        f"{tight} {_num(ch_t)}, {wide} {_num(ch_w)} (criterion: {tight} larger)"
    )
    return Finding(
        "F8",
        "Feedback only: for the tighter funnel (P_fb2) the tracking error comes very close to "
        "the boundary, and the input chatters.",
        bool(close and chatters),
        ev,
        (tight, wide),
    )


def finding_transient_energy(results: Mapping[str, Result]) -> Finding:
    """F9: transient regime: feedforward only uses comparatively large input energy with
    medium errors, feedback only less energy, combined more energy than feedback with smaller
    or comparable errors.

    Criterion, on ``u_sum_t`` and ``e_sum_t`` over the transient window: (a) every
    friction-compensating feedforward run (P_ffw2 ... P_ffw5) has a larger ``u_sum_t`` than
    every feedback-only run P_fb1 ... P_fb5; (b) the median ``e_sum_t`` of P_ffw2 ... P_ffw5
    lies strictly inside the range of ``e_sum_t`` of the feedback-only and combined runs
    ("medium"); (c) every combined run has a larger ``u_sum_t`` than every feedback-only
    run P_fb1 ... P_fb5 and an ``e_sum_t`` at most :data:`COMPARABLE_FACTOR` times their
    smallest.

    Parameters
    ----------
    results : mapping of str to Result
        At least P_ffw2 ... P_ffw5, P_fb1 ... P_fb5 and the two combined runs.

    Returns
    -------
    Finding
    """
    ffw = FFW_RUNS[1:]
    u = {n: _m(_get(results, n), "u_sum_t") for n in ffw + FB_RUNS + COMBINED_RUNS}
    e = {n: _m(_get(results, n), "e_sum_t") for n in ffw + FB_RUNS + COMBINED_RUNS}
    u_fb_max = max(u[n] for n in FB_RUNS)
    a = min(u[n] for n in ffw) > u_fb_max
    med = float(np.median([e[n] for n in ffw]))
    others = [e[n] for n in FB_RUNS + COMBINED_RUNS]
    b = min(others) < med < max(others)
    e_fb_min = min(e[n] for n in FB_RUNS)
    c = all(u[n] > u_fb_max and e[n] <= COMPARABLE_FACTOR * e_fb_min for n in COMBINED_RUNS)
    ev = (
        f"(a) u_sum_t of P_ffw2..5 {_num(min(u[n] for n in ffw))} .. "
        f"{_num(max(u[n] for n in ffw))} vs feedback-only at most {_num(u_fb_max)} "
        f"({'larger' if a else 'not larger'}); (b) median e_sum_t of P_ffw2..5 {_num(med)} in "
        f"({_num(min(others))}, {_num(max(others))}) of feedback and combined "
        f"({'medium' if b else 'not medium'}); (c) combined u_sum_t "
        + ", ".join(f"{n} {_num(u[n])}" for n in COMBINED_RUNS)
        + ", e_sum_t "
        + ", ".join(f"{n} {_num(e[n])}" for n in COMBINED_RUNS)
        + f" vs smallest feedback-only e_sum_t {_num(e_fb_min)} x {COMPARABLE_FACTOR:g} "
        f"({'holds' if c else 'does not hold'})"
    )
    return Finding(
        "F9",
        "Transient regime: feedforward only uses comparatively large input energy with medium "
        "errors; feedback only uses less energy; combined uses more energy than feedback with "
        "smaller or comparable errors.",
        bool(a and b and c),
        ev,
        ffw + FB_RUNS + COMBINED_RUNS,
    )


def _width(fun: tuple[float, float, float], t0: float, t1: float) -> float:
    """Integral of ``psi = s exp(-q t) + c`` over ``[t0, t1]`` (the funnel's mean size)."""
    s, q, c = fun
    return s * (math.exp(-q * t0) - math.exp(-q * t1)) / q + c * (t1 - t0)


def _spearman(x: Sequence[float], y: Sequence[float]) -> float:
    rx = np.argsort(np.argsort(np.asarray(x, dtype=float))).astype(float)
    ry = np.argsort(np.argsort(np.asarray(y, dtype=float))).astype(float)
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def finding_u_sum_constant(results: Mapping[str, Result]) -> Finding:
    """F10: ``u_sum_t`` is almost constant across the funnels P_fb1 ... P_fb5, slightly
    decreasing for wider ones.

    Criterion: (a) ``(max - min) / mean`` of ``u_sum_t`` over the five runs is at most
    :data:`ALMOST_CONSTANT`; (b) the Spearman rank correlation between the funnel's size (the
    integral of ``psi`` over the transient window) and ``u_sum_t`` is negative.

    Parameters
    ----------
    results : mapping of str to Result
        At least the five ``fb_P*_2kHz`` runs.

    Returns
    -------
    Finding
    """
    u, w = [], []
    for n in FB_RUNS:
        res = _get(results, n)
        u.append(_m(res, "u_sum_t"))
        w.append(_width(_funnel_of(res, n), *_transient(res)))
    finite = all(math.isfinite(x) for x in u)
    spread = (max(u) - min(u)) / float(np.mean(u)) if finite and np.mean(u) > 0 else math.inf
    rho = _spearman(w, u) if finite else math.nan
    ok = spread <= ALMOST_CONSTANT and rho < 0
    ev = (
        "u_sum_t: "
        + ", ".join(f"{n} {_num(x)}" for n, x in zip(FB_RUNS, u, strict=True))
        + f"; relative spread {_num(spread)} (criterion <= {ALMOST_CONSTANT:g}); rank "
        f"correlation with funnel size {_num(rho)} (criterion < 0)"
    )
    return Finding(
        "F10",
        "Feedback only: u_sum_t is almost constant across the funnels, slightly decreasing for "
        "wider ones.",
        bool(ok),
        ev,
        FB_RUNS,
    )


def finding_fb_c_clusters(results: Mapping[str, Result]) -> Finding:
    """F11: ``e_sum_t`` of the feedback-only runs clusters by the funnel offset ``c``: the
    smaller ``c``, the smaller ``e_sum_t``.

    Criterion, on P_fb1 ... P_fb5 grouped by ``c``: for every pair of groups with
    ``c_a < c_b``, every ``e_sum_t`` of group ``a`` is below every one of group ``b``, and
    the gap between the groups exceeds the spread (max - min) inside each of them.

    Parameters
    ----------
    results : mapping of str to Result
        At least the five ``fb_P*_2kHz`` runs.

    Returns
    -------
    Finding
    """
    groups: dict[float, list[float]] = {}
    for n in FB_RUNS:
        res = _get(results, n)
        groups.setdefault(_funnel_of(res, n)[2], []).append(_m(res, "e_sum_t"))
    cs = sorted(groups)
    ok = len(cs) >= 2
    for ca_, cb_ in itertools.pairwise(cs):
        a, b = groups[ca_], groups[cb_]
        gap = min(b) - max(a)
        ok = ok and gap > 0 and gap > max(max(a) - min(a), max(b) - min(b))
    ev = (
        "; ".join(f"c = {c:g}: e_sum_t " + ", ".join(_num(x) for x in groups[c]) for c in cs)
        + " (criterion: ordered by c, gap between groups larger than the spread in each)"
    )
    return Finding(
        "F11",
        "Feedback only: e_sum_t clusters by the funnel offset c (smaller c, smaller e_sum_t).",
        bool(ok),
        ev,
        FB_RUNS,
    )


def finding_fb6_alike(results: Mapping[str, Result]) -> Finding:
    """F12: P_fb6 at 1 kHz and 2 kHz track alike as long as both are stable.

    Criterion: over ``[0, T - ALIKE_BLOCK]``, ``T`` the earlier of the two runs' end
    times (exit or last sample), the :data:`ALIKE_BLOCK` s block means of ``e`` of the two
    runs differ by at most :data:`ALIKE_FRACTION` times the block's mean funnel radius, in
    every block; at least one full second must be compared.

    Parameters
    ----------
    results : mapping of str to Result
        At least ``fb_P6_1kHz`` and ``fb_P6_2kHz``.

    Returns
    -------
    Finding
    """
    r1, r2 = (_get(results, n) for n in FB6_RUNS)
    T = min(_end_time(r1), _end_time(r2)) - ALIKE_BLOCK
    edges = np.arange(0.0, T + 1e-9, ALIKE_BLOCK)
    e1, e2 = _signal(r1, "e", FB6_RUNS[0]), _signal(r2, "e", FB6_RUNS[1])
    p1 = _signal(r1, "psi", FB6_RUNS[0])
    worst, t_worst = 0.0, math.nan
    for lo, hi in itertools.pairwise(edges):
        w1, w2 = (r1.t >= lo) & (r1.t < hi), (r2.t >= lo) & (r2.t < hi)
        if not np.any(w1) or not np.any(w2):
            continue
        d = abs(float(np.mean(e1[w1]) - np.mean(e2[w2]))) / float(np.mean(p1[w1]))
        if d > worst:
            worst, t_worst = d, lo
    ok = T >= 1.0 and worst <= ALIKE_FRACTION
    ev = (
        f"compared on [0, {max(T, 0.0):.2f}] s in {ALIKE_BLOCK:g} s blocks: largest difference of "
        f"the block means of e = {worst:.3f} psi (at t = {t_worst:.2f} s; criterion <= "
        f"{ALIKE_FRACTION:g} psi, at least 1 s compared)"
    )
    return Finding(
        "F12",
        "Feedback only with P_fb6: 1 kHz and 2 kHz give the same tracking results as long as "
        "both are stable.",
        bool(ok),
        ev,
        FB6_RUNS,
    )


def finding_fb6_jumps_out(results: Mapping[str, Result]) -> Finding:
    """F13: feedback only with P_fb6 at 1 kHz: the error reaches the boundary and jumps out
    of the funnel between two samples.

    Criterion: ``fb_P6_1kHz`` leaves the funnel after the first :data:`SETTLE_TIME` s, and
    the error's change over the last sample before the exit, ``|e_k - e_{k-1}|``, is at
    least :data:`JUMP_FRACTION` times ``psi_k``.

    Parameters
    ----------
    results : mapping of str to Result
        At least ``fb_P6_1kHz``.

    Returns
    -------
    Finding
    """
    name = FB6_RUNS[0]
    res = _get(results, name)
    t_out = exit_time(res)
    if t_out is None or t_out < SETTLE_TIME:
        return Finding(
            "F13",
            _F13,
            False,
            f"{name}: {_fmt_t(t_out)} (criterion: leaves after {SETTLE_TIME:g} s with a one-sample "
            f"jump >= {JUMP_FRACTION:g} psi)",
            (name,),
        )
    e, psi = _signal(res, "e", name), _signal(res, "psi", name)
    k = min(max(int(np.searchsorted(res.t, t_out)), 1), len(res) - 1)
    jump = abs(e[k] - e[k - 1]) / psi[k]
    ev = (
        f"{name}: {_fmt_t(t_out)}; last one-sample change of e = {abs(e[k] - e[k - 1]):.3f} rad/s "
        f"= {jump:.2f} psi (psi = {psi[k]:.3f}; criterion >= {JUMP_FRACTION:g} psi)"
    )
    return Finding("F13", _F13, bool(jump >= JUMP_FRACTION), ev, (name,))


_F13 = (
    "Feedback only with P_fb6 at 1 kHz: the error reaches the boundary and jumps out of the "
    "funnel between two time instances."
)


def finding_stationary_regimes(results: Mapping[str, Result]) -> Finding:
    """F14: stationary regime: feedforward only has no input variance and a large error;
    feedback only a large input variance and widely varying errors.

    Criterion, over the stationary window: (a) every feedforward-only run has
    ``sigma2_u_s <= ZERO_VARIANCE (1 + mean u^2)`` and a larger ``e_sum_s`` than every
    combined run; (b) every feedback-only run P_fb1 ... P_fb5 has a larger ``sigma2_u_s``
    than every combined run, and their ``e_sum_s`` span at least a factor
    :data:`WIDE_FACTOR`. (That combined is lowest in both is F6.)

    Parameters
    ----------
    results : mapping of str to Result
        At least P_ffw1 ... P_ffw5, P_fb1 ... P_fb5 and the two combined runs.

    Returns
    -------
    Finding
    """
    zero, large = True, True
    for n in FFW_RUNS:
        res = _get(results, n)
        s0, s1 = _stationary(res)
        u = _signal(res, "u", n)[_window(res, s0, s1)]
        if u.size == 0 or _m(res, "sigma2_u_s") > ZERO_VARIANCE * (1.0 + float(np.mean(u * u))):
            zero = False
    e_c = max(_m(_get(results, n), "e_sum_s") for n in COMBINED_RUNS)
    v_c = max(_m(_get(results, n), "sigma2_u_s") for n in COMBINED_RUNS)
    e_ffw = min(_m(_get(results, n), "e_sum_s") for n in FFW_RUNS)
    large = e_ffw > e_c
    v_fb = min(_m(_get(results, n), "sigma2_u_s") for n in FB_RUNS)
    e_fb = [_m(_get(results, n), "e_sum_s") for n in FB_RUNS]
    wide = min(e_fb) > 0 and max(e_fb) / min(e_fb) >= WIDE_FACTOR
    ok = zero and large and v_fb > v_c and wide
    ev = (
        f"(a) feedforward-only sigma2_u_s {'zero' if zero else 'not zero'}; smallest "
        f"feedforward-only e_sum_s {_num(e_ffw)} vs largest combined {_num(e_c)}; "
        f"(b) smallest feedback-only sigma2_u_s {_num(v_fb)} vs largest combined {_num(v_c)}; "
        f"feedback-only e_sum_s {_num(min(e_fb))} .. {_num(max(e_fb))} "
        f"(criterion: factor >= {WIDE_FACTOR:g})"
    )
    return Finding(
        "F14",
        "Stationary regime: feedforward only has no input variance and a large error; feedback "
        "only a large input variance and widely varying errors.",
        bool(ok),
        ev,
        FFW_RUNS + FB_RUNS + COMBINED_RUNS,
    )


FINDINGS: tuple[Callable[[Mapping[str, Result]], Finding], ...] = (
    finding_ffw_no_friction,
    finding_ffw_best,
    finding_feedback_lag,
    finding_fb6_rates,
    finding_combined_holds,
    finding_combined_best,
    finding_fb_best_worst,
    finding_fb_tight_chatter,
    finding_transient_energy,
    finding_u_sum_constant,
    finding_fb_c_clusters,
    finding_fb6_alike,
    finding_fb6_jumps_out,
    finding_stationary_regimes,
)
"""The paper's findings, in order F1 ... F14."""

_REQUIRED: dict[str, tuple[str, ...]] = {
    "F1": FFW_RUNS[:1],
    "F2": FFW_RUNS,
    "F3": FB_RUNS,
    "F4": FB6_RUNS,
    "F5": COMBINED_RUNS,
    "F6": FFW_RUNS + FB_RUNS + FB6_RUNS + COMBINED_RUNS,
    "F7": FB_RUNS,
    "F8": (FB_RUNS[1], FB_RUNS[4]),
    "F9": FFW_RUNS[1:] + FB_RUNS + COMBINED_RUNS,
    "F10": FB_RUNS,
    "F11": FB_RUNS,
    "F12": FB6_RUNS,
    "F13": FB6_RUNS[:1],
    "F14": FFW_RUNS + FB_RUNS + COMBINED_RUNS,
}


def required_runs(finding_id: str) -> tuple[str, ...]:
    """The runs finding ``finding_id`` (``"F1"`` ... ``"F14"``) is evaluated on.

    Parameters
    ----------
    finding_id : str
        ``"F1"`` ... ``"F14"``.

    Raises
    ------
    FindingsError
        For an unknown id.
    """
    try:
        return _REQUIRED[finding_id]
    except KeyError:
        raise FindingsError(
            f"finding_id: must be one of {', '.join(_REQUIRED)}, got {finding_id!r}"
        ) from None


def evaluate_findings(results: Mapping[str, Result]) -> list[Finding]:
    """All findings F1 ... F14 on ``results``.

    Parameters
    ----------
    results : mapping of str to Result
        The runs, by shipped experiment name.

    Returns
    -------
    list of Finding
    """
    return [f(results) for f in FINDINGS]


@dataclass(frozen=True)
class RobustFinding:
    """One finding evaluated on the same runs repeated with several noise seeds.

    Attributes
    ----------
    id, statement : str
        As :class:`Finding`.
    n_holds : int
        For how many seeds it holds.
    n_seeds : int
        How many seeds were evaluated.
    per_seed : tuple of Finding
        The finding on each seed, in the order given.
    """

    id: str
    statement: str
    n_holds: int
    n_seeds: int
    per_seed: tuple[Finding, ...] = field(default=())

    @property
    def holds(self) -> bool:
        """Whether it holds for at least ``ROBUST_MIN / ROBUST_SEEDS`` of the seeds."""
        return robust(self.n_holds, self.n_seeds)

    @property
    def verdict(self) -> str:
        """``"holds (k/n seeds)"`` or ``"does not hold (k/n seeds)"``."""
        word = "holds" if self.holds else "does not hold"
        return f"{word} ({self.n_holds}/{self.n_seeds} seeds)"


def robust(n_holds: int, n_seeds: int) -> bool:
    """Whether ``n_holds`` of ``n_seeds`` seeds is robust: ``n_holds * ROBUST_SEEDS >=
    ROBUST_MIN * n_seeds`` (4 of 5; 1 of 1; 2 of 2; 3 of 3; 4 of 4).

    Parameters
    ----------
    n_holds, n_seeds : int
        ``0 <= n_holds <= n_seeds``, ``n_seeds >= 1``.
    """
    if n_seeds < 1 or not 0 <= n_holds <= n_seeds:
        raise FindingsError(f"n_holds/n_seeds: need 0 <= {n_holds} <= {n_seeds} and n_seeds >= 1")
    return n_holds * ROBUST_SEEDS >= ROBUST_MIN * n_seeds


def robust_findings(per_seed: Sequence[Mapping[str, Result]]) -> list[RobustFinding]:
    """Every finding evaluated on each seed's runs; robust if it holds often enough.

    Parameters
    ----------
    per_seed : sequence of mapping of str to Result
        One mapping ``name -> Result`` of all paper runs per noise seed.

    Returns
    -------
    list of RobustFinding
        In the order of :data:`FINDINGS`.

    Raises
    ------
    FindingsError
        Without any seed, or if a run is missing.
    """
    if not per_seed:
        raise FindingsError("per_seed: need the runs of at least one seed")
    return robust_from_findings([evaluate_findings(r) for r in per_seed])


def robust_from_findings(evaluated: Sequence[Sequence[Finding]]) -> list[RobustFinding]:
    """Robust findings from the findings already evaluated on each seed.

    Parameters
    ----------
    evaluated : sequence of sequence of Finding
        :func:`evaluate_findings` of each seed's runs.

    Returns
    -------
    list of RobustFinding

    Raises
    ------
    FindingsError
        Without any seed, or if the seeds' findings differ in order.
    """
    if not evaluated:
        raise FindingsError("evaluated: need the findings of at least one seed")
    out = []
    for i, first in enumerate(evaluated[0]):
        fs = tuple(ev[i] for ev in evaluated)
        if any(f.id != first.id for f in fs):
            raise FindingsError(f"evaluated: seed findings out of order at {first.id}")
        out.append(RobustFinding(first.id, first.statement, sum(f.holds for f in fs), len(fs), fs))
    return out


# -- the qualitative table -----------------------------------------------------------------


def _cell_runs(results: Mapping[str, Result], rate: str, column: str) -> list[str]:
    want = {"feedforward only": "feedforward", "feedback only": "feedback", "combined": "combined"}[
        column
    ]
    hz = {"2 kHz": 2000.0, "1 kHz": 1000.0}[rate]
    return sorted(
        n for n, r in results.items() if controller_type(r) == want and abs(rate_of(r) - hz) < 1e-6
    )


def _describe(results: Mapping[str, Result], names: Sequence[str]) -> str:
    out = []
    for n in names:
        r = results[n]
        m = r.metrics()
        what = _fmt_t(exit_time(r)) if "psi" in r.names else f"status {r.status}"
        out.append(f"{n}: {what}, e_sum_s {_num(m['e_sum_s'])}, sigma2_u_s {_num(m['sigma2_u_s'])}")
    return "; ".join(out)


def compare_table(results: Mapping[str, Result]) -> list[Cell]:
    """The paper's qualitative table rebuilt from the runs (rows 2 kHz, 1 kHz).

    Each cell lists its runs (the paper's runs, :data:`PAPER_RUNS`, by controller structure
    and rate read from the results),
    what happened in them, and whether that agrees with the paper's entry:

    * feedforward only, 2 kHz: the paper's entry is about real-time computation on its
      hardware, which a simulation does not test ("not testable"); the cell reports which
      2 kHz run used a lookup table;
    * feedforward only, 1 kHz: agrees if every online feedforward run solved its
      servo-constraint step at every sample (no ``newton_failed`` event, status ``ok``);
    * feedback only, 2 kHz: agrees if the tight funnel P_fb6 was kept longer at 2 kHz
      than at 1 kHz;
    * feedback only, 1 kHz: agrees if ``fb_P6_1kHz`` left the funnel;
    * combined: agrees if the combined run at that rate kept the error in the funnel.

    Parameters
    ----------
    results : mapping of str to Result
        The runs, by shipped experiment name.

    Returns
    -------
    list of Cell
        Six cells, row by row.
    """
    results = {n: r for n, r in results.items() if n in PAPER_RUNS}
    cells = []
    for rate in TABLE_RATES:
        for column in TABLE_COLUMNS:
            names = _cell_runs(results, rate, column)
            paper = PAPER_TABLE[(rate, column)]
            observed = _describe(results, names) if names else "no run of this kind"
            if column == "feedforward only" and rate == "2 kHz":
                tables = [
                    n
                    for n, r in results.items()
                    if abs(rate_of(r) - 2000.0) < 1e-6
                    and ((_config(r).get("controller") or {}).get("feedforward") or {}).get("mode")
                    == "table"
                ]
                observed = (
                    "no feedforward-only run at 2 kHz (as in the paper); the 2 kHz feedforward "
                    "ran from "
                    "a lookup table in " + (", ".join(sorted(tables)) or "no run")
                )
                agreement, basis = (
                    "not testable",
                    (
                        "real-time computation time on the paper's hardware is not "
                        "modelled by a simulation"
                    ),
                )
            elif column == "feedforward only":
                failed = [
                    n
                    for n in names
                    if results[n].status != "ok"
                    or any(ev.kind == "newton_failed" for ev in results[n].events)
                ]
                agreement = "agrees" if names and not failed else "disagrees"
                basis = (
                    "the online servo-constraint step was solved at every sample of every run "
                    + ("" if not failed else f"except {', '.join(failed)} ")
                    + "(real-time timing itself is not tested)"
                )
            elif column == "feedback only":
                r1, r2 = (_get(results, n) for n in FB6_RUNS)
                e1, e2 = _end_time(r1), _end_time(r2)
                if rate == "2 kHz":
                    agreement = "agrees" if e2 > e1 else "disagrees"
                    basis = (
                        f"P_fb6 kept until t = {e2:.2f} s at 2 kHz vs {e1:.2f} s at 1 kHz "
                        "(agrees if longer at 2 kHz)"
                    )
                else:
                    t1 = exit_time(r1)
                    agreement = "agrees" if t1 is not None else "disagrees"
                    basis = f"{FB6_RUNS[0]} {_fmt_t(t1)} (agrees if it left the funnel)"
            else:
                t = [exit_time(results[n]) for n in names]
                agreement = "agrees" if names and all(x is None for x in t) else "disagrees"
                basis = "agrees if the combined run kept the error in the funnel"
            cells.append(Cell(rate, column, paper, observed, agreement, basis, tuple(names)))
    return cells
