"""Servo-constraint feedforward: accuracy against exact inverses, orders, kernels, errors.

Models are built inline from CasADi symbols (the torsional oscillator of SPEC section 5,
a two-mass chain, a pendulum), so that the exact inverses used as references are
derived independently here: from the Byrnes-Isidori normal form (relative degree 1), the
internal dynamics of the angle output (relative degree 2) and the flat parametrisation of
the chain (relative degree 4).
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from servofunnel.core.feedforward import (
    FeedforwardTable,
    IllPosedOutput,
    InconsistentInitialValues,
    NewtonFailure,
    ServoConstraintFeedforward,
)
from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.core.reference import CallableReference, PolynomialTransition, paper_reference

I1, I2, K, D = 0.136, 0.12, 33.6, 0.016


def torsional(output: str = "velocity", params: bool = False) -> MultibodyModel:
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 1)
    if params:
        syms = [ca.SX.sym(n) for n in ("I1", "I2", "k", "d")]
        i1, i2, k, d = syms
        plist = list(zip(syms, (I1, I2, K, D)))
    else:
        i1, i2, k, d = I1, I2, K, D
        plist = None
    spring = -d * (v[0] - v[1]) - k * (q[0] - q[1])
    h = v[0] if output == "velocity" else q[0]
    return MultibodyModel(
        q,
        v,
        u,
        ca.diag(ca.vertcat(i1, i2)),
        ca.vertcat(spring, -spring),
        ca.DM([1, 0]),
        h,
        params=plist,
        name="torsional",
    )


def chain(m1: float = 1.0, m2: float = 1.0, k: float = 1.0) -> MultibodyModel:
    q, v, u = ca.SX.sym("x", 2), ca.SX.sym("w", 2), ca.SX.sym("F", 1)
    s = -k * (q[0] - q[1])
    return MultibodyModel(
        q, v, u, ca.diag(ca.DM([m1, m2])), ca.vertcat(s, -s), ca.DM([1, 0]), q[1], name="chain"
    )


def pendulum() -> MultibodyModel:
    q, v, u = ca.SX.sym("th", 1), ca.SX.sym("om", 1), ca.SX.sym("tau", 1)
    return MultibodyModel(
        q, v, u, ca.DM([[0.5]]), -0.5 * 9.81 * ca.sin(q), ca.DM([1.0]), q, name="pendulum"
    )


# ----------------------------------------------------------------- exact inverses
def exact_velocity_output(ref, t: np.ndarray) -> np.ndarray:
    """u from the normal form: u = (y' - R y - S eta) / Gamma, eta' = Q eta + P y."""
    R, S, G = -D / I1, np.array([K, D]) / I1, 1 / I1
    Q = np.array([[0.0, 1.0], [-K / I2, -D / I2]])
    P = np.array([-1.0, D / I2])
    sol = solve_ivp(
        lambda s, e: Q @ e + P * ref(s)[0],
        (0.0, t[-1]),
        [0.0, 0.0],
        t_eval=t,
        rtol=1e-12,
        atol=1e-14,
        method="DOP853",
    )
    y, yd = ref(t)[:, 0], ref(t, 1)[:, 0]
    return (yd - R * y - sol.y.T @ S) / G


def exact_angle_output(ref, t: np.ndarray) -> np.ndarray:
    """u = I1 y'' + d (y' - phi2') + k (y - phi2), phi2 from the internal dynamics."""

    def rhs(s, x):
        y, yd = ref(s)[0], ref(s, 1)[0]
        return [x[1], (D * (yd - x[1]) + K * (y - x[0])) / I2]

    sol = solve_ivp(
        rhs, (0.0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-12, atol=1e-14, method="DOP853"
    )
    p2, w2 = sol.y
    y, yd, ydd = ref(t)[:, 0], ref(t, 1)[:, 0], ref(t, 2)[:, 0]
    return I1 * ydd + D * (yd - w2) + K * (y - p2)


def exact_chain(ref, t: np.ndarray, m1=1.0, m2=1.0, k=1.0) -> np.ndarray:
    """Flat input: x2 = y, x1 = y + m2/k y'', u = m1 x1'' + k (x1 - x2)."""
    return m1 * (ref(t, 2)[:, 0] + m2 / k * ref(t, 4)[:, 0]) + m2 * ref(t, 2)[:, 0]


def max_input_error(model, ref, exact, dt, t_end, method, formulation="auto") -> float:
    ff = ServoConstraintFeedforward(model, ref, dt, method=method, formulation=formulation)
    tr = ff.solve(t_end)
    assert tr.converged.all()
    # u[k] is held over [t_k, t_{k+1}) and approximates the exact input at t_{k+1}
    return float(np.max(np.abs(tr.u[:, 0] - exact(ref, tr.t + dt))))


# ----------------------------------------------------------------------- accuracy
@pytest.mark.parametrize(
    ("method", "ratio", "bound_1k"), [("euler", 2.0, 3e-4), ("bdf2", 4.0, 3e-7)]
)
def test_velocity_output_convergence_order(method, ratio, bound_1k):
    ref = paper_reference()
    model = torsional("velocity")
    errs = [
        max_input_error(model, ref, exact_velocity_output, 1 / hz, 15.0, method)
        for hz in (500, 1000, 2000)
    ]
    print(f"r=1 {method}: max |u - u_exact| at 500/1000/2000 Hz: {errs}")
    assert errs[1] < bound_1k
    for coarse, fine in itertools.pairwise(errs):
        assert coarse / fine == pytest.approx(ratio, rel=0.05)


def test_discrete_states_match_exact_states():
    """q, v of the discrete solution: y exact at grid points, internal state O(dt)."""
    ref = paper_reference()
    dt = 1e-3
    tr = ServoConstraintFeedforward(torsional(), ref, dt).solve(15.0)
    np.testing.assert_allclose(tr.v[:, 0], ref(tr.t)[:, 0], atol=1e-11)
    Q = np.array([[0.0, 1.0], [-K / I2, -D / I2]])
    P = np.array([-1.0, D / I2])
    sol = solve_ivp(
        lambda s, e: Q @ e + P * ref(s)[0],
        (0, 15.0),
        [0, 0],
        t_eval=tr.t,
        rtol=1e-12,
        atol=1e-14,
        method="DOP853",
    )
    eta = np.column_stack([-(tr.q[:, 0] - tr.q[:, 1]), tr.v[:, 1]])
    err = np.abs(eta - sol.y.T).max()
    assert 1e-6 < err < 1e-3  # first order, not exact


@pytest.mark.parametrize(("method", "bound"), [("euler", 7e-3), ("bdf2", 6e-5)])
def test_angle_output_relative_degree_two(method, bound):
    """The paper's direct scheme at r = 2 (differences y_ref twice): order 1 / 2."""
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    model = torsional("angle")
    ff = ServoConstraintFeedforward(model, ref, 1e-3, method=method, formulation="direct")
    assert ff.relative_degree == (2,) and ff.formulation == "direct"
    e1 = max_input_error(model, ref, exact_angle_output, 1e-3, 5.0, method, "direct")
    e2 = max_input_error(model, ref, exact_angle_output, 5e-4, 5.0, method, "direct")
    print(f"r=2 {method}: 1 kHz {e1:.3e}, 2 kHz {e2:.3e}")
    assert e1 < bound
    assert e1 / e2 == pytest.approx(2.0 if method == "euler" else 4.0, rel=0.05)


def test_chain_relative_degree_four_direct():
    """Direct scheme, r = 4: truncation O(dt) at 500 Hz -> 1 kHz, rounding ~ dt^-4 above."""
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    model = chain()
    assert ServoConstraintFeedforward(model, ref, 1e-3).relative_degree == (4,)
    u_peak = np.abs(exact_chain(ref, np.linspace(0, 2, 2001))).max()
    e500 = max_input_error(model, ref, exact_chain, 2e-3, 5.0, "euler", "direct")
    e1k = max_input_error(model, ref, exact_chain, 1e-3, 5.0, "euler", "direct")
    b500 = max_input_error(model, ref, exact_chain, 2e-3, 5.0, "bdf2", "direct")
    b1k = max_input_error(model, ref, exact_chain, 1e-3, 5.0, "bdf2", "direct")
    print(f"r=4 (u_peak {u_peak:.1f}): euler {e500:.3e} / {e1k:.3e}, bdf2 {b500:.3e} / {b1k:.3e}")
    assert e1k < 0.02 * u_peak  # documented: 1.6 N of 106 N at 1 kHz
    assert e500 / e1k == pytest.approx(2.0, rel=0.1)
    assert b500 < 1e-3 * u_peak  # BDF2 at 500 Hz: truncation-dominated, 0.07 N
    # at 1 kHz BDF2 is rounding-dominated: bounded by 256 * eps_ref / dt^4 (module docs)
    assert b1k < 256 * 1e-14 / 1e-3**4
    assert b1k > b500  # refinement hurts: the dt^-4 rounding amplification is real


# ------------------------------------------------------------- kernels and paths
def test_online_equals_offline_bit_for_bit():
    for method in ("euler", "bdf2"):
        ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3, method=method)
        tr = ff.solve(3.0)
        online = np.array([ff.step(t).copy() for t in tr.t])
        assert np.array_equal(online, tr.u)
        ff.reset()
        assert ff.t == 0.0 and ff.steps_done == 0
        assert np.array_equal(ff.step(), tr.u[0])
        assert ff.last_iterations == tr.iterations[0]
        assert ff.last_residual == tr.residual[0]


