"""The controller base: a controller is its law; the base runs it, safely.

One job: the controller base (:class:`SampledController`) and the errors of a controller
step; its length is the template method's Python and compiled paths and their checks.

A controller of servofunnel is described by one symbolic sample update, its **law**

.. code-block:: text

    law(t, x, y, w, p) -> (x_next, u, log)

    t       the sample instant t_k (scalar SX)
    x       the controller's discrete state at t_k (n_x)
    y       the measurement at t_k (n_in)
    w       a dict of named exogenous signals at t_k (reference, funnel radius, ...)
    p       constant parameters (n_p), e.g. gains
    x_next  the state at t_{k+1};  u  the input held over [t_k, t_{k+1});
    log     the signals named by ``log_fields``, in that order

:class:`SampledController` turns that one law into both ways a controller runs (the
template-method pattern of scipy's ``OdeSolver.step`` -> ``_step_impl`` and Drake's
``VectorSystem``):

* :meth:`~SampledController.sample_block` -- the law as a
  :class:`~servofunnel.core.blocks.SampleBlock` that the simulator composes with a bench and
  runs in compiled code, with the exogenous signals computed on the run's grid;
* :meth:`~SampledController.reset` / :meth:`~SampledController.step` -- the law compiled once
  into a step kernel and called from Python (the real-time loop), one ctypes call per sample.
  Exogenous signals with a symbolic form (a polynomial reference, an exponential funnel) are
  evaluated inside the kernel; the others are computed in Python per step and passed in.

The base owns everything around the law, written once: argument checks of ``t`` and ``y``
(type, shape, finiteness), the kernel, its buffers and the state update, the first-sample
flag, the logged signals (:attr:`~SampledController.last`) and the policies:

Safety policy of every step
---------------------------
* ``t`` or ``y`` not a number, or ``y`` of the wrong shape: :class:`MeasurementError`
  (a :class:`~servofunnel.errors.UserError`; nothing is evaluated, no state changes).
* ``t`` or an entry of ``y`` NaN or infinite: :class:`NonFiniteMeasurement` (a
  :class:`MeasurementError`), under every ``on_boundary`` value; the state is unchanged,
  so a caller may hold its last input and continue with the next finite sample.
* a non-finite exogenous value (e.g. a user callable returned NaN) or a non-finite ``u`` or
  ``x_next`` from finite inputs: :class:`NonFiniteOutput`; the state is not advanced.
  A step therefore never returns a NaN input.
* the error variable reached its bound (the ``outside`` log entry is 1): under
  ``on_boundary="raise"`` :meth:`~SampledController.step` raises a :class:`FunnelViolation`
  (after logging the sample and advancing the state) that names the variable and its value
  (``||e||`` against ``psi`` for the paper's law, ``||w_k||`` against 1 for relative degree
  ``r``); under ``"saturate"`` it only logs ``outside = 1``. Blocks cannot raise: runners
  check the logged flag (and may call :meth:`~SampledController.violation` for the message).

A new controller subclasses :class:`SampledController` and writes its law, its signals and
its log fields, nothing else: see ``docs/add-a-controller.md``.

This module does one thing, the controller base and its step contract (the errors a step
raises are part of that contract), which is why it is longer than most.
"""

from __future__ import annotations

import ctypes
import math
import string
from abc import abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core import capi
from servofunnel.core.blocks import SampleBlock, make_block
from servofunnel.core.kernels import compile_functions
from servofunnel.core.protocols import Controller, expand_names
from servofunnel.errors import UserError, positive_number

__all__ = [
    "ON_BOUNDARY",
    "FunnelError",
    "FunnelViolation",
    "MeasurementError",
    "NonFiniteMeasurement",
    "NonFiniteOutput",
    "RelativeDegreeWarning",
    "SampledController",
    "Signal",
    "check_measurement",
    "relative_degree_mismatch",
]

_F64 = np.dtype(np.float64)

#: The accepted values of ``on_boundary`` (see the module docstring).
ON_BOUNDARY = ("raise", "saturate")

