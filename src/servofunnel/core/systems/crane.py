"""Planar overhead cranes: the servo-constraint application the paper names first.

A cart (mass ``mc``, position ``s``) on a horizontal rail carries a load (point mass
``ml``) on a rope of length ``L`` at the swing angle ``theta`` (0 hanging down); the load is
at ``p = (s + L sin(theta), -L cos(theta))``.

:func:`planar_crane` (two inputs, load position ``(x, y)`` as output)
    The cart force ``F`` and the rope tension ``T`` applied by the winch. The load sees only
    gravity and the tension along the rope, so ``p''`` depends on ``T`` alone (through
    one direction): with ``(F, T)`` as inputs the decoupling matrix has rank 1 and the
    output has no vector relative degree (the feedforward refuses it). With the tension
    generated through a double integrator (``extended=True``, the default: the dynamic
    extension ``T`` a coordinate, ``T'' = w`` the input) the relative degree is ``(4, 4)``,
    ``8 = 2 n``: the output is flat (no internal dynamics) and :func:`planar_crane_flat`
    gives the exact inverse. The winch's tension command is the coordinate ``T`` of the
    solved trajectory.
:func:`cart_pendulum_crane` (one input, the load's horizontal position as output)
    The documented ill-posed example: ``L_g L_f h`` is proportional to ``sin(theta)^2``, so
    the relative degree is 4 at ``theta = 0`` and 2 everywhere else; the feedforward refuses
    it (:class:`~servofunnel.core.feedforward.residual.IllPosedOutput`).

Equations of motion from the Lagrangian ``T_kin = mc s'^2 / 2 + ml |p'|^2 / 2``,
``V = ml g p_y``; the tension's virtual work is ``-T dL``.
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.errors import positive_number

__all__ = ["cart_pendulum_crane", "planar_crane", "planar_crane_flat"]

_DEFAULTS = {"mc": 1.0, "ml": 0.2, "g": 9.81}


def _positive(name: str, value: float) -> float:
    return positive_number(value, name, ModelError)


def _lagrange(q: ca.SX, v: ca.SX, M: ca.SX, V: ca.SX) -> ca.SX:
    """``f`` of ``M v' = f + B u`` from ``T = v^T M v / 2`` and the potential ``V``."""
    Mv = ca.mtimes(M, v)
    kinetic = 0.5 * ca.dot(v, Mv)
    return -ca.mtimes(ca.jacobian(Mv, q), v) + ca.jacobian(kinetic, q).T - ca.jacobian(V, q).T


def planar_crane(
    mc: float = 1.0,
    ml: float = 0.2,
    rope: float = 0.5,
    g: float = 9.81,
    extended: bool = True,
) -> MultibodyModel:
    """The planar crane with cart force and rope tension, load position as output.

    Parameters
    ----------
    mc, ml : float
        Cart and load mass (kg), > 0.
    rope : float
        Rope length at rest (m), > 0: the model's ``q0`` hangs the load there.
    g : float
        Gravity (m/s^2), > 0.
    extended : bool
        ``True``: coordinates ``(s, L, theta, T)`` with the tension a coordinate and inputs
        ``(F, T'')`` (well-posed, relative degree ``(4, 4)``); ``False``: coordinates
        ``(s, L, theta)`` and inputs ``(F, T)`` (no vector relative degree).

    Returns
    -------
    MultibodyModel
        Outputs ``load_x``, ``load_y``; parameters ``mc``, ``ml``, ``g``.

    Raises
    ------
    ModelError
        If a value is not finite and positive.
    """
    vals = {
        "mc": _positive("mc", mc),
        "ml": _positive("ml", ml),
        "g": _positive("g", g),
    }
    L0 = _positive("rope", rope)
    pm = {k: ca.SX.sym(k) for k in vals}
    n = 4 if extended else 3
    q = ca.SX.sym("q", n)
    v = ca.SX.sym("v", n)
    u = ca.SX.sym("u", 2)
    s, L, th = q[0], q[1], q[2]
    mcs, mls, gs = pm["mc"], pm["ml"], pm["g"]
    Mc = ca.blockcat(
        [
            [mcs + mls, mls * ca.sin(th), mls * L * ca.cos(th)],
            [mls * ca.sin(th), mls, 0],
            [mls * L * ca.cos(th), 0, mls * L**2],
        ]
    )
    V = -mls * gs * L * ca.cos(th)
    qc, vc = q[:3], v[:3]
    fc = _lagrange(qc, vc, Mc, V)
    tension = q[3] if extended else u[1]
    fc = fc + ca.vertcat(0, -tension, 0)
    if extended:
        M = ca.diagcat(Mc, ca.SX(1))
        f = ca.vertcat(fc, 0)
        B = ca.DM([[1, 0], [0, 0], [0, 0], [0, 1]])
        coords = ("s", "L", "theta", "T")
        inputs = ("F", "T_ddot")
        q0 = [0.0, L0, 0.0, vals["ml"] * vals["g"]]
    else:
        M, f = Mc, fc
        B = ca.DM([[1, 0], [0, 0], [0, 0]])
        coords = ("s", "L", "theta")
        inputs = ("F", "T")
        q0 = [0.0, L0, 0.0]
    h = ca.vertcat(s + L * ca.sin(th), -L * ca.cos(th))
    # with (F, T) as inputs, T enters f, not B: move it to B (f must not depend on u)
    if not extended:
        B = ca.jacobian(fc, u)
        f = ca.substitute(fc, u, ca.DM.zeros(2, 1))
    return MultibodyModel(
        q,
        v,
        u,
        M,
        f,
        B,
        h,
        params=[(pm[k], vals[k]) for k in vals],
        q0=q0,
        name="planar_crane" if extended else "planar_crane_unextended",
        coordinate_names=coords,
        input_names=inputs,
        output_names=("load_x", "load_y"),
    )


