"""Tests of servofunnel.core.reference: exact coefficients, derivatives, symbolic forms."""

from __future__ import annotations

from fractions import Fraction
from math import comb, factorial

import casadi as ca
import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.reference import (
    ANY_ORDER,
    MAX_SMOOTHNESS,
    CallableReference,
    ConstantReference,
    PolynomialTransition,
    ReferenceValueError,
    SumReference,
    paper_reference,
    transition_coefficients,
)

PAPER_SIGMA = [6435, -40040, 108108, -163800, 150150, -83160, 25740, -3432]  # r^8 .. r^15


def sympy_sigma(s: int, r: sp.Symbol) -> sp.Expr:
    """sigma as the normalised integral of r^s (1 - r)^s (independent construction)."""
    x = sp.Symbol("x")
    density = x**s * (1 - x) ** s
    return sp.expand(sp.integrate(density, (x, 0, r)) / sp.integrate(density, (x, 0, 1)))


def exact_poly(coeffs: list[int], r: Fraction) -> Fraction:
    acc = Fraction(0)
    for c in reversed(coeffs):
        acc = acc * r + c
    return acc


def symbolic_function(ref, order: int) -> ca.Function:
    t = ca.SX.sym("t")
    return ca.Function("f", [t], [ref.symbolic(t, order)])


# -- coefficients ------------------------------------------------------------------------


def test_paper_coefficients_exact():
    a = transition_coefficients(7)
    assert all(isinstance(c, int) for c in a)
    assert a == [0] * 8 + PAPER_SIGMA
    assert paper_reference().coefficients == a


@pytest.mark.parametrize("s", range(MAX_SMOOTHNESS + 1))
def test_coefficients_match_sympy_integral(s):
    r = sp.Symbol("r")
    poly = sp.Poly(sympy_sigma(s, r), r)
    expected = [int(poly.coeff_monomial(r**j)) for j in range(2 * s + 2)]
    assert all(sp.Integer(c) == poly.coeff_monomial(r**j) for j, c in enumerate(expected))
    assert transition_coefficients(s) == expected


