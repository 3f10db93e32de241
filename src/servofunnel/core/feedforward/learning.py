"""Learning feedforward, safeguarded by the funnel (beyond the paper).

The paper tunes the feedforward's two factors by hand:
``u = f_act u_ffw + f_fric + u_fb``. :class:`LearningFeedforward` estimates them online
instead, from the data the loop already has, while a funnel feedback keeps the error in
its funnel whatever the current estimate is:

.. code-block:: text

    u_k   = theta_k^T phi_k + u_fb,k,      phi_k = [u_ffw,k ; s_k]
    s_k   = v / max(|v|, v_eps),  v = y_ref^(d)(t_k)     (direction of motion)
    eps_k = u_fb,k                                        (what the feedforward missed)
    update only while |v| >= v_eps  (otherwise theta and P are kept)
    K     = P phi / (rho + phi^T P phi)
    theta_{k+1} = clip(theta_k + K eps_k, lower, upper)
    P_{k+1}     = (P - K phi^T P) / rho',   rho' = rho if trace(P) <= p_max else 1

``theta = (f_act, f_fric)``. This is recursive least squares with exponential forgetting
``rho`` on the input balance "the input the plant needed = the input applied", with the
feedback's share as the prediction error (feedback-error learning): when the model is
right the funnel feedback has nothing systematic left to do. The motion direction is
taken from the reference, ``d = 0`` when the output is a velocity (the paper's
``y = phi1'``: Coulomb friction acts against ``sign(phi1')``), ``d = 1`` for an angle
output; using the reference rather than the measured signal keeps measurement noise out of
the regressor (no errors-in-variables bias). Learning pauses while ``|v| < v_eps``: near
standstill the friction coordinate sticks and the friction force is whatever holds it (up
to the breakaway level), not ``f_fric s``; updating there (tried: the paper's reference
creeps out of rest, ``|y_ref| < 0.05`` rad/s for the first 2 s) attributes the breakaway
effort to tiny regressors and throws the estimate far off before the motion starts.
Forgetting is suspended while ``trace(P) > p_max``, so the covariance stays bounded when
the regressor is not exciting (at constant speed ``u_ffw = 0`` and only ``f_fric`` is
informed). The projection onto
``[lower, upper]`` keeps the feedforward bounded, and the funnel feedback does the rest:
the scheme is safe as long as the feedback keeps ``||e|| < psi`` for a bounded
feedforward, which is the funnel controller's property.

The whole update (the feedback's law, RLS with the 2x2 covariance, the projection, the
combined input) is one law of :class:`~servofunnel.core.controller.SampledController`: the
sample block runs in the simulator's compiled loop, and :meth:`LearningFeedforward.step`
calls the same expression compiled as one kernel (the feedback's law included, so the
feedback object itself is not stepped); the online feedforward is solved one step per
sample in Python and passed in. The feedback's raise policy applies (``on_boundary``), and
every step refuses non-finite measurements (see :mod:`servofunnel.core.controller`).

Run by run: :attr:`theta` after a run (or ``result.signals["f_act_hat"][-1]``) is the
starting point of the next (``theta0=``), giving an iteration across repeated runs of the
same reference.

Example
-------
.. code-block:: python

    from servofunnel.sim.bench import torsional_bench
    from servofunnel.core.feedback import FunnelController, paper_funnel
    from servofunnel.core.feedforward import LearningFeedforward, ServoConstraintFeedforward
    from servofunnel.core.reference import paper_reference
    from servofunnel.sim.simulator import simulate
    from servofunnel.core.systems import torsional_oscillator

    ref = paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1e-3)
    fb = FunnelController(ref, paper_funnel("P_fb6"), on_boundary="saturate")
    ctrl = LearningFeedforward(ffw, fb, theta0=(0.3, 0.0))       # start from P_ffw1
    res = simulate(torsional_bench(), ctrl, 1000.0, 15.0)
    print(res.signals["f_act_hat"][-1], res.signals["f_fric_hat"][-1])   # ~0.08, ~0.16
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core.controller import (
    RelativeDegreeWarning,
    SampledController,
    Signal,
    relative_degree_mismatch,
)
from servofunnel.core.feedforward.table import feedforward_on_grid
from servofunnel.core.protocols import Feedforward, FeedforwardLookup, is_online
from servofunnel.errors import finite_number

__all__ = ["LEARNING_LOG_NAMES", "LearningError", "LearningFeedforward", "feedforward_signal"]

#: Log signals, in order: the two-degree-of-freedom controller's, then the estimates.
LEARNING_LOG_NAMES: tuple[str, ...] = (
    "y_ref",
    "e",
    "psi",
    "gain",
    "outside",
    "u_ffw",
    "u_fb",
    "u",
    "newton_iters",
    "f_act_hat",
    "f_fric_hat",
    "direction",
    "rls_trace",
)


def feedforward_signal(feedforward: Feedforward | FeedforwardLookup, m: int, name: str) -> Signal:
    """The feedforward as an exogenous signal ``[u_ffw (m), newton_iters]``.

    On a run's grid it is solved once (:func:`feedforward_on_grid`) and cached for repeated
    runs on the same grid; in a Python step it is the online solver's next step (which
    checks that ``t`` is its next grid point) or the table read at ``t``.

    Parameters
    ----------
    feedforward : Feedforward or FeedforwardLookup
        An online solver or a lookup table.
    m : int
        Number of inputs.
    name : str
        Name of the signal in the law's ``w``.
    """
    cache: list = [None]

    def grid(t_grid: np.ndarray) -> np.ndarray:
        n = len(t_grid)
        key = (n, float(t_grid[0]), float(t_grid[-1])) if n else (0,)
        if cache[0] is None or cache[0][0] != key:
            u, iters = feedforward_on_grid(feedforward, t_grid, m)
            table = np.column_stack([u, iters])
            table.setflags(write=False)
            cache[0] = (key, table)
        return cache[0][1]

    if is_online(feedforward):
        step = feedforward.step

        if m == 1:

            def fill(t: float, out: np.ndarray) -> None:
                out[0] = step(t)[0]
                out[1] = feedforward.last_iterations
        else:

            def fill(t: float, out: np.ndarray) -> None:
                out[:m] = step(t)
                out[m] = feedforward.last_iterations
    else:

        def fill(t: float, out: np.ndarray) -> None:
            out[:m] = np.asarray(feedforward(t), dtype=float).reshape(m)
            out[m] = 0.0

    def at(t: float) -> np.ndarray:
        out = np.zeros(m + 1)
        fill(t, out)
        return out

    return Signal(name, m + 1, grid=grid, at=at, fill=fill)


def reset_feedforward(feedforward: Any, t0: float) -> None:
    """Restart an online feedforward at ``t0`` (a lookup table has no state).

    Parameters
    ----------
    feedforward : Feedforward, FeedforwardLookup or None
        The feedforward.
    t0 : float
        Start time in s.
    """
    if feedforward is not None and hasattr(feedforward, "reset"):
        try:
            feedforward.reset(t0)
        except TypeError:
            feedforward.reset()


class LearningError(ValueError):
    """An argument of :class:`LearningFeedforward` is out of range."""


def _finite(value, name: str) -> float:
    return finite_number(value, f"LearningFeedforward.{name}", LearningError)


def _pair(value, name: str) -> tuple[float, float]:
    try:
        a, b = value
    except (TypeError, ValueError):
        raise LearningError(
            f"LearningFeedforward.{name} must be a pair of numbers, got {value!r}"
        ) from None
    return _finite(a, f"{name}[0]"), _finite(b, f"{name}[1]")


def _rls_update(th: ca.SX, P: ca.SX, phi: ca.SX, eps: ca.SX, p: ca.SX) -> tuple[ca.SX, ca.SX]:
    """One projected RLS step; ``p = [rho, p_max, lo0, hi0, lo1, hi1]``."""
    rho, p_max = p[0], p[1]
    Pphi = ca.mtimes(P, phi)
    K = Pphi / (rho + ca.dot(phi, Pphi))
    th_new = th + K * eps
    lo = ca.vertcat(p[2], p[4])
    hi = ca.vertcat(p[3], p[5])
    th_new = ca.fmin(hi, ca.fmax(lo, th_new))
    rho_eff = ca.if_else(ca.trace(P) > p_max, 1.0, rho)
    P_new = (P - ca.mtimes(K, Pphi.T)) / rho_eff
    P_new = 0.5 * (P_new + P_new.T)  # keep it symmetric in floating point
    return th_new, P_new


class LearningFeedforward(SampledController):
    """``u = f_act_hat u_ffw + f_fric_hat s + u_fb`` with the factors learnt online by RLS.

    Parameters
    ----------
    feedforward : ServoConstraintFeedforward or FeedforwardTable
        The nominal inverse model (online solver or lookup table with ``reference``/``m``).
    feedback : SampledController
        The funnel feedback (``FunnelController``, ``SampledFunnelController``, ...), with
        a ``reference``; its law is part of this controller's law, its ``u_fb`` is the
        learning signal and its ``on_boundary`` policy applies.
    theta0 : pair of float
        Initial ``(f_act, f_fric)``, e.g. the paper's ``P_ffw1 = (0.3, 0.0)``.
    forgetting : float
        Forgetting factor ``rho`` in ``(0, 1]`` per sample. Default 0.9995 (memory about
        ``1 / (1 - rho) = 2000`` samples, 2 s at 1 kHz).
    p0 : pair of float
        Initial covariance diagonal (> 0) for ``f_act`` and ``f_fric`` (``f_act`` multiplies
        ``u_ffw`` in N m, about 1 on the paper's reference; ``f_fric`` a unit direction).
        Default (0.1, 0.1). It sets the initial adaptation gain, and the adaptation runs in
        closed loop with the feedback whose output is its error signal: with ``(1, 1)``
        the estimate started at ``(0.08, 0)`` swung to the projection bounds (``f_fric =
        1``) before settling at a wrong ``f_act = 0.56`` (measured, paper's bench at 1
        kHz, funnel P_fb6); with ``(0.1, 0.1)`` every start tried converged (tests).
    p_max : float
        Trace bound of the covariance above which forgetting is suspended (> 0). Default
        0.2 (the trace of the default ``p0``).
    lower, upper : pair of float
        Projection bounds of ``(f_act, f_fric)``; default ``(0, -1)`` and ``(1, 1)``.
        ``lower < upper`` componentwise, and ``theta0`` must lie inside.
    direction_order : int
        Order ``d >= 0`` of the reference derivative whose sign is the direction of motion
        of the friction coordinate: 0 for a velocity output (the paper's), 1 for an angle.
    v_eps : float
        Width (> 0, units of ``y_ref^(d)``) of the linear zone of the smooth sign, and the
        speed below which learning pauses. Default 0.5 (4 % of the paper's final speed).
    reference : Reference, optional
        Taken from the feedback when omitted.

    Attributes
    ----------
    log_names : tuple of str
        :data:`LEARNING_LOG_NAMES`: the two-degree-of-freedom controller's signals plus
        ``f_act_hat``, ``f_fric_hat`` (the estimates used at ``t_k``), ``direction``
        (``s_k``) and ``rls_trace`` (``trace P``); then the feedback's own extra signals
        (e.g. ``w_norm``).
    theta : numpy.ndarray
        The current estimate (after the latest :meth:`step`).

    Raises
    ------
    LearningError
        On an argument out of range (the message names it and the accepted range).
    """

    def __init__(
        self,
        feedforward: Feedforward | FeedforwardLookup,
        feedback: SampledController,
        *,
        theta0: Sequence[float] = (0.3, 0.0),
        forgetting: float = 0.9995,
        p0: Sequence[float] = (0.1, 0.1),
        p_max: float = 0.2,
        lower: Sequence[float] = (0.0, -1.0),
        upper: Sequence[float] = (1.0, 1.0),
        direction_order: int = 0,
        v_eps: float = 0.5,
        reference: Any | None = None,
    ):
        if feedforward is None:
            raise LearningError("LearningFeedforward.feedforward is required (the nominal model)")
        if feedback is None or not isinstance(feedback, SampledController):
            raise LearningError(
                "LearningFeedforward.feedback must be a SampledController such as "
                "FunnelController (the funnel feedback is the safeguard and the learning "
                f"signal), got {feedback!r}"
            )
        ref = (
            reference
            or getattr(feedback, "reference", None)
            or getattr(feedforward, "reference", None)
        )
        if ref is None:
            raise LearningError("LearningFeedforward: no reference (pass reference=)")
        if int(ref.m) != 1:
            raise LearningError(f"LearningFeedforward supports m = 1 output, got m = {ref.m}")
        self.theta0 = np.array(_pair(theta0, "theta0"))
        rho = _finite(forgetting, "forgetting")
        if not 0.0 < rho <= 1.0:
            raise LearningError(f"LearningFeedforward.forgetting must be in (0, 1], got {rho}")
        self.p0 = np.array(_pair(p0, "p0"))
        if np.any(self.p0 <= 0):
            raise LearningError(f"LearningFeedforward.p0 must be > 0, got {tuple(self.p0)}")
        pm = _finite(p_max, "p_max")
        if not pm > 0:
            raise LearningError(f"LearningFeedforward.p_max must be > 0, got {pm}")
        self.lower = np.array(_pair(lower, "lower"))
        self.upper = np.array(_pair(upper, "upper"))
        if np.any(self.lower >= self.upper):
            raise LearningError(
                f"LearningFeedforward.lower must be < upper componentwise, got lower = "
                f"{tuple(self.lower)}, upper = {tuple(self.upper)}"
            )
        if np.any(self.theta0 < self.lower) or np.any(self.theta0 > self.upper):
            raise LearningError(
                f"LearningFeedforward.theta0 = {tuple(self.theta0)} must lie in [lower, upper] = "
                f"[{tuple(self.lower)}, {tuple(self.upper)}]"
            )
        if (
            isinstance(direction_order, bool)
            or int(direction_order) != direction_order
            or not (0 <= direction_order <= ref.max_order)
        ):
            raise LearningError(
                f"LearningFeedforward.direction_order must be an integer in [0, "
                f"{min(ref.max_order, 99)}], got {direction_order!r}"
            )
        ve = _finite(v_eps, "v_eps")
        if not ve > 0:
            raise LearningError(f"LearningFeedforward.v_eps must be > 0, got {ve}")
        if getattr(feedforward, "m", 1) != 1:
            raise LearningError(f"feedforward has m = {feedforward.m}, expected 1")
        super().__init__(m=1, on_boundary=feedback.on_boundary)
        self.feedforward = feedforward
        self.feedback = feedback
        self.reference = ref
        self.forgetting = rho
        self.p_max = pm
        self.direction_order = int(direction_order)
        self.v_eps = ve
        self.needs_dt = feedback.needs_dt
        self.relative_degree = feedback.relative_degree
        self._p_rls = np.array(
            [rho, pm, self.lower[0], self.upper[0], self.lower[1], self.upper[1]]
        )
        fixed = set(LEARNING_LOG_NAMES)
        self._fb_fields = tuple(f for f in feedback.log_fields() if f[0] not in fixed)
        clash = {s.name for s in feedback.signals()} & {"learn_ffw", "learn_v"}
        if clash:
            raise LearningError(f"feedback signal names {sorted(clash)} are reserved")
        msg = relative_degree_mismatch(feedback, getattr(feedforward, "model", None))
        if msg:
            warnings.warn(msg, RelativeDegreeWarning, stacklevel=2)
        self._signals = (
            feedforward_signal(feedforward, 1, "learn_ffw"),
            Signal(
                "learn_v",
                1,
                grid=lambda tg: ref(tg, self.direction_order),
                symbolic=lambda t: ref.symbolic(t, self.direction_order),
                at=lambda t: ref(t, self.direction_order),
            ),
            *feedback.signals(),
        )

    def __repr__(self) -> str:
        return (
            f"LearningFeedforward(theta0={tuple(self.theta0)}, forgetting={self.forgetting}, "
            f"p0={tuple(self.p0)}, direction_order={self.direction_order})"
        )

    @property
    def theta(self) -> np.ndarray:
        """The current estimate ``(f_act, f_fric)`` (a view of the state after a step)."""
        if self._kernel is None or not self._ready:
            return self.theta0.copy()
        return self._x[0:2]

    # ------------------------------------------------------------------ symbolic core
    def _x0(self) -> np.ndarray:
        """Initial learning state ``[theta (2); P (4, column-major)]``."""
        return np.concatenate([self.theta0, np.diag(self.p0).reshape(-1, order="F")])

    @staticmethod
    def _core(x: ca.SX, u_ffw: ca.SX, v: ca.SX, u_fb: ca.SX, p: ca.SX):
        """``(x_next, u, s, trace P)`` of one sample; ``p = [v_eps, rls params (6)]``."""
        th = x[0:2]
        P = ca.reshape(x[2:6], 2, 2)
        s = v / ca.fmax(ca.fabs(v), p[0])
        phi = ca.vertcat(u_ffw, s)
        u = ca.dot(th, phi) + u_fb
        th_new, P_new = _rls_update(th, P, phi, u_fb, p[1:7])
        learn = ca.fabs(v) >= p[0]  # only while the motion is established (module docstring)
        th_new = ca.if_else(learn, th_new, th)
        P_new = ca.if_else(learn, P_new, P)
        return ca.vertcat(th_new, ca.reshape(P_new, 4, 1)), u, s, ca.trace(P)

    # ------------------------------------------------------------------ the law
    @property
    def n_x(self) -> int:
        """``[theta (2); P (4)]`` and the feedback's state."""
        return 6 + self.feedback.n_x

    @property
    def n_in(self) -> int:
        """The feedback's measurement size."""
        return self.feedback.n_in

    def log_fields(self) -> tuple[tuple[str, int], ...]:
        """:data:`LEARNING_LOG_NAMES` (one entry each), then the feedback's extra fields."""
        return (*((n, 1) for n in LEARNING_LOG_NAMES), *self._fb_fields)

    def signals(self):
        """``learn_ffw = [u_ffw, newton_iters]``, ``learn_v = y_ref^(d)``, the feedback's."""
        return self._signals

    def parameters(self, dt):
        """``[v_eps, rho, p_max, lower/upper (4)]`` and the feedback's parameters.

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        return np.concatenate([[self.v_eps], self._p_rls, self.feedback.parameters(dt)])

    def initial_state(self, dt):
        """``[theta0; diag(p0)]`` and the feedback's initial state.

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        return np.concatenate([self._x0(), self.feedback.initial_state(dt)])

    def law(self, t, x, y, w, p):
        """The feedback's law, then the projected RLS step on its ``u_fb``.

        Parameters
        ----------
        t, x, y, p : casadi.SX
            Sample time, state, measurement and parameters (:meth:`SampledController.law`).
        w : dict of str to casadi.SX
            The exogenous signals by name (:meth:`signals`).
        """
        fb = self.feedback
        x_fb_next, u_fb, lfb = fb.law(t, x[6:], y, w, p[7:])
        named = {f[0]: v for f, v in zip(fb.log_fields(), lfb, strict=True)}
        ffw = w["learn_ffw"]
        x_next, u, s, tr = self._core(x[:6], ffw[0], w["learn_v"][0], u_fb[0], p[:7])
        default = {"e": y[:1] - named["y_ref"], "psi": ca.SX(np.nan), "gain": ca.SX(0.0)}
        default["outside"] = ca.SX(0.0)
        pick = [named.get(k, default.get(k)) for k in ("y_ref", "e", "psi", "gain", "outside")]
        extra = [named[f[0]] for f in self._fb_fields]
        log = (*pick, ffw[0], u_fb, u, ffw[1], x[0], x[1], s, tr, *extra)
        return ca.vertcat(x_next, x_fb_next), u, log

    def violation(self, t, initial=False, signals=None):
        """The feedback's violation, read from this controller's log.

        Parameters
        ----------
        t : float
            The sample time.
        initial : bool
            Whether it is the first sample of a run.
        signals : dict, optional
            Logged signals by base name (default :attr:`last`).
        """
        return self.feedback.violation(t, initial, self.last if signals is None else signals)

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Reset the feedforward and the estimate (to ``theta0``, covariance ``p0``).

        Parameters
        ----------
        t0 : float
            Start time in s.
        dt : float, optional
            Sampling period in s (required when the feedback needs it).
        """
        super().reset(t0, dt)
        reset_feedforward(self.feedforward, self.t0)
