"""Stable inversion: the servo-constraint DAE as a boundary value problem (pre-actuation).

For a non-minimum-phase output the forward solve diverges
(:class:`~servofunnel.core.feedforward.wellposed.UnstableZeroDynamics`). The bounded,
non-causal inverse is found instead by solving the discretised servo-constraints on the
whole interval ``[t0 - T_pre, tf + T_post]`` at once (Bruels, Bastos, Seifried 2013):

* the same step residual as the forward solve
  (:func:`~servofunnel.core.feedforward.residual.build_residual`) on every step,
  ``k = 1 .. N`` (implicit Euler or BDF2);
* at the start, the consistency conditions of the output and the boundary condition that
  the internal state lies on the *unstable* manifold of the initial equilibrium (its
  components along the stable and critical eigenvectors of the zero dynamics vanish),
  so that the solution decays backwards in time; at the end, that it lies on the
  *stable* manifold of the final equilibrium (no unstable component). Both manifolds are
  taken from the normal form of the linearisation at the equilibria
  (:func:`~servofunnel.core.normal_form.byrnes_isidori`).

All ``(2 n + m) N + 2 n`` unknowns are solved together by Newton with the sparse Jacobian
(CasADi algorithmic differentiation, ``scipy.sparse.linalg.spsolve``). The input starts
before ``t0``: the trajectory's grid begins at ``t0 - T_pre``. ``T_pre`` and ``T_post``
default to ``8 / min |Re lambda|`` over the unstable (resp. stable) zero-dynamics
eigenvalues. For a linear model and a rest-to-rest reference the boundary conditions are
exact (before ``t0`` the inverse's internal state is the equilibrium plus unstable modes
only), so the solution on the grid carries the discretisation error alone; what is
truncated is the input before ``t0 - T_pre`` and after ``tf + T_post`` that the trajectory
does not hold, about ``exp(-|Re lambda| T)`` of the transient (``3e-4`` with the
defaults), reported as :attr:`StableInversionFeedforward.truncation`. For a nonlinear model
the manifolds are linearised, which adds an error of the same order.

Limits: uniform relative degree (the normal form's), the reference constant before ``t0``
and after ``tf`` (rest to rest), and equilibria at rest.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from servofunnel.core.feedforward.arguments import check_parameters, check_square, positive
from servofunnel.core.feedforward.initial_values import InitialValueProblem
from servofunnel.core.feedforward.newton import COEF, NewtonFailure
from servofunnel.core.feedforward.residual import build_residual, lie_structure
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory
from servofunnel.core.model import MultibodyModel
from servofunnel.core.normal_form import byrnes_isidori

__all__ = ["StableInversionFeedforward"]


def _left_subspace(Q: np.ndarray, select) -> np.ndarray:
    """Orthonormal rows ``L`` with ``L Q = T L`` for the eigenvalues ``select`` picks."""
    _, U, k = scipy.linalg.schur(Q.T, sort=select)
    return U[:, :k].T.copy()


def _subspaces(Q: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left invariant subspaces (rows) of the stable, critical and unstable eigenvalues."""
    if Q.shape[0] == 0:
        z = np.zeros((0, 0))
        return z, z, z

    def margin(x):
        return tol * max(1.0, abs(x))

    return (
        _left_subspace(Q, lambda x: x.real < -margin(x)),
        _left_subspace(Q, lambda x: abs(x.real) <= margin(x)),
        _left_subspace(Q, lambda x: x.real > margin(x)),
    )


