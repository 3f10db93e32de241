"""Held-input feedforward through an actuator that delays and lags the command.

The reference solution is independent of the feedforward's integrators: the models are
linear, the lag ``T tau' = w - tau`` is appended to them as a state, and the augmented
system is propagated exactly over each hold interval by the matrix exponential (zero-order
hold); the command sent at ``t_k`` acts over ``[t_{k+d}, t_{k+d+1})``, 0 before the first
command arrives, as on the bench (:class:`servofunnel.sim.bench.Actuator`).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from servofunnel.core.feedforward.held import HeldInputFeedforward
from servofunnel.core.feedforward.wellposed import invariant_zeros
from servofunnel.core.reference import CallableReference, PolynomialTransition
from servofunnel.core.systems import three_mass_chain
from tests.core.feedforward.test_held import fitted_order
from tests.core.feedforward.test_servo import torsional

LAG, DELAY = 1.6e-4, 1  # the shipped bench's actuator: 0.16 ms, one sample
VEL = PolynomialTransition(0.0, 4 * np.pi, 0.0, 2.0)  # torsional velocity, rad/s
STEP = PolynomialTransition(0.0, 1.0, 0.0, 1.0)  # torsional angle, rad
LOAD = PolynomialTransition(0.0, 10.0, 0.0, 4.0)  # three-mass load velocity, rad/s


def lagged(model, lag: float):
    """``(A, B, C)`` of the linear model with the lag ``lag tau' = w - tau`` as last states."""
    lin = model.linearize()
    n, m = lin.n, lin.m
    A = np.zeros((n + m, n + m))
    A[:n, :n], A[:n, n:], A[n:, n:] = lin.A, lin.B, -np.eye(m) / lag
    B = np.zeros((n + m, m))
    B[n:] = np.eye(m) / lag
    return A, B, np.hstack([lin.C, np.zeros((lin.C.shape[0], m))])


def actuator_tracking_error(tr, model, ref, t_end, delay=DELAY, lag=LAG) -> float:
    """max_k |y(t_{k+1}) - y_ref(t_{k+1})| of the linear model behind the delay and lag."""
    A, B, C = lagged(model, lag)
    N, m = A.shape[0], B.shape[1]
    aug = np.zeros((N + m, N + m))
    aug[:N, :N], aug[:N, N:] = A, B
    E = expm(aug * tr.dt)
    x = np.concatenate([tr.q[0], tr.v[0], np.zeros(m)])  # tau(0) = 0: the bench's lag state
    errs = np.empty(round(t_end / tr.dt))
    for k in range(errs.size):
        w = tr.u[k - delay] if k >= delay else np.zeros(m)  # an empty delay line sends 0
        x = E[:N, :N] @ x + E[:N, N:] @ w
        errs[k] = abs(C[0] @ x - ref(tr.t[k] + tr.dt)[0])
    return float(errs.max())


@pytest.mark.parametrize(
    ("case", "model", "ref", "t_end"),
    [
        ("torsional angle, r = 2", torsional("angle"), STEP, 1.2),
        ("three-mass load velocity, r = 3", three_mass_chain(), LOAD, 1.5),
    ],
)
def test_compensated_midpoint_tracks_at_second_order_behind_delay_and_lag(case, model, ref, t_end):
    dts = (4e-3, 2e-3, 1e-3)
    comp, plain = [], []
    for dt in dts:
        ff = HeldInputFeedforward(model, ref, dt, delay=DELAY, lag=LAG)
        assert ff.method == "midpoint" and (ff.delay, ff.lag) == (DELAY, LAG)
        comp.append(actuator_tracking_error(ff.solve(t_end), model, ref, t_end))
        plain_tr = HeldInputFeedforward(model, ref, dt).solve(t_end)
        plain.append(actuator_tracking_error(plain_tr, model, ref, t_end))
    order, plain_order = fitted_order(dts, comp), fitted_order(dts, plain)
    print(f"{case}: compensated {comp} (order {order:.3f}), not {plain} ({plain_order:.3f})")
    # measured: order 2.00 (6.3e-7 rad, 3.9e-7 rad/s at 1 ms); uncompensated order 0.9-1.0
    assert 1.9 <= order <= 2.1
    assert plain_order < 1.2 and plain[-1] > 1e3 * comp[-1]