# Appended to the step kernel's translation unit: one C call per step sets t, checks that
# t, y and the runtime exogenous entries are finite (bit 4, nothing evaluated), evaluates
# the law, checks u and x_next (bit 2, state kept), commits x <- x_next and returns the
# ``outside`` flag (bit 1); -1 on an evaluation error.
_FAST_C = string.Template(
    """
int ${NAME}_fast(void** ctx, double t) {
  const casadi_real** arg = (const casadi_real**)ctx[0];
  casadi_real** res = (casadi_real**)ctx[1];
  casadi_int i;
  int flags = 0;
  if (!isfinite(t)) return 4;
  for (i = 0; i < $NY; ++i) if (!isfinite(arg[2][i])) return 4;
  for (i = 0; i < $NW; ++i) if (!isfinite(arg[3][i])) return 8;
  ((casadi_real*)arg[0])[0] = t;
  if ($NAME(arg, res, (casadi_int*)ctx[2], (casadi_real*)ctx[3], 0)) return -1;
  for (i = 0; i < $NU; ++i) if (!isfinite(res[1][i])) flags = 2;
  for (i = 0; i < $NX; ++i) if (!isfinite(res[0][i])) flags = 2;
  if (flags) return flags;
  for (i = 0; i < $NX; ++i) ((casadi_real*)arg[1])[i] = res[0][i];
  if ($OUTSIDE >= 0 && res[2][$OUTSIDE] != 0.0) flags |= 1;
  return flags;
}
"""
)


class FunnelError(UserError):
    """A controller or funnel function is defined with invalid parameters or takes invalid values.

    The message names the argument and the accepted range.
    """


class MeasurementError(UserError):
    """A measurement (or sample time) given to a controller's ``step`` is not usable.

    Parameters
    ----------
    message : str
        One line naming the controller, the argument and what was expected.
    t : float or None
        The sample time (when it is a number).
    values : numpy.ndarray or None
        The measurement as received (when it converts to numbers).
    """

    def __init__(self, message: str, t: float | None = None, values: Any = None):
        super().__init__(message)
        self.t = t
        self.values = values


class NonFiniteMeasurement(MeasurementError):
    """``t`` or an entry of the measurement is NaN or infinite (see the module docstring)."""


class NonFiniteOutput(RuntimeError):
    """The law produced a non-finite input or state, or an exogenous value is not finite.

    Parameters
    ----------
    message : str
        One line naming the controller, ``t`` and the values.
    t : float
        The sample time.
    """

    def __init__(self, message: str, t: float):
        super().__init__(message)
        self.t = float(t)


class FunnelViolation(RuntimeError):
    """The tracking error reached or left the funnel boundary: ``||e(t)|| >= psi(t)``.

    Every funnel violation of every controller is this class or a subclass (catch it by
    type). It carries the time, the error variable that reached its bound, its value and
    the bound.

    Parameters
    ----------
    t : float
        Sample instant in seconds.
    e : numpy.ndarray
        Tracking error ``y - y_ref`` at ``t`` (copied).
    psi : float
        Funnel radius at ``t``.
    initial : bool
        Whether this is the first step of a run (the initial condition
        ``||e(0)|| < psi(0)`` that the funnel guarantee presupposes is violated).
    variable : str
        Name of the error variable that reached its bound (default ``"||e||"``).
    value : float, optional
        Its value (default ``||e||``).
    bound : float, optional
        Its bound (default ``psi``).

    Attributes
    ----------
    t, e, psi, initial, variable, value, bound
        As given; ``norm`` is ``||e||``.
    """

    def __init__(
        self,
        t: float,
        e: np.ndarray,
        psi: float,
        initial: bool = False,
        *,
        variable: str = "||e||",
        value: float | None = None,
        bound: float | None = None,
    ):
        self.t = float(t)
        self.e = np.array(e, dtype=float).reshape(-1)
        self.psi = float(psi)
        self.norm = float(np.linalg.norm(self.e))
        self.initial = bool(initial)
        self.variable = variable
        self.value = self.norm if value is None else float(value)
        self.bound = self.psi if bound is None else float(bound)
        what = (
            "initial error is not inside the funnel (the guarantee needs ||e(t0)|| < psi(t0))"
            if initial
            else "tracking error left the funnel"
        )
        e_txt = f"{self.e[0]:.6g}" if self.e.size == 1 else np.array2string(self.e, precision=6)
        super().__init__(
            f"{what}: at t={self.t:.6g} s, ||e||={self.norm:.6g} >= psi={self.psi:.6g} (e={e_txt})"
        )


