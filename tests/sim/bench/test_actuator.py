"""Actuator: delay, saturation, gain, exact first-order lag, block layout."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from servofunnel.core.kernels import compile_functions
from servofunnel.sim.bench import Actuator, BenchError


def run(block, inputs, p=None):
    """Outputs (N, n_sub*m) and logs (N, m) for a sequence of controller inputs (N, m)."""
    K = compile_functions([block.fn]).kernel(block.name)
    p = block.p if p is None else p
    x = block.x0.copy()
    outs, logs = [], []
    for u in inputs:
        xn, out, lg = K(0.0, x, np.atleast_1d(u), np.zeros(0), p)
        x = np.array(xn, dtype=float).reshape(-1)
        assert x.size == block.n_x  # the state keeps its layout
        outs.append(np.array(out, dtype=float).reshape(-1))
        logs.append(np.array(lg, dtype=float).reshape(-1))
    return np.array(outs), np.array(logs)


def test_gain_saturation_and_substep_major_layout():
    act = Actuator(gain=[2.0, -3.0], saturation=[1.0, 0.5])
    block = act.sample_block(1e-3, n_sub=3, m=2)
    assert (block.n_x, block.n_in, block.n_out, block.n_w) == (0, 2, 6, 0)
    assert block.log_names == ("tau[0]", "tau[1]")
    u = np.array([[0.5, 0.2], [4.0, -0.9], [-7.0, 0.5]])
    out, log = run(block, u)
    applied = np.clip(u, [-1.0, -0.5], [1.0, 0.5]) * [2.0, -3.0]
    np.testing.assert_array_equal(out, np.tile(applied, 3))  # [sub0: u0 u1, sub1: ..., sub2]
    np.testing.assert_array_equal(log, applied)


def test_no_saturation_passes_everything():
    block = Actuator(gain=12.5, saturation=None).sample_block(5e-4, 4, 1)
    assert np.isinf(block.p[1])
    out, _ = run(block, [[1e6], [-3.0]])
    np.testing.assert_array_equal(out, [[12.5e6] * 4, [-37.5] * 4])


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_delay_applies_u_k_minus_d_and_zeros_before(delay):
    u = np.arange(1.0, 9.0)[:, None]
    block = Actuator(gain=1.0, saturation=None, delay=delay).sample_block(1e-3, 2, 1)
    assert block.n_x == delay
    _, log = run(block, u)
    expect = np.concatenate([np.zeros(delay), u[: u.size - delay, 0]])
    np.testing.assert_array_equal(log[:, 0], expect)


def test_lag_substep_torque_is_the_exact_mean_of_the_lagged_torque():
    """Independent reference: solve_ivp of T tau' = tau_c - tau, averaged by dense output."""
    dt, ns, T, g = 1e-3, 4, 3e-4, 12.5
    rng = np.random.default_rng(3)
    u = rng.uniform(-1.2, 1.2, 12)
    act = Actuator(gain=g, saturation=1.0, lag=T, delay=1)
    out, log = run(act.sample_block(dt, ns, 1), u[:, None])
    u_applied = np.concatenate([[0.0], np.clip(u[:-1], -1, 1)])  # delay 1, saturation
    h = dt / ns
    tau0 = 0.0
    ref = []
    for uk in u_applied:
        tc = g * uk
        sol = solve_ivp(
            lambda t, y, tc=tc: [(tc - y[0]) / T, y[0]],
            (0, dt),
            [tau0, 0.0],
            rtol=1e-12,
            atol=1e-14,
            dense_output=True,
        )
        integral = sol.sol(np.arange(ns + 1) * h)[1]
        ref.append(np.diff(integral) / h)
        tau0 = sol.y[0, -1]
    ref = np.array(ref)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(log[:, 0], ref.mean(axis=1), rtol=0, atol=1e-9)


def test_lag_step_response_closed_form_and_lag_through_p():
    dt, T = 1e-3, 2e-4
    block = Actuator(gain=1.0, saturation=None, lag=T).sample_block(dt, 1, 1)
    _, log = run(block, np.ones((3, 1)))
    a = np.exp(-dt / T)
    # mean of 1 - exp(-t/T) over [k dt, (k+1) dt)
    expect = [1.0 - T / dt * (1 - a) * a**k for k in range(3)]
    np.testing.assert_allclose(log[:, 0], expect, rtol=0, atol=1e-14)
    other = Actuator(gain=1.0, saturation=None, lag=1e-4).sample_block(dt, 1, 1)
    assert other.fn is block.fn  # another time constant, same function: only p differs
    _, log2 = run(block, np.ones((1, 1)), p=other.p)
    assert log2[0, 0] == pytest.approx(1.0 - 1e-4 / dt * (1 - np.exp(-dt / 1e-4)), abs=1e-14)