@pytest.mark.parametrize("s", range(MAX_SMOOTHNESS + 1))
def test_end_conditions_exact_in_integers(s):
    a = transition_coefficients(s)
    # sigma(0) = 0, sigma(1) = 1 and d^k sigma vanishes at 0 and 1 for k = 1..s
    assert a[0] == 0 and sum(a) == 1
    for k in range(1, s + 1):
        dk = [c * factorial(j) // factorial(j - k) for j, c in enumerate(a) if j >= k]
        assert dk[0] == 0  # at r = 0
        assert sum(dk) == 0  # at r = 1
    # derivative s + 1 does not vanish: the smoothness is exactly s
    ds1 = [c * factorial(j) // factorial(j - s - 1) for j, c in enumerate(a) if j > s]
    assert ds1[0] != 0 and sum(ds1) != 0


def test_paper_reference_parameters():
    ref = paper_reference()
    assert (ref.t0, ref.tf, ref.smoothness, ref.m) == (0.0, 10.0, 7, 1)
    assert ref.y0[0] == 0.0 and ref.yf[0] == 4 * np.pi
    assert ref.max_order == ANY_ORDER
    np.testing.assert_array_equal(ref(0.0), [0.0])
    np.testing.assert_allclose(ref(10.0), [4 * np.pi], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref(5.0), [2 * np.pi], rtol=1e-15)  # symmetric transition


# -- derivatives against sympy ------------------------------------------------------------


@pytest.mark.parametrize("s", [0, 1, 3, 7, MAX_SMOOTHNESS])
def test_derivatives_match_sympy(s):
    y0, yf, t0, tf = -1.5, 2.25, 0.5, 3.0
    ref = PolynomialTransition(y0, yf, t0, tf, s)
    t = sp.Symbol("t")
    r = sp.Symbol("r")
    expr = sp.Rational(y0) + sympy_sigma(s, r).subs(
        r, (t - sp.Rational(t0)) / sp.Rational(tf - t0)
    ) * (sp.Rational(yf) - sp.Rational(y0))
    times = np.linspace(t0, tf, 41)
    tol = 2e-12 if s <= 7 else 5e-9  # relative to the largest value; see MAX_SMOOTHNESS
    for k in range(2 * s + 3):
        dk = sp.Poly(sp.diff(expr, t, k), t)
        coeffs = [sp.Rational(c) for c in reversed(dk.all_coeffs())]
        exact = np.array(
            [
                float(sum(c * sp.Rational(float(x)) ** j for j, c in enumerate(coeffs)))
                for x in times
            ]
        )
        got = ref(times, k)[:, 0]
        scale = max(1.0, float(np.max(np.abs(exact))))
        np.testing.assert_allclose(got, exact, rtol=0, atol=tol * scale, err_msg=f"s={s} k={k}")


_SCALES = {
    k: float(np.max(np.abs(paper_reference().sigma(np.linspace(0, 1, 2001), k)))) for k in range(17)
}


@settings(max_examples=200, deadline=None)
@given(r=st.floats(0.0, 1.0), k=st.integers(0, 16))
def test_sigma_matches_exact_rational_evaluation(r, k):
    """sigma^(k)(r) against the exact rational value of the integer polynomial at r."""
    a = transition_coefficients(7)
    dk = [c * factorial(j) // factorial(j - k) for j, c in enumerate(a) if j >= k]
    exact = float(exact_poly(dk, Fraction(r))) if dk else 0.0
    got = float(paper_reference().sigma(r, k))
    assert abs(got - exact) <= 2e-12 * max(1.0, _SCALES[k])


@pytest.mark.parametrize("k", range(1, 10))
def test_derivatives_match_finite_differences(k):
    ref = PolynomialTransition([0.0, 1.0], [4 * np.pi, -2.0], 0.0, 10.0, 7)
    t = np.linspace(0.7, 9.3, 23)
    h = 1e-2
    f = lambda x: ref(x, k - 1)  # noqa: E731
    fd = (-f(t + 2 * h) + 8 * f(t + h) - 8 * f(t - h) + f(t - 2 * h)) / (12 * h)
    exact = ref(t, k)
    scale = np.max(np.abs(ref(np.linspace(0, 10, 201), k)))
    np.testing.assert_allclose(fd, exact, rtol=0, atol=1e-7 * scale)


@pytest.mark.parametrize("s", [1, 3, 7])
def test_continuity_at_both_ends(s):
    """Derivatives 0..s are continuous at t0 and tf; near the ends they vanish at the
    exact rate h^(s+1-k) with the constant predicted by the leading coefficient."""
    y0, yf, t0, tf = 0.0, 2.0, 2.0, 6.0
    T, delta = tf - t0, yf - y0
    ref = PolynomialTransition(y0, yf, t0, tf, s)
    a_lead = transition_coefficients(s)[s + 1]
    for k in range(s + 1):
        outer0 = y0 if k == 0 else 0.0
        outerf = yf if k == 0 else 0.0
        assert ref(t0, k)[0] == pytest.approx(outer0, abs=1e-12)
        assert ref(t0 - 1e-3, k)[0] == outer0
        assert ref(tf, k)[0] == pytest.approx(outerf, abs=1e-11)
        assert ref(tf + 1e-3, k)[0] == outerf
        c = delta * a_lead * factorial(s + 1) / factorial(s + 1 - k) / T ** (s + 1)
        for h in (1e-3, 1e-4):
            lhs = (ref(t0 + h, k)[0] - outer0) / h ** (s + 1 - k)
            assert lhs == pytest.approx(c, rel=20 * h)
            # y(tf - h) - yf = -delta sigma(h / T) by symmetry, so the k-th derivative at
            # tf - h is -(-1)^k delta T^-k sigma^(k)(h / T)
            # (for k = 0 the difference y(tf - h) - yf is below the rounding of yf)
            if k >= 1:
                rhs = (ref(tf - h, k)[0] - outerf) / h ** (s + 1 - k)
                assert rhs == pytest.approx(-((-1) ** k) * c, rel=20 * h)
    # order s + 1 jumps at t0: the inner value is the known non-zero constant, outside 0
    jump = delta * a_lead * factorial(s + 1) / T ** (s + 1)
    assert ref(t0, s + 1)[0] == pytest.approx(jump, rel=1e-12)
    assert ref(t0 - 1e-9, s + 1)[0] == 0.0


@pytest.mark.parametrize("s", [0, 2, 7, 12])
def test_sigma_ends_monotone_symmetric(s):
    ref = PolynomialTransition(0.0, 1.0, 0.0, 1.0, s)
    assert float(ref.sigma(0.0)) == 0.0
    assert float(ref.sigma(1.0)) == 1.0
    r = np.linspace(0.0, 1.0, 10001)
    sig = ref.sigma(r)
    assert np.all(np.diff(sig) >= -1e-15)
    assert np.all(ref.sigma(r, 1) >= -1e-12)
    np.testing.assert_allclose(sig + ref.sigma(1.0 - r), 1.0, atol=1e-12)
    assert np.all((sig >= 0.0) & (sig <= 1.0))


# -- symbolic form -----------------------------------------------------------------------


@pytest.mark.parametrize("order", [0, 1, 2, 5, 8, 15, 16, 40])
def test_symbolic_equals_numpy(order):
    ref = PolynomialTransition([0.0, 2.0], [4 * np.pi, -1.0], 1.0, 9.0, 7)
    f = symbolic_function(ref, order)
    t = np.concatenate([np.linspace(-1.0, 11.0, 301), [1.0, 9.0, 5.0]])
    sym = np.array(f(t[None, :])).T  # evaluated column-wise: (N, m)
    np.testing.assert_allclose(sym, ref(t, order), rtol=1e-13, atol=1e-13)


def test_symbolic_shape_and_constant_reference():
    t = ca.SX.sym("t")
    assert paper_reference().symbolic(t).shape == (1, 1)
    c = ConstantReference([1.0, -2.0, 3.0])
    assert c.symbolic(t).shape == (3, 1)
    f = ca.Function("f", [t], [c.symbolic(t), c.symbolic(t, 3)])
    v, d = f(4.0)
    np.testing.assert_array_equal(np.array(v).ravel(), [1.0, -2.0, 3.0])
    np.testing.assert_array_equal(np.array(d).ravel(), 0.0)


# -- shapes, vector values, other references ----------------------------------------------


def test_shapes_scalar_and_array():
    ref = PolynomialTransition([0.0, 1.0, 2.0], 5.0)
    assert ref.m == 3
    assert ref(3.0).shape == (3,)
    assert ref(np.float64(3.0)).shape == (3,)
    assert ref(np.linspace(0, 10, 7)).shape == (7, 3)
    assert ref([1.0, 2.0], 2).shape == (2, 3)
    # each component is the scalar transition between its own ends
    t = np.linspace(-1, 11, 50)
    for i, y0 in enumerate([0.0, 1.0, 2.0]):
        scalar = PolynomialTransition(y0, 5.0)
        np.testing.assert_allclose(ref(t, 1)[:, i], scalar(t, 1)[:, 0], rtol=1e-15)
    with pytest.raises(ReferenceValueError, match="1-D"):
        ref(np.zeros((2, 2)))


def test_vectorised_evaluation_handles_large_grids():
    ref = paper_reference()
    t = np.linspace(0.0, 15.0, 30001)
    y = ref(t)
    assert y.shape == (30001, 1)
    assert np.all(np.diff(y[:, 0]) >= -1e-12)
    np.testing.assert_array_equal(y[t > 10.0, 0], 4 * np.pi)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t0": 1.0, "tf": 1.0}, r"tf must be > t0 = 1, got 1"),
        ({"t0": 2.0, "tf": 1.0}, r"tf must be > t0"),
        ({"tf": float("inf")}, r"tf must be finite"),
        ({"y0": float("nan")}, r"y0 must be finite"),
        ({"y0": [1.0, 2.0], "yf": [1.0, 2.0, 3.0]}, r"y0 has 2 entries but yf has 3"),
        ({"y0": np.zeros((2, 2))}, r"y0 must be a scalar or a non-empty 1-D array"),
        ({"smoothness": -1}, r"smoothness must be in \[0, 12\]"),
        ({"smoothness": 13}, r"smoothness must be in \[0, 12\]"),
        ({"smoothness": 2.5}, r"smoothness must be an integer"),
    ],
)
def test_polynomial_validation(kwargs, match):
    with pytest.raises(ReferenceValueError, match=match):
        PolynomialTransition(**kwargs)


def test_order_validation():
    ref = paper_reference()
    with pytest.raises(ReferenceValueError, match="order must be >= 0"):
        ref(1.0, -1)
    with pytest.raises(ReferenceValueError, match="order must be an integer"):
        ref(1.0, 1.5)
    cref = CallableReference(np.sin, 1, [np.cos])
    with pytest.raises(ReferenceValueError, match=r"order 2 requested.*max_order=1"):
        cref(1.0, 2)
    with pytest.raises(ReferenceValueError, match="max_order=1"):
        cref.symbolic(ca.SX.sym("t"), 2)


def test_callable_reference():
    cref = CallableReference(
        lambda t: [np.sin(t), t**2], 2, [lambda t: [np.cos(t), 2 * t], lambda t: [-np.sin(t), 2.0]]
    )
    assert (cref.m, cref.max_order) == (2, 2)
    t = np.linspace(0, 3, 5)
    np.testing.assert_allclose(cref(t), np.column_stack([np.sin(t), t**2]))
    np.testing.assert_allclose(cref(t, 2), np.column_stack([-np.sin(t), np.full(5, 2.0)]))
    assert cref.symbolic(ca.SX.sym("t")) is None
    vec = CallableReference(np.sin, 1, vectorized=True)
    np.testing.assert_allclose(vec(t), np.sin(t)[:, None])
    np.testing.assert_allclose(vec(0.5), [np.sin(0.5)])


def test_callable_reference_errors():
    with pytest.raises(ReferenceValueError, match="fn must be callable"):
        CallableReference(3.0, 1)
    with pytest.raises(ReferenceValueError, match="m must be an integer >= 1"):
        CallableReference(np.sin, 0)
    with pytest.raises(ReferenceValueError, match=r"derivatives\[0\] must be callable"):
        CallableReference(np.sin, 1, [1.0])
    bad_shape = CallableReference(lambda t: [t, t], 1)
    with pytest.raises(ReferenceValueError, match=r"must return 1 value\(s\) per time"):
        bad_shape(0.0)
    bad_value = CallableReference(lambda t: np.log(t), 1)
    with (
        pytest.raises(ReferenceValueError, match=r"non-finite value .* at t=0"),
        np.errstate(divide="ignore"),
    ):
        bad_value(np.array([1.0, 0.0]))
    bad_vec = CallableReference(lambda t: np.zeros((3, 2)), 1, vectorized=True)
    with pytest.raises(ReferenceValueError, match=r"must return shape \(2, 1\)"):
        bad_vec(np.array([0.0, 1.0]))


def test_sum_reference():
    a = paper_reference()
    b = ConstantReference(0.5)
    total = SumReference(a, b)
    t = np.linspace(-1, 12, 40)
    np.testing.assert_allclose(total(t, 1), a(t, 1))
    np.testing.assert_allclose(total(t), a(t) + 0.5)
    f = symbolic_function(total, 0)
    np.testing.assert_allclose(np.array(f(t[None, :])).T, total(t), rtol=1e-14)
    assert SumReference(a, CallableReference(np.sin, 1)).symbolic(ca.SX.sym("t")) is None
    assert SumReference(a, CallableReference(np.sin, 1, [np.cos])).max_order == 1
    with pytest.raises(ReferenceValueError, match="same m"):
        SumReference(a, ConstantReference([1.0, 2.0]))
    with pytest.raises(ReferenceValueError, match="at least one"):
        SumReference()


def test_constant_reference():
    c = ConstantReference(2.0)
    np.testing.assert_array_equal(c(np.arange(3.0)), [[2.0], [2.0], [2.0]])
    np.testing.assert_array_equal(c(1.0, 7), [0.0])
    with pytest.raises(ReferenceValueError, match=r"ConstantReference\.value must be finite"):
        ConstantReference([1.0, np.inf])


def test_comb_formula_is_the_documented_one():
    s = 7
    for k in range(s + 1):
        assert transition_coefficients(s)[s + 1 + k] == (-1) ** k * comb(s + k, k) * comb(
            2 * s + 1, s - k
        )


# -- excitation references: multisine, sine, chirp, spline ----------------------------------

from servofunnel.core.reference import (  # noqa: E402
    ChirpReference,
    MultisineReference,
    SineReference,
    SplineReference,
    schroeder_phases,
)


def _sympy_check(ref, expr, tsym, times, orders=range(6), rtol=1e-9):
    """numpy and symbolic faces against sympy's derivative of an independent expression."""
    for order in orders:
        d = sp.lambdify(tsym, sp.diff(expr, tsym, order), "numpy")
        exact = np.broadcast_to(np.asarray(d(times), dtype=float), times.shape)
        scale = 1.0 + np.max(np.abs(exact))
        np.testing.assert_allclose(ref(times, order)[:, 0], exact, rtol=0, atol=rtol * scale)
        f = symbolic_function(ref, order)
        sym = np.array(f(ca.DM(times).T)).reshape(-1)
        np.testing.assert_allclose(sym, exact, rtol=0, atol=rtol * scale)


def test_multisine_derivatives_match_sympy():
    t = sp.Symbol("t")
    amps, freqs, phases = [0.3, -0.2, 0.7], [0.4, 1.7, 5.0], [0.1, 2.0, -1.0]
    expr = 0.5 + sum(a * sp.sin(2 * sp.pi * f * t + p) for a, f, p in zip(amps, freqs, phases))
    ref = MultisineReference(amps, freqs, phases, offset=0.5)
    _sympy_check(ref, expr, t, np.linspace(-1.0, 7.0, 301))


def test_sine_is_one_line():
    t = sp.Symbol("t")
    ref = SineReference(2.0, 1.5, phase=0.3, offset=-1.0)
    _sympy_check(ref, -1.0 + 2.0 * sp.sin(3 * sp.pi * t + 0.3), t, np.linspace(0, 3, 101))


def test_chirp_derivatives_match_sympy_inside_and_zero_outside():
    t = sp.Symbol("t")
    a, f0, f1, T, t0 = 0.8, 0.2, 12.0, 5.0, 1.0
    tau = t - t0
    expr = a * sp.sin(2 * sp.pi * (f0 * tau + (f1 - f0) * tau**2 / (2 * T)))
    ref = ChirpReference(a, f0, f1, T, t0=t0)
    _sympy_check(ref, expr, t, np.linspace(t0, t0 + T, 401), orders=range(7))
    outside = np.array([-1.0, 0.5, 6.01, 9.0])
    for order in range(4):
        assert np.all(ref(outside, order) == 0.0)
        f = symbolic_function(ref, order)
        assert np.all(np.array(f(ca.DM(outside).T)) == 0.0)
    np.testing.assert_allclose(ref.frequency([t0, t0 + T / 2, t0 + T]), [f0, (f0 + f1) / 2, f1])


def test_schroeder_phases_lower_crest_factor_than_zero_phases():
    k = 16
    np.testing.assert_allclose(schroeder_phases(3), [0.0, -2 * np.pi / 3, -2 * np.pi])
    t = np.linspace(0, 10, 20001)
    f = np.arange(1, k + 1) * 0.1
    flat = MultisineReference(np.ones(k), f, np.zeros(k))(t)[:, 0]
    sch = MultisineReference(np.ones(k), f)(t)[:, 0]
    crest = lambda y: np.max(np.abs(y)) / np.sqrt(np.mean(y**2))  # noqa: E731
    assert crest(sch) < 0.5 * crest(flat)


def test_multisine_schroeder_periodic_lines():
    ref = MultisineReference.schroeder(0.13, 20.0, 15, 0.1, period=20.0)
    lines = ref.frequencies_hz * 20.0
    np.testing.assert_allclose(lines, np.round(lines), atol=1e-12)
    t = np.linspace(0, 3, 50)
    np.testing.assert_allclose(ref(t), ref(t + 20.0), atol=1e-12)


def test_spline_interpolates_and_matches_scipy_derivatives():
    from scipy.interpolate import make_interp_spline

    times = np.array([0.0, 0.7, 1.5, 2.0, 3.2, 4.0])
    values = np.array([0.0, 1.0, -0.5, 0.3, 2.0, 1.0])
    for s in (1, 2, 3):
        ref = SplineReference(times, values, smoothness=s)
        np.testing.assert_allclose(ref(times)[:, 0], values, atol=1e-12)
        bc = [(j, 0.0) for j in range(1, s + 1)]
        spl = make_interp_spline(times, values, k=2 * s + 1, bc_type=(bc, bc))
        grid = np.linspace(0.0, 4.0, 333)
        for order in range(2 * s + 3):
            exact = spl(grid, nu=order) if order <= 2 * s + 1 else np.zeros_like(grid)
            np.testing.assert_allclose(
                ref(grid, order)[:, 0], exact, atol=1e-9 * (1 + abs(exact).max())
            )
            f = symbolic_function(ref, order)
            sym = np.array(f(ca.DM(grid).T)).reshape(-1)
            np.testing.assert_allclose(
                sym, ref(grid, order)[:, 0], atol=1e-9 * (1 + abs(exact).max())
            )


@pytest.mark.parametrize("s", [1, 2, 3])
def test_spline_is_C_s_at_the_ends(s):
    ref = SplineReference([0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 0.0, -1.0], smoothness=s)
    eps = 1e-9
    for order in range(s + 1):
        for tb in (0.0, 3.0):
            left, right = ref([tb - eps, tb + eps], order)[:, 0]
            assert abs(left - right) < 1e-5, (order, tb, left, right)
    # constant outside, all derivatives zero
    assert ref(-5.0)[0] == 1.0 and ref(10.0)[0] == -1.0
    assert ref(-5.0, 1)[0] == 0.0 and ref(10.0, 2)[0] == 0.0


def test_vector_multisine_and_spline():
    ref = MultisineReference([[1.0, 2.0], [0.5, 0.0]], [1.0, 3.0], offset=[0.0, 1.0])
    assert ref.m == 2
    y = ref(np.array([0.0, 0.1]))
    assert y.shape == (2, 2)
    f = symbolic_function(ref, 1)
    np.testing.assert_allclose(np.array(f(0.1)).reshape(-1), ref(0.1, 1), atol=1e-12)
    spl = SplineReference([0, 1, 2], [[0, 1], [1, 0], [0, 1]])
    assert spl.m == 2 and spl(1.0).tolist() == pytest.approx([1.0, 0.0])


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: MultisineReference([1.0], [0.0]), "frequencies_hz must be > 0"),
        (lambda: MultisineReference([1.0, 2.0], [1.0]), "amplitudes must have 1 entries"),
        (lambda: MultisineReference.schroeder(2.0, 1.0, 3, 1.0), "f_min <= f_max"),
        (lambda: ChirpReference(1.0, 0.0, 0.0, 1.0), "not both 0"),
        (lambda: ChirpReference(1.0, 1.0, 2.0, -1.0), "duration must be > 0"),
        (lambda: SplineReference([0.0, 0.0, 1.0], [1, 2, 3]), "strictly increasing"),
        (lambda: SplineReference([0.0, 1.0], [1, 2], smoothness=4), "smoothness must be 1, 2 or 3"),
        (lambda: SplineReference([0.0, 1.0], [1, 2, 3]), "values must have shape"),
    ],
)
def test_excitation_bad_arguments(make, match):
    with pytest.raises(ReferenceValueError, match=match):
        make()


def test_funnel_controller_keeps_fast_path_with_new_references():
    from servofunnel.core.feedback import ExponentialFunnel, HigherOrderFunnelController

    for ref in (
        SineReference(1.0, 2.0),
        MultisineReference.schroeder(0.5, 5.0, 4, 0.2),
        ChirpReference(1.0, 0.1, 5.0, 10.0),
        SplineReference([0, 1, 2, 3], [0, 1, 0, 1]),
    ):
        ctrl = HigherOrderFunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), relative_degree=2)
        assert ctrl.sample_block(1e-3) is not None, ref
