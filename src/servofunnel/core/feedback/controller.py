"""The funnel controller for systems of relative degree one (the paper's feedback part).

The law (SPEC section 4, MIMO with the Euclidean norm)

.. math::

    u_{fb}(t) = -\\,\\mathrm{sign}\\;\\frac{\\psi(t)^2}{\\psi(t)^2 - \\|e(t)\\|^2}\\; e(t),
    \\qquad e = y - y_{ref},

is written once, symbolically (:func:`funnel_law`, CasADi ``SX``); both the Python step
kernel of :class:`FunnelController` and its :class:`~servofunnel.core.blocks.SampleBlock` are
derived from that one expression.

Gain clamping
-------------
The exact gain ``psi^2 / (psi^2 - ||e||^2)`` is >= 1, grows without bound as ``||e|| -> psi``
and changes sign (the loop then diverges) once the error is outside the funnel, which is
what the paper observed with sampled measurements. The implementation never flips the
sign: it uses

.. code-block:: text

    gain = min(max_gain, psi^2 / max(psi^2 - ||e||^2, psi^2 / max_gain))

which equals the exact gain whenever that is at most ``max_gain`` and is ``max_gain``
otherwise (in particular for ``||e|| >= psi``). It is evaluated as
``min(max_gain, 1 / max(1 - ||e||^2 / psi^2, 1e-300))``: the same number, except that a
clamped gain is exactly ``max_gain`` (``1 / (1 / max_gain)`` need not be).

The log entry ``outside`` is 1 exactly when ``||e|| >= psi``; a gain clamped at
``max_gain`` strictly inside the funnel is visible as ``gain == max_gain`` with
``outside == 0``.
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Callable
from functools import lru_cache

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock, make_block
from servofunnel.core.feedback.funnel import Funnel, FunnelError
from servofunnel.core.kernels import compile_functions
from servofunnel.core.protocols import Controller, expand_names
from servofunnel.core.reference import Reference

__all__ = ["FunnelController", "FunnelViolation", "funnel_law"]

_POLICIES = ("raise", "saturate")
_D = ctypes.POINTER(ctypes.c_double)

# Appended to the generated translation unit: one C call per step sets t, evaluates the
# generated ``funnel_step`` and returns the ``outside`` flag (-1 on an evaluation error).
_FAST_C = """
int funnel_step_fast(void** ctx, double t) {
  const casadi_real** arg = (const casadi_real**)ctx[0];
  casadi_real** res = (casadi_real**)ctx[1];
  ((casadi_real*)arg[0])[0] = t;
  if (funnel_step(arg, res, (casadi_int*)ctx[2], (casadi_real*)ctx[3], 0)) return -1;
  return res[0][FLAG_INDEX] != 0.0;
}
"""


class FunnelViolation(RuntimeError):
    """The tracking error reached or left the funnel boundary: ``||e(t)|| >= psi(t)``.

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

    Attributes
    ----------
    t, e, psi, initial
        As given; ``norm`` is ``||e||``.
    """

    def __init__(self, t: float, e: np.ndarray, psi: float, initial: bool = False):
        self.t = float(t)
        self.e = np.array(e, dtype=float).reshape(-1)
        self.psi = float(psi)
        self.norm = float(np.linalg.norm(self.e))
        self.initial = bool(initial)
        what = (
            "initial error is not inside the funnel (the guarantee needs ||e(t0)|| < psi(t0))"
            if initial
            else "tracking error left the funnel"
        )
        e_txt = f"{self.e[0]:.6g}" if self.e.size == 1 else np.array2string(self.e, precision=6)
        super().__init__(
            f"{what}: at t={self.t:.6g} s, ||e||={self.norm:.6g} >= psi={self.psi:.6g} (e={e_txt})"
        )


@lru_cache(maxsize=16)
def funnel_law(m: int) -> ca.Function:
    """Return the funnel law for ``m`` outputs as a CasADi ``SX`` function.

    ``law(y, y_ref, psi, max_gain, sign) -> (e, gain, outside, u_fb)``

    Parameters
    ----------
    m : int
        Number of outputs (>= 1).

    Returns
    -------
    casadi.Function
        ``e = y - y_ref``;
        ``gain = min(max_gain, 1 / max(1 - ||e||^2 / psi^2, 1e-300))``, the exact gain
        ``psi^2 / (psi^2 - ||e||^2)`` clamped at ``max_gain`` (never negative);
        ``outside = 1`` if ``||e|| >= psi`` else 0; ``u_fb = -sign * gain * e``.
    """
    y = ca.SX.sym("y", m)
    y_ref = ca.SX.sym("y_ref", m)
    psi = ca.SX.sym("psi")
    max_gain = ca.SX.sym("max_gain")
    sign = ca.SX.sym("sign")
    e = y - y_ref
    e2 = ca.sumsqr(e)
    psi2 = psi * psi
    # fmax(., 1e-300) keeps the quotient positive and finite outside the funnel, where
    # fmin then returns max_gain exactly
    gain = ca.fmin(max_gain, 1.0 / ca.fmax(1.0 - e2 / psi2, 1e-300))
    outside = e2 >= psi2
    u_fb = -sign * gain * e
    return ca.Function(
        "funnel_law",
        [y, y_ref, psi, max_gain, sign],
        [e, gain, outside, u_fb],
        ["y", "y_ref", "psi", "max_gain", "sign"],
        ["e", "gain", "outside", "u_fb"],
    )


def _log_vector(y: ca.SX, y_ref: ca.SX, psi: ca.SX, p: ca.SX, m: int) -> tuple[ca.SX, ca.SX]:
    """The logged signals ``[y_ref, e, psi, gain, outside, u_fb, u]`` and ``u_fb``."""
    e, gain, outside, u_fb = funnel_law(m)(y, y_ref, psi, p[0], p[1])
    return ca.vertcat(y_ref, e, psi, gain, outside, u_fb, u_fb), u_fb


class FunnelController(Controller):
    """Funnel feedback ``u_fb = -sign * psi^2 e / (psi^2 - ||e||^2)``, ``e = y - y_ref``.

    Parameters
    ----------
    reference : Reference
        The reference ``y_ref`` (its ``m`` is the number of outputs and inputs).
    funnel : Funnel
        The funnel function ``psi``.
    on_boundary : {"raise", "saturate"}
        What :meth:`step` does when ``||e|| >= psi``: ``"raise"`` raises
        :class:`FunnelViolation` (after the signals are logged); ``"saturate"`` continues
        with the gain clamped at ``max_gain`` and ``outside = 1`` in the log. In both cases
        the returned input never has its sign flipped.
    max_gain : float
        Upper bound on the gain, in ``(1, 1e300]``.
    sign : {+1, -1}
        Sign of the high-frequency gain (``-1`` flips the input).

    Attributes
    ----------
    m : int
        Number of outputs/inputs.
    log_names : tuple of str
        ``y_ref, e, psi, gain, outside, u_fb, u`` (vectors expanded by
        :func:`~servofunnel.core.protocols.expand_names` when ``m > 1``).

    Notes
    -----
    ``step`` evaluates one compiled kernel (built by :meth:`reset`). Two paths:

    * **fast path** (reference and funnel both have a symbolic form): ``y_ref(t)`` and
      ``psi(t)`` are evaluated inside the kernel; ``step`` copies ``t`` and ``y`` into the
      kernel's input buffers and makes one ctypes call (a small C wrapper compiled into
      the same library sets ``t``, runs the kernel and returns the ``outside`` flag); the
      result is a view, nothing is allocated per step (about 1 us per step). Without a C
      compiler the same kernel runs on CasADi's virtual machine (slower).
    * **slow path** (a :class:`~servofunnel.core.reference.CallableReference` or
      :class:`~servofunnel.core.feedback.funnel.CallableFunnel`): the missing values are computed
      in Python per step (the user callables are called, and checked) and passed in as
      kernel inputs; this allocates small arrays.

    :meth:`sample_block` always takes ``y_ref`` and ``psi`` as exogenous data ``w``
    computed in numpy on the sampling grid, so one compiled simulation serves any
    reference and funnel. A block cannot raise: under either policy it behaves like
    ``"saturate"``; runners check the logged ``outside`` flag.
    """

    def __init__(
        self,
        reference: Reference,
        funnel: Funnel,
        *,
        on_boundary: str = "raise",
        max_gain: float = 1e3,
        sign: int = +1,
    ):
        if not isinstance(reference, Reference):
            raise TypeError(f"FunnelController.reference must be a Reference, got {reference!r}")
        if not isinstance(funnel, Funnel):
            raise TypeError(f"FunnelController.funnel must be a Funnel, got {funnel!r}")
        if on_boundary not in _POLICIES:
            raise FunnelError(
                f"FunnelController.on_boundary must be one of {_POLICIES}, got {on_boundary!r}"
            )
        try:
            gmax = float(max_gain)
        except (TypeError, ValueError):
            raise FunnelError(
                f"FunnelController.max_gain must be a finite number > 1, got {max_gain!r}"
            ) from None
        if not (np.isfinite(gmax) and 1.0 < gmax <= 1e300):
            raise FunnelError(
                f"FunnelController.max_gain must be finite and in (1, 1e300], got {gmax:g}"
            )
        if sign not in (1, -1) or isinstance(sign, bool):
            raise FunnelError(f"FunnelController.sign must be +1 or -1, got {sign!r}")
        self.reference = reference
        self.funnel = funnel
        self.on_boundary = on_boundary
        self.max_gain = gmax
        self.sign = int(sign)
        self.m = m = reference.m
        self._sizes = (m, m, 1, 1, 1, m, m)
        self.log_names = tuple(
            name
            for base, k in zip(("y_ref", "e", "psi", "gain", "outside", "u_fb", "u"), self._sizes)
            for name in expand_names(base, k)
        )
        self.t0 = 0.0
        self.dt: float | None = None
        self._kernel = None
        self._first = True

    def __repr__(self) -> str:
        return (
            f"FunnelController({self.reference!r}, {self.funnel!r}, "
            f"on_boundary={self.on_boundary!r}, max_gain={self.max_gain!r}, sign={self.sign})"
        )

    @property
    def law(self) -> ca.Function:
        """The symbolic law :func:`funnel_law` for this controller's ``m``."""
        return funnel_law(self.m)

    @property
    def fast_path(self) -> bool:
        """Whether ``step`` evaluates ``y_ref`` and ``psi`` inside the compiled kernel."""
        t = ca.SX.sym("t")
        return self.reference.symbolic(t) is not None and self.funnel.symbolic(t) is not None

    # -- compiled step ------------------------------------------------------------------

    def _build(self) -> None:
        m = self.m
        t = ca.SX.sym("t")
        y = ca.SX.sym("y", m)
        p = ca.SX.sym("p", 2)
        y_ref = self.reference.symbolic(t)
        psi = self.funnel.symbolic(t)
        self._ref_in = y_ref is None
        self._psi_in = psi is None
        self._slow = self._ref_in or self._psi_in
        n_w = (m if self._ref_in else 0) + (1 if self._psi_in else 0)
        w = ca.SX.sym("w", n_w)
        if self._ref_in:
            y_ref = w[:m]
        if self._psi_in:
            psi = w[n_w - 1]
        log, _ = _log_vector(y, ca.reshape(y_ref, m, 1), psi, p, m)
        fn = ca.Function("funnel_step", [t, y, w, p], [log], ["t", "y", "w", "p"], ["log"])
        offsets = np.cumsum((0, *self._sizes))
        flag_index = int(offsets[4])
        library = compile_functions([fn], _FAST_C.replace("FLAG_INDEX", str(flag_index)))
        kernel = library.kernel("funnel_step")
        kernel.inputs[3][0, :] = (self.max_gain, self.sign)
        self._kernel = kernel
        self._tbuf = kernel.inputs[0][0]
        self._ybuf = kernel.inputs[1][0]
        self._wbuf = kernel.inputs[2][0]
        self._log = kernel.outputs[0][0]
        self._e = self._log[offsets[1] : offsets[2]]
        self._psi = self._log[offsets[2] : offsets[3]]
        self._flag_index = flag_index
        self._u = self._log[offsets[6] : offsets[7]]
        self._last = {name: self._log[i : i + 1] for i, name in enumerate(self.log_names)}
        if m > 1:  # the vector signals also as a whole
            for j, base in enumerate(("y_ref", "e", "psi", "gain", "outside", "u_fb", "u")):
                if self._sizes[j] > 1:
                    self._last[base] = self._log[offsets[j] : offsets[j + 1]]
        self._fast = self._bind_c(library, kernel) if kernel.compiled else None

    def _bind_c(self, library, kernel) -> Callable[[float], int]:
        """Return ``fast(t) -> outside flag``: set ``t``, run the kernel, one ctypes call."""
        work = library.symbol("funnel_step_work")
        work.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work(*[ctypes.byref(v) for v in sizes])
        n_arg, n_res, n_iw, n_w = (max(1, v.value) for v in sizes)
        arg = (_D * n_arg)(*[a.ctypes.data_as(_D) for a in kernel.inputs])
        res = (_D * n_res)(*[a.ctypes.data_as(_D) for a in kernel.outputs])
        iw = (ctypes.c_longlong * n_iw)()
        w = (ctypes.c_double * n_w)()
        ctx = (ctypes.c_void_p * 4)(*[ctypes.addressof(b) for b in (arg, res, iw, w)])
        fast = library.symbol("funnel_step_fast")
        fast.restype = ctypes.c_int
        fast.argtypes = [ctypes.c_void_p, ctypes.c_double]
        self._c_buffers = (arg, res, iw, w, ctx)  # ctypes does not own them: keep them alive
        return functools.partial(fast, ctypes.addressof(ctx))

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Prepare a run starting at ``t0`` with sampling period ``dt``.

        Builds (or reuses from the cache) the compiled step kernel. The funnel's initial
        condition ``||e(t0)|| < psi(t0)`` is checked at the first :meth:`step` after this
        call (under ``"raise"`` a violation raises :class:`FunnelViolation` with
        ``initial=True``).

        Parameters
        ----------
        t0 : float
            Start time in seconds.
        dt : float or None
            Sampling period in seconds (> 0); the law is static, so it is only recorded.
        """
        if dt is not None and not (np.isfinite(dt) and dt > 0):
            raise FunnelError(f"FunnelController.reset: dt must be finite and > 0, got {dt!r}")
        if self._kernel is None:
            self._build()
        self.t0 = float(t0)
        self.dt = None if dt is None else float(dt)
        self._log[:] = 0.0
        self._first = True

    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return ``u_fb`` for the measurement ``y`` at ``t`` (a view, overwritten next step).

        Parameters
        ----------
        t : float
            Sample instant in seconds.
        y : array_like of shape (m,)
            Measured output.

        Returns
        -------
        numpy.ndarray
            ``u_fb`` shape ``(m,)``: a view into the kernel's log buffer.

        Raises
        ------
        FunnelViolation
            Under ``on_boundary="raise"`` when ``||e|| >= psi`` (signals are logged first).
        RuntimeError
            If :meth:`reset` was never called.
        """
        if self._kernel is None:
            raise RuntimeError("FunnelController.step called before reset()")
        self._ybuf[...] = y
        if self._slow:
            self._fill_w(t)
        if self._fast is not None:
            flag = self._fast(t)
            if flag < 0:
                raise RuntimeError("funnel_step kernel returned an error")
        else:
            self._tbuf[0] = t
            self._kernel.run()
            flag = self._log[self._flag_index] != 0.0
        if flag:
            first = self._first
            self._first = False
            if self.on_boundary == "raise":
                raise FunnelViolation(t, self._e, self._psi[0], initial=first)
        self._first = False
        return self._u

    def _fill_w(self, t: float) -> None:
        m = self.m
        if self._ref_in:
            self._wbuf[:m] = self.reference(t)
        if self._psi_in:
            self._wbuf[-1] = self.funnel(t)

    @property
    def last(self) -> dict[str, np.ndarray]:
        """Signals of the latest step: views into the kernel's log buffer.

        Keys are the :attr:`log_names` (each a 1-element view); for ``m > 1`` the vector
        signals ``y_ref``, ``e``, ``u_fb``, ``u`` are also present as ``(m,)`` views.
        """
        if self._kernel is None:
            self._build()
        return self._last

    # -- symbolic block -----------------------------------------------------------------

    def exogenous(self, t_grid: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Return ``w = [y_ref (m), psi]`` on ``t_grid`` as an array ``(N, m + 1)``.

        Parameters
        ----------
        t_grid : numpy.ndarray
            Sample instants, shape ``(N,)``.
        rng : numpy.random.Generator, optional
            Unused (the data are deterministic); part of the exogenous signature.
        """
        t_grid = np.asarray(t_grid, dtype=float).reshape(-1)
        return np.column_stack([self.reference(t_grid), self.funnel(t_grid)])

    def sample_block(self, dt: float) -> SampleBlock:
        """Return the controller's update as a block (no state).

        ``inp = y`` (m), ``w = [y_ref (m), psi]`` (from :meth:`exogenous`),
        ``p = [max_gain, sign]``, ``out = u_fb`` (m), ``log`` named :attr:`log_names`.

        Parameters
        ----------
        dt : float
            Sampling period in seconds (> 0; the law is static).
        """
        if not (np.isfinite(dt) and dt > 0):
            raise FunnelError(
                f"FunnelController.sample_block: dt must be finite and > 0, got {dt!r}"
            )
        m = self.m

        def body(t, x, inp, w, p):
            log, u = _log_vector(inp, w[:m], w[m], p, m)
            return ca.SX(0, 1), u, log

        return make_block(
            "funnel",
            n_x=0,
            n_in=m,
            n_w=m + 1,
            n_p=2,
            body=body,
            p=[self.max_gain, float(self.sign)],
            log_names=self.log_names,
            exogenous=self.exogenous,
        )
