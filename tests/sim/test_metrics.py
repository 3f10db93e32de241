"""Tests of servofunnel.sim.metrics against closed-form integrals and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.sim.metrics import (
    MetricsError,
    max_normalised_error,
    paper_metrics,
    rms,
    time_outside,
)


def grid(dt: float, t_end: float = 15.0) -> np.ndarray:
    return np.arange(round(t_end / dt) + 1) * dt


def test_constant_input_and_sine_error_match_closed_form_integrals():
    t = grid(1e-3)
    u = np.full_like(t, 2.0)
    e = np.sin(t)
    m = paper_metrics(t, u, e)
    assert set(m) == {"u_sum_t", "e_sum_t", "sigma2_u_s", "e_sum_s"}
    # int_0^10 4 dt = 40 (the trapezoid rule is exact for constants)
    assert m["u_sum_t"] == pytest.approx(40.0, rel=1e-13)
    assert m["sigma2_u_s"] == pytest.approx(0.0, abs=1e-24)
    # int sin^2 = t/2 - sin(2t)/4; trapezoid error <= (b - a) h^2 / 12 * max|f''|, max|f''| = 2
    exact_t = 5.0 - math.sin(20.0) / 4.0
    exact_s = 2.5 - (math.sin(30.0) - math.sin(20.0)) / 4.0
    assert abs(m["e_sum_t"] - exact_t) <= 2 * 10 * 1e-6 / 12
    assert abs(m["e_sum_s"] - exact_s) <= 2 * 5 * 1e-6 / 12


def test_trapezoid_error_is_second_order_in_the_sampling_period():
    exact = 5.0 - math.sin(20.0) / 4.0
    errs = []
    for dt in (1e-2, 5e-3, 2.5e-3):
        t = grid(dt)
        errs.append(abs(paper_metrics(t, np.zeros_like(t), np.sin(t))["e_sum_t"] - exact))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(3.8 < r < 4.2 for r in ratios), ratios


def test_integrals_equal_numpy_trapezoid_on_the_exact_closed_masks():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.001, 0.03, 900))  # non-uniform, not aligned with 10 or 15
    t = t[t <= 15.5]
    u = rng.normal(size=t.size)
    e = rng.normal(size=t.size)
    m = paper_metrics(t, u, e)
    mt = (t >= 0.0) & (t <= 10.0)
    ms = (t >= 10.0) & (t <= 15.0)
    assert m["u_sum_t"] == float(np.trapezoid(u[mt] ** 2, t[mt]))
    assert m["e_sum_t"] == float(np.trapezoid(e[mt] ** 2, t[mt]))
    assert m["e_sum_s"] == float(np.trapezoid(e[ms] ** 2, t[ms]))
    assert m["sigma2_u_s"] == pytest.approx(float(np.mean((u[ms] - u[ms].mean()) ** 2)), rel=1e-14)


def test_variance_is_the_population_variance():
    t = np.arange(16.0)  # stationary window [10, 15] holds t = 10..15: N = 6 samples
    u = np.zeros(16)
    u[15] = 6.0  # mean 1; sum of squared deviations 5 * 1 + 25 = 30
    m = paper_metrics(t, u, np.zeros(16))
    assert m["sigma2_u_s"] == pytest.approx(30.0 / 6.0)  # 1/N, not 1/(N-1) = 6
    assert m["sigma2_u_s"] != pytest.approx(30.0 / 5.0)


def test_sample_at_t_10_belongs_to_both_windows():
    t = np.arange(16.0)
    e = np.zeros(16)
    e[10] = 1.0  # only the sample at t = 10 is non-zero: half a unit trapezoid in each window
    u = np.zeros(16)
    u[10] = 2.0
    m = paper_metrics(t, u, e)
    assert m["e_sum_t"] == 0.5
    assert m["e_sum_s"] == 0.5
    assert m["u_sum_t"] == 2.0
    # u = [2, 0, 0, 0, 0, 0] over the stationary window: var = 4/6 - (2/6)^2
    assert m["sigma2_u_s"] == pytest.approx(4 / 6 - 1 / 9)


def test_vector_signals_use_the_euclidean_norm_and_summed_variances():
    t = grid(1e-3)
    u = np.column_stack([np.full_like(t, 1.0), np.full_like(t, 2.0)])
    e = np.column_stack([np.sin(t), np.cos(t)])  # ||e||^2 = 1
    m = paper_metrics(t, u, e)
    assert m["u_sum_t"] == pytest.approx(50.0, rel=1e-13)
    assert m["e_sum_t"] == pytest.approx(10.0, rel=1e-13)
    assert m["e_sum_s"] == pytest.approx(5.0, rel=1e-13)
    rng = np.random.default_rng(2)
    u2 = rng.normal(size=(t.size, 3)) * [1.0, 2.0, 3.0]
    m2 = paper_metrics(t, u2, e)
    ms = t >= 10.0
    cov = np.cov(u2[ms].T, bias=True)
    assert m2["sigma2_u_s"] == pytest.approx(np.trace(cov), rel=1e-12)
    assert m2["sigma2_u_s"] == pytest.approx(
        sum(paper_metrics(t, u2[:, i], e)["sigma2_u_s"] for i in range(3)), rel=1e-12
    )


def test_runs_that_end_early_use_the_available_samples_and_nan_for_empty_windows():
    full = grid(1e-3)
    t = full[full <= 5.0]
    m = paper_metrics(t, np.ones_like(t), np.zeros_like(t))
    assert m["u_sum_t"] == pytest.approx(5.0)
    assert math.isnan(m["sigma2_u_s"]) and math.isnan(m["e_sum_s"])
    # ending exactly at t = 10: one stationary sample -> NaN
    t10 = full[:10001]
    assert t10[-1] == 10.0
    m10 = paper_metrics(t10, np.ones_like(t10), np.ones_like(t10))
    assert math.isnan(m10["e_sum_s"]) and math.isnan(m10["sigma2_u_s"])
    assert m10["e_sum_t"] == pytest.approx(10.0)
    # two stationary samples: finite
    t2 = full[:10002]
    m2 = paper_metrics(t2, np.ones_like(t2), np.ones_like(t2))
    assert m2["e_sum_s"] == pytest.approx(1e-3)
    assert m2["sigma2_u_s"] == 0.0
    # a single-sample run: every metric NaN
    m1 = paper_metrics(np.array([0.0]), np.array([1.0]), np.array([1.0]))
    assert all(math.isnan(v) for v in m1.values())


def test_custom_windows():
    t = grid(1e-3, 4.0)
    m = paper_metrics(t, np.ones_like(t), t, transient=(0.0, 2.0), stationary=(2.0, 4.0))
    assert m["u_sum_t"] == pytest.approx(2.0)
    assert m["e_sum_t"] == pytest.approx(8.0 / 3.0, rel=1e-6)
    assert m["e_sum_s"] == pytest.approx((64.0 - 8.0) / 3.0, rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"u": np.zeros(5)}, r"u: must have shape \(4,\)"),
        ({"e": np.zeros((4, 2, 1))}, r"e: must have shape"),
        ({"t": np.array([0.0, 1.0, 1.0, 2.0])}, "t: must be strictly increasing"),
        ({"t": np.zeros((4, 1))}, "t: must be one-dimensional"),
        ({"t": np.array([0.0, 1.0, np.nan, 2.0])}, "t: must be finite"),
        ({"transient": (10.0, 0.0)}, "transient: must satisfy start < end"),
        ({"stationary": (1.0,)}, "stationary: must be a pair"),
    ],
)
def test_invalid_input_is_rejected_with_the_field_named(kwargs, match):
    args = {"t": np.arange(4.0), "u": np.zeros(4), "e": np.zeros(4)}
    args.update(kwargs)
    with pytest.raises(MetricsError, match=match):
        paper_metrics(**args)


@settings(max_examples=60, deadline=None)
@given(
    shift=st.floats(-100, 100),
    scale=st.floats(-10, 10),
    seed=st.integers(0, 2**32 - 1),
)
def test_variance_is_shift_invariant_and_scales_quadratically(shift, scale, seed):
    t = grid(0.05)
    u = np.random.default_rng(seed).normal(size=t.size)
    e = np.zeros_like(t)
    base = paper_metrics(t, u, e)["sigma2_u_s"]
    assert paper_metrics(t, u + shift, e)["sigma2_u_s"] == pytest.approx(base, rel=1e-9)
    assert paper_metrics(t, scale * u, e)["sigma2_u_s"] == pytest.approx(
        scale**2 * base, rel=1e-12, abs=1e-300
    )
    # and the error integral scales quadratically with the error
    assert paper_metrics(t, u, scale * u)["e_sum_t"] == pytest.approx(
        scale**2 * paper_metrics(t, u, u)["e_sum_t"], rel=1e-12, abs=1e-300
    )


def test_time_outside_finds_the_first_sample_on_or_beyond_the_boundary():
    t = np.arange(16.0)
    e = 0.1 * t
    assert time_outside(t, e, 1.0) == 10.0  # ||e|| = 1.0 >= psi: on the boundary counts
    assert time_outside(t, e, 2.0) is None
    psi = 2.0 - 0.1 * t  # shrinking funnel: 0.1 t >= 2 - 0.1 t at t = 10
    assert time_outside(t, e, psi) == 10.0
    ev = np.column_stack([0.3 * np.ones(16), 0.4 * np.ones(16)])  # ||e|| = 0.5
    assert time_outside(t, ev, 0.5 + 1e-12) is None
    assert time_outside(t, ev, 0.5) == 0.0
    e_nan = np.zeros(16)
    e_nan[7] = np.nan
    assert time_outside(t, e_nan, 1.0) == 7.0
    with pytest.raises(MetricsError, match="psi: funnel radius must be > 0"):
        time_outside(t, e, 0.0)
    with pytest.raises(MetricsError, match=r"psi: must be a scalar or have shape \(16,\)"):
        time_outside(t, e, np.ones(3))


def test_max_normalised_error():
    e = np.column_stack([np.array([3.0, 0.3]), np.array([4.0, 0.4])])
    assert max_normalised_error(e, np.array([10.0, 0.5])) == pytest.approx(1.0)
    assert max_normalised_error(e, 10.0) == pytest.approx(0.5)
    with pytest.raises(MetricsError, match="e: must have at least one sample"):
        max_normalised_error(np.zeros(0), 1.0)


def test_rms_sample_and_time_averages():
    n = 64
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    x = 3.0 * np.sin(t)
    # uniform grid over whole periods: both averages of sin^2 are exactly 1/2
    assert rms(x[:-1]) == pytest.approx(3.0 / math.sqrt(2.0), rel=1e-13)
    assert rms(x, t) == pytest.approx(3.0 / math.sqrt(2.0), rel=1e-13)
    assert rms(np.column_stack([3.0 * np.sin(t), 3.0 * np.cos(t)]), t) == pytest.approx(3.0)
    with pytest.raises(MetricsError, match="needs at least 2 samples"):
        rms(np.ones(1), np.zeros(1))
    with pytest.raises(MetricsError, match=r"t: must have shape \(3,\)"):
        rms(np.ones(3), np.arange(4.0))


def test_run_windows_follow_the_reference_or_two_thirds():
    from servofunnel.sim.metrics import run_windows

    assert run_windows(15.0, 10.0) == ((0.0, 10.0), (10.0, 15.0))  # the paper's
    assert run_windows(3.0, 10.0) == ((0.0, 2.0), (2.0, 3.0))  # transition beyond the run
    assert run_windows(3.0) == ((0.0, 2.0), (2.0, 3.0))
    assert run_windows(3.0, 1.0) == ((0.0, 1.0), (1.0, 3.0))
    with pytest.raises(MetricsError, match="duration"):
        run_windows(0.0)
