"""Tests of servofunnel.core.feedback: funnel functions, the symbolic law, FunnelController."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from servofunnel.core.feedback import (
    PAPER_FUNNELS,
    CallableFunnel,
    ConstantFunnel,
    ExponentialFunnel,
    FunnelController,
    FunnelError,
    FunnelViolation,
    funnel_law,
    paper_funnel,
)
from servofunnel.core.reference import (
    CallableReference,
    ConstantReference,
    PolynomialTransition,
    paper_reference,
)

finite = st.floats(-50.0, 50.0, allow_nan=False)


def law(e, psi, max_gain=1e3, sign=1.0):
    """Evaluate funnel_law with y_ref = 0 (so y = e); returns numpy values."""
    e = np.atleast_1d(np.asarray(e, dtype=float))
    out = funnel_law(e.size)(e, np.zeros(e.size), psi, max_gain, sign)
    err, gain, outside, u = (np.array(o, dtype=float).ravel() for o in out)
    return err, float(gain[0]), float(outside[0]), u


# -- funnel functions ----------------------------------------------------------------------


def test_exponential_funnel_closed_form_and_bounds():
    f = ExponentialFunnel(5, 0.3, 0.3)
    t = np.linspace(0.0, 20.0, 101)
    np.testing.assert_allclose(f(t), 5 * np.exp(-0.3 * t) + 0.3, rtol=1e-15)
    for k in range(1, 5):
        np.testing.assert_allclose(f.derivative(t, k), 5 * (-0.3) ** k * np.exp(-0.3 * t))
    assert isinstance(f(1.0), float)
    assert (f.inf, f.sup) == (0.3, 5.3)
    assert f(0.0) == f.sup
    # no decay: constant s + c
    g = ExponentialFunnel(2.0, 0.0, 0.5)
    assert (g.inf, g.sup) == (2.5, 2.5)
    # finite differences of the derivative
    h = 1e-4
    fd = (f(t[1:-1] + h) - f(t[1:-1] - h)) / (2 * h)
    np.testing.assert_allclose(fd, f.derivative(t[1:-1]), rtol=1e-7)


@pytest.mark.parametrize(
    "funnel", [ExponentialFunnel(5, 0.1, 0.3), ExponentialFunnel(0, 0.4, 1.0), ConstantFunnel(0.7)]
)
def test_funnel_symbolic_equals_numpy(funnel):
    t = ca.SX.sym("t")
    f = ca.Function("f", [t], [funnel.symbolic(t)])
    grid = np.linspace(0.0, 30.0, 61)
    np.testing.assert_allclose(np.array(f(grid[None, :])).ravel(), funnel(grid), rtol=1e-15)


def test_constant_funnel():
    f = ConstantFunnel(0.25)
    np.testing.assert_array_equal(f(np.arange(4.0)), 0.25)
    np.testing.assert_array_equal(f.derivative(np.arange(4.0), 2), 0.0)
    assert (f.inf, f.sup) == (0.25, 0.25)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((5, 0.1, -1), r"funnel\.c must be > 0, got -1"),
        ((5, 0.1, 0), r"funnel\.c must be > 0, got 0"),
        ((-1, 0.1, 0.3), r"funnel\.s must be >= 0, got -1"),
        ((5, -0.1, 0.3), r"funnel\.q must be >= 0, got -0\.1"),
        ((5, 0.1, float("nan")), r"funnel\.c must be finite"),
        (("x", 0.1, 0.3), r"funnel\.s must be a real number"),
    ],
)
def test_exponential_funnel_validation(args, match):
    with pytest.raises(FunnelError, match=match):
        ExponentialFunnel(*args)
    assert issubclass(FunnelError, ValueError)


def test_constant_funnel_validation():
    with pytest.raises(FunnelError, match=r"funnel\.c must be > 0, got -0\.5"):
        ConstantFunnel(-0.5)


def test_paper_funnels():
    assert PAPER_FUNNELS == {
        "P_fb1": (5, 0.1, 0.3),
        "P_fb2": (1, 0.1, 0.5),
        "P_fb3": (3, 0.1, 0.5),
        "P_fb4": (5, 0.1, 0.5),
        "P_fb5": (8, 0.1, 0.5),
        "P_fb6": (5, 0.3, 0.3),
    }
    f = paper_funnel("P_fb6")
    assert (f.s, f.q, f.c) == (5.0, 0.3, 0.3)
    with pytest.raises(FunnelError, match=r"unknown funnel parameter set 'P_fb7'.*P_fb1"):
        paper_funnel("P_fb7")


def test_callable_funnel_checks_values():
    f = CallableFunnel(lambda t: 1.0 + np.cos(t), derivatives=[lambda t: -np.sin(t)])
    assert f.inf is None and f.symbolic(ca.SX.sym("t")) is None
    assert f(0.0) == 2.0
    assert f.derivative(np.pi / 2) == pytest.approx(-1.0)
    with pytest.raises(FunnelError, match=r"psi\(t\) must be finite and > 0, got 0 at t=3\.14159"):
        f(np.array([0.0, np.pi]))
    with pytest.raises(FunnelError, match="derivative of order 2 requested"):
        f.derivative(0.0, 2)
    bounded = CallableFunnel(lambda t: 0.5, inf=0.6)
    with pytest.raises(FunnelError, match=r">= inf = 0\.6, got 0\.5 at t=0"):
        bounded(0.0)
    nan = CallableFunnel(lambda t: np.nan)
    with pytest.raises(FunnelError, match="must be finite"):
        nan(1.0)
    vec = CallableFunnel(lambda t: 2.0 + 0 * t, vectorized=True)
    np.testing.assert_array_equal(vec(np.arange(3.0)), 2.0)
    with pytest.raises(FunnelError, match=r"funnel\.inf must be > 0, got -1"):
        CallableFunnel(np.exp, inf=-1)
    with pytest.raises(FunnelError, match="must be callable"):
        CallableFunnel(1.0)


# -- the symbolic law ---------------------------------------------------------------------

vectors = st.integers(1, 3).flatmap(lambda m: st.lists(finite, min_size=m, max_size=m))


@settings(max_examples=150, deadline=None)
@given(e=vectors, psi=st.floats(0.05, 20.0), frac=st.floats(0.0, 0.999))
def test_law_inside_exact_finite_odd(e, psi, frac):
    e = np.asarray(e)
    n = np.linalg.norm(e)
    assume(n > 1e-6)
    e = e / n * frac * psi  # strictly inside
    g_exact = psi**2 / (psi**2 - float(e @ e))
    err, gain, outside, u = law(e, psi, max_gain=1e6)
    np.testing.assert_allclose(err, e)
    assert outside == 0.0
    assert np.all(np.isfinite(u))
    assert gain >= 1.0
    assert gain == pytest.approx(g_exact, rel=1e-12)
    np.testing.assert_allclose(u, -g_exact * e, rtol=1e-12, atol=1e-300)
    # direction -e
    if np.linalg.norm(u) > 0:
        cos = float(u @ e) / (np.linalg.norm(u) * np.linalg.norm(e))
        assert cos == pytest.approx(-1.0, abs=1e-12)
    # odd in e
    _, gain_m, _, u_m = law(-e, psi, max_gain=1e6)
    assert gain_m == gain
    np.testing.assert_array_equal(u_m, -u)


@settings(max_examples=100, deadline=None)
@given(
    direction=vectors,
    psi=st.floats(0.05, 20.0),
    a=st.floats(0.0, 0.9999),
    b=st.floats(0.0, 0.9999),
)
def test_gain_monotone_in_norm(direction, psi, a, b):
    d = np.asarray(direction)
    assume(np.linalg.norm(d) > 1e-6)
    d = d / np.linalg.norm(d)
    lo, hi = sorted((a, b))
    g_lo = law(lo * psi * d, psi, max_gain=1e9)[1]
    g_hi = law(hi * psi * d, psi, max_gain=1e9)[1]
    assert g_lo <= g_hi * (1 + 1e-12)


def test_gain_unbounded_towards_boundary():
    psi = 0.3
    gains = []
    for eps in 10.0 ** -np.arange(1, 10):
        gain = law([psi * (1 - eps)], psi, max_gain=1e15)[1]
        assert gain == pytest.approx(1.0 / (eps * (2 - eps)), rel=1e-6)
        gains.append(gain)
    assert np.all(np.diff(gains) > 0) and gains[-1] > 1e8


@settings(max_examples=100, deadline=None)
@given(e=vectors, psi=st.floats(0.05, 5.0), over=st.floats(1.0, 10.0), max_gain=st.floats(1.5, 1e4))
def test_law_outside_never_flips_sign(e, psi, over, max_gain):
    e = np.asarray(e)
    assume(np.linalg.norm(e) > 1e-6)
    e = e / np.linalg.norm(e) * psi * over  # on or beyond the boundary
    assume(e @ e >= psi**2 * (1 + 1e-12))  # (normalisation rounds)
    _, gain, outside, u = law(e, psi, max_gain=max_gain)
    assert outside == 1.0
    assert gain == max_gain
    np.testing.assert_allclose(u, -max_gain * e, rtol=1e-15)
    _, _, _, u_neg = law(e, psi, max_gain=max_gain, sign=-1.0)
    np.testing.assert_allclose(u_neg, max_gain * e, rtol=1e-15)


def test_gain_clamped_inside_is_not_outside():
    psi, max_gain = 1.0, 10.0
    e = [0.99]  # exact gain 50.25 > max_gain
    _, gain, outside, u = law(e, psi, max_gain=max_gain)
    assert (gain, outside) == (10.0, 0.0)
    np.testing.assert_allclose(u, [-9.9])


# -- the controller -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_ctrl():
    c = FunnelController(paper_reference(), paper_funnel("P_fb6"), on_boundary="saturate")
    c.reset(0.0, 1e-3)
    return c


@pytest.fixture(scope="module")
def mimo_ctrl():
    ref = PolynomialTransition([0.0, 1.0], [2.0, -1.0], 0.0, 4.0, 3)
    c = FunnelController(ref, ExponentialFunnel(2.0, 0.5, 0.4), on_boundary="saturate", sign=-1)
    c.reset(0.0, 1e-3)
    return c


def block_eval(ctrl, t, y):
    block = ctrl.sample_block(1e-3)
    w = block.exo(np.array([t]), np.random.default_rng(0))[0]
    _x_next, out, log = block.fn(t, ca.DM(0, 1), y, w, block.p)
    return np.array(out).ravel(), np.array(log).ravel()


def test_log_names_and_block_layout(paper_ctrl, mimo_ctrl):
    assert paper_ctrl.log_names == ("y_ref", "e", "psi", "gain", "outside", "u_fb", "u")
    assert mimo_ctrl.log_names == (
        "y_ref[0]", "y_ref[1]", "e[0]", "e[1]", "psi", "gain", "outside",
        "u_fb[0]", "u_fb[1]", "u[0]", "u[1]",
    )  # fmt: skip
    b = mimo_ctrl.sample_block(1e-3)
    assert (b.n_x, b.n_in, b.n_w, b.n_out) == (0, 2, 3, 2)
    np.testing.assert_array_equal(b.p, [1e3, -1.0])
    assert b.log_names == mimo_ctrl.log_names
    t = np.linspace(0, 5, 11)
    w = b.exo(t, np.random.default_rng(0))
    np.testing.assert_array_equal(w[:, :2], mimo_ctrl.reference(t))
    np.testing.assert_array_equal(w[:, 2], mimo_ctrl.funnel(t))
    assert paper_ctrl.fast_path and mimo_ctrl.fast_path


@settings(max_examples=150, deadline=None)
@given(t=st.floats(-1.0, 16.0), y=st.floats(-20.0, 20.0))
def test_step_equals_block_scalar(paper_ctrl, t, y):
    u = paper_ctrl.step(t, np.array([y])).copy()
    out, log = block_eval(paper_ctrl, t, [y])
    np.testing.assert_allclose(u, out, rtol=1e-13, atol=1e-13)
    last = np.concatenate([paper_ctrl.last[n] for n in paper_ctrl.log_names])
    np.testing.assert_allclose(last, log, rtol=1e-13, atol=1e-13)
    # and against the closed form
    y_ref = paper_reference()(t)[0]
    psi = paper_funnel("P_fb6")(t)
    e = y - y_ref
    g = min(1e3, psi**2 / (psi**2 - e**2)) if abs(e) < psi else 1e3
    assert last[1] == pytest.approx(e, abs=1e-12)
    assert u[0] == pytest.approx(-g * e, rel=1e-10, abs=1e-12)
    assert last[4] == float(abs(e) >= psi)


@settings(max_examples=100, deadline=None)
@given(t=st.floats(0.0, 6.0), y=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2))
def test_step_equals_block_mimo(mimo_ctrl, t, y):
    u = mimo_ctrl.step(t, np.array(y)).copy()
    out, log = block_eval(mimo_ctrl, t, y)
    np.testing.assert_allclose(u, out, rtol=1e-13, atol=1e-13)
    last = np.concatenate([mimo_ctrl.last[n] for n in mimo_ctrl.log_names])
    np.testing.assert_allclose(last, log, rtol=1e-13, atol=1e-13)
    # vector signals are also available whole, as views of the same entries
    np.testing.assert_array_equal(mimo_ctrl.last["e"], [last[2], last[3]])
    np.testing.assert_array_equal(mimo_ctrl.last["u"], u)
    e = np.asarray(y) - mimo_ctrl.reference(t)
    psi = mimo_ctrl.funnel(t)
    if e @ e < psi**2 * (1 - 1e-3):
        g = psi**2 / (psi**2 - e @ e)
        np.testing.assert_allclose(u, +g * e, rtol=1e-12, atol=1e-14)  # sign = -1


def test_slow_path_matches_fast_path(paper_ctrl):
    ref = paper_reference()
    fun = paper_funnel("P_fb6")
    slow = FunnelController(
        CallableReference(lambda t: ref(t), 1),
        CallableFunnel(lambda t: fun(t)),
        on_boundary="saturate",
    )
    assert not slow.fast_path
    slow.reset(0.0, 1e-3)
    rng = np.random.default_rng(1)
    for t in np.linspace(0, 15, 31):
        y = ref(t) + rng.normal(0, 1.0, 1)
        np.testing.assert_allclose(slow.step(t, y), paper_ctrl.step(t, y), rtol=1e-13)
        for n in slow.log_names:
            assert slow.last[n][0] == pytest.approx(paper_ctrl.last[n][0], rel=1e-13, abs=1e-14)


def test_last_is_a_live_view(paper_ctrl):
    paper_ctrl.step(1.0, np.array([0.1]))
    view = paper_ctrl.last["u"]
    before = view[0]
    u = paper_ctrl.step(2.0, np.array([0.3]))
    assert view[0] == u[0] != before
    assert u is paper_ctrl.step(3.0, np.array([0.3]))  # same buffer every step


def test_raise_policy():
    c = FunnelController(ConstantReference(1.0), ConstantFunnel(0.5), max_gain=100.0)
    c.reset(0.0, 1e-3)
    np.testing.assert_allclose(c.step(0.0, [1.3]), [-0.3 * 0.25 / (0.25 - 0.09)])
    with pytest.raises(FunnelViolation) as info:
        c.step(0.125, [1.75])
    err = info.value
    assert isinstance(err, RuntimeError)
    assert (err.t, err.psi, err.norm, err.initial) == (0.125, 0.5, 0.75, False)
    np.testing.assert_array_equal(err.e, [0.75])
    msg = str(err)
    assert "t=0.125" in msg and "||e||=0.75" in msg and "psi=0.5" in msg and "e=0.75" in msg
    # the violating sample is logged, with the clamped gain and no sign flip
    assert (c.last["outside"][0], c.last["gain"][0]) == (1.0, 100.0)
    assert c.last["u"][0] == -75.0


def test_saturate_policy_continues():
    c = FunnelController(ConstantReference([0.0, 0.0]), ConstantFunnel(1.0), on_boundary="saturate")
    c.reset(0.0, 1e-3)
    c.step(0.0, [0.1, 0.2])
    u = c.step(0.001, [3.0, -4.0])  # ||e|| = 5 > psi
    np.testing.assert_allclose(u, [-3000.0, 4000.0])
    assert c.last["outside"][0] == 1.0
    u = c.step(0.002, [0.0, 0.5])  # back inside
    assert c.last["outside"][0] == 0.0
    np.testing.assert_allclose(u, [0.0, -0.5 / 0.75])


def test_initial_condition_check():
    c = FunnelController(ConstantReference(0.0), ConstantFunnel(0.5))
    c.reset(0.0, 1e-3)
    with pytest.raises(
        FunnelViolation, match=r"initial error .* t=0 s, \|\|e\|\|=0\.5 >= psi=0\.5"
    ):
        c.step(0.0, [-0.5])
    assert c.last["e"][0] == -0.5
    c.reset(0.0, 1e-3)  # a fresh run checks again
    with pytest.raises(FunnelViolation) as info:
        c.step(0.0, [0.6])
    assert info.value.initial
    c.reset(0.0, 1e-3)
    c.step(0.0, [0.1])
    with pytest.raises(FunnelViolation) as info:
        c.step(0.001, [0.6])
    assert not info.value.initial
    s = FunnelController(ConstantReference(0.0), ConstantFunnel(0.5), on_boundary="saturate")
    s.reset()
    s.step(0.0, [0.7])  # flagged, not raised
    assert s.last["outside"][0] == 1.0


def test_callable_funnel_non_positive_raises_in_step_and_block():
    fun = CallableFunnel(lambda t: 1.0 - t)  # reaches 0 at t = 1
    c = FunnelController(ConstantReference(0.0), fun, on_boundary="saturate")
    c.reset()
    c.step(0.5, [0.1])
    with pytest.raises(FunnelError, match=r"psi\(t\) must be finite and > 0, got -0\.5 at t=1\.5"):
        c.step(1.5, [0.1])
    block = c.sample_block(0.01)
    with pytest.raises(FunnelError, match="must be finite and > 0"):
        block.exo(np.linspace(0, 2, 201), np.random.default_rng(0))


def test_step_before_reset_and_argument_validation():
    ref, fun = ConstantReference(0.0), ConstantFunnel(1.0)
    with pytest.raises(RuntimeError, match="before reset"):
        FunnelController(ref, fun).step(0.0, [0.0])
    with pytest.raises(FunnelError, match="on_boundary must be one of"):
        FunnelController(ref, fun, on_boundary="clip")
    with pytest.raises(FunnelError, match=r"max_gain must be finite and in \(1, 1e300\], got 0\.5"):
        FunnelController(ref, fun, max_gain=0.5)
    with pytest.raises(FunnelError, match=r"max_gain must be finite and in \(1, 1e300\], got inf"):
        FunnelController(ref, fun, max_gain=np.inf)
    with pytest.raises(FunnelError, match=r"sign must be \+1 or -1, got 2"):
        FunnelController(ref, fun, sign=2)
    with pytest.raises(TypeError, match="funnel must be a Funnel"):
        FunnelController(ref, 0.5)
    with pytest.raises(FunnelError, match="dt must be finite and > 0"):
        FunnelController(ref, fun).sample_block(0.0)
    with pytest.raises(FunnelError, match="dt must be finite and > 0"):
        FunnelController(ref, fun).reset(0.0, -1e-3)


def test_casadi_vm_backend_matches_compiled(monkeypatch, paper_ctrl):
    monkeypatch.setenv("SERVOFUNNEL_BACKEND", "casadi")
    vm = FunnelController(paper_reference(), paper_funnel("P_fb6"), on_boundary="saturate")
    vm.reset(0.0, 1e-3)
    assert not vm._kernel.compiled
    for t, y in [(0.0, 0.2), (3.3, 6.0), (7.7, 12.0), (12.0, 10.0)]:
        np.testing.assert_allclose(vm.step(t, [y]), paper_ctrl.step(t, [y]), rtol=1e-14)
        assert vm.last["outside"][0] == paper_ctrl.last["outside"][0]
