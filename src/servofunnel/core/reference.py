"""Reference trajectories ``y_ref(t)`` and their exact time derivatives.

One job: references with exact derivatives of every order, each kind on both faces (numpy
and symbolic); the kinds (polynomial transition, constant, sine, multisine, chirp, spline,
sum, callable) share one base and are kept side by side on purpose.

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

The paper's reference is :func:`paper_reference`: a transition from 0 to ``4 pi`` rad/s
over ``[0, 10]`` s along the degree-15 polynomial whose first seven derivatives vanish at
both ends (:class:`PolynomialTransition` with ``smoothness=7``).

Besides polynomials, :class:`MultisineReference` (sum of sines; :class:`SineReference` is one
line), :class:`ChirpReference` (linear frequency sweep) and :class:`SplineReference` (a smooth
spline through given points) have exact derivatives of every order on both faces, so
controllers that track them keep the compiled fast path; they are also the excitation
signals of system identification (:mod:`servofunnel.ident`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from math import comb, factorial

import casadi as ca
import numpy as np

from servofunnel.errors import finite_number

__all__ = [
    "ANY_ORDER",
    "CallableReference",
    "ChirpReference",
    "ConstantReference",
    "MultisineReference",
    "PolynomialTransition",
    "Reference",
    "ReferenceValueError",
    "SineReference",
    "SplineReference",
    "SumReference",
    "paper_reference",
    "schroeder_phases",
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
    return finite_number(value, name, ReferenceValueError)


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
# Polynomial transition (the paper's reference)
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


# ---------------------------------------------------------------------------------------
# Excitation signals: multisine, chirp, spline
# ---------------------------------------------------------------------------------------


def schroeder_phases(lines: int) -> np.ndarray:
    """Schroeder's phases ``phi_k = -pi k (k - 1) / K`` for ``K`` equal-amplitude lines.

    They keep the crest factor (peak over rms) of a flat multisine low, so an excitation
    stays inside an actuator's range with the most power per line.

    Parameters
    ----------
    lines : int
        Number of lines ``K >= 1``.

    Returns
    -------
    numpy.ndarray
        ``(K,)`` phases in rad.
    """
    if isinstance(lines, bool) or not isinstance(lines, int | np.integer) or lines < 1:
        raise ReferenceValueError(f"schroeder_phases: lines must be an integer >= 1, got {lines!r}")
    k = np.arange(1, int(lines) + 1, dtype=float)
    return -np.pi * k * (k - 1.0) / float(lines)


def _line_table(values, name: str, lines: int, m: int | None) -> np.ndarray:
    """``values`` as a ``(K, m)`` table (a scalar or ``(K,)`` is broadcast)."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0:
        arr = np.full((lines, m or 1), float(arr))
    elif arr.ndim == 1:
        if arr.size != lines:
            raise ReferenceValueError(
                f"{name} must have {lines} entries (one per line), got {arr.size}"
            )
        arr = np.repeat(arr[:, None], m or 1, axis=1)
    elif arr.ndim != 2 or arr.shape[0] != lines or (m is not None and arr.shape[1] != m):
        raise ReferenceValueError(
            f"{name} must have shape ({lines},) or ({lines}, m), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ReferenceValueError(f"{name} must be finite")
    return arr


class MultisineReference(Reference):
    """A sum of sines ``y(t) = offset + sum_k A_k sin(2 pi f_k t + phi_k)``.

    Parameters
    ----------
    amplitudes : array_like, shape (K,) or (K, m)
        Amplitude of each line (per output for ``(K, m)``).
    frequencies_hz : array_like, shape (K,)
        Frequencies in Hz (finite, > 0).
    phases : array_like, shape (K,) or (K, m), optional
        Phases in rad (default :func:`schroeder_phases`).
    offset : float or array_like of shape (m,)
        Constant added (default 0).

    Notes
    -----
    Exact derivatives of every order: ``d^n/dt^n sin(w t + phi) = w^n sin(w t + phi + n pi/2)``,
    on the numpy and the symbolic face.
    """

    max_order = ANY_ORDER

    def __init__(self, amplitudes, frequencies_hz, phases=None, offset=0.0):
        f = _as_vector(frequencies_hz, "MultisineReference.frequencies_hz")
        if np.any(f <= 0):
            raise ReferenceValueError(
                f"MultisineReference.frequencies_hz must be > 0 Hz, got {f.tolist()}"
            )
        lines = int(f.size)
        a_in = np.asarray(amplitudes, dtype=float)
        m = int(a_in.shape[1]) if a_in.ndim == 2 else None
        off = _as_vector(offset, "MultisineReference.offset")
        if m is None and off.size > 1:
            m = int(off.size)
        amp = _line_table(amplitudes, "MultisineReference.amplitudes", lines, m)
        m = amp.shape[1]
        ph = _line_table(
            schroeder_phases(lines) if phases is None else phases,
            "MultisineReference.phases",
            lines,
            m,
        )
        if off.size == 1:
            off = np.full(m, off[0])
        elif off.size != m:
            raise ReferenceValueError(
                f"MultisineReference.offset must have {m} entries, got {off.size}"
            )
        self.frequencies_hz = f
        self.omega = 2.0 * np.pi * f
        self.amplitudes = amp
        self.phases = ph
        self.offset = off
        self.m = m

    @classmethod
    def schroeder(
        cls,
        f_min: float,
        f_max: float,
        lines: int,
        amplitude: float,
        *,
        spacing: str = "log",
        offset: float = 0.0,
        period: float | None = None,
    ) -> MultisineReference:
        """A flat multisine with Schroeder phases between ``f_min`` and ``f_max``.

        Parameters
        ----------
        f_min, f_max : float
            Lowest and highest line in Hz, ``0 < f_min <= f_max``.
        lines : int
            Number of lines (>= 1).
        amplitude : float
            Amplitude of every line.
        spacing : {"log", "linear"}
            Spacing of the lines.
        offset : float
            Constant added.
        period : float, optional
            If given (s), every line is rounded to a multiple of ``1 / period`` (duplicates
            removed), so the signal is periodic with that period (no leakage over a record
            of that length).
        """
        f_min = _check_real(f_min, "MultisineReference.f_min")
        f_max = _check_real(f_max, "MultisineReference.f_max")
        if not 0 < f_min <= f_max:
            raise ReferenceValueError(
                f"MultisineReference: need 0 < f_min <= f_max, got f_min={f_min:g}, f_max={f_max:g}"
            )
        if spacing not in ("log", "linear"):
            raise ReferenceValueError(
                f"MultisineReference.spacing must be 'log' or 'linear', got {spacing!r}"
            )
        if isinstance(lines, bool) or not isinstance(lines, int | np.integer) or lines < 1:
            raise ReferenceValueError(
                f"MultisineReference.lines must be an integer >= 1, got {lines!r}"
            )
        if spacing == "log":
            f = np.geomspace(f_min, f_max, int(lines))
        else:
            f = np.linspace(f_min, f_max, int(lines))
        if period is not None:
            period = _check_real(period, "MultisineReference.period")
            if period <= 0:
                raise ReferenceValueError(
                    f"MultisineReference.period must be > 0 s, got {period:g}"
                )
            f = np.unique(np.maximum(np.round(f * period), 1.0)) / period
        return cls(np.full(f.size, float(amplitude)), f, schroeder_phases(int(f.size)), offset)

    def __repr__(self) -> str:
        return (
            f"MultisineReference(lines={self.frequencies_hz.size}, "
            f"f=[{self.frequencies_hz.min():g}, {self.frequencies_hz.max():g}] Hz, m={self.m})"
        )

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        w = self.omega
        arg = t[:, None] * w[None, :]  # (N, K)
        out = np.zeros((t.size, self.m))
        scale = w ** float(order) if order else np.ones_like(w)
        shift = (order % 4) * (np.pi / 2.0)
        for j in range(self.m):
            out[:, j] = np.sin(arg + self.phases[:, j] + shift) @ (self.amplitudes[:, j] * scale)
        if order == 0:
            out += self.offset
        return out

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX:
        shift = (order % 4) * (np.pi / 2.0)
        rows = []
        for j in range(self.m):
            acc = ca.SX(float(self.offset[j]) if order == 0 else 0.0)
            for k, w in enumerate(self.omega):
                c = float(self.amplitudes[k, j] * w**order)
                acc = acc + c * ca.sin(float(w) * t + float(self.phases[k, j] + shift))
            rows.append(acc)
        return ca.vertcat(*rows)


class SineReference(MultisineReference):
    """One sine ``y(t) = offset + amplitude sin(2 pi f t + phase)`` (exact derivatives).

    Parameters
    ----------
    amplitude : float or array_like of shape (m,)
        Amplitude (per output).
    frequency_hz : float
        Frequency in Hz (> 0).
    phase : float or array_like of shape (m,)
        Phase in rad (default 0).
    offset : float or array_like of shape (m,)
        Constant added (default 0).
    """

    def __init__(self, amplitude, frequency_hz: float, phase=0.0, offset=0.0):
        a = np.atleast_1d(np.asarray(amplitude, dtype=float))
        ph = np.atleast_1d(np.asarray(phase, dtype=float))
        m = max(a.size, ph.size, np.atleast_1d(offset).size)
        super().__init__(
            np.broadcast_to(a, (m,)).reshape(1, m),
            [_check_real(frequency_hz, "SineReference.frequency_hz")],
            np.broadcast_to(ph, (m,)).reshape(1, m),
            offset,
        )

    def __repr__(self) -> str:
        a = self.amplitudes[0]
        amp = a.tolist() if self.m > 1 else float(a[0])
        return f"SineReference({amp!r}, {self.frequencies_hz[0]:g})"


class ChirpReference(Reference):
    """A linear chirp ``offset + A sin(2 pi (f0 tau + (f1 - f0) tau^2 / (2 T)))``, ``tau = t - t0``.

    Active on ``[t0, t0 + T]`` (``T = duration``); before and after, the reference is
    ``offset`` (all derivatives zero). The value is continuous at ``t0`` (``sin 0 = 0``);
    derivatives jump there and at the end.

    Parameters
    ----------
    amplitude : float
        Amplitude ``A``.
    f0, f1 : float
        Start and end frequency in Hz (>= 0, not both 0).
    duration : float
        Sweep length ``T`` in s (> 0).
    t0 : float
        Start of the sweep in s.
    offset : float
        Constant added.

    Notes
    -----
    Exact derivatives of every order: ``y^(n) = A Im(exp(i phi) P_n(tau))`` with the complex
    polynomials ``P_0 = 1``, ``P_{n+1} = P_n' + i phi' P_n`` (``phi'`` is linear in ``tau``),
    evaluated with the same coefficients in numpy and CasADi.
    """

    max_order = ANY_ORDER
    m = 1

    def __init__(
        self,
        amplitude: float,
        f0: float,
        f1: float,
        duration: float,
        t0: float = 0.0,
        offset: float = 0.0,
    ):
        self.amplitude = _check_real(amplitude, "ChirpReference.amplitude")
        self.f0 = _check_real(f0, "ChirpReference.f0")
        self.f1 = _check_real(f1, "ChirpReference.f1")
        if self.f0 < 0 or self.f1 < 0 or (self.f0 == 0 and self.f1 == 0):
            raise ReferenceValueError(
                f"ChirpReference: f0, f1 must be >= 0 Hz and not both 0, got "
                f"{self.f0:g}, {self.f1:g}"
            )
        self.duration = _check_real(duration, "ChirpReference.duration")
        if self.duration <= 0:
            raise ReferenceValueError(
                f"ChirpReference.duration must be > 0 s, got {self.duration:g}"
            )
        self.t0 = _check_real(t0, "ChirpReference.t0")
        self.offset = _check_real(offset, "ChirpReference.offset")
        # phase phi(tau) = a1 tau + a2 tau^2
        self._a1 = 2.0 * np.pi * self.f0
        self._a2 = np.pi * (self.f1 - self.f0) / self.duration
        self._polys: list[np.ndarray] = [np.array([1.0 + 0.0j])]

    def __repr__(self) -> str:
        return (
            f"ChirpReference({self.amplitude!r}, f0={self.f0!r}, f1={self.f1!r}, "
            f"duration={self.duration!r}, t0={self.t0!r})"
        )

    def frequency(self, t) -> np.ndarray:
        """Instantaneous frequency in Hz at ``t`` (``f0`` before, ``f1`` after the sweep).

        Parameters
        ----------
        t : float or array_like
            Time(s) in s.
        """
        tau = np.clip(np.asarray(t, dtype=float) - self.t0, 0.0, self.duration)
        return self.f0 + (self.f1 - self.f0) * tau / self.duration

    def _poly(self, order: int) -> np.ndarray:
        """Ascending complex coefficients of ``P_order(tau)``."""
        dphi = np.array([self._a1, 2.0 * self._a2])  # phi'(tau)
        while len(self._polys) <= order:
            p = self._polys[-1]
            dp = np.polynomial.polynomial.polyder(p) if p.size > 1 else np.zeros(1, complex)
            nxt = np.polynomial.polynomial.polyadd(
                dp, 1j * np.polynomial.polynomial.polymul(dphi, p)
            )
            self._polys.append(np.asarray(nxt, dtype=complex))
        return self._polys[order]

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        tau = t - self.t0
        inside = (tau >= 0.0) & (tau <= self.duration)
        phi = self._a1 * tau + self._a2 * tau * tau
        p = np.polynomial.polynomial.polyval(tau, self._poly(order))
        val = self.amplitude * (np.sin(phi) * p.real + np.cos(phi) * p.imag)
        val = np.where(inside, val, 0.0)
        if order == 0:
            val = val + self.offset
        return val[:, None]

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX:
        tau = t - self.t0
        phi = self._a1 * tau + self._a2 * tau * tau
        c = self._poly(order)
        re, im = ca.SX(float(c[-1].real)), ca.SX(float(c[-1].imag))
        for cj in reversed(c[:-1]):
            re, im = re * tau + float(cj.real), im * tau + float(cj.imag)
        val = self.amplitude * (ca.sin(phi) * re + ca.cos(phi) * im)
        inside = ca.logic_and(tau >= 0.0, tau <= self.duration)
        val = ca.if_else(inside, val, 0.0)
        return val + self.offset if order == 0 else val


class SplineReference(Reference):
    """A smooth interpolating spline through points ``(t_i, y_i)``, constant outside.

    The spline has odd degree ``2 s + 1`` (``s = smoothness``) and its first ``s``
    derivatives vanish at the first and the last point, so the reference is ``C^s``
    everywhere (``C^{2s}`` between the points) and holds ``y_0`` before ``t_0`` and
    ``y_last`` after the last point.

    Parameters
    ----------
    times : array_like, shape (P,)
        Strictly increasing, finite; ``P >= 2``.
    values : array_like, shape (P,) or (P, m)
        Values at the points.
    smoothness : int
        ``s`` in ``1..3`` (degree 3, 5, 7); default 2 (quintic: ``C^2`` at the ends,
        enough for relative degree 2 controllers, ``C^4`` inside).

    Notes
    -----
    Derivatives of every order are exact (those of the piecewise polynomial, zero above
    its degree; at a point the right piece's value is returned). The symbolic form is a
    sum over the pieces (``P - 1`` polynomials selected by comparisons), so its cost per
    evaluation grows with the number of points; at most :attr:`MAX_POINTS` are accepted.
    """

    #: largest number of points (the symbolic form costs O(points) per evaluation)
    MAX_POINTS = 400
    max_order = ANY_ORDER

    def __init__(self, times, values, smoothness: int = 2):
        from scipy.interpolate import PPoly, make_interp_spline

        t = _as_vector(times, "SplineReference.times")
        if t.size < 2 or t.size > self.MAX_POINTS:
            raise ReferenceValueError(
                f"SplineReference.times must have 2..{self.MAX_POINTS} points, got {t.size}"
            )
        if np.any(np.diff(t) <= 0):
            raise ReferenceValueError("SplineReference.times must be strictly increasing")
        v = np.asarray(values, dtype=float)
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] != t.size:
            raise ReferenceValueError(
                f"SplineReference.values must have shape ({t.size},) or ({t.size}, m), got "
                f"{np.asarray(values).shape}"
            )
        if not np.all(np.isfinite(v)):
            raise ReferenceValueError("SplineReference.values must be finite")
        if isinstance(smoothness, bool) or smoothness not in (1, 2, 3):
            raise ReferenceValueError(
                f"SplineReference.smoothness must be 1, 2 or 3, got {smoothness!r}"
            )
        s = int(smoothness)
        bc = [(j, np.zeros(v.shape[1])) for j in range(1, s + 1)]
        spl = make_interp_spline(t, v, k=2 * s + 1, bc_type=(bc, bc))
        coeffs = []
        for j in range(v.shape[1]):
            pp = PPoly.from_spline((spl.t, spl.c[:, j], spl.k), extrapolate=False)
            # keep only the pieces between the points (from_spline pads with empty ones)
            keep = np.flatnonzero(
                (pp.x[:-1] >= t[0]) & (pp.x[1:] <= t[-1]) & (pp.x[1:] > pp.x[:-1])
            )
            coeffs.append(pp.c[:, keep])
            breaks = np.append(pp.x[keep], pp.x[keep[-1] + 1])
        self.breaks = breaks
        self.coefficients = np.stack(coeffs, axis=2)  # (degree + 1, pieces, m), descending
        self.times, self.values = t, v
        self.smoothness = s
        self.degree = 2 * s + 1
        self.m = int(v.shape[1])

    def __repr__(self) -> str:
        return (
            f"SplineReference(points={self.times.size}, smoothness={self.smoothness}, m={self.m})"
        )

    def _piece_coefficients(self, order: int) -> np.ndarray:
        """Descending coefficients of the ``order``-th derivative, ``(deg+1-order, pieces, m)``."""
        c = self.coefficients
        deg = c.shape[0] - 1
        if order > deg:
            return np.zeros((1, *c.shape[1:]))
        out = c[: deg + 1 - order].copy()
        for i in range(deg + 1 - order):
            power = deg - i
            out[i] *= factorial(power) / factorial(power - order)
        return out

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        b = self.breaks
        c = self._piece_coefficients(order)
        idx = np.clip(np.searchsorted(b, t, side="right") - 1, 0, b.size - 2)
        tau = t - b[idx]
        acc = c[0][idx]
        for row in c[1:]:
            acc = acc * tau[:, None] + row[idx]
        before, after = t < b[0], t > b[-1]
        if order == 0:
            acc[before] = self.values[0]
            acc[after] = self.values[-1]
        else:
            acc[before | after] = 0.0
        return acc

    def _symbolic(self, t: ca.SX, order: int) -> ca.SX:
        b = self.breaks
        c = self._piece_coefficients(order)
        n_piece = b.size - 1
        rows = []
        for j in range(self.m):
            total = ca.SX(0.0)
            for i in range(n_piece):
                tau = t - float(b[i])
                acc = ca.SX(float(c[0, i, j]))
                for row in c[1:]:
                    acc = acc * tau + float(row[i, j])
                upper = t <= float(b[i + 1]) if i == n_piece - 1 else t < float(b[i + 1])
                total = total + ca.if_else(ca.logic_and(t >= float(b[i]), upper), acc, 0.0)
            if order == 0:
                total = ca.if_else(t < float(b[0]), float(self.values[0, j]), total)
                total = ca.if_else(t > float(b[-1]), float(self.values[-1, j]), total)
            rows.append(total)
        return ca.vertcat(*rows)
