"""The held-input midpoint feedforward's kernels: the inverse model's flow and projection.

Symbolic (CasADi) building blocks of ``HeldInputFeedforward(method="midpoint")`` and
``"midpoint4"`` (:mod:`servofunnel.core.feedforward.held`, where the method is derived):
the normal-form inverse input ``u_c``, the inverse model integrated by RK4 substeps (a loop
in the generated C), the constraint stack for the projection, the model under a held
input, and the corrected reference ``y_ref - (dt^2 / 24) y_ref''`` of ``"midpoint4"``;
and :func:`held_flow`, the model under a held input, through an actuator lag if there is
one (also the flow inside the ``"exact"`` method's Newton residual).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from servofunnel.core.feedforward.residual import LieStructure
from servofunnel.core.model import MultibodyModel

__all__ = ["CorrectedReference", "held_flow", "inverse_functions"]


def held_flow(model: MultibodyModel, substeps: int, lag: float | None = None) -> tuple:
    """Symbolic flow of the model under a held input over ``dt``, optionally through a lag.

    Without ``lag`` the state is ``x = (q, v)`` and ``x_{k+1} = Phi_dt(x_k, u)`` by
    ``substeps`` classical RK4 steps. With a first-order lag ``T tau' = u - tau`` between
    the held command ``u`` and the model input ``tau``, the state is ``(q, v, tau)``: over a
    substep of length ``h`` the lag is solved in closed form, ``tau(s) = u + (tau_0 - u)
    exp(-s / T)``, and RK4 integrates the model with that input at its stage times ``0, h/2,
    h``; ``tau`` is advanced exactly.

    Parameters
    ----------
    model : MultibodyModel
        The model.
    substeps : int
        RK4 steps per sample, ``>= 1``.
    lag : float, optional
        The lag's time constant ``T`` in s (``> 0``), or ``None`` for none.

    Returns
    -------
    tuple of casadi.SX
        ``(x, u, dt, p, x1)``: state, held command, sample period and parameter symbols,
        and the state after ``dt``.
    """
    n, m = model.n, model.m
    x = ca.SX.sym("x", 2 * n + (m if lag else 0))
    u = ca.SX.sym("u", m)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", model.sym.p.numel())
    ode = model.functions["ode"]
    h = dt / substeps
    xs, tau = x[: 2 * n], x[2 * n :]
    for _ in range(substeps):
        if lag:
            half, full = ca.exp(-0.5 * h / lag), ca.exp(-h / lag)
            u0, uh, u1 = tau, u + (tau - u) * half, u + (tau - u) * full
        else:
            u0 = uh = u1 = u
        k1 = ode(xs, u0, p)
        k2 = ode(xs + 0.5 * h * k1, uh, p)
        k3 = ode(xs + 0.5 * h * k2, uh, p)
        k4 = ode(xs + h * k3, u1, p)
        xs = xs + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if lag:
            tau = u1
    return x, u, dt, p, (ca.vertcat(xs, tau) if lag else xs)


class CorrectedReference:
    """``y_ref - kappa y_ref''`` with its derivatives (the ``"midpoint4"`` method's target).

    Parameters
    ----------
    reference : servofunnel.core.reference.Reference
        The reference.
    kappa : float
        ``dt^2 / 24``.
    """

    def __init__(self, reference, kappa: float):
        self.ref, self.kappa, self.m = reference, kappa, reference.m
        self.max_order = reference.max_order - 2

    def __call__(self, t, order: int = 0) -> np.ndarray:
        """``y^(order) - kappa y^(order + 2)`` (numpy face).

        Parameters
        ----------
        t : float or array_like
            Time(s), s.
        order : int
            Derivative order, ``<= max_order``.

        Returns
        -------
        numpy.ndarray
            Shaped as the reference's values.
        """
        return self.ref(t, order) - self.kappa * self.ref(t, order + 2)

    def symbolic(self, t, order: int = 0):
        """The same on the symbolic face.

        Parameters
        ----------
        t : casadi.SX
            The time symbol.
        order : int
            Derivative order.

        Returns
        -------
        casadi.SX or None
            ``None`` when the reference has no symbolic face.
        """
        a, b = self.ref.symbolic(t, order), self.ref.symbolic(t, order + 2)
        return None if a is None or b is None else a - self.kappa * b


def _reference_rows(reference, t: ca.SX, rows) -> ca.SX | None:
    """``y_ref_i^{(j)}(t)`` for each ``(i, j)`` of ``rows`` from the reference's symbolic
    face, or ``None`` if it has none (the values are then kernel inputs)."""
    cache: dict[int, ca.SX] = {}
    out = []
    for i, j in rows:
        if j not in cache:
            e = reference.symbolic(t, j)
            if e is None:
                return None
            cache[j] = ca.reshape(e, reference.m, 1)
        out.append(cache[j][i])
    return ca.vertcat(*out)


def _rk4_step(f, x, h):
    """One classical RK4 step of ``x' = f(x, j)``, ``j = 0, 1, 2`` the stage time ``a + j
    h / 2`` (symbolic)."""
    k1 = f(x, 0)
    k2 = f(x + 0.5 * h * k1, 1)
    k3 = f(x + 0.5 * h * k2, 1)
    k4 = f(x + h * k3, 2)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def inverse_functions(
    model: MultibodyModel,
    lie: LieStructure,
    reference,
    substeps: int,
    lag: float | None = None,
    hold_substeps: int | None = None,
) -> tuple[list, bool]:
    """The midpoint method's kernels, and whether the reference is compiled into them.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model.
    lie : LieStructure
        Its output derivatives and relative degree.
    reference : servofunnel.core.reference.Reference or CorrectedReference
        The reference the inverse model tracks (compiled in when it has a symbolic face).
    substeps : int
        RK4 steps per sample.
    lag : float, optional
        Time constant ``T`` (s, ``> 0``) of a first-order lag between the command and the
        model input, or ``None``. With it the input row is the command that, through the
        lag, delivers ``u_c``: ``u_c + T du_c/dt`` (the lag inverted exactly), with
        ``du_c/dt = (du_c/dx) f(x, u_c) + (du_c/dy_ref^(r)) y_ref^(r+1)``.
    hold_substeps : int, optional
        Steps per sample of ``sf_held_hold`` with a lag (:func:`held_flow`; default
        ``substeps``).

    Returns
    -------
    functions : list of casadi.Function
        The four functions below.
    compiled : bool
        Whether the reference is part of them.

    Notes
    -----
    * ``sf_held_inv(x, a, H, Y, p) -> x_end``: ``substeps`` RK4 steps of the inverse model
      ``x' = f(x, u_c(x, t))`` over ``[a, a + H]``; ``y_ref^{(r)}`` at the stage times
      from the reference's symbolic face, else from ``Y`` (``2 substeps + 1`` equally
      spaced times, ``m`` values each);
    * ``sf_held_proj(x, t, ylow, p) -> (c(x) - y_low(t), dc/dx, y_low(t))``, ``c`` the
      constraint stack ``L_f^j h``, ``j < r``;
    * ``sf_held_u(x, t, ytop, ytop1, p) -> u_c``, the normal-form inverse input (with a
      lag: ``u_c + T du_c/dt``; ``ytop1 = y_ref^{(r+1)}(t)`` is read only then);
    * ``sf_held_hold(x, u, H, p) -> x_end``: the model under the held ``u`` (with a lag,
      the state is ``(q, v, tau)`` and the flow :func:`held_flow`, unrolled).

    The substeps are a loop in the generated C (``mapaccum``), not unrolled, so that the
    code, and the compile time, does not grow with them.
    """
    s = model.sym
    n, m = model.n, model.m
    r = lie.relative_degree
    top_rows = list(enumerate(r))
    top1_rows = [(i, ri + 1) for i, ri in top_rows]
    low_rows = [(i, j) for i, ri in enumerate(r) for j in range(ri)]
    ytop = ca.SX.sym("ytop", m)
    rhs = ytop - ca.substitute(lie.top, s.u, ca.DM.zeros(m, 1))
    u_expr = rhs / lie.decoupling if m == 1 else ca.solve(lie.decoupling, rhs)
    ytop1 = ca.SX.sym("ytop1", m)
    w_expr = u_expr
    if lag:  # the command through the lag T tau' = w - tau that delivers tau = u_c
        xq = ca.vertcat(s.q, s.v)
        xdot = model.functions["ode"](xq, u_expr, s.p)
        w_expr = u_expr + lag * (ca.jtimes(u_expr, xq, xdot) + ca.jtimes(u_expr, ytop, ytop1))
    u_c = ca.Function("u_c", [s.q, s.v, ytop, s.p], [u_expr])
    w_c = ca.Function("w_c", [s.q, s.v, ytop, ytop1, s.p], [w_expr])
    ode = model.functions["ode"]

    x, uh = ca.SX.sym("x", 2 * n), ca.SX.sym("u", m)
    a, h, t = ca.SX.sym("a"), ca.SX.sym("h"), ca.SX.sym("t")
    y3 = ca.SX.sym("y3", 3 * m)  # y_ref^(r) at a, a + h/2, a + h (numeric fallback)
    ylow = ca.SX.sym("ylow", len(low_rows))
    p = ca.SX.sym("p", s.p.numel())
    rows = top_rows + low_rows + (top1_rows if lag else [])
    compiled = _reference_rows(reference, t, rows) is not None

    def inverse(xs, j):
        if compiled:
            y = _reference_rows(reference, a + 0.5 * j * h, top_rows)
        else:
            y = y3[j * m : (j + 1) * m]
        return ode(xs, u_c(xs[:n], xs[n:], y, p), p)

    rk4 = ca.Function("sf_held_rk4", [x, a, h, y3, p], [_rk4_step(inverse, x, h)])
    plant = ca.Function(
        "sf_held_plant", [x, uh, h, p], [_rk4_step(lambda xs, _j: ode(xs, uh, p), x, h)]
    )
    X, A, H, U = ca.MX.sym("x", 2 * n), ca.MX.sym("a"), ca.MX.sym("H"), ca.MX.sym("u", m)
    Y, P = ca.MX.sym("Y", (2 * substeps + 1) * m), ca.MX.sym("p", s.p.numel())
    hm = H / substeps
    starts = A + hm * ca.DM(np.arange(substeps)).T
    Ys = ca.horzcat(*[Y[2 * i * m : (2 * i + 3) * m] for i in range(substeps)])
    xi = rk4.mapaccum("sf_held_rk4_loop", substeps)(X, starts, hm, Ys, P)
    xh = plant.mapaccum("sf_held_plant_loop", substeps)(X, U, hm, P)

    c = ca.vertcat(*[phi for chain in lie.phi for phi in chain])
    c = ca.substitute(c, ca.vertcat(s.q, s.v, s.p), ca.vertcat(x[:n], x[n:], p))
    yl = _reference_rows(reference, t, low_rows) if compiled else ylow
    yt = _reference_rows(reference, t, top_rows) if compiled else ytop
    yt1 = _reference_rows(reference, t, top1_rows) if compiled and lag else ytop1
    if lag:
        fx, fu, fdt, fp, fx1 = held_flow(model, hold_substeps or substeps, lag)
        hold = ca.Function("sf_held_hold", [fx, fu, fdt, fp], [fx1], ["x", "u", "H", "p"], ["x1"])
    else:
        hold = ca.Function("sf_held_hold", [X, U, H, P], [xh[:, -1]], ["x", "u", "H", "p"], ["x1"])
    return [
        ca.Function("sf_held_inv", [X, A, H, Y, P], [xi[:, -1]], ["x", "a", "H", "Y", "p"], ["x1"]),
        ca.Function(
            "sf_held_proj",
            [x, t, ylow, p],
            [c - yl, ca.jacobian(c, x), yl],
            ["x", "t", "ylow", "p"],
            ["F", "G", "ylow_t"],
        ),
        ca.Function(
            "sf_held_u",
            [x, t, ytop, ytop1, p],
            [w_c(x[:n], x[n:], yt, yt1, p)],
            ["x", "t", "ytop", "ytop1", "p"],
            ["u"],
        ),
        hold,
    ], compiled
