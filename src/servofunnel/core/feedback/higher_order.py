"""Funnel control of any relative degree (Berger, Ilchmann and Ryan 2021), MIMO.

One job: the error-variable funnel controllers of relative degree ``r`` (measured or
observer-estimated derivatives) and their observer.

For an output of relative degree ``r`` (``y^(r) = f(x) + G(x) u`` with ``G`` sign definite)
the error variables are built recursively from the error ``e = y - y_ref`` and its first
``r - 1`` derivatives, with ``phi = 1 / psi`` and ``alpha(s) = 1 / (1 - s)``:

.. code-block:: text

    w_1 = phi e
    w_k = phi e^(k-1) + alpha(||w_{k-1}||^2) w_{k-1},     k = 2 .. r
    u   = - scale * alpha(||w_r||^2) w_r

In continuous time every ``||w_k(t)||`` stays below 1 if it starts below 1; in particular
``||e(t)|| < psi(t)``. For ``r = 1`` the law is ``-scale * psi e / (psi^2 - ||e||^2)``, the
paper's law (:class:`~servofunnel.core.feedback.FunnelController`) divided by ``psi(t)``
(the literature calls them equal; they differ by this positive factor, which keeps the funnel
property); ``scale = psi`` would give the paper's law exactly.

Reference and output derivatives
--------------------------------
``e^(j) = y^(j) - y_ref^(j)``. The reference derivatives are exact, from the
:class:`~servofunnel.core.reference.Reference` object. The output derivatives are

* ``derivatives="measured"``: part of the measurement, ``inp = [y; y'; ...; y^(r-1)]``
  (``r m`` entries, stacked by order). A bench whose sensor delivers them is needed; the
  two-degree-of-freedom controller (which passes ``m`` measured outputs) cannot use this
  mode. ``step`` refuses a measurement of any other size (:class:`MeasurementError`): a
  lone ``y`` is never spread over its derivatives.
* ``derivatives="estimate"`` (default): ``inp = y`` and a discrete linear observer
  estimates the error derivatives from the sampled error (:class:`DerivativeObserver`).
  Its state lives in the block's ``x``.

The observer models each error channel as a chain of ``r`` integrators (``e^(r)`` treated
as an unknown disturbance), discretised exactly over one sample
(``A_d[i, j] = dt^(j-i) / (j-i)!``), and corrects with the current error sample
(current-estimator form): ``xi^- = A_d xi_{k-1}``, ``xi_k = xi^- + L (e_k - xi^-_0)``. The
gain ``L`` (Ackermann's formula for the pair ``(A_d, C A_d)``) puts all ``r`` eigenvalues
of the estimation error dynamics ``(I - L C) A_d`` at ``z = exp(-bandwidth dt)``. With
``bandwidth = inf`` the poles are at 0 (deadbeat): the estimate is then exactly the
backward-difference extrapolation through the last ``r`` error samples (for ``r = 2``
``e'_k = (e_k - e_{k-1}) / dt``). The first sample initialises the observer with the
output at rest, ``y^(j)(t0) = 0`` for ``j >= 1`` (i.e. ``e^(j)(t0) = -y_ref^(j)(t0)``).
The undelayed error sample ``e_k`` itself is used for ``w_1``.

Gain clamping: ``alpha`` is evaluated as ``min(max_gain, 1 / max(1 - s, 1e-300))``, never
negative; ``outside = 1`` exactly when some ``||w_k|| >= 1`` (then the guarantee is gone
and the simulator ends the run as ``left_funnel``).

Example
-------
The torsional oscillator with the angle ``phi1`` as output (relative degree 2):
servo-constraint feedforward plus this feedback with estimated derivatives, on the
simulated bench with an ideal angle sensor:

.. code-block:: python

    import dataclasses
    from servofunnel.sim.bench import Plant, torsional_bench
    from servofunnel.core.twodof import TwoDOFController
    from servofunnel.core.feedback import ExponentialFunnel, HigherOrderFunnelController
    from servofunnel.core.feedforward import ServoConstraintFeedforward
    from servofunnel.core.reference import PolynomialTransition
    from servofunnel.sim.simulator import simulate
    from servofunnel.core.systems import torsional_oscillator

    angle = torsional_oscillator(output="angle")
    bench = torsional_bench(sensor="ideal", noise_std=1.8e-4)       # rad
    bench = dataclasses.replace(
        bench, model=angle, plant=Plant(angle, friction=bench.plant.friction))
    ref = PolynomialTransition(0.0, 62.83185307179586, 0.0, 10.0)   # ten revolutions
    ffw = ServoConstraintFeedforward(angle, ref, 1e-3)
    fb = HigherOrderFunnelController(ref, ExponentialFunnel(1.0, 0.5, 0.2),
                                     relative_degree=2, bandwidth=100.0, scale=0.1)
    ctrl = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16, friction_mode="reference")
    res = simulate(bench, ctrl, 1000.0, 15.0)
    assert res.status == "ok"            # every ||w_k|| < 1 at every sample

The same run from an experiment file: ``servofunnel run angle_rd2_1kHz``.
"""

