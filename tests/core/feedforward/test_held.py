"""Held-input feedforward: checked by simulating the continuous model with the held input.

The reference solutions are independent of the feedforward's own integrators: the models
are linear, so the state is propagated over each hold interval either exactly, by the
matrix exponential of ``[[A, B], [0, 0]] dt`` (zero-order hold), or by scipy's DOP853
(``rtol = 1e-11``) restarted at every sample, from the model's linearisation.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from servofunnel.core.feedforward import NewtonFailure, ServoConstraintFeedforward
from servofunnel.core.feedforward.held import HeldInputFeedforward
from servofunnel.core.feedforward.wellposed import invariant_zeros
from servofunnel.core.reference import CallableReference, PolynomialTransition
from servofunnel.core.systems import three_mass_chain
from tests.core.feedforward.test_servo import exact_angle_output, torsional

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


def held_tracking_error_ivp(tr, model, ref, t_end) -> float:
    """As :func:`held_tracking_error`, by DOP853 (rtol 1e-11) restarted at every sample."""
    lin = model.linearize()
    A, B, C = lin.A, lin.B, lin.C[0]
    rng = np.random.default_rng(1)
    for _ in range(3):  # the model is linear: the linearisation is the model
        x, u = rng.normal(size=2 * model.n), rng.normal(size=model.m)
        np.testing.assert_allclose(
            np.asarray(model.functions["ode"](x, u, model.p_default)).ravel(),
            A @ x + B @ u,
            rtol=1e-12,
            atol=1e-12,
        )
    x = np.concatenate([tr.q[0], tr.v[0]])
    steps = round(t_end / tr.dt)
    errs = np.empty(steps)
    for k in range(steps):
        Bu = B @ tr.u[k]
        sol = solve_ivp(
            lambda _t, z, Bu=Bu: A @ z + Bu,
            (tr.t[k], tr.t[k] + tr.dt),
            x,
            method="DOP853",
            rtol=1e-11,
            atol=1e-13,
        )
        x = sol.y[:, -1]
        errs[k] = abs(C @ x - ref(tr.t[k] + tr.dt)[0])
    return float(errs.max())


def fitted_order(dts, errs) -> float:
    """Least-squares slope of log(error) over log(dt)."""
    return float(np.polyfit(np.log(dts), np.log(errs), 1)[0])


def test_held_input_lands_on_the_reference_at_fourth_order():
    model = torsional()
    errs = [
        held_tracking_error(HeldInputFeedforward(model, REF, dt, substeps=1).solve(T_END), model)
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
        HeldInputFeedforward(
            torsional("angle"), PolynomialTransition(0, 1, 0, 1), 1e-3, method="exact"
        )
    for kw, msg in (
        ({"dt": 0.0}, "dt must be"),
        ({"dt": 1e-3, "substeps": 0}, "substeps must be"),
        ({"dt": 1e-3, "tol": float("nan")}, "tol must be"),
        ({"dt": 1e-3, "method": "gauss"}, "method must be"),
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


# ------------------------------------------------ midpoint: every relative degree
STEP = PolynomialTransition(0.0, 1.0, 0.0, 1.0)  # torsional angle, rad, in 1 s
LOAD = PolynomialTransition(0.0, 10.0, 0.0, 4.0)  # three-mass load velocity, rad/s, in 4 s


def sampled_zeros(model, dt: float) -> np.ndarray:
    """Invariant zeros of the zero-order-hold discretisation (the exact held inverse's poles)."""
    lin = model.linearize()
    n, m = lin.n, lin.m
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = lin.A, lin.B
    E = expm(aug * dt)
    return invariant_zeros(E[:n, :n], E[:n, n:], lin.C, lin.D)


def test_the_exact_held_inverse_is_not_stable_at_relative_degree_two_and_three():
    """The numbers of the module docstring: the sampling zeros (Astrom et al. 1984)."""
    z2 = sampled_zeros(torsional("angle"), 1e-3)
    z2 = z2[np.argmin(z2.real)]
    assert z2.real == pytest.approx(-0.99996, abs=1e-5) and abs(z2.imag) < 1e-12
    for dt, expected in ((1e-3, -5.389), (1e-4, -3.896), (1e-5, -3.748)):
        z3 = sampled_zeros(three_mass_chain(), dt)
        assert z3.real.min() == pytest.approx(expected, abs=1e-3)  # -> -2 - sqrt(3)
    assert abs(sampled_zeros(torsional("angle"), 1e-5).real.min() + 1.0) < 1e-6  # -> -1
    # relative degree 1: no sampling zero, the held-exact inverse is stable
    assert np.abs(sampled_zeros(torsional(), 1e-3)).max() <= 1.0 + 1e-12


def test_default_method_is_exact_at_relative_degree_one_and_midpoint_above():
    assert HeldInputFeedforward(torsional(), REF, 1e-3).method == "exact"
    ff = HeldInputFeedforward(torsional("angle"), STEP, 1e-3)
    assert ff.method == "midpoint" and ff.reference_compiled
    ff3 = HeldInputFeedforward(three_mass_chain(), LOAD, 1e-3)
    assert ff3.method == "midpoint" and ff3.relative_degree == (3,)
    # its fastest zero-dynamics eigenvalue (-1000 rad/s) sets the RK4 steps: |lambda| h = 0.1
    assert np.abs(ff3.zero_dynamics).max() == pytest.approx(1000.0)
    assert ff3.substeps == 10


def test_midpoint_reads_the_continuous_inverse_at_the_midpoints():
    """u_k = u_c(t_k + dt/2), u_c the independent internal-dynamics inverse of the tests."""
    for dt, bound in ((2e-3, 5e-9), (1e-3, 4e-10)):  # measured 2.7e-9, 1.6e-10 of 6.6
        tr = HeldInputFeedforward(torsional("angle"), STEP, dt).solve(2.0)
        exact = np.asarray(exact_angle_output(STEP, tr.t + dt / 2)).reshape(-1)
        assert np.abs(tr.u[:, 0] - exact).max() < bound


@pytest.mark.parametrize("case", ["torsional angle, r = 2", "three-mass load velocity, r = 3"])
def test_midpoint_held_tracking_is_second_order_and_beats_the_euler_scheme(case):
    """The held input on the continuous model (DOP853 per sample): order 2 as dt halves."""
    if case.startswith("torsional"):
        model, ref, t_end, dts = torsional("angle"), STEP, 1.2, (4e-3, 2e-3, 1e-3)
    else:
        model, ref, t_end, dts = three_mass_chain(), LOAD, 1.5, (4e-3, 2e-3, 1e-3)
    errs = [
        held_tracking_error_ivp(
            HeldInputFeedforward(model, ref, dt).solve(t_end), model, ref, t_end
        )
        for dt in dts
    ]
    order = fitted_order(dts, errs)
    euler = held_tracking_error_ivp(
        ServoConstraintFeedforward(model, ref, dts[-1]).solve(t_end, estimate_error=False),
        model,
        ref,
        t_end,
    )
    print(f"{case}: midpoint held errors {errs}, order {order:.3f}; Euler at 1 ms {euler:.3g}")
    assert 1.8 <= order <= 2.3
    assert errs[-1] < 1e-2 * euler  # measured: 6.3e-7 vs 1.6e-3 (r = 2), 3.9e-7 vs 4.6e-3


def test_midpoint_online_equals_offline_and_is_causal():
    """Online = offline bit for bit; sample k reads y_ref at t <= t_k + dt/2 only."""
    dt = 1e-3
    seen = []

    def rec(order):
        def f(t):
            seen.append(float(np.max(t)))
            return STEP(np.asarray(t), order)

        return f

    numpy_ref = CallableReference(rec(0), 1, [rec(j) for j in (1, 2)], vectorized=True)
    ff = HeldInputFeedforward(torsional("angle"), numpy_ref, dt)
    assert not ff.reference_compiled
    seen.clear()
    online = []
    for k in range(400):
        online.append(ff.step(k * dt))
        assert max(seen) <= k * dt + dt / 2 + 1e-15
        seen.clear()
    tr = ff.solve(399 * dt)
    np.testing.assert_array_equal(np.array(online), tr.u)
    compiled = HeldInputFeedforward(torsional("angle"), STEP, dt).solve(399 * dt)
    np.testing.assert_allclose(compiled.u, tr.u, rtol=0, atol=1e-11)
    ff.reset()
    assert ff.t == 0.0 and np.array_equal(ff.step(), tr.u[0])


def test_midpoint_states_are_the_held_models_and_stay_on_the_manifold():
    """q, v of the trajectory: the model under the held input at t_k (close to y_ref)."""
    tr = HeldInputFeedforward(three_mass_chain(), LOAD, 1e-3).solve(6.0)
    assert np.abs(tr.v[:, 2] - LOAD(tr.t)[:, 0]).max() < 1e-5
    assert tr.iterations.max() == 1 and tr.residual.max() < 1e-12  # one projection step
    assert tr.formulation == "held-midpoint" and np.abs(tr.q).max() > 30.0


def test_midpoint_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match=r"substeps = 1 is too few.*\|lambda\| = 1000.*>= 2"):
        HeldInputFeedforward(three_mass_chain(), LOAD, 4e-3, substeps=1)
    no_derivs = CallableReference(lambda t: STEP(t), 1, [lambda t: STEP(t, 1)])
    with pytest.raises(ValueError, match=r"derivatives up to order 2.*provides 1"):
        HeldInputFeedforward(torsional("angle"), no_derivs, 1e-3)


