"""Translate sympy expressions into CasADi ``SX``.

Models written with :mod:`sympy` (plain symbols, or
:mod:`sympy.physics.mechanics` with ``dynamicsymbols``) enter servofunnel through
:meth:`servofunnel.MultibodyModel.from_sympy` and
:meth:`servofunnel.MultibodyModel.from_kane`, which use the translator here. It walks the
sympy expression tree once (shared subexpressions are translated once) and builds the
same expression from CasADi operations.

Supported: numbers (integers, rationals, floats, ``pi``, ``E``), ``+``, ``*``, ``**``
(integer, half-integer and general exponents), ``sin cos tan asin acos atan sinh cosh
tanh asinh acosh atanh exp log sqrt Abs sign floor ceiling``, ``atan2``, ``Min``,
``Max``, ``Heaviside`` and ``Piecewise`` with relational conditions combined by
``And``/``Or``/``Not``/``Xor``/``ITE``.

Real arithmetic: every model symbol is real, so the complex-part functions SymPy inserts
for symbols without assumptions (``Abs(exp(sin(x)))`` becomes ``exp(sin(re(x)) *
cosh(im(x)))``; ``d/dx Abs(x)`` contains ``Derivative(re(x), x)``) are read for real
arguments: ``re(a) = a``, ``im(a) = 0``, ``conjugate(a) = a``, ``arg(a) = atan2(0, a)``,
``Derivative(re(g), x) = dg/dx``, ``Derivative(im(g), x) = 0``. ``DiracDelta`` and the
derivatives of ``sign``/``Heaviside`` (distributions, not functions) are refused.
Everything else raises :class:`SympyTranslationError` naming the construct.

The model front ends :func:`from_sympy` and :func:`from_kane` live here too (called by
:meth:`MultibodyModel.from_sympy <servofunnel.core.model.MultibodyModel.from_sympy>` and
:meth:`~servofunnel.core.model.MultibodyModel.from_kane`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import casadi as ca
import sympy as sp
from sympy.core.function import AppliedUndef

from servofunnel.errors import ModelError

__all__ = [
    "SympyTranslationError",
    "casadi_symbols",
    "from_kane",
    "from_sympy",
    "symbol_name",
    "sympy_to_casadi",
]


class SympyTranslationError(ModelError):
    """A sympy expression contains a symbol or function the translator cannot map."""


_UNARY = {
    sp.sin: ca.sin,
    sp.cos: ca.cos,
    sp.tan: ca.tan,
    sp.asin: ca.asin,
    sp.acos: ca.acos,
    sp.atan: ca.atan,
    sp.sinh: ca.sinh,
    sp.cosh: ca.cosh,
    sp.tanh: ca.tanh,
    sp.asinh: ca.asinh,
    sp.acosh: ca.acosh,
    sp.atanh: ca.atanh,
    sp.exp: ca.exp,
    sp.log: ca.log,
    sp.Abs: ca.fabs,
    sp.sign: ca.sign,
    sp.floor: ca.floor,
    sp.ceiling: ca.ceil,
}

_RELATIONAL = {
    sp.StrictLessThan: lambda a, b: a < b,
    sp.LessThan: lambda a, b: a <= b,
    sp.StrictGreaterThan: lambda a, b: a > b,
    sp.GreaterThan: lambda a, b: a >= b,
    sp.Equality: lambda a, b: a == b,
    sp.Unequality: lambda a, b: a != b,
}


def symbol_name(s: Any) -> str:
    """A readable identifier for a sympy symbol, dynamicsymbol or its time derivative.

    ``x`` -> ``"x"``, ``q1(t)`` -> ``"q1"``, ``q1(t).diff(t)`` -> ``"q1_dot"``; characters
    that are not letters, digits or ``_`` become ``_``.

    Parameters
    ----------
    s : sympy.Symbol, AppliedUndef or Derivative
        The symbol.

    Returns
    -------
    str
    """
    if isinstance(s, sp.Symbol):
        name = s.name
    elif isinstance(s, AppliedUndef):
        name = s.func.__name__
    elif isinstance(s, sp.Derivative) and isinstance(s.expr, (sp.Symbol, AppliedUndef)):
        order = sum(c for _, c in s.variable_count)
        name = symbol_name(s.expr) + "_" + "d" * (order - 1) + "dot"
    else:
        name = str(s)
    return re.sub(r"\W", "_", name)


def casadi_symbols(symbols: Sequence[Any]) -> tuple[list[ca.SX], dict[Any, ca.SX]]:
    """Create one scalar CasADi symbol per sympy symbol.

    Names follow :func:`symbol_name`; a name already taken gets a numeric suffix, so the
    CasADi names are unique.

    Parameters
    ----------
    symbols : sequence of sympy symbols
        ``Symbol``, dynamicsymbols ``q(t)`` or their derivatives ``q(t).diff(t)``.

    Returns
    -------
    list of casadi.SX
        The new symbols, in order.
    dict
        The translation table ``{sympy symbol: casadi.SX}`` for :func:`sympy_to_casadi`.

    Raises
    ------
    SympyTranslationError
        If an entry is not a symbol, or a symbol occurs twice.
    """
    out: list[ca.SX] = []
    table: dict[Any, ca.SX] = {}
    taken: set[str] = set()
    for i, s in enumerate(symbols):
        s = sp.sympify(s)
        ok = isinstance(s, (sp.Symbol, AppliedUndef)) or (
            isinstance(s, sp.Derivative) and isinstance(s.expr, (sp.Symbol, AppliedUndef))
        )
        if not ok:
            raise SympyTranslationError(
                f"entry {i} ({s}) is not a sympy Symbol, dynamicsymbol or its derivative"
            )
        if s in table:
            raise SympyTranslationError(f"symbol {s} occurs twice")
        base = symbol_name(s)
        name, k = base, 1
        while name in taken:
            name, k = f"{base}_{k}", k + 1
        taken.add(name)
        sx = ca.SX.sym(name)
        out.append(sx)
        table[s] = sx
    return out, table


class _Translator:
    def __init__(self, table: Mapping[Any, ca.SX], label: str):
        self.table = table
        self.label = label
        self.memo: dict[Any, Any] = {}

    def err(self, msg: str) -> SympyTranslationError:
        return SympyTranslationError(f"{self.label}: {msg}")

    def __call__(self, e: Any) -> Any:
        hit = self.memo.get(e)
        if hit is not None:
            return hit
        if e in self.table:
            r = self.table[e]
        else:
            r = self._translate(e)
        self.memo[e] = r
        return r

    def _derivative(self, e: sp.Derivative) -> Any:
        inner = e.expr
        if isinstance(inner, sp.re):
            return self(sp.Derivative(inner.args[0], *e.variable_count).doit())
        if isinstance(inner, sp.im):
            self(inner.args[0])
            return 0.0
        if isinstance(inner, (sp.sign, sp.Heaviside)):
            raise self.err(
                f"{e} is a distribution (the derivative of a discontinuous function), not a "
                "function: it is not supported"
            )
        if isinstance(inner, (sp.Symbol, AppliedUndef)):
            raise self.err(
                f"unknown derivative {e}: declare the velocity it stands for, or use q' = v"
            )
        done = e.doit()
        if done == e or isinstance(done, sp.Derivative):
            raise self.err(f"unevaluated derivative {e} is not supported")
        return self(done)

    def _translate(self, e: Any) -> Any:
        if isinstance(e, sp.Number) or isinstance(e, sp.NumberSymbol):
            if not e.is_real:
                raise self.err(f"complex number {e} is not supported")
            return float(e)
        if e is sp.true:
            return 1.0
        if e is sp.false:
            return 0.0
        if e is sp.I:
            raise self.err("the imaginary unit is not supported")
        if isinstance(e, sp.Symbol):
            raise self.err(
                f"unknown symbol {e.name!r}: it is neither a coordinate, velocity, input nor "
                f"a declared parameter"
            )
        if isinstance(e, sp.Derivative):
            return self._derivative(e)
        if isinstance(e, (sp.re, sp.conjugate)):
            return self(e.args[0])
        if isinstance(e, sp.im):
            self(e.args[0])  # its symbols must still be known
            return 0.0
        if isinstance(e, sp.arg):
            return ca.atan2(0.0, self(e.args[0]))
        if isinstance(e, sp.DiracDelta):
            raise self.err(
                f"{e} is a distribution (a derivative of a discontinuous function), not a "
                "function: it is not supported; differentiate a smooth approximation instead"
            )
        if isinstance(e, AppliedUndef):
            raise self.err(
                f"unknown function {e}: it is neither a coordinate, velocity, input nor a "
                f"declared parameter"
            )
        if isinstance(e, sp.Add):
            acc = 0
            for a in e.args:
                acc = acc + self(a)
            return acc
        if isinstance(e, sp.Mul):
            acc = 1
            for a in e.args:
                acc = acc * self(a)
            return acc
        if isinstance(e, sp.Pow):
            base, ex = e.args
            b = self(base)
            if ex.is_Integer:
                k = int(ex)
                return b**k if k >= 0 else 1 / b ** (-k)
            if ex == sp.Rational(1, 2):
                return ca.sqrt(b)
            if ex == sp.Rational(-1, 2):
                return 1 / ca.sqrt(b)
            return b ** self(ex)
        if e.func in _UNARY:
            if len(e.args) != 1:
                raise self.err(f"{e.func.__name__} with {len(e.args)} arguments is not supported")
            return _UNARY[e.func](self(e.args[0]))
        if isinstance(e, sp.atan2):
            return ca.atan2(self(e.args[0]), self(e.args[1]))
        if isinstance(e, (sp.Min, sp.Max)):
            op = ca.fmin if isinstance(e, sp.Min) else ca.fmax
            args = [self(a) for a in e.args]
            acc = args[0]
            for a in args[1:]:
                acc = op(acc, a)
            return acc
        if isinstance(e, sp.Heaviside):
            x = self(e.args[0])
            h0 = self(e.args[1]) if len(e.args) > 1 else 0.5
            return ca.if_else(x > 0, 1.0, ca.if_else(x < 0, 0.0, h0))
        if isinstance(e, sp.Piecewise):
            result: Any = ca.SX(float("nan"))
            for expr, cond in reversed(e.args):
                if cond is sp.true:
                    result = self(expr)
                else:
                    result = ca.if_else(self(cond), self(expr), result)
            return result
        if type(e) in _RELATIONAL:
            return _RELATIONAL[type(e)](self(e.lhs), self(e.rhs))
        if isinstance(e, sp.And):
            acc = 1.0
            for a in e.args:
                acc = ca.logic_and(acc, self(a))
            return acc
        if isinstance(e, sp.Or):
            acc = 0.0
            for a in e.args:
                acc = ca.logic_or(acc, self(a))
            return acc
        if isinstance(e, sp.Not):
            return ca.logic_not(self(e.args[0]))
        if isinstance(e, sp.Xor):
            acc: Any = 0.0
            for a in e.args:
                acc = ca.logic_not(acc) == ca.logic_not(ca.logic_not(self(a)))
            return acc
        if isinstance(e, sp.ITE):
            return ca.if_else(self(e.args[0]), self(e.args[1]), self(e.args[2]))
        raise self.err(f"unsupported sympy construct {type(e).__name__} in {e}")


def sympy_to_casadi(expr: Any, table: Mapping[Any, ca.SX], label: str = "expression") -> ca.SX:
    """Translate a sympy expression or matrix into a CasADi ``SX`` expression.

    Parameters
    ----------
    expr : sympy expression, sympy Matrix, number or (nested) list of them
        A scalar or a 1-d list gives a column; a Matrix or a 2-d list keeps its shape.
    table : mapping
        ``{sympy symbol or dynamicsymbol or derivative: casadi.SX scalar}``; every symbol
        in ``expr`` must be a key (see :func:`casadi_symbols`).
    label : str
        A name for error messages (``"M"``, ``"f"``, ...).

    Returns
    -------
    casadi.SX

    Raises
    ------
    SympyTranslationError
        On a symbol, function or construct that cannot be mapped; the message names it
        and the ``label``.
    """
    tr = _Translator(table, label)
    if isinstance(expr, sp.MatrixBase):
        rows, cols = expr.shape
        entries = [[expr[i, j] for j in range(cols)] for i in range(rows)]
    elif isinstance(expr, (list, tuple)):
        if expr and all(isinstance(r, (list, tuple)) for r in expr):
            entries = [list(r) for r in expr]
            if len({len(r) for r in entries}) != 1:
                raise SympyTranslationError(f"{label}: rows of different lengths")
            rows, cols = len(entries), len(entries[0])
        else:
            entries = [[x] for x in expr]
            rows, cols = len(entries), 1
    else:
        entries = [[expr]]
        rows, cols = 1, 1
    out = ca.SX(rows, cols)
    for i in range(rows):
        for j in range(cols):
            try:
                e = sp.sympify(entries[i][j])
            except (sp.SympifyError, TypeError) as exc:
                raise SympyTranslationError(f"{label}[{i}, {j}]: not a sympy expression") from exc
            out[i, j] = tr(e)
    return out


def _resolve_parameters(params, exprs: Sequence[Any]) -> list[tuple[Any, float]]:
    """``params`` as pairs (sympy symbol, value); names resolved against the expressions.

    A key given as a string, or a symbol that does not occur in the expressions while
    exactly one free symbol of the same name does (e.g. declared with other assumptions,
    ``Symbol("J1", positive=True)``), is replaced by that free symbol.
    """
    if isinstance(params, Mapping):
        pairs = list(params.items())
    else:
        pairs = list(params or [])
    free: dict[str, list[Any]] = {}
    for e in exprs:
        for sym in _free_symbols(e):
            free.setdefault(sym.name, []).append(sym)
    out = []
    for i, item in enumerate(pairs):
        if not (isinstance(item, tuple) and len(item) == 2):
            raise ModelError(f"params[{i}] must be a pair (sympy symbol or name, value)")
        key, val = item
        by_name = isinstance(key, str)
        if by_name:
            if not key.isidentifier():
                raise ModelError(f"params[{i}]: {key!r} is not a symbol name")
            key = sp.Symbol(key)
        if not isinstance(key, (sp.Symbol, AppliedUndef)):
            raise ModelError(f"params[{i}]: {key!r} is not a sympy symbol or a name")
        if isinstance(key, sp.Symbol):
            same = list(dict.fromkeys(free.get(key.name, [])))
            if (by_name or key not in same) and len(same) == 1:
                key = same[0]
            elif (by_name or key not in same) and len(same) > 1:
                raise ModelError(
                    f"params[{i}]: the expressions hold {len(same)} different symbols named "
                    f"{key.name!r} (with different assumptions); pass the symbol itself"
                )
        try:
            val = float(val)
        except (TypeError, ValueError):
            raise ModelError(f"parameter {key}: value must be a number, got {val!r}") from None
        out.append((key, val))
    return out


def _free_symbols(e: Any) -> set:
    if isinstance(e, (list, tuple)):
        acc: set = set()
        for x in e:
            acc |= _free_symbols(x)
        return acc
    try:
        return sp.sympify(e).free_symbols
    except (sp.SympifyError, TypeError, AttributeError):
        return set()


def _output_names(h: Any) -> list[str]:
    """Output names from the output expressions: a symbol's name, else the expression."""
    if isinstance(h, sp.MatrixBase):
        entries = list(h)
    elif isinstance(h, (list, tuple)):
        entries = list(h)
    else:
        entries = [h]
    names = []
    for e in entries:
        e = sp.sympify(e)
        ok = isinstance(e, (sp.Symbol, AppliedUndef)) or (
            isinstance(e, sp.Derivative) and isinstance(e.expr, (sp.Symbol, AppliedUndef))
        )
        names.append(symbol_name(e) if ok else str(e).replace("(t)", ""))
    return names


