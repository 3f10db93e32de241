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
``And``/``Or``/``Not``. Everything else raises :class:`SympyTranslationError` naming the
construct.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import casadi as ca
import sympy as sp
from sympy.core.function import AppliedUndef

from servofunnel.errors import ModelError

__all__ = ["SympyTranslationError", "casadi_symbols", "symbol_name", "sympy_to_casadi"]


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
            raise self.err(
                f"unknown derivative {e}: declare the velocity it stands for, or use q' = v"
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
