"""Explicit Runge-Kutta methods as data (Butcher tables).

The simulated bench integrates the plant over each sampling period with a fixed number
of substeps of one explicit Runge-Kutta method; never adaptively, so that the work per
sample is fixed, the symbolic sample map has a fixed size, and the result is a
deterministic function of the inputs (the same on every machine).

A method is a :class:`ButcherTable` (``A`` strictly lower triangular, weights ``b``,
nodes ``c``). The tables shipped here are validated against the classical order
conditions when constructed:

========  =====  ====================================================
name      order  method
========  =====  ====================================================
euler     1      forward Euler
heun      2      Heun's method (explicit trapezoidal rule)
rk3       3      Kutta's third-order method
rk4       4      the classical fourth-order Runge-Kutta method
========  =====  ====================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from servofunnel.errors import UserError

__all__ = ["EULER", "HEUN", "METHODS", "RK3", "RK4", "BenchError", "ButcherTable", "butcher_table"]


class BenchError(UserError):
    """A bench component was configured with a value outside its accepted range."""


# Order conditions up to order 4 for an explicit RK method, as (residual, name) builders.
def _order_conditions(A: np.ndarray, b: np.ndarray, c: np.ndarray) -> list[tuple[int, float, str]]:
    Ac = A @ c
    return [
        (1, b.sum() - 1.0, "sum(b) = 1"),
        (2, b @ c - 1.0 / 2.0, "b.c = 1/2"),
        (3, b @ c**2 - 1.0 / 3.0, "b.c^2 = 1/3"),
        (3, b @ Ac - 1.0 / 6.0, "b.(A c) = 1/6"),
        (4, b @ c**3 - 1.0 / 4.0, "b.c^3 = 1/4"),
        (4, b @ (c * Ac) - 1.0 / 8.0, "b.(c * A c) = 1/8"),
        (4, b @ (A @ c**2) - 1.0 / 12.0, "b.(A c^2) = 1/12"),
        (4, b @ (A @ Ac) - 1.0 / 24.0, "b.(A A c) = 1/24"),
    ]


@dataclass(frozen=True, eq=False)
class ButcherTable:
    """An explicit Runge-Kutta method.

    Parameters
    ----------
    name : str
        Method name (used in messages and descriptions).
    A : array_like, shape (s, s)
        Stage coefficients; must be strictly lower triangular (explicit method).
    b : array_like, shape (s,)
        Weights.
    c : array_like, shape (s,)
        Nodes; must equal the row sums of ``A`` (the usual consistency condition, so
        that non-autonomous and autonomous forms agree).
    order : int
        The classical order of the method, 1 to 4; the order conditions up to this order
        are checked (to 1e-12).

    Raises
    ------
    BenchError
        If shapes disagree, ``A`` is not strictly lower triangular, an entry is not
        finite, ``c`` is not the row sum of ``A``, ``order`` is outside 1..4, or an
        order condition up to ``order`` fails.
    """

    name: str
    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    order: int

    def __post_init__(self):
        A = np.array(self.A, dtype=float, ndmin=2)
        b = np.array(self.b, dtype=float).reshape(-1)
        c = np.array(self.c, dtype=float).reshape(-1)
        s = b.size
        if s < 1:
            raise BenchError(f"ButcherTable {self.name}: b must have at least one stage")
        if A.shape != (s, s):
            raise BenchError(
                f"ButcherTable {self.name}: A must have shape ({s}, {s}), got {A.shape}"
            )
        if c.shape != (s,):
            raise BenchError(f"ButcherTable {self.name}: c must have {s} entries, got {c.size}")
        for label, arr in (("A", A), ("b", b), ("c", c)):
            if not np.all(np.isfinite(arr)):
                raise BenchError(f"ButcherTable {self.name}: {label} must be finite")
        if np.any(np.triu(A) != 0.0):
            raise BenchError(
                f"ButcherTable {self.name}: A must be strictly lower triangular "
                "(only explicit methods are supported)"
            )
        if np.max(np.abs(A.sum(axis=1) - c)) > 1e-12:
            raise BenchError(f"ButcherTable {self.name}: c must equal the row sums of A")
        if int(self.order) != self.order or not 1 <= self.order <= 4:
            raise BenchError(
                f"ButcherTable {self.name}: order must be an integer in 1..4, got {self.order}"
            )
        for k, res, label in _order_conditions(A, b, c):
            if k <= self.order and abs(res) > 1e-12:
                raise BenchError(
                    f"ButcherTable {self.name}: order condition {label} fails "
                    f"(residual {res:.3g}); the method is not of order {self.order}"
                )
        A.setflags(write=False)
        b.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "order", int(self.order))

    @property
    def stages(self) -> int:
        """Number of stages ``s``."""
        return self.b.size

    def step(self, rhs: Callable, t, x, h, frac=None):
        """One step ``x(t) -> x(t + h)`` of ``x' = rhs(t, x)``.

        Works on numbers, numpy arrays and CasADi expressions alike (stage coefficients
        that are zero are skipped, so no ``0 * expression`` terms are built).

        Parameters
        ----------
        rhs : callable
            ``rhs(t, x) -> x'``.
        t : float or casadi.SX
            Time at the start of the step.
        x : array_like or casadi.SX
            State at the start of the step.
        h : float or casadi.SX
            Step length.
        frac : float or casadi.SX, optional
            The step is ``frac * h``, its stage coefficients computed as
            ``(h * a_ij) * frac`` (the association CasADi's constant folding gives when
            ``h`` is a number: a split substep with ``h`` a parameter then rounds as it did
            with ``h`` a constant). Default: the step is ``h``.

        Returns
        -------
        Same type as ``x``: the state after the step.
        """
        ks = []
        for i in range(self.stages):
            xi = x
            for j in range(i):
                if self.A[i, j] != 0.0:
                    xi = xi + _coef(h, self.A[i, j], frac) * ks[j]
            ks.append(rhs(t + _coef(h, self.c[i], frac), xi))
        out = x
        for i in range(self.stages):
            if self.b[i] != 0.0:
                out = out + _coef(h, self.b[i], frac) * ks[i]
        return out


def _coef(h, a, frac):
    """``h a`` for a step ``h``, ``(h a) frac`` for a step ``frac h``."""
    return h * a if frac is None else (h * a) * frac


EULER = ButcherTable("euler", [[0.0]], [1.0], [0.0], 1)
HEUN = ButcherTable("heun", [[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5], [0.0, 1.0], 2)
RK3 = ButcherTable(
    "rk3",
    [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [-1.0, 2.0, 0.0]],
    [1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0],
    [0.0, 0.5, 1.0],
    3,
)
RK4 = ButcherTable(
    "rk4",
    [[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
    [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
    [0.0, 0.5, 0.5, 1.0],
    4,
)

METHODS: dict[str, ButcherTable] = {t.name: t for t in (EULER, HEUN, RK3, RK4)}


def butcher_table(method: str | ButcherTable) -> ButcherTable:
    """Return the table for a method name (``euler``, ``heun``, ``rk3``, ``rk4``) or table.

    Parameters
    ----------
    method : str or ButcherTable
        A name of :data:`METHODS` (case and surrounding blanks ignored), or a table,
        returned as is.

    Returns
    -------
    ButcherTable
        The explicit Runge-Kutta table.

    Raises
    ------
    BenchError
        For an unknown name.
    """
    if isinstance(method, ButcherTable):
        return method
    key = str(method).strip().lower()
    if key not in METHODS:
        raise BenchError(
            f"method must be one of {sorted(METHODS)} or a ButcherTable, got {method!r}"
        )
    return METHODS[key]
