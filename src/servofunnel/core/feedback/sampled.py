"""Sampled-data (zero-order-hold) funnel control (Lanza et al.), relative degree 1 and 2.

Measurements only at ``t_k = k tau``; with the error variable ``w_r(t_k)`` formed from the
samples as in A.1 (:mod:`servofunnel.core.feedback.higher_order`: ``w_1 = e / psi``,
``w_2 = e' / psi + alpha(||w_1||^2) w_1``):

.. code-block:: text

    u_k = 0                                   if ||w_r(t_k)|| < lambda
    u_k = - beta w_r(t_k) / ||w_r(t_k)||^2    otherwise,         held on [t_k, t_{k+1})

with activation threshold ``lambda in (0, 1)`` and gain ``beta > 0``; ``|u_k| <= beta /
lambda``. Unlike the sampled implementation of the continuous law (the paper's), this law
is *designed* for sample-and-hold: given bounds on the dynamics, :func:`sampled_funnel_design`
returns ``beta`` and the largest admissible sampling time

.. code-block:: text

    beta    = 2 kappa_0 / (g_min inf phi)
    kappa_1 = kappa_0 + sup phi g_max beta / lambda
    tau_max = min(kappa_0 / kappa_1^2, (1 - lambda) / kappa_0)

(``phi = 1 / psi``; ``kappa_0`` bounds ``||w_r'||`` with ``u = 0``; ``g_min, g_max`` bound
the high-frequency gain), which guarantees ``||w_r(t)|| < 1`` for *all* t, between the
samples too. The bound is conservative; in practice ``beta`` and ``tau`` are tuned and the
property is checked in simulation (``tests/core/test_sampled_funnel.py`` checks it on a
fine grid of the continuous solution). :class:`SampledFunnelDesign` holds the numbers and
:meth:`SampledFunnelDesign.check` warns (:class:`SamplingTimeWarning`) or raises
(:class:`SamplingTimeError`) when a sampling time exceeds ``tau_max``.

Measured on the torsional bench (velocity output, input in actuator units, ``g = 12.5 /
I1 = 91.9 (rad/s^2)/unit``, funnel ``P_fb6``, ``lambda = 0.5``, ``kappa_0 = 100 1/s`` from
``|f| <= 30 rad/s^2`` (twist below 0.05 rad, Coulomb friction, reference acceleration) times
``sup phi = 1 / 0.3``): ``beta = 11.5`` units, ``kappa_1 = 7.1e3 1/s``, ``tau_max = 2.0 us``
(a 500 kHz loop) -- far below the bench's 1-2 kHz; the shipped experiments therefore use a
tuned ``beta`` and report the between-samples behaviour from the simulation.

Example
-------
.. code-block:: python

    from servofunnel import (SampledFunnelController, TwoDOFController, paper_funnel,
                             paper_reference, sampled_funnel_design, simulate,
                             torsional_bench)

    funnel = paper_funnel("P_fb6")
    design = sampled_funnel_design(kappa0=100.0, g_min=91.9, g_max=91.9, funnel=funnel, lam=0.5)
    print(design)                       # beta, kappa1, tau_max
    fb = SampledFunnelController(paper_reference(), funnel, lam=0.3, beta=0.5)
    res = simulate(torsional_bench(), TwoDOFController(None, fb), 1000.0, 15.0)
    print(res.status, abs(res.signals["u"]).max() <= 0.5 / 0.3)   # ok True
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from servofunnel.core.controller import FunnelError
from servofunnel.core.feedback.funnel import Funnel
from servofunnel.core.feedback.higher_order import ErrorVariableController
from servofunnel.core.reference import Reference
from servofunnel.errors import positive_number

__all__ = [
    "SampledFunnelController",
    "SampledFunnelDesign",
    "SamplingTimeError",
    "SamplingTimeWarning",
    "sampled_funnel_design",
]

_TAU_ACTIONS = ("warn", "raise", "ignore")


class SamplingTimeWarning(UserWarning):
    """The sampling time exceeds the admissible ``tau_max`` of the sampled-data design."""


class SamplingTimeError(FunnelError):
    """The sampling time exceeds the admissible ``tau_max`` (raised on request)."""


def _positive(value, name: str) -> float:
    return positive_number(value, name, FunnelError)


def _lambda(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FunnelError(f"{name} must be a number in (0, 1), got {value!r}") from None
    if not 0.0 < v < 1.0:
        raise FunnelError(f"{name} must be in (0, 1), got {value!r}")
    return v


@dataclass(frozen=True)
class SampledFunnelDesign:
    """The numbers of the sampled-data design (Lanza et al.).

    Attributes
    ----------
    beta : float
        Gain ``2 kappa_0 / (g_min inf phi)`` (input units).
    kappa0, kappa1 : float
        Drift bound with ``u = 0`` (given) and with the largest input ``beta / lambda``,
        in 1/s.
    tau_max : float
        Admissible sampling time ``min(kappa_0 / kappa_1^2, (1 - lambda) / kappa_0)`` in s.
    lam : float
        Activation threshold.
    g_min, g_max : float
        Bounds of the high-frequency gain used.
    phi_inf, phi_sup : float
        ``inf phi = 1 / sup psi`` and ``sup phi = 1 / inf psi``.
    """

    beta: float
    kappa0: float
    kappa1: float
    tau_max: float
    lam: float
    g_min: float
    g_max: float
    phi_inf: float
    phi_sup: float

    @property
    def u_max(self) -> float:
        """The input bound ``beta / lambda``."""
        return self.beta / self.lam

    @property
    def rate_min(self) -> float:
        """The lowest sampling rate ``1 / tau_max`` in Hz that the bound guarantees."""
        return 1.0 / self.tau_max

    def check(self, tau: float, action: str = "warn") -> bool:
        """Return whether ``tau <= tau_max``; otherwise warn or raise (``action``).

        Parameters
        ----------
        tau : float
            The sampling time in s (> 0).
        action : {"warn", "raise", "ignore"}
            What to do when ``tau > tau_max``: emit :class:`SamplingTimeWarning`, raise
            :class:`SamplingTimeError`, or only return ``False``.

        Raises
        ------
        SamplingTimeError
            Under ``action="raise"`` when ``tau > tau_max``.
        """
        tau = _positive(tau, "SampledFunnelDesign.check: tau")
        if action not in _TAU_ACTIONS:
            raise FunnelError(
                f"SampledFunnelDesign.check: action must be one of {_TAU_ACTIONS}, got {action!r}"
            )
        if tau <= self.tau_max:
            return True
        msg = (
            f"sampling time tau = {tau:.6g} s ({1.0 / tau:.6g} Hz) exceeds the admissible "
            f"tau_max = {self.tau_max:.6g} s ({self.rate_min:.6g} Hz) of the sampled-data "
            f"funnel design (beta = {self.beta:.6g}, lambda = {self.lam:g}, kappa0 = "
            f"{self.kappa0:.6g} 1/s, kappa1 = {self.kappa1:.6g} 1/s): the funnel is not "
            f"guaranteed between samples"
        )
        if action == "raise":
            raise SamplingTimeError(msg)
        if action == "warn":
            warnings.warn(msg, SamplingTimeWarning, stacklevel=3)
        return False

    def __str__(self) -> str:
        return (
            f"SampledFunnelDesign(beta={self.beta:.6g}, kappa1={self.kappa1:.6g} 1/s, "
            f"tau_max={self.tau_max:.6g} s = 1/({self.rate_min:.6g} Hz), u_max={self.u_max:.6g})"
        )


def sampled_funnel_design(
    kappa0: float, g_min: float, g_max: float, funnel: Funnel, lam: float
) -> SampledFunnelDesign:
    """Compute ``beta``, ``kappa_1`` and ``tau_max`` of the sampled-data funnel controller.

    Parameters
    ----------
    kappa0 : float
        Bound (> 0, in 1/s) on ``||w_r'(t)||`` while ``u = 0`` and ``||w_r|| <= 1``: from
        ``sup |f|``, ``sup phi``, the reference's derivatives and ``psi'``.
    g_min, g_max : float
        Bounds ``0 < g_min <= g_max`` of the high-frequency gain (``y^(r)`` per input unit,
        in the sense ``v^T G v >= g_min ||v||^2``, ``||G|| <= g_max``).
    funnel : Funnel
        The funnel; needs known ``inf`` and ``sup`` (both > 0).
    lam : float
        Activation threshold in ``(0, 1)``.

    Returns
    -------
    SampledFunnelDesign

    Raises
    ------
    FunnelError
        On an argument out of range or a funnel without known bounds.
    """
    k0 = _positive(kappa0, "sampled_funnel_design: kappa0")
    gmin = _positive(g_min, "sampled_funnel_design: g_min")
    gmax = _positive(g_max, "sampled_funnel_design: g_max")
    if gmax < gmin:
        raise FunnelError(f"sampled_funnel_design: g_max must be >= g_min = {gmin:g}, got {gmax:g}")
    lam = _lambda(lam, "sampled_funnel_design: lam")
    if not isinstance(funnel, Funnel):
        raise TypeError(f"sampled_funnel_design: funnel must be a Funnel, got {funnel!r}")
    if funnel.inf is None or funnel.sup is None:
        raise FunnelError(
            "sampled_funnel_design: the funnel's inf and sup must be known "
            f"(got inf={funnel.inf!r}, sup={funnel.sup!r}); pass them to CallableFunnel"
        )
    phi_inf, phi_sup = 1.0 / funnel.sup, 1.0 / funnel.inf
    beta = 2.0 * k0 / (gmin * phi_inf)
    kappa1 = k0 + phi_sup * gmax * beta / lam
    tau_max = min(k0 / kappa1**2, (1.0 - lam) / k0)
    return SampledFunnelDesign(
        beta=beta,
        kappa0=k0,
        kappa1=kappa1,
        tau_max=tau_max,
        lam=lam,
        g_min=gmin,
        g_max=gmax,
        phi_inf=phi_inf,
        phi_sup=phi_sup,
    )


class SampledFunnelController(ErrorVariableController):
    """Sampled-data funnel controller (Lanza et al.), relative degree 1 or 2.

    ``u_k = 0`` if ``||w_r(t_k)|| < lambda``, else ``-sign beta w_r / ||w_r||^2``, held over
    the sample (the simulator's zero-order hold). A drop-in feedback part of
    :class:`~servofunnel.core.twodof.TwoDOFController` (same log names as the paper's
    controller).

    Parameters
    ----------
    reference : Reference
        ``y_ref`` (m outputs); derivatives up to ``r - 1`` are used exactly.
    funnel : Funnel
        The funnel radius ``psi``.
    lam : float, optional
        Activation threshold in ``(0, 1)``; default: ``design.lam``, else 0.5.
    beta : float, optional
        Gain (> 0, input units); default: ``design.beta`` (required without a design).
    design : SampledFunnelDesign, optional
        The worst-case design; when given, :meth:`reset` and :meth:`sample_block` check
        the sampling time against ``design.tau_max``.
    relative_degree : {1, 2}
        ``r``.
    derivatives : {"estimate", "measured"}
        For ``r = 2``: ``e'`` from the observer of
        :class:`~servofunnel.core.feedback.higher_order.DerivativeObserver` (``inp = y``) or
        measured (``inp = [y; y']``).
    bandwidth : float
        Observer bandwidth in rad/s (``inf``: backward difference). Default ``inf``.
    on_tau_violation : {"warn", "raise", "ignore"}
        Action when the sampling time exceeds ``design.tau_max``.
    on_boundary : {"raise", "saturate"}
        :meth:`step` raises :class:`~servofunnel.core.feedback.FunnelViolation` when some
        ``||w_k|| >= 1`` (after logging), or only flags ``outside``.
    max_gain : float
        Clamp of ``alpha`` inside ``w_2`` (``r = 2``), in ``(1, 1e300]``.
    sign : {+1, -1}
        Sign of the high-frequency gain.

    Attributes
    ----------
    log_names : tuple of str
        ``y_ref, e, psi, gain, outside, u_fb, u`` (``gain = beta / ||w_r||^2`` when active,
        0 otherwise), then ``w_norm`` (``||w_1|| .. ||w_r||``), ``active`` (1 while
        ``||w_r|| >= lambda``) and for ``r = 2`` the derivative used, ``e_d1``.

    Raises
    ------
    FunnelError
        On an argument out of range.
    """

    law_parameter_names = ("beta", "lam")
    law_log_fields = (("active", 1),)
    block_name = "sampled_funnel"

    def __init__(
        self,
        reference: Reference,
        funnel: Funnel,
        *,
        lam: float | None = None,
        beta: float | None = None,
        design: SampledFunnelDesign | None = None,
        relative_degree: int = 1,
        derivatives: str = "estimate",
        bandwidth: float = math.inf,
        on_tau_violation: str = "warn",
        on_boundary: str = "raise",
        max_gain: float = 1e3,
        sign: int = +1,
    ):
        if relative_degree not in (1, 2) or isinstance(relative_degree, bool):
            raise FunnelError(
                f"SampledFunnelController.relative_degree must be 1 or 2, got {relative_degree!r}"
            )
        args = (relative_degree, derivatives, bandwidth, on_boundary, max_gain, sign)
        super().__init__(reference, funnel, *args)
        if design is not None and not isinstance(design, SampledFunnelDesign):
            raise TypeError(
                f"SampledFunnelController.design must be a SampledFunnelDesign, got {design!r}"
            )
        if on_tau_violation not in _TAU_ACTIONS:
            raise FunnelError(
                f"SampledFunnelController.on_tau_violation must be one of {_TAU_ACTIONS}, "
                f"got {on_tau_violation!r}"
            )
        if lam is None:
            lam = design.lam if design is not None else 0.5
        if beta is None:
            if design is None:
                raise FunnelError("SampledFunnelController: give beta (> 0) or a design")
            beta = design.beta
        self.lam = _lambda(lam, "SampledFunnelController.lam")
        self.beta = _positive(beta, "SampledFunnelController.beta")
        self.design = design
        self.on_tau_violation = on_tau_violation

    def __repr__(self) -> str:
        return (
            f"SampledFunnelController({self.reference!r}, {self.funnel!r}, lam={self.lam!r}, "
            f"beta={self.beta!r}, relative_degree={self.relative_degree}, "
            f"derivatives={self.derivatives!r})"
        )

    @property
    def u_max(self) -> float:
        """The input bound ``beta / lambda``."""
        return self.beta / self.lam

    def input_law(self, w_r, p_law, max_gain):
        """``u = -beta w_r / ||w_r||^2`` while ``||w_r|| >= lambda``, else 0; logs ``active``.

        Parameters
        ----------
        w_r : casadi.SX
            The last error variable (m).
        p_law : casadi.SX
            The law parameters (:attr:`law_parameter_names`).
        max_gain : casadi.SX
            The gain clamp.
        """
        beta, lam = p_law[0], p_law[1]
        n2 = ca.sumsqr(w_r)
        active = n2 >= lam * lam
        gain = ca.if_else(active, beta / ca.fmax(n2, 1e-300), 0.0)
        return -gain * w_r, gain, [ca.if_else(active, 1.0, 0.0)]

    def law_parameters(self) -> np.ndarray:
        """``[beta, lambda]``."""
        return np.array([self.beta, self.lam])

    def _check_period(self, dt, where):
        """Check ``dt`` like every controller, then against ``design.tau_max`` (if any)."""
        dt = super()._check_period(dt, where)
        if self.design is not None and dt is not None:
            self.design.check(dt, self.on_tau_violation)
        return dt
