"""The funnel controller for systems of relative degree one (the paper's feedback part).

The paper's law (MIMO with the Euclidean norm)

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

from functools import lru_cache

import casadi as ca
import numpy as np

from servofunnel.core.controller import FunnelError, FunnelViolation, SampledController, Signal
from servofunnel.core.feedback.funnel import Funnel
from servofunnel.core.reference import Reference

__all__ = ["FunnelController", "FunnelViolation", "funnel_law", "funnel_signals"]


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


def funnel_signals(reference: Reference, funnel: Funnel, order: int = 0) -> tuple[Signal, ...]:
    """The exogenous signals of a funnel law: ``y_ref, y_ref', ..., y_ref^(order)``, ``psi``.

    Named ``y_ref``, ``y_ref_d1``, ... and ``psi``; each with its symbolic form where the
    reference or funnel has one (the fast path of the step kernel).

    Parameters
    ----------
    reference : Reference
        The reference (``m`` outputs; derivatives up to ``order`` are needed).
    funnel : Funnel
        The funnel radius.
    order : int
        Highest reference derivative (>= 0).
    """
    m = reference.m

    def ref_signal(j: int) -> Signal:
        name = "y_ref" if j == 0 else f"y_ref_d{j}"
        return Signal(
            name,
            m,
            grid=lambda tg: reference(tg, j),
            symbolic=lambda t: reference.symbolic(t, j),
            at=lambda t: reference(t, j),
        )

    return (
        *(ref_signal(j) for j in range(order + 1)),
        Signal("psi", 1, grid=funnel, symbolic=funnel.symbolic, at=funnel),
    )


def _validated_gain(max_gain, sign, owner: str) -> tuple[float, int]:
    try:
        gmax = float(max_gain)
    except (TypeError, ValueError):
        raise FunnelError(
            f"{owner}.max_gain must be a finite number > 1, got {max_gain!r}"
        ) from None
    if not (np.isfinite(gmax) and 1.0 < gmax <= 1e300):
        raise FunnelError(f"{owner}.max_gain must be finite and in (1, 1e300], got {gmax:g}")
    if sign not in (1, -1) or isinstance(sign, bool):
        raise FunnelError(f"{owner}.sign must be +1 or -1, got {sign!r}")
    return gmax, int(sign)


class FunnelController(SampledController):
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
    The law is :func:`funnel_law`; everything else (the step kernel, the checks of ``t``
    and ``y``, the policies) is :class:`~servofunnel.core.controller.SampledController`'s.
    ``step`` evaluates one compiled kernel (built by :meth:`reset`). Two paths:

    * **fast path** (reference and funnel both have a symbolic form): ``y_ref(t)`` and
      ``psi(t)`` are evaluated inside the kernel; ``step`` copies ``y`` into the kernel's
      input buffer and makes one ctypes call (a small C wrapper compiled into the same
      library checks the inputs, sets ``t``, runs the kernel and returns the ``outside``
      flag); the result is a view, nothing is allocated per step (about 1 us per step).
      Without a C compiler the same kernel runs on CasADi's virtual machine (slower).
    * **slow path** (a :class:`~servofunnel.core.reference.CallableReference` or
      :class:`~servofunnel.core.feedback.funnel.CallableFunnel`): the missing values are computed
      in Python per step (the user callables are called, and checked) and passed in as
      kernel inputs; this allocates small arrays.

    :meth:`sample_block` always takes ``y_ref`` and ``psi`` as exogenous data ``w``
    computed in numpy on the sampling grid, so one compiled simulation serves any
    reference and funnel. A block cannot raise: under either policy it behaves like
    ``"saturate"``; runners check the logged ``outside`` flag.
    """

    block_name = "funnel"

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
        super().__init__(m=reference.m, on_boundary=on_boundary)
        self.max_gain, self.sign = _validated_gain(max_gain, sign, "FunnelController")
        self.reference = reference
        self.funnel = funnel

    def __repr__(self) -> str:
        return (
            f"FunnelController({self.reference!r}, {self.funnel!r}, "
            f"on_boundary={self.on_boundary!r}, max_gain={self.max_gain!r}, sign={self.sign})"
        )

    @property
    def fast_path(self) -> bool:
        """Whether ``step`` evaluates ``y_ref`` and ``psi`` inside the compiled kernel."""
        t = ca.SX.sym("t")
        return self.reference.symbolic(t) is not None and self.funnel.symbolic(t) is not None

    # -- the law ------------------------------------------------------------------------
    def log_fields(self) -> tuple[tuple[str, int], ...]:
        """``y_ref, e (m), psi, gain, outside, u_fb, u (m)``."""
        m = self.m
        return (("y_ref", m), ("e", m), ("psi", 1), ("gain", 1), ("outside", 1),
                ("u_fb", m), ("u", m))  # fmt: skip

    def signals(self):
        """``y_ref`` (m) and ``psi``: ``w = [y_ref, psi]``."""
        return funnel_signals(self.reference, self.funnel)

    def parameters(self, dt):
        """``p = [max_gain, sign]`` (the law is static: ``dt`` is not used).

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        return np.array([self.max_gain, float(self.sign)])

    def law(self, t, x, y, w, p):
        """:func:`funnel_law` on ``e = y - y_ref``; ``u = u_fb``.

        Parameters
        ----------
        t, x, y, p : casadi.SX
            Sample time, state, measurement and parameters (:meth:`SampledController.law`).
        w : dict of str to casadi.SX
            The exogenous signals by name (:meth:`signals`).
        """
        e, gain, outside, u_fb = funnel_law(self.m)(y, w["y_ref"], w["psi"], p[0], p[1])
        return ca.SX(0, 1), u_fb, (w["y_ref"], e, w["psi"], gain, outside, u_fb, u_fb)
