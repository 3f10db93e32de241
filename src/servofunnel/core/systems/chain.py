"""A chain of masses coupled by springs and dampers, driven at the first mass.

Masses ``m_1 .. m_n`` on a line with positions ``x_1 .. x_n``; spring ``k_i`` and damper
``d_i`` connect mass ``i - 1`` and mass ``i`` (for ``i = 1``: the wall, if the chain is
anchored); the force ``u`` acts on mass 1:

.. math::

    m_i \\ddot x_i = F_i - F_{i+1} + \\delta_{i1} u, \\qquad
    F_i = k_i (x_{i-1} - x_i) + d_i (\\dot x_{i-1} - \\dot x_i), \\quad x_0 = 0,\\ F_{n+1} = 0.

With the last position as output the relative degree is ``2 n``: the chain is the
textbook example of an underactuated system whose inverse model needs high output
derivatives. The undamped chain is differentially flat with the last position as flat
output; :func:`chain_flat_input` gives its exact input.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import casadi as ca
import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel

__all__ = ["chain_flat_input", "chain_flat_state", "mass_spring_chain"]

ChainOutput = Literal["last_position", "last_velocity", "first_position", "first_velocity"]


def _per_element(
    name: str, value: float | Sequence[float], k: int, *, positive: bool
) -> list[float]:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        arr = np.full(k, float(arr[0]))
    if arr.shape != (k,):
        raise ModelError(f"{name} must be a scalar or have {k} entries, got {arr.size}")
    for i, val in enumerate(arr):
        if not np.isfinite(val) or (val <= 0 if positive else val < 0):
            rng = "> 0" if positive else ">= 0"
            raise ModelError(f"{name}[{i}] must be finite and {rng}, got {val}")
    return [float(x) for x in arr]


def mass_spring_chain(
    n_masses: int = 2,
    masses: float | Sequence[float] = 1.0,
    stiffness: float | Sequence[float] = 1.0,
    damping: float | Sequence[float] = 0.0,
    output: ChainOutput = "last_position",
    anchored: bool = True,
) -> MultibodyModel:
    """A mass-spring(-damper) chain with the force on the first mass.

    Parameters
    ----------
    n_masses : int
        Number of masses, >= 1.
    masses : float or sequence of float
        ``m_1 .. m_n`` (> 0); a scalar applies to all.
    stiffness : float or sequence of float
        Spring constants (> 0): ``k_1 .. k_n`` if ``anchored`` (``k_1`` ties mass 1 to
        the wall), else ``k_2 .. k_n``; a scalar applies to all.
    damping : float or sequence of float
        Damper constants (>= 0), same layout as ``stiffness``.
    output : {"last_position", "last_velocity", "first_position", "first_velocity"}
        The output; relative degrees ``2 n``, ``2 n - 1``, ``2`` and ``1``.
    anchored : bool
        Whether spring and damper 1 tie mass 1 to the wall; a free chain
        (``anchored=False``) has a rigid-body mode.

    Returns
    -------
    MultibodyModel
        Coordinates ``x1 .. xn``; parameters ``m1 .. mn``, ``k1 .. kn``, ``d1 .. dn``
        (without ``k1``, ``d1`` for a free chain); input ``force``; output ``xn``,
        ``xn_dot``, ``x1`` or ``x1_dot``.

    Raises
    ------
    ModelError
        If ``n_masses`` is not an integer >= 1 (>= 2 for a free chain), a parameter is
        out of range or has the wrong length, or ``output`` is unknown.
    """
    if isinstance(n_masses, bool) or not isinstance(n_masses, (int, np.integer)) or n_masses < 1:
        raise ModelError(f"n_masses must be an integer >= 1, got {n_masses!r}")
    n = int(n_masses)
    if not anchored and n < 2:
        raise ModelError("a free chain (anchored=False) needs n_masses >= 2")
    outputs = ("last_position", "last_velocity", "first_position", "first_velocity")
    if output not in outputs:
        raise ModelError(f"output must be one of {outputs}, got {output!r}")
    first = 1 if anchored else 2
    n_springs = n - first + 1
    m_vals = _per_element("masses", masses, n, positive=True)
    k_vals = _per_element("stiffness", stiffness, n_springs, positive=True)
    d_vals = _per_element("damping", damping, n_springs, positive=False)

    x = ca.SX.sym("x", n)
    v = ca.SX.sym("x_dot", n)
    u = ca.SX.sym("force")
    ms = [ca.SX.sym(f"m{i + 1}") for i in range(n)]
    ks = {i: ca.SX.sym(f"k{i}") for i in range(first, n + 1)}
    ds = {i: ca.SX.sym(f"d{i}") for i in range(first, n + 1)}

    def F(i: int):  # force of connection i (between mass i-1 and i) on mass i
        if i not in ks:
            return 0
        xl = x[i - 2] if i >= 2 else 0
        vl = v[i - 2] if i >= 2 else 0
        return ks[i] * (xl - x[i - 1]) + ds[i] * (vl - v[i - 1])

    f = ca.vertcat(*[F(i) - F(i + 1) for i in range(1, n + 1)])
    B = ca.DM.zeros(n, 1)
    B[0] = 1
    h = {
        "last_position": x[n - 1],
        "last_velocity": v[n - 1],
        "first_position": x[0],
        "first_velocity": v[0],
    }[output]
    out_name = {
        "last_position": f"x{n}",
        "last_velocity": f"x{n}_dot",
        "first_position": "x1",
        "first_velocity": "x1_dot",
    }[output]
    params = list(zip(ms, m_vals))
    params += [(ks[i], k_vals[i - first]) for i in ks]
    params += [(ds[i], d_vals[i - first]) for i in ds]
    return MultibodyModel(
        x,
        v,
        u,
        ca.diag(ca.vertcat(*ms)),
        f,
        B,
        h,
        params=params,
        name=f"mass_spring_chain_{n}",
        coordinate_names=tuple(f"x{i + 1}" for i in range(n)),
        input_names=("force",),
        output_names=(out_name,),
    )


def _chain_values(model_params: Mapping[str, float] | MultibodyModel) -> tuple[list, list]:
    if isinstance(model_params, MultibodyModel):
        model_params = dict(zip(model_params.param_names, model_params.p_default))
    vals = {str(key): float(val) for key, val in model_params.items()}
    n = 0
    while f"m{n + 1}" in vals:
        n += 1
    if n == 0:
        raise ModelError("model_params must contain the masses m1 .. mn")
    for key, val in vals.items():
        if key.startswith("d") and val != 0.0:
            raise ModelError(
                f"chain_flat_input is exact for the undamped chain only; got {key} = {val}"
            )
    m = [vals[f"m{i}"] for i in range(1, n + 1)]
    k = [vals.get(f"k{i}", 0.0) for i in range(1, n + 1)]
    for i in range(n):
        if m[i] <= 0:
            raise ModelError(f"m{i + 1} must be > 0, got {m[i]}")
        if i >= 1 and k[i] <= 0:
            raise ModelError(f"k{i + 1} must be > 0 for a flat chain, got {k[i]}")
        if k[i] < 0:
            raise ModelError(f"k{i + 1} must be >= 0, got {k[i]}")
    return m, k


def _flat(model_params, y_derivs) -> tuple[list[np.ndarray], np.ndarray]:
    m, k = _chain_values(model_params)
    n = len(m)
    Y = np.asarray(y_derivs, dtype=float)
    if Y.ndim == 0 or Y.shape[0] != 2 * n + 1:
        raise ModelError(
            f"y_derivs must hold y, y', ..., y^({2 * n}) ({2 * n + 1} rows) for a chain of {n} "
            f"masses, got shape {Y.shape}"
        )
    # X[i][j] = j-th derivative of x_{i+1}, known for j = 0 .. 2 (i + 1)
    X: list[np.ndarray] = [np.empty(0)] * n
    X[n - 1] = Y
    for i in range(n, 1, -1):  # mass i determines x_{i-1}
        xi = X[i - 1]
        jmax = 2 * (i - 1)
        right = 0.0
        if i < n:
            right = k[i] * (xi[: jmax + 1] - X[i][: jmax + 1])
        X[i - 2] = xi[: jmax + 1] + (m[i - 1] * xi[2 : jmax + 3] + right) / k[i - 1]
    x1 = X[0]
    u = m[0] * x1[2] + k[0] * x1[0]
    if n >= 2:
        u = u + k[1] * (x1[0] - X[1][0])
    return X, u


def chain_flat_input(
    model_params: Mapping[str, float] | MultibodyModel, y_derivs
) -> np.ndarray | float:
    """Exact input of the undamped chain for a given last-mass trajectory.

    With ``y = x_n`` the chain equations, read from the last mass backwards, give every
    position algebraically (flatness):
    ``x_{i-1} = x_i + (m_i x_i'' + k_{i+1} (x_i - x_{i+1})) / k_i`` for ``i = n .. 2``
    (no ``k_{n+1}`` term for ``i = n``), then
    ``u = m_1 x_1'' + k_1 x_1 + k_2 (x_1 - x_2)``. Each step uses two more derivatives,
    so ``u`` needs ``y .. y^(2n)``. For ``n = 2``: ``x_1 = y + m_2/k_2 y''``,
    ``u = m_1 x_1'' + k_1 x_1 + m_2 y''``.

    Parameters
    ----------
    model_params : mapping or MultibodyModel
        ``{"m1": .., "k1": .., ...}`` with the names of :func:`mass_spring_chain`
        (``k1`` missing or 0 for a free chain; damping entries must be 0), e.g.
        ``dict(zip(model.param_names, p))``; or the model itself (its defaults).
    y_derivs : array_like, shape (2 n + 1,) or (2 n + 1, N)
        ``y, y', ..., y^(2n)`` (at one or ``N`` instants).

    Returns
    -------
    float or numpy.ndarray, shape (N,)
        The force on mass 1.

    Raises
    ------
    ModelError
        If a damping is non-zero, a mass or spring ``k_2 .. k_n`` is not positive, or
        ``y_derivs`` has the wrong number of rows.
    """
    return _flat(model_params, y_derivs)[1]


def chain_flat_state(
    model_params: Mapping[str, float] | MultibodyModel, y_derivs
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of the undamped chain on a last-mass trajectory.

    The companion of :func:`chain_flat_input` (same recursion, same arguments): use it
    for consistent initial values.

    Parameters
    ----------
    model_params : mapping or MultibodyModel
        As for :func:`chain_flat_input`.
    y_derivs : array_like, shape (2 n + 1,) or (2 n + 1, N)
        ``y, y', ..., y^(2n)``.

    Returns
    -------
    q, v : numpy.ndarray, shape (n,) or (n, N)
        ``x_1 .. x_n`` and their velocities.

    Raises
    ------
    ModelError
        As for :func:`chain_flat_input`.
    """
    X, _ = _flat(model_params, y_derivs)
    return np.array([x[0] for x in X]), np.array([x[1] for x in X])