from __future__ import annotations

import math
import warnings
from abc import abstractmethod
from math import factorial

import casadi as ca
import numpy as np

from servofunnel.core.controller import FunnelError, FunnelViolation, SampledController
from servofunnel.core.feedback.controller import _validated_gain, funnel_signals
from servofunnel.core.feedback.funnel import Funnel
from servofunnel.core.reference import Reference

__all__ = [
    "DerivativeObserver",
    "ErrorVariableController",
    "ErrorVariableViolation",
    "FunnelControllerR",
    "HigherOrderFunnelController",
    "error_variables",
    "funnel_alpha",
]

_DERIVATIVES = ("estimate", "measured")


def funnel_alpha(s: ca.SX, max_gain: ca.SX | float) -> ca.SX:
    """Return ``alpha(s) = 1 / (1 - s)`` clamped to ``(0, max_gain]`` (symbolic).

    Parameters
    ----------
    s : casadi.SX
        The squared norm ``||w||^2`` (>= 0).
    max_gain : casadi.SX or float
        Upper bound of the result (> 1); returned for ``s >= 1 - 1 / max_gain``.
    """
    return ca.fmin(max_gain, 1.0 / ca.fmax(1.0 - s, 1e-300))


def error_variables(
    derivs: list[ca.SX], psi: ca.SX, max_gain: ca.SX | float
) -> tuple[list[ca.SX], ca.SX]:
    """Return the error variables ``w_1 .. w_r`` and the ``outside`` flag.

    Parameters
    ----------
    derivs : list of casadi.SX
        ``[e, e', ..., e^(r-1)]``, each an ``(m, 1)`` column.
    psi : casadi.SX
        The funnel radius (scalar, > 0).
    max_gain : casadi.SX or float
        Clamp of ``alpha`` (see :func:`funnel_alpha`).

    Returns
    -------
    w : list of casadi.SX
        ``[w_1, ..., w_r]``.
    outside : casadi.SX
        1 if some ``||w_k|| >= 1``, else 0.
    """
    phi = 1.0 / psi
    w = [phi * derivs[0]]
    outside = ca.sumsqr(w[0]) >= 1.0
    for k in range(1, len(derivs)):
        w.append(phi * derivs[k] + funnel_alpha(ca.sumsqr(w[-1]), max_gain) * w[-1])
        outside = ca.logic_or(outside, ca.sumsqr(w[-1]) >= 1.0)
    return w, ca.if_else(outside, 1.0, 0.0)


class ErrorVariableViolation(FunnelViolation):
    """Some error variable reached the unit ball's boundary: ``||w_k(t)|| >= 1``.

    ``variable`` is ``"||w_k||"`` for the first ``k`` that reached 1, ``value`` its norm
    and ``bound`` 1.

    Parameters
    ----------
    t : float
        Sample instant in s.
    e : numpy.ndarray
        Tracking error at ``t``.
    psi : float
        Funnel radius at ``t``.
    w_norms : numpy.ndarray
        ``||w_1|| .. ||w_r||`` at ``t`` (copied, attribute ``w_norms``).
    initial : bool
        Whether this is the first step of a run.
    """

    def __init__(self, t: float, e, psi: float, w_norms, initial: bool = False):
        norms = np.array(w_norms, dtype=float).reshape(-1)
        k = int(np.argmax(norms >= 1.0)) + 1
        super().__init__(
            t, e, psi, initial, variable=f"||w_{k}||", value=float(norms[k - 1]), bound=1.0
        )
        self.w_norms = norms
        what = "initial error variables are not inside" if initial else "an error variable left"
        self.args = (
            f"{what} the unit ball: at t={self.t:.6g} s, ||w_{k}|| = "
            f"{self.value:.6g} >= 1 (||w|| = {np.round(norms, 6).tolist()}, "
            f"||e|| = {self.norm:.6g}, psi = {self.psi:.6g})",
        )

    def __str__(self) -> str:
        return self.args[0]


