"""Held-input feedforward: the value to hold over a sample, for every relative degree.

A sampled loop applies ``u_k`` unchanged over ``[t_k, t_{k+1})``. The servo-constraint
schemes (:mod:`servofunnel.core.feedforward.servo`) compute ``u_{k+1}`` as an
approximation of the continuous inverse input at ``t_{k+1}``: accurate *at the instants*,
but held from there the continuous model tracks ``y_ref`` only to first order in ``dt``
whatever the scheme's own order. :class:`HeldInputFeedforward` computes the value to hold,
by one of three methods.

``method="exact"`` (the default at relative degree 1)
    The held value that lands the continuous nominal model on ``y_ref(t_{k+1})``: with the
    model integrated over the sample inside the Newton residual (``substeps`` classical
    Runge-Kutta steps, symbolic, so that Newton has the exact Jacobian),

    .. code-block:: text

        x_{k+1} = Phi_dt(x_k, u_k),      h(x_{k+1}) = y_ref(t_{k+1})      (m equations in u_k)

    Applied to the continuous model, the held input reproduces ``y_ref`` at every sample
    instant up to the integrator's error, ``O((dt / substeps)^4)``, and the tolerance.

    Relative degree 1 only. For ``r >= 2`` the map from held inputs to the output at the
    samples has *sampling zeros* that tend to the roots of the Euler-Frobenius polynomials
    as ``dt -> 0`` (``-1`` for ``r = 2``, ``-2 -+ sqrt(3)`` for ``r = 3``; Astrom,
    Hagander, Sternby 1984, "Zeros of sampled systems", Automatica 20(1)); the exact held
    inverse has them as poles. Measured (``tests/core/feedforward/test_held.py``, the
    zero-order-hold discretisation's invariant zeros): the torsional oscillator's angle
    (``r = 2``) at 1 kHz has a sampling zero at ``-0.99996``: an alternating mode whose
    amplitude shrinks by 4e-5 per sample, i.e. hardly at all over a run; the three-mass chain's load
    velocity (``r = 3``, behaving as ``r = 5`` below its zeros at -750 and -1000 rad/s) has
    one at ``-5.39`` at 1 kHz (``-3.90`` at 10 kHz, ``-3.75`` at 100 kHz): the exact held
    inverse grows by 5.4 per sample. So ``"exact"`` refuses ``r >= 2``.
``method="midpoint"`` (the default at relative degree 2 and above, any relative degree)
    Hold the continuous inverse input at the interval's midpoint, ``u_k = u_c(t_k + dt /
    2)``. Why it works: over ``[t_k, t_{k+1})`` with ``m_k = t_k + dt/2``, ``u_c(t) = u_c(m_k)
    + u_c'(m_k) (t - m_k) + O(dt^2)``, so the hold error ``u_k - u_c`` has zero mean up to
    ``O(dt^2)``; the state error it leaves at ``t_{k+1}`` is ``int e^{A (t_{k+1} - s)} B
    (u_k - u_c(s)) ds = B O(dt^3) + A B u_c'(m_k) dt^3 / 12 + ...``, ``O(dt^3)`` per sample
    and so ``O(dt^2)`` globally, for any relative degree, and the held inverse has no
    sampling-zero poles: the continuous inverse is integrated forward and read, never
    inverted through the hold (its stability is that of the continuous zero dynamics).
    The held tracking error falls by 4 per halving of ``dt`` (measured on the continuous
    model, DOP853 per sample, at 4, 2, 1 ms: order 2.000 for the torsional angle, ``r =
    2``, 1.999 for the three-mass load velocity, ``r = 3``; 6.3e-7 rad and 3.9e-7 rad/s at
    1 kHz, where the paper's Euler scheme, held, gives 1.6e-3 and 2.3e-3). At ``r >= 2``
    the error has a closed form, ``y(t_k) - y_ref(t_k) = (dt^2 / 24) y_ref''(t_k) +
    O(dt^4)``: for the double integrator ``y'' = u`` by Taylor expansion (the midpoint hold
    integrates ``y''`` by the midpoint rule), and measured on the torsional angle (``r =
    2``), the three-mass load velocity (``r = 3``) and the middle of a three-mass chain
    (``r = 4``) to 5e-5, 2e-3 and 1e-6 of the error. The interval mean of ``u_c`` (a Gauss
    rule) is worse, ``dt^2 / 12``.
``method="midpoint4"`` (relative degree 2 and above)
    The midpoint method applied to the corrected reference ``y_ref - (dt^2 / 24)
    y_ref''`` (whose derivatives need the reference's up to ``r + 2``): the closed-form
    error cancels and the held tracking error is ``O(dt^4)``: 16 per halving, 3.1e-11 rad
    at 1 kHz on the torsional angle (``midpoint``: 6.3e-7), 8.4e-10 rad/s on the three-mass
    load velocity (a rounding floor; ``midpoint``: 3.9e-7).

    The continuous inverse: the normal-form inverse ``u_c = D(x)^{-1} (y_ref^{(r)}(t) -
    L_f^r h(x))`` (``D`` the decoupling matrix) on the state of the inverse model, which is
    integrated by ``substeps`` RK4 steps per sample on the grid shifted by ``dt / 2`` and
    projected back onto the constraint manifold ``L_f^j h(x) = y_ref^{(j)}``, ``j < r``,
    after each sample (a Gauss-Newton step, minimum-norm): without it, the ``r``
    integrators of the output direction would accumulate the truncation and rounding
    errors polynomially. Its error, ``O((dt / substeps)^4)``, is far below the hold's
    ``O(dt^2)`` (so it is not the limit), and it reads the reference, including the
    derivatives up to ``r``, at times ``<= t_k + dt/2`` only: causal, one step per sample
    like the other feedforwards. The RK4 steps must resolve the fastest zero-dynamics
    eigenvalue ``lambda`` (the inverse model's only non-zero eigenvalues, e.g. -1000 rad/s
    for the three-mass chain): by default ``substeps = max(4, ceil(10 dt |lambda|))``
    (``|lambda| h <= 0.1``; with ``|lambda| h = 0.25`` the three-mass chain's held error
    at 1 kHz was 8 % above its converged value), and a setting with ``dt |lambda| /
    substeps > 2.5`` (RK4's stability limit is 2.79) is refused. Why not the
    servo-constraint DAE by BDF2 on the shifted grid: its ``O(dt^2)`` input error at 1 kHz
    (``3.7e-5`` N m on the middle of the three-mass chain) would be the limit.

The actuator: ``delay`` and ``lag`` (a bench's command path)
    A sampled bench delays the command by ``d`` whole samples (the command sent at ``t_k``
    acts over ``[t_{k+d}, t_{k+d+1})``) and lags it by a first-order lag ``T tau' = w -
    tau`` from the held command ``w`` to the model input ``tau``. With ``delay=d`` the
    solver runs ``d`` samples ahead: the command sent at ``t_k`` is the held value of
    interval ``k + d`` (the reference is read ``d`` samples ahead; the first ``d`` values,
    for the intervals before the first command arrives, are dropped, so a start away from
    rest, ``u0 != 0``, leaves a transient of ``d`` samples). The lag is part of the plant
    the held value is computed for:

    * ``"exact"`` (relative degree 1): the lag state ``tau`` joins the model's, solved in
      closed form over each RK4 substep (``tau(s) = w + (tau_0 - w) exp(-s/T)``, the
      model integrated with that input; default ``h <= T / 4``), so the Newton residual
      lands the lagged model on ``y_ref(t_{k+1})``: the exact held-input discrete
      equivalent of model and lag. The command now has relative degree 2 and the held
      inverse one more pole, the lag's sampling zero ``z_0 = -(1 - e^{-x} - x e^{-x}) /
      (x - 1 + e^{-x})``, ``x = dt / T`` (the zero of the hold-equivalent of ``1 / (s (T s
      + 1))``; measured on the torsional velocity with ``T = 0.16`` ms: ``-0.188`` at 1
      kHz, ``-0.812`` at 10 kHz, ``-> -1`` from inside as ``dt / T -> 0``): inside the
      unit circle for every ``dt``, so the exact inverse stays stable, with an
      alternating mode that decays by ``|z_0|`` per sample.
    * ``"midpoint"``, ``"midpoint4"``: the lag is inverted exactly on the continuous
      inverse, ``w_c = u_c + T du_c/dt`` (``du_c/dt`` along the inverse model, with
      ``y_ref^{(r+1)}``), and ``w_c`` is held at the midpoints: the midpoint argument
      above, applied to model and lag (relative degree ``r + 1``), gives ``O(dt^2)``.
      Measured with ``T = 0.16`` ms, ``d = 1`` (exact hold of the linear model and lag, 4,
      2, 1, 0.5 ms): torsional angle order 2.00 (6.3e-7 rad at 1 ms), three-mass load
      velocity 2.00 (3.9e-7 rad/s). The error in closed form, from the zero-order hold's
      frequency response ``G_d(e^{s dt}) = sum_n (1 - e^{-s dt}) G(s_n) / (s_n dt)``,
      ``s_n = s + 2 pi j n / dt``: the term ``n = 0`` times the midpoint's ``e^{s dt/2}``
      is ``sinh(s dt/2) / (s dt/2) = 1 + (s dt)^2 / 24 + ...``, the ``dt^2 / 24 y_ref''``
      above, whatever the lag; the aliased terms ``n != 0``, with ``G(s_n) ~ D / (s_n^r (T
      s_n + 1))`` (``D`` the decoupling), add ``dt^{r+1} S_{r+1}(dt / T) D du_c/dt`` with
      ``S_{r+1}(x) = sum_{n != 0} 1 / ((2 pi j n)^{r+1} (1 + 2 pi j n / x))``. Without a lag
      ``S_3 = 0`` (odd), so at ``r = 2`` the next term is ``O(dt^4)``; with one, ``S_3(x) =
      1 / (12 x) - ((x/2) coth(x/2) - 1) / x^3`` (0.0046 at ``x = 6.25``), a ``dt^3`` term
      (checked on the torsional angle behind 0.16 ms: the two terms predict the error to
      1.3e-11 of 6.3e-7 rad at 1 ms, ``dt^2 / 24 y_ref''`` alone to 2.3e-9). At ``r >= 3``
      the aliased term is ``O(dt^4)``. So ``"midpoint4"``, which cancels the ``dt^2`` term
      only, is fourth order behind a lag at ``r >= 3`` (the three-mass load velocity: at its
      rounding floor, 6.7e-10 rad/s, from 4 ms on), but third order at ``r = 2``: measured
      8.6e-8, 1.6e-8, 2.3e-9, 2.3e-10 rad (torsional angle, 4 .. 0.5 ms; ``"midpoint"``: 1e-5
      .. 1.6e-7). Cancelling the ``dt^3`` term too would need ``D du_c/dt`` and its
      derivatives in the corrected reference (a state-dependent target); not done, and
      replacing it by ``y_ref'''`` (exact only without zero dynamics) gained 17 % on the
      torsional angle. At ``r = 1`` the aliased term is of order ``dt^2`` itself,
      ``S_2(x) = -x S_3(x)``: the error coefficient ``1/24 - x S_3(x)`` runs from ``-1/24``
      (``dt >> T``) to ``+1/24`` (``dt << T``), so a ``"midpoint"`` hold there converges at
      an apparent order of 2.8 over 4 .. 0.5 ms (0.16 ms lag); ``"exact"`` is the default.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from servofunnel.core.feedforward.arguments import (
    check_parameters,
    check_square,
    grid_steps,
    positive,
)
from servofunnel.core.feedforward.held_inverse import (
    CorrectedReference,
    held_flow,
    inverse_functions,
)
from servofunnel.core.feedforward.initial_values import InitialValueProblem
from servofunnel.core.feedforward.newton import NewtonFailure, at_floor
from servofunnel.core.feedforward.residual import lie_structure
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory
from servofunnel.core.feedforward.wellposed import WellPosedness, check_zero_dynamics
from servofunnel.core.kernels import compile_functions
from servofunnel.core.model import MultibodyModel

__all__ = ["HELD_METHODS", "HeldInputFeedforward"]

#: The methods of :class:`HeldInputFeedforward` (module docstring).
HELD_METHODS = ("exact", "midpoint", "midpoint4")

#: RK4 steps must keep ``|lambda| h`` below this (the real stability limit is 2.79).
_RK4_LIMIT = 2.5
#: ``|lambda| h`` of the default substeps of the midpoint method (RK4 error ~ (lambda h)^4).
_RK4_ACCURATE = 0.1


class HeldInputFeedforward:
    """Feedforward whose held input makes the continuous nominal model track ``y_ref``.

    An online feedforward (:class:`~servofunnel.core.protocols.Feedforward`: ``step``,
    ``reset``, ``solve``), usable wherever :class:`ServoConstraintFeedforward` is, e.g. in
    :class:`~servofunnel.core.twodof.TwoDOFController`. Three methods (module docstring):
    ``"exact"``, relative degree 1, lands on ``y_ref(t_{k+1})`` to the integrator's error;
    ``"midpoint"``, any relative degree, the continuous inverse input at ``t_k + dt/2``,
    held tracking error ``O(dt^2)``; ``"midpoint4"``, ``r >= 2``, the same for a corrected
    reference, ``O(dt^4)``. ``delay`` and ``lag`` make it compute the command for an
    actuator that delays and lags it.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model, ``n_out == m``, with a (vector) relative degree and stable zero
        dynamics at the initial point.
    reference : servofunnel.core.reference.Reference
        ``y_ref`` with ``m`` components; for ``"midpoint"`` with derivatives up to the
        relative degree.
    dt : float
        The sample period (the hold interval), ``> 0``.
    method : {None, "exact", "midpoint", "midpoint4"}
        ``None``: ``"exact"`` when every output has relative degree 1, else
        ``"midpoint"``. ``"exact"`` refuses ``r >= 2`` (the sampling zeros);
        ``"midpoint4"`` (fourth order) needs ``r >= 2`` and reference derivatives up to
        ``r + 2``.
    substeps : int, optional
        RK4 steps per sample, ``>= 1``: of the model inside the residual (``"exact"``,
        default 4) or of the inverse model (``"midpoint"``, default ``max(4, ceil(10 dt
        |lambda|))`` for the fastest zero-dynamics eigenvalue ``lambda``; refused if
        ``dt |lambda| / substeps > 2.5``).
    p : array_like, optional
        Model parameter vector (default ``model.p_default``).
    max_iter : int
        Maximum Newton updates (``"exact"``) or projection steps (``"midpoint"``) per
        sample, ``>= 1``.
    tol : float
        Tolerance on ``max_i |h_i(x_{k+1}) - y_ref,i| / (1 + |y_ref,i|)`` (``"exact"``)
        or on the constraint rows ``|L_f^j h_i - y_ref,i^(j)| / (1 + |y_ref,i^(j)|)``
        after the projection (``"midpoint"``, where a row at its rounding floor also
        passes, :mod:`servofunnel.core.feedforward.newton`), ``> 0``.
    x0 : tuple (q0, v0) of array_like, optional
        Initial state, checked for consistency; ``None``: the consistent rest state.
    t0 : float
        Start time.
    unstable_zero_dynamics : {"raise", "allow"}
        An output with unstable zero dynamics at the initial point is refused
        (:class:`~servofunnel.core.feedforward.wellposed.UnstableZeroDynamics`: the
        forward inverse diverges) unless ``"allow"``.
    delay : int
        The actuator's transport delay in whole samples, ``>= 0``: :meth:`step` at
        ``t_n`` returns the value held over ``[t_{n+d}, t_{n+d+1})`` (module docstring).
    lag : float, optional
        Time constant ``T`` in s (``>= 0``; ``0`` or ``None``: none) of a first-order lag
        ``T tau' = w - tau`` between the command ``w`` and the model input ``tau``; the
        command is computed through it (module docstring). With a lag ``"midpoint"``
        needs reference derivatives up to ``r + 1`` (``"midpoint4"``: ``r + 3``), and
        ``"exact"``'s default ``substeps`` is ``max(4, ceil(4 dt / T))``.

    Attributes
    ----------
    method : str
        The method used.
    substeps : int
        The RK4 steps per sample used.
    relative_degree : tuple of int
        Per output.
    zero_dynamics : numpy.ndarray or None
        The zero-dynamics eigenvalues at the initial point (``None`` with ``"allow"``).
    delay : int
        The actuator delay compensated, samples.
    lag : float or None
        The actuator lag compensated, s.
    reference_compiled : bool
        Whether ``y_ref`` is evaluated inside the compiled kernels (the reference has a
        symbolic face); otherwise its values are computed in numpy and passed in.

    Raises
    ------
    ValueError
        On an invalid argument (named, with its range), ``"exact"`` at a relative degree
        other than 1 (the sampling zeros), a reference without the derivatives
        ``"midpoint"`` needs, or substeps too few for the zero dynamics.
    UnstableZeroDynamics
        If the output is non-minimum phase at the initial point.
    """

    def __init__(
        self,
        model: MultibodyModel,
        reference,
        dt: float,
        *,
        method: str | None = None,
        substeps: int | None = None,
        p=None,
        max_iter: int = 10,
        tol: float = 1e-12,
        x0=None,
        t0: float = 0.0,
        unstable_zero_dynamics: str = "raise",
        delay: int = 0,
        lag: float | None = None,
    ):
        check_square(model, reference)
        self.dt = positive(dt, "dt")
        self.tol = positive(tol, "tol")
        if method not in (None, *HELD_METHODS):
            raise ValueError(
                f"method must be None, 'exact', 'midpoint' or 'midpoint4', got {method!r}"
            )
        if unstable_zero_dynamics not in ("raise", "allow"):
            raise ValueError(
                f"unstable_zero_dynamics must be 'raise' or 'allow', got {unstable_zero_dynamics!r}"
            )
        for name, val in (("substeps", substeps), ("max_iter", max_iter)):
            if name == "substeps" and val is None:
                continue
            if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
            raise ValueError(f"delay must be an integer >= 0 (whole samples), got {delay!r}")
        self.delay = int(delay)
        if lag is not None and (
            isinstance(lag, bool)
            or not isinstance(lag, int | float | np.floating)
            or not (math.isfinite(lag) and lag >= 0)
        ):
            raise ValueError(f"lag must be a time constant >= 0 s or None, got {lag!r}")
        self.lag = float(lag) if lag else None
        self.t0 = float(t0)
        if not math.isfinite(self.t0):
            raise ValueError(f"t0 must be finite, got {t0}")
        self.model, self.reference = model, reference
        self.max_iter = int(max_iter)
        self.p = check_parameters(model, p)
        lie = lie_structure(model, model.q0, model.v0, self.p)
        self.lie = lie
        self.relative_degree = lie.relative_degree
        r = max(lie.relative_degree)
        if method is None:
            method = "exact" if r == 1 else "midpoint"
        if method == "exact" and r != 1:
            raise ValueError(
                f"held-input-exact feedforward needs relative degree 1, model {model.name} "
                f"has {lie.relative_degree}: at r >= 2 the sampled inverse has sampling zeros "
                "at or outside the unit circle (-1 for r = 2, -3.73 for r = 3), so it is not "
                "stable; use method='midpoint'"
            )
        if method == "midpoint4" and r == 1:
            raise ValueError(
                "method 'midpoint4' needs relative degree >= 2 (its correction is that of the "
                f"midpoint hold at r >= 2), model {model.name} has {lie.relative_degree}"
            )
        lagged = 1 if self.lag and method != "exact" else 0
        need = {"exact": 0, "midpoint": r + lagged, "midpoint4": r + 2 + lagged}[method]
        if need > reference.max_order:
            raise ValueError(
                f"method {method!r} needs reference derivatives up to order {need}, the "
                f"reference provides {reference.max_order}"
            )
        self.method = method
        kappa = self.dt**2 / 24.0 if method == "midpoint4" else 0.0
        self._target = CorrectedReference(reference, kappa) if kappa else reference
        self.q0, self.v0, self.u0 = InitialValueProblem(model, reference, lie, self.p).solve(
            x0, self.t0
        )
        self.zero_dynamics = (
            check_zero_dynamics(model, self.q0, self.v0, self.u0, self.p)
            if unstable_zero_dynamics == "raise"
            else None
        )
        self.substeps = self._choose_substeps(substeps)
        if method == "exact":
            x, u, dts, p_s, x1 = held_flow(model, self.substeps, self.lag)
            # y_ref(t_{k+1}) inside the kernel when the reference has a symbolic face (its
            # input is then t_{k+1}); else its value is the input
            t1 = ca.SX.sym("t1")
            yr = reference.symbolic(t1, 0)
            self.reference_compiled = yr is not None
            if self.reference_compiled:
                a, yr = t1, ca.reshape(yr, model.m, 1)
            else:
                a = yr = ca.SX.sym("yr", model.m)
            n = model.n
            F = model.functions["h"](x1[:n], x1[n : 2 * n], p_s) - yr
            args = [u, x, a, dts, p_s]
            names = ["u", "x", "t1" if self.reference_compiled else "yr_in", "dt", "p"]
            res = ca.Function(
                "sf_held_res",
                args,
                [F, x1, ca.jacobian(F, u), yr],
                names,
                ["F", "x1", "J", "yr"],
            )
            self._kernel = compile_functions([res]).kernel("sf_held_res")
        else:
            fns, self.reference_compiled = inverse_functions(
                model, lie, self._target, self.substeps, self.lag, self._lag_substeps(None)
            )
            lib = compile_functions(fns)
            self._inv = lib.kernel("sf_held_inv")
            self._proj = lib.kernel("sf_held_proj")
            self._ufun = lib.kernel("sf_held_u")
            self._hold = lib.kernel("sf_held_hold")
            self._monitor = WellPosedness(model, lie, self.p, self.q0, self.v0, 1e-6)
            # (output i, derivative order j) of the constraint rows and of the input row
            self._low = [(i, j) for i, ri in enumerate(lie.relative_degree) for j in range(ri)]
            self._top = list(enumerate(lie.relative_degree))
            self._top1 = [(i, ri + 1) for i, ri in self._top]
            self._no_y = np.zeros((2 * self.substeps + 1, model.m))
            self._no_low = np.zeros(len(self._low))
            self._no_top = np.zeros(model.m)
        self.m = model.m
        self._x = np.zeros(2 * model.n + (model.m if self.lag and method == "exact" else 0))
        self.reset()

    def _lag_substeps(self, substeps: int | None) -> int:
        """RK4 steps per sample of the model through the lag: ``h <= T / 4`` by default."""
        if substeps is not None:
            return int(substeps)
        base = 4 if self.method == "exact" else self.substeps
        if not self.lag:
            return base
        return max(base, math.ceil(4.0 * self.dt / self.lag - 1e-9))

    def _choose_substeps(self, substeps: int | None) -> int:
        """The RK4 steps per sample (class docstring), checked against the zero dynamics."""
        if self.method == "exact":
            return self._lag_substeps(substeps)
        z = self.zero_dynamics
        fast = float(np.max(np.abs(z), initial=0.0)) if z is not None and z.size else 0.0
        if substeps is None:
            return max(4, math.ceil(self.dt * fast / _RK4_ACCURATE - 1e-9))
        if self.dt * fast / substeps > _RK4_LIMIT:
            raise ValueError(
                f"substeps = {substeps} is too few for the zero dynamics of model "
                f"{self.model.name}: dt |lambda| / substeps = {self.dt * fast / substeps:.3g} "
                f"(|lambda| = {fast:.4g} rad/s) exceeds {_RK4_LIMIT} (RK4's stability "
                f"limit); use substeps >= {math.ceil(self.dt * fast / _RK4_LIMIT)}"
            )
        return int(substeps)

    # ------------------------------------------------------------------ one sample
    def _advance(self, x: np.ndarray, u: np.ndarray, t1: float, y1: np.ndarray | None = None):
        """Newton on the held ``u`` for one sample from ``x`` onto ``y_ref(t1)`` (``y1``:
        its value, when the kernel does not compute it); returns ``(u, x1, it, norm)``."""
        m = self.m
        a = t1 if self.reference_compiled else y1
        scale = None
        it = 0
        while True:
            F, x1, J, yr = self._kernel(u, x, a, self.dt, self.p)
            F = F.reshape(-1)
            if scale is None:
                scale = 1.0 + np.abs(yr.reshape(-1))
            norm = float(np.max(np.abs(F) / scale))
            if not math.isfinite(norm):
                reason = "non-finite residual or Jacobian"
            elif norm <= self.tol and it >= 1:
                return u, x1.reshape(-1).copy(), it, norm
            elif it >= self.max_iter:
                reason = "maximum number of iterations reached"
            elif m == 1:  # the 1 x 1 system without LAPACK's call overhead
                u = u - F / float(J.reshape(-1)[0])
                it += 1
                continue
            else:
                u = u - np.linalg.solve(np.asarray(J, dtype=float).T.reshape(m, m), F)
                it += 1
                continue
            raise NewtonFailure(t1, self.dt, it, norm, self.tol, self.max_iter, reason)

    def _stage_times(self, k: int) -> tuple[np.ndarray, float]:
        """Stage times of the inverse model's RK4 steps of sample ``k``, and their span.

        Sample 0 integrates ``[t0, t0 + dt/2]``, sample ``k >= 1`` ``[t_k - dt/2, t_k +
        dt/2]``; the last stage time is the midpoint ``t_k + dt/2``.
        """
        j = np.arange(2 * self.substeps + 1) / (2 * self.substeps)
        if k == 0:
            return self.t0 + 0.5 * j * self.dt, 0.5 * self.dt
        return self.t0 + (k - 0.5 + j) * self.dt, self.dt

    def _ref_rows(self, ta: np.ndarray, rows) -> np.ndarray:
        """``y_ref_i^{(j)}`` at times ``ta`` for each ``(i, j)`` of ``rows``: ``(len(ta), K)``."""
        cache: dict[int, np.ndarray] = {}
        cols = []
        for i, j in rows:
            if j not in cache:
                cache[j] = np.asarray(self._target(ta, order=j), dtype=float).reshape(
                    ta.size, self.m
                )
            cols.append(cache[j][:, i])
        return np.column_stack(cols)

    def _midpoint(self, k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Sample ``k`` of the midpoint method from the inverse state ``x`` (at ``t_k -
        dt/2``, or ``t0`` for ``k = 0``): ``(u_k, x at t_k + dt/2, projections, norm)``."""
        ta, span = self._stage_times(k)
        a, tm = float(ta[0]), float(ta[-1])
        if self.reference_compiled:
            Y, ylow, ytop, ytop1 = self._no_y, self._no_low, self._no_top, self._no_top
        else:
            Y = self._ref_rows(ta, self._top)
            ylow = self._ref_rows(np.array([tm]), self._low)[0]
            ytop = Y[-1]
            ytop1 = self._ref_rows(np.array([tm]), self._top1)[0] if self.lag else self._no_top
        (xe,) = self._inv(x, a, span, Y.reshape(-1), self.p)
        xe = np.array(xe, dtype=float).reshape(-1)
        it = 0
        while True:
            F, G, yl = self._proj(xe, tm, ylow, self.p)
            F = np.array(F, dtype=float).reshape(-1)
            G = np.asarray(G, dtype=float).T.reshape(F.size, xe.size)
            scale = 1.0 + np.abs(yl.reshape(-1))
            norm = float(np.max(np.abs(F) / scale))
            if not (math.isfinite(norm) and np.all(np.isfinite(G))):
                reason = "non-finite state of the inverse model"
            elif it >= 1 and at_floor(F, scale, G, xe, self.tol):
                break
            elif it >= self.max_iter:
                reason = "projection onto the constraint manifold did not converge"
            else:
                xe -= np.linalg.lstsq(G, F, rcond=None)[0]
                it += 1
                continue
            raise NewtonFailure(tm, span, it, norm, self.tol, self.max_iter, reason)
        (u,) = self._ufun(xe, tm, ytop, ytop1, self.p)
        u = np.array(u, dtype=float).reshape(self.m)
        if not np.all(np.isfinite(u)):
            raise NewtonFailure(
                tm,
                span,
                it,
                norm,
                self.tol,
                self.max_iter,
                f"non-finite inverse input {u.tolist()} at q = {xe[: self.model.n].tolist()}, "
                f"v = {xe[self.model.n :].tolist()}",
            )
        if self.lie.state_dependent:
            n = self.model.n
            why, self._det_prev = self._monitor.check_state(xe[:n], xe[n:], self._det_prev)
            if why is not None:
                raise self._monitor.error(tm, xe[:n], xe[n:], why, self.t0)
        return u, xe, it, norm

    # ---------------------------------------------------------------------- online
    def reset(self, t0: float | None = None) -> None:
        """Restart the online solve at the initial state.

        With a ``delay`` of ``d`` samples the solver is put ``d`` samples ahead: the held
        values of the first ``d`` intervals are computed and dropped (the actuator applies
        its empty delay line there).

        Parameters
        ----------
        t0 : float, optional
            Must equal the start time given at construction (the initial values are
            computed for it).

        Raises
        ------
        ValueError
            If ``t0`` differs from the construction's start time.
        NewtonFailure
            If one of the ``delay`` samples ahead misses the tolerance.
        """
        if t0 is not None and float(t0) != self.t0:
            raise ValueError(
                f"HeldInputFeedforward was built for t0 = {self.t0}; got reset(t0={t0})"
            )
        x0 = [self.q0, self.v0] + ([self.u0] if self.lag and self.method == "exact" else [])
        self._x[:] = np.concatenate(x0)
        self._u = self.u0.copy()
        self._n = 0
        self._k = 0
        self._det_prev = self._monitor.det0 if self.method != "exact" else 0.0
        self.last_iterations = 0
        for _ in range(self.delay):
            self._inner()

    @property
    def t(self) -> float:
        """Time ``t_n`` of the online state."""
        return self.t0 + self._n * self.dt

    def _inner(self) -> np.ndarray:
        """The held value of interval ``k`` (``d`` ahead of the command time); advance."""
        if self.method != "exact":
            u, x1, it, _ = self._midpoint(self._k, self._x)
        else:
            t1 = self.t0 + (self._k + 1) * self.dt
            y1 = (
                None
                if self.reference_compiled
                else np.asarray(self.reference(t1), dtype=float).reshape(self.m)
            )
            u, x1, it, _ = self._advance(self._x, self._u, t1, y1)
        self._u, self._x[:] = u, x1
        self._k += 1
        self.last_iterations = it
        return u

    def step(self, t: float | None = None) -> np.ndarray:
        """Solve the sample ``[t_n, t_{n+1})`` and return the command to send at ``t_n``.

        Without a delay the command is the value held over ``[t_n, t_{n+1})``; with a
        delay of ``d`` samples it is the value held over ``[t_{n+d}, t_{n+d+1})``, where
        the actuator applies it.

        Parameters
        ----------
        t : float, optional
            The current sample time; if given it must be finite and equal :attr:`t`.

        Returns
        -------
        numpy.ndarray, shape (m,)

        Raises
        ------
        ValueError
            If ``t`` is not the solver's time.
        NewtonFailure
            If the Newton iteration (``"exact"``) or the projection (``"midpoint"``)
            misses the tolerance, or a value is not finite (the state is not advanced).
        IllPosedOutput
            If the relative degree does not hold at the inverse model's state
            (``"midpoint"``).
        """
        tn = self.t
        if t is not None and not abs(float(t) - tn) <= 1e-9 * self.dt:
            raise ValueError(
                f"step(t): t = {t!r} does not match the solver's time t_n = {tn!r}; "
                "call reset() to restart"
            )
        u = self._inner()
        self._n += 1
        return u.copy()

    def solve(self, t_end: float) -> FeedforwardTrajectory:
        """Commands on the grid ``t0 .. t_end`` (``N + 1`` samples).

        Parameters
        ----------
        t_end : float
            Last grid point, ``t0 + N dt``.

        Returns
        -------
        FeedforwardTrajectory
            ``u[k]`` is the command sent at ``t_k``: the value held over ``[t_{k+d},
            t_{k+d+1})`` (``d`` the delay, 0 by default); ``q``, ``v`` the nominal model's
            state at ``t_k`` when each held value acts over its interval (through the lag,
            whose state starts at the initial input; RK4, ``substeps`` per sample);
            ``iterations`` and ``residual`` those of the Newton iteration (``"exact"``) or
            of the projection (``"midpoint"``) of the value sent at ``t_k``; ``method =
            "held"``, ``formulation = "held-input"`` or ``"held-midpoint"``.

        Raises
        ------
        ValueError
            If ``t_end`` is not a grid point.
        NewtonFailure
            If a sample misses the tolerance (as :meth:`step`).
        IllPosedOutput
            As :meth:`step`.
        """
        N = grid_steps(t_end, self.t0, self.dt)
        n, m, d = self.model.n, self.model.m, self.delay
        steps = N + 1
        total = steps + d
        t = self.t0 + np.arange(total + 1) * self.dt
        lagged = self.lag is not None
        X = np.zeros((total + 1, 2 * n + (m if lagged else 0)))
        X[0] = np.concatenate([self.q0, self.v0] + ([self.u0] if lagged else []))
        U = np.zeros((total, m))
        iters = np.zeros(total, dtype=int)
        resid = np.zeros(total)
        if self.method != "exact":
            det_prev, self._det_prev = self._det_prev, self._monitor.det0
            xi = X[0, : 2 * n].copy()
            try:
                for k in range(total):
                    U[k], xi, iters[k], resid[k] = self._midpoint(k, xi)
            finally:
                self._det_prev = det_prev
            for k in range(steps):
                (x1,) = self._hold(X[k], U[k], self.dt, self.p)
                X[k + 1] = x1.reshape(-1)
        else:
            Y = (
                None
                if self.reference_compiled
                else np.asarray(self.reference(t[1:]), dtype=float).reshape(total, m)
            )
            u = self.u0.copy()
            for k in range(total):
                yk = None if Y is None else Y[k]
                u, X[k + 1], iters[k], resid[k] = self._advance(X[k], u, float(t[k + 1]), yk)
                U[k] = u
        return FeedforwardTrajectory(
            t=t[:steps],
            u=U[d:].copy(),
            q=X[:steps, :n].copy(),
            v=X[:steps, n : 2 * n].copy(),
            iterations=iters[d:].copy(),
            residual=resid[d:].copy(),
            converged=np.ones(steps, dtype=bool),
            method="held",
            dt=self.dt,
            formulation="held-input" if self.method == "exact" else "held-midpoint",
        )
