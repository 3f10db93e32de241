"""Reference trajectories ``y_ref(t)`` and their exact time derivatives.

A :class:`Reference` has two faces:

* a numpy face, ``ref(t, order=0)``: ``t`` a scalar gives an array ``(m,)``, ``t`` an array
  ``(N,)`` gives ``(N, m)``; used before a run (exogenous data on the sampling grid) and on
  Python paths;
* a symbolic face, ``ref.symbolic(t, order=0)``: a CasADi ``SX`` column ``(m, 1)`` in the
  symbol ``t``, so that compiled kernels (the funnel controller's step, the servo-constraint
  solver) evaluate the reference in C. References built from user callables have no
  symbolic face (``symbolic`` returns ``None``); code that compiles then takes the *slow
  path*: it evaluates the reference in numpy (precomputed on the sampling grid, or per step
  from Python) and feeds the values into the kernel as inputs.

The paper's reference (SPEC section 6) is :func:`paper_reference`: a transition from 0 to
``4 pi`` rad/s over ``[0, 10]`` s along the degree-15 polynomial whose first seven
derivatives vanish at both ends (:class:`PolynomialTransition` with ``smoothness=7``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from math import comb, factorial, isfinite

import casadi as ca
import numpy as np

__all__ = [
    "ANY_ORDER",
    "CallableReference",
    "ConstantReference",
    "PolynomialTransition",
    "Reference",
    "ReferenceValueError",
    "SumReference",
    "paper_reference",
    "transition_coefficients",
]

#: ``max_order`` of references whose derivatives of every order are available exactly.
ANY_ORDER: int = 2**31 - 1

#: Highest ``smoothness`` accepted by :class:`PolynomialTransition`. The power-basis
#: coefficients grow like ``4**s``; with the symmetric evaluation used here the relative
#: error stays below about 1e-9 up to this degree (about 1e-14 for the paper's s = 7).
MAX_SMOOTHNESS: int = 12


class ReferenceValueError(ValueError):
    """A reference is defined or evaluated with invalid arguments."""


def _check_order(order: int, max_order: int, who: str) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer):
        raise ReferenceValueError(f"{who}: order must be an integer >= 0, got {order!r}")
    order = int(order)
    if order < 0:
        raise ReferenceValueError(f"{who}: order must be >= 0, got {order}")
    if order > max_order:
        raise ReferenceValueError(
            f"{who}: derivative of order {order} requested, but only orders 0..{max_order} "
            f"are available (max_order={max_order})"
        )
    return order


def _as_times(t, error: type[Exception] | None = None) -> tuple[np.ndarray, bool]:
    """Return ``t`` as a float array ``(N,)`` and whether it was a scalar.

    ``error`` is the exception type raised for a bad shape (default
    :class:`ReferenceValueError`); funnel functions pass their own.
    """
    arr = np.asarray(t, dtype=float)
    if arr.ndim == 0:
        return arr.reshape(1), True
    if arr.ndim != 1:
        raise (error or ReferenceValueError)(
            f"t must be a scalar or a 1-D array, got shape {arr.shape}"
        )
    return arr, False


def _as_vector(value, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ReferenceValueError(
            f"{name} must be a scalar or a non-empty 1-D array, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ReferenceValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _check_real(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ReferenceValueError(f"{name} must be a real number, got {value!r}") from exc
    if not isfinite(v):
        raise ReferenceValueError(f"{name} must be finite, got {v}")
    return v


class Reference(ABC):
    """A reference trajectory ``y_ref: R -> R^m`` with known time derivatives.

    Attributes
    ----------
    m : int
        Number of outputs.
    max_order : int
        Highest time derivative available exactly from the numpy face
        (:data:`ANY_ORDER` when all of them are).
    """

    m: int
    max_order: int

    def __call__(self, t, order: int = 0) -> np.ndarray:
        """Return the ``order``-th time derivative of the reference at ``t``.

        Parameters
        ----------
        t : float or array_like of shape (N,)
            Time instant(s) in seconds.
        order : int
            Derivative order, ``0 <= order <= max_order``.

        Returns
        -------
        numpy.ndarray
            Shape ``(m,)`` for scalar ``t``, ``(N, m)`` for an array ``t``.

        Raises
        ------
        ReferenceValueError
            If ``order`` is negative or above ``max_order``, or ``t`` is not 0-/1-D.
        """
        order = _check_order(order, self.max_order, type(self).__name__)
        times, scalar = _as_times(t)
        out = self._evaluate(times, order)
        return out[0] if scalar else out

    def symbolic(self, t: ca.SX, order: int = 0) -> ca.SX | None:
        """Return the ``order``-th derivative as a CasADi expression in ``t``.

        Parameters
        ----------
        t : casadi.SX
            Scalar time symbol (or expression).
        order : int
            Derivative order, ``0 <= order <= max_order``.

        Returns
        -------
        casadi.SX or None
            Column ``(m, 1)``, or ``None`` if this reference has no symbolic form (user
            callables); compiled code then uses values precomputed in numpy.
        """
        order = _check_order(order, self.max_order, type(self).__name__)
        return self._symbolic(ca.SX(t), order)

    @abstractmethod
    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        """Return the derivative of order ``order`` at the times ``t (N,)`` as ``(N, m)``."""

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX | None:
        return None


# ---------------------------------------------------------------------------------------
# Polynomial transition (SPEC section 6)
# ---------------------------------------------------------------------------------------


def transition_coefficients(smoothness: int) -> list[int]:
    """Return the integer power-basis coefficients of the transition polynomial.

    ``sigma(r) = sum_j a[j] r**j`` is the unique polynomial of degree ``2 s + 1`` with
    ``sigma(0) = 0``, ``sigma(1) = 1`` and its first ``s`` derivatives zero at both ends
    (the regularised incomplete beta function ``I_r(s + 1, s + 1)``):

    ``a[s + 1 + k] = (-1)**k * C(s + k, k) * C(2 s + 1, s - k)``, ``k = 0..s``.

    Parameters
    ----------
    smoothness : int
        ``s >= 0``, the number of vanishing derivatives at each end.

    Returns
    -------
    list of int
        ``a[0] .. a[2 s + 1]`` (exact integers).
    """
    s = _check_smoothness(smoothness)
    a = [0] * (2 * s + 2)
    for k in range(s + 1):
        a[s + 1 + k] = (-1) ** k * comb(s + k, k) * comb(2 * s + 1, s - k)
    return a


def _check_smoothness(smoothness) -> int:
    if isinstance(smoothness, bool) or not isinstance(smoothness, int | np.integer):
        raise ReferenceValueError(
            f"smoothness must be an integer in [0, {MAX_SMOOTHNESS}], got {smoothness!r}"
        )
    s = int(smoothness)
    if not 0 <= s <= MAX_SMOOTHNESS:
        raise ReferenceValueError(
            f"smoothness must be in [0, {MAX_SMOOTHNESS}] (higher degrees lose accuracy in "
            f"double precision), got {s}"
        )
    return s


class PolynomialTransition(Reference):
    """Smooth transition from ``y0`` to ``yf`` over ``[t0, tf]``, constant outside.

    ``y_ref(t) = y0 + sigma((t - t0) / (tf - t0)) * (yf - y0)`` on ``[t0, tf]``, ``y0``
    before and ``yf`` after, with ``sigma`` the polynomial of degree ``2 s + 1`` from
    :func:`transition_coefficients`. ``smoothness=7`` is the paper's degree-15 polynomial.

    Parameters
    ----------
    y0, yf : float or array_like of shape (m,)
        Initial and final values (a scalar is broadcast against the other).
    t0, tf : float
        Start and end of the transition, ``tf > t0``.
    smoothness : int
        ``s`` in ``[0, 12]``: derivatives ``1..s`` vanish at ``t0`` and ``tf``, so the
        reference is ``C^s`` on the whole line.

    Notes
    -----
    Derivatives of every order are exact (``max_order = ANY_ORDER``): on ``[t0, tf]`` they
    are the polynomial's (zero above degree ``2 s + 1``), outside they are zero. Orders
    above ``s`` jump at ``t0`` and ``tf``; at exactly ``t0`` and ``tf`` the polynomial's
    (inner) value is returned. Evaluation is Horner's scheme on ``rho = min(r, 1 - r)``
    using ``sigma(r) = 1 - sigma(1 - r)``, which keeps the power-basis cancellation small.
    """

    max_order = ANY_ORDER

    def __init__(self, y0=0.0, yf=1.0, t0: float = 0.0, tf: float = 10.0, smoothness: int = 7):
        y0v = _as_vector(y0, "PolynomialTransition.y0")
        yfv = _as_vector(yf, "PolynomialTransition.yf")
        if y0v.size != yfv.size:
            if y0v.size == 1:
                y0v = np.full(yfv.size, y0v[0])
            elif yfv.size == 1:
                yfv = np.full(y0v.size, yfv[0])
            else:
                raise ReferenceValueError(
                    f"PolynomialTransition: y0 has {y0v.size} entries but yf has {yfv.size}"
                )
        self.t0 = _check_real(t0, "PolynomialTransition.t0")
        self.tf = _check_real(tf, "PolynomialTransition.tf")
        if not self.tf > self.t0:
            raise ReferenceValueError(
                f"PolynomialTransition.tf must be > t0 = {self.t0:g}, got {self.tf:g}"
            )
        self.smoothness = _check_smoothness(smoothness)
        self.y0 = y0v
        self.yf = yfv
        self.m = int(y0v.size)
        self.coefficients = transition_coefficients(self.smoothness)
        self.degree = 2 * self.smoothness + 1

    def __repr__(self) -> str:
        y0 = float(self.y0[0]) if self.m == 1 else self.y0.tolist()
        yf = float(self.yf[0]) if self.m == 1 else self.yf.tolist()
        return (
            f"PolynomialTransition(y0={y0!r}, yf={yf!r}, t0={self.t0!r}, tf={self.tf!r}, "
            f"smoothness={self.smoothness})"
        )

    def _deriv_coefficients(self, order: int) -> list[float]:
        """Coefficients (ascending) of ``d^order sigma / d r^order``."""
        a = self.coefficients
        return [float(a[j] * (factorial(j) // factorial(j - order))) for j in range(order, len(a))]

    def sigma(self, r, order: int = 0) -> np.ndarray:
        """Evaluate the timing law ``sigma`` (or its ``order``-th derivative in ``r``).

        Parameters
        ----------
        r : float or array_like
            Normalised time; the polynomial itself is evaluated (no clamping to [0, 1]).
        order : int
            Derivative order in ``r``.

        Returns
        -------
        numpy.ndarray
            Same shape as ``r``.
        """
        order = _check_order(order, ANY_ORDER, "PolynomialTransition.sigma")
        r = np.asarray(r, dtype=float)
        if order > self.degree:
            return np.zeros_like(r)
        d = self._deriv_coefficients(order)
        low = r <= 0.5
        rho = np.where(low, r, 1.0 - r)
        acc = np.full_like(rho, d[-1])
        for c in reversed(d[:-1]):
            acc *= rho
            acc += c
        if order == 0:
            return np.where(low, acc, 1.0 - acc)
        if order % 2 == 0:  # sigma^(k)(r) = (-1)^(k+1) sigma^(k)(1 - r), k >= 1
            np.negative(acc, out=acc, where=~low)
        return acc

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        span = self.tf - self.t0
        r = (t - self.t0) / span
        inside = (t >= self.t0) & (t <= self.tf)
        scale = self.sigma(np.clip(r, 0.0, 1.0), order) / span**order
        delta = self.yf - self.y0
        if order == 0:
            frac = np.where(inside, scale, np.where(t > self.tf, 1.0, 0.0))
            return self.y0 + frac[:, None] * delta
        return np.where(inside, scale, 0.0)[:, None] * delta

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX:
        span = self.tf - self.t0
        y0 = ca.DM(self.y0)
        delta = ca.DM(self.yf - self.y0)
        if order > self.degree:
            return ca.SX.zeros(self.m, 1)
        d = self._deriv_coefficients(order)
        r = (t - self.t0) / span
        low = r <= 0.5
        rho = ca.if_else(low, r, 1.0 - r)
        acc = ca.SX(d[-1])
        for c in reversed(d[:-1]):
            acc = acc * rho + c
        if order == 0:
            sig = ca.if_else(low, acc, 1.0 - acc)
            inner = y0 + sig * delta
            return ca.if_else(t < self.t0, y0, ca.if_else(t > self.tf, ca.DM(self.yf), inner))
        if order % 2 == 0:
            acc = ca.if_else(low, acc, -acc)
        inner = (acc / span**order) * delta
        zero = ca.DM.zeros(self.m, 1)
        return ca.if_else(t < self.t0, zero, ca.if_else(t > self.tf, zero, inner))


def paper_reference() -> PolynomialTransition:
    """Return the paper's reference: 0 to ``4 pi`` rad/s over ``[0, 10]`` s, ``s = 7``."""
    return PolynomialTransition(0.0, 4.0 * np.pi, 0.0, 10.0, 7)