class RelativeDegreeWarning(UserWarning):
    """A controller's design relative degree differs from its output's (model known)."""


def relative_degree_mismatch(controller: Any, model: Any) -> str | None:
    """Return a one-line message if ``controller`` does not fit ``model``'s relative degree.

    Parameters
    ----------
    controller : object
        A controller with a ``relative_degree`` attribute (every
        :class:`SampledController` has one).
    model : MultibodyModel
        The model whose outputs the controller tracks (``relative_degree()`` at its
        initial point).

    Returns
    -------
    str or None
        The message naming the output, both degrees and what to use instead; ``None`` when
        they match or a degree is unknown.
    """
    r = getattr(controller, "relative_degree", None)
    if r is None or model is None or not hasattr(model, "relative_degree"):
        return None
    try:
        degrees = tuple(model.relative_degree())
    except (UserError, RuntimeError, ValueError):
        return None
    names = getattr(model, "output_names", None) or [f"y{i}" for i in range(len(degrees))]
    for name, d in zip(names, degrees, strict=False):
        if d != r:
            owner = getattr(controller, "owner", type(controller).__name__)
            hint = (
                "FunnelController or SampledFunnelController"
                if d == 1
                else f"HigherOrderFunnelController(relative_degree={d})"
            )
            return (
                f"{owner} is designed for relative degree {r}, but output {name!r} of model "
                f"{getattr(model, 'name', '?')} has relative degree {d}: the funnel guarantee "
                f"does not hold (use {hint})"
            )
    return None


@dataclass(frozen=True)
class Signal:
    """One named exogenous signal of a law (a slice of the block's ``w``).

    Attributes
    ----------
    name : str
        Key of the signal in the ``w`` dict passed to the law.
    size : int
        Number of entries (>= 1).
    grid : callable
        ``grid(t_grid) -> array (N, size)``: the values on a run's sampling grid.
    symbolic : callable or None
        ``symbolic(t) -> casadi.SX (size entries) or None``: the same values as an
        expression in ``t``, evaluated inside the step kernel; ``None`` (or a callable
        returning ``None``) makes the step compute :attr:`at` in Python instead.
    at : callable or None
        ``at(t) -> array (size,)``: the value at one sample for the Python step
        (default ``grid([t])[0]``). A stateful source, such as an online feedforward
        solved one step per sample, is read here.
    fill : callable or None
        ``fill(t, out)``: the same value written into ``out`` (a view of the kernel's
        input buffer, ``(size,)``); preferred over ``at`` when given (no copies).
    """

    name: str
    size: int
    grid: Callable[[np.ndarray], np.ndarray]
    symbolic: Callable[[ca.SX], ca.SX | None] | None = None
    at: Callable[[float], Any] | None = None
    fill: Callable[[float, np.ndarray], None] | None = None

    def value(self, t: float) -> np.ndarray:
        """Return the value at ``t`` for the Python step (``at`` or ``grid``).

        Parameters
        ----------
        t : float
            The sample instant in s.
        """
        if self.at is not None:
            v = self.at(t)
            if type(v) is np.ndarray and v.shape == (self.size,):
                return v
            return np.asarray(v, dtype=float).reshape(self.size)
        return np.asarray(self.grid(np.array([t])), dtype=float).reshape(self.size)