def test_online_state_follows_grid():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    tr = ff.solve(1.0)
    for _ in range(500):
        ff.step()
    np.testing.assert_array_equal(ff.q, tr.q[500])
    np.testing.assert_array_equal(ff.v, tr.v[500])
    with pytest.raises(ValueError, match="does not match"):
        ff.step(0.2)


def test_bdf2_first_step_is_implicit_euler():
    e = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3).solve(0.5)
    b = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3, method="bdf2").solve(0.5)
    assert np.array_equal(e.u[0], b.u[0])
    assert not np.array_equal(e.u[-1], b.u[-1])


def test_numpy_path_matches_c_path():
    ref = paper_reference()
    c = ServoConstraintFeedforward(torsional(), ref, 1e-3, method="bdf2")
    py = ServoConstraintFeedforward(torsional(), ref, 1e-3, method="bdf2", backend="python")
    assert c.backend == "c" and py.backend == "python"
    a, b = c.solve(2.0), py.solve(2.0)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-12)
    online = np.array([py.step().copy() for _ in range(50)])
    np.testing.assert_allclose(online, a.u[:50], rtol=0, atol=1e-12)


def test_casadi_vm_fallback_matches(monkeypatch):
    ref = paper_reference()
    a = ServoConstraintFeedforward(pendulum(), PolynomialTransition(0, 1, 0, 1), 2e-3).solve(1.5)
    monkeypatch.setenv("SERVOFUNNEL_BACKEND", "casadi")
    vm = ServoConstraintFeedforward(pendulum(), PolynomialTransition(0, 1, 0, 1), 2e-3)
    assert vm.backend == "python"
    with pytest.raises(ValueError, match="backend='c'"):
        ServoConstraintFeedforward(torsional(), ref, 1e-3, backend="c")
    b = vm.solve(1.5)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-12)


