"""A free three-inertia torsional chain driven at the first inertia (a motor, two shafts).

Inertias ``J1, J2, J3`` (kg m^2) at angles ``phi1, phi2, phi3`` (rad); shaft ``i``
(stiffness ``k_i`` in N m/rad, damping ``d_i`` in N m s/rad) couples inertia ``i`` and
``i + 1``; the motor torque ``tau`` (N m) acts on ``J1``; nothing ties the chain to the
ground (a rigid-body mode):

.. math::

    J_1 \\ddot\\varphi_1 &= \\tau - T_1, \\qquad
    J_2 \\ddot\\varphi_2 = T_1 - T_2, \\qquad J_3 \\ddot\\varphi_3 = T_2, \\\\
    T_i &= k_i (\\varphi_i - \\varphi_{i+1}) + d_i (\\dot\\varphi_i - \\dot\\varphi_{i+1}).

With the velocity of ``J3`` as output the relative degree is 3, reached only through the
two dampers: ``y''' = (d_1 d_2 / (J_1 J_2 J_3)) tau + ...``. The transfer function
``tau -> phi3'`` has its zeros at ``-k_1/d_1`` and ``-k_2/d_2`` (-1000 and -750 rad/s for
the defaults): below them the output behaves as one of relative degree 5.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import casadi as ca
import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel

__all__ = ["three_mass_chain"]

ThreeMassOutput = Literal["velocity3", "velocity1"]


def _three(name: str, value: Sequence[float], k: int, *, positive: bool) -> list[float]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (k,):
        raise ModelError(f"{name} must have {k} entries, got {arr.size}")
    for i, v in enumerate(arr):
        if not np.isfinite(v) or (v <= 0 if positive else v < 0):
            raise ModelError(
                f"{name}[{i}] must be finite and {'> 0' if positive else '>= 0'}, got {v}"
            )
    return [float(v) for v in arr]


def three_mass_chain(
    inertias: Sequence[float] = (0.1, 0.05, 0.08),
    stiffness: Sequence[float] = (20.0, 15.0),
    damping: Sequence[float] = (0.02, 0.02),
    output: ThreeMassOutput = "velocity3",
) -> MultibodyModel:
    """The three-inertia chain of the module docstring.

    Parameters
    ----------
    inertias : sequence of 3 float
        ``J1, J2, J3`` in kg m^2 (> 0).
    stiffness : sequence of 2 float
        ``k1, k2`` in N m/rad (> 0).
    damping : sequence of 2 float
        ``d1, d2`` in N m s/rad (>= 0; with a zero the relative degree of ``velocity3``
        is 5, not 3).
    output : {"velocity3", "velocity1"}
        ``phi3'`` (relative degree 3 with damping) or the motor's ``phi1'`` (1), rad/s.

    Returns
    -------
    MultibodyModel
        Coordinates ``phi1, phi2, phi3``; parameters ``J1, J2, J3, k1, k2, d1, d2``;
        input ``tau`` (N m); output ``phi3_dot`` or ``phi1_dot``.

    Raises
    ------
    ModelError
        On a value out of range, a wrong length or an unknown output.
    """
    if output not in ("velocity3", "velocity1"):
        raise ModelError(f"output must be 'velocity3' or 'velocity1', got {output!r}")
    J_v = _three("inertias", inertias, 3, positive=True)
    k_v = _three("stiffness", stiffness, 2, positive=True)
    d_v = _three("damping", damping, 2, positive=False)
    q = ca.SX.sym("phi", 3)
    v = ca.SX.sym("phi_dot", 3)
    tau = ca.SX.sym("tau")
    J = [ca.SX.sym(f"J{i + 1}") for i in range(3)]
    k = [ca.SX.sym(f"k{i + 1}") for i in range(2)]
    d = [ca.SX.sym(f"d{i + 1}") for i in range(2)]
    T = [k[i] * (q[i] - q[i + 1]) + d[i] * (v[i] - v[i + 1]) for i in range(2)]
    f = ca.vertcat(-T[0], T[0] - T[1], T[1])
    B = ca.DM([[1.0], [0.0], [0.0]])
    h, name = (v[2], "phi3_dot") if output == "velocity3" else (v[0], "phi1_dot")
    params = list(zip(J, J_v)) + list(zip(k, k_v)) + list(zip(d, d_v))
    return MultibodyModel(
        q,
        v,
        tau,
        ca.diag(ca.vertcat(*J)),
        f,
        B,
        h,
        params=params,
        name="three_mass_chain",
        coordinate_names=("phi1", "phi2", "phi3"),
        input_names=("tau",),
        output_names=(name,),
    )
