"""Sensors: encoder quantisation, backward difference, filters, noise, ideal output."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from servofunnel.core.kernels import compile_functions
from servofunnel.core.systems import torsional_oscillator
from servofunnel.sim.bench import BenchError, EncoderVelocitySensor, IdealSensor, LowPassFilter

MODEL = torsional_oscillator()


def run(block, states, w=None, p=None):
    """Outputs, logs and sensor states for a sequence of plant states [q; v] (N, 2n)."""
    K = compile_functions([block.fn]).kernel(block.name)
    p = block.p if p is None else p
    w = np.zeros((len(states), block.n_w)) if w is None else w
    x = block.x0.copy()
    ys, logs, xs = [], [], []
    for qv, wk in zip(states, w):
        xn, y, lg = K(0.0, x, qv, wk, p)
        x = np.array(xn, dtype=float).reshape(-1)
        assert x.size == block.n_x  # the state keeps its layout
        xs.append(x)
        ys.append(np.array(y, dtype=float).reshape(-1))
        logs.append(np.array(lg, dtype=float).reshape(-1))
    return np.array(ys), np.array(logs), np.array(xs)


def states_for_angles(phi1):
    """Plant states with the given phi1 (other entries irrelevant to the encoder)."""
    phi1 = np.asarray(phi1, dtype=float)
    return np.column_stack(
        [phi1, np.zeros_like(phi1), 99.0 * np.ones_like(phi1), np.zeros_like(phi1)]
    )


CPR = 1000.0
COUNT = 2 * math.pi / CPR  # rad per count


def test_quantisation_is_the_floor_of_the_count():
    sensor = EncoderVelocitySensor(counts_per_rev=CPR, filter=LowPassFilter("none"))
    block = sensor.sample_block(1e-3, MODEL)
    angles = COUNT * np.array([0.5, 1.0 + 1e-6, 2.9999, -0.5, -1.000001, 123.4, -0.0])
    _, _, xs = run(block, states_for_angles(angles))
    np.testing.assert_array_equal(xs[:, 1], [0.0, 1.0, 2.0, -1.0, -2.0, 123.0, 0.0])
    np.testing.assert_array_equal(xs[:, 0], 1.0)  # started after the first sample


def test_velocity_is_the_backward_difference_of_counts():
    dt = 1e-3
    counts = np.array([7, 10, 12, 12, 11, 5, -3])
    sensor = EncoderVelocitySensor(counts_per_rev=CPR, filter=LowPassFilter("none"))
    y, raw, _ = run(sensor.sample_block(dt, MODEL), states_for_angles((counts + 0.5) * COUNT))
    expect = np.concatenate([[0.0], np.diff(counts) * COUNT / dt])  # no previous count at k=0
    np.testing.assert_allclose(raw[:, 0], expect, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(y[:, 0], raw[:, 0])


def _step_counts(n, slope=5):
    counts = slope * np.arange(n)
    return states_for_angles((counts + 0.5) * COUNT), slope * COUNT


@pytest.mark.parametrize("dt", [1e-3, 5e-4])
def test_first_order_filter_step_response(dt):
    fc = 100.0
    states, per_sample = _step_counts(30)
    r = per_sample / dt  # raw velocity for k >= 1
    sensor = EncoderVelocitySensor(counts_per_rev=CPR, filter=LowPassFilter("first_order", fc))
    y, raw, _ = run(sensor.sample_block(dt, MODEL), states)
    a = math.exp(-2 * math.pi * fc * dt)
    k = np.arange(30)
    np.testing.assert_allclose(raw[:, 0], np.where(k == 0, 0.0, r), rtol=1e-14)
    np.testing.assert_allclose(y[:, 0], r * (1 - a**k), rtol=1e-13, atol=1e-12)


def test_butterworth_filter_matches_scipy_design_and_response():
    dt, fc, n = 5e-4, 150.0, 60
    states, _ = _step_counts(n, slope=3)
    sensor = EncoderVelocitySensor(counts_per_rev=CPR, filter=LowPassFilter("butter2", fc))
    y, raw, _ = run(sensor.sample_block(dt, MODEL), states)
    b, a = signal.butter(2, fc, fs=1 / dt)
    np.testing.assert_allclose(y[:, 0], signal.lfilter(b, a, raw[:, 0]), rtol=1e-12, atol=1e-10)
    b0, b1, b2, a1, a2 = LowPassFilter.butter2_coefficients(fc, dt)
    np.testing.assert_allclose([b0, b1, b2], b, rtol=1e-13)
    np.testing.assert_allclose([1.0, a1, a2], a, rtol=1e-13, atol=1e-15)
    # pre-warped bilinear transform: |H| = 1/sqrt(2) exactly at fc, DC gain 1
    _, H = signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=[0.0, fc], fs=1 / dt)
    np.testing.assert_allclose(np.abs(H), [1.0, 1 / math.sqrt(2)], rtol=1e-12)


def test_noise_is_seeded_and_scaled_from_p():
    sensor = EncoderVelocitySensor(counts_per_rev=CPR, filter=LowPassFilter("none"), noise_std=0.3)
    block = sensor.sample_block(1e-3, MODEL)
    t = np.arange(50) * 1e-3
    w1 = block.exo(t, np.random.default_rng(42))
    w2 = block.exo(t, np.random.default_rng(42))
    w3 = block.exo(t, np.random.default_rng(43))
    assert w1.shape == (50, 1) and np.array_equal(w1, w2) and not np.array_equal(w1, w3)
    states = states_for_angles(np.full(50, 0.5 * COUNT))  # at rest: raw velocity 0
    y, raw, _ = run(block, states, w1)
    np.testing.assert_array_equal(raw, 0.0)
    np.testing.assert_allclose(y[:, 0], 0.3 * w1[:, 0], rtol=1e-15)


def test_ideal_sensor_is_the_model_output_plus_noise():
    sensor = IdealSensor(noise_std=0.05)
    block = sensor.sample_block(1e-3, MODEL)
    assert (block.n_x, block.n_in, block.n_w, block.n_out) == (0, 4, 1, 1)
    rng = np.random.default_rng(0)
    states = rng.standard_normal((20, 4))
    w = block.exo(np.arange(20) * 1e-3, np.random.default_rng(1))
    y, _, _ = run(block, states, w)
    np.testing.assert_allclose(y[:, 0], states[:, 2] + 0.05 * w[:, 0], rtol=1e-15, atol=1e-16)
    p = block.p.copy()
    p[-1] = 0.0  # noise off through p, same kernel
    y0, _, _ = run(block, states, w, p=p)
    np.testing.assert_array_equal(y0[:, 0], states[:, 2])


def test_sensor_validation():
    with pytest.raises(BenchError, match="below the Nyquist frequency 500 Hz"):
        EncoderVelocitySensor(filter=LowPassFilter("first_order", 600.0)).sample_block(1e-3, MODEL)
    with pytest.raises(BenchError, match="not the velocity of coordinate 'phi1'"):
        EncoderVelocitySensor().sample_block(1e-3, torsional_oscillator(output="angle"))
    with pytest.raises(BenchError, match="not the velocity of coordinate 'phi2'"):
        EncoderVelocitySensor(coordinate="phi2").sample_block(1e-3, MODEL)
    with pytest.raises(BenchError, match="kind must be one of"):
        LowPassFilter("butter4")
    with pytest.raises(BenchError, match="counts_per_rev must be finite and > 0"):
        EncoderVelocitySensor(counts_per_rev=0)
    with pytest.raises(BenchError, match="noise_std must be finite and >= 0"):
        IdealSensor(noise_std=-1.0)
    enc = EncoderVelocitySensor()
    assert enc.counts_per_rev == 10000.0 and enc.filter.kind == "first_order"
    assert enc.filter.cutoff_hz == 100.0
    assert enc.sample_block(1e-3, MODEL).log_names == ("v_raw",)


@pytest.mark.parametrize("kind", ["first_order", "butter2", "none"])
@pytest.mark.parametrize(("fc", "dt"), [(100.0, 1e-3), (150.0, 5e-4), (100.0, 1.0 / 700.0)])
def test_filter_coefficients_once_per_run_equal_the_per_sample_form_to_the_bit(kind, fc, dt):
    """The block's coefficients from p (computed once) give what apply() computes each sample."""
    import casadi as ca

    filt = LowPassFilter(kind, fc)
    z, r = ca.SX.sym("z", filt.n_state), ca.SX.sym("r")
    fcs = ca.SX.sym("fc")
    coef = filt.coefficients(dt)
    cs = ca.SX.sym("c", coef.size)
    z_a, y_a = filt.apply(z, r, fcs, dt)  # dt a constant, the cutoff a symbol (as before)
    z_s, y_s = filt.step(z, r, [cs[i] for i in range(coef.size)])
    per_sample = ca.Function("a", [z, r, fcs], [ca.vertcat(z_a, y_a)])
    once = ca.Function("s", [z, r, cs], [ca.vertcat(z_s, y_s)])
    rng = np.random.default_rng(4)
    for _ in range(300):
        zk, rk = rng.standard_normal(filt.n_state) * 50.0, rng.standard_normal() * 50.0
        a = np.asarray(per_sample(zk, rk, fc), dtype=float)
        b = np.asarray(once(zk, rk, coef), dtype=float)
        assert np.array_equal(a, b)
    if kind == "butter2":  # the numbers are the design's (independent: scipy)
        b, a = signal.butter(2, fc, fs=1.0 / dt)
        D, b1, a1, a2 = coef
        np.testing.assert_allclose([1.0 / D, b1, 1.0 / D, a1, a2], [*b, *a[1:]], rtol=1e-12)
    elif kind == "first_order":
        assert coef[0] == pytest.approx(math.exp(-2.0 * math.pi * fc * dt), rel=1e-15)