def test_non_symbolic_reference_matches_compiled_reference():
    pr = paper_reference()
    cref = CallableReference(lambda t: pr(t), 1, derivatives=[lambda t: pr(t, 1)], vectorized=True)
    a = ServoConstraintFeedforward(torsional(), pr, 1e-3).solve(2.0)
    ffb = ServoConstraintFeedforward(torsional(), cref, 1e-3)
    assert not ffb.reference_compiled
    b = ffb.solve(2.0)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
    online = np.array([ffb.step().copy() for _ in range(100)])
    assert np.array_equal(online, b.u[:100])


@settings(max_examples=8, deadline=None)
@given(
    i1=st.floats(0.05, 0.5),
    i2=st.floats(0.05, 0.5),
    k=st.floats(5.0, 50.0),
    d=st.floats(0.0, 0.5),
    hz=st.sampled_from([200, 500, 1000]),
)
def test_solution_satisfies_discrete_equations(i1, i2, k, d, hz):
    """Independent numpy check of implicit Euler + servo-constraint, any parameters."""
    dt = 1.0 / hz
    ref = PolynomialTransition(0.0, 2.0, 0.0, 1.0)
    p = np.array([i1, i2, k, d])
    tr = ServoConstraintFeedforward(torsional(params=True), ref, dt, p=p).solve(1.5)
    q, v, u = tr.q, tr.v, tr.u[:-1, 0]
    Mv = np.array([i1, i2])
    spring = -d * (v[1:, 0] - v[1:, 1]) - k * (q[1:, 0] - q[1:, 1])
    np.testing.assert_allclose(q[1:] - q[:-1], dt * v[1:], atol=1e-12)
    acc = Mv * (v[1:] - v[:-1]) / dt
    np.testing.assert_allclose(acc[:, 0], spring + u, atol=1e-8 * (1 + np.abs(u).max()))
    np.testing.assert_allclose(acc[:, 1], -spring, atol=1e-8)
    np.testing.assert_allclose(v[1:, 0], ref(tr.t[1:])[:, 0], atol=1e-12)


