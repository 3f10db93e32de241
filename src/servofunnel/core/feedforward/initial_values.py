"""Consistent initial values of the servo-constraint DAE.

The state at ``t0`` must satisfy the servo-constraint and its first ``r_i - 1`` derivative
conditions, ``L_f^j h_i(q0, v0) = y_ref_i^{(j)}(t0)`` for ``j < r_i``. A given state is
checked (:class:`InconsistentInitialValues` names the violated condition); without one, the
rest state consistent with ``y_ref`` is found by least-norm Gauss-Newton from the model's
``q0`` (first with ``v = 0`` fixed, then over all of ``(q, v, u)``), together with vanishing
accelerations ``f(q, v) + B(q) u = 0``. The initial input estimate ``u0`` solves the
``r``-th derivative condition.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from servofunnel.core.feedforward.residual import LieStructure
from servofunnel.core.model import MultibodyModel

__all__ = ["InconsistentInitialValues", "InitialValueProblem"]


class InconsistentInitialValues(ValueError):
    """The initial state does not satisfy the servo-constraint and its derivatives."""


class InitialValueProblem:
    """The consistency conditions of a model, reference and relative degree.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model.
    reference : servofunnel.core.reference.Reference
        ``y_ref``.
    lie : LieStructure
        Output derivatives and relative degree.
    p : numpy.ndarray
        Parameter vector.
    """

    def __init__(self, model: MultibodyModel, reference, lie: LieStructure, p: np.ndarray):
        s = model.sym
        self.model, self.reference, self.lie, self.p = model, reference, lie, p
        self.labels = [(i, j) for i, chain in enumerate(lie.phi) for j in range(len(chain))]
        conds = ca.vertcat(*[phi for chain in lie.phi for phi in chain])
        self.cond_fn = ca.Function("conds", [s.q, s.v, s.p], [conds])
        self.top_fn = ca.Function("top", [s.q, s.v, s.u, s.p], [lie.top, lie.decoupling])
        rest = ca.vertcat(conds, model.f + ca.mtimes(model.B, s.u))
        zz = ca.vertcat(s.q, s.v, s.u)
        self.rest_fn = ca.Function("rest", [zz, s.p], [rest, ca.jacobian(rest, zz)])

    def expected(self, t0: float) -> np.ndarray:
        """``y_ref_i^{(j)}(t0)`` for each condition ``(i, j)``.

        Parameters
        ----------
        t0 : float
            Start time.

        Raises
        ------
        ValueError
            If the reference lacks a derivative the conditions need.
        """
        vals = []
        ref = self.reference
        for i, j in self.labels:
            if j > ref.max_order:
                raise ValueError(
                    f"reference provides derivatives up to order {ref.max_order}, but output "
                    f"{self.model.output_names[i]!r} has relative degree "
                    f"{self.lie.relative_degree[i]} and needs order {j} for consistent initial "
                    "values"
                )
            vals.append(float(np.asarray(ref(t0, order=j)).reshape(-1)[i]))
        return np.array(vals)

    def input_estimate(self, q0: np.ndarray, v0: np.ndarray, t0: float) -> np.ndarray:
        """``u0`` from ``y^{(r)} = a + b u = y_ref^{(r)}(t0)`` (zeros if not available).

        Parameters
        ----------
        q0, v0 : numpy.ndarray
            The initial state.
        t0 : float
            Start time.
        """
        r = self.lie.relative_degree
        m = self.model.m
        if max(r) > self.reference.max_order:
            return np.zeros(m)
        a, b = self.top_fn(q0, v0, np.zeros(m), self.p)
        a = np.asarray(a, dtype=float).reshape(-1)
        b = np.asarray(b, dtype=float).reshape(m, m)
        want = np.array(
            [float(np.asarray(self.reference(t0, order=r[i])).reshape(-1)[i]) for i in range(m)]
        )
        return np.linalg.lstsq(b, want - a, rcond=None)[0]

    def _gauss_newton(
        self, zz: np.ndarray, target: np.ndarray, free: np.ndarray, iters: int = 50
    ) -> tuple[np.ndarray, np.ndarray]:
        zz = zz.copy()
        scale = 1.0 + np.abs(target)
        G = np.full(target.shape, np.inf)
        for _ in range(iters):
            G, JG = self.rest_fn(zz, self.p)
            G = np.asarray(G, dtype=float).reshape(-1) - target
            if not np.all(np.isfinite(G)) or np.all(np.abs(G) <= 1e-12 * scale):
                break
            JG = np.asarray(JG, dtype=float)[:, free]
            zz[free] -= np.linalg.lstsq(JG, G, rcond=None)[0]
        return zz, G

    def solve(self, x0, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Consistent ``(q0, v0, u0)`` at ``t0``: ``x0`` checked, or the rest state.

        Parameters
        ----------
        x0 : tuple (q0, v0) of array_like, or None
            A given initial state, or ``None`` for the consistent rest state.
        t0 : float
            Start time.

        Returns
        -------
        q0, v0, u0 : numpy.ndarray

        Raises
        ------
        ValueError
            If ``x0`` is malformed or not finite.
        InconsistentInitialValues
            If ``x0`` violates a condition, or no rest state is consistent.
        """
        model = self.model
        n, m = model.n, model.m
        expected = self.expected(t0)
        if x0 is None:
            target = np.concatenate([expected, np.zeros(n)])
            zz = np.concatenate([model.q0, np.zeros(n), np.zeros(m)])
            for free in (
                np.r_[np.ones(n), np.zeros(n), np.ones(m)].astype(bool),
                np.ones(2 * n + m, dtype=bool),
            ):
                zz, G = self._gauss_newton(zz, target, free)
                if np.all(np.abs(G) <= 1e-12 * (1.0 + np.abs(target))):
                    return zz[:n].copy(), zz[n : 2 * n].copy(), zz[2 * n :].copy()
                zz = np.concatenate([model.q0, model.v0, np.zeros(m)])
            raise InconsistentInitialValues(
                f"no rest state of model {model.name} is consistent with y_ref and its "
                f"derivatives at t0 = {t0:g} (Gauss-Newton residual "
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
        got = np.asarray(self.cond_fn(q0, v0, self.p), dtype=float).reshape(-1)
        for (i, j), g, e in zip(self.labels, got, expected, strict=True):
            if abs(g - e) > 1e-8 * (1.0 + abs(e)):
                name = model.output_names[i]
                what = (
                    f"servo-constraint h(q0, v0) = y_ref(t0) for output {name!r}"
                    if j == 0
                    else f"derivative condition d^{j}/dt^{j} {name} = y_ref^({j})(t0) "
                    f"(relative degree {self.lie.relative_degree[i]})"
                )
                raise InconsistentInitialValues(
                    f"x0 is inconsistent at t0 = {t0:g}: {what} violated: value {g:.9g}, "
                    f"expected {e:.9g}"
                )
        return q0.copy(), v0.copy(), self.input_estimate(q0, v0, t0)