def from_sympy(
    cls: type,
    q: Sequence[Any],
    v: Sequence[Any],
    u: Sequence[Any],
    M: Any,
    f: Any,
    B: Any,
    h: Any,
    params: Mapping[Any, float] | Sequence[tuple[Any, float]] | None = None,
    **kw: Any,
):
    """Build a :class:`~servofunnel.core.model.MultibodyModel` from sympy expressions.

    The expressions are translated by :func:`sympy_to_casadi` (module docstring lists what
    is supported).

    Parameters
    ----------
    cls : type
        The model class (``MultibodyModel`` or a subclass).
    q, v, u : sequence of sympy symbols
        Coordinates, velocities and inputs: plain ``Symbol`` s or
        ``sympy.physics.mechanics.dynamicsymbols`` (``q(t)``); a velocity may be given
        as ``q(t).diff(t)``. Wherever ``q_i(t).diff(t)`` appears in an expression it is
        read as ``v_i``.
    M, f, B, h : sympy Matrix, expression or nested list
        Mass matrix (n, n), forces (n,), input matrix (n, m), outputs (p,).
    params : mapping or sequence of pairs, optional
        Parameters with their default values, keyed by sympy symbol or by name (a string
        is matched with the symbol of that name in the expressions).
    **kw
        Passed on to the model (``q0``, ``v0``, ``name``, ``input_names``,
        ``output_names``, ``coordinate_names``). Coordinate and input names default to the
        sympy names, output names to the output expressions (a symbol's name, e.g.
        ``q2_dot``, else the expression's text).

    Returns
    -------
    MultibodyModel

    Raises
    ------
    ModelError
        On a symbol or function that is neither coordinate, velocity, input nor parameter
        (the error names it), on an unsupported sympy function, on a malformed parameter,
        and on every inconsistency the model's constructor detects.
    """
    q, v, u = list(q), list(v), list(u)
    if len(v) != len(q):
        raise ModelError(f"v must have shape ({len(q)}, 1), got ({len(v)}, 1)")
    pairs = _resolve_parameters(params, [M, f, B, h])
    p_sym = [sym for sym, _ in pairs]
    sx, table = casadi_symbols([*q, *v, *u, *p_sym])
    n, m = len(q), len(u)
    q_sx = ca.vertcat(*sx[:n]) if n else ca.SX(0, 1)
    v_sx = ca.vertcat(*sx[n : 2 * n]) if n else ca.SX(0, 1)
    u_sx = ca.vertcat(*sx[2 * n : 2 * n + m]) if m else ca.SX(0, 1)
    p_sx = sx[2 * n + m :]
    # q_i(t)' means v_i wherever it appears
    for qi, vi in zip(q, sx[n : 2 * n], strict=True):
        if isinstance(qi, AppliedUndef) and len(qi.args) == 1:
            table.setdefault(sp.Derivative(qi, qi.args[0]), vi)
    conv = {
        label: sympy_to_casadi(expr, table, label=label)
        for label, expr in (("M", M), ("f", f), ("B", B), ("h", h))
    }
    kw.setdefault("coordinate_names", [symbol_name(s) for s in q])
    kw.setdefault("input_names", [symbol_name(s) for s in u])
    out_names = _output_names(h)
    if len(out_names) == conv["h"].numel():
        kw.setdefault("output_names", out_names)
    return cls(
        q_sx,
        v_sx,
        u_sx,
        conv["M"],
        conv["f"],
        conv["B"],
        conv["h"],
        params=[(ps, val) for ps, (_, val) in zip(p_sx, pairs, strict=True)],
        **kw,
    )