def test_compensated_exact_lands_on_the_reference_behind_delay_and_lag():
    """Relative degree 1: the lag in the Newton residual's flow. Its error is the RK4
    substeps', fourth order in h = dt / substeps; uncompensated the delay dominates."""
    model, t_end = torsional(), 2.2
    ff = HeldInputFeedforward(model, VEL, 1e-3, delay=DELAY, lag=LAG)
    assert ff.method == "exact" and ff.substeps == 25  # h <= T / 4
    errs = [
        actuator_tracking_error(
            HeldInputFeedforward(model, VEL, 1e-3, delay=DELAY, lag=LAG, substeps=s).solve(t_end),
            model,
            VEL,
            t_end,
        )
        for s in (4, 8, 16)
    ]
    plain_tr = HeldInputFeedforward(model, VEL, 1e-3).solve(t_end)
    plain = actuator_tracking_error(plain_tr, model, VEL, t_end)
    order = fitted_order(1e-3 / np.array([4, 8, 16]), errs)
    print(f"exact, delay and lag, substeps 4, 8, 16: {errs} (order {order:.3f}); not {plain:.3g}")
    assert 3.6 <= order <= 4.4
    assert errs[-1] < 1e-7 and plain > 1e-2


def test_the_lag_is_inverted_exactly_on_the_continuous_inverse():
    """Midpoint with a lag holds w_c = u_c + T du_c/dt: against the central difference of
    the lag-free held values (u_c at the midpoints, so O(dt^2) off du_c/dt)."""
    dt = 1e-3
    a = HeldInputFeedforward(three_mass_chain(), LOAD, dt).solve(1.0).u[:, 0]
    b = HeldInputFeedforward(three_mass_chain(), LOAD, dt, lag=LAG).solve(1.0).u[:, 0]
    fd = (a[2:] - a[:-2]) / (2 * dt)
    assert np.abs(LAG * fd).max() > 1e-4  # the compensation is not negligible
    np.testing.assert_allclose(b[1:-1] - a[1:-1], LAG * fd, rtol=0, atol=1e-9)  # measured 1.7e-10


@pytest.mark.parametrize("method", ["exact", "midpoint"])
def test_the_delay_sends_the_value_of_the_later_interval_online_and_offline(method):
    model, ref = (torsional(), VEL) if method == "exact" else (torsional("angle"), STEP)
    base = HeldInputFeedforward(model, ref, 1e-3, method=method, lag=LAG).solve(0.5)
    ff = HeldInputFeedforward(model, ref, 1e-3, method=method, lag=LAG, delay=3)
    tr = ff.solve(0.5)
    np.testing.assert_array_equal(tr.u[:-3], base.u[3:])
    np.testing.assert_array_equal(tr.q, base.q)  # the model's state at t_k: the same plan
    online = np.array([ff.step(t) for t in tr.t])
    np.testing.assert_array_equal(online, tr.u)
    ff.reset()
    assert ff.t == 0.0 and np.array_equal(ff.step(0.0), tr.u[0])


def test_the_lags_sampling_zero_is_inside_the_unit_circle():
    """The exact held inverse's extra pole: z0 = -(1 - e^-x - x e^-x) / (x - 1 + e^-x)."""
    model = torsional()
    A, B, C = lagged(model, LAG)
    N, m = A.shape[0], B.shape[1]
    for dt, expected in ((1e-3, -0.1877), (1e-4, -0.8124), (1e-5, -0.9794)):
        aug = np.zeros((N + m, N + m))
        aug[:N, :N], aug[:N, N:] = A, B
        E = expm(aug * dt)
        z = invariant_zeros(E[:N, :N], E[:N, N:], C, model.linearize().D)
        x = dt / LAG
        z0 = -(1 - np.exp(-x) - x * np.exp(-x)) / (x - 1 + np.exp(-x))
        assert z.real.min() == pytest.approx(z0, abs=1e-5)
        assert z0 == pytest.approx(expected, abs=1e-4)
        assert np.abs(z).max() <= 1.0 + 1e-12