# ------------------------------------------------------------------ failures
def test_newton_failure_raised_and_flagged():
    ref = PolynomialTransition(0.0, 2.0, 0.0, 1.0)
    ok = ServoConstraintFeedforward(pendulum(), ref, 0.02).solve(1.0)
    assert ok.converged.all() and ok.iterations.max() >= 2  # nonlinear: several updates
    ff = ServoConstraintFeedforward(pendulum(), ref, 0.02, max_iter=1, tol=1e-15)
    with pytest.raises(NewtonFailure) as info:
        ff.solve(1.0)
    err = info.value
    assert err.iterations == 1 and err.residual > 1e-15 and 0 < err.t <= 1.02
    assert f"t = {err.t:.9g} s" in str(err) and "after 1 iterations" in str(err)
    assert isinstance(err, RuntimeError)
    online = ServoConstraintFeedforward(pendulum(), ref, 0.02, max_iter=1, tol=1e-15)
    with pytest.raises(NewtonFailure):
        for _ in range(51):
            online.step()
    assert online.t == pytest.approx(err.t - 0.02)  # state not advanced past the failure

    flag = ServoConstraintFeedforward(
        pendulum(), ref, 0.02, max_iter=1, tol=1e-15, on_failure="flag"
    )
    tr = flag.solve(1.0)
    assert not tr.converged.all() and np.all(np.isfinite(tr.u))
    assert tr.residual[~tr.converged].min() > 1e-15
    for _ in range(51):
        flag.step()
    assert flag.any_failed


def test_nonfinite_is_a_failure():
    q, v, u = ca.SX.sym("q", 1), ca.SX.sym("v", 1), ca.SX.sym("u", 1)
    model = MultibodyModel(q, v, u, ca.DM([[1.0]]), -ca.log(1 - q), ca.DM([1.0]), q)
    ff = ServoConstraintFeedforward(model, PolynomialTransition(0.0, 2.0, 0.0, 1.0), 0.05)
    with pytest.raises(NewtonFailure, match=r"non-finite|maximum|singular"):
        ff.solve(1.0)


# --------------------------------------------------------------- initial values
def test_default_initial_values_are_rest():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    assert np.all(ff.q0 == 0) and np.all(ff.v0 == 0) and np.all(ff.u0 == 0)
    ff2 = ServoConstraintFeedforward(torsional("angle"), PolynomialTransition(0.3, 1.0, 0, 1), 1e-3)
    np.testing.assert_allclose(ff2.q0[0], 0.3, atol=1e-12)  # phi1 = y_ref(0)
    np.testing.assert_allclose(ff2.q0[0] - ff2.q0[1], 0.0, atol=1e-12)  # spring relaxed
    np.testing.assert_allclose(ff2.v0, 0.0, atol=1e-12)


def test_inconsistent_initial_values_messages():
    with pytest.raises(
        InconsistentInitialValues, match=r"h\(q0, v0\) = y_ref\(t0\).*value 0.5.*expected 0"
    ):
        ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3, x0=([0, 0], [0.5, 0]))
    with pytest.raises(
        InconsistentInitialValues, match=r"d\^1/dt\^1 y0.*value 0.3.*expected 0"
    ) as e:
        ServoConstraintFeedforward(
            torsional("angle"), PolynomialTransition(0, 1, 0, 1), 1e-3, x0=([0, 0], [0.3, 0])
        )
    assert isinstance(e.value, ValueError) and "relative degree 2" in str(e.value)
    # consistent, not at rest: accepted as given
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3, x0=([1, 1], [0, 0.2]))
    np.testing.assert_array_equal(ff.q, [1, 1])