def test_midpoint_reports_a_non_finite_inverse_with_the_time():
    bad = CallableReference(
        lambda t: STEP(t), 1, [lambda t: STEP(t, 1), lambda t: np.inf if t > 0.05 else 0.0]
    )
    from servofunnel.core.reference import ReferenceValueError

    ff = HeldInputFeedforward(torsional("angle"), bad, 1e-2)
    with pytest.raises((NewtonFailure, ReferenceValueError), match=r"t = 0\.0[5-7]|finite"):
        ff.solve(0.2)


def _held_errors(tr, model, ref, t_end) -> tuple[np.ndarray, np.ndarray]:
    """Signed y(t_{k+1}) - y_ref(t_{k+1}) of the continuous model (exact hold), and t_{k+1}."""
    lin = model.linearize()
    n = lin.n
    E = expm(np.block([[lin.A, lin.B], [np.zeros((lin.m, n + lin.m))]]) * tr.dt)
    x = np.concatenate([tr.q[0], tr.v[0]])
    steps = round(t_end / tr.dt)
    e = np.empty(steps)
    for k in range(steps):
        x = E[:n, :n] @ x + E[:n, n:] @ tr.u[k]
        e[k] = lin.C[0] @ x - ref(tr.t[k] + tr.dt)[0]
    return e, tr.t[:steps] + tr.dt


