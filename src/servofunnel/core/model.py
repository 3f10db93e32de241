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


def _names(names: Sequence[str] | None, k: int, prefix: str, label: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i}" for i in range(k))
    out = tuple(str(s) for s in names)
    if len(out) != k:
        raise ModelError(f"{label} must have {k} entries, got {len(out)}")
    return out


@dataclass(frozen=True, eq=False)
class LinearSystem:
    """A linear time-invariant system ``x' = A x + B u``, ``y = C x + D u``.

    Parameters
    ----------
    A : array_like, shape (n, n)
        System matrix.
    B : array_like, shape (n, m)
        Input matrix.
    C : array_like, shape (p, n)
        Output matrix.
    D : array_like, shape (p, m), optional
        Feedthrough (default zeros).
    state_names, input_names, output_names : sequence of str, optional
        Signal names (default ``x0, x1, ...``, ``u0, ...``, ``y0, ...``).

    Raises
    ------
    ModelError
        If a matrix has the wrong shape or non-finite entries, or a name list has the
        wrong length.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None
    state_names: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    output_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ModelError(f"A must be square, got shape {A.shape}")
        B = np.asarray(self.B, dtype=float)
        B = B.reshape(n, -1) if B.ndim < 2 else B
        C = np.asarray(self.C, dtype=float)
        C = C.reshape(-1, n) if C.ndim < 2 else C
        if B.shape[0] != n:
            raise ModelError(f"B must have {n} rows (the number of states), got shape {B.shape}")
        if C.shape[1] != n:
            raise ModelError(f"C must have {n} columns (the number of states), got shape {C.shape}")
        m, p = B.shape[1], C.shape[0]
        D = np.zeros((p, m)) if self.D is None else np.asarray(self.D, dtype=float).reshape(p, m)
        for label, X in (("A", A), ("B", B), ("C", C), ("D", D)):
            if not np.all(np.isfinite(X)):
                raise ModelError(f"{label} must have finite entries")
            X.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "state_names", _names(self.state_names, n, "x", "state_names"))
        object.__setattr__(self, "input_names", _names(self.input_names, m, "u", "input_names"))
        object.__setattr__(self, "output_names", _names(self.output_names, p, "y", "output_names"))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def n_out(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``A``, sorted by real part, then imaginary part."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.lexsort((ev.imag, ev.real))]

    def to_statespace(self) -> Any:
        """Return the system as a :class:`control.StateSpace` (python-control).

        Raises
        ------
        ImportError
            If python-control is not installed.
        """
        try:
            import control
        except ImportError as exc:
            raise ImportError(
                "LinearSystem.to_statespace() needs python-control; install it with "
                "`pip install control` (or the extra `servofunnel[control]`)"
            ) from exc
        return control.ss(
            self.A,
            self.B,
            self.C,
            self.D,
            states=list(self.state_names),
            inputs=list(self.input_names),
            outputs=list(self.output_names),
        )

    def reduce(
        self, W, state_names: Sequence[str] | None = None, tol: float = 1e-9
    ) -> LinearSystem:
        """Restrict the system to the coordinates ``z = W x``.

        Exact when the kernel of ``W`` is invariant under ``A`` and lies in the kernel of
        ``C`` (e.g. a rigid-body mode of a free chain that the output does not see):
        then ``z' = W A V z + W B u``, ``y = C V z + D u`` for any right inverse ``V`` of
        ``W``; the Moore-Penrose inverse is used.

        Parameters
        ----------
        W : array_like, shape (k, n)
            Full-row-rank map from the states to the reduced coordinates.
        state_names : sequence of str, optional
            Names of the reduced coordinates.
        tol : float
            Relative tolerance of the invariance checks.

        Raises
        ------
        ModelError
            If ``W`` has the wrong shape or rank, or its kernel is not ``A``-invariant or
            not in the kernel of ``C``.
        """
        W = np.atleast_2d(np.asarray(W, dtype=float))
        if W.ndim != 2 or W.shape[1] != self.n or W.shape[0] > self.n:
            raise ModelError(f"W must have shape (k, {self.n}) with k <= {self.n}, got {W.shape}")
        if np.linalg.matrix_rank(W) != W.shape[0]:
            raise ModelError("W must have full row rank")
        V = np.linalg.pinv(W)
        K = np.eye(self.n) - V @ W  # projector onto ker W
        scale = max(1.0, float(np.max(np.abs(self.A))))
        if np.max(np.abs(W @ self.A @ K), initial=0.0) > tol * scale:
            raise ModelError(
                "reduce: the kernel of W is not invariant under A (reduction not exact)"
            )
        cscale = max(1.0, float(np.max(np.abs(self.C), initial=0.0)))
        if np.max(np.abs(self.C @ K), initial=0.0) > tol * cscale:
            raise ModelError("reduce: the output C sees the kernel of W (reduction not exact)")
        A = W @ self.A @ V
        A[np.abs(A) < 1e-14 * scale] = 0.0
        C = self.C @ V
        C[np.abs(C) < 1e-14 * cscale] = 0.0
        return LinearSystem(
            A,
            W @ self.B,
            C,
            self.D,
            state_names=state_names,
            input_names=self.input_names,
            output_names=self.output_names,
        )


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
            [ca.jacobian(xdot, x), ca.jacobian(xdot, s.u), ca.jacobian(self.h, x),
             ca.jacobian(self.h, s.u)],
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
        """Build a model from sympy expressions.

        The expressions are translated to CasADi ``SX`` by
        :func:`servofunnel.core.sympy_input.sympy_to_casadi` (``+ * / **``, trigonometric,
        hyperbolic, ``exp``, ``log``, ``sqrt``, ``Abs``, ``sign``, ``atan2``, ``Min``,
        ``Max``, ``Heaviside``, ``Piecewise``).

        Parameters
        ----------
        q, v, u : sequence of sympy symbols
            Coordinates, velocities and inputs: plain ``Symbol`` s or
            ``sympy.physics.mechanics.dynamicsymbols`` (``q(t)``); a velocity may be given
            as ``q(t).diff(t)``. Wherever ``q_i(t).diff(t)`` appears in an expression it is
            read as ``v_i``.
        M, f, B, h : sympy Matrix, expression or nested list
            Mass matrix (n, n), forces (n,), input matrix (n, m), outputs (p,).
        params : mapping or sequence of pairs, optional
            Parameter symbols with their default values.
        **kw
            Passed on to :class:`MultibodyModel` (``q0``, ``v0``, ``name``,
            ``input_names``, ``output_names``, ``coordinate_names``). Coordinate and
            input names default to the sympy names.

        Returns
        -------
        MultibodyModel

        Raises
        ------
        ModelError
            On a symbol or function that is neither coordinate, velocity, input nor
            parameter (the error names it), on an unsupported sympy function, and on
            every inconsistency the constructor detects.
        """
        import sympy

        from servofunnel.core.sympy_input import casadi_symbols, symbol_name, sympy_to_casadi

        q, v, u = list(q), list(v), list(u)
        if len(v) != len(q):
            raise _shape_error("v", (len(v), 1), (len(q), 1))
        if isinstance(params, Mapping):
            pairs = list(params.items())
        else:
            pairs = list(params or [])
        for i, item in enumerate(pairs):
            if not (isinstance(item, tuple) and len(item) == 2):
                raise ModelError(f"params[{i}] must be a pair (sympy symbol, value)")
        p_sym = [s for s, _ in pairs]
        sx, table = casadi_symbols([*q, *v, *u, *p_sym])
        n, m = len(q), len(u)
        q_sx = ca.vertcat(*sx[:n]) if n else ca.SX(0, 1)
        v_sx = ca.vertcat(*sx[n : 2 * n]) if n else ca.SX(0, 1)
        u_sx = ca.vertcat(*sx[2 * n : 2 * n + m]) if m else ca.SX(0, 1)
        p_sx = sx[2 * n + m :]
        # q_i(t)' means v_i wherever it appears
        for qi, vi in zip(q, sx[n : 2 * n]):
            if isinstance(qi, sympy.core.function.AppliedUndef) and len(qi.args) == 1:
                d = sympy.Derivative(qi, qi.args[0])
                table.setdefault(d, vi)
        conv = {
            label: sympy_to_casadi(expr, table, label=label)
            for label, expr in (("M", M), ("f", f), ("B", B), ("h", h))
        }
        kw.setdefault("coordinate_names", [symbol_name(s) for s in q])
        kw.setdefault("input_names", [symbol_name(s) for s in u])
        return cls(
            q_sx,
            v_sx,
            u_sx,
            conv["M"],
            conv["f"],
            conv["B"],
            conv["h"],
            params=[(ps, float(val)) for ps, (_, val) in zip(p_sx, pairs)],
            **kw,
        )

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

        ``M = kane.mass_matrix``, ``B = d(kane.forcing)/d(inputs)`` and
        ``f = kane.forcing`` with the inputs set to zero; the generalised speeds are the
        velocities, so the kinematic differential equations must be ``q' = u``.

        Parameters
        ----------
        kane : sympy.physics.mechanics.KanesMethod or System
            With the equations formed (``kanes_equations`` / ``form_eoms`` called).
        inputs : sequence of sympy symbols
            Input symbols (``Symbol`` or dynamicsymbols) appearing linearly in the
            forcing.
        outputs : sequence of sympy expressions
            Outputs in terms of ``q``, the speeds ``u`` (or ``q'``) and parameters.
        params : mapping or sequence of pairs, optional
            Parameter symbols with their default values.
        **kw
            Passed on to :class:`MultibodyModel`.

        Returns
        -------
        MultibodyModel

        Raises
        ------
        ModelError
            If the equations are not formed, the kinematic differential equations are not
            ``q' = u``, the forcing is not affine in the inputs, or the translation or
            the constructor fails.
        """
        import sympy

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
        for qi, ui in zip(q, speeds):
            qd = qi.diff(*qi.args) if qi.args else None
            if qd is None or qd not in kdd or sympy.simplify(kdd[qd] - ui) != 0:
                raise ModelError(
                    f"from_kane: the kinematic differential equations must be q' = u; "
                    f"got {qi}' = {kdd.get(qd)} instead of {ui}"
                )
        inputs = list(inputs)
        forcing = sympy.Matrix(forcing)
        B = forcing.jacobian(inputs) if inputs else sympy.zeros(len(q), 0)
        if inputs and any(e.has(*inputs) for e in B):
            raise ModelError("from_kane: the forcing must be affine in the inputs")
        f = forcing.subs(dict.fromkeys(inputs, 0))
        return cls.from_sympy(q, speeds, inputs, M, f, B, list(outputs), params=params, **kw)

    def __repr__(self) -> str:
        return (
            f"MultibodyModel({self.name!r}, n={self.n}, m={self.m}, outputs={self.n_out}, "
            f"params={list(self.param_names)})"
        )