def test_argument_validation():
    ref = paper_reference()
    for kwargs, msg in [
        ({"dt": 0.0}, "dt must be"),
        ({"method": "rk4"}, "method must be"),
        ({"max_iter": 0}, "max_iter must be"),
        ({"tol": -1.0}, "tol must be"),
        ({"on_failure": "ignore"}, "on_failure must be"),
    ]:
        args = {"dt": 1e-3, **kwargs}
        with pytest.raises(ValueError, match=msg):
            ServoConstraintFeedforward(torsional(), ref, **args)
    with pytest.raises(ValueError, match="grid point"):
        ServoConstraintFeedforward(torsional(), ref, 1e-3).solve(0.0005)


# ------------------------------------------------------------------------ tables
def test_table_and_lookup():
    dt = 1e-3
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), dt)
    tr = ff.solve(2.0)
    grid = np.arange(1001) * dt
    np.testing.assert_array_equal(ff.table(grid), tr.u[:1001])
    np.testing.assert_array_equal(ff.table(grid[200:]), tr.u[200:1001])
    with pytest.raises(ValueError, match="spacing"):
        ff.table(np.arange(10) * 5e-4)

    hold = FeedforwardTable(tr, "hold")
    np.testing.assert_array_equal(hold(tr.t), tr.u)
    fine = np.arange(4002) * (dt / 2)
    np.testing.assert_array_equal(hold(fine)[1::2], tr.u)  # finer rate: each value twice
    np.testing.assert_array_equal(hold(fine)[0::2], tr.u)
    lin = FeedforwardTable(tr, "linear")
    np.testing.assert_allclose(lin(tr.t[1:]), tr.u[:-1], atol=1e-15)  # knots (t_{k+1}, u[k])
    np.testing.assert_allclose(lin(tr.t[1:] + dt / 2), 0.5 * (tr.u[:-1] + tr.u[1:]), atol=1e-14)
    assert hold(0.5).shape == (1,)
    with pytest.raises(ValueError, match="span"):
        hold(2.5)
    with pytest.raises(ValueError, match="interpolation"):
        FeedforwardTable(tr, "cubic")


def test_condition_numbers_documented():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    c, cs = ff.condition_numbers()
    assert cs < c and cs < 10


# ------------------------------------------------- issue 10: time and parameters
def test_step_refuses_a_non_finite_time():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="does not match the solver's time"):
            ff.step(bad)
    assert ff.steps_done == 0  # nothing was solved
    ff.step(0.0)
    assert ff.steps_done == 1


def test_parameter_vector_validated_like_the_model_values():
    model = torsional(params=True)
    ref = paper_reference()
    with pytest.raises(ModelError, match=r"caused by I1 = -0.136.*not positive definite"):
        ServoConstraintFeedforward(model, ref, 1e-3, p=[-I1, I2, K, D])
    with pytest.raises(ModelError, match="parameter I2 of model torsional must be finite, got nan"):
        ServoConstraintFeedforward(model, ref, 1e-3, p=[I1, np.nan, K, D])
    with pytest.raises(ModelError, match="must have 4 entries, got 3"):
        ServoConstraintFeedforward(model, ref, 1e-3, p=[I1, I2, K])
    with pytest.raises(ModelError, match="must hold 4 numbers"):
        ServoConstraintFeedforward(model, ref, 1e-3, p=["a", I2, K, D])
    # a valid vector other than the default is used
    ff = ServoConstraintFeedforward(model, ref, 1e-3, p=[2 * I1, I2, K, D])
    np.testing.assert_array_equal(ff.p, [2 * I1, I2, K, D])


# ------------------------------------ issue 17: index reduction, any relative degree
def chain3() -> MultibodyModel:
    """Three unit masses, unit springs, anchored; output the middle position (r = 4).

    Unlike the two-mass chain, the output leaves internal dynamics (the third mass), so
    the projected scheme has a truncation error of the method's order.
    """
    q, v, u = ca.SX.sym("x", 3), ca.SX.sym("w", 3), ca.SX.sym("F", 1)
    f = ca.vertcat(-q[0] - (q[0] - q[1]), (q[0] - q[1]) - (q[1] - q[2]), q[1] - q[2])
    return MultibodyModel(q, v, u, ca.DM.eye(3), f, ca.DM([1, 0, 0]), q[1], name="chain3")