# ---------------------------------------------------------------------------------------
# Other references
# ---------------------------------------------------------------------------------------


class ConstantReference(Reference):
    """A constant reference ``y_ref(t) = value`` (all derivatives zero).

    Parameters
    ----------
    value : float or array_like of shape (m,)
        The constant (finite).
    """

    max_order = ANY_ORDER

    def __init__(self, value):
        self.value = _as_vector(value, "ConstantReference.value")
        self.m = int(self.value.size)

    def __repr__(self) -> str:
        v = float(self.value[0]) if self.m == 1 else self.value.tolist()
        return f"ConstantReference({v!r})"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        if order == 0:
            return np.broadcast_to(self.value, (t.size, self.m)).copy()
        return np.zeros((t.size, self.m))

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX:
        return ca.SX(ca.DM(self.value)) if order == 0 else ca.SX.zeros(self.m, 1)


class CallableReference(Reference):
    """A reference given by user callables (numpy only, no symbolic form).

    Parameters
    ----------
    fn : callable
        ``fn(t) -> array (m,)`` for a scalar ``t`` (or a float when ``m == 1``). With
        ``vectorized=True``, ``fn(t)`` for ``t`` of shape ``(N,)`` returns ``(N, m)`` (or
        ``(N,)`` when ``m == 1``).
    m : int
        Number of outputs (>= 1).
    derivatives : sequence of callable, optional
        ``derivatives[k - 1]`` is the ``k``-th time derivative, same calling convention as
        ``fn``; ``max_order = len(derivatives)``.
    vectorized : bool
        Whether the callables accept arrays of times (otherwise they are called once per
        time instant).

    Notes
    -----
    :meth:`symbolic` returns ``None``: compiled code cannot call back into Python cheaply,
    so kernels take the slow path, with the values precomputed in numpy on the sampling
    grid (simulation) or computed in Python and passed in per step (``step()``). Every
    returned value is checked for shape and finiteness.
    """

    def __init__(
        self,
        fn: Callable,
        m: int,
        derivatives: Sequence[Callable] | None = None,
        *,
        vectorized: bool = False,
    ):
        if not callable(fn):
            raise ReferenceValueError(f"CallableReference.fn must be callable, got {fn!r}")
        if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 1:
            raise ReferenceValueError(f"CallableReference.m must be an integer >= 1, got {m!r}")
        derivs = list(derivatives or [])
        for k, d in enumerate(derivs):
            if not callable(d):
                raise ReferenceValueError(
                    f"CallableReference.derivatives[{k}] must be callable, got {d!r}"
                )
        self._fns = [fn, *derivs]
        self.m = int(m)
        self.max_order = len(derivs)
        self.vectorized = bool(vectorized)

    def __repr__(self) -> str:
        return f"CallableReference(m={self.m}, max_order={self.max_order})"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        fn = self._fns[order]
        who = "fn" if order == 0 else f"derivatives[{order - 1}]"
        n, m = t.size, self.m
        if self.vectorized:
            out = np.asarray(fn(t), dtype=float)
            if m == 1 and out.shape == (n,):
                out = out.reshape(n, 1)
            if out.shape != (n, m):
                raise ReferenceValueError(
                    f"CallableReference.{who} (vectorized) must return shape ({n}, {m}) for "
                    f"{n} times, got {out.shape}"
                )
        else:
            out = np.empty((n, m))
            for i, ti in enumerate(t):
                v = np.asarray(fn(float(ti)), dtype=float)
                if v.size != m or v.ndim > 1:
                    raise ReferenceValueError(
                        f"CallableReference.{who} must return {m} value(s) per time, got shape "
                        f"{v.shape} at t={ti:g}"
                    )
                out[i] = v.reshape(m)
        bad = ~np.isfinite(out)
        if bad.any():
            i = int(np.argwhere(bad)[0, 0])
            raise ReferenceValueError(
                f"CallableReference.{who} returned a non-finite value {out[i].tolist()} at "
                f"t={t[i]:g}"
            )
        return out


