"""The paper's findings on the simulated bench (real experiment runs) and the criteria themselves.

The module fixture runs all 14 shipped experiments once on the documented default bench.
Each finding the bench reproduces is asserted; a finding it does not reproduce is a strict
expected failure whose reason is the analysis of the runs (see the report's evidence and
sensitivity study): if the bench or the controllers change so that it starts to hold, the
test fails and the reason must be revisited.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from servofunnel.experiments.build import (
    experiment_path,
    list_experiments,
    load_experiment,
    simulate_experiment,
)
from servofunnel.paper.findings import (
    COMBINED_RUNS,
    FB6_RUNS,
    FB_RUNS,
    FFW_RUNS,
    PAPER_RUNS,
    FindingsError,
    RobustFinding,
    compare_table,
    count_step,
    evaluate_findings,
    exit_time,
    finding_combined_best,
    finding_combined_holds,
    finding_fb6_alike,
    finding_fb6_jumps_out,
    finding_fb6_rates,
    finding_fb_best_worst,
    finding_fb_c_clusters,
    finding_fb_tight_chatter,
    finding_feedback_lag,
    finding_ffw_best,
    finding_ffw_no_friction,
    finding_stationary_regimes,
    finding_transient_energy,
    finding_u_sum_constant,
    required_runs,
    robust,
    robust_findings,
)
from servofunnel.sim.results import Event, Result

# -- the real runs -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs() -> dict[str, Result]:
    return {
        n: simulate_experiment(load_experiment(experiment_path(n))) for n, _ in list_experiments()
    }


def test_every_finding_run_is_shipped():
    shipped = {n for n, _ in list_experiments()}
    for fid in (f"F{i}" for i in range(1, 15)):
        assert set(required_runs(fid)) <= shipped
    assert set(FFW_RUNS + FB_RUNS + FB6_RUNS + COMBINED_RUNS) == set(PAPER_RUNS) <= shipped
    assert len(PAPER_RUNS) == 14


def test_f1_feedforward_without_friction_offset_falls_back(runs):
    f = finding_ffw_no_friction(runs)
    assert f.holds, f.evidence


def test_f2_p_ffw5_tracks_best(runs):
    f = finding_ffw_best(runs)
    assert f.holds, f.evidence


def test_f3_feedback_only_lags_and_keeps_steady_state_error(runs):
    f = finding_feedback_lag(runs)
    assert f.holds, f.evidence


@pytest.mark.xfail(
    strict=True,
    reason="On the twin the exits are caused by encoder quantisation, not by the sampling period: "
    "one "
    "count moves the 100 Hz-filtered velocity estimate by (1 - exp(-2 pi fc dt)) 2 pi / (counts "
    "dt) = "
    "0.29 rad/s at 1 kHz but 0.34 rad/s at 2 kHz, comparable to the funnel's final width c = 0.3. "
    "So "
    "the 2 kHz run leaves the funnel (t = 14.15 s, one-sample jump of e 0.32 rad/s) while the 1 "
    "kHz run "
    "holds; the paper's order (1 kHz at ~5 s, 2 kHz at ~10 s) is not reproduced. The sensitivity "
    "study "
    "gives the paper's order only with a coarser encoder (2500 counts/rev) or 10x the noise, "
    "where the "
    "combined runs leave the funnel too.",
)
def test_f4_fb6_fails_at_1khz_before_2khz(runs):
    f = finding_fb6_rates(runs)
    assert f.holds, f.evidence


@pytest.mark.xfail(
    strict=True,
    reason="The combined run at 2 kHz leaves the funnel at t = 14.68 s by the same one-count jump "
    "of the "
    "velocity estimate (0.34 rad/s at 2 kHz vs psi = 0.36): the feedforward removes the tracking "
    "error but "
    "not the measurement noise the funnel reacts to. It holds on the twin with >= 20000 "
    "counts/rev or a "
    "cutoff <= 50 Hz (sensitivity study).",
)
def test_f5_combined_holds_at_both_rates(runs):
    f = finding_combined_holds(runs)
    assert f.holds, f.evidence


@pytest.mark.xfail(
    strict=True,
    reason="The twin's actuator gain (12.5 N m/unit) and friction (2 N m) are inferred from "
    "P_ffw5, so "
    "feedforward-only P_ffw5 is an exact inverse on the twin: its stationary error (5e-4) is "
    "below every "
    "run with feedback, which reacts to measurement noise. Also combined_P6_2kHz leaves the "
    "funnel and its "
    "exit spike dominates its input variance. combined_P6_1kHz does have the lowest input "
    "variance of the "
    "runs with feedback.",
)
def test_f6_combined_has_lowest_stationary_variance_and_error(runs):
    f = finding_combined_best(runs)
    assert f.holds, f.evidence


@pytest.mark.parametrize(
    ("fid", "reason"),
    [
        ("F7", None),
        (
            "F8",
            "the tight funnel's error stays at about half the funnel radius on the twin "
            "(max |e|/psi 0.53 after 1 s), not very close to it",
        ),
        (
            "F9",
            "feedforward-only input energy is not larger than feedback-only (P_ffw5 is an exact "
            "inverse on the twin), and P_ffw2..4's errors are far above every feedback run",
        ),
        ("F10", None),
        (
            "F11",
            "on the twin e_sum_t of P_fb1 (c = 0.3) lies inside the c = 0.5 group: the lag, "
            "not the funnel offset, sets the transient error",
        ),
        ("F12", None),
        ("F13", "fb_P6_1kHz does not leave the funnel on the twin (F4)"),
        (
            "F14",
            "P_ffw5 is an exact inverse on the twin (stationary error below the combined "
            "runs'), and the feedback-only stationary errors span less than a factor 2",
        ),
    ],
)
def test_further_findings_on_the_documented_bench(runs, fid, reason):
    if reason is not None:
        pytest.xfail(reason)  # re-checked by test_documented_bench_verdicts_are_as_documented
    f = next(f for f in evaluate_findings(runs) if f.id == fid)
    assert f.holds, f.evidence


def test_documented_bench_verdicts_are_as_documented(runs):
    # the findings that do not hold on the documented twin are exactly those with a reason above
    held = {f.id for f in evaluate_findings(runs) if f.holds}
    assert held == {"F1", "F2", "F3", "F7", "F10", "F12"}


def test_the_combined_1khz_run_has_the_lowest_variance_of_the_feedback_runs(runs):
    # the part of F6 that does reproduce, checked on its own
    cv = runs["combined_P6_1kHz"].metrics()["sigma2_u_s"]
    others = [runs[n].metrics()["sigma2_u_s"] for n in FB_RUNS + FB6_RUNS]
    assert cv < min(others)


def test_table_cells_and_findings_cover_the_paper(runs):
    cells = compare_table(runs)
    assert [(c.rate, c.column) for c in cells] == [
        (r, c)
        for r in ("2 kHz", "1 kHz")
        for c in ("feedforward only", "feedback only", "combined")
    ]
    for c in cells:
        assert c.agreement in ("agrees", "disagrees", "not testable")
        for n in c.runs:
            assert n in c.observed
    fs = evaluate_findings(runs)
    assert [f.id for f in fs] == [f"F{i}" for i in range(1, 15)]
    # the table's feedback and combined cells follow the same exits as F4 / F5
    cm = {(c.rate, c.column): c for c in cells}
    assert (cm[("1 kHz", "combined")].agreement == "agrees") == (
        exit_time(runs["combined_P6_1kHz"]) is None
    )
    assert (cm[("1 kHz", "feedback only")].agreement == "agrees") == (
        exit_time(runs["fb_P6_1kHz"]) is not None
    )


# -- the criteria on constructed results ---------------------------------------------------


def _fake(
    t: np.ndarray,
    *,
    e: np.ndarray | None = None,
    y: np.ndarray | None = None,
    yref: np.ndarray | None = None,
    psi: np.ndarray | None = None,
    u: np.ndarray | None = None,
    ctrl: str = "feedback",
    rate: float = 1000.0,
    status: str = "ok",
    events: tuple[Event, ...] = (),
) -> Result:
    n = t.size
    yref = np.zeros(n) if yref is None else yref
    if e is None:
        e = np.zeros(n) if y is None else y - yref
    y = yref + e if y is None else y
    sig = {"y": y, "y_ref": yref, "e": e, "u": np.zeros(n) if u is None else u}
    if psi is not None:
        sig["psi"] = psi
    controller = {
        "feedforward": {"feedforward": {"mode": "online"}, "feedback": None},
        "feedback": {"feedforward": None, "feedback": {"funnel": {"type": "constant", "c": 1.0}}},
        "combined": {
            "feedforward": {"mode": "online"},
            "feedback": {"funnel": {"type": "constant", "c": 1.0}},
        },
    }[ctrl]
    meta = {
        "rate": rate,
        "config": {"rate": rate, "controller": controller, "bench": {"sensor": "ideal"}},
        "transient": [0.0, 10.0],
        "stationary": [10.0, 15.0],
    }
    return Result(t, sig, status=status, events=events, meta=meta)


T = np.linspace(0.0, 15.0, 1501)


def test_exit_time_is_the_first_sample_on_or_outside_the_funnel():
    psi = np.full(T.size, 0.5)
    e = np.zeros(T.size)
    e[700:] = 0.5  # exactly on the boundary counts as outside
    assert exit_time(_fake(T, e=e, psi=psi)) == pytest.approx(T[700])
    assert exit_time(_fake(T, e=np.zeros(T.size), psi=psi)) is None
    ev = Event(t=3.0, kind="left_funnel", message="x")
    assert exit_time(_fake(T, e=e, psi=psi, events=(ev,))) == 3.0


def test_f1_criterion():
    ramp = np.clip(T, 0, 10) / 10 * 4 * np.pi
    fell = np.where(T < 6, ramp, np.maximum(0.0, ramp[600] * (1 - (T - 6) / 2)))
    runs = {"ffw_P1_1kHz": _fake(T, y=fell, yref=ramp, ctrl="feedforward")}
    assert finding_ffw_no_friction(runs).holds
    runs = {"ffw_P1_1kHz": _fake(T, y=ramp, yref=ramp, ctrl="feedforward")}
    assert not finding_ffw_no_friction(runs).holds  # tracks: does not fall back
    runs = {"ffw_P1_1kHz": _fake(T, y=np.zeros(T.size), yref=ramp, ctrl="feedforward")}
    assert not finding_ffw_no_friction(runs).holds  # never moved


def test_f2_criterion_picks_the_lowest_total_error():
    runs = {
        n: _fake(T, e=np.full(T.size, 0.1 * (5 - i)), ctrl="feedforward")
        for i, n in enumerate(FFW_RUNS)
    }
    assert finding_ffw_best(runs).holds
    runs[FFW_RUNS[2]] = _fake(T, e=np.zeros(T.size), ctrl="feedforward")
    assert not finding_ffw_best(runs).holds


def test_f3_criterion_needs_lag_and_a_clear_stationary_offset():
    rng = np.random.default_rng(1)
    noise = 0.05 * rng.standard_normal(T.size)
    lagging = {n: _fake(T, e=-0.2 + noise) for n in FB_RUNS}
    assert finding_feedback_lag(lagging).holds
    unbiased = {n: _fake(T, e=np.where(T < 10, -0.2, 0.0) + noise) for n in FB_RUNS}
    assert not finding_feedback_lag(unbiased).holds  # zero-mean stationary error
    leading = {n: _fake(T, e=np.where(T < 10, 0.2, -0.2) + noise) for n in FB_RUNS}
    assert not finding_feedback_lag(leading).holds  # y ahead of y_ref in the transient


def _exiting(t_exit: float | None) -> Result:
    psi = np.full(T.size, 0.5)
    e = np.zeros(T.size)
    if t_exit is not None:
        k = int(np.searchsorted(T, t_exit))
        e[k:] = 1.0
        ev = Event(t=float(T[k]), kind="left_funnel", message="left the funnel")
        return _fake(T[: k + 1], e=e[: k + 1], psi=psi[: k + 1], status="left_funnel", events=(ev,))
    return _fake(T, e=e, psi=psi)


@pytest.mark.parametrize(
    ("t1", "t2", "holds"),
    [
        (5.0, 10.0, True),
        (10.0, 5.0, False),
        (None, 10.0, False),
        (5.0, None, False),
        (None, None, False),
    ],
)
def test_f4_criterion(t1, t2, holds):
    runs = {"fb_P6_1kHz": _exiting(t1), "fb_P6_2kHz": _exiting(t2)}
    assert finding_fb6_rates(runs).holds is holds


def test_f5_criterion():
    assert finding_combined_holds({n: _exiting(None) for n in COMBINED_RUNS}).holds
    runs = {COMBINED_RUNS[0]: _exiting(None), COMBINED_RUNS[1]: _exiting(12.0)}
    assert not finding_combined_holds(runs).holds


def test_f6_criterion_ignores_feedforward_variance_but_not_its_error():
    rng = np.random.default_rng(2)

    def run(err: float, var: float, ctrl: str) -> Result:
        u = np.sqrt(var) * rng.standard_normal(T.size) if var else np.zeros(T.size)
        return _fake(T, e=np.full(T.size, err), u=u, ctrl=ctrl)

    runs = {
        "combined_P6_1kHz": run(0.01, 0.01, "combined"),
        "combined_P6_2kHz": run(0.01, 0.01, "combined"),
        "fb_P1_2kHz": run(0.1, 0.1, "feedback"),
        "ffw_P1_1kHz": run(1.0, 0.0, "feedforward"),
    }
    assert finding_combined_best(runs).holds  # ffw's zero variance does not count
    runs["ffw_P1_1kHz"] = run(0.001, 0.0, "feedforward")
    assert not finding_combined_best(runs).holds  # but its lower error does
    runs["ffw_P1_1kHz"] = run(1.0, 0.0, "feedforward")
    runs["fb_P1_2kHz"] = run(0.1, 0.001, "feedback")
    assert not finding_combined_best(runs).holds


def test_missing_run_is_named():
    with pytest.raises(FindingsError, match="ffw_P1_1kHz"):
        finding_ffw_no_friction({})
    with pytest.raises(FindingsError, match="finding_id"):
        required_runs("F15")


@pytest.mark.parametrize("rate", [1000.0, 2000.0])
@pytest.mark.parametrize("fc", [25.0, 100.0, 400.0])
def test_count_step_matches_independent_filter_designs(rate, fc):
    dt = 1.0 / rate
    counts = 10000.0
    raw = 2 * math.pi / (counts * dt)
    cfg = {
        "rate": rate,
        "bench": {
            "sensor": "encoder",
            "counts_per_rev": counts,
            "filter": "butter2",
            "cutoff_hz": fc,
        },
    }
    b, _ = scipy.signal.butter(2, fc, fs=rate)
    assert count_step(cfg) == pytest.approx(b[0] * raw, rel=1e-12)
    # first order: step-invariant (zoh) discretisation of 1/(1 + s/w), advanced by one sample
    w = 2 * math.pi * fc
    num, _, _ = scipy.signal.cont2discrete(([w], [1.0, w]), dt, method="zoh")
    cfg["bench"]["filter"] = "first_order"
    assert count_step(cfg) == pytest.approx(float(np.ravel(num)[-1]) * raw, rel=1e-12)
    cfg["bench"]["filter"] = "none"
    assert count_step(cfg) == pytest.approx(raw)
    cfg["bench"]["sensor"] = "ideal"
    assert count_step(cfg) is None


# -- the further findings' criteria on constructed results --------------------------------


def _const(e: float = 0.0, u: float = 0.0, ctrl: str = "feedback", psi: float = 1.0) -> Result:
    return _fake(T, e=np.full(T.size, e), u=np.full(T.size, u), psi=np.full(T.size, psi), ctrl=ctrl)


def test_f7_criterion_needs_p2_best_and_p5_worst():
    errs = [0.2, 0.1, 0.3, 0.4, 0.5]
    runs = {n: _const(e) for n, e in zip(FB_RUNS, errs, strict=True)}
    assert finding_fb_best_worst(runs).holds
    runs[FB_RUNS[3]] = _const(0.6)  # P_fb4 worst
    assert not finding_fb_best_worst(runs).holds
    runs[FB_RUNS[3]] = _const(0.4)
    runs[FB_RUNS[0]] = _const(0.05)  # P_fb1 best
    assert not finding_fb_best_worst(runs).holds


def test_f8_criterion_needs_closeness_and_chatter():
    psi = np.full(T.size, 1.0)
    chatter = np.where(np.arange(T.size) % 2 == 0, 1.0, -1.0)
    tight = _fake(T, e=np.full(T.size, -0.95), psi=psi, u=chatter)
    wide = _fake(T, e=np.full(T.size, -0.2), psi=psi, u=np.zeros(T.size))
    assert finding_fb_tight_chatter({FB_RUNS[1]: tight, FB_RUNS[4]: wide}).holds
    far = _fake(T, e=np.full(T.size, -0.5), psi=psi, u=chatter)
    assert not finding_fb_tight_chatter({FB_RUNS[1]: far, FB_RUNS[4]: wide}).holds
    smooth = _fake(T, e=np.full(T.size, -0.95), psi=psi, u=np.zeros(T.size))
    assert not finding_fb_tight_chatter({FB_RUNS[1]: smooth, FB_RUNS[4]: wide}).holds


def _energy_runs(u_ffw=3.0, e_ffw=0.4, u_comb=2.0, e_comb=0.1) -> dict[str, Result]:
    # u_sum_t = 10 u^2 and e_sum_t = 10 e^2 for constant signals on [0, 10] s
    runs = {n: _const(e_ffw, u_ffw, "feedforward") for n in FFW_RUNS}
    for n, e in zip(FB_RUNS, [0.1, 0.2, 0.3, 0.5, 1.0], strict=True):
        runs[n] = _const(e, 1.0)
    for n in COMBINED_RUNS:
        runs[n] = _const(e_comb, u_comb, "combined")
    return runs


def test_f9_criterion_energy_and_error_ordering():
    assert finding_transient_energy(_energy_runs()).holds
    assert not finding_transient_energy(_energy_runs(u_ffw=0.5)).holds  # (a) ffw less energy
    assert not finding_transient_energy(_energy_runs(e_ffw=2.0)).holds  # (b) not medium
    assert not finding_transient_energy(_energy_runs(u_comb=0.5)).holds  # (c) less energy
    assert not finding_transient_energy(_energy_runs(e_comb=0.2)).holds  # (c) larger error


def test_f10_criterion_almost_constant_and_decreasing_with_funnel_size():
    # funnel sizes over [0, 10] s: P_fb2 < P_fb3 < P_fb1 < P_fb4 < P_fb5
    order = [FB_RUNS[i] for i in (1, 2, 0, 3, 4)]
    dec = {n: _const(0.1, math.sqrt((1.0 - 0.01 * i) / 10)) for i, n in enumerate(order)}
    assert finding_u_sum_constant(dec).holds
    inc = {n: _const(0.1, math.sqrt((1.0 + 0.01 * i) / 10)) for i, n in enumerate(order)}
    assert not finding_u_sum_constant(inc).holds
    steep = {n: _const(0.1, math.sqrt((1.0 - 0.1 * i) / 10)) for i, n in enumerate(order)}
    assert not finding_u_sum_constant(steep).holds  # decreasing, but not almost constant


def test_f11_criterion_clusters_by_c():
    e = [0.1, 1.0, 1.02, 1.04, 1.06]  # e_sum_t = 10 e^2; P_fb1 has c = 0.3, the rest 0.5
    runs = {n: _const(x) for n, x in zip(FB_RUNS, e, strict=True)}
    assert finding_fb_c_clusters(runs).holds
    runs[FB_RUNS[0]] = _const(1.03)
    assert not finding_fb_c_clusters(runs).holds  # c = 0.3 inside the c = 0.5 group
    runs[FB_RUNS[0]] = _const(0.99)
    assert not finding_fb_c_clusters(runs).holds  # below, but the gap is not a cluster gap


def test_f12_criterion_alike_until_the_first_exit():
    base = 0.3 * np.sin(T)
    psi = np.full(T.size, 1.0)
    a = _fake(T, e=base, psi=psi)
    assert finding_fb6_alike({FB6_RUNS[0]: a, FB6_RUNS[1]: _fake(T, e=base + 0.1, psi=psi)}).holds
    off = _fake(T, e=base + 0.4, psi=psi)
    assert not finding_fb6_alike({FB6_RUNS[0]: a, FB6_RUNS[1]: off}).holds
    # different after the earlier run has left: not compared
    late = base + np.where(T > 8.0, 0.5, 0.0)
    ev = Event(t=8.0, kind="left_funnel", message="x")
    k = int(np.searchsorted(T, 8.0)) + 1
    short = _fake(T[:k], e=base[:k], psi=psi[:k], status="left_funnel", events=(ev,))
    assert finding_fb6_alike({FB6_RUNS[0]: short, FB6_RUNS[1]: _fake(T, e=late, psi=psi)}).holds


def test_f13_criterion_needs_a_jump_across_the_boundary():
    psi = np.full(T.size, 1.0)
    k = int(np.searchsorted(T, 5.0))
    jump = np.full(k + 1, 0.9)
    jump[k] = 1.2
    assert finding_fb6_jumps_out({FB6_RUNS[0]: _fake(T[: k + 1], e=jump, psi=psi[: k + 1])}).holds
    drift = np.linspace(0.0, 1.001, k + 1)  # crosses by a slow drift
    assert not finding_fb6_jumps_out(
        {FB6_RUNS[0]: _fake(T[: k + 1], e=drift, psi=psi[: k + 1])}
    ).holds
    assert not finding_fb6_jumps_out({FB6_RUNS[0]: _fake(T, e=0.5 * psi, psi=psi)}).holds


def _stationary_runs(e_ffw=0.5, e_fb=(0.1, 0.2, 0.3, 0.2, 0.2)) -> dict[str, Result]:
    rng = np.random.default_rng(3)
    runs = {n: _const(e_ffw, 1.0, "feedforward") for n in FFW_RUNS}
    for n, e in zip(FB_RUNS, e_fb, strict=True):
        runs[n] = _fake(T, e=np.full(T.size, e), u=rng.standard_normal(T.size), psi=np.ones(T.size))
    for n in COMBINED_RUNS:
        u = 0.1 * rng.standard_normal(T.size)
        runs[n] = _fake(T, e=np.full(T.size, 0.01), u=u, psi=np.ones(T.size), ctrl="combined")
    return runs


def test_f14_criterion_stationary_regimes():
    assert finding_stationary_regimes(_stationary_runs()).holds
    assert not finding_stationary_regimes(_stationary_runs(e_ffw=0.001)).holds
    assert not finding_stationary_regimes(_stationary_runs(e_fb=(0.2,) * 5)).holds
    runs = _stationary_runs()
    runs[FFW_RUNS[2]] = _fake(T, e=np.full(T.size, 0.5), u=np.sin(T), ctrl="feedforward")
    assert not finding_stationary_regimes(runs).holds  # feedforward input with variance


def test_robust_needs_four_of_five_seeds():
    assert robust(4, 5) and robust(5, 5) and not robust(3, 5)
    assert robust(1, 1) and not robust(0, 1) and not robust(2, 3)
    with pytest.raises(FindingsError, match="n_seeds"):
        robust(2, 1)


def test_robust_findings_counts_seeds():
    # a full fake run set; F1 holds only on the seeds whose P_ffw1 falls back
    ramp = np.clip(T, 0, 10) / 10 * 4 * np.pi
    fell = np.where(T < 6, ramp, np.maximum(0.0, ramp[600] * (1 - (T - 6) / 2)))

    def seed(falls: bool) -> dict[str, Result]:
        runs = _stationary_runs()
        runs.update({n: _const(0.1) for n in FB6_RUNS})
        y = fell if falls else ramp
        runs[FFW_RUNS[0]] = _fake(T, y=y, yref=ramp, ctrl="feedforward", psi=np.ones(T.size))
        return runs

    rf = robust_findings([seed(True)] * 4 + [seed(False)])
    assert [r.id for r in rf] == [f"F{i}" for i in range(1, 15)]
    f1 = rf[0]
    assert isinstance(f1, RobustFinding) and (f1.n_holds, f1.n_seeds) == (4, 5) and f1.holds
    rf = robust_findings([seed(True)] * 3 + [seed(False)] * 2)
    assert rf[0].n_holds == 3 and not rf[0].holds and "3/5" in rf[0].verdict
    with pytest.raises(FindingsError, match="per_seed"):
        robust_findings([])
