"""Building the servo-constraint residual: the discretised inverse-model DAE of one step.

The equations of motion ``q' = v``, ``M(q) v' = f(q, v) + B(q) u`` are appended by the
servo-constraints ``h(q, v) = y_ref(t)``. The DAE in ``(q, v, u)`` is discretised on the
grid ``t_k = t0 + k dt`` by backward differences,

.. code-block:: text

    implicit Euler (a0, a1, a2) = (1, -1, 0); BDF2 (a0, a1, a2) = (3/2, -2, 1/2)
    D(x) = a0 x_{k+1} + a1 x_k + a2 x_{k-1}

and solved step by step for the unknowns ``z``. Two formulations:

``"direct"`` (the paper's scheme; the default for relative degree 1)
    ``z = (q_{k+1}, v_{k+1}, u_{k+1})``::

        R1 = D(q) - dt v_{k+1}                                              (n rows)
        R2 = M(q_{k+1}) D(v) - dt (f(q_{k+1}, v_{k+1}) + B(q_{k+1}) u_{k+1}) (n rows)
        R3 = h(q_{k+1}, v_{k+1}) - y_ref(t_{k+1})                           (m rows)

    The scheme differences ``y_ref`` ``r`` times: fine for ``r = 1``, but at relative
    degree ``r`` rounding is amplified by ``dt^-r``.
``"projected"`` (index reduction; the default for relative degree >= 2)
    The hidden constraints are imposed with the reference's *exact* derivatives: with
    ``phi_i^j = L_f^j h_i`` (``j < r_i``, functions of ``(q, v)``; ``c(q, v)`` stacks them)
    and ``phi_i^{r_i}(q, v, u) = L_f^{r_i} h_i + L_g L_f^{r_i - 1} h_i u``,
    ``z = (q_{k+1}, v_{k+1}, u_{k+1}, mu)`` with ``sum r_i`` multipliers ``mu``::

        R1 = D(q) - dt v_{k+1} - G_q^T mu                                   (n rows)
        R2 = M D(v) - dt (f + B u_{k+1}) - G_v^T mu                         (n rows)
        R3 = c(q_{k+1}, v_{k+1}) - (y_ref^(j)(t_{k+1}))_{i, j < r_i}        (sum r_i rows)
        R4 = phi^r(q_{k+1}, v_{k+1}, u_{k+1}) - y_ref^(r)(t_{k+1})          (m rows)

    with ``G = dc/d(q, v)``: the state is projected onto the constraint manifold of the
    exact reference (the multipliers absorb the scheme's local error, ``mu = O(dt^{p+1})``)
    and the input comes from the ``r``-th derivative condition. The Jacobian stays
    ``O(1)``-conditioned as ``dt -> 0`` (no ``dt^-r``), the internal dynamics are
    integrated at the method's order, and where there are no internal dynamics (a flat
    output, ``sum r_i = 2 n``) the input is exact to rounding.

The dynamics are multiplied by ``M`` (no inverse). BDF2 takes its first step by implicit
Euler (there is no ``x_{-1}``).

The per-row scale ``S`` of the convergence test (:mod:`servofunnel.core.feedforward.newton`)
is ``1 +`` the sum of the magnitudes of the terms of each row.

The relative degree is determined here as well (:func:`lie_structure`): by the decoupling
matrix, and by checking that the lower-order input coefficients vanish *identically* (in
structure, or numerically at the point and at points of a neighbourhood), not only at the
initial point; a coefficient that vanishes at the point only makes the relative degree
ill-defined there and is refused (:class:`IllPosedOutput`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from servofunnel.core.kernels import KernelLibrary, compile_functions
from servofunnel.core.model import ModelError, MultibodyModel

__all__ = [
    "FORMULATIONS",
    "IllPosedOutput",
    "LieStructure",
    "ServoResidual",
    "build_residual",
    "compile_residual",
    "lie_structure",
]

FORMULATIONS = ("direct", "projected")


class IllPosedOutput(ValueError):
    """The output's relative degree is not defined (or changes) where the solve needs it.

    Parameters
    ----------
    message : str
        The full message (time, state and both relative degrees).
    t : float or None
        The time at which the problem was found (``None``: at construction).
    q, v : numpy.ndarray or None
        The state there.
    degree, degree_here : tuple of int
        The relative degree the solver uses and the one found at ``(q, v)``.

    Attributes
    ----------
    t, q, v, degree, degree_here
        As the parameters.
    """

    def __init__(self, message: str, t=None, q=None, v=None, degree=(), degree_here=()):
        super().__init__(message)
        self.t = t
        self.q = None if q is None else np.asarray(q, dtype=float).copy()
        self.v = None if v is None else np.asarray(v, dtype=float).copy()
        self.degree = tuple(degree)
        self.degree_here = tuple(degree_here)


@dataclass(frozen=True)
class LieStructure:
    """Output derivatives of a model and its relative degree at a point.

    Attributes
    ----------
    relative_degree : tuple of int
        ``r_i`` per output.
    phi : list of list of casadi.SX
        ``phi[i][j] = L_f^j h_i`` for ``j < r_i`` (no input dependence).
    top : casadi.SX, shape (m, 1)
        ``phi_i^{r_i}(q, v, u)`` (affine in ``u``).
    decoupling : casadi.SX, shape (m, m)
        ``d top / du``.
    lower : casadi.SX
        The input coefficients of the derivatives of order ``< r_i`` that are not
        structurally zero (numerically zero at the point and its neighbourhood); empty
        when all vanish structurally.
    check : casadi.Function
        ``(q, v, p) -> (decoupling, lower)``, for checks along a trajectory.
    state_dependent : bool
        Whether ``decoupling`` or ``lower`` depend on ``(q, v)`` (otherwise one check at the
        initial point covers every state).
    """

    relative_degree: tuple[int, ...]
    phi: list
    top: ca.SX
    decoupling: ca.SX
    lower: ca.SX
    check: ca.Function
    state_dependent: bool


def _neighbourhood(x0: np.ndarray, count: int = 6, seed: int = 20261214) -> list[np.ndarray]:
    """Points near ``x0`` at relative radii 1e-1, 1e-2, 1e-3 (fixed pseudo-random directions)."""
    rng = np.random.default_rng(seed)
    pts = []
    for radius in (1e-1, 1e-2, 1e-3):
        for _ in range(count // 3 or 1):
            d = rng.standard_normal(x0.size)
            d /= max(np.linalg.norm(d), 1e-300)
            pts.append(x0 + radius * (1.0 + np.abs(x0)) * d)
    return pts


def _magnitude(value) -> float:
    """``max |value|``; non-finite entries (a point outside the model's domain) count as 0."""
    a = np.abs(np.asarray(value, dtype=float))
    return float(np.max(np.where(np.isfinite(a), a, 0.0), initial=0.0))


def lie_structure(
    model: MultibodyModel,
    q0: np.ndarray,
    v0: np.ndarray,
    p: np.ndarray,
    tol: float = 1e-9,
) -> LieStructure:
    """Relative degree of every output at ``(q0, v0)``, checked in a neighbourhood.

    Parameters
    ----------
    model : MultibodyModel
        The model.
    q0, v0 : numpy.ndarray, shape (n,)
        The point.
    p : numpy.ndarray
        Parameter vector.
    tol : float
        An input coefficient with ``max |.| <= tol * (1 + max |decoupling row|)`` counts as
        zero.

    Returns
    -------
    LieStructure

    Raises
    ------
    IllPosedOutput
        If an output has no relative degree within ``2 n + 1`` derivatives, if a
        lower-order input coefficient vanishes at the point but not in its neighbourhood
        (the relative degree at the point differs from the one nearby: both are named),
        or if the decoupling matrix is singular at the point.
    """
    s = model.sym
    x_q, x_v, x_u = s.q, s.v, s.u
    n, m = model.n, model.m
    acc = model.acceleration
    x0 = np.concatenate([q0, v0])
    near = _neighbourhood(x0)
    xs = ca.vertcat(x_q, x_v)
    phis: list[list[ca.SX]] = []
    tops, lowers, degrees = [], [], []
    for i in range(model.n_out):
        phi = model.h[i]
        chain = []
        for k in range(1, 2 * n + 2):
            chain.append(phi)
            dphi = ca.mtimes(ca.jacobian(phi, x_q), x_v) + ca.mtimes(ca.jacobian(phi, x_v), acc)
            g = ca.jacobian(dphi, x_u)
            if g.nnz() == 0 or not ca.depends_on(dphi, x_u):
                phi = dphi
                continue
            gf = ca.Function("g", [xs, s.p], [g])
            here = _magnitude(gf(x0, p))
            there = [_magnitude(gf(xn, p)) for xn in near]
            big = max(here, *there)
            if here > tol * max(1.0, big) and here > tol:
                degrees.append(k)
                tops.append(dphi)
                break
            if big > tol:
                far = int(np.argmax(there))
                try:
                    at_point = model.relative_degree(q0, v0, p, tol=tol)[i]
                    said = f"{at_point} at the point"
                except ModelError:
                    at_point, said = 0, "undefined at the point"
                raise IllPosedOutput(
                    f"output {model.output_names[i]!r} of model {model.name} has no well-defined "
                    f"relative degree at q = {np.asarray(q0).tolist()}, v = "
                    f"{np.asarray(v0).tolist()}: its input coefficient of order {k} vanishes "
                    f"there but not nearby (|L_g L_f^{k - 1} h| = {there[far]:.3g} at q = "
                    f"{near[far][:n].tolist()}), so the relative degree is {said} and {k} in "
                    "every neighbourhood: the servo-constraint problem is singular (choose "
                    "another output, one with the same relative degree around the initial "
                    "point, or a dynamic extension)",
                    degree=(at_point,),
                    degree_here=(k,),
                    q=q0,
                    v=v0,
                )
            lowers.append(g)
            phi = ca.substitute(dphi, x_u, ca.DM.zeros(m, 1))
        else:
            raise IllPosedOutput(
                f"output {model.output_names[i]!r} of model {model.name} has no relative "
                f"degree at q = {np.asarray(q0).tolist()}: none of its first {2 * n + 1} time "
                "derivatives depends on the input",
                q=q0,
                v=v0,
            )
        phis.append(chain)
    top = ca.vertcat(*tops)
    dec = ca.jacobian(top, x_u)
    lower = ca.vertcat(*[ca.reshape(g, -1, 1) for g in lowers]) if lowers else ca.SX(0, 1)
    check = ca.Function("wellposed", [x_q, x_v, s.p], [ca.densify(dec), ca.densify(lower)])
    D = np.asarray(check(q0, v0, p)[0], dtype=float).reshape(m, m)
    sv = np.linalg.svd(D, compute_uv=False)
    if m > 1 and not (sv[-1] > 1e-10 * sv[0]):
        raise IllPosedOutput(
            f"model {model.name}: the decoupling matrix of the outputs "
            f"{list(model.output_names)} (relative degrees {tuple(degrees)}) is singular at "
            f"q = {np.asarray(q0).tolist()}, v = {np.asarray(v0).tolist()} (singular values "
            f"{sv.tolist()}): there is no vector relative degree (a dynamic extension or "
            "another output is needed)",
            q=q0,
            v=v0,
            degree=tuple(degrees),
        )
    dep = bool(ca.depends_on(ca.vertcat(ca.reshape(dec, -1, 1), lower), xs))
    return LieStructure(tuple(degrees), phis, top, dec, lower, check, dep)


@dataclass
class ServoResidual:
    """The symbolic step residual of one formulation (see the module docstring).

    Attributes
    ----------
    res, jac : casadi.Function
        ``(z, hist, coef, t, yr, dt, p) -> (F, S)`` and ``-> J`` (dense ``dF/dz``).
    nz : int
        Number of unknowns.
    n_yr : int
        Length of the reference input ``yr`` (used when the reference is not compiled in).
    orders : list of (int, int)
        ``(output i, derivative order j)`` of each entry of ``yr``.
    reference_compiled : bool
        Whether the reference is part of the residual (symbolic face).
    formulation : str
        ``"direct"`` or ``"projected"``.
    """

    res: ca.Function
    jac: ca.Function
    nz: int
    n_yr: int
    orders: list
    reference_compiled: bool
    formulation: str


def build_residual(
    model: MultibodyModel, reference, lie: LieStructure, formulation: str
) -> ServoResidual:
    """Build the step residual of ``formulation`` for ``model`` and ``reference``.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model.
    reference : servofunnel.core.reference.Reference
        ``y_ref``; its symbolic face (if any) is compiled in.
    lie : LieStructure
        The output derivatives (:func:`lie_structure`).
    formulation : {"direct", "projected"}
        The formulation.

    Returns
    -------
    ServoResidual
    """
    n, m = model.n, model.m
    s = model.sym
    r = lie.relative_degree
    if formulation == "direct":
        orders = [(i, 0) for i in range(m)]
        n_mu = 0
    else:
        orders = [(i, j) for i in range(m) for j in range(r[i] + 1)]
        n_mu = sum(r)
    nz = 2 * n + m + n_mu
    z = ca.SX.sym("z", nz)
    hist = ca.SX.sym("hist", 4 * n)
    coef = ca.SX.sym("coef", 3)
    t = ca.SX.sym("t")
    yr = ca.SX.sym("yr", len(orders))
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", s.p.numel())
    q1, v1, u1 = z[:n], z[n : 2 * n], z[2 * n : 2 * n + m]
    qn, vn, qm, vm = hist[:n], hist[n : 2 * n], hist[2 * n : 3 * n], hist[3 * n :]
    fns = model.functions
    Mq = fns["M"](q1, p)
    fq = fns["f"](q1, v1, p)
    Bq = fns["B"](q1, p)
    sym = [reference.symbolic(t, j) for j in range(max(j for _, j in orders) + 1)]
    compiled = all(e is not None for e in sym)
    if compiled:
        yref = ca.vertcat(*[ca.reshape(sym[j], m, 1)[i] for i, j in orders])
    else:
        yref = yr
    a0, a1, a2 = coef[0], coef[1], coef[2]
    dq = a0 * q1 + a1 * qn + a2 * qm
    dv = a0 * v1 + a1 * vn + a2 * vm
    R1 = dq - dt * v1
    R2 = ca.mtimes(Mq, dv) - dt * (fq + ca.mtimes(Bq, u1))
    S1 = 1 + ca.fabs(a0 * q1) + ca.fabs(a1 * qn) + ca.fabs(a2 * qm) + dt * ca.fabs(v1)
    S2 = (
        1
        + ca.mtimes(ca.fabs(Mq), ca.fabs(a0 * v1) + ca.fabs(a1 * vn) + ca.fabs(a2 * vm))
        + dt * (ca.fabs(fq) + ca.mtimes(ca.fabs(Bq), ca.fabs(u1)))
    )
    if formulation == "direct":
        hq = fns["h"](q1, v1, p)
        F = ca.vertcat(R1, R2, hq - yref)
        S = ca.vertcat(S1, S2, 1 + ca.fabs(yref))
    else:
        mu = z[2 * n + m :]
        sub_from = ca.vertcat(s.q, s.v, s.u, s.p)
        sub_to = ca.vertcat(q1, v1, u1, p)
        c = ca.vertcat(*[phi for chain in lie.phi for phi in chain])
        G = ca.jacobian(c, ca.vertcat(s.q, s.v))
        c1, G1, top1, dec1 = ca.substitute([c, G, lie.top, lie.decoupling], [sub_from], [sub_to])
        is_top = np.array([j == r[i] for i, j in orders])
        y_low = ca.vertcat(*[yref[k] for k in np.flatnonzero(~is_top)])
        y_top = ca.vertcat(*[yref[k] for k in np.flatnonzero(is_top)])
        GqT, GvT = G1[:, :n].T, G1[:, n:].T
        F = ca.vertcat(
            R1 - ca.mtimes(GqT, mu),
            R2 - ca.mtimes(GvT, mu),
            c1 - y_low,
            top1 - y_top,
        )
        amu = ca.fabs(mu)
        S = ca.vertcat(
            S1 + ca.mtimes(ca.fabs(GqT), amu),
            S2 + ca.mtimes(ca.fabs(GvT), amu),
            1 + ca.fabs(y_low),
            1 + ca.fabs(y_top) + ca.mtimes(ca.fabs(dec1), ca.fabs(u1)),
        )
    J = ca.densify(ca.jacobian(F, z))
    args = [z, hist, coef, t, yr, dt, p]
    names = ["z", "hist", "coef", "t", "yr", "dt", "p"]
    res = ca.Function("sf_ffw_res", args, [ca.densify(F), ca.densify(S)], names, ["F", "S"])
    jac = ca.Function("sf_ffw_jac", args, [J], names, ["J"])
    return ServoResidual(res, jac, nz, len(orders), orders, compiled, formulation)


def compile_residual(residual: ServoResidual, n: int, m: int, c_source: str) -> KernelLibrary:
    """Compile the residual and Jacobian together with the C Newton driver.

    Parameters
    ----------
    residual : ServoResidual
        The residual.
    n, m : int
        Number of coordinates and inputs.
    c_source : str
        The driver's C text (``newton.c``), appended after its configuration block.

    Returns
    -------
    KernelLibrary
    """
    fns = [residual.res, residual.jac]
    sz = {
        "SF_SZ_ARG": max(f.sz_arg() for f in fns),
        "SF_SZ_RES": max(f.sz_res() for f in fns),
        "SF_SZ_IW": max(1, *(f.sz_iw() for f in fns)),
        "SF_SZ_W": max(1, *(f.sz_w() for f in fns)),
    }
    head = "\n".join(
        [
            "/* servofunnel feedforward driver configuration */",
            f"#define SF_NQ {n}",
            f"#define SF_NU {m}",
            f"#define SF_NZ {residual.nz}",
            *(f"#define {k} {v}" for k, v in sz.items()),
        ]
    )
    return compile_functions(fns, extra_c=head + "\n" + c_source)
