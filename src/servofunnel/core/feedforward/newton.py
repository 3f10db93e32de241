"""The two Newton backends of the servo-constraint step: the C driver's glue and numpy.

Both iterate on the same compiled residual ``F(z)``, scale ``S(z)`` and Jacobian
``dF/dz`` (:mod:`servofunnel.core.feedforward.residual`):

* the hand-written C driver ``newton.c`` (dense LU with partial pivoting, early exit, no
  allocation), appended to the CasADi-generated C of the residual; one online step is a
  single ctypes call (:class:`Ctx` is its context structure) and the offline loop is C;
* :func:`py_newton`, the same iteration in numpy on the same residual and Jacobian kernels
  (used without a C compiler, ``SERVOFUNNEL_BACKEND=casadi``, or ``backend="python"``);
  it agrees with the C path to rounding (~1e-13).

Newton iteration
----------------
Predictor ``(q_k + dt v_k, v_k, u_k)`` (and zero for any further unknowns). Convergence
test on the *relatively scaled* residual ``||F||_S = max_i |F_i| / S_i <= tol``, ``S_i = 1
+ (sum of the magnitudes of the terms of row i)`` for the equations of motion and ``1 +
|y_ref^(j)|`` for the constraint rows: dimensionally sensible per block (an absolute test
on the position rows would stall once ``eps |q| > tol``). At least one Newton update is
always made: the predictor is never accepted as it is, because a tiny output-row residual
can hide an input error amplified by ``dt^-r``.

Rounding floor. A row above its tolerance still counts as converged when it is at the
rounding level of its own evaluation, ``|F_i| <= FLOOR eps (|J| |z|)_i`` (:data:`FLOOR` =
64): the unknowns are representable only to ``eps`` relative, which moves ``F_i`` by up to
``eps (|J| |z|)_i`` (for a row linear in ``z``, ``eps`` times the sum of its terms'
magnitudes), so no iterate can do better. The constraint rows need it: their scale is
``1 + |y_ref^(j)|`` while their terms can be far larger. On the three-mass chain (load
velocity, relative degree 3) the third derivative has coefficients ``k1 k2 / (J2 J3) ~
7.5e4`` on angles that grow without bound (a free chain); at ``|q| ~ 16`` rad (``t ~ 3.6``
s of ``three_mass_rd3_1kHz``) the row's floor is ``2.3e-10 S``, above the default ``tol =
1e-10``, and Newton stalled there for 10 iterations. The floor only relaxes a row whose
terms exceed its scale by ``tol / (FLOOR eps) ~ 7e3`` (at ``tol = 1e-10``), and a real
non-convergence (the residual above rounding) is still a :class:`NewtonFailure`. It is
checked with the Jacobian the next update needs anyway (no cost while converging
normally). The reported norm is ``||F||_S`` throughout. A tolerance below ``FLOOR eps =
1.4e-14`` asks for more than rounding allows; the floor is then off, and such a tolerance
fails where it always did (a way to force failures, used by tests).

Linear-system scaling: the rows of ``J dz = -F`` are multiplied by a fixed power-of-two row
scaling ``D_r`` obtained by Ruiz equilibration of the Jacobian at the initial point
(:func:`ruiz`, together with a column scaling ``D_c``). LU with partial pivoting is
invariant to column scaling (with powers of two: bit for bit), so ``D_r`` fixes the pivot
order and the accuracy of the correction is governed by ``cond(D_r J D_c)``
(:meth:`~servofunnel.core.feedforward.servo.ServoConstraintFeedforward.condition_numbers`).
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np

from servofunnel.core.kernels import Kernel, KernelLibrary

__all__ = [
    "COEF",
    "FLOOR",
    "STATUS",
    "Ctx",
    "NewtonFailure",
    "at_floor",
    "bind_driver",
    "c_source",
    "py_newton",
    "ruiz",
]

D_PTR = ctypes.POINTER(ctypes.c_double)

#: Rounding-floor factor of the convergence test (``SF_FLOOR`` in ``newton.c``).
FLOOR = 64.0

#: Status codes of ``newton.c`` and :func:`py_newton`.
STATUS = {
    0: "converged",
    1: "maximum number of iterations reached",
    2: "non-finite residual or Jacobian",
    3: "singular Jacobian",
}

#: Backward-difference coefficients ``(a0, a1, a2)`` of each method.
COEF = {
    "euler": np.array([1.0, -1.0, 0.0]),
    "bdf2": np.array([1.5, -2.0, 0.5]),
}


class NewtonFailure(RuntimeError):
    """A Newton solve did not reach the tolerance (or produced non-finite values).

    Parameters
    ----------
    t : float
        The target time ``t_{k+1}`` of the failed step, in seconds.
    dt : float
        The step (control period) in seconds; the step started at ``t - dt``.
    iterations : int
        Newton updates performed before giving up (``<= max_iter``).
    residual : float
        Final scaled residual norm ``||F||_S``.
    tol : float
        The solver's tolerance on ``||F||_S`` (reported in the message only).
    max_iter : int
        The solver's maximum number of Newton updates per step (message only).
    reason : str
        Why the solve failed; one of the strings listed under ``reason`` below.

    Attributes
    ----------
    t : float
        The target time ``t_{k+1}`` of the failed step.
    iterations : int
        Newton updates performed.
    residual : float
        Final scaled residual norm ``||F||_S``.
    reason : str
        ``"maximum number of iterations reached"``, ``"non-finite residual or
        Jacobian"`` or ``"singular Jacobian"``.
    """

    def __init__(
        self,
        t: float,
        dt: float,
        iterations: int,
        residual: float,
        tol: float,
        max_iter: int,
        reason: str,
    ):
        self.t = float(t)
        self.iterations = int(iterations)
        self.residual = float(residual)
        self.reason = reason
        super().__init__(
            f"servo-constraint Newton step {t - dt:.9g} s -> t = {t:.9g} s failed ({reason}): "
            f"scaled residual {residual:.3e} (tol = {tol:.1e}) after {iterations} iterations "
            f"(max_iter = {max_iter})"
        )


class Ctx(ctypes.Structure):
    """The ``sf_ctx`` structure of ``newton.c`` (field order and types must match)."""

    _fields_ = (
        ("t0", ctypes.c_double),
        ("dt", ctypes.c_double),
        ("tol", ctypes.c_double),
        ("rnorm", ctypes.c_double),
        ("n", ctypes.c_longlong),
        ("method", ctypes.c_int),
        ("max_iter", ctypes.c_int),
        ("commit_failed", ctypes.c_int),
        ("iters", ctypes.c_int),
        ("status", ctypes.c_int),
        ("pad", ctypes.c_int),
        ("st", D_PTR),
        ("p", D_PTR),
        ("rs", D_PTR),
        ("yr", D_PTR),
        ("z", D_PTR),
    )


def c_source() -> str:
    """The C text of the Newton driver (``newton.c``)."""
    return Path(__file__).with_name("newton.c").read_text()


def bind_driver(library: KernelLibrary) -> tuple:
    """The C driver's online step ``sf_ffw_step(ctx)`` and offline loop ``sf_ffw_solve``.

    Parameters
    ----------
    library : KernelLibrary
        A compiled library holding ``newton.c``.

    Returns
    -------
    step, solve : ctypes functions
        ``step(byref(ctx)) -> status``; ``solve(byref(ctx), nsteps, yr_tab, stride, Z,
        iters, rnorm, status) -> steps written`` (see ``newton.c``).
    """
    step = library.symbol("sf_ffw_step")
    step.restype = ctypes.c_int
    step.argtypes = [ctypes.c_void_p]
    solve = library.symbol("sf_ffw_solve")
    solve.restype = ctypes.c_int
    ip = ctypes.POINTER(ctypes.c_int)
    solve.argtypes = [ctypes.c_void_p, ctypes.c_int, D_PTR, ctypes.c_int, D_PTR, ip, D_PTR, ip]
    return step, solve


def ruiz(J: np.ndarray, sweeps: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Power-of-two row and column scalings equilibrating ``|J|`` (Ruiz iteration).

    Parameters
    ----------
    J : numpy.ndarray, shape (k, k)
        The matrix.
    sweeps : int
        Number of Ruiz sweeps.

    Returns
    -------
    row, col : numpy.ndarray
        Scalings such that ``row[:, None] * J * col[None, :]`` has rows and columns of
        maximum magnitude close to 1 (rounded to powers of two).
    """
    r = np.ones(J.shape[0])
    c = np.ones(J.shape[1])
    A = np.abs(J)
    for _ in range(sweeps):
        S = A * r[:, None] * c[None, :]
        rmax = S.max(axis=1)
        cmax = S.max(axis=0)
        rmax[rmax == 0] = 1.0
        cmax[cmax == 0] = 1.0
        r /= np.sqrt(rmax)
        c /= np.sqrt(cmax)
    return 2.0 ** np.round(np.log2(r)), 2.0 ** np.round(np.log2(c))


