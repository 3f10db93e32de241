"""Held-input-exact feedforward: the input that, held over a sample, lands on ``y_ref``.

A sampled loop applies ``u_k`` unchanged over ``[t_k, t_{k+1})``. The servo-constraint
schemes (:mod:`servofunnel.core.feedforward.servo`) compute ``u_{k+1}`` as an
approximation of the continuous inverse input at ``t_{k+1}``: accurate *at the instants*,
but the held value is not what brings the continuous model onto ``y_ref(t_{k+1})``.
:class:`HeldInputFeedforward` solves for that held value directly: with the continuous
nominal model integrated over the sample inside the residual (``substeps`` classical
Runge-Kutta steps, symbolic, so that Newton has the exact Jacobian),

.. code-block:: text

    x_{k+1} = Phi_dt(x_k, u_k),      h(x_{k+1}) = y_ref(t_{k+1})      (m equations in u_k)

and then advances ``x_{k+1}``. Applied to the continuous model, the held input reproduces
``y_ref`` at every sample instant up to the integrator's error, ``O((dt / substeps)^4)``,
and the tolerance.

Relative degree 1 only. For ``r >= 2`` the map from held inputs to the output at the
samples has *sampling zeros* that tend to the roots of the Euler-Frobenius polynomials as
``dt -> 0`` (``-1`` for ``r = 2``, ``-2 +- sqrt(3)`` for ``r = 3``; Astrom, Hagander,
Sternby 1984, "Zeros of sampled systems", Automatica 20(1)): the exact held inverse is
then marginally stable (``r = 2``, an undamped alternating mode) or unstable (``r >= 3``),
so it is refused; use :class:`~servofunnel.core.feedforward.servo.ServoConstraintFeedforward`
there.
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
from servofunnel.core.feedforward.initial_values import InitialValueProblem
from servofunnel.core.feedforward.newton import NewtonFailure
from servofunnel.core.feedforward.residual import lie_structure
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory
from servofunnel.core.kernels import compile_functions
from servofunnel.core.model import MultibodyModel

__all__ = ["HeldInputFeedforward"]


def _rk4_flow(model: MultibodyModel, substeps: int) -> tuple[ca.SX, ...]:
    """Symbolic ``x_{k+1} = Phi_dt(x_k, u)`` by ``substeps`` RK4 steps, and its symbols."""
    n, m = model.n, model.m
    x = ca.SX.sym("x", 2 * n)
    u = ca.SX.sym("u", m)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", model.sym.p.numel())
    ode = model.functions["ode"]
    h = dt / substeps
    xs = x
    for _ in range(substeps):
        k1 = ode(xs, u, p)
        k2 = ode(xs + 0.5 * h * k1, u, p)
        k3 = ode(xs + 0.5 * h * k2, u, p)
        k4 = ode(xs + h * k3, u, p)
        xs = xs + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x, u, dt, p, xs


class HeldInputFeedforward:
    """Feedforward whose held input brings the continuous nominal model onto ``y_ref``.

    An online feedforward (:class:`~servofunnel.core.protocols.Feedforward`: ``step``,
    ``reset``, ``solve``), usable wherever :class:`ServoConstraintFeedforward` is, e.g. in
    :class:`~servofunnel.core.twodof.TwoDOFController`.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model, ``n_out == m``, every output of relative degree 1.
    reference : servofunnel.core.reference.Reference
        ``y_ref`` with ``m`` components.
    dt : float
        The sample period (the hold interval), ``> 0``.
    substeps : int
        RK4 steps per sample inside the residual, ``>= 1``.
    p : array_like, optional
        Model parameter vector (default ``model.p_default``).
    max_iter : int
        Maximum Newton updates per sample, ``>= 1``.
    tol : float
        Tolerance on ``max_i |h_i(x_{k+1}) - y_ref,i| / (1 + |y_ref,i|)``, ``> 0``.
    x0 : tuple (q0, v0) of array_like, optional
        Initial state, checked for consistency; ``None``: the consistent rest state.
    t0 : float
        Start time.

    Raises
    ------
    ValueError
        On an invalid argument, or an output of relative degree other than 1 (module
        docstring: the sampling zeros).
    """

    def __init__(
        self,
        model: MultibodyModel,
        reference,
        dt: float,
        *,
        substeps: int = 4,
        p=None,
        max_iter: int = 10,
        tol: float = 1e-12,
        x0=None,
        t0: float = 0.0,
    ):
        check_square(model, reference)
        self.dt = positive(dt, "dt")
        self.tol = positive(tol, "tol")
        for name, val in (("substeps", substeps), ("max_iter", max_iter)):
            if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
        self.t0 = float(t0)
        if not math.isfinite(self.t0):
            raise ValueError(f"t0 must be finite, got {t0}")
        self.model, self.reference = model, reference
        self.substeps, self.max_iter = int(substeps), int(max_iter)
        self.p = check_parameters(model, p)
        lie = lie_structure(model, model.q0, model.v0, self.p)
        if max(lie.relative_degree) != 1:
            raise ValueError(
                f"held-input-exact feedforward needs relative degree 1, model {model.name} "
                f"has {lie.relative_degree}: at r >= 2 the sampled inverse has sampling zeros "
                "at or outside the unit circle (-1 for r = 2, -3.73 for r = 3), so it is not "
                "stable; use ServoConstraintFeedforward"
            )
        self.relative_degree = lie.relative_degree
        self.q0, self.v0, self.u0 = InitialValueProblem(model, reference, lie, self.p).solve(
            x0, self.t0
        )
        x, u, dts, p_s, x1 = _rk4_flow(model, self.substeps)
        yr = ca.SX.sym("yr", model.m)
        n = model.n
        F = model.functions["h"](x1[:n], x1[n:], p_s) - yr
        args = [u, x, yr, dts, p_s]
        names = ["u", "x", "yr", "dt", "p"]
        res = ca.Function("sf_held_res", args, [F, x1, ca.jacobian(F, u)], names, ["F", "x1", "J"])
        self._kernel = compile_functions([res]).kernel("sf_held_res")

        self.m = model.m
        self._x = np.zeros(2 * model.n)
        self.reset()

    # ------------------------------------------------------------------ one sample
    def _advance(self, x: np.ndarray, u: np.ndarray, y1: np.ndarray, t1: float):
        """Newton on the held ``u`` for one sample from ``x``; returns ``(u, x1, it, norm)``."""
        m = self.m
        scale = 1.0 + np.abs(y1)
        it = 0
        while True:
            F, x1, J = self._kernel(u, x, y1, self.dt, self.p)
            F = F.reshape(-1)
            norm = float(np.max(np.abs(F) / scale))
            if not math.isfinite(norm):
                reason = "non-finite residual or Jacobian"
            elif norm <= self.tol and it >= 1:
                return u, x1.reshape(-1).copy(), it, norm
            elif it >= self.max_iter:
                reason = "maximum number of iterations reached"
            else:
                u = u - np.linalg.solve(np.asarray(J, dtype=float).T.reshape(m, m), F)
                it += 1
                continue
            raise NewtonFailure(t1, self.dt, it, norm, self.tol, self.max_iter, reason)

    # ---------------------------------------------------------------------- online
    def reset(self, t0: float | None = None) -> None:
        """Restart the online solve at the initial state.

        Parameters
        ----------
        t0 : float, optional
            Must equal the start time given at construction (the initial values are
            computed for it).

        Raises
        ------
        ValueError
            If ``t0`` differs from the construction's start time.
        """
        if t0 is not None and float(t0) != self.t0:
            raise ValueError(
                f"HeldInputFeedforward was built for t0 = {self.t0}; got reset(t0={t0})"
            )
        self._x[:] = np.concatenate([self.q0, self.v0])
        self._u = self.u0.copy()
        self._n = 0
        self.last_iterations = 0

    @property
    def t(self) -> float:
        """Time ``t_n`` of the online state."""
        return self.t0 + self._n * self.dt

    def step(self, t: float | None = None) -> np.ndarray:
        """Solve the sample ``[t_n, t_{n+1})`` and return the held input.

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
            If the Newton iteration misses the tolerance (the state is not advanced).
        """
        tn = self.t
        if t is not None and not abs(float(t) - tn) <= 1e-9 * self.dt:
            raise ValueError(
                f"step(t): t = {t!r} does not match the solver's time t_n = {tn!r}; "
                "call reset() to restart"
            )
        t1 = self.t0 + (self._n + 1) * self.dt
        y1 = np.asarray(self.reference(t1), dtype=float).reshape(self.m)
        u, x1, it, _ = self._advance(self._x, self._u, y1, t1)
        self._u, self._x[:] = u, x1
        self._n += 1
        self.last_iterations = it
        return u.copy()

    def solve(self, t_end: float) -> FeedforwardTrajectory:
        """Held inputs on the grid ``t0 .. t_end`` (``N + 1`` samples).

        Parameters
        ----------
        t_end : float
            Last grid point, ``t0 + N dt``.

        Returns
        -------
        FeedforwardTrajectory
            ``u[k]`` is held over ``[t_k, t_{k+1})``; ``q``, ``v`` the nominal model's
            state at ``t_k``; ``method = "held"``, ``formulation = "held-input"``.

        Raises
        ------
        ValueError
            If ``t_end`` is not a grid point.
        NewtonFailure
            If a sample's Newton iteration misses the tolerance.
        """
        N = grid_steps(t_end, self.t0, self.dt)
        n, m = self.model.n, self.model.m
        steps = N + 1
        t = self.t0 + np.arange(steps + 1) * self.dt
        Y = np.asarray(self.reference(t[1:]), dtype=float).reshape(steps, m)
        X = np.zeros((steps + 1, 2 * n))
        X[0] = np.concatenate([self.q0, self.v0])
        U = np.zeros((steps, m))
        iters = np.zeros(steps, dtype=int)
        resid = np.zeros(steps)
        u = self.u0.copy()
        for k in range(steps):
            u, X[k + 1], iters[k], resid[k] = self._advance(X[k], u, Y[k], t[k + 1])
            U[k] = u
        return FeedforwardTrajectory(
            t=t[:-1],
            u=U,
            q=X[:-1, :n].copy(),
            v=X[:-1, n:].copy(),
            iterations=iters,
            residual=resid,
            converged=np.ones(steps, dtype=bool),
            method="held",
            dt=self.dt,
            formulation="held-input",
        )
