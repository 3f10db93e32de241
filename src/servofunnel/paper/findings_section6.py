"""The paper's further checkable statements (its section 6 discussion, F7 ... F14) as findings.

Each a pure function of run results with the criterion in its docstring; the thresholds are
module constants chosen from what the paper's sentence means, before looking at the runs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np

from servofunnel.paper.evidence import (
    COMBINED_RUNS,
    FB6_RUNS,
    FB_RUNS,
    FFW_RUNS,
    Finding,
    FindingsError,
    _config,
    _end_time,
    _fmt_t,
    _get,
    _num,
    _signal,
    _stationary,
    _transient,
    _window,
    exit_time,
)
from servofunnel.sim.results import Result

__all__ = [
    "ALIKE_BLOCK",
    "ALIKE_FRACTION",
    "ALMOST_CONSTANT",
    "CLOSE_FRACTION",
    "COMPARABLE_FACTOR",
    "FB_FUNNELS",
    "JUMP_FRACTION",
    "ROBUST_MIN",
    "ROBUST_SEEDS",
    "SETTLE_TIME",
    "WIDE_FACTOR",
    "ZERO_VARIANCE",
    "finding_fb6_alike",
    "finding_fb6_jumps_out",
    "finding_fb_best_worst",
    "finding_fb_c_clusters",
    "finding_fb_tight_chatter",
    "finding_stationary_regimes",
    "finding_transient_energy",
    "finding_u_sum_constant",
]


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


