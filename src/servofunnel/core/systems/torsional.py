"""The paper's test bench: a two-flywheel torsional oscillator.

Two flywheels (inertias ``I1``, ``I2``) on an elastic shaft (stiffness ``k``, damping
``d``); the torque ``u`` acts on flywheel 1:

.. math::

    I_1 \\ddot\\varphi_1 = -d(\\dot\\varphi_1 - \\dot\\varphi_2) - k(\\varphi_1 - \\varphi_2) + u,
    \\qquad
    I_2 \\ddot\\varphi_2 = d(\\dot\\varphi_1 - \\dot\\varphi_2) + k(\\varphi_1 - \\varphi_2).

The model here is the smooth nominal one: no friction. The bench (:mod:`servofunnel.sim.bench`)
adds the Coulomb friction of flywheel 1 as a separate friction object acting on that
coordinate.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Literal

import casadi as ca
import numpy as np

from servofunnel.core.linear import LinearSystem
from servofunnel.core.model import ModelError, MultibodyModel

__all__ = ["TORSIONAL_NOMINAL", "torsional_oscillator", "torsional_reduced_linear"]

#: Nominal parameters of the bench (the paper's): kg m^2, kg m^2, N m/rad, N m s/rad.
TORSIONAL_NOMINAL = MappingProxyType({"I1": 0.136, "I2": 0.12, "k": 33.6, "d": 0.016})

#: ``(dphi, phi1', phi2') = W (phi1, phi2, phi1', phi2')``: removes the rigid-body rotation.
_W_REDUCE = np.array([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _check(name: str, value: float, *, positive: bool) -> float:
    value = float(value)
    if not np.isfinite(value) or (value <= 0 if positive else value < 0):
        rng = "> 0" if positive else ">= 0"
        raise ModelError(f"{name} must be finite and {rng}, got {value}")
    return value


def torsional_oscillator(
    I1: float = 0.136,
    I2: float = 0.12,
    k: float = 33.6,
    d: float = 0.016,
    output: Literal["velocity", "angle"] = "velocity",
) -> MultibodyModel:
    """The torsional oscillator in minimal coordinates ``q = (phi1, phi2)``.

    Smooth and frictionless: the bench adds friction on ``phi1`` as a separate object.

    Parameters
    ----------
    I1, I2 : float
        Inertias of the driven and the free flywheel, kg m^2 (> 0). Default values are
        the paper's nominal ones.
    k : float
        Shaft stiffness, N m/rad (> 0).
    d : float
        Shaft damping, N m s/rad (>= 0).
    output : {"velocity", "angle"}
        ``"velocity"``: ``y = phi1'`` (named ``phi1_dot``, relative degree 1, the paper's
        output); ``"angle"``: ``y = phi1`` (named ``phi1``, relative degree 2).

    Returns
    -------
    MultibodyModel
        Parameters are the symbols ``I1, I2, k, d`` with the given values as defaults,
        so ``model.params(I1=...)`` gives a perturbed parameter vector. Coordinates
        ``('phi1', 'phi2')``, input ``'torque'``.

    Raises
    ------
    ModelError
        If a parameter is out of range or ``output`` is unknown.
    """
    vals = {
        "I1": _check("I1", I1, positive=True),
        "I2": _check("I2", I2, positive=True),
        "k": _check("k", k, positive=True),
        "d": _check("d", d, positive=False),
    }
    if output not in ("velocity", "angle"):
        raise ModelError(f"output must be 'velocity' or 'angle', got {output!r}")
    sI1, sI2, sk, sd = (ca.SX.sym(name) for name in vals)
    q = ca.SX.sym("phi", 2)
    v = ca.SX.sym("phi_dot", 2)
    u = ca.SX.sym("torque")
    shaft = sk * (q[0] - q[1]) + sd * (v[0] - v[1])
    M = ca.diag(ca.vertcat(sI1, sI2))
    f = ca.vertcat(-shaft, shaft)
    B = ca.vertcat(1, 0)
    h = v[0] if output == "velocity" else q[0]
    return MultibodyModel(
        q,
        v,
        u,
        M,
        f,
        B,
        h,
        params=[(sI1, vals["I1"]), (sI2, vals["I2"]), (sk, vals["k"]), (sd, vals["d"])],
        name="torsional_oscillator",
        coordinate_names=("phi1", "phi2"),
        input_names=("torque",),
        output_names=("phi1_dot" if output == "velocity" else "phi1",),
    )


def torsional_reduced_linear(
    I1: float = 0.136, I2: float = 0.12, k: float = 33.6, d: float = 0.016
) -> LinearSystem:
    """The paper's reduced linear model, ``x = (dphi, phi1', phi2')``, ``y = phi1'``.

    Derived, not typed: the 4-state linearisation of :func:`torsional_oscillator`
    (``x4 = (phi1, phi2, phi1', phi2')``) has the rigid-body rotation ``(1, 1, 0, 0)`` in
    the kernel of ``A`` and of ``C``, so restricting to ``x = W x4`` with
    ``W = [[1, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]`` is exact
    (:meth:`LinearSystem.reduce`). The result equals ``A = M^{-1} A~``, ``B = M^{-1} B~``,
    ``C = [0, 1, 0]`` with ``M = diag(1, I1, I2)``,
    ``A~ = [[0, 1, -1], [-k, -d, d], [k, d, -d]]``, ``B~ = [0, 1, 0]^T``.

    Parameters
    ----------
    I1, I2 : float
        Inertias, kg m^2 (> 0).
    k : float
        Shaft stiffness, N m/rad (> 0).
    d : float
        Shaft damping, N m s/rad (>= 0).

    Returns
    -------
    LinearSystem
        States ``('dphi', 'phi1_dot', 'phi2_dot')``, input ``'torque'``, output
        ``'phi1_dot'``.

    Raises
    ------
    ModelError
        If a parameter is out of range.
    """
    full = torsional_oscillator(I1, I2, k, d, output="velocity").linearize()
    return full.reduce(_W_REDUCE, state_names=("dphi", "phi1_dot", "phi2_dot"))