def exact_chain3(ref, t: np.ndarray) -> np.ndarray:
    """x3'' = y - x3 (solve_ivp), x1 = y + y'' + (y - x3), u = x1'' + x1 + (x1 - y)."""
    sol = solve_ivp(
        lambda s, x: [x[1], ref(s)[0] - x[0]], (0.0, t[-1]), [0.0, 0.0], t_eval=t,
        rtol=1e-13, atol=1e-15, method="DOP853",
    )
    x3 = sol.y[0]
    y, y2, y4 = ref(t)[:, 0], ref(t, 2)[:, 0], ref(t, 4)[:, 0]
    x1 = y + y2 + (y - x3)
    x1dd = y2 + y4 + (y2 - (y - x3))
    return x1dd + x1 + (x1 - y)


HALVINGS = (2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4)


@pytest.mark.parametrize(("method", "ratio"), [("euler", 2.0), ("bdf2", 4.0)])
def test_projected_relative_degree_four_converges_at_the_method_order(method, ratio):
    """r = 4 with internal dynamics: error halves (Euler) / quarters (BDF2) down to 0.125 ms."""
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    model = chain3()
    errs, ests = [], []
    for dt in HALVINGS:
        ff = ServoConstraintFeedforward(model, ref, dt, method=method)
        assert ff.formulation == "projected" and ff.relative_degree == (4,)
        tr = ff.solve(5.0)
        assert tr.converged.all()
        errs.append(float(np.max(np.abs(tr.u[:, 0] - exact_chain3(ref, tr.t + dt)))))
        ests.append(tr.error_estimate_max)
    print(f"chain3 r=4 {method}: {errs}")
    for coarse, fine in itertools.pairwise(errs):
        assert coarse / fine == pytest.approx(ratio, rel=0.02)
    # the step-doubling estimate is the error to within 2 % (asymptotic regime)
    np.testing.assert_allclose(ests, errs, rtol=0.02)
    u_peak = 100.1  # max |u_exact| of this transition (measured, 100.09)
    if method == "bdf2":
        assert errs[1] < 1e-3 * u_peak  # 1 kHz: 3.7e-5 of a 100 N peak


def test_projected_flat_chain_is_exact_to_rounding():
    """No internal dynamics (flat output): no truncation error at any step, any method."""
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    u_peak = np.abs(exact_chain(ref, np.linspace(0, 2, 2001))).max()
    for method in ("euler", "bdf2"):
        for dt in (2e-3, 1.25e-4):
            err = max_input_error(chain(), ref, exact_chain, dt, 5.0, method)
            assert err < 1e-11 * u_peak  # measured <= 1.2e-10 of 106 N


def test_projected_is_well_conditioned_where_direct_is_not():
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    direct = ServoConstraintFeedforward(chain(), ref, 1e-3, formulation="direct")
    proj = ServoConstraintFeedforward(chain(), ref, 1e-3, formulation="projected")
    assert direct.condition_numbers()[1] > 1e9  # ~dt^-4
    assert proj.condition_numbers()[1] < 1e4


def test_projected_needs_reference_derivatives():
    pr = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    cref = CallableReference(lambda t: pr(t), 1, derivatives=[lambda t: pr(t, 1)], vectorized=True)
    with pytest.raises(ValueError, match="derivatives up to order"):
        ServoConstraintFeedforward(torsional("angle"), cref, 1e-3, formulation="projected")


def test_projected_with_a_reference_evaluated_in_numpy_matches_compiled():
    pr = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    cref = CallableReference(
        lambda t: pr(t), 1, derivatives=[lambda t, k=k: pr(t, k) for k in (1, 2, 3, 4)],
        vectorized=True,
    )
    a = ServoConstraintFeedforward(chain3(), pr, 1e-3).solve(2.0)
    ffb = ServoConstraintFeedforward(chain3(), cref, 1e-3)
    assert not ffb.reference_compiled
    b = ffb.solve(2.0)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
    online = np.array([ffb.step().copy() for _ in range(100)])
    assert np.array_equal(online, b.u[:100])
    py = ServoConstraintFeedforward(chain3(), pr, 1e-3, backend="python").solve(2.0)
    np.testing.assert_allclose(py.u, a.u, rtol=0, atol=1e-10)