def test_actuator_validation():
    with pytest.raises(BenchError, match="gain must be finite and non-zero"):
        Actuator(gain=0.0)
    with pytest.raises(BenchError, match="saturation must be > 0"):
        Actuator(saturation=-1.0)
    with pytest.raises(BenchError, match="lag must be a time constant > 0"):
        Actuator(lag=0.0)
    with pytest.raises(BenchError, match="delay must be an integer >= 0"):
        Actuator(delay=1.5)
    with pytest.raises(BenchError, match="m = 1 entries"):
        Actuator(gain=[1.0, 2.0]).sample_block(1e-3, 2, 1)
    with pytest.raises(BenchError, match="n_sub must be an integer >= 1"):
        Actuator().sample_block(1e-3, 0, 1)
    act = Actuator()
    assert (act.gain, act.saturation, act.lag, act.delay) == (12.5, 10.0, None, 0)


@pytest.mark.parametrize("delay", [0, 1, 2])
@pytest.mark.parametrize("lag", [None, 1e-4])
@pytest.mark.parametrize("m", [1, 2])
def test_state_layout(delay, lag, m):
    block = Actuator(gain=1.0, lag=lag, delay=delay).sample_block(1e-3, 3, m)
    n_x = delay * m + (m if lag is not None else 0)
    assert block.fn.numel_out(0) == block.n_x == n_x
    assert block.fn.numel_out(1) == 3 * m and block.fn.numel_out(2) == m


@pytest.mark.parametrize(("fn", "zeta"), [(300.0, 0.2), (1000.0, 0.7), (2500.0, 0.05)])
def test_current_loop_substep_torque_is_the_exact_mean_of_the_second_order_torque(fn, zeta):
    """Independent reference: solve_ivp of tau'' + 2 zeta w tau' + w^2 tau = w^2 tau_c."""
    dt, ns, g = 1e-3, 4, 12.5
    w = 2 * np.pi * fn
    rng = np.random.default_rng(5)
    u = rng.uniform(-1, 1, size=(6, 1))
    act = Actuator(gain=g, saturation=None, current_loop=(fn, zeta))
    block = act.sample_block(dt, ns, 1)
    # [g, sat, w, zeta, dt, exp(A h) (4), -2 zeta / w, w^2]
    assert block.n_x == 2 and block.p.size == 11 and block.p[4] == dt
    out, log = run(block, u)
    h = dt / ns
    z = np.zeros(2)
    for k, uk in enumerate(u[:, 0]):
        tc = g * uk
        for j in range(ns):
            sol = solve_ivp(
                lambda _t, y, tc=tc: [y[1], w * w * (tc - y[0]) - 2 * zeta * w * y[1], y[0]],
                (0, h),
                [z[0], z[1], 0.0],
                rtol=1e-12,
                atol=1e-14,
            )
            z = sol.y[:2, -1]
            assert out[k, j] == pytest.approx(sol.y[2, -1] / h, rel=1e-8, abs=1e-10)
        assert log[k, 0] == pytest.approx(out[k].mean(), rel=1e-12)


def test_current_loop_step_settles_to_the_static_gain_and_peaks_per_closed_form():
    fn, zeta, dt = 200.0, 0.3, 1e-4
    block = Actuator(gain=2.0, saturation=None, current_loop=(fn, zeta)).sample_block(dt, 1, 1)
    out, _ = run(block, np.ones((400, 1)))
    assert out[-1, 0] == pytest.approx(2.0, rel=1e-6)
    # overshoot of a second-order step: exp(-pi zeta / sqrt(1 - zeta^2)) (sampled as means,
    # so slightly below the continuous peak)
    over = (out.max() - 2.0) / 2.0
    assert over == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=0.05)


def test_current_loop_validation():
    with pytest.raises(BenchError, match="either lag or current_loop"):
        Actuator(lag=1e-4, current_loop=(1000.0, 0.5))
    with pytest.raises(BenchError, match="zeta must be in"):
        Actuator(current_loop=(1000.0, 1.0))
    with pytest.raises(BenchError, match="f_n must be > 0"):
        Actuator(current_loop=(0.0, 0.5))
    with pytest.raises(BenchError, match="current_loop must be"):
        Actuator(current_loop=(1.0,))
