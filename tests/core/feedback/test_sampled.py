"""Sampled-data funnel controller (SPEC A.2): the funnel holds *between* samples.

Each plant is integrated exactly enough (scipy ``solve_ivp``, rtol 1e-10) piecewise over
every held interval; ``||w_r(t)||`` is checked on a fine grid of the continuous solution,
not only at the samples.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from servofunnel.core.feedback import (
    ExponentialFunnel,
    FunnelError,
    SampledFunnelController,
    SamplingTimeError,
    SamplingTimeWarning,
    paper_funnel,
    sampled_funnel_design,
)
from servofunnel.core.reference import CallableReference, paper_reference
from servofunnel.core.twodof import TwoDOFController
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import simulate

A, G = 0.5, 1.5  # rd1 plant y' = A sin(y) + G u, with G in [1, 2]
FUNNEL = ExponentialFunnel(1.0, 1.0, 0.5)


def _sine(amp: float):
    return CallableReference(
        lambda t: np.array([amp * np.sin(t)]),
        m=1,
        derivatives=[lambda t: np.array([amp * np.cos(t)])],
    )


def _run(ctrl, rhs, x0, tau, T, r, n_fine=6):
    """Sample, hold, integrate; return fine times, states, sampled inputs."""
    ctrl.reset(0.0, tau)
    x = np.array(x0, dtype=float)
    ts, xs, us = [], [], []
    for k in range(round(T / tau)):
        t0 = k * tau
        meas = x[:r]
        u = float(ctrl.step(t0, meas)[0])
        us.append(u)
        sol = solve_ivp(
            lambda t, z, u=u: rhs(t, z, u),
            (t0, t0 + tau),
            x,
            rtol=1e-10,
            atol=1e-12,
            t_eval=np.linspace(t0, t0 + tau, n_fine),
        )
        ts.append(sol.t[:-1])
        xs.append(sol.y[:, :-1])
        x = sol.y[:, -1]
    return np.concatenate(ts), np.concatenate(xs, axis=1), np.array(us)


def _w(ref, funnel, t, y, yd=None):
    psi = funnel(t)
    e = y - np.asarray(ref(t)).reshape(-1)
    w1 = e / psi
    if yd is None:
        return [w1]
    ed = yd - np.asarray(ref(t, 1)).reshape(-1)
    return [w1, ed / psi + w1 / (1.0 - w1**2)]


def _kappa0_rd1(amp: float) -> float:
    # |w'| <= phi_sup (|f| + |y_ref'|) + sup |psi'| / psi with u = 0, ||w|| <= 1
    phi_sup = 1.0 / FUNNEL.inf
    return phi_sup * (A + amp) + FUNNEL.q * FUNNEL.s / (FUNNEL.s + FUNNEL.c)


def test_design_formulas():
    d = sampled_funnel_design(kappa0=2.0, g_min=1.0, g_max=2.0, funnel=FUNNEL, lam=0.5)
    phi_inf, phi_sup = 1 / 1.5, 1 / 0.5
    beta = 2 * 2.0 / (1.0 * phi_inf)
    kappa1 = 2.0 + phi_sup * 2.0 * beta / 0.5
    assert d.beta == pytest.approx(beta)
    assert d.kappa1 == pytest.approx(kappa1)
    assert d.tau_max == pytest.approx(min(2.0 / kappa1**2, 0.5 / 2.0))
    assert d.u_max == pytest.approx(beta / 0.5)
    with pytest.raises(FunnelError, match="lam"):
        sampled_funnel_design(2.0, 1.0, 2.0, FUNNEL, 1.0)
    with pytest.raises(FunnelError, match="g_max"):
        sampled_funnel_design(2.0, 2.0, 1.0, FUNNEL, 0.5)


def test_torsional_bench_design_numbers():
    """The worst-case numbers quoted in the module docstring."""
    d = sampled_funnel_design(100.0, 12.5 / 0.136, 12.5 / 0.136, paper_funnel("P_fb6"), 0.5)
    assert d.beta == pytest.approx(11.53, rel=1e-3)
    assert d.tau_max == pytest.approx(1.95e-6, rel=1e-2)
    with pytest.warns(SamplingTimeWarning, match=r"tau = 0.001 s .* tau_max = 1.9"):
        assert not d.check(1e-3)
    with pytest.raises(SamplingTimeError, match="exceeds the admissible"):
        d.check(1e-3, "raise")
    assert d.check(1e-6, "raise")


def test_rd1_inside_between_samples_at_design_rate():
    ref = _sine(0.5)
    d = sampled_funnel_design(_kappa0_rd1(0.5), 1.0, 2.0, FUNNEL, 0.5)
    ctrl = SampledFunnelController(ref, FUNNEL, design=d, on_tau_violation="raise")
    tau = d.tau_max
    t, x, u = _run(ctrl, lambda t, z, u: [A * np.sin(z[0]) + G * u], [0.3], tau, 2.0, 1)
    (w1,) = _w(ref, FUNNEL, t, x[0])
    assert np.max(np.abs(w1)) < 1.0
    assert np.max(np.abs(u)) <= d.beta / d.lam * (1 + 1e-12)
    assert np.any(u != 0.0)  # the input was active (the test is not trivial)


def test_rd1_far_above_the_bound_leaves_the_funnel():
    ref = _sine(0.5)
    d = sampled_funnel_design(_kappa0_rd1(0.5), 1.0, 2.0, FUNNEL, 0.5)
    tau = 400 * d.tau_max
    ctrl = SampledFunnelController(ref, FUNNEL, design=d, on_boundary="saturate")
    with pytest.warns(SamplingTimeWarning):
        t, x, _ = _run(ctrl, lambda t, z, u: [A * np.sin(z[0]) + G * u], [0.3], tau, 4.0, 1, 40)
    (w1,) = _w(ref, FUNNEL, t, x[0])
    assert np.max(np.abs(w1)) >= 1.0  # the error left the funnel between samples


def _rd2(t, z, u):
    return [z[1], -np.sin(z[0]) - 0.2 * z[1] + u]


def test_rd2_inside_between_samples_tuned():
    ref = _sine(0.5)
    ctrl = SampledFunnelController(
        ref, FUNNEL, lam=0.5, beta=20.0, relative_degree=2, derivatives="measured"
    )
    t, x, u = _run(ctrl, _rd2, [0.0, 0.0], 1e-3, 3.0, 2)
    w1, w2 = _w(ref, FUNNEL, t, x[0], x[1])
    assert np.max(np.abs(w1)) < 1.0 and np.max(np.abs(w2)) < 1.0
    assert np.max(np.abs(u)) <= 20.0 / 0.5 * (1 + 1e-12)
    assert np.any(u != 0.0)


def test_rd2_far_above_leaves_the_funnel():
    ref = _sine(0.5)
    ctrl = SampledFunnelController(
        ref,
        FUNNEL,
        lam=0.5,
        beta=20.0,
        relative_degree=2,
        derivatives="measured",
        on_boundary="saturate",
    )
    t, x, _ = _run(ctrl, _rd2, [0.0, 0.0], 0.2, 4.0, 2, 40)
    w1, w2 = _w(ref, FUNNEL, t, x[0], x[1])
    assert max(np.max(np.abs(w1)), np.max(np.abs(w2))) >= 1.0


def test_drop_in_feedback_on_torsional_bench():
    """Compiled block inside the 2-DOF controller: ok, |u_fb| <= beta / lambda."""
    fb = SampledFunnelController(paper_reference(), paper_funnel("P_fb6"), lam=0.3, beta=0.5)
    res = simulate(torsional_bench(), TwoDOFController(None, fb), 1000.0, 15.0)
    assert res.status == "ok"
    assert np.max(np.abs(res.signals["u_fb"])) <= 0.5 / 0.3 + 1e-12
    assert np.all(np.abs(res.signals["e"]) < res.signals["psi"])


def test_experiment_file_and_python_path_agree():
    exp = load_experiment("sampled_combined_P6_1kHz")
    res = simulate_experiment(exp)
    assert res.status == "ok"
    assert res.meta["group"] == "sampled"
    # the Python step path gives the same inputs as the compiled block (first 0.5 s)
    fb = SampledFunnelController(paper_reference(), paper_funnel("P_fb6"), lam=0.3, beta=0.5)
    fb.reset(0.0, 1e-3)
    y, t = res.signals["y"], res.t
    for k in range(0, 500, 7):
        assert fb.step(t[k], [y[k]])[0] == pytest.approx(res.signals["u_fb"][k], abs=1e-12)