def test_error_estimate_flags_above_tolerance():
    ref = paper_reference()
    tr = ServoConstraintFeedforward(torsional(), ref, 1e-3, error_tol=1e-3).solve(15.0)
    err = np.abs(tr.u[:, 0] - exact_velocity_output(ref, tr.t + 1e-3))
    assert tr.error_estimate.shape == tr.u.shape
    assert tr.error_estimate_max == pytest.approx(err.max(), rel=0.05)
    assert not tr.estimate_exceeds
    tight = ServoConstraintFeedforward(torsional(), ref, 1e-3, error_tol=1e-5).solve(15.0)
    assert tight.estimate_exceeds
    assert np.isnan(ServoConstraintFeedforward(torsional(), ref, 1e-3).solve(
        1.0, estimate_error=False).error_estimate_max)


# ------------------------------------------------------ issue 17: well-posedness
def test_single_input_crane_refused_at_every_step():
    """The crane of issue 17: relative degree 4 at theta = 0, 2 anywhere else."""
    from servofunnel.core.systems import cart_pendulum_crane

    ref = PolynomialTransition(0.0, 1.0, 0.0, 3.0, smoothness=7)
    for dt in HALVINGS:
        with pytest.raises(IllPosedOutput, match="no well-defined relative degree") as info:
            ServoConstraintFeedforward(cart_pendulum_crane(), ref, dt)
        err = info.value
        assert err.degree == (4,) and err.degree_here == (2,)
        assert "4 at the point and 2 in every neighbourhood" in str(err)
        assert "q = [0.0, 0.0]" in str(err)


def test_single_input_crane_from_kane_refused():
    """The new user's route: the same crane through sympy.physics.mechanics."""
    sp = pytest.importorskip("sympy")
    me = pytest.importorskip("sympy.physics.mechanics")
    t = me.dynamicsymbols._t
    x, th, xd, thd, F = me.dynamicsymbols("x theta xd thetad F")
    mc, ml, l, g = sp.symbols("mc ml l g")
    N = me.ReferenceFrame("N")
    O = me.Point("O")
    O.set_vel(N, 0)
    cart = O.locatenew("C", x * N.x)
    cart.set_vel(N, xd * N.x)
    P = cart.locatenew("P", l * sp.sin(th) * N.x - l * sp.cos(th) * N.y)
    P.set_vel(N, P.pos_from(O).dt(N).subs({x.diff(t): xd, th.diff(t): thd}))
    kane = me.KanesMethod(
        N, q_ind=[x, th], u_ind=[xd, thd], kd_eqs=[x.diff(t) - xd, th.diff(t) - thd]
    )
    kane.kanes_equations(
        [me.Particle("cart", cart, mc), me.Particle("load", P, ml)],
        [(cart, F * N.x), (P, -ml * g * N.y)],
    )
    model = MultibodyModel.from_kane(
        kane, [F], [x + l * sp.sin(th)], params={"mc": 1.0, "ml": 0.2, "l": 0.5, "g": 9.81}
    )
    assert model.relative_degree() == (4,)  # pointwise: what misled the user
    with pytest.raises(IllPosedOutput, match="relative degree is 4 at the point and 2"):
        ServoConstraintFeedforward(model, PolynomialTransition(0.0, 1.0, 0.0, 3.0), 1e-3)


def lever() -> MultibodyModel:
    """u acts through cos(q): the decoupling matrix cos(q) vanishes at q = pi/2."""
    q, v, u = ca.SX.sym("q"), ca.SX.sym("v"), ca.SX.sym("u")
    return MultibodyModel(q, v, u, ca.DM([[1.0]]), -0.1 * v, ca.cos(q), q, name="lever")


def test_singularity_along_the_trajectory_stops_the_solve_with_time_and_state():
    ref = PolynomialTransition(0.0, 2.0, 0.0, 2.0)
    t_star = 1.19873289322492  # y_ref(t*) = pi/2 (brentq)
    for dt in (1e-3, 1.25e-4):
        with pytest.raises(IllPosedOutput, match=r"ill-posed at t = .*decoupling matrix") as info:
            ServoConstraintFeedforward(lever(), ref, dt).solve(3.0)
        err = info.value
        assert t_star <= err.t < t_star + dt + 1e-12  # the first state past the singularity
        assert err.q[0] == pytest.approx(ref(err.t)[0], abs=1e-9) and err.q[0] > np.pi / 2
        assert err.degree == (2,)
        online = ServoConstraintFeedforward(lever(), ref, dt)
        with pytest.raises(IllPosedOutput) as info2:
            for _ in range(round(3.0 / dt)):
                online.step()
        assert info2.value.t == err.t
        flag = ServoConstraintFeedforward(lever(), ref, dt, on_ill_posed="flag", on_failure="flag")
        tr = flag.solve(3.0)
        bad = np.flatnonzero(~tr.well_posed)
        assert bad.size >= 1 and tr.t[bad[0]] + dt == pytest.approx(err.t)


