"""The paper's findings, evaluated on run results: F1 ... F6, the registry of all, robustness.

Every function here is a pure function of a mapping ``name -> Result`` of the shipped
experiments (``ffw_P1_1kHz`` ... ``combined_P6_2kHz``, see
``servofunnel experiments``): no files, no clock, no plotting. Each finding returns a
:class:`Finding` whose ``holds`` is decided by a criterion stated in its docstring, and
whose ``evidence`` gives the numbers the verdict rests on. The only text written by hand
is the paper's own statements (:data:`PAPER_TABLE` and the ``statement`` of each finding,
quoted or restated from the paper's experiments).

The thresholds of the criteria are module constants, chosen before looking at the runs
from what the paper's sentence means, and documented where they are defined.

The run names and shared measurements are in :mod:`~servofunnel.paper.evidence`, F7 ... F14
in :mod:`~servofunnel.paper.findings_section6`, the comparison table in
:mod:`~servofunnel.paper.table`; every public name is also importable from here.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from servofunnel.paper.evidence import (
    COMBINED_RUNS,
    FALLBACK_FRACTION,
    FB6_RUNS,
    FB_RUNS,
    FFW_RUNS,
    LAG_WINDOW,
    MOVED_FRACTION,
    N_BATCHES,
    PAPER_RUNS,
    T_STAT,
    Finding,
    FindingsError,
    _config,
    _exit_detail,
    _fmt_t,
    _get,
    _num,
    _signal,
    _stationary,
    _window,
    controller_type,
    count_step,
    exit_time,
)
from servofunnel.paper.findings_section6 import (  # re-exported  # re-exported
    COMPARABLE_FACTOR,
    FB_FUNNELS,
    ROBUST_MIN,
    ROBUST_SEEDS,
    WIDE_FACTOR,
    finding_fb6_alike,
    finding_fb6_jumps_out,
    finding_fb_best_worst,
    finding_fb_c_clusters,
    finding_fb_tight_chatter,
    finding_stationary_regimes,
    finding_transient_energy,
    finding_u_sum_constant,
)
from servofunnel.paper.table import (  # re-exported  # re-exported
    PAPER_TABLE,
    TABLE_COLUMNS,
    TABLE_RATES,
    Cell,
    compare_table,
)
from servofunnel.sim.results import Result

__all__ = [
    "COMBINED_RUNS",
    "COMPARABLE_FACTOR",
    "FB6_RUNS",
    "FB_FUNNELS",
    "FB_RUNS",
    "FFW_RUNS",
    "FINDINGS",
    "PAPER_RUNS",
    "PAPER_TABLE",
    "ROBUST_MIN",
    "ROBUST_SEEDS",
    "TABLE_COLUMNS",
    "TABLE_RATES",
    "WIDE_FACTOR",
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


