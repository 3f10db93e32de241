"""A funnel and an input scale for an output of any relative degree, checked on the nominal model.

The funnel controller of relative degree ``r``
(:class:`~servofunnel.core.feedback.HigherOrderFunnelController`) follows Berger, Ilchmann
and Ryan, *Funnel control of nonlinear systems*, Math. Control Signals Syst. 33 (2021)
151-194: one funnel ``psi`` and the error variables

.. code-block:: text

    w_1 = e / psi,   w_k = e^(k-1) / psi + alpha(||w_{k-1}||^2) w_{k-1},
    u = -scale alpha(||w_r||^2) w_r

The guarantee needs every ``||w_k|| < 1`` at all times, so every estimated derivative
``e^(j)``, ``j < r``, must stay below ``psi`` in its own unit. A funnel per derivative
(Berger, Le and Reis, *Funnel control for nonlinear systems with known strict relative
degree*, Automatica 87 (2018) 345-357) would let each derivative have its own width; it is
not implemented here, so this helper sizes the one funnel for the largest of them.

What limits a setting, in the order :func:`propose_funnel` uses it:

1. **Derivative noise.** The derivatives come from the sampled error through the
   :class:`~servofunnel.core.feedback.higher_order.DerivativeObserver` at ``bandwidth``;
   white sensor noise of standard deviation ``sigma`` on ``y`` gives stationary standard
   deviations ``sigma_j`` of the estimate of ``e^(j)`` (exactly, from the observer's
   discrete Lyapunov equation), growing roughly like ``sigma bandwidth^j``. The asymptotic
   width ``c`` starts at ``noise_margin * (sigma_0 + ... + sigma_{r-1})``.
2. **The initial error variables.** The observer starts with the output at rest
   (``e^(j)(t0) = -y_ref^(j)(t0)``), so ``psi(t0) = s + c`` starts at twice their sum.
3. **The input bound.** ``|u_fb| = scale alpha ||w_r||``; at ``||w_r||^2 = 3/4``
   (``alpha = 4``) this is ``3.5 scale``, and ``scale`` starts at ``input_bound / 35``
   (a tenth of the bound there).
4. **The nominal check.** The proposal is simulated on the nominal model: the
   servo-constraint feedforward (implicit Euler at the loop's step) plus the funnel
   feedback, the input held over each sample, the plant integrated with ``substeps``
   classical Runge-Kutta steps per sample, white noise ``sigma`` on the sampled output.
   While some ``||w_k||`` reaches 1 (or a value turns non-finite), the scale is divided
   by four and the funnel widened (``s`` and ``c`` times 1.5), at most ``max_tries``
   times: a feedback that is too strong for the dynamics it cannot see (see below) is the
   usual cause, noise the other.

The result says whether the last proposal held (:attr:`FunnelProposal.holds`) and keeps
every try; it holds on the nominal model only: friction, quantisation, delays and model
errors of a real bench are not in the check (run the experiment on its bench for that).
An output whose relative degree is reached only through a small coupling (e.g. dampers
in a chain: their zeros lie at ``-k/d``) needs a feedback far slower than those zeros;
the funnel then mostly guards a feedforward that does the tracking.

Units: ``scale`` and ``input_bound`` are in the model's input units (e.g. N m). On a bench
whose actuator applies ``gain`` model units per command unit, the feedback's
``scale`` in command units is ``scale / gain``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from servofunnel.core.controller import FunnelError, FunnelViolation
from servofunnel.core.feedback.funnel import ExponentialFunnel
from servofunnel.core.feedback.higher_order import DerivativeObserver, HigherOrderFunnelController
from servofunnel.errors import positive_number

__all__ = ["FunnelProposal", "TuningTry", "derivative_noise", "propose_funnel"]


@dataclass(frozen=True)
class TuningTry:
    """One nominal check of :func:`propose_funnel`.

    Attributes
    ----------
    s, q, c : float
        The exponential funnel ``psi = s exp(-q t) + c`` (output units).
    scale : float
        Input scale (model input units).
    holds : bool
        Whether every ``||w_k|| < 1`` over the whole check.
    t_exit : float or None
        Time (s) at which the check ended early, else ``None``.
    reason : str
        ``"held"``, or what ended it (the violation's message, or a non-finite value).
    max_w_norm : float
        Largest ``||w_k||`` seen.
    max_u_fb : float
        Largest ``|u_fb|`` seen (model input units).
    """

    s: float
    q: float
    c: float
    scale: float
    holds: bool
    t_exit: float | None
    reason: str
    max_w_norm: float
    max_u_fb: float


@dataclass(frozen=True)
class FunnelProposal:
    """A funnel, scale and observer bandwidth for one output, with its nominal check.

    Attributes
    ----------
    relative_degree : int
        ``r`` of the output.
    funnel : ExponentialFunnel
        The proposed funnel (of the last try).
    scale : float
        The proposed input scale, model input units.
    bandwidth : float
        Observer bandwidth, rad/s.
    noise_levels : tuple of float
        ``sigma_0 .. sigma_{r-1}``: standard deviation of the observer's estimate of
        ``e, e', ..., e^(r-1)`` caused by the sensor noise alone (output units / s^j).
    holds : bool
        Whether the last try held on the nominal model.
    tries : tuple of TuningTry
        Every check, in order.
    """

    relative_degree: int
    funnel: ExponentialFunnel
    scale: float
    bandwidth: float
    noise_levels: tuple[float, ...]
    holds: bool
    tries: tuple[TuningTry, ...]

    def controller(self, reference, **kwargs) -> HigherOrderFunnelController:
        """The :class:`HigherOrderFunnelController` of this proposal.

        Parameters
        ----------
        reference : Reference
            The output reference.
        **kwargs
            Further keyword arguments (e.g. ``on_boundary``, ``max_gain``).
        """
        return HigherOrderFunnelController(
            reference,
            self.funnel,
            relative_degree=self.relative_degree,
            bandwidth=self.bandwidth,
            scale=self.scale,
            **kwargs,
        )


def derivative_noise(order: int, dt: float, bandwidth: float, noise_std: float) -> np.ndarray:
    """Stationary standard deviations of the observer's derivative estimates under noise.

    The observer ``xi_k = (I - L C) A xi_{k-1} + L e_k`` driven by white noise of
    standard deviation ``noise_std`` on ``e_k``: the stationary covariance ``P`` solves
    ``P = F P F^T + noise_std^2 L L^T`` with ``F = (I - L C) A``.

    Parameters
    ----------
    order : int
        Relative degree ``r`` (>= 1).
    dt : float
        Sampling period, s.
    bandwidth : float
        Observer bandwidth, rad/s (finite, > 0).
    noise_std : float
        Standard deviation of the output noise (>= 0), output units.

    Returns
    -------
    numpy.ndarray, shape (r,)
        ``sigma_0 .. sigma_{r-1}``.

    Raises
    ------
    FunnelError
        On an infinite bandwidth (the deadbeat observer is not stable in this sense: its
        noise gain is finite, but use a finite bandwidth for a proposal) or a negative
        ``noise_std``.
    """
    if not (math.isfinite(float(bandwidth)) and bandwidth > 0):
        raise FunnelError(f"bandwidth must be finite and > 0 rad/s, got {bandwidth!r}")
    if not (math.isfinite(float(noise_std)) and noise_std >= 0):
        raise FunnelError(f"noise_std must be finite and >= 0, got {noise_std!r}")
    obs = DerivativeObserver(order, dt, bandwidth)
    r = obs.order
    C = np.zeros((1, r))
    C[0, 0] = 1.0
    F = (np.eye(r) - np.outer(obs.L, C)) @ obs.A
    P = solve_discrete_lyapunov(F, noise_std**2 * np.outer(obs.L, obs.L))
    return np.sqrt(np.clip(np.diag(P), 0.0, None))


def _positive(value, name: str) -> float:
    return positive_number(value, f"propose_funnel: {name}", FunnelError)


def _stepper(model, dt: float, substeps: int) -> ca.Function:
    """``x_next = step(x, u)``: classical RK4 with ``substeps`` steps, the input held."""
    ode = model.functions["ode"]
    x = ca.SX.sym("x", 2 * model.n)
    u = ca.SX.sym("u", model.m)
    p = ca.DM(model.p_default)
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = ode(xk, u, p)
        k2 = ode(xk + h / 2 * k1, u, p)
        k3 = ode(xk + h / 2 * k2, u, p)
        k4 = ode(xk + h * k3, u, p)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(
        "nominal_step", [x, u], [xk, model.functions["h"](x[: model.n], x[model.n :], p)]
    )


def _check(model, reference, ffw, fb, rate, t_end, noise_std, substeps, seed):
    from servofunnel.core.twodof import TwoDOFController

    dt = 1.0 / rate
    step = _stepper(model, dt, substeps)
    ctrl = TwoDOFController(ffw, fb)
    t0 = 0.0
    ctrl.reset(t0, dt)
    x = np.concatenate([model.q0, model.v0])
    rng = np.random.default_rng(seed)
    n_steps = round((t_end - t0) * rate)
    max_w = max_u = 0.0
    for k in range(n_steps + 1):
        t = t0 + k * dt
        _, y = step(x, np.zeros(model.m))
        y = np.asarray(y, dtype=float).reshape(-1) + noise_std * rng.standard_normal(model.m)
        try:
            u = np.asarray(ctrl.step(t, y), dtype=float).reshape(-1)
        except FunnelViolation as exc:
            return False, t, str(exc), max(max_w, 1.0), max_u
        last = ctrl.last or {}
        max_w = max(max_w, float(np.max(np.atleast_1d(last.get("w_norm", 0.0)))))
        max_u = max(max_u, float(np.max(np.abs(np.atleast_1d(last.get("u_fb", 0.0))))))
        xn, _ = step(x, u)
        x = np.asarray(xn, dtype=float).reshape(-1)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            return False, t, f"non-finite state or input at t = {t:.6g} s", max_w, max_u
    return True, None, "held", max_w, max_u


def propose_funnel(
    model,
    reference,
    rate: float,
    t_end: float,
    *,
    input_bound: float,
    noise_std: float = 0.0,
    bandwidth: float | None = None,
    q: float = 1.0,
    noise_margin: float = 3.0,
    max_tries: int = 8,
    substeps: int = 4,
    feedforward=None,
    seed: int = 0,
) -> FunnelProposal:
    """Propose a funnel, scale and bandwidth for a SISO output and check it on the model.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model (one input, one output), at rest at its ``q0``, ``v0``.
    reference : Reference
        ``y_ref`` with exact derivatives up to ``r - 1``.
    rate : float
        Loop rate, Hz (> 0).
    t_end : float
        End of the nominal check, s (> 0; the check starts at ``t = 0``).
    input_bound : float
        Largest feedback input wanted (> 0), model input units.
    noise_std : float
        Standard deviation of the white noise on the sampled output (>= 0), output units.
    bandwidth : float, optional
        Observer bandwidth in rad/s (> 0); default ``rate / 100``.
    q : float
        Decay rate of the funnel, 1/s (>= 0).
    noise_margin : float
        ``c`` starts at this multiple of ``sigma_0 + ... + sigma_{r-1}`` (> 0).
    max_tries : int
        Nominal checks at most (>= 1).
    substeps : int
        RK4 steps per sample of the nominal check (>= 1).
    feedforward : ServoConstraintFeedforward, optional
        The feedforward of the check (default: implicit Euler on ``model`` at ``1/rate``
        with Newton tolerance 1e-8); ``None`` uses the default.
    seed : int
        Seed of the check's noise.

    Returns
    -------
    FunnelProposal
        The last proposal and every try; :attr:`FunnelProposal.holds` says whether it
        held.

    Raises
    ------
    FunnelError
        On an argument out of range (named), or a model that is not SISO.
    """
    from servofunnel.core.feedforward import ServoConstraintFeedforward

    if model.m != 1 or model.n_out != 1:
        raise FunnelError(
            f"propose_funnel: needs one input and one output, the model has {model.m} "
            f"and {model.n_out}"
        )
    rate = _positive(rate, "rate")
    input_bound = _positive(input_bound, "input_bound")
    noise_margin = _positive(noise_margin, "noise_margin")
    if not (math.isfinite(float(noise_std)) and noise_std >= 0):
        raise FunnelError(f"propose_funnel: noise_std must be finite and >= 0, got {noise_std!r}")
    if not (math.isfinite(float(q)) and q >= 0):
        raise FunnelError(f"propose_funnel: q must be finite and >= 0 1/s, got {q!r}")
    for name, v in (("max_tries", max_tries), ("substeps", substeps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise FunnelError(f"propose_funnel: {name} must be an integer >= 1, got {v!r}")
    bw = rate / 100.0 if bandwidth is None else _positive(bandwidth, "bandwidth")
    t0 = 0.0
    if not (math.isfinite(float(t_end)) and t_end > t0):
        raise FunnelError(f"propose_funnel: t_end must be > 0 s, got {t_end!r}")
    (r,) = model.relative_degree()
    dt = 1.0 / rate
    sig = derivative_noise(r, dt, bw, noise_std) if r > 1 else np.array([float(noise_std)])
    y0 = float(np.asarray(model.functions["h"](model.q0, model.v0, model.p_default)).ravel()[0])
    init = abs(y0 - float(np.ravel(reference(t0))[0]))
    for j in range(1, r):
        init += abs(float(np.ravel(reference(t0, j))[0]))
    c = max(noise_margin * float(np.sum(sig)), 1e-6)
    s = max(2.0 * init - c, c)
    scale = input_bound / 35.0
    tries: list[TuningTry] = []
    for _ in range(max_tries):
        funnel = ExponentialFunnel(s, q, c)
        fb = HigherOrderFunnelController(
            reference, funnel, relative_degree=r, bandwidth=bw, scale=scale, on_boundary="raise"
        )
        ffw = feedforward or ServoConstraintFeedforward(model, reference, dt, tol=1e-8)
        ok, t_exit, reason, max_w, max_u = _check(
            model, reference, ffw, fb, rate, t_end, noise_std, substeps, seed
        )
        tries.append(TuningTry(s, q, c, scale, ok, t_exit, reason, max_w, max_u))
        if ok:
            break
        s, c, scale = 1.5 * s, 1.5 * c, scale / 4.0
    last = tries[-1]
    return FunnelProposal(
        relative_degree=r,
        funnel=ExponentialFunnel(last.s, last.q, last.c),
        scale=last.scale,
        bandwidth=bw,
        noise_levels=tuple(float(x) for x in sig),
        holds=last.holds,
        tries=tuple(tries),
    )
