"""Non-minimum-phase outputs: examples for the stable inversion (issue 15).

:func:`torsional_relocated`
    The paper's torsional oscillator (:mod:`servofunnel.core.systems.torsional`) with the
    relocated output ``y = phi1' + lam (phi2' - phi1')``: ``lam = 0`` is the collocated
    velocity of flywheel 1, ``lam = 1`` that of flywheel 2. Holding ``y`` fixed leaves the
    internal dynamics of the shaft twist ``z = phi1 - phi2``: with ``y = 0``,
    ``phi2' = -(1 - lam) z'`` and flywheel 2's equation gives
    ``I2 (1 - lam) z'' + d z' + k z = 0``, so the zero-dynamics eigenvalues are ``0`` (the
    rigid rotation) and the roots of ``I2 (1 - lam) s^2 + d s + k``: a damped oscillation
    (minimum phase) for ``lam < 1``, one root in the right half plane (non-minimum phase)
    for ``lam > 1``, about ``+-sqrt(k / (I2 (lam - 1)))`` (``+16.8, -16.7`` 1/s at
    ``lam = 2``). Tested against the normal form
    (:func:`~servofunnel.core.normal_form.byrnes_isidori`).
:func:`passive_joint_arm`
    A nonlinear non-minimum-phase multibody system: a planar two-link manipulator with a
    passive (spring-damper) second joint, the example class of Seifried (2012), *Two
    approaches for feedforward control and optimal design of underactuated multibody
    systems*, Multibody System Dynamics 27, 75-93, and Seifried (2014), *Dynamics of
    Underactuated Multibody Systems*, Springer; the stable-inversion BVP for such systems
    follows Brüls, Bastos and Seifried (2013), *A stable inversion method for feedforward
    control of constrained flexible multibody systems*, J. Comput. Nonlinear Dyn. 9(1).
    Two uniform rods move in the horizontal plane (no gravity); joint 1 is driven by the
    torque ``u`` through a hub of inertia ``J1``, joint 2 is passive with stiffness ``k``
    and damping ``d``. The output is the end effector's angle seen from the base,
    ``y = q1 + atan2(l2 sin q2, l1 + l2 cos q2)``, relative degree 2, with unstable zero
    dynamics (the classic non-minimum-phase behaviour of a flexible arm's tip), or, for a
    bench that measures the driven joint, its velocity ``q1'``. This is a variant, not a
    copy: the parameter values (:data:`ARM_NOMINAL`) and the exact tip-angle output are
    ours; the equations are the two-link equations derived in the function's notes.
"""

from __future__ import annotations

from typing import Literal

import casadi as ca
import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.core.systems.torsional import TORSIONAL_NOMINAL

__all__ = ["ARM_NOMINAL", "arm_tip_angle", "passive_joint_arm", "torsional_relocated"]

#: Default parameters of :func:`passive_joint_arm`: m, kg, kg, kg m^2, N m/rad, N m s/rad.
ARM_NOMINAL = {"l1": 0.5, "l2": 0.5, "m1": 1.0, "m2": 0.5, "J1": 0.05, "k": 4.0, "d": 0.05}


def _value(name: str, value: float, *, positive: bool = True) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(value) or (value <= 0 if positive else value < 0):
        raise ModelError(f"{name} must be finite and {'> 0' if positive else '>= 0'}, got {value}")
    return value


def torsional_relocated(
    lam: float,
    I1: float = TORSIONAL_NOMINAL["I1"],
    I2: float = TORSIONAL_NOMINAL["I2"],
    k: float = TORSIONAL_NOMINAL["k"],
    d: float = TORSIONAL_NOMINAL["d"],
) -> MultibodyModel:
    """The torsional oscillator with the output ``y = phi1' + lam (phi2' - phi1')``.

    Parameters
    ----------
    lam : float
        Output location, finite: ``0`` flywheel 1 (collocated), ``1`` flywheel 2;
        non-minimum phase for ``lam > 1``.
    I1, I2 : float
        Inertias, kg m^2 (> 0); defaults the paper's.
    k : float
        Shaft stiffness, N m/rad (> 0).
    d : float
        Shaft damping, N m s/rad (>= 0).

    Returns
    -------
    MultibodyModel
        Coordinates ``('phi1', 'phi2')``, input ``'torque'``, output ``'y_lam'``
        (relative degree 1 for ``lam != 1``: ``y' = (1 - lam) u / I1 + ...``). Parameters
        ``I1, I2, k, d`` as in :func:`~servofunnel.core.systems.torsional.torsional_oscillator`.

    Raises
    ------
    ModelError
        If a value is out of range.
    """
    try:
        lam = float(lam)
    except (TypeError, ValueError):
        raise ModelError(f"lam must be a finite number != 1, got {lam!r}") from None
    if not np.isfinite(lam) or lam == 1.0:
        raise ModelError(f"lam must be a finite number != 1 (no relative degree at 1), got {lam}")
    vals = {
        "I1": _value("I1", I1),
        "I2": _value("I2", I2),
        "k": _value("k", k),
        "d": _value("d", d, positive=False),
    }
    sI1, sI2, sk, sd = (ca.SX.sym(name) for name in vals)
    q, v, u = ca.SX.sym("phi", 2), ca.SX.sym("phi_dot", 2), ca.SX.sym("torque")
    shaft = sk * (q[0] - q[1]) + sd * (v[0] - v[1])
    return MultibodyModel(
        q,
        v,
        u,
        ca.diag(ca.vertcat(sI1, sI2)),
        ca.vertcat(-shaft, shaft),
        ca.vertcat(1, 0),
        v[0] + lam * (v[1] - v[0]),
        params=[(sI1, vals["I1"]), (sI2, vals["I2"]), (sk, vals["k"]), (sd, vals["d"])],
        name=f"torsional_relocated_{lam:g}",
        coordinate_names=("phi1", "phi2"),
        input_names=("torque",),
        output_names=("y_lam",),
    )