@pytest.mark.parametrize(
    ("model", "ref", "t_end", "rel"),
    [(torsional("angle"), STEP, 1.2, 1e-4), (three_mass_chain(), LOAD, 6.0, 5e-3)],
    ids=["r = 2", "r = 3"],
)
def test_midpoint_held_error_is_dt2_over_24_times_the_references_curvature(model, ref, t_end, rel):
    """Closed form at r >= 2: y(t_k) - y_ref(t_k) = dt^2/24 y_ref''(t_k) + O(dt^4).

    (For the double integrator by Taylor expansion: the midpoint hold integrates y'' by the
    midpoint rule; measured to 4.6e-5 (r = 2) and 2.1e-3 (r = 3) of the error at 1 kHz.)
    """
    dt = 1e-3
    e, t = _held_errors(HeldInputFeedforward(model, ref, dt).solve(t_end), model, ref, t_end)
    predicted = dt**2 / 24 * ref(t, 2)[:, 0]
    assert np.abs(e - predicted).max() < rel * np.abs(e).max()


def test_midpoint4_removes_that_error_and_is_fourth_order():
    """method="midpoint4" inverts y_ref - dt^2/24 y_ref'' instead: order 4 (16 per halving)."""
    dts = (4e-3, 2e-3, 1e-3)
    errs = [
        np.abs(
            _held_errors(
                HeldInputFeedforward(torsional("angle"), STEP, dt, method="midpoint4").solve(1.2),
                torsional("angle"),
                STEP,
                1.2,
            )[0]
        ).max()
        for dt in dts
    ]
    print(f"midpoint4, torsional angle: {errs}")  # measured 8.0e-9, 5.0e-10, 3.1e-11
    assert 3.7 <= fitted_order(dts, errs) <= 4.3
    e3 = _held_errors(
        HeldInputFeedforward(three_mass_chain(), LOAD, 1e-3, method="midpoint4").solve(6.0),
        three_mass_chain(),
        LOAD,
        6.0,
    )[0]
    assert np.abs(e3).max() < 2e-9  # measured 8.4e-10 (midpoint 3.9e-7), a rounding floor
    with pytest.raises(ValueError, match="'midpoint4' needs relative degree >= 2"):
        HeldInputFeedforward(torsional(), REF, 1e-3, method="midpoint4")
    two = CallableReference(lambda t: STEP(t), 1, [lambda t: STEP(t, 1), lambda t: STEP(t, 2)])
    with pytest.raises(ValueError, match=r"'midpoint4' needs reference derivatives up to order 4"):
        HeldInputFeedforward(torsional("angle"), two, 1e-3, method="midpoint4")


def test_exact_computes_a_symbolic_reference_in_its_kernel_and_a_callable_one_in_python():
    """``"exact"`` evaluates ``y_ref(t_{k+1})`` inside its compiled kernel when the
    reference has a symbolic face, and takes the value from Python when it has none: the
    two agree to rounding, online and offline, and reach the reference at every sample."""
    callable_ref = CallableReference(REF, 1, vectorized=True)
    fast = HeldInputFeedforward(torsional(), REF, 1e-3)
    slow = HeldInputFeedforward(torsional(), callable_ref, 1e-3)
    assert fast.reference_compiled and not slow.reference_compiled
    a, b = fast.solve(2.5), slow.solve(2.5)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-12, atol=1e-12)
    assert np.array_equal(a.iterations, b.iterations)
    # the held input lands the model's output on y_ref(t_{k+1}) (the output is v1)
    np.testing.assert_allclose(a.v[1:, 0], REF(a.t[1:]).reshape(-1), rtol=0, atol=1e-11)
    for ff, tr in ((fast, a), (slow, b)):
        ff.reset()
        assert np.array_equal(np.array([ff.step() for _ in tr.t]), tr.u)
