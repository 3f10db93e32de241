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
    compare_table,
    count_step,
    evaluate_findings,
    exit_time,
    finding_combined_best,
    finding_combined_holds,
    finding_fb6_rates,
    finding_feedback_lag,
    finding_ffw_best,
    finding_ffw_no_friction,
    required_runs,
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
    for fid in ("F1", "F2", "F3", "F4", "F5", "F6"):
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
    assert [f.id for f in fs] == ["F1", "F2", "F3", "F4", "F5", "F6"]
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
        required_runs("F9")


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
