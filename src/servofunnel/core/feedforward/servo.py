"""Feedforward from servo-constraints: the inverse-model DAE, one Newton solve per step.

The equations of motion are appended by the servo-constraints ``h(q, v) = y_ref(t)``
(SPEC section 3). The resulting DAE in ``(q, v, u)`` is discretised on the grid
``t_k = t0 + k dt`` and solved step by step for ``z = (q_{k+1}, v_{k+1}, u_{k+1})``:

.. code-block:: text

    implicit Euler (a0, a1, a2) = (1, -1, 0); BDF2 (a0, a1, a2) = (3/2, -2, 1/2)

    R1 = a0 q_{k+1} + a1 q_k + a2 q_{k-1} - dt v_{k+1}                      (n rows)
    R2 = M(q_{k+1}) (a0 v_{k+1} + a1 v_k + a2 v_{k-1})
         - dt (f(q_{k+1}, v_{k+1}) + B(q_{k+1}) u_{k+1})                     (n rows)
    R3 = h(q_{k+1}, v_{k+1}) - y_ref(t_{k+1})                                (m rows)

The dynamics are written multiplied by ``M`` (no inverse). BDF2 takes its first step by
implicit Euler (there is no ``x_{-1}``), so its global error is ``O(dt^2)`` after an
initial layer.

Implementation
--------------
``R`` and its exact Jacobian (CasADi algorithmic differentiation) are generated as C
(:func:`servofunnel.core.kernels.compile_functions`) together with the hand-written Newton
driver ``newton.c`` (dense LU with partial pivoting, early exit, at most ``max_iter``
Newton updates) and a C loop over many steps for the offline solve. One online step is a
single ctypes call into the same C function the offline loop uses, so the two agree bit
for bit. Without a C compiler (``SERVOFUNNEL_BACKEND=casadi``) or with
``backend="python"`` the same Newton loop runs in numpy on the same residual/Jacobian
functions (agreement with the C path to rounding, ~1e-13).

Newton iteration
----------------
Predictor ``(q_k + dt v_k, v_k, u_k)``. Convergence test on the *relatively scaled*
residual ``||F||_S = max_i |F_i| / S_i <= tol`` with ``S_i = 1 + (sum of the magnitudes
of the terms of row i)``: ``S = 1 + |a0 q_{k+1}| + |a1 q_k| + |a2 q_{k-1}| + dt |v_{k+1}|``
for R1, ``1 + |M| (|a0 v_{k+1}| + |a1 v_k| + |a2 v_{k-1}|) + dt (|f| + |B| |u_{k+1}|)`` for
R2 and ``1 + |y_ref(t_{k+1})|`` for R3. This makes the test dimensionally sensible per
block and attainable in floating point: the rounding floor of ``||F||_S`` is a few
``eps`` however large the angles grow, whereas an absolute test on ``R1`` (units of
position, terms of size ``|q|``) would stall once ``eps |q| > tol``.

Linear-system scaling: the rows of ``J dz = -F`` are multiplied by a fixed power-of-two
row scaling ``D_r``, obtained by Ruiz equilibration of the Jacobian at the initial point
(together with a column scaling ``D_c``). LU with partial pivoting is invariant to column
scaling (with powers of two: bit for bit), so ``D_r`` fixes the pivot order and the
accuracy of the Newton correction is governed by ``cond(D_r J D_c)``. For the systems in
the tests at ``dt = 1 ms`` (see :meth:`ServoConstraintFeedforward.condition_numbers`):
torsional oscillator with ``y = phi1'`` (r = 1) ``cond(J) = 1.0e3 -> cond(D_r J D_c) =
3.3``; ``y = phi1`` (r = 2) ``2.7e5 -> 1.6e3``; two-mass chain with unit masses and
spring, far position (r = 4) ``2.0e12 -> 2.8e9``. The remaining ``~dt^-r`` is intrinsic
(it is the sensitivity of ``u`` to the output row, see below), not an artefact of
scaling. Newton still converges: each update reduces the error by about
``cond * eps`` and the residual is evaluated accurately, so a model linear in ``z``
converges in one update (residual ~1e-16) at every relative degree tested. At least one
Newton update is always made: the predictor is never accepted as it is, because a tiny
output-row residual can hide an input error amplified by ``dt^-r``.

Accuracy (measured, tests/core/test_feedforward.py; exact inverses)
-------------------------------------------------------------------
``u[k]`` (the scheme's ``u_{k+1}``) is compared with the exact inverse input at
``t_{k+1}``. Maximum errors: r = 1 torsional, ``y = phi1'``, paper reference
(0 -> 4 pi rad/s in 10 s), 15 s, peak ``|u| = 1.0`` N m; r = 2 torsional, ``y = phi1``,
0 -> 1 rad in 2 s (degree-15 polynomial), 5 s, peak 1.0 N m; r = 4 two-mass chain
(``m1 = m2 = k = 1``), far position 0 -> 1 m in 2 s, peak 106 N.

======  ======  ========  ========  ========  ========  ======================
r       method  500 Hz    1 kHz     2 kHz     4 kHz     ratio per halving
======  ======  ========  ========  ========  ========  ======================
1       Euler   4.9e-4    2.4e-4    1.2e-4    6.1e-5    2.00
1       BDF2    7.6e-7    1.9e-7    4.8e-8    1.2e-8    4.00
2       Euler   1.2e-2    5.8e-3    2.9e-3    1.5e-3    2.01
2       BDF2    2.0e-4    4.9e-5    1.2e-5    3.1e-6    4.00
4       Euler   3.1       1.6       1.8       23        1.9, then rounding
4       BDF2    7.0e-2    1.2       18        330       rounding (x16)
======  ======  ========  ========  ========  ========  ======================

Why: after an initial layer the truncation error of the inverse input is ``O(dt)`` for
implicit Euler and ``O(dt^2)`` for BDF2 (the output is enforced exactly at the grid
points; the error sits in the state of the internal dynamics and in ``u``). The servo-
constraint turns the scheme into an ``r``-th backward difference of ``y_ref``: ``u``
depends on ``y_ref(t_{k+1}), ..., y_ref(t_{k+1-r})`` through ``nabla^r y_ref / dt^r``.
Rounding in ``y_ref`` and in the positions (``delta`` each) is therefore amplified to
about ``c_r delta / dt^r`` in the ``r``-th derivative, times the inverse high-frequency
gain (``I1`` for r = 1, ``m1 m2 / k`` for the chain), where ``c_r`` is the sum of the
absolute coefficients of the ``r``-fold difference operator: ``2^r`` for implicit Euler,
``4^r`` for BDF2. ``delta`` is not ``eps |y|``: the degree-15 transition polynomial
evaluated by Horner's scheme has a measured rounding error of up to ``8.7e-15`` for
``|y| <= 1`` (about 40 eps), its fourth difference up to ``7.9e-14``. At 1 kHz: r = 1:
``2 * 1.1e-13 / 1e-3 * 0.136 ~ 3e-11`` N m (``|y| = 12.6``; irrelevant); r = 2:
``4 * 8.7e-15 / 1e-6 * 0.136 ~ 5e-9`` N m (irrelevant); r = 4: Euler ``16 * 8.7e-15 /
1e-12 ~ 0.14`` N (below its 1.6 N truncation error), BDF2 ``256 * 8.7e-15 / 1e-12 ~ 2.2``
N worst case (measured 1.2 N: rounding-dominated). The rounding term grows like
``dt^-4`` (x16 per halving), so for r = 4 refining dt beyond ~1 ms (Euler) or ~2 ms
(BDF2) makes ``u`` worse, not better: at high relative degree the step is bounded below
by rounding, not only above by truncation.
"""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from servofunnel.core.kernels import KernelLibrary, compile_functions
from servofunnel.core.model import MultibodyModel

