"""Combined control of a non-minimum-phase output on the simulated bench (issue 15).

The relocated output ``y = phi1' + 2 (phi2' - phi1')`` of the torsional oscillator is
non-minimum phase. The forward servo-constraints (override of the refusal) diverge on it;
the stable inversion gives the input and the inverse model's ``phi1'``, which the funnel
tracks on the bench's collocated velocity measurement. ``y`` is computed from the logged
plant state.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedback.controller import FunnelController
from servofunnel.core.feedback.funnel import ExponentialFunnel
from servofunnel.core.feedforward import ServoConstraintFeedforward
from servofunnel.core.feedforward.collocated import collocated_plan
from servofunnel.core.feedforward.stable_inversion import StableInversionFeedforward
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.systems import torsional_relocated
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.simulator import Simulator

LAM, DT, TF, DURATION = 2.0, 1e-3, 5.0, 6.0
REF = PolynomialTransition(0.0, 4 * np.pi, 0.0, TF, 7)
#: P_ffw5's tuning (the bench's gain and friction are inferred from it)
TUNING = {"f_act": 0.08, "f_fric": 0.16, "friction_mode": "reference"}


@pytest.fixture(scope="module")
def plan():
    si = StableInversionFeedforward(torsional_relocated(LAM), REF, DT, t0=0.0, tf=TF)
    table, vref = collocated_plan(si.solve(), t_end=DURATION, advance=1)
    return si, table, vref


def _y_error(res) -> float:
    v = res.signals["v"]
    y = v[:, 0] + LAM * (v[:, 1] - v[:, 0])
    return float(np.max(np.abs(y - REF(res.t)[:, 0])))


def _run(bench, ctrl, t_pre=0.0):
    return Simulator(bench, ctrl, 1.0 / DT).run(DURATION, t_pre=t_pre)


def test_forward_servo_constraints_diverge_on_the_non_minimum_phase_output():
    fwd = ServoConstraintFeedforward(
        torsional_relocated(LAM), REF, DT, unstable_zero_dynamics="allow"
    )
    res = _run(torsional_bench(), TwoDOFController(fwd, **TUNING))
    # solved to rounding (servofunnel.core.feedforward.newton: the rounding floor), the
    # forward inverse input grows like exp(16.8 t), the internal dynamics' unstable
    # eigenvalue; the bench saturates (10 units), so the plant stays bounded, and the run
    # ends "diverged" when the command passes 1e6 x the saturation (at 1.87 s), never "ok"
    assert res.status == "diverged"
    (ev,) = res.events
    assert ev.kind == "diverged" and "command limit" in ev.message
    assert ev.values["limit"] == 1e7 and ev.values["u"] > 1e7 and 1.5 < ev.t < 2.0
    u_ffw = np.abs(np.asarray(res["u_ffw"], dtype=float).reshape(len(res.t), -1)[:, 0])
    k1, k2 = round(1.3 / DT), round(1.8 / DT)
    assert np.log(u_ffw[k2] / u_ffw[k1]) / 0.5 == pytest.approx(16.8, rel=0.03)
    assert np.max(np.abs(res.e_true)) > 100.0


@pytest.mark.parametrize(
    ("bench", "bound_ffw", "bound_combined"),
    [
        ({}, (0.0, 5e-3), 0.1),  # the twin: the feedforward alone is already right
        ({"Fc": 2.6}, (1.0, np.inf), 0.15),  # 30 % more friction than compensated
        ({"I2": 0.132}, (0.2, np.inf), 0.1),  # flywheel 2 10 % heavier than modelled
    ],
)
def test_combined_control_tracks_the_non_minimum_phase_output(
    plan, bench, bound_ffw, bound_combined
):
    si, table, vref = plan
    funnel = ExponentialFunnel(5.0, 0.3, 0.3)
    combined = TwoDOFController(
        table, FunnelController(vref, funnel, on_boundary="saturate"), **TUNING
    )
    ffw_only = TwoDOFController(table, reference=vref, **TUNING)
    rc = _run(torsional_bench(**bench), combined, si.t_pre)
    rf = _run(torsional_bench(**bench), ffw_only, si.t_pre)
    assert rc.status == "ok" and rf.status == "ok"
    assert rc.t[0] < -0.4  # pre-actuated: T_pre = 8 / 16.8 s
    assert np.max(rc.signals["outside"]) == 0  # the funnel was never reached
    e_c, e_f = _y_error(rc), _y_error(rf)
    print(f"bench {bench}: max |y - y_ref| combined {e_c:.3g}, feedforward only {e_f:.3g}")
    assert e_c < bound_combined  # of a 4 pi rad/s reference
    assert bound_ffw[0] < e_f < bound_ffw[1]


def test_collocated_plan_arguments(plan):
    si, table, vref = plan
    tr = si.solve()
    assert table.t0 == pytest.approx(tr.t[0] - DT) and table.t_end >= DURATION
    np.testing.assert_allclose(vref(tr.t)[:, 0], tr.v[:, 0])
    assert vref(-100.0)[0] == tr.v[0, 0] and vref(100.0)[0] == tr.v[-1, 0]
    with pytest.raises(ValueError, match=r"coordinate must be an integer in 0\.\.1"):
        collocated_plan(tr, coordinate=2)
    with pytest.raises(ValueError, match="advance must be an integer >= 0"):
        collocated_plan(tr, advance=-1)
    with pytest.raises(ValueError, match="t_end must be finite and >="):
        collocated_plan(tr, t_end=0.0)


def test_the_command_limit_is_a_parameter_and_off_without_saturation():
    """``command_limit``: refused when not > 0; ``math.inf`` (or an actuator that does not
    saturate) turns it off, and the same diverging run then goes on past 1.87 s."""
    import math

    fwd = ServoConstraintFeedforward(
        torsional_relocated(LAM), REF, DT, unstable_zero_dynamics="allow"
    )
    ctrl = TwoDOFController(fwd, **TUNING)
    with pytest.raises(ValueError, match="command_limit must be > 0"):
        Simulator(torsional_bench(), ctrl, 1.0 / DT, command_limit=0.0)
    res = Simulator(torsional_bench(), ctrl, 1.0 / DT, command_limit=math.inf).run(2.0)
    assert res.status == "ok" and res.t[-1] == pytest.approx(2.0)
    sim = Simulator(torsional_bench(), ctrl, 1.0 / DT)
    assert sim._command_limit() == 1e7
    sim.bench.actuator.saturation = None
    assert sim._command_limit() == math.inf