class DerivativeObserver:
    """Discrete observer of the error derivatives ``e', ..., e^(r-1)`` (module docstring).

    Parameters
    ----------
    order : int
        The relative degree ``r`` (>= 1); the observer has ``r`` states per channel.
    dt : float
        Sampling period in s (> 0).
    bandwidth : float
        Observer bandwidth in rad/s (> 0): all eigenvalues of the estimation error
        dynamics at ``exp(-bandwidth * dt)``; ``math.inf`` gives the deadbeat observer
        (backward differences).

    Attributes
    ----------
    A : numpy.ndarray
        ``(r, r)`` exact discretisation of the integrator chain.
    L : numpy.ndarray
        ``(r,)`` current-estimator gain.
    pole : float
        The (r-fold) eigenvalue of ``(I - L C) A``.
    """

    def __init__(self, order: int, dt: float, bandwidth: float = math.inf):
        if isinstance(order, bool) or int(order) != order or order < 1:
            raise FunnelError(f"DerivativeObserver.order must be an integer >= 1, got {order!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise FunnelError(f"DerivativeObserver.dt must be finite and > 0 s, got {dt!r}")
        bw = float(bandwidth)
        if not bw > 0:
            raise FunnelError(
                f"DerivativeObserver.bandwidth must be > 0 rad/s (or inf), got {bandwidth!r}"
            )
        r = self.order = int(order)
        self.dt = float(dt)
        self.bandwidth = bw
        A = np.zeros((r, r))
        for i in range(r):
            for j in range(i, r):
                A[i, j] = self.dt ** (j - i) / factorial(j - i)
        self.A = A
        self.pole = 0.0 if math.isinf(bw) else math.exp(-bw * self.dt)
        C = np.zeros((1, r))
        C[0, 0] = 1.0
        # Ackermann for the pair (A, C A): eig(A - L C A) = pole (r-fold)
        obs = np.vstack([C @ np.linalg.matrix_power(A, k + 1) for k in range(r)])
        char = np.zeros((r, r))
        for k in range(r + 1):  # (A - pole I)^r expanded
            char += math.comb(r, k) * (-self.pole) ** (r - k) * np.linalg.matrix_power(A, k)
        e_r = np.zeros(r)
        e_r[-1] = 1.0
        self.L = char @ np.linalg.solve(obs, e_r)

    def __repr__(self) -> str:
        return (
            f"DerivativeObserver(order={self.order}, dt={self.dt!r}, bandwidth={self.bandwidth!r})"
        )

    def update(self, xi: ca.SX, started: ca.SX, e: ca.SX, rest: list[ca.SX], p: ca.SX):
        """One symbolic observer step.

        Parameters
        ----------
        xi : casadi.SX
            ``(r m,)`` state, stacked by order (``xi[j m:(j+1) m]`` estimates ``e^(j)``).
        started : casadi.SX
            0 before the first sample, 1 afterwards.
        e : casadi.SX
            The error sample ``e_k`` (m).
        rest : list of casadi.SX
            ``[-y_ref'(t_k), ..., -y_ref^(r-1)(t_k)]``: the initial estimate (output at rest).
        p : casadi.SX
            ``[A (r*r, row-major); L (r)]``.

        Returns
        -------
        xi_next : casadi.SX
            The corrected estimate at ``t_k`` (also the state carried to ``t_{k+1}``).
        """
        r = self.order
        m = e.numel()
        A = ca.reshape(p[: r * r], r, r).T
        L = p[r * r : r * r + r]
        blocks = [xi[j * m : (j + 1) * m] for j in range(r)]
        pred = []
        for i in range(r):
            acc = ca.SX.zeros(m, 1)
            for j in range(i, r):
                acc = acc + A[i, j] * blocks[j]
            pred.append(acc)
        init = [e, *rest]
        pred = [ca.if_else(started > 0.5, pred[i], init[i]) for i in range(r)]
        innov = e - pred[0]
        return ca.vertcat(*[pred[i] + L[i] * innov for i in range(r)])

    def params(self) -> np.ndarray:
        """Return the numeric parameters ``[A (row-major); L]`` for :meth:`update`."""
        return np.concatenate([self.A.reshape(-1), self.L])


class ErrorVariableController(SampledController):
    """The error variables of Berger et al. (2021) and a subclass's input law ``u(w_r)``.

    Builds ``e, e', ..., e^(r-1)`` (measured or estimated by :class:`DerivativeObserver`)
    and the error variables of :func:`error_variables`; a subclass adds only its input law
    (:meth:`input_law`), its parameters and log fields. Everything else is
    :class:`~servofunnel.core.controller.SampledController`'s.

    Parameters
    ----------
    reference : Reference
        ``y_ref`` (m outputs) with exact derivatives up to order ``r - 1``.
    funnel : Funnel
        The funnel radius ``psi``.
    relative_degree : int
        ``r`` in ``[1, 8]``.
    derivatives : {"estimate", "measured"}
        Where ``y', ..., y^(r-1)`` come from (module docstring). Ignored for ``r = 1``.
    bandwidth : float
        Observer bandwidth in rad/s (> 0, ``inf``: backward differences).
    on_boundary : {"raise", "saturate"}
        Policy when some ``||w_k|| >= 1``.
    max_gain : float
        Clamp of every ``alpha`` in ``(1, 1e300]``.
    sign : {+1, -1}
        Sign of the high-frequency gain.
    """

    #: extra law parameters (names, documented by the subclass)
    law_parameter_names: tuple[str, ...] = ()
    #: extra log signals of the law, ``(name, size)``, logged after ``w_norm``
    law_log_fields: tuple[tuple[str, int], ...] = ()
    needs_dt = True

    def __init__(
        self,
        reference: Reference,
        funnel: Funnel,
        relative_degree: int,
        derivatives: str,
        bandwidth: float,
        on_boundary: str,
        max_gain: float,
        sign: int,
    ):
        owner = self.owner
        if not isinstance(reference, Reference):
            raise TypeError(f"{owner}.reference must be a Reference, got {reference!r}")
        if not isinstance(funnel, Funnel):
            raise TypeError(f"{owner}.funnel must be a Funnel, got {funnel!r}")
        if (
            isinstance(relative_degree, bool)
            or not isinstance(relative_degree, int | float | np.integer)
            or int(relative_degree) != relative_degree
            or not (1 <= relative_degree <= 8)
        ):
            raise FunnelError(
                f"{owner}.relative_degree must be an integer in [1, 8], got {relative_degree!r}"
            )
        r = int(relative_degree)
        if r - 1 > reference.max_order:
            raise FunnelError(
                f"{owner}: relative degree {r} needs reference derivatives up to order {r - 1}, "
                f"the reference has them up to {reference.max_order}"
            )
        if derivatives not in _DERIVATIVES:
            raise FunnelError(
                f"{owner}.derivatives must be one of {_DERIVATIVES}, got {derivatives!r}"
            )
        try:
            bw = float(bandwidth)
        except (TypeError, ValueError):
            raise FunnelError(
                f"{owner}.bandwidth must be a number > 0 (rad/s), got {bandwidth!r}"
            ) from None
        if not bw > 0:
            raise FunnelError(f"{owner}.bandwidth must be > 0 rad/s (or inf), got {bandwidth!r}")
        super().__init__(m=reference.m, on_boundary=on_boundary)
        self.max_gain, self.sign = _validated_gain(max_gain, sign, owner)
        self.reference = reference
        self.funnel = funnel
        self.relative_degree = r
        self.derivatives = derivatives if r > 1 else "measured"
        self.bandwidth = bw
        self._estimate = self.derivatives == "estimate"

    # -- what a subclass adds ----------------------------------------------------------
    @abstractmethod
    def input_law(
        self, w_r: ca.SX, p_law: ca.SX, max_gain: ca.SX
    ) -> tuple[ca.SX, ca.SX, list[ca.SX]]:
        """Return ``(u_fb, gain, extra logs)`` for the last error variable ``w_r``.

        ``u_fb`` before the ``sign``; the extra logs match :attr:`law_log_fields`.

        Parameters
        ----------
        w_r : casadi.SX
            The last error variable (m).
        p_law : casadi.SX
            The law parameters (:attr:`law_parameter_names`).
        max_gain : casadi.SX
            The gain clamp.
        """

    @abstractmethod
    def law_parameters(self) -> np.ndarray:
        """Numeric values of the law parameters (``len == len(law_parameter_names)``)."""

    # -- the law (SampledController) ---------------------------------------------------
    @property
    def n_in(self) -> int:
        """Measurement size: ``m`` (``"estimate"``) or ``r m`` (``"measured"``)."""
        return self.m * (1 if self._estimate else self.relative_degree)

    @property
    def n_x(self) -> int:
        """Number of states: ``r m + 1`` (observer + start flag) or 0 (measured)."""
        return self.relative_degree * self.m + 1 if self._estimate else 0

    def log_fields(self) -> tuple[tuple[str, int], ...]:
        """The paper's fields, then ``w_norm`` (r), the law's fields, ``e_d1 .. e_d(r-1)``."""
        m, r = self.m, self.relative_degree
        base = (("y_ref", m), ("e", m), ("psi", 1), ("gain", 1), ("outside", 1),
                ("u_fb", m), ("u", m))  # fmt: skip
        derivs = tuple((f"e_d{j}", m) for j in range(1, r))
        return (*base, ("w_norm", r), *self.law_log_fields, *derivs)

    def signals(self):
        """``y_ref, y_ref_d1 .. y_ref_d(r-1)`` (m each) and ``psi``."""
        return funnel_signals(self.reference, self.funnel, self.relative_degree - 1)

    def _observer(self, dt: float) -> DerivativeObserver:
        return DerivativeObserver(self.relative_degree, dt, self.bandwidth)

    def parameters(self, dt):
        """``p = [max_gain, sign, law parameters, observer A (row-major), L]``.

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        r = self.relative_degree
        if self._estimate:
            obs = self._observer(dt).params() if dt is not None else np.zeros(r * r + r)
        else:
            obs = np.zeros(0)
        return np.concatenate([[self.max_gain, float(self.sign)], self.law_parameters(), obs])

    def law(self, t, x, y, w, p):
        """Error variables from measured or observed derivatives, then :meth:`input_law`.

        Parameters
        ----------
        t, x, y, p : casadi.SX
            Sample time, state, measurement and parameters (:meth:`SampledController.law`).
        w : dict of str to casadi.SX
            The exogenous signals by name (:meth:`signals`).
        """
        r, m = self.relative_degree, self.m
        n_law = len(self.law_parameter_names)
        refs = [w["y_ref"]] + [w[f"y_ref_d{j}"] for j in range(1, r)]
        psi = w["psi"]
        max_gain, sign = p[0], p[1]
        if self._estimate:
            obs = DerivativeObserver(r, 1.0, self.bandwidth)  # structure only: A, L are in p
            e = y - refs[0]
            xi_next = obs.update(x[: r * m], x[r * m], e, [-rj for rj in refs[1:]], p[2 + n_law :])
            derivs = [e] + [xi_next[j * m : (j + 1) * m] for j in range(1, r)]
            x_next = ca.vertcat(xi_next, 1.0)
        else:
            derivs = [y[j * m : (j + 1) * m] - refs[j] for j in range(r)]
            x_next = ca.SX(0, 1)
        ws, outside = error_variables(derivs, psi, max_gain)
        u_raw, gain, law_log = self.input_law(ws[-1], p[2 : 2 + n_law], max_gain)
        u = sign * u_raw
        norms = ca.vertcat(*[ca.norm_2(wk) for wk in ws])
        return x_next, u, (refs[0], derivs[0], psi, gain, outside, u, u, norms, *law_log,
                           *derivs[1:])  # fmt: skip

    def violation(self, t, initial=False, signals=None):
        """An :class:`ErrorVariableViolation` naming the first ``||w_k||`` that reached 1.

        Parameters
        ----------
        t : float
            The sample time.
        initial : bool
            Whether it is the first sample of a run.
        signals : dict, optional
            Logged signals by base name (default :attr:`last`).
        """
        s = self.last if signals is None else signals
        psi = float(np.asarray(s["psi"]).reshape(-1)[0])
        return ErrorVariableViolation(t, s["e"], psi, s["w_norm"], initial)


class HigherOrderFunnelController(ErrorVariableController):
    """Funnel controller of relative degree ``r``: ``u = -scale alpha(||w_r||^2) w_r``.

    Parameters
    ----------
    reference : Reference
        ``y_ref`` (m outputs) with exact derivatives up to order ``r - 1``.
    funnel : Funnel
        The funnel radius ``psi`` (``phi = 1 / psi``).
    relative_degree : int
        ``r`` in ``[1, 8]``.
    derivatives : {"estimate", "measured"}
        Where ``y', ..., y^(r-1)`` come from (module docstring). Ignored for ``r = 1``.
        With ``"measured"``, :meth:`step` takes ``[y; y'; ...; y^(r-1)]`` (``r m``
        numbers) and refuses anything else.
    bandwidth : float
        Observer bandwidth in rad/s (> 0, ``inf``: backward differences), for
        ``"estimate"``. Default ``inf``.
    scale : float
        Positive input scale (> 0), in input units; default 1.
    on_boundary : {"raise", "saturate"}
        :meth:`step` raises :class:`ErrorVariableViolation` (a
        :class:`~servofunnel.core.feedback.FunnelViolation`) when some ``||w_k|| >= 1``, or
        continues with clamped gains (blocks always saturate).
    max_gain : float
        Clamp of every ``alpha`` in ``(1, 1e300]``. Default 1e3.
    sign : {+1, -1}
        Sign of the high-frequency gain.

    Attributes
    ----------
    log_names : tuple of str
        ``y_ref, e, psi, gain, outside, u_fb, u`` (as the paper's controller; ``gain`` is
        ``alpha(||w_r||^2)``), then ``w_norm`` (``||w_1|| .. ||w_r||``) and the error
        derivatives used, ``e_d1 .. e_d(r-1)``.

    Raises
    ------
    FunnelError
        On an argument out of range (the message names it).
    """

    law_parameter_names = ("scale",)
    block_name = "funnel_r"

    def __init__(
        self,
        reference: Reference,
        funnel: Funnel,
        *,
        relative_degree: int = 2,
        derivatives: str = "estimate",
        bandwidth: float = math.inf,
        scale: float = 1.0,
        on_boundary: str = "raise",
        max_gain: float = 1e3,
        sign: int = +1,
    ):
        args = (relative_degree, derivatives, bandwidth, on_boundary, max_gain, sign)
        super().__init__(reference, funnel, *args)
        try:
            sc = float(scale)
        except (TypeError, ValueError):
            sc = math.nan
        if not (np.isfinite(sc) and sc > 0):
            raise FunnelError(f"{self.owner}.scale must be finite and > 0, got {scale!r}")
        self.scale = sc

    def __repr__(self) -> str:
        return (
            f"{self.owner}({self.reference!r}, {self.funnel!r}, relative_degree="
            f"{self.relative_degree}, derivatives={self.derivatives!r}, bandwidth="
            f"{self.bandwidth!r}, scale={self.scale!r})"
        )

    def input_law(self, w_r, p_law, max_gain):
        """``u = -scale alpha(||w_r||^2) w_r``; ``gain = alpha``.

        Parameters
        ----------
        w_r : casadi.SX
            The last error variable (m).
        p_law : casadi.SX
            The law parameters (:attr:`law_parameter_names`).
        max_gain : casadi.SX
            The gain clamp.
        """
        gain = funnel_alpha(ca.sumsqr(w_r), max_gain)
        return -p_law[0] * gain * w_r, gain, []

    def law_parameters(self) -> np.ndarray:
        """``[scale]``."""
        return np.array([self.scale])


class FunnelControllerR(HigherOrderFunnelController):
    """Deprecated name of :class:`HigherOrderFunnelController` (same parameters).

    Constructing it emits a :class:`DeprecationWarning`; it will be removed in a later
    release.

    Parameters
    ----------
    *args, **kwargs
        Passed to :class:`HigherOrderFunnelController`.
    """

    def __init__(self, *args, **kwargs):
        warnings.warn(
            "FunnelControllerR is deprecated: use HigherOrderFunnelController (same parameters)",
            DeprecationWarning,
            stacklevel=2,
        )
        super().__init__(*args, **kwargs)
