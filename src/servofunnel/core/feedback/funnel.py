"""Funnel functions ``psi(t)``: the prescribed, time-varying bound on the tracking error.

The funnel controller keeps ``||e(t)|| < psi(t)``; the theory asks for
``psi`` bounded, Lipschitz, with ``inf psi > 0``. Like references, funnel functions have a
numpy face (``psi(t)``, ``psi.derivative(t, order)``) and a symbolic face
(``psi.symbolic(t)``, a CasADi ``SX`` expression, or ``None`` for user callables, which
then take the slow path in compiled code: values computed in numpy and passed in).

The paper's funnel is ``psi(t) = s exp(-q t) + c`` (:class:`ExponentialFunnel`) with the
the paper's parameter sets in :data:`PAPER_FUNNELS` (:func:`paper_funnel`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from servofunnel.core.controller import FunnelError
from servofunnel.core.reference import _as_times
from servofunnel.errors import finite_number

__all__ = [
    "PAPER_FUNNELS",
    "CallableFunnel",
    "ConstantFunnel",
    "ExponentialFunnel",
    "Funnel",
    "FunnelError",
    "paper_funnel",
]


def _real(value, name: str) -> float:
    return finite_number(value, name, FunnelError)


def _times(t) -> tuple[np.ndarray, bool]:
    return _as_times(t, FunnelError)


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or order < 0:
        raise FunnelError(f"order must be an integer >= 0, got {order!r}")
    return int(order)


class Funnel(ABC):
    """A funnel function ``psi: [0, inf) -> (0, inf)``.

    Attributes
    ----------
    inf : float or None
        ``inf_{t >= 0} psi(t)`` (> 0), or ``None`` when unknown (user callables).
    sup : float or None
        ``sup_{t >= 0} psi(t)``, or ``None`` when unknown.
    """

    inf: float | None
    sup: float | None

    def __call__(self, t):
        """Return ``psi(t)``.

        Parameters
        ----------
        t : float or array_like of shape (N,)
            Time instant(s) in seconds.

        Returns
        -------
        float or numpy.ndarray
            A float for scalar ``t``, an array ``(N,)`` otherwise.
        """
        return self.derivative(t, 0)

    def derivative(self, t, order: int = 1):
        """Return the ``order``-th time derivative of ``psi`` at ``t``.

        Parameters
        ----------
        t : float or array_like of shape (N,)
            Time instant(s) in seconds.
        order : int
            Derivative order (0 gives ``psi`` itself).

        Returns
        -------
        float or numpy.ndarray
            A float for scalar ``t``, an array ``(N,)`` otherwise.
        """
        order = _check_order(order)
        times, scalar = _times(t)
        out = self._evaluate(times, order)
        return float(out[0]) if scalar else out

    def symbolic(self, t: ca.SX) -> ca.SX | None:
        """Return ``psi(t)`` as a scalar CasADi expression, or ``None`` if unavailable.

        Parameters
        ----------
        t : casadi.SX
            Scalar time symbol (or expression).
        """
        return None

    @abstractmethod
    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        """Return the ``order``-th derivative at the times ``t (N,)`` as ``(N,)``."""


class ExponentialFunnel(Funnel):
    """The paper's funnel ``psi(t) = s exp(-q t) + c``.

    Parameters
    ----------
    s : float
        Initial excess width, ``s >= 0`` (``psi(0) = s + c``).
    q : float
        Decay rate in 1/s, ``q >= 0``.
    c : float
        Asymptotic width, ``c > 0`` (``inf psi = c`` when ``s > 0`` and ``q > 0``).
    """

    def __init__(self, s: float, q: float, c: float):
        self.s = _real(s, "funnel.s")
        self.q = _real(q, "funnel.q")
        self.c = _real(c, "funnel.c")
        if self.s < 0:
            raise FunnelError(f"funnel.s must be >= 0, got {self.s:g}")
        if self.q < 0:
            raise FunnelError(f"funnel.q must be >= 0, got {self.q:g}")
        if not self.c > 0:
            raise FunnelError(f"funnel.c must be > 0, got {self.c:g}")
        self.sup = self.s + self.c
        self.inf = self.c if self.q > 0 else self.s + self.c

    def __repr__(self) -> str:
        return f"ExponentialFunnel(s={self.s!r}, q={self.q!r}, c={self.c!r})"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        decay = self.s * (-self.q) ** order * np.exp(-self.q * t)
        return decay + self.c if order == 0 else decay

    def symbolic(self, t: ca.SX) -> ca.SX:
        """Return ``psi(t) = s exp(-q t) + c`` as a scalar CasADi expression.

        Parameters
        ----------
        t : casadi.SX
            Scalar time symbol (or expression), in seconds.
        """
        return self.s * ca.exp(-self.q * ca.SX(t)) + self.c


class ConstantFunnel(Funnel):
    """A constant funnel ``psi(t) = c``.

    Parameters
    ----------
    c : float
        The width, ``c > 0``.
    """

    def __init__(self, c: float):
        self.c = _real(c, "funnel.c")
        if not self.c > 0:
            raise FunnelError(f"funnel.c must be > 0, got {self.c:g}")
        self.inf = self.sup = self.c

    def __repr__(self) -> str:
        return f"ConstantFunnel(c={self.c!r})"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        return np.full(t.shape, self.c if order == 0 else 0.0)

    def symbolic(self, t: ca.SX) -> ca.SX:
        """Return the constant ``psi(t) = c`` as a CasADi expression.

        Parameters
        ----------
        t : casadi.SX
            Scalar time symbol (or expression), in seconds; unused since ``psi`` is
            constant.
        """
        return ca.SX(self.c)


class CallableFunnel(Funnel):
    """A funnel given by a user callable (numpy only, no symbolic form).

    Parameters
    ----------
    fn : callable
        ``fn(t) -> float`` for scalar ``t``; with ``vectorized=True`` ``fn(t)`` for an array
        ``t (N,)`` returns ``(N,)``.
    inf : float, optional
        A known lower bound ``inf psi > 0``; values below it are rejected.
    sup : float, optional
        A known upper bound ``sup psi >= inf``.
    derivatives : sequence of callable, optional
        ``derivatives[k - 1]`` is ``d^k psi / dt^k``, same calling convention as ``fn``.
    vectorized : bool
        Whether the callables accept arrays of times.

    Notes
    -----
    Every evaluation checks that the values are finite and ``> 0`` (and ``>= inf`` when
    given) and raises :class:`FunnelError` naming the first offending time otherwise; so
    a bad funnel is caught on the sampling grid before a simulation, or at the step where
    it goes wrong in a real-time loop. :meth:`symbolic` returns ``None`` (slow path).
    """

    def __init__(
        self,
        fn: Callable,
        inf: float | None = None,
        *,
        sup: float | None = None,
        derivatives: Sequence[Callable] | None = None,
        vectorized: bool = False,
    ):
        if not callable(fn):
            raise FunnelError(f"CallableFunnel.fn must be callable, got {fn!r}")
        self.inf = None if inf is None else _real(inf, "funnel.inf")
        if self.inf is not None and not self.inf > 0:
            raise FunnelError(f"funnel.inf must be > 0, got {self.inf:g}")
        self.sup = None if sup is None else _real(sup, "funnel.sup")
        if self.sup is not None and self.inf is not None and self.sup < self.inf:
            raise FunnelError(f"funnel.sup must be >= inf = {self.inf:g}, got {self.sup:g}")
        derivs = list(derivatives or [])
        for k, d in enumerate(derivs):
            if not callable(d):
                raise FunnelError(f"CallableFunnel.derivatives[{k}] must be callable, got {d!r}")
        self._fns = [fn, *derivs]
        self.vectorized = bool(vectorized)

    def __repr__(self) -> str:
        return f"CallableFunnel(inf={self.inf!r}, sup={self.sup!r})"

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        if order >= len(self._fns):
            raise FunnelError(
                f"CallableFunnel: derivative of order {order} requested, but only orders "
                f"0..{len(self._fns) - 1} were supplied (pass derivatives=[...])"
            )
        fn = self._fns[order]
        who = "fn" if order == 0 else f"derivatives[{order - 1}]"
        if self.vectorized:
            out = np.asarray(fn(t), dtype=float).reshape(-1)
            if out.shape != t.shape:
                raise FunnelError(
                    f"CallableFunnel.{who} (vectorized) must return shape {t.shape}, got "
                    f"{np.shape(out)}"
                )
        else:
            out = np.empty(t.shape)
            for i, ti in enumerate(t):
                v = np.asarray(fn(float(ti)), dtype=float)
                if v.size != 1:
                    raise FunnelError(
                        f"CallableFunnel.{who} must return one value per time, got shape "
                        f"{v.shape} at t={ti:g}"
                    )
                out[i] = v.reshape(())
        bad = ~np.isfinite(out)
        if order == 0:
            if self.inf is None:
                bad |= out <= 0.0
            else:
                bad |= out < self.inf
        if bad.any():
            i = int(np.argmax(bad))
            if order == 0:
                rule = "> 0" if self.inf is None else f">= inf = {self.inf:g}"
                raise FunnelError(
                    f"CallableFunnel: psi(t) must be finite and {rule}, got {out[i]:g} at "
                    f"t={t[i]:g}"
                )
            raise FunnelError(
                f"CallableFunnel.{who} returned a non-finite value {out[i]:g} at t={t[i]:g}"
            )
        return out


#: The paper's funnel parameter sets ``(s, q, c)``; ``P_fb6`` is the
#: aggressive one that went unstable in feedback-only operation.
PAPER_FUNNELS: dict[str, tuple[float, float, float]] = {
    "P_fb1": (5.0, 0.1, 0.3),
    "P_fb2": (1.0, 0.1, 0.5),
    "P_fb3": (3.0, 0.1, 0.5),
    "P_fb4": (5.0, 0.1, 0.5),
    "P_fb5": (8.0, 0.1, 0.5),
    "P_fb6": (5.0, 0.3, 0.3),
}


def paper_funnel(name: str) -> ExponentialFunnel:
    """Return the paper's funnel for the parameter set ``name`` (``"P_fb1"`` .. ``"P_fb6"``).

    Parameters
    ----------
    name : str
        A key of :data:`PAPER_FUNNELS`.

    Raises
    ------
    FunnelError
        For an unknown name (the message lists the known ones).
    """
    try:
        s, q, c = PAPER_FUNNELS[name]
    except (KeyError, TypeError):
        raise FunnelError(
            f"unknown funnel parameter set {name!r}; known: {', '.join(PAPER_FUNNELS)}"
        ) from None
    return ExponentialFunnel(s, q, c)
