"""sympy -> CasADi translator."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from sympy.physics import mechanics as me

from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.core.sympy_input import (
    SympyTranslationError,
    casadi_symbols,
    symbol_name,
    sympy_to_casadi,
)

x, y, z = sp.symbols("x y z")


def _eval(expr, point: dict[sp.Symbol, float]) -> float:
    syms = list(point)
    sx, table = casadi_symbols(syms)
    out = sympy_to_casadi(expr, table)
    fn = ca.Function("f", [ca.vertcat(*sx)], [out])
    return float(fn(list(point.values())))


def _ref(expr, point: dict[sp.Symbol, float]) -> float:
    return float(sp.N(expr.subs(point), 30))


@pytest.mark.parametrize(
    "expr",
    [
        x + 2 * y - z / 3,
        x * y * z,
        x**3 - y**-2 + z ** sp.Rational(3, 2),
        sp.sqrt(z) + 1 / sp.sqrt(z),
        z**x,
        sp.sin(x) * sp.cos(y) + sp.tan(x / 3),
        sp.exp(x) - sp.log(z) + sp.log(z, 10),
        sp.asin(x / 2) + sp.acos(y / 3) + sp.atan(z),
        sp.sinh(x) + sp.cosh(y) + sp.tanh(z),
        sp.asinh(x) + sp.acosh(z + 1) + sp.atanh(x / 2),
        sp.Abs(y) + sp.sign(y) + sp.sign(x),
        sp.atan2(y, x) + sp.atan2(-y, -x),
        sp.floor(3 * x) + sp.ceiling(y),
        sp.Min(x, y, z) + sp.Max(x, y, z),
        sp.pi * x + sp.E * y + sp.Float("0.125") + sp.Rational(2, 7),
        sp.Heaviside(x) + sp.Heaviside(y) + sp.Heaviside(x - x, 0.25),
    ],
)
def test_functions_match_sympy(expr):
    for point in ({x: 0.7, y: -1.3, z: 2.2}, {x: -0.4, y: 0.9, z: 0.3}):
        assert _eval(expr, point) == pytest.approx(_ref(expr, point), rel=1e-13, abs=1e-13)


def test_piecewise_and_logic():
    pw = sp.Piecewise(
        (x**2, sp.And(x > 0, y <= 1)),
        (-x, sp.Or(sp.Eq(y, 2), sp.Not(x < -1))),
        (3 * y, True),
    )
    cases = {
        (0.5, 0.5): 0.25,  # first branch
        (0.5, 2.0): -0.5,  # x > 0 but y > 1; y == 2 -> second
        (-0.5, 5.0): 0.5,  # not (x < -1) -> second
        (-2.0, 5.0): 15.0,  # otherwise
    }
    for (xv, yv), want in cases.items():
        assert _eval(pw, {x: xv, y: yv}) == pytest.approx(want, rel=1e-15)
    # no branch true -> NaN
    assert np.isnan(_eval(sp.Piecewise((x, x > 0)), {x: -1.0}))
    # relational Ne and >= inside Piecewise
    pw2 = sp.Piecewise((1, sp.Ne(x, 0) & (y >= 0)), (0, True))
    assert _eval(pw2, {x: 1.0, y: 0.0}) == 1.0
    assert _eval(pw2, {x: 0.0, y: 0.0}) == 0.0


def test_matrix_and_list_shapes():
    _, table = casadi_symbols([x, y])
    M = sympy_to_casadi(sp.Matrix([[x, y, 1], [2, x * y, 0]]), table)
    assert M.shape == (2, 3)
    assert sympy_to_casadi([x, y, 3], table).shape == (3, 1)
    assert sympy_to_casadi([[x, y]], table).shape == (1, 2)
    assert sympy_to_casadi(x, table).shape == (1, 1)
    with pytest.raises(SympyTranslationError, match="rows of different lengths"):
        sympy_to_casadi([[x, y], [x]], table)


def test_shared_subexpressions_translated_once():
    e = sp.sin(x * y)
    expr = sp.Matrix([e + 1, e**2, e * x])
    _, table = casadi_symbols([x, y])
    out = sympy_to_casadi(expr, table)
    # one sin node in the whole expression graph
    fn = ca.Function("f", [ca.vertcat(*table.values())], [out])
    ops = [fn.instruction_id(k) for k in range(fn.n_instructions())]
    assert ops.count(ca.OP_SIN) == 1


def test_names_and_dynamicsymbols():
    q1 = me.dynamicsymbols("q1")
    t = me.dynamicsymbols._t
    assert symbol_name(x) == "x"
    assert symbol_name(q1) == "q1"
    assert symbol_name(q1.diff(t)) == "q1_dot"
    assert symbol_name(q1.diff(t, 2)) == "q1_ddot"
    assert symbol_name(sp.Symbol("a.b")) == "a_b"
    sx, table = casadi_symbols([q1, q1.diff(t), sp.Symbol("q1"), sp.Symbol("q1_1")])
    assert [s.name() for s in sx] == ["q1", "q1_dot", "q1_1", "q1_1_1"]
    fn = ca.Function("f", sx[:2], [sympy_to_casadi(sp.sin(q1) * q1.diff(t), table)])
    assert float(fn(0.5, 2.0)) == pytest.approx(np.sin(0.5) * 2.0, rel=1e-15)


def test_errors_name_the_construct():
    _, table = casadi_symbols([x])
    with pytest.raises(SympyTranslationError, match="M: unknown symbol 'y'"):
        sympy_to_casadi(x + y, table, label="M")
    assert issubclass(SympyTranslationError, ModelError)
    assert issubclass(SympyTranslationError, ValueError)
    g = sp.Function("g")
    with pytest.raises(SympyTranslationError, match="unknown function g"):
        sympy_to_casadi(g(x), table)
    with pytest.raises(SympyTranslationError, match="unsupported sympy construct gamma"):
        sympy_to_casadi(sp.gamma(x), table)
    with pytest.raises(SympyTranslationError, match=r"complex number|imaginary unit"):
        sympy_to_casadi(x + sp.I, table)
    q1 = me.dynamicsymbols("q1")
    _, tq = casadi_symbols([q1])
    with pytest.raises(SympyTranslationError, match="unknown derivative"):
        sympy_to_casadi(q1.diff(me.dynamicsymbols._t), tq)
    with pytest.raises(SympyTranslationError, match="not a sympy Symbol"):
        casadi_symbols([x + 1])
    with pytest.raises(SympyTranslationError, match="occurs twice"):
        casadi_symbols([x, x])


# ------------------------------------------------ complex parts, real arithmetic
def test_complex_parts_sympy_inserts_are_read_for_real_arguments():
    """SymPy rewrites Abs(exp(sin(x))) with re/im for symbols without assumptions."""
    e = sp.Abs(sp.exp(sp.sin(x)))
    assert e.has(sp.re) and e.has(sp.im)  # what made the translator fail (issue 22)
    for xv in (-1.7, 0.3, 2.0):
        assert _eval(e, {x: xv}) == pytest.approx(np.exp(np.sin(xv)), rel=1e-15)
    f = sp.re(x * y) + 3 * sp.im(x) + sp.conjugate(y) + sp.arg(x)
    assert _eval(f, {x: -0.5, y: 2.0}) == pytest.approx(-1.0 + 2.0 + np.pi, rel=1e-15)
    assert _eval(sp.arg(x), {x: 0.5, y: 0.0}) == 0.0


def test_derivatives_sympy_leaves_unevaluated():
    """d/dx Abs(x) = (re(x) Derivative(re(x), x) + im(x) Derivative(im(x), x)) sign(x) / x."""
    d = sp.diff(sp.Abs(x), x)
    assert d.has(sp.Derivative)
    for xv in (-0.7, 1.3):
        assert _eval(d, {x: xv}) == pytest.approx(np.sign(xv), rel=1e-15)
    d2 = sp.diff(sp.Abs(x * y + sp.sin(x)), x)
    for xv, yv in ((0.4, 2.0), (-0.4, 2.0), (1.1, -3.0)):
        g = xv * yv + np.sin(xv)
        assert _eval(d2, {x: xv, y: yv}) == pytest.approx(np.sign(g) * (yv + np.cos(xv)))


def test_distributions_and_piecewise_sympy_produces():
    _, table = casadi_symbols([x, y])
    with pytest.raises(SympyTranslationError, match=r"DiracDelta.*distribution"):
        sympy_to_casadi(sp.diff(sp.Heaviside(x), x), table, label="f")
    with pytest.raises(SympyTranslationError, match="distribution"):
        sympy_to_casadi(sp.diff(sp.sign(x), x), table, label="f")
    # Min/Max derivatives are Heaviside expressions; Abs rewritten as Piecewise
    dmin = sp.diff(sp.Min(x, y**2), x)
    for xv, yv in ((0.5, 2.0), (3.0, 1.0)):
        assert _eval(dmin, {x: xv, y: yv}) == (1.0 if xv < yv**2 else 0.0)
    pw = sp.Abs(x).rewrite(sp.Piecewise)
    assert _eval(pw, {x: -2.5, y: 0.0}) == 2.5
    ite = sp.Piecewise((x, sp.ITE(x > 0, y > 0, y < -1)), (-1, True))
    assert _eval(ite, {x: 1.0, y: 1.0}) == 1.0 and _eval(ite, {x: -1.0, y: 1.0}) == -1.0
    assert _eval(ite, {x: -1.0, y: -2.0}) == -1.0
    xor = sp.Piecewise((1, sp.Xor(x > 0, y > 0)), (0, True))
    assert [_eval(xor, {x: a, y: b}) for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1))] == [
        0,
        1,
        1,
        0,
    ]


def test_from_sympy_with_abs_friction_and_kane_abs():
    """A model whose expressions hold Abs of a velocity builds and evaluates."""
    th, om, tau = sp.symbols("th om tau")
    model = MultibodyModel.from_sympy(
        [th], [om], [tau], [[1.0]], [-sp.Abs(sp.exp(sp.sin(om))) * om], [[1.0]], [om]
    )
    a = model.functions["acc"]([0.1], [0.7], [0.0], [])
    assert float(a) == pytest.approx(-np.exp(np.sin(0.7)) * 0.7, rel=1e-14)


# --------------------------------------------------------- property test
_leaves = st.sampled_from([x, y, z, sp.Integer(2), sp.Rational(1, 3), sp.Float(0.75)])
_unary = [sp.sin, sp.cos, sp.tanh, sp.atan, sp.Abs, lambda e: sp.exp(sp.sin(e)),
          lambda e: 1 / (1 + e**2), lambda e: sp.sqrt(1 + e**2)]
_binary = [sp.Add, sp.Mul, lambda a, b: a - b, lambda a, b: a / (2 + sp.cos(b)),
           lambda a, b: sp.atan2(a, 2 + sp.cos(b)), lambda a, b: a**2 * b**3]


def _extend(children):
    return st.one_of(
        st.tuples(st.sampled_from(_unary), children).map(lambda t: t[0](t[1])),
        st.tuples(st.sampled_from(_binary), children, children).map(lambda t: t[0](t[1], t[2])),
    )


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    expr=st.recursive(_leaves, _extend, max_leaves=10),
    pt=st.tuples(*[st.floats(-2, 2, allow_nan=False) for _ in range(3)]),
)
def test_random_expressions_match_sympy(expr, pt):
    point = dict(zip((x, y, z), pt))
    ref = _ref(sp.sympify(expr), point)
    assume(np.isfinite(ref))
    got = _eval(sp.sympify(expr), point)
    assert got == pytest.approx(ref, rel=1e-10, abs=1e-10)
