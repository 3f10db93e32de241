"""Feedforward from servo-constraints: the online/offline API of the inverse-model solve.

One job, one class (:class:`ServoConstraintFeedforward`, about half of it documentation);
what it is built from lives next to it: residual, initial values, Newton backends,
well-posedness monitor, trajectory, argument checks.

The servo-constraint DAE (equations of motion plus ``h(q, v) = y_ref(t)``) is discretised
by implicit Euler or BDF2 (:mod:`servofunnel.core.feedforward.residual`, where the two
formulations are defined) and solved one Newton step per control period
(:mod:`servofunnel.core.feedforward.newton`), from consistent initial values
(:mod:`servofunnel.core.feedforward.initial_values`).

:class:`ServoConstraintFeedforward` is the user-facing solver: online,
:meth:`~ServoConstraintFeedforward.step` per sample (a single ctypes call into the C
Newton driver); offline, :meth:`~ServoConstraintFeedforward.solve` over a grid into a
:class:`~servofunnel.core.feedforward.trajectory.FeedforwardTrajectory` (the same C
function in a C loop, so that the two agree bit for bit), with a step-doubling estimate of
the input error.

Which formulation
-----------------
``formulation="auto"`` takes the paper's ``"direct"`` scheme when every output has
relative degree 1 (bit-identical to the paper's implicit Euler) and the index-reduced
``"projected"`` scheme otherwise. The direct scheme differences ``y_ref`` ``r`` times:
its input error is ``O(dt^p)`` truncation plus rounding amplified by about ``c_r delta /
dt^r`` (``c_r = 2^r`` for implicit Euler, ``4^r`` for BDF2; ``delta`` the rounding of
``y_ref``), so that at ``r = 4`` refining the step beyond ~1 ms makes the input worse. The
projected scheme uses the reference's exact derivatives ``y_ref^{(j)}``, ``j <= r``: no
differencing, an ``O(1)``-conditioned Newton matrix, the method's order in the internal
dynamics, and an input exact to rounding for a flat output (no internal dynamics). It
needs a reference with derivatives up to order ``r``. The table of
``benchmarks/accuracy_feedforward.py`` (reproduced in the README) gives measured errors.

Well-posedness
--------------
The relative degree is determined at the initial point and checked in a neighbourhood of
it (a lower-order input coefficient that vanishes at the point only, as for the
single-input crane's load position at zero swing angle, is refused with
:class:`~servofunnel.core.feedforward.residual.IllPosedOutput`), and along the solution:
where a lower-order coefficient becomes non-zero or the decoupling matrix becomes
near-singular (smallest singular value below ``singular_tol`` times its initial value),
the solve stops (``on_ill_posed="raise"``) or records it (``"flag"``) with the time, the
state and both relative degrees. When the decoupling matrix and the coefficients do not
depend on the state (constant-coefficient outputs), the check at the initial point covers
the whole trajectory and costs nothing per step.
"""

from __future__ import annotations

import ctypes
import math
import os

import numpy as np

from servofunnel.core.feedforward.arguments import (
    check_parameters,
    check_square,
    grid_steps,
    positive,
)
from servofunnel.core.feedforward.initial_values import (
    InconsistentInitialValues,
    InitialValueProblem,
)
from servofunnel.core.feedforward.newton import (
    COEF,
    D_PTR,
    STATUS,
    Ctx,
    NewtonFailure,
    bind_driver,
    c_source,
    py_newton,
    ruiz,
)
from servofunnel.core.feedforward.residual import (
    IllPosedOutput,
    build_residual,
    compile_residual,
    lie_structure,
)
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory, step_doubling
from servofunnel.core.feedforward.wellposed import (
    UnstableZeroDynamics,
    WellPosedness,
    check_zero_dynamics,
)
from servofunnel.core.model import MultibodyModel

__all__ = [
    "FeedforwardTrajectory",
    "IllPosedOutput",
    "InconsistentInitialValues",
    "NewtonFailure",
    "ServoConstraintFeedforward",
    "UnstableZeroDynamics",
]

_ORDER = {"euler": 1, "bdf2": 2}


