"""The one symbolic definition of a multibody system.

A holonomic multibody system in minimal coordinates

.. math::

    \\dot q = v, \\qquad M(q)\\,\\dot v = f(q, v) + B(q)\\,u, \\qquad y = h(q, v)

is defined once, from CasADi ``SX`` symbols and expressions. Everything else in
servofunnel (servo-constraint residuals and Jacobians, plant integrators, compiled
kernels, linearisations, normal forms) is derived from this definition.

Numerical parameters (inertias, stiffnesses, ...) may be given as symbols with default
values (``params``). Derived functions then take the parameter vector ``p`` as their last
input, so a plant with "true" parameters and a controller with "nominal" parameters share
one compiled kernel and differ only in the numbers passed in.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core.linear import LinearSystem
from servofunnel.errors import ModelError

__all__ = ["LinearSystem", "ModelError", "MultibodyModel"]


def _as_sx(x, name: str) -> ca.SX:
    if isinstance(x, ca.SX):
        return x
    if isinstance(x, ca.MX):
        raise ModelError(f"{name}: MX expressions are not supported, use casadi.SX")
    try:
        return ca.SX(np.atleast_1d(np.asarray(x, dtype=float)))
    except Exception as exc:  # pragma: no cover - defensive
        raise ModelError(f"{name}: cannot be converted to a CasADi SX expression ({exc})") from exc


def _shape_error(name: str, got: tuple[int, int], want: tuple[int, int]) -> ModelError:
    return ModelError(f"{name} must have shape {want}, got {got}")


@dataclass(frozen=True)
class _Sym:
    q: ca.SX
    v: ca.SX
    u: ca.SX
    p: ca.SX


class MultibodyModel:
    """A holonomic multibody system ``M(q) v' = f(q, v) + B(q) u``, ``y = h(q, v)``.

    Parameters
    ----------
    q, v : casadi.SX
        Column vectors of ``n`` pure symbols: generalised coordinates and velocities.
    u : casadi.SX
        Column vector of ``m`` pure symbols: inputs.
    M : casadi.SX, shape (n, n)
        Mass matrix, symmetric positive definite; may depend on ``q`` (and parameters).
    f : casadi.SX, shape (n,) or (n, 1)
        Generalised forces except the input (gyroscopic, elastic, damping, gravity).
    B : casadi.SX, shape (n, m)
        Input matrix; may depend on ``q``.
    h : casadi.SX, shape (p_out,) or (p_out, 1)
        Outputs; may depend on ``q`` and ``v``. For tracking, ``p_out == m``.
    params : sequence of (casadi.SX, float), optional
        Scalar parameter symbols used in the expressions, with their default values.
    q0, v0 : array_like, optional
        The state at which the definition is validated (default zeros). ``M`` must be
        symmetric positive definite there.
    name : str
        A name used in messages and generated code.
    input_names, output_names, coordinate_names : sequence of str, optional
        Signal names for logs and plots.

    Raises
    ------
    ModelError
        On wrong shapes, non-symbol state variables, free symbols that are neither
        state, input nor parameter, or a mass matrix that is not symmetric positive
        definite at ``(q0, v0)``.
    """

    def __init__(
        self,
        q: ca.SX,
        v: ca.SX,
        u: ca.SX,
        M,
        f,
        B,
        h,
        *,
        params: Sequence[tuple[ca.SX, float]] | None = None,
        q0=None,
        v0=None,
        name: str = "model",
        input_names: Sequence[str] | None = None,
        output_names: Sequence[str] | None = None,
        coordinate_names: Sequence[str] | None = None,
    ):
        for label, s in (("q", q), ("v", v), ("u", u)):
            if not isinstance(s, ca.SX) or not s.is_column() or not s.is_valid_input():
                raise ModelError(f"{label} must be a column vector of pure casadi.SX symbols")
        n, m = q.numel(), u.numel()
        if v.numel() != n:
            raise _shape_error("v", (v.numel(), 1), (n, 1))
        M = _as_sx(M, "M")
        f = ca.reshape(_as_sx(f, "f"), -1, 1)
        B = _as_sx(B, "B")
        h = ca.reshape(_as_sx(h, "h"), -1, 1)
        if M.shape != (n, n):
            raise _shape_error("M", M.shape, (n, n))
        if f.shape != (n, 1):
            raise _shape_error("f", f.shape, (n, 1))
        if B.shape == (n,) or (m == 1 and B.shape == (1, n) and n > 1):
            B = ca.reshape(B, n, 1)
        if B.shape != (n, m):
            raise _shape_error("B", B.shape, (n, m))
        if h.numel() < 1:
            raise ModelError("h must have at least one output")

        params = list(params or [])
        p_syms = []
        p_vals = []
        for i, item in enumerate(params):
            try:
                sym, val = item
            except (TypeError, ValueError):
                raise ModelError(f"params[{i}] must be a pair (symbol, value)") from None
            if not isinstance(sym, ca.SX) or not sym.is_scalar() or not sym.is_symbolic():
                raise ModelError(f"params[{i}] must be a scalar casadi.SX symbol")
            if not np.isfinite(float(val)):
                raise ModelError(f"params[{i}] ({sym.name()}) must be finite, got {val}")
            p_syms.append(sym)
            p_vals.append(float(val))
        p = ca.vertcat(*p_syms) if p_syms else ca.SX(0, 1)

        self.name = str(name)
        self.n = n
        self.m = m
        self.n_out = h.numel()
        self.sym = _Sym(q=q, v=v, u=u, p=p)
        self.M = M
        self.f = f
        self.B = B
        self.h = h
        self.param_names = tuple(s.name() for s in p_syms)
        self.p_default = np.array(p_vals, dtype=float)
        self.input_names = tuple(input_names or [f"u{i}" for i in range(m)])
        self.output_names = tuple(output_names or [f"y{i}" for i in range(self.n_out)])
        self.coordinate_names = tuple(coordinate_names or [f"q{i}" for i in range(n)])
        for label, names, k in (
            ("input_names", self.input_names, m),
            ("output_names", self.output_names, self.n_out),
            ("coordinate_names", self.coordinate_names, n),
        ):
            if len(names) != k:
                raise ModelError(f"{label} must have {k} entries, got {len(names)}")

        # free symbols must be state, input or parameter
        allowed = {s.name() for s in ca.symvar(ca.vertcat(q, v, u, p))}
        for label, expr in (("M", M), ("f", f), ("B", B), ("h", h)):
            for s in ca.symvar(expr):
                if s.name() not in allowed:
                    raise ModelError(
                        f"{label} depends on symbol {s.name()!r}, which is neither a coordinate, "
                        f"velocity, input nor a declared parameter"
                    )
        if ca.depends_on(M, ca.vertcat(v, u)):
            raise ModelError("M may depend on q (and parameters) only, not on v or u")
        if ca.depends_on(B, ca.vertcat(v, u)):
            raise ModelError("B may depend on q (and parameters) only, not on v or u")
        if ca.depends_on(f, u):
            raise ModelError("f must not depend on u (the input enters through B)")
        if ca.depends_on(h, u):
            raise ModelError("h must not depend on u")

        self.q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float).reshape(-1)
        self.v0 = np.zeros(n) if v0 is None else np.asarray(v0, dtype=float).reshape(-1)
        if self.q0.shape != (n,):
            raise _shape_error("q0", (self.q0.size, 1), (n, 1))
        if self.v0.shape != (n,):
            raise _shape_error("v0", (self.v0.size, 1), (n, 1))
        self.check_mass_matrix(self.q0)

    # ------------------------------------------------------------------ helpers
    def params(self, **values: float) -> np.ndarray:
        """Return the parameter vector with some entries replaced by name.

        Parameters
        ----------
        **values : float
            New values keyed by parameter name (one of :attr:`param_names`); every
            parameter not named keeps its default from :attr:`p_default`.

        Returns
        -------
        numpy.ndarray, shape (n_p,)
            A fresh copy of the parameter vector, ordered as :attr:`param_names`.

        Raises
        ------
        ModelError
            If a name is not a parameter of this model.
        """
        p = self.p_default.copy()
        for k, val in values.items():
            if k not in self.param_names:
                raise ModelError(
                    f"unknown parameter {k!r} of model {self.name}; known: {list(self.param_names)}"
                )
            p[self.param_names.index(k)] = float(val)
        return p

    def _p(self, p) -> np.ndarray:
        if p is None:
            return self.p_default
        p = np.asarray(p, dtype=float).reshape(-1)
        if p.shape != self.p_default.shape:
            raise ModelError(
                f"parameter vector must have {self.p_default.size} entries, got {p.size}"
            )
        return p

    def check_mass_matrix(self, q, p=None) -> None:
        """Raise :class:`ModelError` unless ``M(q)`` is symmetric positive definite.

        Parameters
        ----------
        q : array_like, shape (n,)
            Generalized coordinates at which ``M(q, p)`` is evaluated.
        p : array_like, shape (n_p,), optional
            Parameter vector (ordered as :attr:`param_names`); ``None`` (default) uses
            :attr:`p_default`.

        Raises
        ------
        ModelError
            If ``p`` has the wrong length, or ``M(q)`` is not finite, not symmetric (to
            ``1e-10`` relative to ``max(1, max |M|)``) or not positive definite (smallest
            eigenvalue ``<= 1e-13`` times the largest).
        """
        Mq = np.asarray(self.functions["M"](q, self._p(p)), dtype=float)
        if not np.all(np.isfinite(Mq)):
            raise ModelError(
                f"M(q) of model {self.name} is not finite at q = {np.asarray(q).tolist()}"
            )
        asym = np.max(np.abs(Mq - Mq.T)) if Mq.size else 0.0
        scale = max(1.0, float(np.max(np.abs(Mq))))
        if asym > 1e-10 * scale:
            raise ModelError(
                f"M(q) of model {self.name} is not symmetric at q = {np.asarray(q).tolist()} "
                f"(max |M - M^T| = {asym:.3g})"
            )
        eig = np.linalg.eigvalsh(0.5 * (Mq + Mq.T))
        # numerically singular (smallest eigenvalue at rounding level) counts as indefinite
        if eig.min() <= 1e-13 * abs(eig.max()):
            raise ModelError(
                f"M(q) of model {self.name} is not positive definite at q = "
                f"{np.asarray(q).tolist()} (smallest eigenvalue {eig.min():.3g}, largest "
                f"{eig.max():.3g})"
            )

    # -------------------------------------------------------- derived symbolics
    @cached_property
    def acceleration(self) -> ca.SX:
        """Symbolic ``v' = M(q)^{-1} (f(q, v) + B(q) u)``."""
        return ca.solve(self.M, self.f + ca.mtimes(self.B, self.sym.u))

    @cached_property
    def functions(self) -> Mapping[str, ca.Function]:
        """CasADi functions derived from the definition.

        Keys: ``M(q, p)``, ``f(q, v, p)``, ``B(q, p)``, ``h(q, v, p)``,
        ``acc(q, v, u, p)`` and ``ode(x, u, p)`` with ``x = [q; v]``.
        """
        s = self.sym
        x = ca.vertcat(s.q, s.v)
        return {
            "M": ca.Function("M", [s.q, s.p], [self.M], ["q", "p"], ["M"]),
            "f": ca.Function("f", [s.q, s.v, s.p], [self.f], ["q", "v", "p"], ["f"]),
            "B": ca.Function("B", [s.q, s.p], [self.B], ["q", "p"], ["B"]),
            "h": ca.Function("h", [s.q, s.v, s.p], [self.h], ["q", "v", "p"], ["y"]),
            "acc": ca.Function(
                "acc", [s.q, s.v, s.u, s.p], [self.acceleration], ["q", "v", "u", "p"], ["a"]
            ),
            "ode": ca.Function(
                "ode",
                [x, s.u, s.p],
                [ca.vertcat(s.v, self.acceleration)],
                ["x", "u", "p"],
                ["xdot"],
            ),
        }

    # ------------------------------------------------------------ linear analysis
    def _point(self, q0, v0, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = self.q0 if q0 is None else np.asarray(q0, dtype=float).reshape(-1)
        v = self.v0 if v0 is None else np.asarray(v0, dtype=float).reshape(-1)
        if q.shape != (self.n,):
            raise _shape_error("q0", (q.size, 1), (self.n, 1))
        if v.shape != (self.n,):
            raise _shape_error("v0", (v.size, 1), (self.n, 1))
        return q, v, self._p(p)

    @cached_property
    def _linearization_function(self) -> ca.Function:
        s = self.sym
        x = ca.vertcat(s.q, s.v)
        xdot = ca.vertcat(s.v, self.acceleration)
        return ca.Function(
            "linearization",
            [x, s.u, s.p],
            [
                ca.jacobian(xdot, x),
                ca.jacobian(xdot, s.u),
                ca.jacobian(self.h, x),
                ca.jacobian(self.h, s.u),
            ],
            ["x", "u", "p"],
            ["A", "B", "C", "D"],
        )

    def linearize(self, q0=None, v0=None, u0=None, p=None) -> LinearSystem:
        """Linearise ``x' = [v; M^{-1}(f + B u)]``, ``y = h`` at a point.

        The Jacobians are exact (CasADi algorithmic differentiation of the symbolic
        definition); the point need not be an equilibrium.

        Parameters
        ----------
        q0, v0 : array_like, shape (n,), optional
            Coordinates and velocities of the point (default: the model's ``q0``, ``v0``).
        u0 : array_like, shape (m,), optional
            Input at the point (default zeros).
        p : array_like, optional
            Parameter vector (default ``p_default``).

        Returns
        -------
        LinearSystem
            With states ``[q; v]`` named ``coordinate_names`` and ``<name>_dot``.

        Raises
        ------
        ModelError
            If a vector has the wrong length.
        """
        q, v, pv = self._point(q0, v0, p)
        u = np.zeros(self.m) if u0 is None else np.asarray(u0, dtype=float).reshape(-1)
        if u.shape != (self.m,):
            raise _shape_error("u0", (u.size, 1), (self.m, 1))
        A, B, C, D = (
            np.asarray(X, dtype=float)
            for X in self._linearization_function(np.concatenate([q, v]), u, pv)
        )
        return LinearSystem(
            A,
            B,
            C,
            D,
            state_names=self.coordinate_names + tuple(f"{c}_dot" for c in self.coordinate_names),
            input_names=self.input_names,
            output_names=self.output_names,
        )

    @cached_property
    def _lie_functions(self) -> list[list[ca.Function]]:
        """Per output: functions ``(x, p) -> L_g L_f^{k-1} h_i``, k = 1 .. 2n+1."""
        s = self.sym
        x = ca.vertcat(s.q, s.v)
        drift = ca.vertcat(s.v, ca.substitute(self.acceleration, s.u, ca.DM.zeros(self.m, 1)))
        gain = ca.vertcat(ca.SX(self.n, self.m), ca.solve(self.M, self.B))
        out = []
        for i in range(self.n_out):
            phi = self.h[i]
            fns = []
            for k in range(1, 2 * self.n + 2):
                lg = ca.jtimes(phi, x, gain) if self.m else ca.SX(1, 0)
                fns.append(ca.Function(f"LgLf{k - 1}h{i}", [x, s.p], [lg]))
                phi = ca.jtimes(phi, x, drift)
            out.append(fns)
        return out

    def relative_degree(self, q0=None, v0=None, p=None, tol: float = 1e-9) -> tuple[int, ...]:
        """Relative degree of each output at a point.

        Repeated Lie derivatives along ``x' = [v; M^{-1}(f + B u)]`` are formed
        symbolically; the relative degree of output ``i`` is the smallest ``r`` for which
        ``d/du`` of the ``r``-th time derivative of ``y_i`` (i.e. ``L_g L_f^{r-1} h_i``) is
        non-zero at the point, ``max |.| > tol``.

        Parameters
        ----------
        q0, v0 : array_like, shape (n,), optional
            The point (default: the model's ``q0``, ``v0``). A point where an input
            coefficient vanishes by accident gives a larger relative degree there.
        p : array_like, optional
            Parameter vector (default ``p_default``).
        tol : float
            Absolute threshold below which the input coefficient counts as zero.

        Returns
        -------
        tuple of int
            One relative degree per output.

        Raises
        ------
        ModelError
            If an output does not depend on the input within ``2 n + 1`` derivatives
            (the error names the output).
        """
        q, v, pv = self._point(q0, v0, p)
        x = np.concatenate([q, v])
        degrees = []
        for i, fns in enumerate(self._lie_functions):
            for k, fn in enumerate(fns, start=1):
                if np.max(np.abs(np.asarray(fn(x, pv), dtype=float)), initial=0.0) > tol:
                    degrees.append(k)
                    break
            else:
                raise ModelError(
                    f"output {self.output_names[i]!r} of model {self.name} has no relative degree "
                    f"at this point: its first {2 * self.n + 1} time derivatives do not depend on "
                    f"the input (|L_g L_f^k h| <= {tol})"
                )
        return tuple(degrees)

    # ---------------------------------------------------------- sympy front ends
    @classmethod
    def from_sympy(
        cls,
        q: Sequence[Any],
        v: Sequence[Any],
        u: Sequence[Any],
        M: Any,
        f: Any,
        B: Any,
        h: Any,
        params: Mapping[Any, float] | Sequence[tuple[Any, float]] | None = None,
        **kw: Any,
    ) -> MultibodyModel:
        """Build a model from sympy expressions (:func:`servofunnel.core.sympy_input.from_sympy`).

        Parameters
        ----------
        q, v, u : sequence of sympy symbols
            Coordinates, velocities and inputs (``Symbol`` or dynamicsymbols; a velocity
            may be given as ``q(t).diff(t)``).
        M, f, B, h : sympy Matrix, expression or nested list
            Mass matrix (n, n), forces (n,), input matrix (n, m), outputs (p,).
        params : mapping or sequence of pairs, optional
            Parameter symbols (or their names, as strings) with their default values.
        **kw
            Passed on to :class:`MultibodyModel`.

        Returns
        -------
        MultibodyModel

        Raises
        ------
        ModelError
            As :func:`servofunnel.core.sympy_input.from_sympy`.
        """
        from servofunnel.core.sympy_input import from_sympy

        return from_sympy(cls, q, v, u, M, f, B, h, params=params, **kw)

    @classmethod
    def from_kane(
        cls,
        kane: Any,
        inputs: Sequence[Any],
        outputs: Sequence[Any],
        params: Mapping[Any, float] | Sequence[tuple[Any, float]] | None = None,
        **kw: Any,
    ) -> MultibodyModel:
        """Build a model from ``sympy.physics.mechanics`` equations of motion.

        See :func:`servofunnel.core.sympy_input.from_kane`.

        Parameters
        ----------
        kane : sympy.physics.mechanics.KanesMethod or System
            With the equations formed.
        inputs : sequence of sympy symbols
            Input symbols appearing linearly in the forcing.
        outputs : sequence of sympy expressions
            Outputs in terms of ``q``, the speeds and parameters.
        params : mapping or sequence of pairs, optional
            Parameter symbols (or names) with their default values.
        **kw
            Passed on to :class:`MultibodyModel`.

        Returns
        -------
        MultibodyModel

        Raises
        ------
        ModelError
            As :func:`servofunnel.core.sympy_input.from_kane`.
        """
        from servofunnel.core.sympy_input import from_kane

        return from_kane(cls, kane, inputs, outputs, params=params, **kw)

    def __repr__(self) -> str:
        return (
            f"MultibodyModel({self.name!r}, n={self.n}, m={self.m}, outputs={self.n_out}, "
            f"params={list(self.param_names)})"
        )
