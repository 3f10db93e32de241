"""The exported step's safety policy: limits, faults, status codes.

Expected values are written from the policy's definition (the real-time loop's, see
``servofunnel.rt.loop``): a fault latches; the command then follows the policy (hold the
last good command, zero, or stop); every command is clipped to ``u_max`` and its change
limited to ``du_max * dt`` per sample, except after a stop.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedforward import NewtonFailure
from servofunnel.export.native import ExportedController
from tests.export.export_helpers import needs_cc

pytestmark = needs_cc

HOLD, ZERO, STOP, SAT, RATE = 1, 2, 4, 8, 16
F_Y, F_NEWTON, F_FUNNEL, F_U, LATCHED = 256, 512, 1024, 2048, 4096


def _run(ex, n, params, y_at=None):
    c = ExportedController(ex.directory, ex.library, params=params)
    c.reset(0.0, ex.dt)
    Y = ex.measurements()
    ctrl, out, status = np.zeros(n), np.zeros(n), np.zeros(n, dtype=int)
    for k in range(n):
        y = Y[k] if y_at is None or k not in y_at else np.array([y_at[k]])
        ctrl[k] = c.step(k * ex.dt, y)[0]
        out[k], status[k] = c.out_u[0], c.status
    return ctrl, out, status


def test_command_and_rate_limits(exported):
    ex = exported("combined_P6_1kHz")
    n = 3000
    free, out0, st0 = _run(ex, n, {})
    assert np.array_equal(free, out0) and np.all(st0 == 0)
    u_max, du_max = 0.35, 20.0
    ctrl, out, status = _run(ex, n, {"u_max": u_max, "du_max": du_max})
    assert np.array_equal(ctrl, free)  # the controller itself is unchanged
    lim = du_max * ex.dt
    prev, handled = 0.0, False
    for k in range(n):  # the policy, step by step
        u = min(max(ctrl[k], -u_max), u_max)
        want = SAT if abs(ctrl[k]) > u_max else 0
        if handled and abs(u - prev) > lim:
            u = prev + min(max(u - prev, -lim), lim)
            want |= RATE
        assert out[k] == u and status[k] == want, k
        prev, handled = u, True
    assert (status & SAT).any() and (status & RATE).any()
    assert np.max(np.abs(out)) <= u_max and np.max(np.abs(np.diff(out))) <= lim * (1 + 1e-12)


@pytest.mark.parametrize("policy", ["hold", "zero", "stop"])
def test_nonfinite_measurement_latches_the_policy(exported, policy):
    ex = exported("combined_P6_1kHz")
    n, k_bad = 1500, 700
    free, _, _ = _run(ex, n, {})
    ctrl, out, status = _run(ex, n, {"on_fault": policy, "u_max": 5.0}, y_at={k_bad: np.nan})
    assert np.array_equal(out[:k_bad], free[:k_bad]) and np.all(status[:k_bad] == 0)
    action = {"hold": HOLD, "zero": ZERO, "stop": ZERO | STOP}[policy]
    assert status[k_bad] == action | F_Y | LATCHED
    assert np.all(status[k_bad + 1 :] == action | LATCHED)
    expect = free[k_bad - 1] if policy == "hold" else 0.0
    assert np.all(out[k_bad:] == expect)
    assert np.isnan(ctrl[k_bad])  # the controller's own command says why


def test_funnel_exit_is_a_fault(exported):
    ex = exported("combined_P6_1kHz")
    # a funnel that the measured error (encoder steps) leaves at once: psi = 1e-6
    _, out, status = _run(ex, 400, {"funnel_s": 0.0, "funnel_c": 1e-6, "on_fault": "zero"})
    k = int(np.flatnonzero(status & F_FUNNEL)[0])
    assert status[k] & LATCHED and status[k] & ZERO
    assert np.all(out[k:] == 0.0) and np.all(status[k:] & LATCHED)
    assert np.all(status[:k] == 0)


def test_newton_failure_at_the_same_step_as_python(exported):
    """tol = 1e-300 (set at init) cannot be met: both fail at the same step, 2 iterations."""
    from servofunnel.experiments.build import build_controller, load_experiment

    ex = exported("combined_P6_1kHz")
    Y = ex.measurements()
    exp = load_experiment(
        "combined_P6_1kHz",
        ["controller.feedforward.tol=1e-300", "controller.feedforward.max_iter=2"],
    )
    py = build_controller(exp.config)
    py.reset(0.0, ex.dt)
    c = ExportedController(ex.directory, ex.library, params={"tol": 1e-300, "max_iter": 2})
    c.reset(0.0, ex.dt)
    for k in range(50):
        try:
            u_py = py.step(k * ex.dt, Y[k]).copy()
        except NewtonFailure:
            break
        assert np.array_equal(c.step(k * ex.dt, Y[k]), u_py)
    else:
        pytest.fail("the Python feedforward did not fail")
    assert k > 0
    u_good = c.out_u.copy()
    with pytest.raises(NewtonFailure, match="exported Newton step failed"):
        c.step(k * ex.dt, Y[k])
    assert c.status == F_NEWTON | LATCHED | ZERO | STOP  # default policy of the export: stop
    assert c.last["newton_iters"][0] == 2
    assert c.out_u[0] == 0.0 and u_good[0] != 0.0