__all__ = [
    "FeedforwardTrajectory",
    "InconsistentInitialValues",
    "NewtonFailure",
    "ServoConstraintFeedforward",
]

_D = ctypes.POINTER(ctypes.c_double)
_STATUS = {
    0: "converged",
    1: "maximum number of iterations reached",
    2: "non-finite residual or Jacobian",
    3: "singular Jacobian",
}
_COEF = {
    "euler": np.array([1.0, -1.0, 0.0]),
    "bdf2": np.array([1.5, -2.0, 0.5]),
}


class InconsistentInitialValues(ValueError):
    """The initial state does not satisfy the servo-constraint and its derivatives."""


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


class _Ctx(ctypes.Structure):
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
        ("st", _D),
        ("p", _D),
        ("rs", _D),
        ("yr", _D),
        ("z", _D),
    )


@dataclass(frozen=True)
class FeedforwardTrajectory:
    """Offline solution of the servo-constraint DAE on the grid ``t_k = t0 + k dt``.

    Attributes
    ----------
    t : numpy.ndarray, shape (N+1,)
        Grid ``t_0 .. t_N``.
    u : numpy.ndarray, shape (N+1, m)
        ``u[k]`` is the input held over ``[t_k, t_{k+1})``: the scheme's ``u_{k+1}``,
        which brings the nominal model onto ``y_ref(t_{k+1})``. It is what
        :meth:`ServoConstraintFeedforward.step` returns at ``t_k``.
    q, v : numpy.ndarray, shape (N+1, n)
        Discrete states of the nominal model at the grid points.
    iterations : numpy.ndarray of int, shape (N+1,)
        Newton updates used for ``u[k]``.
    residual : numpy.ndarray, shape (N+1,)
        Final scaled residual norm for ``u[k]``.
    converged : numpy.ndarray of bool, shape (N+1,)
        Whether the solve for ``u[k]`` reached the tolerance (always true unless
        ``on_failure="flag"``).
    method : str
        ``"euler"`` or ``"bdf2"``.
    dt : float
        Step.
    """

    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    v: np.ndarray
    iterations: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    method: str
    dt: float