class SumReference(Reference):
    """The sum of references with the same number of outputs.

    Parameters
    ----------
    *terms : Reference
        At least one; all with the same ``m``. ``max_order`` is the smallest of theirs and
        the symbolic form exists only if every term has one.
    """

    def __init__(self, *terms: Reference):
        if not terms:
            raise ReferenceValueError("SumReference needs at least one term")
        for k, r in enumerate(terms):
            if not isinstance(r, Reference):
                raise ReferenceValueError(f"SumReference term {k} must be a Reference, got {r!r}")
        ms = {r.m for r in terms}
        if len(ms) != 1:
            raise ReferenceValueError(
                f"SumReference terms must have the same m, got {[r.m for r in terms]}"
            )
        self.terms = tuple(terms)
        self.m = terms[0].m
        self.max_order = min(r.max_order for r in terms)

    def __repr__(self) -> str:
        return "SumReference(" + ", ".join(repr(r) for r in self.terms) + ")"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        out = self.terms[0]._evaluate(t, order)
        for r in self.terms[1:]:
            out = out + r._evaluate(t, order)
        return out

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX | None:
        parts = [r._symbolic(t, order) for r in self.terms]
        if any(p is None for p in parts):
            return None
        total = parts[0]
        for p in parts[1:]:
            total = total + p
        return total
