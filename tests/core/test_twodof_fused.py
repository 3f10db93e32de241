"""The fused online step of TwoDOFController: one C call, the feedforward's own state.

Every test compares the fused call against the two-call path (the feedforward's step,
then the law's compiled step) of an identical controller whose fused step is switched
off; the two must agree bit for bit, raise the same errors and leave the feedforward in
the same state.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel import (
    ExponentialFunnel,
    FunnelController,
    ServoConstraintFeedforward,
    TwoDOFController,
    paper_reference,
    torsional_oscillator,
)
from servofunnel.core.controller import NonFiniteMeasurement, NonFiniteOutput
from servofunnel.core.feedforward import FeedforwardTable
from servofunnel.core.feedforward.newton import NewtonFailure
from servofunnel.core.kernels import backend

DT = 1e-3

pytestmark = pytest.mark.skipif(backend() != "c", reason="the fused step needs a C compiler")


def _pair(unreachable=False, **ffw_kw):
    """A controller on the fused step and an identical one on the two-call path.

    ``unreachable``: every Newton step fails (no Newton update allowed, max_iter = 0, set in
    the C driver's context, since the constructor accepts only max_iter >= 1; a tolerance
    alone cannot do it, a step at the rounding floor of its residual converges).
    """
    out = []
    for fused in (True, False):
        ref = paper_reference()
        ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, DT, **ffw_kw)
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        c = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)
        if not fused:
            c._build_fused = lambda: None
        c.reset(0.0, DT)
        if unreachable:
            ffw._ctx.max_iter = 0
        out.append(c)
    a, b = out
    assert a._fused is not None and b._fused is None
    return a, b


def _same_state(a, b):
    fa, fb = a.feedforward, b.feedforward
    assert fa.steps_done == fb.steps_done
    assert fa.t == fb.t
    assert fa.last_iterations == fb.last_iterations
    assert fa.last_converged == fb.last_converged
    np.testing.assert_array_equal(fa.q, fb.q)
    np.testing.assert_array_equal(fa.v, fb.v)
    for name in a.log_names:
        np.testing.assert_array_equal(a.last[name], b.last[name], err_msg=name)


def test_fused_step_is_bit_identical_to_the_two_call_path():
    a, b = _pair()
    rng = np.random.default_rng(1)
    for k in range(2500):
        t = k * DT
        y = np.array([0.02 * np.sin(3.0 * t) + 1e-3 * rng.standard_normal()])
        ua = a.step(t, y).copy()
        ub = b.step(t, y).copy()
        np.testing.assert_array_equal(ua, ub)
    _same_state(a, b)
    assert a.feedforward.steps_done == 2500


def test_catch_up_steps_of_the_feedforward_are_seen_by_the_fused_step():
    """One state: the real-time loop's catch-up ffw.step() / resync between fused steps."""
    a, b = _pair()
    y = np.array([0.01])
    for c in (a, b):
        for k in range(10):
            c.step(k * DT, y)
        c.feedforward.step()  # a skipped sample, caught up by the feedforward itself
        assert c.resync(13 * DT) == 2
    for k in range(13, 40):
        np.testing.assert_array_equal(a.step(k * DT, y), b.step(k * DT, y))
    _same_state(a, b)
    with pytest.raises(ValueError, match="does not match the solver's time"):
        a.step(39 * DT, y)  # already taken: not the feedforward's grid point
    assert a.feedforward.steps_done == 40


def test_bad_time_or_measurement_advances_nothing():
    a, _ = _pair()
    a.step(0.0, np.array([0.0]))
    with pytest.raises(ValueError, match="does not match"):
        a.step(5 * DT, np.array([0.0]))
    with pytest.raises(NonFiniteMeasurement):
        a.step(DT, np.array([np.nan]))
    with pytest.raises(NonFiniteMeasurement):
        a.step(float("nan"), np.array([0.0]))
    assert a.feedforward.steps_done == 1
    a.step(DT, np.array([0.0]))
    assert a.feedforward.steps_done == 2


def test_newton_failure_raises_like_the_two_call_path():
    a, b = _pair(unreachable=True)
    errs = []
    for c in (a, b):
        with pytest.raises(NewtonFailure) as info:
            c.step(0.0, np.array([0.0]))
        errs.append(info.value)
        assert c.feedforward.any_failed and not c.feedforward.last_converged
        assert c.feedforward.steps_done == 0
    assert str(errs[0]) == str(errs[1])
    assert errs[0].t == DT


def test_newton_failure_flagged_keeps_running_like_the_two_call_path():
    a, b = _pair(unreachable=True, on_failure="flag")
    y = np.array([0.005])
    for k in range(20):
        np.testing.assert_array_equal(a.step(k * DT, y), b.step(k * DT, y))
        assert not a.feedforward.last_converged
    _same_state(a, b)
    assert a.feedforward.any_failed


def test_steps_after_flagged_failures_report_convergence_again():
    """last_converged follows the feedforward's status through failures and recoveries."""
    a, b = _pair(on_failure="flag")
    y = np.array([0.005])
    for k in range(12):
        for c in (a, b):
            # no Newton update allowed on steps 3-5, as in _pair
            c.feedforward._ctx.max_iter = 0 if 3 <= k <= 5 else c.feedforward.max_iter
        np.testing.assert_array_equal(a.step(k * DT, y), b.step(k * DT, y))
        assert a.feedforward.last_converged == (not 3 <= k <= 5)
        _same_state(a, b)
    assert a.feedforward.any_failed


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
def test_fused_table_read_out_is_bit_identical(interpolation):
    """A FeedforwardTable read in the fused call, at twice the table's rate, to its end."""
    ref = paper_reference()
    traj = ServoConstraintFeedforward(torsional_oscillator(), ref, DT).solve(4.0)
    ctrls = []
    for fused in (True, False):
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        c = TwoDOFController(FeedforwardTable(traj, interpolation), fb, f_act=0.08)
        if not fused:
            c._build_fused = lambda: None
        c.reset(0.0, DT / 2)
        ctrls.append(c)
    a, b = ctrls
    assert a._fused is not None and b._fused is None
    n = round(4.0 / (DT / 2)) + 2  # the table covers [0, 4 s + DT]
    for k in range(n + 1):
        t = k * DT / 2
        y = np.array([0.1 * np.sin(5.0 * t)])
        np.testing.assert_array_equal(a.step(t, y), b.step(t, y))
        np.testing.assert_array_equal(a.last["u_ffw"], b.last["u_ffw"])
    msgs = []
    for c in (a, b):
        with pytest.raises(ValueError, match="table's span") as info:
            c.step((n + 3) * DT / 2, np.array([0.0]))
        msgs.append(str(info.value))
    assert msgs[0] == msgs[1]


def test_non_finite_table_value_is_reported_like_the_two_call_path():
    ref = paper_reference()
    traj = ServoConstraintFeedforward(torsional_oscillator(), ref, DT).solve(0.05)
    traj.u[10, 0] = np.nan
    msgs = []
    for fused in (True, False):
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        c = TwoDOFController(FeedforwardTable(traj), fb, f_act=0.08)
        if not fused:
            c._build_fused = lambda: None
        c.reset(0.0, DT)
        assert (c._fused is not None) == fused
        for k in range(10):
            c.step(k * DT, np.array([0.0]))
        with pytest.raises(NonFiniteOutput, match="twodof_ffw") as info:
            c.step(10 * DT, np.array([0.0]))
        msgs.append(str(info.value))
        with pytest.raises(NonFiniteMeasurement):
            c.step(11 * DT, np.array([np.inf]))
    assert msgs[0] == msgs[1]
