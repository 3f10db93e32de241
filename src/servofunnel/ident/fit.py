"""Output-error fit of the sampled twin by multiple shooting (CasADi + IPOPT).

For a fixed delay ``d`` the valid segments of every record are cut into shooting intervals
of ``L`` samples. The unknowns are the fitted parameters (scaled by their initial values)
and the twin's state at the start of every interval. The objective is the mean squared
output error (divided by the variance of the measured output); continuity between
consecutive intervals of a segment is an equality constraint. IPOPT solves it with exact
first and second derivatives from CasADi's algorithmic differentiation; the problem is
built once and re-solved for every enumerated delay (the data enter as parameters).

Statistics at the solution (:func:`statistics`): the residual Jacobian of the whole
trajectory (single shooting from each segment's fitted initial state, the initial states
as nuisance parameters) gives the Gauss-Newton Hessian ``J^T J``; the covariance of the
parameters is ``s^2 (J^T J)^{-1}`` (their block), ``s^2 = RSS / (N - n_par)``. The Fisher
information of the parameters after eliminating the initial states, normalised to unit
diagonal, has eigenvalues whose smallest relative to the largest measures
identifiability: below :data:`SINGULAR` the parameters of its eigenvector are reported
as not identifiable from these runs.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import shutil
import tempfile
import threading
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.ident.data import Record, applied_input
from servofunnel.ident.model import THETA, TwinModel
from servofunnel.ident.params import ParamSpec, bench_key

__all__ = ["SINGULAR", "FitOutcome", "Problem"]


_JIT_LOCK = threading.Lock()


@functools.cache
def _jit_dir() -> str:
    """A private directory for CasADi's JIT files (its default is the working directory),
    removed when the process exits."""
    d = tempfile.mkdtemp(prefix="servofunnel-jit-")
    atexit.register(shutil.rmtree, d, True)
    return d + os.sep


def _nlpsol(name: str, nlp: dict, opts: dict) -> ca.Function:
    """``casadi.nlpsol`` that leaves nothing in the working directory.

    With ``jit`` and the shell compiler, CasADi 3.8 creates its temporary source file in
    ``jit_options["directory"]`` but writes (and compiles) the generated code under the same
    name in the *working directory*, and never removes that copy (only the empty file in
    the directory). Each copy is removed here once the solver is built. Where the working
    directory is not writable, the JIT is impossible: the solver is built without it
    (CasADi's virtual machine, slower solves, identical results up to rounding), with a
    :class:`RuntimeWarning`.
    """
    if not opts.get("jit"):
        return ca.nlpsol(name, "ipopt", nlp, opts)
    if not os.access(os.getcwd(), os.W_OK):
        warnings.warn(
            f"the working directory {os.getcwd()} is not writable, where CasADi writes its "
            "generated code: the fit's functions are not compiled (slower solves)",
            RuntimeWarning,
            stacklevel=3,
        )
        plain = {k: v for k, v in opts.items() if k not in ("jit", "compiler", "jit_options")}
        return ca.nlpsol(name, "ipopt", nlp, plain)
    d = opts["jit_options"]["directory"]
    with _JIT_LOCK:  # one build at a time: the new files in ``d`` are this build's
        before = set(os.listdir(d))
        try:
            return ca.nlpsol(name, "ipopt", nlp, opts)
        finally:
            for f in set(os.listdir(d)) - before:
                if f.startswith("jit_") and f.endswith(".c"):
                    with contextlib.suppress(OSError):
                        os.remove(f)  # CasADi's copy in the working directory

#: relative eigenvalue of the normalised Fisher information below which it is near-singular
SINGULAR = 1e-8


@dataclass
class FitOutcome:
    """One solve for one delay.

    Attributes
    ----------
    delay : int
        Input delay in samples (>= 0) the solve assumed.
    theta : numpy.ndarray
        The full physical parameter vector, in ``THETA`` order.
    values : dict of str to float
        Fitted canonical parameter name -> value, in physical units.
    cost : float
        Mean squared normalised output error at the solution.
    status : str
        IPOPT's return status.
    success : bool
        Whether IPOPT reported success.
    iterations : int
        IPOPT iterations.
    x_nodes : numpy.ndarray
        Fitted node states of the shooting intervals, shape ``(n_x, J)``.
    wall : float
        Wall time of the solve, in s.
    notes : list of str
        Remarks for the user.
    """

    delay: int
    theta: np.ndarray  # full physical vector (THETA order)
    values: dict[str, float]  # fitted canonical name -> value
    cost: float  # mean squared normalised output error
    status: str  # IPOPT's return status
    success: bool
    iterations: int
    x_nodes: np.ndarray  # (n_x, J)
    wall: float = 0.0
    notes: list[str] = field(default_factory=list)


class Problem:
    """The multiple-shooting NLP of a set of records, built once for all delays.

    Parameters
    ----------
    records : list of Record
        The fitting runs (same sampling period).
    segs : list of list of (start, stop)
        Valid segments of each record.
    specs : list of ParamSpec
        The continuous fitted parameters.
    fixed : dict
        ``[bench]`` values of everything (fitted ones as initial values).
    interval : int
        Samples per shooting interval.
    smoothing : float
        ``eps`` of the smoothed friction (rad/s).
    jit : bool
        Compile the NLP's functions to C (faster solves, a few seconds to build).
    hessian : {"exact", "limited-memory", "gauss-newton"}
        IPOPT's Hessian: exact second derivatives, its L-BFGS approximation (history 20),
        or the Gauss-Newton matrix of the output residual.
    substeps : int, optional
        Runge-Kutta substeps per sample of the twin (default: the bench's), see
        :class:`~servofunnel.ident.model.TwinModel`.
    """

    def __init__(
        self,
        records: list[Record],
        segs: list[list[tuple[int, int]]],
        specs: list[ParamSpec],
        fixed: dict[str, Any],
        *,
        interval: int = 200,
        smoothing: float = 0.01,
        jit: bool = True,
        hessian: str = "exact",
        substeps: int | None = None,
    ):
        self.records, self.segs, self.specs, self.fixed = records, segs, specs, fixed
        dt = records[0].dt
        self.dt = dt
        names = [s.name for s in specs]
        lag_value = fixed.get("lag") or 0.0
        self.model = TwinModel(
            fixed,
            dt,
            smoothing=smoothing,
            lag_state=bool(lag_value) or "actuator.lag" in names,
            substeps=substeps,
        )
        self.tie_fs = fixed.get("Fs") is None and "friction.Fs" not in names
        L = int(interval)
        self.L = L
        # intervals: (record, start) with a link to the next one inside the segment
        iv, link = [], []
        for r, ss in enumerate(segs):
            for a, b in ss:
                starts = list(range(a, b, L))
                for j, s0 in enumerate(starts):
                    iv.append((r, s0, min(s0 + L, b)))
                    link.append(j + 1 < len(starts))
        self.intervals = iv
        self.link = np.array(link, bool)
        J = len(iv)
        self.J = J
        nx, nc = self.model.n_x, len(specs)
        self.theta0 = self._theta_base()
        self.scale = np.array([s.scale for s in specs])
        th_s = ca.MX.sym("th", nc)
        S = ca.MX.sym("S", nx, J)
        U = ca.MX.sym("U", 1, J * L)
        Ym = ca.MX.sym("Ym", 1, J * L)
        Wt = ca.MX.sym("Wt", 1, J * L)
        theta = self._theta_expr(th_s)
        # short intervals, each expanded to one SX function: its derivatives (and the exact
        # Hessian) are then small compiled SX functions mapped over the intervals
        phi = self.model.interval(L).map(J, "serial")
        # instance j of the map reads columns j L .. j L + L - 1 of U (interval-major data)
        Xe, Yp = phi(S, U, ca.repmat(theta, 1, J))
        Yp = ca.reshape(Yp, 1, J * L)
        res = (Yp - Ym) * Wt
        f = 0.5 * ca.sumsqr(res)
        idx = np.flatnonzero(self.link)
        g = Xe[:, idx] - S[:, idx + 1] if idx.size else ca.MX(0, 1)
        g = ca.reshape(g, -1, 1)
        w = ca.vertcat(th_s, ca.reshape(S, -1, 1))
        p = ca.vertcat(U.T, Ym.T, Wt.T)
        opts: dict[str, Any] = {
            "ipopt": {
                "print_level": 0,
                "sb": "yes",  # no banner
                "max_iter": 300,
                "tol": 1e-9,
                "acceptable_tol": 1e-7,
                "mu_strategy": "adaptive",
            },
            "print_time": False,
        }
        if jit:
            opts.update(
                jit=True,
                compiler="shell",
                jit_options={"flags": ["-O1"], "verbose": False, "directory": _jit_dir()},
            )
        if hessian == "limited-memory":
            opts["ipopt"]["hessian_approximation"] = "limited-memory"
            opts["ipopt"]["limited_memory_max_history"] = 20
        if hessian == "gauss-newton":  # measured: slower than exact here, kept as an option
            # H = lam_f J_r^T J_r: the residual's exact Jacobian, no second derivatives of the
            # twin (the curvature of the continuity constraints is left out as well)
            Jr = ca.jacobian(res, w)
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
            H = ca.triu(lam_f * ca.mtimes(Jr.T, Jr))
            opts["hess_lag"] = ca.Function(
                "nlp_hess_l", [w, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["hess"]
            )
        self.solver = _nlpsol("ident", {"x": w, "f": f, "g": g, "p": p}, opts)
        self.n_g = int(g.numel())
        self.lbw = np.concatenate(
            [np.array([s.lower for s in specs]) / self.scale, np.full(nx * J, -np.inf)]
        )
        self.ubw = np.concatenate(
            [np.array([s.upper for s in specs]) / self.scale, np.full(nx * J, np.inf)]
        )

    # ---------------------------------------------------------------- parameters
    def _theta_base(self) -> np.ndarray:
        f = self.fixed
        vals = []
        for key in THETA:
            v = f.get(key)
            if key == "Fs" and v is None:
                v = f.get("Fc")
            if key == "lag" and not v:
                v = 1.0  # unused without a lag state
            vals.append(float(v))
        th = np.array(vals)
        for s in self.specs:
            th[THETA.index(bench_key(s.name))] = s.init
        return th

    def _theta_expr(self, th_s):
        parts = [ca.MX(float(v)) for v in self.theta0]
        for i, s in enumerate(self.specs):
            parts[THETA.index(bench_key(s.name))] = th_s[i] * float(self.scale[i])
        if self.tie_fs:
            parts[THETA.index("Fs")] = parts[THETA.index("Fc")]
        return ca.vertcat(*parts)

    def theta_full(self, x: np.ndarray) -> np.ndarray:
        """The physical vector (THETA order) for fitted values ``x`` (physical units).

        Parameters
        ----------
        x : numpy.ndarray
            Values of the fitted parameters, in the order of ``specs``, physical units.

        Returns
        -------
        numpy.ndarray
            The full vector, fixed entries from the ``[bench]`` values (``Fs`` tied to
            ``Fc`` when neither is given nor fitted).
        """
        th = self.theta0.copy()
        for i, s in enumerate(self.specs):
            th[THETA.index(bench_key(s.name))] = x[i]
        if self.tie_fs:
            th[THETA.index("Fs")] = th[THETA.index("Fc")]
        return th

    # --------------------------------------------------------------------- data
    def data(self, delay: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``U, Ym, Wt`` for one delay (flattened interval-major), and the output scale.

        Parameters
        ----------
        delay : int
            Input delay in samples (>= 0): the input acting on ``[t_k, t_{k+1})`` is
            ``u_{k-delay}``.

        Returns
        -------
        U, Ym, Wt : numpy.ndarray
            Applied inputs, measured outputs and residual weights
            ``1 / (std(y) sqrt(n_valid))``, each ``(J * L,)`` (zero past a segment's end).
        float
            The output scale ``std(y)`` over the valid samples (1 if it is zero).
        """
        L, J = self.L, self.J
        U, Ym, Wt = np.zeros((J, L)), np.zeros((J, L)), np.zeros((J, L))
        ua = [applied_input(r, delay) for r in self.records]
        ys = np.concatenate([r.y[a:b] for r, ss in zip(self.records, self.segs) for a, b in ss])
        sy = float(np.std(ys)) or 1.0
        n_valid = ys.size
        for j, (r, a, b) in enumerate(self.intervals):
            U[j, : b - a] = ua[r][a:b]
            Ym[j, : b - a] = self.records[r].y[a:b]
            Wt[j, : b - a] = 1.0 / (sy * np.sqrt(n_valid))
        return U.reshape(-1), Ym.reshape(-1), Wt.reshape(-1), sy

    def initial_nodes(self, Ym: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Node states from the data: both velocities = the measured output, no twist.

        Parameters
        ----------
        Ym : numpy.ndarray
            Measured outputs as returned by :meth:`data`, ``(J * L,)``.
        U : numpy.ndarray
            Applied inputs as returned by :meth:`data`, ``(J * L,)`` (starts the lag state).

        Returns
        -------
        numpy.ndarray
            Initial node states, shape ``(n_x, J)``.
        """
        m = self.model
        S = np.zeros((m.n_x, self.J))
        y0 = Ym.reshape(self.J, self.L)[:, 0]
        S[1], S[2] = y0, y0
        i = 3
        if m.has_lag:
            S[i] = self.theta0[THETA.index("gain")] * U.reshape(self.J, self.L)[:, 0]
            i += 1
        if m.sensor == "encoder":
            if m.filter.kind == "first_order":
                S[i] = y0
            S[-1] = y0
        return S

    def solve(
        self,
        delay: int,
        start: np.ndarray | None = None,
        nodes: np.ndarray | None = None,
    ) -> FitOutcome:
        """Solve for one delay.

        Parameters
        ----------
        delay : int
            Samples of transport delay.
        start : numpy.ndarray, optional
            Initial fitted values (physical units; default the initial values).
        nodes : numpy.ndarray, optional
            Initial node states ``(n_x, J)`` (default from the data).
        """
        import time

        t0 = time.perf_counter()
        U, Ym, Wt, _ = self.data(delay)
        x0 = np.array([s.init for s in self.specs]) if start is None else np.asarray(start, float)
        S0 = self.initial_nodes(Ym, U) if nodes is None else nodes
        w0 = np.concatenate([x0 / self.scale, S0.reshape(-1, order="F")])
        solver = self.solver
        sol = solver(
            x0=w0, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0, p=np.concatenate([U, Ym, Wt])
        )
        st = solver.stats()
        w = np.array(sol["x"]).reshape(-1)
        nc = len(self.specs)
        # IPOPT may end a hair outside a bound (its bound relaxation): clip back
        lo, hi = [s.lower for s in self.specs], [s.upper for s in self.specs]
        x = np.clip(w[:nc] * self.scale, lo, hi)
        status = str(st.get("return_status", "unknown"))
        ok = bool(st.get("success", False)) or status == "Solved_To_Acceptable_Level"
        return FitOutcome(
            delay=int(delay),
            theta=self.theta_full(x),
            values={s.name: float(x[i]) for i, s in enumerate(self.specs)},
            cost=float(sol["f"]) * 2.0,
            status=status,
            success=ok,
            iterations=int(st.get("iter_count", -1)),
            x_nodes=w[nc:].reshape(self.model.n_x, self.J, order="F"),
            wall=time.perf_counter() - t0,
        )

    # --------------------------------------------------------------- statistics
    def statistics(self, out: FitOutcome) -> dict[str, Any]:
        """Standard errors, correlation and identifiability at a solution (see module doc).

        Parameters
        ----------
        out : FitOutcome
            A solution of :meth:`solve`.

        Returns
        -------
        dict
            ``per_record`` (NRMSE of each record), ``std_error``, ``correlation``,
            ``residual_std``, ``n_samples``, ``condition``, ``relative_eigenvalues`` and
            ``near_singular`` (weakly identified directions).
        """
        m, specs = self.model, self.specs
        nc, nx = len(specs), m.n_x
        th_s = ca.MX.sym("th", nc)
        x0s = ca.MX.sym("x0", nx)
        parts = [ca.MX(float(v)) for v in out.theta]
        for i, s in enumerate(specs):
            parts[THETA.index(bench_key(s.name))] = th_s[i] * float(self.scale[i])
        if self.tie_fs:
            parts[THETA.index("Fs")] = parts[THETA.index("Fc")]
        theta = ca.vertcat(*parts)
        ua = [applied_input(r, out.delay) for r in self.records]
        # single shooting per segment from the fitted state of its first node
        first_node = {}
        for j, (r, a, _b) in enumerate(self.intervals):
            if j == 0 or not self.link[j - 1]:
                first_node[(r, a)] = out.x_nodes[:, j]
        blocks_t, blocks_x, resid, owner = [], [], [], []
        cache: dict[int, ca.Function] = {}
        th_now = np.array([out.values[s.name] for s in specs]) / self.scale
        for r, ss in enumerate(self.segs):
            for a, b in ss:
                n = b - a
                if n not in cache:
                    acc = m.F.mapaccum("acc", n, [0], [0])
                    Us = ca.MX.sym("U", 1, n)
                    _, Y = acc(x0s, Us, theta)
                    Yc = Y.T
                    cache[n] = ca.Function(
                        "seg_jacobian",
                        [x0s, Us, th_s],
                        [Yc, ca.jacobian(Yc, ca.vertcat(th_s, x0s))],
                    )
                Yv, Jv = cache[n](first_node[(r, a)], ua[r][a:b].reshape(1, -1), th_now)
                Jv = np.array(Jv)
                resid.append(np.array(Yv).reshape(-1) - self.records[r].y[a:b])
                owner.append(r)
                blocks_t.append(Jv[:, :nc])
                blocks_x.append(Jv[:, nc:])
        rvec = np.concatenate(resid)
        n_obs = rvec.size
        n_par = nc + nx * len(blocks_x)
        s2 = float(rvec @ rvec) / max(n_obs - n_par, 1)
        # reduced information of the scaled parameters (initial states eliminated)
        A = np.zeros((nc, nc))
        for Jt, Jx in zip(blocks_t, blocks_x):
            Atx = Jt.T @ Jx
            Axx = Jx.T @ Jx
            A += Jt.T @ Jt - Atx @ np.linalg.pinv(Axx, rcond=1e-13) @ Atx.T
        diag = np.sqrt(np.maximum(np.diag(A), 1e-300))
        An = A / np.outer(diag, diag)
        evals = np.linalg.eigvalsh(An)
        rel = evals / max(evals[-1], 1e-300)
        cov_s = s2 * np.linalg.pinv(A, rcond=1e-14)
        cov = cov_s * np.outer(self.scale, self.scale)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(se, se)
        weak = []
        # directions in relative (logarithmic) parameter changes: the information matrix of
        # d log p; its eigenvectors name the parameters that trade off against each other
        rel_scale = np.maximum(np.abs(th_now), 1e-3)
        _, evecs_log = np.linalg.eigh(A * np.outer(rel_scale, rel_scale))
        for k in np.flatnonzero(rel < SINGULAR):
            v = evecs_log[:, k]
            involved = [specs[i].name for i in np.flatnonzero(np.abs(v) > 0.15)]
            weak.append(
                {
                    "relative_eigenvalue": float(rel[k]),
                    "parameters": involved,
                    "direction": {specs[i].name: float(v[i]) for i in range(nc)},
                }
            )
        per_record = []
        for r, ss in enumerate(self.segs):
            e = np.concatenate([x for x, o in zip(resid, owner) if o == r])
            y = np.concatenate([self.records[r].y[a:b] for a, b in ss])
            per_record.append(float(np.sqrt(np.mean(e**2)) / (np.std(y) or 1.0)))
        return {
            "per_record": per_record,
            "std_error": {s.name: float(se[i]) for i, s in enumerate(specs)},
            "correlation": {
                s.name: {q.name: float(corr[i, j]) for j, q in enumerate(specs)}
                for i, s in enumerate(specs)
            },
            "residual_std": float(np.sqrt(s2)),
            "n_samples": int(n_obs),
            "condition": float(1.0 / max(rel[0], 1e-300)),
            "relative_eigenvalues": [float(v) for v in rel],
            "near_singular": weak,
        }