def from_kane(
    cls: type,
    kane: Any,
    inputs: Sequence[Any],
    outputs: Sequence[Any],
    params: Mapping[Any, float] | Sequence[tuple[Any, float]] | None = None,
    **kw: Any,
):
    """Build a model from ``sympy.physics.mechanics`` equations of motion.

    ``M = kane.mass_matrix``, ``B = d(kane.forcing)/d(inputs)`` and ``f = kane.forcing``
    with the inputs set to zero; the generalised speeds are the velocities, so the
    kinematic differential equations must be ``q' = u``.

    Parameters
    ----------
    cls : type
        The model class.
    kane : sympy.physics.mechanics.KanesMethod or System
        With the equations formed (``kanes_equations`` / ``form_eoms`` called).
    inputs : sequence of sympy symbols
        Input symbols (``Symbol`` or dynamicsymbols) appearing linearly in the forcing.
    outputs : sequence of sympy expressions
        Outputs in terms of ``q``, the speeds ``u`` (or ``q'``) and parameters.
    params : mapping or sequence of pairs, optional
        Parameters (symbols or names) with their default values.
    **kw
        Passed on to the model.

    Returns
    -------
    MultibodyModel

    Raises
    ------
    ModelError
        If the equations are not formed, the kinematic differential equations are not
        ``q' = u``, the forcing is not affine in the inputs, or the translation or the
        constructor fails.
    """
    km = kane
    if not hasattr(kane, "kindiffdict") and hasattr(kane, "eom_method"):
        km = kane.eom_method
        if km is None:
            raise ModelError("from_kane: call System.form_eoms() first")
    if not hasattr(km, "kindiffdict") or not hasattr(km, "forcing"):
        raise ModelError(
            "from_kane: kane must be a sympy.physics.mechanics KanesMethod or a System "
            "formed with KanesMethod"
        )
    q = list(km.q)
    speeds = list(km.u)
    if len(q) != len(speeds):
        raise ModelError(
            f"from_kane: need as many speeds as coordinates, got {len(speeds)} and {len(q)}"
        )
    try:
        M = km.mass_matrix
        forcing = km.forcing
    except (AttributeError, ValueError) as exc:
        raise ModelError(f"from_kane: equations of motion are not formed ({exc})") from exc
    kdd = km.kindiffdict()
    for qi, ui in zip(q, speeds, strict=True):
        qd = qi.diff(*qi.args) if qi.args else None
        if qd is None or qd not in kdd or sp.simplify(kdd[qd] - ui) != 0:
            raise ModelError(
                f"from_kane: the kinematic differential equations must be q' = u; "
                f"got {qi}' = {kdd.get(qd)} instead of {ui}"
            )
    inputs = list(inputs)
    forcing = sp.Matrix(forcing)
    B = forcing.jacobian(inputs) if inputs else sp.zeros(len(q), 0)
    if inputs and any(e.has(*inputs) for e in B):
        raise ModelError("from_kane: the forcing must be affine in the inputs")
    f = forcing.subs(dict.fromkeys(inputs, 0))
    outputs = list(outputs)
    # the speeds are the velocities: name outputs that are speeds by their coordinate
    kw.setdefault(
        "output_names",
        [
            symbol_name(q[speeds.index(o)]) + "_dot" if o in speeds else name
            for o, name in zip(outputs, _output_names(outputs), strict=True)
        ],
    )
    return from_sympy(cls, q, speeds, inputs, M, f, B, outputs, params=params, **kw)
