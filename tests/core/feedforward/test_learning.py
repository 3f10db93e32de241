"""Learning feedforward (RLS on f_act, f_fric) on the simulated bench, funnel-safeguarded."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedback import FunnelController, paper_funnel
from servofunnel.core.feedforward import (
    LearningError,
    LearningFeedforward,
    ServoConstraintFeedforward,
)
from servofunnel.core.reference import paper_reference
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

TRUE = np.array([1 / 12.5, 2.0 / 12.5])  # bench actuator gain 12.5 N m/unit, Coulomb 2 N m
#: Tolerance of the learned factors: measured 0.31 % at worst (three starts x noise seeds
#: 0-2, 15 s at 1 kHz), with a margin of about 3.
RTOL = 0.01


@pytest.fixture(scope="module")
def setup():
    ref = paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1e-3)
    fb = FunnelController(ref, paper_funnel("P_fb6"), on_boundary="saturate")
    return torsional_bench(), ref, ffw, fb


def _var_st(res):
    st = (res.t >= 10.0) & (res.t <= 15.0)
    return float(np.var(res.signals["u_fb"][st]))


@pytest.mark.parametrize("theta0", [(0.3, 0.0), (0.08, 0.0), (0.02, 0.3)])
def test_estimates_converge_and_feedback_effort_shrinks(setup, theta0):
    bench, _, ffw, fb = setup
    assert max(abs(theta0[0] - TRUE[0]) / TRUE[0], abs(theta0[1] - TRUE[1]) / TRUE[1]) >= 0.5
    fixed = Simulator(bench, TwoDOFController(ffw, fb, f_act=theta0[0], f_fric=theta0[1]), 1e3)
    res_fixed = fixed.run(15.0)
    learn = LearningFeedforward(ffw, fb, theta0=theta0)
    res = Simulator(bench, learn, 1000.0).run(15.0)
    assert res.status == "ok"  # never left the funnel
    assert np.all(np.abs(res.signals["e"]) < res.signals["psi"])
    est = np.array([res.signals["f_act_hat"][-1], res.signals["f_fric_hat"][-1]])
    np.testing.assert_allclose(est, TRUE, rtol=RTOL)
    if res_fixed.status == "ok":
        assert _var_st(res) < _var_st(res_fixed)
    # the estimate is logged at every sample and starts at theta0
    assert res.signals["f_act_hat"][0] == theta0[0]


def _transient(res, name):
    tr = res.t <= 10.0
    return float(np.trapezoid(res.signals[name][tr] ** 2, res.t[tr]))


def test_run_by_run_and_python_path(setup):
    """Fixed P_ffw1, then learning run 1 from P_ffw1, then run 2 from run 1's estimate:
    transient error and feedback effort shrink run by run."""
    bench, _, ffw, fb = setup
    fixed = Simulator(bench, TwoDOFController(ffw, fb, f_act=0.3, f_fric=0.0), 1e3).run(15.0)
    first = Simulator(bench, LearningFeedforward(ffw, fb, theta0=(0.3, 0.0)), 1e3).run(15.0)
    theta1 = (first.signals["f_act_hat"][-1], first.signals["f_fric_hat"][-1])
    second = Simulator(bench, LearningFeedforward(ffw, fb, theta0=theta1), 1e3).run(15.0)
    e = [_transient(r, "e") for r in (fixed, first, second)]
    u = [_transient(r, "u_fb") for r in (fixed, first, second)]
    assert e[1] < 0.6 * e[0] and e[2] < e[1]
    assert u[1] < 0.5 * u[0] and u[2] < u[1]
    # the Python step path reproduces the compiled block on the logged measurements
    ctrl = LearningFeedforward(ffw, fb, theta0=(0.3, 0.0))
    ctrl.reset(0.0, 1e-3)
    y = first.signals["y"]
    for k in range(3000):
        u = ctrl.step(first.t[k], [y[k]])[0]
    assert u == pytest.approx(first.signals["u"][2999], rel=1e-9, abs=1e-12)
    assert ctrl.theta[0] == pytest.approx(first.signals["f_act_hat"][3000], rel=1e-9)


def test_experiment_file():
    res = simulate_experiment(load_experiment("learning_ffw1_1kHz"))
    assert res.status == "ok" and res.meta["group"] == "learning"
    np.testing.assert_allclose(
        [res.signals["f_act_hat"][-1], res.signals["f_fric_hat"][-1]], TRUE, rtol=RTOL
    )


def test_invalid_arguments(setup):
    _, _, ffw, fb = setup
    with pytest.raises(LearningError, match="forgetting"):
        LearningFeedforward(ffw, fb, forgetting=1.5)
    with pytest.raises(LearningError, match="theta0"):
        LearningFeedforward(ffw, fb, theta0=(2.0, 0.0))
    with pytest.raises(LearningError, match="feedback"):
        LearningFeedforward(ffw, None)