def check_measurement(owner: str, t: Any, y: Any, n: int) -> tuple[float, np.ndarray]:
    """Return ``(t, y)`` as a float and a ``(n,)`` float array, or raise.

    Parameters
    ----------
    owner : str
        Name used in messages (e.g. ``"FunnelController.step"``).
    t : float
        The sample time.
    y : array_like
        The measurement; exactly ``n`` numbers (shape ``(n,)``, ``(n, 1)``, a list, or a
        scalar for ``n == 1``). No broadcasting: one number is not spread over ``n > 1``.
    n : int
        The number of entries expected.

    Raises
    ------
    MeasurementError
        If ``t`` or ``y`` is not numeric or ``y`` has the wrong size.
    NonFiniteMeasurement
        If ``t`` or an entry of ``y`` is NaN or infinite.
    """
    try:
        if isinstance(t, str | bytes | bool):
            raise TypeError
        tf = float(t)
    except (TypeError, ValueError):
        raise MeasurementError(f"{owner}: t must be a number (s), got {t!r}") from None
    if type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (n,):
        ya = y
    else:
        try:
            ya = np.asarray(y)
            if ya.dtype.kind not in "iuf":  # strings, booleans, objects: not a measurement
                raise TypeError
            ya = ya.astype(float)
        except (TypeError, ValueError):
            raise MeasurementError(
                f"{owner}: y must be {n} number(s), got {y!r}", tf if math.isfinite(tf) else None
            ) from None
        if ya.size != n or (ya.ndim > 1 and ya.shape[0] * ya.shape[-1] != n):
            raise MeasurementError(
                f"{owner}: y must have {n} entr{'y' if n == 1 else 'ies'}, got shape "
                f"{ya.shape} ({ya.reshape(-1)[:8].tolist()})",
                tf,
                ya,
            )
        ya = ya.reshape(n)
    if not math.isfinite(tf) or not (
        math.isfinite(ya[0]) if n == 1 else bool(np.isfinite(ya).all())
    ):
        raise NonFiniteMeasurement(
            f"{owner}: non-finite input at t={tf!r} s: y = {ya.tolist()}", tf, ya.copy()
        )
    return tf, ya


def _positive_period(dt: Any, where: str) -> float:
    return positive_number(dt, f"{where}: dt", FunnelError)