class ServoConstraintFeedforward:
    """Feedforward input from the servo-constraint inverse model.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model; ``model.n_out`` must equal ``model.m``.
    reference : servofunnel.core.reference.Reference
        ``y_ref`` with ``m`` components. With a symbolic form it is compiled into the
        residual; otherwise it is evaluated in numpy each step.
    dt : float
        Step (the control period), ``> 0``.
    method : {"euler", "bdf2"}
        Implicit Euler (the paper's scheme) or BDF2 (first step implicit Euler).
    p : array_like, optional
        Model parameter vector (default ``model.p_default``), validated like the model's
        own values: finite entries, and ``M(q0)`` symmetric positive definite (a negative
        inertia is named).
    max_iter : int
        Maximum Newton updates per step, ``>= 1`` (the paper uses 10).
    tol : float
        Tolerance on the relatively scaled residual ``||F||_S``, > 0.
    on_failure : {"raise", "flag"}
        A step that misses the tolerance raises :class:`NewtonFailure`, or (``"flag"``)
        keeps the last iterate, continues, and records the failure
        (:attr:`last_converged`, :attr:`FeedforwardTrajectory.converged`).
    x0 : tuple (q0, v0) of array_like, optional
        Initial state at ``t0``, checked for consistency with ``y_ref`` and its first
        ``r_i - 1`` derivatives. ``None``: the rest state consistent with ``y_ref(t0)``.
    t0 : float
        Start time.
    backend : {None, "c", "python"}
        ``None``: the C Newton driver when a compiled library is available, else the
        numpy loop; ``"c"`` requires the C driver; ``"python"`` forces the numpy loop.
    formulation : {"auto", "direct", "projected"}
        The discretised servo-constraints (module docstring): ``"auto"`` is ``"direct"``
        when every relative degree is 1, else ``"projected"``.
    on_ill_posed : {"raise", "flag"}
        What a change of relative degree or a near-singular decoupling matrix along the
        solution does: raise :class:`IllPosedOutput`, or record it
        (:attr:`FeedforwardTrajectory.well_posed`, :attr:`last_well_posed`) and continue.
    singular_tol : float
        Near-singular: smallest singular value of the decoupling matrix below
        ``singular_tol`` times its value at the initial point, in ``(0, 1)``.
    error_tol : float, optional
        Flag a solve whose step-doubling error estimate exceeds this (input units),
        ``> 0``; ``None``: never flagged.
    unstable_zero_dynamics : {"raise", "allow"}
        An output whose zero dynamics (linearised at the initial point) are unstable is
        refused with :class:`UnstableZeroDynamics` (forward inversion diverges), unless
        ``"allow"``.

    Raises
    ------
    ValueError
        On an invalid argument (the message names it and the accepted range).
    ModelError
        On an invalid parameter vector (the message names the parameter).
    IllPosedOutput
        If the relative degree is not defined at the initial point or changes in its
        neighbourhood.
    UnstableZeroDynamics
        If the output is non-minimum phase at the initial point.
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
        formulation: str = "auto",
        on_ill_posed: str = "raise",
        singular_tol: float = 1e-6,
        error_tol: float | None = None,
        unstable_zero_dynamics: str = "raise",
    ):
        check_square(model, reference)
        dt = positive(dt, "dt")
        if method not in COEF:
            raise ValueError(f"method must be 'euler' or 'bdf2', got {method!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        tol = positive(tol, "tol")
        if on_failure not in ("raise", "flag"):
            raise ValueError(f"on_failure must be 'raise' or 'flag', got {on_failure!r}")
        if backend not in (None, "c", "python"):
            raise ValueError(f"backend must be None, 'c' or 'python', got {backend!r}")
        if formulation not in ("auto", "direct", "projected"):
            raise ValueError(
                f"formulation must be 'auto', 'direct' or 'projected', got {formulation!r}"
            )
        if unstable_zero_dynamics not in ("raise", "allow"):
            raise ValueError(
                f"unstable_zero_dynamics must be 'raise' or 'allow', got {unstable_zero_dynamics!r}"
            )
        if on_ill_posed not in ("raise", "flag"):
            raise ValueError(f"on_ill_posed must be 'raise' or 'flag', got {on_ill_posed!r}")
        singular_tol = positive(singular_tol, "singular_tol")
        if singular_tol >= 1:
            raise ValueError(f"singular_tol must be in (0, 1), got {singular_tol}")
        if error_tol is not None:
            error_tol = positive(error_tol, "error_tol")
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
        self.on_ill_posed = on_ill_posed
        self.singular_tol = singular_tol
        self.error_tol = error_tol
        self.t0 = t0
        self.p = check_parameters(model, p)
        n, m = model.n, model.m
        self.n, self.m = n, m

        # relative degree at the evaluation point, then at the consistent initial point
        qe, ve = model.q0, model.v0
        if x0 is not None:
            try:
                qe, ve = (np.asarray(a, dtype=float).reshape(-1) for a in x0)
            except (TypeError, ValueError):
                raise ValueError("x0 must be a pair (q0, v0) or None") from None
            if qe.shape != (n,) or ve.shape != (n,):
                raise ValueError(
                    f"x0 = (q0, v0) must have {n} entries each, got {qe.size} and {ve.size}"
                )
        self.lie = lie_structure(model, qe, ve, self.p)
        self.relative_degree = self.lie.relative_degree
        self._x0 = x0
        self._ivp = InitialValueProblem(model, reference, self.lie, self.p)
        self.q0, self.v0, self.u0 = self._ivp.solve(x0, t0)
        if not (np.array_equal(self.q0, qe) and np.array_equal(self.v0, ve)):
            here = lie_structure(model, self.q0, self.v0, self.p).relative_degree
            if here != self.relative_degree:
                raise IllPosedOutput(
                    f"model {model.name}: relative degree {self.relative_degree} at "
                    f"(model.q0, model.v0) but {here} at the consistent initial state q0 = "
                    f"{self.q0.tolist()}, v0 = {self.v0.tolist()}",
                    t=t0,
                    q=self.q0,
                    v=self.v0,
                    degree=self.relative_degree,
                    degree_here=here,
                )
        self.zero_dynamics = (
            check_zero_dynamics(model, self.q0, self.v0, self.u0, self.p)
            if unstable_zero_dynamics == "raise"
            else None
        )
        if formulation == "auto":
            formulation = "direct" if max(self.relative_degree) == 1 else "projected"
        self.formulation = formulation
        if formulation == "projected" and max(self.relative_degree) > reference.max_order:
            raise ValueError(
                f"formulation 'projected' needs reference derivatives up to order "
                f"{max(self.relative_degree)} (the relative degree), the reference provides "
                f"{reference.max_order}; use formulation='direct'"
            )

        self._residual = build_residual(model, reference, self.lie, formulation)
        self.nz = self._residual.nz
        self.reference_compiled = self._residual.reference_compiled
        self._orders = self._residual.orders
        self._library = compile_residual(self._residual, n, m, c_source())
        self._res_k = self._library.kernel("sf_ffw_res")
        self._jac_k = self._library.kernel("sf_ffw_jac")
        use_c = self._library.lib is not None and backend != "python"
        if backend == "c" and not use_c:
            raise ValueError(
                "backend='c' requested but no compiled library is available "
                f"(SERVOFUNNEL_BACKEND={os.environ.get('SERVOFUNNEL_BACKEND', '')!r})"
            )
        self.backend = "c" if use_c else "python"

        self._monitor = WellPosedness(model, self.lie, self.p, self.q0, self.v0, singular_tol)
        self._det_prev = self._monitor.det0
        self._check_each_step = self.lie.state_dependent

        # buffers (shared by both paths)
        self._pbuf = np.zeros(max(1, self.p.size))
        self._pbuf[: self.p.size] = self.p
        self._st = np.zeros(4 * n + m)
        self._z = np.zeros(self.nz)
        self._yr = np.zeros(self._residual.n_yr)
        self._u = self._z[2 * n : 2 * n + m]
        self.row_scale, self.col_scale = ruiz(self._jacobian_at(self.q0, self.v0, self.u0))
        self._ctx = None
        if use_c:
            self._ctx = self._new_ctx(self._st, self._z, self._yr, self.dt)
            self._ctx_ref = ctypes.byref(self._ctx)
            self._c_step, self._c_solve = bind_driver(self._library)
        self._py_n = 0
        self._py_iters = 0
        self._py_rnorm = 0.0
        self._py_status = 0
        self.any_failed = False
        self.any_ill_posed = False
        self.last_well_posed = True
        self._traj_cache: FeedforwardTrajectory | None = None
        #: The most recent result of :meth:`solve` (with its error estimate), or ``None``.
        self.last_trajectory: FeedforwardTrajectory | None = None
        self.reset()

    # ------------------------------------------------------------ helpers
    def _ref_values(self, t) -> np.ndarray:
        """The reference input ``yr`` at times ``t`` (shape ``(len(t), n_yr)``)."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        cols = []
        cache: dict[int, np.ndarray] = {}
        for i, j in self._orders:
            if j not in cache:
                cache[j] = np.asarray(self.reference(ta, order=j), dtype=float).reshape(
                    ta.size, self.m
                )
            cols.append(cache[j][:, i])
        return np.ascontiguousarray(np.column_stack(cols))

    def _jacobian_at(self, q, v, u) -> np.ndarray:
        z = np.zeros(self.nz)
        z[: 2 * self.n + self.m] = np.concatenate([q, v, u])
        hist = np.concatenate([q, v, q, v])
        t1 = self.t0 + self.dt
        yr = self._ref_values(t1)[0]
        (J,) = self._jac_k(z, hist, COEF["euler"], t1, yr, self.dt, self.p)
        return J.T.copy()

    def condition_numbers(self) -> tuple[float, float]:
        """Return ``(cond(J), cond(D_r J D_c))`` at the initial point (2-norm)."""
        J = self._jacobian_at(self.q0, self.v0, self.u0)
        Js = self.row_scale[:, None] * J * self.col_scale[None, :]
        return float(np.linalg.cond(J)), float(np.linalg.cond(Js))

    # ------------------------------------------------------------------- C glue
    def _new_ctx(self, st: np.ndarray, z: np.ndarray, yr: np.ndarray, dt: float) -> Ctx:
        ctx = Ctx()
        ctx.t0 = self.t0
        ctx.dt = dt
        ctx.tol = self.tol
        ctx.method = 1 if self.method == "bdf2" else 0
        ctx.max_iter = self.max_iter
        ctx.commit_failed = 1 if self.on_failure == "flag" else 0
        ctx.st = st.ctypes.data_as(D_PTR)
        ctx.p = self._pbuf.ctypes.data_as(D_PTR)
        ctx.rs = self.row_scale.ctypes.data_as(D_PTR)
        ctx.yr = yr.ctypes.data_as(D_PTR)
        ctx.z = z.ctypes.data_as(D_PTR)
        return ctx

    def _init_state(self, st: np.ndarray) -> None:
        n = self.n
        st[:n] = self.q0
        st[n : 2 * n] = self.v0
        st[2 * n : 3 * n] = self.q0
        st[3 * n : 4 * n] = self.v0
        st[4 * n :] = self.u0

    # -------------------------------------------------------------- numpy path
    def _py_step(
        self, st: np.ndarray, z: np.ndarray, k: int, yr: np.ndarray, dt: float
    ) -> tuple[int, int, float]:
        """One step from state ``st`` (k steps done); mirrors ``sf_step_core`` in newton.c."""
        n, m = self.n, self.m
        coef = COEF["bdf2"] if (self.method == "bdf2" and k >= 1) else COEF["euler"]
        t1 = self.t0 + float(k + 1) * dt
        z[:n] = st[:n] + dt * st[n : 2 * n]
        z[n : 2 * n] = st[n : 2 * n]
        z[2 * n : 2 * n + m] = st[4 * n :]
        z[2 * n + m :] = 0.0
        args = (st[: 4 * n].copy(), coef, t1, yr, dt, self.p)
        status, it, norm = py_newton(
            self._res_k, self._jac_k, args, z, self.row_scale, self.tol, self.max_iter
        )
        if status == 0 or self.on_failure == "flag":
            st[2 * n : 4 * n] = st[: 2 * n]
            st[: 2 * n] = z[: 2 * n]
            st[4 * n :] = z[2 * n : 2 * n + m]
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
            t0 = float(t0)
            if not math.isfinite(t0):
                raise ValueError(f"t0 must be finite, got {t0}")
            self.t0 = t0
            self.q0, self.v0, self.u0 = self._ivp.solve(self._x0, self.t0)
            if self._ctx is not None:
                self._ctx.t0 = self.t0
        self._init_state(self._st)
        self._z[:] = 0.0
        self._z[: 2 * self.n] = self._st[: 2 * self.n]
        self._z[2 * self.n : 2 * self.n + self.m] = self.u0
        self.any_failed = False
        self.any_ill_posed = False
        self._det_prev = self._monitor.det0
        self.last_converged = True
        self.last_well_posed = True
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
            The current sample time ``t_n``; if given it must be finite and equal
            :attr:`t` (to ``1e-9 dt``), which catches a caller and solver running out of
            step.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input held over ``[t_n, t_{n+1})`` (it brings the nominal model onto
            ``y_ref(t_{n+1})``). This is a view of an internal buffer, overwritten by the
            next step: copy it to keep it.

        Raises
        ------
        ValueError
            If ``t`` is not finite or not the solver's time.
        NewtonFailure
            If the step misses the tolerance and ``on_failure="raise"`` (the state is
            then not advanced).
        IllPosedOutput
            If the relative degree does not hold at the new state and
            ``on_ill_posed="raise"`` (the state is advanced).
        """
        ctx = self._ctx
        k = int(ctx.n) if ctx is not None else self._py_n
        if t is not None:
            tn = self.t0 + k * self.dt
            if not abs(float(t) - tn) <= 1e-9 * self.dt:
                raise ValueError(
                    f"step(t): t = {t!r} does not match the solver's time t_n = {tn!r} "
                    f"(step {k} with dt = {self.dt}); call reset() to restart"
                )
        if not self.reference_compiled:
            self._yr[:] = self._ref_values(self.t0 + float(k + 1) * self.dt)[0]
        if ctx is not None:
            status = self._c_step(self._ctx_ref)
            it, norm = int(ctx.iters), float(ctx.rnorm)
        else:
            status, it, norm = self._py_step(self._st, self._z, k, self._yr, self.dt)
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
                    STATUS[status],
                )
        if self._check_each_step:
            n = self.n
            why, self._det_prev = self._monitor.check_state(
                self._st[:n], self._st[n : 2 * n], self._det_prev
            )
            self.last_well_posed = why is None
            if why is not None:
                self.any_ill_posed = True
                if self.on_ill_posed == "raise":
                    raise self._monitor.error(
                        self.t0 + (k + 1) * self.dt,
                        self._st[:n],
                        self._st[n : 2 * n],
                        why,
                        self.t0,
                    )
        return self._u

    # ----------------------------------------------------------------- offline
    def _grid_steps(self, t_end: float) -> int:
        return grid_steps(t_end, self.t0, self.dt)

    def _integrate(self, steps: int, dt: float):
        """Run ``steps`` steps of size ``dt`` from the initial state (C or numpy loop)."""
        n, m = self.n, self.m
        Z = np.zeros((steps, self.nz))
        iters = np.zeros(steps, dtype=np.intc)
        rn = np.zeros(steps)
        status = np.zeros(steps, dtype=np.intc)
        if self.reference_compiled:
            yr_tab, stride = np.zeros((1, max(1, self._residual.n_yr))), 0
        else:
            yr_tab = self._ref_values(self.t0 + np.arange(1, steps + 1) * dt)
            stride = self._residual.n_yr
        st = np.zeros(4 * n + m)
        self._init_state(st)
        z = np.zeros(self.nz)
        if self._ctx is not None:
            yr = np.zeros(max(1, self._residual.n_yr))
            ctx = self._new_ctx(st, z, yr, dt)
            done = self._c_solve(
                ctypes.byref(ctx),
                steps,
                yr_tab.ctypes.data_as(D_PTR),
                stride,
                Z.ctypes.data_as(D_PTR),
                iters.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
                rn.ctypes.data_as(D_PTR),
                status.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
            )
        else:
            done = steps
            for k in range(steps):
                s, it, norm = self._py_step(st, z, k, yr_tab[k] if stride else yr_tab[0], dt)
                Z[k] = z
                iters[k], rn[k], status[k] = it, norm, s
                if s and self.on_failure == "raise":
                    done = k + 1
                    break
        return Z, iters, rn, status, int(done)

    def _newton_error(self, k: int, dt: float, iters, rn, status) -> NewtonFailure:
        return NewtonFailure(
            self.t0 + (k + 1) * dt,
            dt,
            int(iters[k]),
            float(rn[k]),
            self.tol,
            self.max_iter,
            STATUS[int(status[k])],
        )

    def solve(self, t_end: float, estimate_error: bool = True) -> FeedforwardTrajectory:
        """Solve offline on ``t_0 .. t_N = t_end`` (independent of the online state).

        Parameters
        ----------
        t_end : float
            Last grid point, ``t0 + N dt`` for an integer ``N >= 0``.
        estimate_error : bool
            Also solve with step ``2 dt`` for the step-doubling error estimate
            (:attr:`FeedforwardTrajectory.error_estimate`; about 50 % more work).

        Returns
        -------
        FeedforwardTrajectory
            ``N + 1`` steps are solved, so that ``u[N]`` (held over ``[t_N, t_{N+1})``)
            is available.

        Raises
        ------
        NewtonFailure
            At the first failed step when ``on_failure="raise"``.
        IllPosedOutput
            At the first state where the relative degree does not hold, when
            ``on_ill_posed="raise"`` (reported before a Newton failure it causes).
        """
        N = self._grid_steps(t_end)
        steps = N + 1
        n, m = self.n, self.m
        Z, iters, rn, status, done = self._integrate(steps, self.dt)
        failed = np.flatnonzero(status[:done])
        upto = int(failed[0]) if failed.size and self.on_failure == "raise" else done
        well = self._monitor.check_trajectory(
            Z[:, : 2 * self.n], upto, self.t0, self.dt, self.on_ill_posed == "raise"
        )
        if failed.size and self.on_failure == "raise":
            raise self._newton_error(int(failed[0]), self.dt, iters, rn, status)
        u = Z[:, 2 * n : 2 * n + m].copy()
        est, est_max = None, float("nan")
        if estimate_error and steps >= 2:
            est, est_max = self._step_doubling(u, steps)
        q = np.vstack([self.q0[None, :], Z[:N, :n]])
        v = np.vstack([self.v0[None, :], Z[:N, n : 2 * n]])
        self.last_trajectory = FeedforwardTrajectory(
            t=self.t0 + np.arange(N + 1) * self.dt,
            u=u,
            q=q,
            v=v,
            iterations=iters.astype(int),
            residual=rn,
            converged=status == 0,
            method=self.method,
            dt=self.dt,
            formulation=self.formulation,
            error_estimate=est,
            error_estimate_max=est_max,
            estimate_exceeds=bool(self.error_tol is not None and est_max > self.error_tol),
            well_posed=well,
        )
        return self.last_trajectory

    def _step_doubling(self, u: np.ndarray, steps: int) -> tuple[np.ndarray, float]:
        """Richardson estimate of the input error from a solve with step ``2 dt``."""
        Zc, _, _, status, done = self._integrate(steps // 2, 2.0 * self.dt)
        uc = Zc[:done, 2 * self.n : 2 * self.n + self.m]
        return step_doubling(u, uc, status[:done] == 0, _ORDER[self.method])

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
            traj = self.solve(self.t0 + N_end * self.dt, estimate_error=False)
            self._traj_cache = traj
        return traj.u[k0 : k0 + tg.size].copy()