def cart_pendulum_crane(
    mc: float = 1.0, ml: float = 0.2, rope: float = 0.5, g: float = 9.81
) -> MultibodyModel:
    """Cart with a hanging load, cart force as input, the load's horizontal position as output.

    The servo-constraint problem is singular (module docstring): the feedforward refuses
    it at every step size.

    Parameters
    ----------
    mc, ml : float
        Cart and load mass (kg), > 0.
    rope : float
        Rope length (m), > 0.
    g : float
        Gravity (m/s^2), > 0.

    Returns
    -------
    MultibodyModel
        Coordinates ``(x, theta)``, input ``F``, output ``load_x``.

    Raises
    ------
    ModelError
        If a value is not finite and positive.
    """
    mc, ml, rope, g = (
        _positive(k, x) for k, x in (("mc", mc), ("ml", ml), ("rope", rope), ("g", g))
    )
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("F")
    th = q[1]
    M = ca.blockcat([[mc + ml, ml * rope * ca.cos(th)], [ml * rope * ca.cos(th), ml * rope**2]])
    f = _lagrange(q, v, M, -ml * g * rope * ca.cos(th))
    return MultibodyModel(
        q,
        v,
        u,
        M,
        f,
        ca.DM([1, 0]),
        q[0] + rope * ca.sin(th),
        name="cart_pendulum_crane",
        coordinate_names=("x", "theta"),
        input_names=("F",),
        output_names=("load_x",),
    )


def _jet_map(params: Mapping[str, float]) -> ca.Function:
    """``(p, p', ..., p'''') -> (q, v, u)`` of the extended crane, by jet differentiation."""
    mc, ml, g = (float(params[k]) for k in ("mc", "ml", "g"))
    P = [ca.SX.sym(f"p{k}", 2) for k in range(6)]

    def D(e: ca.SX) -> ca.SX:  # total time derivative along the jet
        return sum(ca.mtimes(ca.jacobian(e, P[k]), P[k + 1]) for k in range(5))

    Tv = ml * (P[2] - ca.vertcat(0, -g))  # rope force on the load: towards the cart
    T = ca.norm_2(Tv)
    e = Tv / T  # unit vector from the load to the cart
    L = -P[0][1] / e[1]
    s = P[0][0] + L * e[0]
    th = ca.atan2(-e[0], e[1])  # load = cart + L (sin th, -cos th) = cart - L e
    q = ca.vertcat(s, L, th, T)
    v = D(q)
    F = mc * D(D(s)) + T * e[0]  # mc s'' = F - T e_x (the rope pulls the cart to the load)
    u = ca.vertcat(F, D(D(T)))
    return ca.Function("crane_flat", P[:5], [q, v, u])


def planar_crane_flat(
    params: Mapping[str, float] | MultibodyModel, y_derivs
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact (flat) inverse of the extended :func:`planar_crane`.

    From the load trajectory: the rope force on the load is ``ml (p'' - g_vec)``; its
    magnitude is the tension ``T`` and its direction points to the cart, which fixes the
    cart position on the rail, the rope length and the angle; then ``F = mc s'' + T e_x``
    and the second input is ``T''``. Derivatives of these are formed exactly by
    differentiating along the jet ``(p, p', ...)``.

    Parameters
    ----------
    params : mapping or MultibodyModel
        ``{"mc": .., "ml": .., "g": ..}`` or the model (its defaults).
    y_derivs : array_like, shape (5, 2) or (5, 2, N)
        ``p, p', ..., p''''`` (load position and its derivatives).

    Returns
    -------
    q, v : numpy.ndarray, shape (4,) or (4, N)
        ``(s, L, theta, T)`` and their velocities.
    u : numpy.ndarray, shape (2,) or (2, N)
        ``(F, T'')``.

    Raises
    ------
    ModelError
        If ``y_derivs`` has the wrong shape.
    """
    if isinstance(params, MultibodyModel):
        params = dict(zip(params.param_names, params.p_default, strict=True))
    Y = np.asarray(y_derivs, dtype=float)
    if Y.ndim not in (2, 3) or Y.shape[:2] != (5, 2):
        raise ModelError(f"y_derivs must have shape (5, 2) or (5, 2, N), got {Y.shape}")
    fn = _jet_map(params)
    if Y.ndim == 2:
        q, v, u = fn(*[Y[k] for k in range(5)])
        return tuple(np.asarray(x, dtype=float).reshape(-1) for x in (q, v, u))
    N = Y.shape[2]
    q, v, u = fn.map(N)(*[Y[k] for k in range(5)])
    return tuple(np.asarray(x, dtype=float) for x in (q, v, u))