class StableInversionFeedforward:
    """Bounded (non-causal) servo-constraint feedforward for non-minimum-phase outputs.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model, ``n_out == m``, with a uniform relative degree.
    reference : servofunnel.core.reference.Reference
        ``y_ref``, constant before ``t0`` and after ``tf``.
    dt : float
        Step, ``> 0``.
    t0, tf : float
        Start and end of the reference's transition, ``tf > t0``.
    method : {"euler", "bdf2"}
        Discretisation (BDF2 starts with one implicit-Euler step).
    t_pre, t_post : float, optional
        Pre- and post-actuation intervals (s), ``>= 0``; default from the zero dynamics
        (module docstring).
    p : array_like, optional
        Parameter vector (default ``model.p_default``).
    tol : float
        Newton tolerance on the largest residual entry relative to ``1 + |y_ref|``.
    max_iter : int
        Maximum Newton updates.

    Attributes
    ----------
    zero_dynamics : numpy.ndarray
        Zero-dynamics eigenvalues at the initial equilibrium.
    t_pre, t_post : float
        The intervals used.
    truncation : float
        ``exp(-sigma_u T_pre) + exp(-sigma_s T_post)`` with ``sigma`` the slowest unstable /
        stable decay rates: the relative size of the neglected tails.

    Raises
    ------
    ValueError
        On invalid arguments or a model the method does not cover.
    """

    def __init__(
        self,
        model: MultibodyModel,
        reference,
        dt: float,
        *,
        t0: float,
        tf: float,
        method: str = "euler",
        t_pre: float | None = None,
        t_post: float | None = None,
        p=None,
        tol: float = 1e-10,
        max_iter: int = 10,
    ):
        check_square(model, reference)
        if method not in COEF:
            raise ValueError(f"method must be 'euler' or 'bdf2', got {method!r}")
        self.dt = positive(dt, "dt")
        self.tol = positive(tol, "tol")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        self.t0, self.tf = float(t0), float(tf)
        if not (math.isfinite(self.t0) and math.isfinite(self.tf) and self.tf > self.t0):
            raise ValueError(f"need finite t0 < tf, got t0 = {t0}, tf = {tf}")
        self.model, self.reference, self.method = model, reference, method
        self.max_iter = max_iter
        self.p = check_parameters(model, p)
        lie = lie_structure(model, model.q0, model.v0, self.p)
        self.relative_degree = lie.relative_degree
        ivp = InitialValueProblem(model, reference, lie, self.p)
        q_a, v_a, u_a = ivp.solve(None, self.t0)
        q_b, v_b, u_b = ivp.solve(None, self.tf)
        nf_a = byrnes_isidori(model.linearize(q_a, v_a, u_a, self.p))
        nf_b = byrnes_isidori(model.linearize(q_b, v_b, u_b, self.p))
        self.zero_dynamics = nf_a.zero_dynamics_eigenvalues
        Ls, Lc, _ = _subspaces(nf_a.Q)
        _, _, Lu = _subspaces(nf_b.Q)
        ev_a, ev_b = nf_a.zero_dynamics_eigenvalues, nf_b.zero_dynamics_eigenvalues
        unst = ev_a.real[ev_a.real > 1e-9]
        stab = ev_b.real[ev_b.real < -1e-9]
        sig_u = float(unst.min()) if unst.size else math.inf
        sig_s = float(-stab.max()) if stab.size else math.inf
        self.t_pre = (8.0 / sig_u if math.isfinite(sig_u) else 0.0) if t_pre is None else t_pre
        self.t_post = (8.0 / sig_s if math.isfinite(sig_s) else 0.0) if t_post is None else t_post
        for name, val in (("t_pre", self.t_pre), ("t_post", self.t_post)):
            if not (math.isfinite(float(val)) and float(val) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {val}")
        self.truncation = math.exp(-sig_u * self.t_pre) + math.exp(-sig_s * self.t_post)
        self.t_start = self.t0 - math.ceil(self.t_pre / self.dt - 1e-9) * self.dt
        self.N = math.ceil((self.tf + self.t_post - self.t_start) / self.dt - 1e-9)
        self._q_a, self._v_a, self._u_a = q_a, v_a, u_a
        res = build_residual(
            model, reference, lie, "direct" if max(lie.relative_degree) == 1 else "projected"
        )
        self._res = res
        ends = []
        for q_, v_, u_, nf in ((q_a, v_a, u_a, nf_a), (q_b, v_b, u_b, nf_b)):
            x_ = np.concatenate([q_, v_])
            lin = model.linearize(q_, v_, u_, self.p)
            xdot = np.asarray(model.functions["ode"](x_, u_, self.p), dtype=float).reshape(-1)
            ends.append((x_, nf.N, lin.A, xdot))
        self._build(res, ivp, (Ls, Lc), ends[0], Lu, ends[1])

    def _build(self, res, ivp, L_start, end_a, Lu, end_b) -> None:
        """The whole-grid residual with the boundary conditions (module docstring).

        Boundary rows use the linearised internal dynamics about each end's rest state
        ``x_e`` (possibly a steady motion, ``xdot_e != 0``): ``eta' = N (A (x - x_e) +
        xdot_e)`` (``N B = 0``). At the start, the stable components of ``eta'`` vanish
        and the critical ones (e.g. a rigid-body position) are fixed at ``x_e``; at the
        end, the unstable components of ``eta'`` vanish.
        """
        n, m, N, nz = self.model.n, self.model.m, self.N, res.nz
        x0 = ca.MX.sym("x0", 2 * n)
        Zs = ca.MX.sym("Z", nz, N)
        X = ca.horzcat(x0, Zs[: 2 * n, :])  # states at t_0 .. t_N
        hist = ca.vertcat(X[:, :N], ca.horzcat(x0, X[:, : N - 1]))  # (x_{k-1}, x_{k-2})
        coef = np.tile(COEF[self.method][:, None], (1, N))
        coef[:, 0] = COEF["euler"]
        t = self.t_start + np.arange(1, N + 1) * self.dt
        yr = np.zeros((res.n_yr, N))
        if not res.reference_compiled:
            for row, (i, j) in enumerate(res.orders):
                yr[row] = np.asarray(self.reference(t, order=j), dtype=float).reshape(N, m)[:, i]
        F_steps, _ = res.res.map(N)(Zs, hist, coef, t[None, :], yr, self.dt, self.p)
        conds = ivp.cond_fn(x0[:n], x0[n:], self.p)
        expect = ivp.expected(self.t_start)

        def eta_dot(x, end):
            xe, Ne, Ae, xdot = end
            return ca.mtimes(ca.DM(Ne), ca.mtimes(ca.DM(Ae), x - xe) + xdot)

        Ls, Lc = L_start
        parts = [conds - expect]
        if Ls.size:
            parts.append(ca.mtimes(ca.DM(Ls), eta_dot(x0, end_a)))
        if Lc.size:
            parts.append(ca.mtimes(ca.DM(Lc @ end_a[1]), x0 - end_a[0]))
        parts.append(ca.reshape(F_steps, -1, 1))
        if Lu.size:
            parts.append(ca.mtimes(ca.DM(Lu), eta_dot(X[:, N], end_b)))
        F = ca.vertcat(*parts)
        W = ca.vertcat(x0, ca.reshape(Zs, -1, 1))
        if F.numel() != W.numel():
            raise ValueError(
                f"boundary value problem of model {self.model.name} is not square "
                f"({F.numel()} equations, {W.numel()} unknowns)"
            )
        self._F = ca.Function("bvp", [W], [F, ca.jacobian(F, W)])
        self._nW = W.numel()

    def solve(self) -> FeedforwardTrajectory:
        """Solve the boundary value problem.

        Returns
        -------
        FeedforwardTrajectory
            On the grid ``t_start = t0 - T_pre`` (rounded to a whole number of steps) to
            ``t_start + N dt``; ``u[k]`` is held over ``[t_k, t_{k+1})`` (it approximates
            the inverse input at ``t_{k+1}``).

        Raises
        ------
        NewtonFailure
            If Newton does not reach the tolerance.
        """
        n, m, N, nz = self.model.n, self.model.m, self.N, self._res.nz
        Wv = np.zeros(self._nW)
        Wv[: 2 * n] = np.concatenate([self._q_a, self._v_a])
        Z = Wv[2 * n :].reshape(N, nz)
        Z[:, : 2 * n] = Wv[: 2 * n]
        Z[:, 2 * n : 2 * n + m] = self._u_a
        Wv[2 * n :] = Z.reshape(-1)
        it, norm = 0, math.inf
        while True:
            F, J = self._F(Wv)
            F = np.asarray(F, dtype=float).reshape(-1)
            norm = float(np.max(np.abs(F))) if F.size else 0.0
            if not math.isfinite(norm):
                reason = "non-finite residual or Jacobian"
            elif norm <= self.tol and it >= 1:
                break
            elif it >= self.max_iter:
                reason = "maximum number of iterations reached"
            else:
                reason = ""
            if reason:
                t_end = self.t_start + N * self.dt
                raise NewtonFailure(t_end, N * self.dt, it, norm, self.tol, self.max_iter, reason)
            Js = scipy.sparse.csc_matrix(J.sparse() if hasattr(J, "sparse") else J)
            Wv = Wv - scipy.sparse.linalg.spsolve(Js, F)
            it += 1
        Z = Wv[2 * n :].reshape(N, nz)
        X = np.vstack([Wv[None, : 2 * n], Z[:, : 2 * n]])
        t = self.t_start + np.arange(N) * self.dt
        return FeedforwardTrajectory(
            t=t,
            u=Z[:, 2 * n : 2 * n + m].copy(),
            q=X[:N, :n].copy(),
            v=X[:N, n:].copy(),
            iterations=np.full(N, it),
            residual=np.full(N, norm),
            converged=np.ones(N, dtype=bool),
            method=self.method,
            dt=self.dt,
            formulation=f"stable inversion ({self._res.formulation})",
        )