def _c_source() -> str:
    return Path(__file__).with_name("newton.c").read_text()


def _ruiz(J: np.ndarray, sweeps: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Power-of-two row and column scalings equilibrating ``|J|`` (Ruiz iteration)."""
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


class ServoConstraintFeedforward:
    """Feedforward input from the servo-constraint inverse model.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model; ``model.n_out`` must equal ``model.m``.
    reference : servofunnel.core.reference.Reference
        ``y_ref`` with ``m`` components. With a symbolic form it is compiled into the
        residual; otherwise ``y_ref(t_{k+1})`` is evaluated in numpy each step.
    dt : float
        Step (the control period), ``> 0``.
    method : {"euler", "bdf2"}
        Implicit Euler (the paper's scheme) or BDF2 (first step implicit Euler).
    p : array_like, optional
        Model parameter vector (default ``model.p_default``).
    max_iter : int
        Maximum Newton updates per step, ``>= 1`` (the paper uses 10).
    tol : float
        Tolerance on the relatively scaled residual ``||F||_S`` (module docstring), > 0.
    on_failure : {"raise", "flag"}
        A step that misses the tolerance raises :class:`NewtonFailure`, or (``"flag"``)
        keeps the last iterate, continues, and records the failure
        (:attr:`last_converged`, :attr:`FeedforwardTrajectory.converged`).
    x0 : tuple (q0, v0) of array_like, optional
        Initial state at ``t0``, checked for consistency with ``y_ref`` and its first
        ``r_i - 1`` derivatives. ``None``: the rest state consistent with ``y_ref(t0)``
        (least-norm solution, from ``model.q0``, ``model.v0``, of ``y^{(j)} =
        y_ref^{(j)}(t0)`` for ``j < r_i`` together with vanishing accelerations
        ``f(q, v) + B(q) u = 0``).
    t0 : float
        Start time.
    backend : {None, "c", "python"}
        ``None``: the C Newton driver when a compiled library is available, else the
        numpy loop; ``"c"`` requires the C driver; ``"python"`` forces the numpy loop.

    Raises
    ------
    ValueError
        On an invalid argument (the message names it and the accepted range).
    InconsistentInitialValues
        If ``x0`` violates the servo-constraint or its derivative conditions, or no rest
        state exists for ``x0=None``.
    """

    def __init__(
        self,
        model: MultibodyModel,
        reference,
        dt: float,
        *,
        method: str = "euler",
        p=None,
        max_iter: int = 10,
        tol: float = 1e-10,
        on_failure: str = "raise",
        x0=None,
        t0: float = 0.0,
        backend: str | None = None,
    ):
        if model.n_out != model.m:
            raise ValueError(
                f"model {model.name}: servo-constraints need as many outputs as inputs, "
                f"got n_out = {model.n_out}, m = {model.m}"
            )
        if getattr(reference, "m", None) != model.m:
            raise ValueError(
                f"reference must have m = {model.m} components (model {model.name}), "
                f"got {getattr(reference, 'm', None)}"
            )
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0, got {dt}")
        if method not in _COEF:
            raise ValueError(f"method must be 'euler' or 'bdf2', got {method!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        tol = float(tol)
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite number > 0, got {tol}")
        if on_failure not in ("raise", "flag"):
            raise ValueError(f"on_failure must be 'raise' or 'flag', got {on_failure!r}")
        if backend not in (None, "c", "python"):
            raise ValueError(f"backend must be None, 'c' or 'python', got {backend!r}")
        t0 = float(t0)
        if not math.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {t0}")

        self.model = model
        self.reference = reference
        self.dt = dt
        self.method = method
        self.max_iter = int(max_iter)
        self.tol = tol
        self.on_failure = on_failure
        self.t0 = t0
        self.p = model._p(p).copy()
        n, m = model.n, model.m
        self.n, self.m, self.nz = n, m, 2 * n + m

        self._build_symbolics()
        self._library = self._compile()
        self._res_k = self._library.kernel("sf_ffw_res")
        self._jac_k = self._library.kernel("sf_ffw_jac")
        use_c = self._library.lib is not None and backend != "python"
        if backend == "c" and not use_c:
            raise ValueError(
                "backend='c' requested but no compiled library is available "
                f"(SERVOFUNNEL_BACKEND={os.environ.get('SERVOFUNNEL_BACKEND', '')!r})"
            )
        self.backend = "c" if use_c else "python"

        # initial values
        self._x0 = x0
        self.q0, self.v0, self.u0 = self._initial_values(x0)

        # buffers (shared by both paths)
        self._pbuf = np.zeros(max(1, self.p.size))
        self._pbuf[: self.p.size] = self.p
        self._st = np.zeros(4 * n + m)
        self._z = np.zeros(self.nz)
        self._yr = np.zeros(m)
        self._u = self._z[2 * n :]
        self.row_scale, self.col_scale = self._scaling()
        self._ctx = None
        if use_c:
            self._ctx = self._new_ctx(self._st, self._z, self._yr)
            self._ctx_ref = ctypes.byref(self._ctx)
            fn = self._library.symbol("sf_ffw_step")
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_void_p]
            self._c_step = fn
            sol = self._library.symbol("sf_ffw_solve")
            sol.restype = ctypes.c_int
            sol.argtypes = [
                ctypes.c_void_p,
                ctypes.c_int,
                _D,
                ctypes.c_int,
                _D,
                ctypes.POINTER(ctypes.c_int),
                _D,
                ctypes.POINTER(ctypes.c_int),
            ]
            self._c_solve = sol
        self._py_n = 0
        self._py_iters = 0
        self._py_rnorm = 0.0
        self._py_status = 0
        self.any_failed = False
        self._traj_cache: FeedforwardTrajectory | None = None
        self.reset()

    # ------------------------------------------------------------------ symbolics
    def _build_symbolics(self) -> None:
        model, n, m = self.model, self.n, self.m
        s = model.sym
        z = ca.SX.sym("z", self.nz)
        hist = ca.SX.sym("hist", 4 * n)
        coef = ca.SX.sym("coef", 3)
        t = ca.SX.sym("t")
        yr = ca.SX.sym("yr", m)
        dt = ca.SX.sym("dt")
        p = ca.SX.sym("p", s.p.numel())
        q1, v1, u1 = z[:n], z[n : 2 * n], z[2 * n :]
        qn, vn, qm, vm = hist[:n], hist[n : 2 * n], hist[2 * n : 3 * n], hist[3 * n :]
        fns = model.functions
        Mq = fns["M"](q1, p)
        fq = fns["f"](q1, v1, p)
        Bq = fns["B"](q1, p)
        hq = fns["h"](q1, v1, p)
        sym_ref = self.reference.symbolic(t, 0)
        self.reference_compiled = sym_ref is not None
        yref = ca.reshape(sym_ref, m, 1) if sym_ref is not None else yr
        a0, a1, a2 = coef[0], coef[1], coef[2]
        dq = a0 * q1 + a1 * qn + a2 * qm
        dv = a0 * v1 + a1 * vn + a2 * vm
        F = ca.vertcat(dq - dt * v1, ca.mtimes(Mq, dv) - dt * (fq + ca.mtimes(Bq, u1)), hq - yref)
        S = ca.vertcat(
            1 + ca.fabs(a0 * q1) + ca.fabs(a1 * qn) + ca.fabs(a2 * qm) + dt * ca.fabs(v1),
            1
            + ca.mtimes(ca.fabs(Mq), ca.fabs(a0 * v1) + ca.fabs(a1 * vn) + ca.fabs(a2 * vm))
            + dt * (ca.fabs(fq) + ca.mtimes(ca.fabs(Bq), ca.fabs(u1))),
            1 + ca.fabs(yref),
        )
        J = ca.densify(ca.jacobian(F, z))
        args = [z, hist, coef, t, yr, dt, p]
        names = ["z", "hist", "coef", "t", "yr", "dt", "p"]
        self._res_fn = ca.Function(
            "sf_ffw_res", args, [ca.densify(F), ca.densify(S)], names, ["F", "S"]
        )
        self._jac_fn = ca.Function("sf_ffw_jac", args, [J], names, ["J"])

        # Lie derivatives of the outputs (relative degree, consistency conditions)
        x_q, x_v, x_u = s.q, s.v, s.u
        acc = model.acceleration
        q_ref, v_ref = (model.q0, model.v0)
        conds, labels, rdeg, top = [], [], [], []
        for i in range(m):
            phi = model.h[i]
            for k in range(1, 2 * n + 2):
                conds.append(phi)
                labels.append((i, k - 1))
                dphi = ca.mtimes(ca.jacobian(phi, x_q), x_v) + ca.mtimes(ca.jacobian(phi, x_v), acc)
                g = ca.Function("g", [x_q, x_v, x_u, s.p], [ca.jacobian(dphi, x_u)])
                gval = np.asarray(g(q_ref, v_ref, np.zeros(m), self.p), dtype=float)
                if np.max(np.abs(gval), initial=0.0) > 1e-9:
                    rdeg.append(k)
                    top.append(dphi)
                    break
                phi = ca.substitute(dphi, x_u, ca.DM.zeros(m, 1))
            else:
                raise ValueError(
                    f"output {model.output_names[i]!r} of model {model.name} has no relative "
                    f"degree at (model.q0, model.v0): none of its first {2 * n + 1} time "
                    "derivatives depends on the input"
                )
        self.relative_degree = tuple(rdeg)
        self._cond_labels = labels
        self._cond_fn = ca.Function("conds", [x_q, x_v, s.p], [ca.vertcat(*conds)])
        topv = ca.vertcat(*top)
        self._top_fn = ca.Function("top", [x_q, x_v, x_u, s.p], [topv, ca.jacobian(topv, x_u)])
        rest = ca.vertcat(ca.vertcat(*conds), model.f + ca.mtimes(model.B, x_u))
        zz = ca.vertcat(x_q, x_v, x_u)
        self._rest_fn = ca.Function("rest", [zz, s.p], [rest, ca.jacobian(rest, zz)])

    def _compile(self) -> KernelLibrary:
        fns = [self._res_fn, self._jac_fn]
        sz = {
            "SF_SZ_ARG": max(f.sz_arg() for f in fns),
            "SF_SZ_RES": max(f.sz_res() for f in fns),
            "SF_SZ_IW": max(1, *(f.sz_iw() for f in fns)),
            "SF_SZ_W": max(1, *(f.sz_w() for f in fns)),
        }
        head = "\n".join(
            [
                "/* servofunnel feedforward driver configuration */",
                f"#define SF_NQ {self.n}",
                f"#define SF_NU {self.m}",
                f"#define SF_NZ {self.nz}",
                *(f"#define {k} {v}" for k, v in sz.items()),
            ]
        )
        return compile_functions(fns, extra_c=head + "\n" + _c_source())

    # ------------------------------------------------------------ initial values
    def _expected_conditions(self) -> np.ndarray:
        vals = []
        for i, j in self._cond_labels:
            if j > self.reference.max_order:
                raise ValueError(
                    f"reference provides derivatives up to order {self.reference.max_order}, "
                    f"but output {self.model.output_names[i]!r} has relative degree "
                    f"{self.relative_degree[i]} and needs order {j} for consistent initial values"
                )
            vals.append(float(np.asarray(self.reference(self.t0, order=j)).reshape(-1)[i]))
        return np.array(vals)

    def _input_estimate(self, q0: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """u0 from the r-th output derivative, y^{(r)} = a + b u = y_ref^{(r)}(t0)."""
        r = self.relative_degree
        if max(r) > self.reference.max_order:
            return np.zeros(self.m)
        a, b = self._top_fn(q0, v0, np.zeros(self.m), self.p)
        a = np.asarray(a, dtype=float).reshape(-1)
        b = np.asarray(b, dtype=float).reshape(self.m, self.m)
        want = np.array(
            [
                float(np.asarray(self.reference(self.t0, order=r[i])).reshape(-1)[i])
                for i in range(self.m)
            ]
        )
        return np.linalg.lstsq(b, want - a, rcond=None)[0]

    def _initial_values(self, x0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, m = self.n, self.m
        expected = self._expected_conditions()
        if x0 is None:
            target = np.concatenate([expected, np.zeros(n)])
            zz = np.concatenate([self.model.q0, np.zeros(n), np.zeros(m)])
            # first at rest (v = 0 fixed), else a least-norm state with zero accelerations
            for free in (
                np.r_[np.ones(n), np.zeros(n), np.ones(m)].astype(bool),
                np.ones(2 * n + m, dtype=bool),
            ):
                zz, G = self._gauss_newton(zz, target, free)
                if np.all(np.abs(G) <= 1e-12 * (1.0 + np.abs(target))):
                    return zz[:n].copy(), zz[n : 2 * n].copy(), zz[2 * n :].copy()
                zz = np.concatenate([self.model.q0, self.model.v0, np.zeros(m)])
            raise InconsistentInitialValues(
                f"no rest state of model {self.model.name} is consistent with y_ref and its "
                f"derivatives at t0 = {self.t0:g} (Gauss-Newton residual "
                f"{np.max(np.abs(G)):.3e}); pass consistent x0=(q0, v0)"
            )
        try:
            q0, v0 = x0
        except (TypeError, ValueError):
            raise ValueError("x0 must be a pair (q0, v0) or None") from None
        q0 = np.asarray(q0, dtype=float).reshape(-1)
        v0 = np.asarray(v0, dtype=float).reshape(-1)
        if q0.shape != (n,) or v0.shape != (n,):
            raise ValueError(
                f"x0 = (q0, v0) must have {n} entries each, got {q0.size} and {v0.size}"
            )
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(v0))):
            raise ValueError("x0 must be finite")
        got = np.asarray(self._cond_fn(q0, v0, self.p), dtype=float).reshape(-1)
        for (i, j), g, e in zip(self._cond_labels, got, expected, strict=True):
            if abs(g - e) > 1e-8 * (1.0 + abs(e)):
                name = self.model.output_names[i]
                what = (
                    f"servo-constraint h(q0, v0) = y_ref(t0) for output {name!r}"
                    if j == 0
                    else f"derivative condition d^{j}/dt^{j} {name} = y_ref^({j})(t0) "
                    f"(relative degree {self.relative_degree[i]})"
                )
                raise InconsistentInitialValues(
                    f"x0 is inconsistent at t0 = {self.t0:g}: {what} violated: value {g:.9g}, "
                    f"expected {e:.9g}"
                )
        return q0.copy(), v0.copy(), self._input_estimate(q0, v0)

    def _gauss_newton(
        self, zz: np.ndarray, target: np.ndarray, free: np.ndarray, iters: int = 50
    ) -> tuple[np.ndarray, np.ndarray]:
        """Least-norm Gauss-Newton on ``rest(z) = target`` over the entries ``free``."""
        zz = zz.copy()
        scale = 1.0 + np.abs(target)
        G = np.full(target.shape, np.inf)
        for _ in range(iters):
            G, JG = self._rest_fn(zz, self.p)
            G = np.asarray(G, dtype=float).reshape(-1) - target
            if not np.all(np.isfinite(G)) or np.all(np.abs(G) <= 1e-12 * scale):
                break
            JG = np.asarray(JG, dtype=float)[:, free]
            zz[free] -= np.linalg.lstsq(JG, G, rcond=None)[0]
        return zz, G

    def _scaling(self) -> tuple[np.ndarray, np.ndarray]:
        J = self._jacobian_at(self.q0, self.v0, self.u0)
        return _ruiz(J)

    def _jacobian_at(self, q, v, u) -> np.ndarray:
        z = np.concatenate([q, v, u])
        hist = np.concatenate([q, v, q, v])
        yr = np.asarray(self.reference(self.t0 + self.dt), dtype=float).reshape(-1)
        (J,) = self._jac_k(z, hist, _COEF["euler"], self.t0 + self.dt, yr, self.dt, self.p)
        return J.T.copy()

    def condition_numbers(self) -> tuple[float, float]:
        """Return ``(cond(J), cond(D_r J D_c))`` at the initial point (2-norm)."""
        J = self._jacobian_at(self.q0, self.v0, self.u0)
        Js = self.row_scale[:, None] * J * self.col_scale[None, :]
        return float(np.linalg.cond(J)), float(np.linalg.cond(Js))

    # ------------------------------------------------------------------- C glue
    def _new_ctx(self, st: np.ndarray, z: np.ndarray, yr: np.ndarray) -> _Ctx:
        ctx = _Ctx()
        ctx.t0 = self.t0
        ctx.dt = self.dt
        ctx.tol = self.tol
        ctx.method = 1 if self.method == "bdf2" else 0
        ctx.max_iter = self.max_iter
        ctx.commit_failed = 1 if self.on_failure == "flag" else 0
        ctx.st = st.ctypes.data_as(_D)
        ctx.p = self._pbuf.ctypes.data_as(_D)
        ctx.rs = self.row_scale.ctypes.data_as(_D)
        ctx.yr = yr.ctypes.data_as(_D)
        ctx.z = z.ctypes.data_as(_D)
        return ctx

    def _init_state(self, st: np.ndarray) -> None:
        n = self.n
        st[:n] = self.q0
        st[n : 2 * n] = self.v0
        st[2 * n : 3 * n] = self.q0
        st[3 * n : 4 * n] = self.v0
        st[4 * n :] = self.u0

    # -------------------------------------------------------------- numpy path
    def _py_newton(
        self, z: np.ndarray, hist: np.ndarray, coef: np.ndarray, t: float, yr: np.ndarray
    ) -> tuple[int, int, float]:
        rk, jk = self._res_k, self._jac_k
        for buf, val in zip(rk.inputs, (z, hist, coef, t, yr, self.dt, self.p), strict=True):
            buf.reshape(-1)[...] = val
        it = 0
        while True:
            rk.inputs[0].reshape(-1)[...] = z
            rk.run()
            F = rk.outputs[0].reshape(-1)
            S = rk.outputs[1].reshape(-1)
            with np.errstate(invalid="ignore"):
                norm = float(np.max(np.abs(F) / S))
            if not math.isfinite(norm):
                return 2, it, norm
            if norm <= self.tol and it >= 1:
                return 0, it, norm
            if it >= self.max_iter:
                return 1, it, norm
            for dst, src in zip(jk.inputs, rk.inputs, strict=True):
                dst[...] = src
            jk.run()
            J = jk.outputs[0].T
            if not np.all(np.isfinite(J)):
                return 2, it, norm
            A = self.row_scale[:, None] * J
            try:
                dz = np.linalg.solve(A, -self.row_scale * F)
            except np.linalg.LinAlgError:
                return 3, it, norm
            z += dz
            it += 1

    def _py_step(
        self, st: np.ndarray, z: np.ndarray, k: int, yr: np.ndarray
    ) -> tuple[int, int, float]:
        """One step from state ``st`` (k steps done); mirrors ``sf_step_core`` in newton.c."""
        n = self.n
        coef = _COEF["bdf2"] if (self.method == "bdf2" and k >= 1) else _COEF["euler"]
        t1 = self.t0 + float(k + 1) * self.dt
        z[:n] = st[:n] + self.dt * st[n : 2 * n]
        z[n : 2 * n] = st[n : 2 * n]
        z[2 * n :] = st[4 * n :]
        status, it, norm = self._py_newton(z, st[: 4 * n].copy(), coef, t1, yr)
        if status == 0 or self.on_failure == "flag":
            st[2 * n : 4 * n] = st[: 2 * n]
            st[: 2 * n] = z[: 2 * n]
            st[4 * n :] = z[2 * n :]
        return status, it, norm

    # ----------------------------------------------------------------- online
    def reset(self, t0: float | None = None) -> None:
        """Restart the online solve at the initial state.

        Parameters
        ----------
        t0 : float, optional
            New start time. If it differs from the current ``t0``, the initial values are
            recomputed (and rechecked) for the new start time.
        """
        if t0 is not None and float(t0) != self.t0:
            self.t0 = float(t0)
            self.q0, self.v0, self.u0 = self._initial_values(self._x0)
            if self._ctx is not None:
                self._ctx.t0 = self.t0
        self._init_state(self._st)
        self._z[: 2 * self.n] = self._st[: 2 * self.n]
        self._z[2 * self.n :] = self.u0
        self.any_failed = False
        self.last_converged = True
        if self._ctx is not None:
            self._ctx.n = 0
            self._ctx.iters = 0
            self._ctx.rnorm = 0.0
            self._ctx.status = 0
        self._py_n = 0
        self._py_iters = 0
        self._py_rnorm = 0.0
        self._py_status = 0

    @property
    def steps_done(self) -> int:
        """Number of online steps taken since :meth:`reset`."""
        return int(self._ctx.n) if self._ctx is not None else self._py_n

    @property
    def t(self) -> float:
        """Current time ``t_n`` of the online solve (the state is at ``t_n``)."""
        return self.t0 + float(self.steps_done) * self.dt

    @property
    def q(self) -> np.ndarray:
        """Coordinates ``q_n`` of the nominal model at :attr:`t` (a copy)."""
        return self._st[: self.n].copy()

    @property
    def v(self) -> np.ndarray:
        """Velocities ``v_n`` of the nominal model at :attr:`t` (a copy)."""
        return self._st[self.n : 2 * self.n].copy()

    @property
    def last_iterations(self) -> int:
        """Newton updates of the most recent step."""
        return int(self._ctx.iters) if self._ctx is not None else self._py_iters

    @property
    def last_residual(self) -> float:
        """Final scaled residual norm ``||F||_S`` of the most recent step."""
        return float(self._ctx.rnorm) if self._ctx is not None else self._py_rnorm

    def step(self, t: float | None = None) -> np.ndarray:
        """Solve one step ``t_n -> t_{n+1}`` and return ``u_{n+1}``.

        Parameters
        ----------
        t : float, optional
            The current sample time ``t_n``; if given it must equal :attr:`t` (to
            ``1e-9 dt``), which catches a caller and solver running out of step.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input held over ``[t_n, t_{n+1})`` (it brings the nominal model onto
            ``y_ref(t_{n+1})``). This is a view of an internal buffer, overwritten by the
            next step: copy it to keep it.

        Raises
        ------
        NewtonFailure
            If the step misses the tolerance and ``on_failure="raise"`` (the state is
            then not advanced).
        """
        ctx = self._ctx
        k = int(ctx.n) if ctx is not None else self._py_n
        if t is not None:
            tn = self.t0 + k * self.dt
            if abs(float(t) - tn) > 1e-9 * self.dt:
                raise ValueError(
                    f"step(t): t = {t!r} does not match the solver's time t_n = {tn!r} "
                    f"(step {k} with dt = {self.dt}); call reset() to restart"
                )
        if not self.reference_compiled:
            self._yr[:] = self.reference(self.t0 + float(k + 1) * self.dt)
        if ctx is not None:
            status = self._c_step(self._ctx_ref)
            it, norm = int(ctx.iters), float(ctx.rnorm)
        else:
            status, it, norm = self._py_step(self._st, self._z, k, self._yr)
            self._py_iters, self._py_rnorm, self._py_status = it, norm, status
            if status == 0 or self.on_failure == "flag":
                self._py_n += 1
        self.last_converged = status == 0
        if status:
            self.any_failed = True
            if self.on_failure == "raise":
                raise NewtonFailure(
                    self.t0 + (k + 1) * self.dt,
                    self.dt,
                    it,
                    norm,
                    self.tol,
                    self.max_iter,
                    _STATUS[status],
                )
        return self._u

    # ----------------------------------------------------------------- offline
    def _grid_steps(self, t_end: float) -> int:
        t_end = float(t_end)
        N = round((t_end - self.t0) / self.dt)
        if N < 0 or abs(self.t0 + N * self.dt - t_end) > 1e-9 * max(1.0, abs(t_end)):
            raise ValueError(
                f"t_end must be a grid point t0 + N dt >= t0 (t0 = {self.t0}, dt = {self.dt}), "
                f"got {t_end}"
            )
        return N

    def solve(self, t_end: float) -> FeedforwardTrajectory:
        """Solve offline on ``t_0 .. t_N = t_end`` (independent of the online state).

        Parameters
        ----------
        t_end : float
            Last grid point, ``t0 + N dt`` for an integer ``N >= 0``.

        Returns
        -------
        FeedforwardTrajectory
            ``N + 1`` steps are solved, so that ``u[N]`` (held over ``[t_N, t_{N+1})``)
            is available.

        Raises
        ------
        NewtonFailure
            At the first failed step when ``on_failure="raise"``.
        """
        N = self._grid_steps(t_end)
        steps = N + 1
        n, m = self.n, self.m
        Z = np.zeros((steps, self.nz))
        iters = np.zeros(steps, dtype=np.intc)
        rn = np.zeros(steps)
        status = np.zeros(steps, dtype=np.intc)
        tgrid = self.t0 + np.arange(N + 1) * self.dt
        if self.reference_compiled:
            yr_tab, stride = np.zeros((1, m)), 0
        else:
            t1 = self.t0 + np.arange(1, steps + 1) * self.dt
            yr_tab = np.ascontiguousarray(
                np.asarray(self.reference(t1), dtype=float).reshape(steps, m)
            )
            stride = m
        st = np.zeros(4 * n + m)
        self._init_state(st)
        if self._ctx is not None:
            z = np.zeros(self.nz)
            yr = np.zeros(m)
            ctx = self._new_ctx(st, z, yr)
            done = self._c_solve(
                ctypes.byref(ctx),
                steps,
                yr_tab.ctypes.data_as(_D),
                stride,
                Z.ctypes.data_as(_D),
                iters.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
                rn.ctypes.data_as(_D),
                status.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
            )
        else:
            z = np.zeros(self.nz)
            done = steps
            for k in range(steps):
                s, it, norm = self._py_step(st, z, k, yr_tab[k] if stride else yr_tab[0])
                Z[k] = z
                iters[k], rn[k], status[k] = it, norm, s
                if s and self.on_failure == "raise":
                    done = k + 1
                    break
        if status[:done].any() and self.on_failure == "raise":
            k = int(np.flatnonzero(status[:done])[0])
            raise NewtonFailure(
                self.t0 + (k + 1) * self.dt,
                self.dt,
                int(iters[k]),
                float(rn[k]),
                self.tol,
                self.max_iter,
                _STATUS[int(status[k])],
            )
        q = np.vstack([self.q0[None, :], Z[:N, :n]])
        v = np.vstack([self.v0[None, :], Z[:N, n : 2 * n]])
        return FeedforwardTrajectory(
            t=tgrid,
            u=Z[:, 2 * n :].copy(),
            q=q,
            v=v,
            iterations=iters.astype(int),
            residual=rn,
            converged=status == 0,
            method=self.method,
            dt=self.dt,
        )

    def table(self, t_grid) -> np.ndarray:
        """Feedforward inputs for a sampling grid with this ``dt``.

        Parameters
        ----------
        t_grid : array_like, shape (N,)
            Sample instants ``t_k`` on the solver's grid (``t0 + j dt``), equally spaced
            by ``dt``.

        Returns
        -------
        numpy.ndarray, shape (N, m)
            Row ``k``: the input held over ``[t_k, t_k + dt)``.

        Raises
        ------
        ValueError
            If the grid spacing differs from ``dt`` or the grid is not on the solver's
            grid.
        """
        tg = np.asarray(t_grid, dtype=float).reshape(-1)
        if tg.size == 0:
            return np.zeros((0, self.m))
        if tg.size > 1 and not np.allclose(np.diff(tg), self.dt, rtol=1e-9, atol=1e-12):
            raise ValueError(
                f"t_grid spacing must equal the feedforward's dt = {self.dt}, got spacings in "
                f"[{np.diff(tg).min()}, {np.diff(tg).max()}]"
            )
        k0 = self._grid_steps(tg[0])
        N_end = k0 + tg.size - 1
        traj = self._traj_cache
        if traj is None or traj.t.size < N_end + 1:
            traj = self.solve(self.t0 + N_end * self.dt)
            self._traj_cache = traj
        return traj.u[k0 : k0 + tg.size].copy()