class SampledController(Controller):
    """Base of the controllers defined by a symbolic law (module docstring).

    A subclass implements :meth:`law` and :meth:`log_fields`, and overrides
    :meth:`signals`, :meth:`parameters`, :attr:`n_x`, :attr:`n_in` and
    :meth:`violation` where it needs to; the base provides :meth:`reset`,
    :meth:`step`, :attr:`last`, :meth:`exogenous` and :meth:`sample_block`.

    Parameters
    ----------
    m : int
        Number of inputs (= tracked outputs), >= 1.
    on_boundary : {"raise", "saturate"}
        Policy when the logged ``outside`` flag is set (module docstring).

    Attributes
    ----------
    m : int
        Number of inputs.
    on_boundary : str
        As given.
    dt : float or None
        Sampling period of the current run (set by :meth:`reset`).
    relative_degree : int
        Relative degree the law is designed for (1 unless a subclass says otherwise).
    """

    #: name of the sample block (a C identifier); the step kernel is ``<name>_step``
    block_name: str = "controller"
    #: whether :meth:`reset` requires ``dt`` (a law whose parameters depend on it)
    needs_dt: bool = False
    #: relative degree the law is designed for
    relative_degree: int = 1

    def __init__(self, *, m: int, on_boundary: str = "raise"):
        if not (self.block_name.isidentifier() and self.block_name.isascii()):
            raise TypeError(
                f"{self.owner}.block_name must be a C identifier, got {self.block_name!r}"
            )
        if on_boundary not in ON_BOUNDARY:
            raise FunnelError(
                f"{self.owner}.on_boundary must be one of {ON_BOUNDARY}, got {on_boundary!r}"
            )
        self.m = int(m)
        self.on_boundary = on_boundary
        self.t0 = 0.0
        self.dt: float | None = None
        self._kernel = None
        self._block_fn = None
        self._ready = False
        self._first = True
        self._names: tuple[str, ...] | None = None

    # ------------------------------------------------------------ what a law defines
    @property
    def owner(self) -> str:
        """Name used in messages (the class name)."""
        return type(self).__name__

    @property
    def n_x(self) -> int:
        """Size of the discrete state (default 0)."""
        return 0

    @property
    def n_in(self) -> int:
        """Size of the measurement (default :attr:`m`)."""
        return self.m

    @abstractmethod
    def log_fields(self) -> tuple[tuple[str, int], ...]:
        """Return the logged signals as ``(name, size)`` pairs, in the order of ``log``.

        Must contain ``("u", m)``; a field ``("outside", 1)`` drives the boundary policy.
        """

    def signals(self) -> tuple[Signal, ...]:
        """Return the exogenous signals of the law (default none)."""
        return ()

    def parameters(self, dt: float | None) -> np.ndarray:
        """Return the numeric parameter vector ``p`` for sampling period ``dt`` (default empty).

        Its size must not depend on ``dt``.

        Parameters
        ----------
        dt : float or None
            Sampling period in s (``None`` before a run for a law that does not need it).
        """
        return np.zeros(0)

    def initial_state(self, dt: float | None) -> np.ndarray:
        """Return the state ``x`` at the start of a run (default zeros).

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        return np.zeros(self.n_x)

    @abstractmethod
    def law(
        self, t: ca.SX, x: ca.SX, y: ca.SX, w: dict[str, ca.SX], p: ca.SX
    ) -> tuple[ca.SX, ca.SX, Sequence[ca.SX]]:
        """Return ``(x_next, u, log)`` of one sample, symbolically (module docstring).

        ``log`` is a sequence of expressions, one per :meth:`log_fields` entry (each of its
        size) in that order.

        Parameters
        ----------
        t : casadi.SX
            The sample instant.
        x : casadi.SX
            The state (:attr:`n_x`).
        y : casadi.SX
            The measurement (:attr:`n_in`).
        w : dict of str to casadi.SX
            The exogenous signals of :meth:`signals` by name.
        p : casadi.SX
            The parameters (:meth:`parameters`).
        """

    def violation(
        self, t: float, initial: bool = False, signals: dict[str, np.ndarray] | None = None
    ) -> FunnelViolation:
        """Return the :class:`FunnelViolation` describing a sample with ``outside = 1``.

        Parameters
        ----------
        t : float
            The sample time.
        initial : bool
            Whether it is the first sample of a run.
        signals : dict, optional
            Logged signals by base name (default :attr:`last`): ``e`` and ``psi`` here;
            a subclass may read its own (e.g. ``w_norm``).
        """
        s = self.last if signals is None else signals
        return FunnelViolation(t, s["e"], float(np.asarray(s["psi"]).reshape(-1)[0]), initial)

    def _check_period(self, dt: float | None, where: str) -> float | None:
        """Validate a sampling period (a subclass may add checks, e.g. against ``tau_max``)."""
        if dt is None:
            if self.needs_dt:
                raise _period_error(where, dt)
            return None
        return _positive_period(dt, where)

    # ------------------------------------------------------------ derived, written once
    @property
    def log_names(self) -> tuple[str, ...]:
        """Flat names of the logged signals (vectors expanded by ``expand_names``)."""
        if self._names is None:
            self._names = tuple(n for b, k in self.log_fields() for n in expand_names(b, k))
        return self._names

    def _split(self, w: ca.SX) -> dict[str, ca.SX]:
        out, i = {}, 0
        for s in self.signals():
            out[s.name] = w[i : i + s.size]
            i += s.size
        return out

    def _log_vector(self, log: Sequence[ca.SX]) -> ca.SX:
        fields = self.log_fields()
        if len(log) != len(fields):
            raise TypeError(f"{self.owner}.law returned {len(log)} log entries for {fields}")
        parts = []
        for (name, k), v in zip(fields, log, strict=True):
            v = ca.reshape(ca.SX(v), -1, 1)
            if v.numel() != k:
                raise TypeError(f"{self.owner}.law: log {name!r} has {v.numel()} entries, not {k}")
            parts.append(v)
        return ca.vertcat(*parts)

    def exogenous(self, t_grid: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Return ``w``, the signals of :meth:`signals` on ``t_grid``, as ``(N, n_w)``.

        Parameters
        ----------
        t_grid : numpy.ndarray
            Sample instants, shape ``(N,)``.
        rng : numpy.random.Generator, optional
            Unused (controllers' signals are deterministic); part of the exogenous
            signature of :class:`~servofunnel.core.blocks.SampleBlock`.
        """
        t_grid = np.asarray(t_grid, dtype=float).reshape(-1)
        out = np.empty((len(t_grid), sum(s.size for s in self.signals())))
        self._exogenous_into(t_grid, rng, out)
        return out

    def _exogenous_into(self, t_grid: np.ndarray, rng: Any, out: np.ndarray) -> None:
        """:meth:`exogenous` written into ``out`` (``(N, n_w)``, maybe a strided view)."""
        n, i = len(t_grid), 0
        for s in self.signals():
            out[:, i : i + s.size] = np.asarray(s.grid(t_grid), dtype=float).reshape(n, s.size)
            i += s.size

    def sample_block(self, dt: float) -> SampleBlock:
        """Return the law as a block: ``inp = y``, ``w`` from :meth:`exogenous`.

        The law's function does not depend on ``dt`` (what does is in
        :meth:`parameters`), so it is built once per controller, like the step kernel:
        a later call (another rate, a rebind) only recomputes ``p`` and ``x0``.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).

        Returns
        -------
        SampleBlock
            ``fn(t, x, y, w, p) -> (x_next, u, log)`` with ``p = parameters(dt)`` and
            ``x0 = initial_state(dt)``.
        """
        dt = self._check_period(dt, f"{self.owner}.sample_block")
        if dt is None:
            raise _period_error(f"{self.owner}.sample_block", dt)
        p = np.asarray(self.parameters(dt), dtype=float).reshape(-1)
        n_w = sum(s.size for s in self.signals())
        fn = getattr(self, "_block_fn", None)  # (a subclass may not call __init__ first)
        sizes = [self.n_x, self.n_in, n_w, p.size]  # what the function was built for
        if fn is None or [fn.numel_in(i) for i in (1, 2, 3, 4)] != sizes:

            def body(t, x, inp, w, pp):
                x_next, u, log = self.law(t, x, inp, self._split(w), pp)
                return x_next, u, self._log_vector(log)

            fn = make_block(
                self.block_name,
                n_x=self.n_x,
                n_in=self.n_in,
                n_w=n_w,
                n_p=p.size,
                body=body,
                log_names=self.log_names,
                exogenous=self.exogenous if n_w else None,
            ).fn
            self._block_fn = fn
        return SampleBlock(
            name=self.block_name,
            fn=fn,
            x0=np.asarray(self.initial_state(dt), dtype=float).reshape(-1),
            p=p,
            log_names=self.log_names,
            exogenous=self.exogenous if n_w else None,
            exogenous_into=self._exogenous_into if n_w else None,
        )

    # ------------------------------------------------------------ the Python step path
    def _build(self, dt: float | None) -> None:
        t = ca.SX.sym("t")
        x = ca.SX.sym("x", self.n_x)
        y = ca.SX.sym("y", self.n_in)
        p_vals = np.asarray(self.parameters(dt), dtype=float).reshape(-1)
        p = ca.SX.sym("p", p_vals.size)
        w: dict[str, ca.SX] = {}
        runtime: list[Signal] = []
        n_rt = 0
        rt_parts = []
        for s in self.signals():
            expr = s.symbolic(t) if s.symbolic is not None else None
            if expr is None:
                runtime.append(s)
                rt_parts.append((s.name, n_rt, s.size))
                n_rt += s.size
            else:
                w[s.name] = ca.reshape(ca.SX(expr), s.size, 1)
        w_rt = ca.SX.sym("w", n_rt)
        for name, i, k in rt_parts:
            w[name] = w_rt[i : i + k]
        x_next, u, log = self.law(t, x, y, w, p)
        log = self._log_vector(log)
        name = f"{self.block_name}_step"
        fn = ca.Function(
            name,
            [t, x, y, w_rt, p],
            [ca.reshape(ca.SX(x_next), -1, 1) if self.n_x else ca.SX(0, 1), u, log],
            ["t", "x", "y", "w", "p"],
            ["x_next", "u", "log"],
        )
        fields = self.log_fields()
        offsets = np.cumsum([0] + [k for _, k in fields])
        where = {b: (int(offsets[i]), int(offsets[i + 1])) for i, (b, _) in enumerate(fields)}
        outside = where["outside"][0] if "outside" in where else -1
        c_src = _FAST_C.substitute(
            NAME=name, NY=self.n_in, NW=n_rt, NU=self.m, NX=self.n_x, OUTSIDE=outside
        )
        kernel = compile_functions([fn], c_src).kernel(name)
        self._kernel = kernel
        self._runtime = tuple(runtime)
        self._t = kernel.inputs[0][0]
        self._x = kernel.inputs[1][0]
        self._y = kernel.inputs[2][0]
        self._w = kernel.inputs[3][0]
        self._p = kernel.inputs[4][0]
        self._x_next = kernel.outputs[0][0]
        self._u = kernel.outputs[1][0]
        self._log = kernel.outputs[2][0]
        self._outside = outside
        self._n1 = self.n_in == 1
        views, i = [], 0
        for sg in runtime:
            view = self._w[i : i + sg.size]
            views.append((sg.fill or _filler(sg), view))
            i += sg.size
        self._rt = tuple(views)
        self._last = {n: self._log[i : i + 1] for i, n in enumerate(self.log_names)}
        for b, k in fields:
            if k > 1:
                a, c = where[b]
                self._last[b] = self._log[a:c]
        self._set_fast(kernel.bind(f"{name}_fast", ctypes.c_double) if kernel.compiled else None)

    def _set_fast(self, fast: Any) -> None:
        """Make ``fast`` the compiled step :meth:`step` calls.

        ``fast`` is ``functools.partial(f, ctx)`` of a ctypes ``int f(void* ctx, double t)``
        (or None): kept as :attr:`_fast_c` (its addresses, for C callers and fused steps),
        called as a builtin function where the interpreter allows
        (:func:`servofunnel.core.capi.bound_step`: a third of the ctypes call's cost).
        """
        self._fast_c = fast
        self._fast = fast
        self._fast_keep = None
        self._fast_addr = None  # (function, context) addresses, for c_step
        if fast is not None:
            self._fast_addr = (ctypes.cast(fast.func, ctypes.c_void_p).value, int(fast.args[0]))
            bound = capi.bound_step(*self._fast_addr)
            if bound is not None:
                self._fast, self._fast_keep = bound

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Prepare a run starting at ``t0`` with sampling period ``dt``.

        Builds the compiled step kernel on first use (or reuses it from the cache), writes
        the parameters for ``dt`` and the initial state; the first-sample check of the
        funnel's initial condition applies to the next :meth:`step`.

        Parameters
        ----------
        t0 : float
            Start time in seconds (finite).
        dt : float or None
            Sampling period in seconds (> 0); required when the law depends on it.
        """
        try:
            t0f = float(t0)
        except (TypeError, ValueError):
            t0f = math.nan
        if not math.isfinite(t0f):
            raise MeasurementError(f"{self.owner}.reset: t0 must be a finite number, got {t0!r}")
        dt = self._check_period(dt, f"{self.owner}.reset")
        if self._kernel is None:
            self._build(dt)
        self._p[:] = np.asarray(self.parameters(dt), dtype=float).reshape(-1)
        self._x[:] = np.asarray(self.initial_state(dt), dtype=float).reshape(-1)
        self._log[:] = 0.0
        self.t0 = t0f
        self.dt = dt
        self._first = True
        self._ready = True

    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return ``u`` for ``[t, t + dt)`` from the measurement ``y`` at ``t``.

        Parameters
        ----------
        t : float
            Sample instant in s.
        y : array_like
            The measurement, :attr:`n_in` numbers.

        Returns
        -------
        numpy.ndarray
            ``u``, shape ``(m,)``: a view of the kernel's output buffer, overwritten by the
            next step (copy it to keep it).

        Raises
        ------
        MeasurementError, NonFiniteMeasurement
            On a bad ``t`` or ``y`` (nothing evaluated, state unchanged).
        NonFiniteOutput
            If the law's input or state would be non-finite (state unchanged).
        FunnelViolation
            Under ``on_boundary="raise"`` when ``outside = 1`` (after logging).
        RuntimeError
            If :meth:`reset` was never called.
        """
        if not self._ready:
            raise RuntimeError(f"{self.owner}.step called before reset()")
        ybuf = self._y
        if type(t) is float and type(y) is np.ndarray and y.dtype is _F64 and y.shape == ybuf.shape:
            ybuf[...] = y  # the common case; finiteness is checked in the kernel, or here
            if self._runtime:  # before a stateful signal (an online feedforward) advances
                if not (math.isfinite(t) and (math.isfinite(y[0]) if self._n1 else _finite(y))):
                    self._flags(t, 4)
                for fill, view in self._rt:
                    fill(t, view)
        else:
            t, ya = check_measurement(f"{self.owner}.step", t, y, self.n_in)
            ybuf[...] = ya
            for fill, view in self._rt:
                fill(t, view)
        flags = self._fast(t) if self._fast is not None else self._run_vm(t)
        if flags:
            self._flags(t, flags)
        self._first = False  # (as _finish, inline: one call less on the common path)
        return self._u

    def _finish(self, t: float, flags: int) -> np.ndarray:
        """The end of :meth:`step` after the kernel call that returned ``flags``.

        Also called by a caller that ran the compiled step itself (:meth:`c_step`), so
        that the same errors are raised and the same state is kept.

        Parameters
        ----------
        t : float
            The sample instant the kernel was called with.
        flags : int
            What the kernel returned.

        Returns
        -------
        numpy.ndarray
            ``u`` (as :meth:`step`).
        """
        if flags:
            self._flags(t, flags)
        self._first = False
        return self._u

    def c_step(self) -> tuple[int, int, int, int] | None:
        """The compiled step as raw addresses, for a caller in C (the real-time fast path).

        ``step(ctx, t)`` (``int (*)(void*, double)``) does all of :meth:`step` after ``y``
        is copied into the input buffer; a non-zero result must be handed to
        :meth:`_finish` (which raises or handles it as :meth:`step` would). Only when
        nothing runs in Python per step (no runtime signal filled in Python).

        Returns
        -------
        tuple of (int, int, int, int) or None
            ``(step, ctx, y, u)``: the function, its context argument, the ``y`` input and
            the ``u`` output buffers' addresses; None without a compiled step (or before
            :meth:`reset`).
        """
        if not self._ready or self._runtime or self._fast_addr is None:
            return None
        return (*self._fast_addr, self._y.ctypes.data, self._u.ctypes.data)

    def _run_vm(self, t: float) -> int:
        if not (math.isfinite(t) and np.isfinite(self._y).all()):
            return 4
        if not np.isfinite(self._w).all():
            return 8
        self._t[0] = t
        self._kernel.run()
        if not (np.isfinite(self._u).all() and np.isfinite(self._x_next).all()):
            return 2
        self._x[:] = self._x_next
        return int(self._outside >= 0 and self._log[self._outside] != 0.0)

    def _flags(self, t: float, flags: int) -> None:
        if flags < 0:
            raise RuntimeError(f"{self.owner}: step kernel returned an error at t={t!r}")
        if flags & 4:  # t or y not finite: raised without touching anything
            check_measurement(f"{self.owner}.step", t, self._y.copy(), self.n_in)
            raise NonFiniteMeasurement(f"{self.owner}.step: non-finite input at t={t!r}", t)
        if flags & 8:
            names = [s.name for s in self._runtime]
            raise NonFiniteOutput(
                f"{self.owner}.step: non-finite exogenous value at t={t!r} s "
                f"({', '.join(names)} = {self._w.tolist()})",
                t,
            )
        if flags & 2:
            raise NonFiniteOutput(
                f"{self.owner}.step: the law gave a non-finite input or state at t={t!r} s "
                f"(u = {self._u.tolist()}, x_next = {self._x_next.tolist()}) from "
                f"y = {self._y.tolist()}; state not advanced",
                t,
            )
        if flags & 1:
            first = self._first
            self._first = False
            if self.on_boundary == "raise":
                raise self.violation(t, first)

    @property
    def last(self) -> dict[str, np.ndarray]:
        """Signals of the latest step: views into the kernel's log buffer.

        Keys are the :attr:`log_names` (each a 1-element view); vector signals are also
        present under their base name as ``(k,)`` views. Before the first :meth:`reset`
        the kernel is built (for a law that needs ``dt``, :meth:`reset` must come first).
        """
        if self._kernel is None:
            if self.needs_dt:
                raise RuntimeError(f"{self.owner}.last: call reset(t0, dt) first")
            self._build(None)
        return self._last


def _finite(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).all())


def _filler(sg: Signal) -> Callable[[float, np.ndarray], None]:
    def fill(t: float, out: np.ndarray) -> None:
        out[...] = sg.value(t)

    return fill


def _period_error(where: str, dt: Any) -> Exception:
    return FunnelError(f"{where}: dt must be finite and > 0, got {dt!r}")