def at_floor(F: np.ndarray, S: np.ndarray, J: np.ndarray, z: np.ndarray, tol: float) -> bool:
    """Whether every row is within ``tol S_i`` or at its rounding floor (module docstring).

    Parameters
    ----------
    F, S : numpy.ndarray, shape (k,)
        Residual and row scale.
    J : numpy.ndarray, shape (k, l)
        The Jacobian ``dF/dz`` (unscaled).
    z : numpy.ndarray, shape (l,)
        The iterate.
    tol : float
        Tolerance on ``|F_i| / S_i``.

    Returns
    -------
    bool
        ``True`` if ``|F_i| <= tol S_i`` or ``|F_i| <= FLOOR eps (|J| |z|)_i`` for every
        ``i`` (as ``sf_at_floor`` in ``newton.c``); ``False`` if ``tol < FLOOR eps``.
    """
    if not tol >= FLOOR * np.finfo(float).eps:
        return False
    f = np.abs(F)
    floor = FLOOR * np.finfo(float).eps * (np.abs(J) @ np.abs(z))
    return bool(np.all((f <= tol * S) | (f <= floor)))


def py_newton(
    res: Kernel,
    jac: Kernel,
    args: tuple,
    z: np.ndarray,
    row_scale: np.ndarray,
    tol: float,
    max_iter: int,
) -> tuple[int, int, float]:
    """Newton iteration in numpy, mirroring ``sf_ffw_newton`` in ``newton.c``.

    Parameters
    ----------
    res, jac : Kernel
        The residual kernel (outputs ``F``, ``S``) and the Jacobian kernel (output ``J``,
        column-major), with the same inputs ``(z, *args)``.
    args : tuple
        The inputs after ``z`` (history, coefficients, time, reference, step, parameters).
    z : numpy.ndarray
        The predictor on entry, the last iterate on exit (updated in place).
    row_scale : numpy.ndarray
        The fixed row scaling of the linear systems.
    tol : float
        Tolerance on the scaled residual norm.
    max_iter : int
        Maximum number of Newton updates.

    Returns
    -------
    status : int
        A key of :data:`STATUS`.
    iterations : int
        Newton updates made.
    norm : float
        Final scaled residual norm.
    """
    for buf, val in zip(res.inputs, (z, *args), strict=True):
        buf.reshape(-1)[...] = val
    it = 0
    while True:
        res.inputs[0].reshape(-1)[...] = z
        res.run()
        F = res.outputs[0].reshape(-1)
        S = res.outputs[1].reshape(-1)
        with np.errstate(invalid="ignore"):
            norm = float(np.max(np.abs(F) / S))
        if not math.isfinite(norm):
            return 2, it, norm
        if norm <= tol and it >= 1:
            return 0, it, norm
        for dst, src in zip(jac.inputs, res.inputs, strict=True):
            dst[...] = src
        jac.run()
        J = jac.outputs[0].T
        if not np.all(np.isfinite(J)):
            return 2, it, norm
        if it >= 1 and at_floor(F, S, J, z, tol):
            return 0, it, norm
        if it >= max_iter:
            return 1, it, norm
        A = row_scale[:, None] * J
        try:
            dz = np.linalg.solve(A, -row_scale * F)
        except np.linalg.LinAlgError:
            return 3, it, norm
        z += dz
        it += 1