def test_constant_decoupling_is_checked_once():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    assert not ff.lie.state_dependent
    lev = ServoConstraintFeedforward(lever(), PolynomialTransition(0, 1, 0, 1), 1e-3)
    assert lev.lie.state_dependent


def test_relative_degree_drop_along_the_trajectory_is_reported():
    """The input reaches the output's second derivative once q2 > 0.5: r drops from 4 to 2."""
    q, v, u = ca.SX.sym("x", 2), ca.SX.sym("w", 2), ca.SX.sym("F", 1)
    s = -(q[0] - q[1])
    gain = ca.fmax(q[1] - 0.5, 0) ** 3
    model = MultibodyModel(
        q, v, u, ca.DM.eye(2), ca.vertcat(s, -s), ca.vertcat(1, gain), q[1], name="leak"
    )
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    ff = ServoConstraintFeedforward(model, ref, 1e-3)
    assert ff.relative_degree == (4,)
    with pytest.raises(IllPosedOutput, match="lower-order input coefficient is non-zero") as info:
        ff.solve(3.0)
    err = info.value
    assert err.q[1] > 0.5 and err.degree == (4,) and err.degree_here == (2,)
    t_half = 1.0  # y_ref(1) = 0.5 by symmetry of the transition
    assert t_half < err.t < t_half + 0.2


def test_last_trajectory_exposes_the_estimate_for_the_run_record():
    ff = ServoConstraintFeedforward(torsional(), paper_reference(), 1e-3)
    assert ff.last_trajectory is None
    tr = ff.solve(1.0)
    assert ff.last_trajectory is tr and np.isfinite(tr.error_estimate_max)


# --------------------------------------------------- issue 15: detection only
def relocated(lam: float) -> MultibodyModel:
    """Torsional oscillator, y = phi1' + lam (phi2' - phi1'): non-minimum phase for lam > 1."""
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 1)
    spring = -D * (v[0] - v[1]) - K * (q[0] - q[1])
    return MultibodyModel(
        q, v, u, ca.diag(ca.DM([I1, I2])), ca.vertcat(spring, -spring), ca.DM([1, 0]),
        v[0] + lam * (v[1] - v[0]), name=f"relocated_{lam:g}",
    )


def test_non_minimum_phase_output_refused_with_its_eigenvalues():
    from servofunnel.core.feedforward import UnstableZeroDynamics
    from servofunnel.core.normal_form import byrnes_isidori

    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    ok = ServoConstraintFeedforward(relocated(0.5), ref, 1e-3)
    assert np.all(ok.zero_dynamics.real <= 1e-9)
    nf = byrnes_isidori(relocated(2.0).linearize())  # independent: the normal form
    assert nf.minimum_phase == "non-minimum phase"
    with pytest.raises(UnstableZeroDynamics, match=r"non-minimum phase.*stable inversion") as info:
        ServoConstraintFeedforward(relocated(2.0), ref, 1e-3)
    np.testing.assert_allclose(
        np.sort_complex(info.value.eigenvalues[np.abs(info.value.eigenvalues) > 1e-9]),
        np.sort_complex(nf.zero_dynamics_eigenvalues[np.abs(nf.zero_dynamics_eigenvalues) > 1e-9]),
        rtol=1e-9,
    )
    unstable = info.value.eigenvalues[info.value.eigenvalues.real > 1e-6]
    assert unstable.size == 1 and f"{unstable[0].real:.1f}" in str(info.value)  # 16.8
    # overridable: the forward solve then runs (Newton converges to rounding), and its
    # internal dynamics grow like exp(16.8 t): 1e6 rad by 1.6 s
    allowed = ServoConstraintFeedforward(
        relocated(2.0), ref, 1e-3, unstable_zero_dynamics="allow"
    )
    assert allowed.zero_dynamics is None
    q = np.abs(allowed.solve(2.0).q[:, 0])
    assert np.log(q[1600] / q[1000]) / 0.6 == pytest.approx(unstable[0].real, rel=0.02)
    assert ok.solve(2.0).converged.all() and np.abs(ok.solve(2.0).q).max() < 10.0
