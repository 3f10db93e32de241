"""Funnel controller of relative degree r (SPEC A.1) against independent solutions."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from servofunnel.core.feedback import (
    DerivativeObserver,
    ExponentialFunnel,
    FunnelController,
    FunnelError,
    HigherOrderFunnelController,
)
from servofunnel.core.model import MultibodyModel
from servofunnel.core.reference import PolynomialTransition
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant
from servofunnel.sim.simulator import Simulator

REF = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
FUNNEL = ExponentialFunnel(1.0, 1.0, 0.1)


@settings(max_examples=30, deadline=None)
@given(t=st.floats(0.0, 3.0), frac=st.floats(-0.99, 0.99))
def test_r1_is_the_papers_law_divided_by_psi(t, frac):
    r_ctrl = HigherOrderFunnelController(REF, FUNNEL, relative_degree=1)
    paper = FunnelController(REF, FUNNEL)
    r_ctrl.reset(0.0, 1e-3)
    paper.reset(0.0, 1e-3)
    y = REF(t)[0] + frac * FUNNEL(t)
    u_r = r_ctrl.step(t, [y])[0]
    assert u_r * FUNNEL(t) == pytest.approx(paper.step(t, [y])[0], rel=1e-12, abs=1e-15)


def test_deadbeat_observer_is_backward_difference_and_poles_placed():
    obs = DerivativeObserver(2, 1e-3)
    np.testing.assert_allclose(obs.L, [1.0, 1e3], rtol=1e-12)
    for r in (2, 3, 4):
        o = DerivativeObserver(r, 1e-3, 200.0)
        C = np.zeros(r)
        C[0] = 1.0
        closed = (np.eye(r) - np.outer(o.L, C)) @ o.A
        # an r-fold eigenvalue is ill-conditioned: compare the characteristic polynomial
        np.testing.assert_allclose(np.poly(closed), np.poly([o.pole] * r), atol=1e-9)
    with pytest.raises(FunnelError, match="bandwidth"):
        HigherOrderFunnelController(REF, FUNNEL, bandwidth=-1.0)
    with pytest.raises(FunnelError, match="relative_degree"):
        HigherOrderFunnelController(REF, FUNNEL, relative_degree=0)


def _double_integrator_bench() -> Bench:
    q, v, u = ca.SX.sym("q"), ca.SX.sym("v"), ca.SX.sym("u")
    model = MultibodyModel(q, v, u, ca.SX(1.0), ca.SX(0.0), ca.SX(1.0), q, name="dint")
    return Bench(
        model=model,
        plant=Plant(model, substeps=4),
        actuator=Actuator(gain=1.0, saturation=None, lag=None, delay=0),
        sensor=IdealSensor(),
    )


def _continuous(T: float) -> tuple[np.ndarray, np.ndarray]:
    """The law in continuous time with exact derivatives (solve_ivp, rtol 1e-10)."""

    def rhs(t, z):
        psi = FUNNEL(t)
        e, ed = z[0] - REF(t)[0], z[1] - REF(t, 1)[0]
        w1 = e / psi
        w2 = ed / psi + w1 / (1 - w1 * w1)
        return [z[1], -w2 / (1 - w2 * w2)]

    t_eval = np.linspace(0.0, T, 2001)
    sol = solve_ivp(rhs, (0.0, T), [0.3, 0.0], rtol=1e-10, atol=1e-12, t_eval=t_eval)
    return sol.t, sol.y[0]


def test_double_integrator_simulator_converges_to_continuous_law():
    T = 3.0
    tc, yc = _continuous(T)
    bench = _double_integrator_bench()
    errs = []
    for rate in (4000.0, 8000.0, 16000.0):
        ctrl = HigherOrderFunnelController(REF, FUNNEL, relative_degree=2, on_boundary="saturate")
        res = Simulator(bench, ctrl, rate).run(T, q0=[0.3], v0=[0.0])
        assert res.status == "ok"
        assert np.max(res.signals["w_norm"]) < 1.0  # all error variables below 1
        y = np.interp(tc, res.t, res.signals["y"])
        errs.append(np.max(np.abs(y - yc)))
    # first order in dt (backward-difference derivative, zero-order hold)
    assert errs[2] < 2e-3
    assert 1.6 < errs[0] / errs[1] < 2.5 and 1.6 < errs[1] / errs[2] < 2.5


class _PythonOnly:
    """Wrap a controller so that the simulator takes the Python step path."""

    def __init__(self, inner):
        self.inner = inner
        self.reference, self.m, self.log_names = inner.reference, inner.m, inner.log_names

    def reset(self, t0=0.0, dt=None):
        self.inner.reset(t0, dt)

    def step(self, t, y):
        return self.inner.step(t, y)

    @property
    def last(self):
        return self.inner.last

    def sample_block(self, dt):
        return None


def test_compiled_block_and_python_step_agree():
    bench = _double_integrator_bench()
    make = lambda: HigherOrderFunnelController(REF, FUNNEL, relative_degree=2, bandwidth=500.0)  # noqa: E731
    a = Simulator(bench, make(), 2000.0).run(2.0, q0=[0.3], v0=[0.0])
    b = Simulator(bench, _PythonOnly(make()), 2000.0).run(2.0, q0=[0.3], v0=[0.0])
    assert a.meta["compiled"] and not b.meta["compiled"]
    np.testing.assert_allclose(a.signals["u"], b.signals["u"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.signals["e_d1"], b.signals["e_d1"], rtol=1e-10, atol=1e-12)


def test_torsional_angle_output_with_servo_constraint_feedforward():
    """Output phi1 (r = 2): feedforward (servo-constraints) + HigherOrderFunnelController."""
    exp = load_experiment("angle_rd2_1kHz", ["duration=12.0"])
    res = simulate_experiment(exp)
    assert res.status == "ok"
    assert res.meta["group"] == "higher_order"
    assert np.max(res.signals["outside"]) == 0.0  # every ||w_k|| < 1 at every sample
    assert np.all(np.abs(res.signals["e"]) < res.signals["psi"])
    assert abs(res.signals["y_true"][-1] - 20 * math.pi) < 0.2