def arm_tip_angle(q1, q2, l1: float, l2: float):
    """The end effector's angle seen from the base, ``q1 + atan2(l2 sin q2, l1 + l2 cos q2)``.

    Works on numpy arrays and CasADi expressions alike.

    Parameters
    ----------
    q1 : float, numpy.ndarray or casadi.SX or casadi.MX
        Angle of the actuated first link, in rad.
    q2 : float, numpy.ndarray or casadi.SX or casadi.MX
        Angle of the passive second link relative to the first, in rad.
    l1 : float
        Length of the first link, in m (> 0).
    l2 : float
        Length of the second link, in m (> 0).

    Returns
    -------
    numpy.ndarray or casadi.SX or casadi.MX
        The tip angle in rad, of the same kind as the inputs.
    """
    if isinstance(q1, (ca.SX, ca.MX)) or isinstance(q2, (ca.SX, ca.MX)):
        return q1 + ca.atan2(l2 * ca.sin(q2), l1 + l2 * ca.cos(q2))
    return np.asarray(q1) + np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))


def passive_joint_arm(
    l1: float = ARM_NOMINAL["l1"],
    l2: float = ARM_NOMINAL["l2"],
    m1: float = ARM_NOMINAL["m1"],
    m2: float = ARM_NOMINAL["m2"],
    J1: float = ARM_NOMINAL["J1"],
    k: float = ARM_NOMINAL["k"],
    d: float = ARM_NOMINAL["d"],
    output: Literal["tip_angle", "joint_velocity"] = "tip_angle",
) -> MultibodyModel:
    """Planar two-link arm, joint 1 driven, joint 2 passive (spring-damper); tip-angle output.

    Parameters
    ----------
    l1, l2 : float
        Link lengths, m (> 0).
    m1, m2 : float
        Rod masses, kg (> 0).
    J1 : float
        Hub inertia at joint 1, kg m^2 (> 0).
    k : float
        Passive joint stiffness, N m/rad (> 0).
    d : float
        Passive joint damping, N m s/rad (>= 0). Defaults: :data:`ARM_NOMINAL`.
    output : {"tip_angle", "joint_velocity"}
        ``"tip_angle"``: :func:`arm_tip_angle` (non-minimum phase, relative degree 2);
        ``"joint_velocity"``: ``q1'``, the collocated measurement (minimum phase,
        relative degree 1), e.g. for a bench whose feedback measures the driven joint.

    Returns
    -------
    MultibodyModel
        ``q = (q1, q2)``: the angle of link 1 and the relative angle of link 2; input
        ``'torque'`` on joint 1; output ``'tip_angle'`` or ``'q1_dot'``. Parameters
        are symbols with the given values as defaults.

    Raises
    ------
    ModelError
        For a value out of range or an unknown ``output``.

    Notes
    -----
    Uniform rods: link 1 has inertia ``m1 l1^2 / 3`` about joint 1; link 2 has its centre
    of mass at ``l1 e(q1) + l2 / 2 e(q1 + q2)``. Lagrange's equations give the mass matrix
    ``M11 = J1 + m1 l1^2 / 3 + m2 (l1^2 + l2^2 / 3 + l1 l2 cos q2)``,
    ``M12 = m2 (l2^2 / 3 + l1 l2 cos q2 / 2)``, ``M22 = m2 l2^2 / 3`` and, with
    ``h = m2 l1 l2 sin(q2) / 2``, the forces
    ``f = (h (2 q1' q2' + q2'^2), -h q1'^2 - k q2 - d q2')``; ``B = (1, 0)``. The energy
    ``q'^T M q' / 2 + k q2^2 / 2`` is conserved for ``d = 0``, ``u = 0`` (tested).
    """
    if output not in ("tip_angle", "joint_velocity"):
        raise ModelError(f"output must be 'tip_angle' or 'joint_velocity', got {output!r}")
    vals = {"l1": l1, "l2": l2, "m1": m1, "m2": m2, "J1": J1, "k": k, "d": d}
    vals = {n: _value(n, x, positive=n != "d") for n, x in vals.items()}
    sym = {n: ca.SX.sym(n) for n in vals}
    l1, l2, m1, m2, J1, k, d = (sym[n] for n in ("l1", "l2", "m1", "m2", "J1", "k", "d"))
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("torque")
    c2, s2 = ca.cos(q[1]), ca.sin(q[1])
    M12 = m2 * (l2**2 / 3 + l1 * l2 * c2 / 2)
    M = ca.vertcat(
        ca.horzcat(J1 + m1 * l1**2 / 3 + m2 * (l1**2 + l2**2 / 3 + l1 * l2 * c2), M12),
        ca.horzcat(M12, m2 * l2**2 / 3),
    )
    h = m2 * l1 * l2 * s2 / 2
    f = ca.vertcat(h * (2 * v[0] * v[1] + v[1] ** 2), -h * v[0] ** 2 - k * q[1] - d * v[1])
    return MultibodyModel(
        q,
        v,
        u,
        M,
        f,
        ca.vertcat(1, 0),
        arm_tip_angle(q[0], q[1], l1, l2) if output == "tip_angle" else v[0],
        params=[(sym[n], vals[n]) for n in vals],
        name="passive_joint_arm",
        coordinate_names=("q1", "q2"),
        input_names=("torque",),
        output_names=("tip_angle",) if output == "tip_angle" else ("q1_dot",),
    )