def test_bad_delay_and_lag_are_refused():
    for kw, msg in (
        ({"delay": -1}, r"delay must be an integer >= 0 \(whole samples\), got -1"),
        ({"delay": 1.5}, "delay must be an integer"),
        ({"delay": True}, "delay must be an integer"),
        ({"lag": -1e-4}, r"lag must be a time constant >= 0 s or None, got -0.0001"),
        ({"lag": float("nan")}, "lag must be a time constant"),
        ({"lag": "1e-4"}, "lag must be a time constant"),
    ):
        with pytest.raises(ValueError, match=msg):
            HeldInputFeedforward(torsional(), VEL, 1e-3, **kw)
    assert HeldInputFeedforward(torsional(), VEL, 1e-3, lag=0.0).lag is None
    two = CallableReference(lambda t: STEP(t), 1, [lambda t: STEP(t, 1), lambda t: STEP(t, 2)])
    HeldInputFeedforward(torsional("angle"), two, 1e-3)  # enough without a lag
    with pytest.raises(ValueError, match=r"derivatives up to order 3, the reference provides 2"):
        HeldInputFeedforward(torsional("angle"), two, 1e-3, lag=LAG)


def _s3_closed(x: float) -> float:
    """The module docstring's S_3(x) = 1/(12 x) - ((x/2) coth(x/2) - 1) / x^3."""
    return 1.0 / (12.0 * x) - (0.5 * x / np.tanh(0.5 * x) - 1.0) / x**3


def test_the_aliased_terms_closed_form_is_the_series():
    n = np.arange(1, 200001)
    for x in (0.3, 6.25, 40.0):
        z = 2j * np.pi * n
        series = 2 * np.sum((1 / (z**3 * (1 + z / x))).real)  # n and -n are conjugates
        assert _s3_closed(x) == pytest.approx(series, rel=1e-8)
    assert _s3_closed(6.25) == pytest.approx(0.00458, abs=1e-5)


def test_behind_a_lag_the_midpoint_error_at_relative_degree_two_has_a_dt3_term():
    """y - y_ref = dt^2/24 y_ref'' + dt^3 S_3(dt/T) D du_c/dt + O(dt^4) (module docstring):
    the torsional angle behind 0.16 ms; du_c/dt from the lag-free midpoint values."""
    model, t_end, dt = torsional("angle"), 1.2, 1e-3
    A, B, C = lagged(model, LAG)
    N = A.shape[0]
    E = expm(np.block([[A, B], [np.zeros((1, N + 1))]]) * dt)
    tr = HeldInputFeedforward(model, STEP, dt, lag=LAG).solve(t_end)
    x, e = np.zeros(N), np.empty(round(t_end / dt))
    for k in range(e.size):
        x = E[:N, :N] @ x + E[:N, N:] @ tr.u[k]
        e[k] = C[0] @ x - STEP(tr.t[k] + dt)[0]
    t = tr.t[: e.size] + dt
    plain = HeldInputFeedforward(model, STEP, dt).solve(t_end + dt)  # u_c at t_k + dt/2
    du = np.interp(t, plain.t + dt / 2, np.gradient(plain.u[:, 0], dt))
    lin = model.linearize()
    decoupling = float(lin.C[0] @ lin.A @ lin.B[:, 0])  # 1 / I1
    first = dt**2 / 24 * STEP(t, 2)[:, 0]
    both = first + dt**3 * _s3_closed(dt / LAG) * decoupling * du
    peak, off1, off2 = np.abs(e).max(), np.abs(e - first).max(), np.abs(e - both).max()
    print(f"peak {peak:.3g}, off the dt^2 term {off1:.3g}, off both {off2:.3g}")
    assert off2 < 1e-4 * peak  # measured 1.3e-11 of 6.3e-7
    assert off1 > 1e-3 * peak  # measured 2.3e-9: the dt^3 term is real
