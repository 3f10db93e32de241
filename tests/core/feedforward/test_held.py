"""Held-input-exact feedforward: checked by simulating the continuous model with the held input.

The reference solution is independent of the feedforward's own integrator: the torsional
oscillator is linear, so the state is propagated over each hold interval exactly, by the
matrix exponential of ``[[A, B], [0, 0]] dt`` (zero-order hold), from the model's
linearisation.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.linalg import expm

from servofunnel.core.feedforward import ServoConstraintFeedforward
from servofunnel.core.feedforward.held import HeldInputFeedforward
from servofunnel.core.reference import PolynomialTransition
from tests.core.feedforward.test_servo import torsional

REF = PolynomialTransition(0.0, 4 * np.pi, 0.0, 2.0)
T_END = 2.2


def held_tracking_error(tr, model, ref=REF, t_end=T_END) -> float:
    """max_k |y(t_{k+1}) - y_ref(t_{k+1})| of the continuous (linear) model, input held."""
    lin = model.linearize()
    n, m = lin.n, lin.m
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = lin.A, lin.B
    E = expm(aug * tr.dt)
    Ad, Bd = E[:n, :n], E[:n, n:]
    x = np.concatenate([tr.q[0], tr.v[0]])
    steps = round(t_end / tr.dt)
    errs = np.empty(steps)
    for k in range(steps):
        x = Ad @ x + Bd @ tr.u[k]
        errs[k] = abs(lin.C[0] @ x - ref(tr.t[k] + tr.dt)[0])
    return float(errs.max())


def test_held_input_lands_on_the_reference_at_fourth_order():
    model = torsional()
    errs = [
        held_tracking_error(
            HeldInputFeedforward(model, REF, dt, substeps=1).solve(T_END), model
        )
        for dt in (2e-3, 1e-3, 5e-4)
    ]
    print(f"held input, 1 RK4 step per sample: {errs}")
    for coarse, fine in itertools.pairwise(errs):
        assert coarse / fine == pytest.approx(16.0, rel=0.1)  # measured 16.0, 16.1


def test_held_input_beats_the_pointwise_schemes_under_a_hold():
    """What a sampled loop sees (issue 20): Euler 5.7e-4, BDF2 9.9e-3, held 1e-12 rad/s."""
    model = torsional()
    held = held_tracking_error(HeldInputFeedforward(model, REF, 1e-3).solve(T_END), model)
    euler = held_tracking_error(ServoConstraintFeedforward(model, REF, 1e-3).solve(T_END), model)
    bdf2 = held_tracking_error(
        ServoConstraintFeedforward(model, REF, 1e-3, method="bdf2").solve(T_END), model
    )
    print(f"held-input tracking at 1 kHz: held {held:.2e}, euler {euler:.2e}, bdf2 {bdf2:.2e}")
    assert held < 1e-10
    assert euler > 1e5 * held and bdf2 > euler  # BDF2 is closer pointwise, worse held


def test_held_input_refuses_relative_degree_two_and_bad_arguments():
    with pytest.raises(ValueError, match=r"needs relative degree 1.*sampling zeros"):
        HeldInputFeedforward(torsional("angle"), PolynomialTransition(0, 1, 0, 1), 1e-3)
    for kw, msg in (
        ({"dt": 0.0}, "dt must be"),
        ({"dt": 1e-3, "substeps": 0}, "substeps must be"),
        ({"dt": 1e-3, "tol": float("nan")}, "tol must be"),
    ):
        with pytest.raises(ValueError, match=msg):
            HeldInputFeedforward(torsional(), REF, **kw)
    ff = HeldInputFeedforward(torsional(), REF, 1e-3)
    with pytest.raises(ValueError, match="grid point"):
        ff.solve(0.0005)


def test_online_equals_offline_and_protocol():
    from servofunnel.core.protocols import Feedforward, is_online

    ff = HeldInputFeedforward(torsional(), REF, 1e-3)
    assert isinstance(ff, Feedforward) and is_online(ff)
    tr = ff.solve(1.0)
    online = np.array([ff.step(t) for t in tr.t])
    assert np.array_equal(online, tr.u)
    assert ff.last_iterations == tr.iterations[-1]
    with pytest.raises(ValueError, match="does not match"):
        ff.step(float("nan"))
    ff.reset()
    assert ff.t == 0.0 and np.array_equal(ff.step(), tr.u[0])
    with pytest.raises(ValueError, match="built for t0"):
        ff.reset(0.5)


def test_feedforward_on_grid_takes_the_held_feedforward():
    from servofunnel.core.feedforward.table import feedforward_on_grid

    ff = HeldInputFeedforward(torsional(), REF, 1e-3)
    grid = np.arange(501) * 1e-3
    u, iters = feedforward_on_grid(ff, grid, 1)
    np.testing.assert_array_equal(u, ff.solve(0.5).u)
    assert iters.shape == (501,) and iters.max() >= 1
