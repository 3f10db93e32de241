"""Well-posedness of the servo-constraint problem along the solution.

The relative degree found at the initial point
(:func:`servofunnel.core.feedforward.residual.lie_structure`) must hold at every state the
solve reaches: the lower-order input coefficients must stay zero and the decoupling
matrix non-singular. :class:`WellPosedness` checks one state (online) or a whole solved
trajectory at once (offline, vectorised), and names the time, the state and both relative
degrees in :class:`~servofunnel.core.feedforward.residual.IllPosedOutput`. A state is
ill-posed when

* a lower-order coefficient exceeds ``1e-9`` times ``max(1, max |decoupling|)`` (the
  relative degree dropped),
* the smallest singular value of the decoupling matrix falls below ``singular_tol`` times
  its value at the initial point (near-singular), or
* the determinant changed sign since the previous state (a singularity was crossed
  between two grid points, which the singular-value test can miss on a coarse grid).

Forward integration of the inverse model also needs stable internal dynamics: an output
whose zero dynamics have an eigenvalue with positive real part (non-minimum phase) makes
the forward servo-constraint solve diverge. :func:`check_zero_dynamics` refuses it from
the invariant zeros of the linearisation at the initial point (the finite generalised
eigenvalues of the Rosenbrock pencil ``[[A - s I, B], [C, D]]``, which are the
zero-dynamics eigenvalues wherever a vector relative degree exists).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from servofunnel.core.feedforward.residual import IllPosedOutput, LieStructure
from servofunnel.core.model import ModelError, MultibodyModel

__all__ = ["UnstableZeroDynamics", "WellPosedness", "check_zero_dynamics", "invariant_zeros"]


class UnstableZeroDynamics(ValueError):
    """The output is non-minimum phase: forward inversion would diverge.

    Parameters
    ----------
    message : str
        The message (names the unstable eigenvalues).
    eigenvalues : numpy.ndarray
        All zero-dynamics eigenvalues at the point.

    Attributes
    ----------
    eigenvalues : numpy.ndarray
        As the parameter.
    """

    def __init__(self, message: str, eigenvalues: np.ndarray):
        super().__init__(message)
        self.eigenvalues = eigenvalues


def invariant_zeros(A, B, C, D) -> np.ndarray:
    """Finite invariant zeros of ``(A, B, C, D)`` (square), sorted by real part.

    Parameters
    ----------
    A, B, C, D : array_like
        The state-space matrices (``m`` inputs, ``m`` outputs).

    Returns
    -------
    numpy.ndarray of complex
    """
    A, B, C, D = (np.atleast_2d(np.asarray(X, dtype=float)) for X in (A, B, C, D))
    n, m = A.shape[0], B.shape[1]
    M = np.block([[A, B], [C, D]])
    N = np.zeros((n + m, n + m))
    N[:n, :n] = np.eye(n)
    alpha, beta = scipy.linalg.eigvals(M, N, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-9 * np.maximum(1.0, np.abs(alpha))
    z = alpha[finite] / beta[finite]
    return z[np.lexsort((z.imag, z.real))]


def check_zero_dynamics(model: MultibodyModel, q0, v0, u0, p, tol: float = 1e-9) -> np.ndarray:
    """Refuse an output with unstable zero dynamics at ``(q0, v0, u0)``.

    Parameters
    ----------
    model : MultibodyModel
        The model.
    q0, v0, u0 : numpy.ndarray
        The point of the linearisation.
    p : numpy.ndarray
        Parameter vector.
    tol : float
        An eigenvalue with ``Re > tol * max(1, |lambda|)`` counts as unstable.

    Returns
    -------
    numpy.ndarray
        The zero-dynamics eigenvalues (when none is unstable).

    Raises
    ------
    UnstableZeroDynamics
        Naming the unstable eigenvalues and the way out.
    """
    lin = model.linearize(q0, v0, u0, p)
    z = invariant_zeros(lin.A, lin.B, lin.C, lin.D)
    bad = z[z.real > tol * np.maximum(1.0, np.abs(z))]
    if bad.size:
        raise UnstableZeroDynamics(
            f"output {list(model.output_names)} of model {model.name} is non-minimum phase at "
            f"the initial point: unstable zero-dynamics eigenvalue(s) "
            f"{[complex(round(b.real, 6), round(b.imag, 6)) for b in bad]} (all: "
            f"{[complex(round(e.real, 6), round(e.imag, 6)) for e in z]}); the forward "
            "servo-constraint solve would diverge. Use a stable inversion (a boundary value "
            "problem with pre-actuation), or a minimum-phase output; "
            "unstable_zero_dynamics='allow' overrides",
            z,
        )
    return z


class WellPosedness:
    """Checks of the relative degree at the states of a solve.

    Parameters
    ----------
    model : MultibodyModel
        The nominal model.
    lie : LieStructure
        Its output derivatives and relative degree at the initial point.
    p : numpy.ndarray
        Parameter vector.
    q0, v0 : numpy.ndarray
        The initial state (the scale of the singularity test).
    singular_tol : float
        Relative threshold of the near-singularity test, in ``(0, 1)``.

    Attributes
    ----------
    det0 : float
        ``det`` of the decoupling matrix at the initial state (the first "previous" value).
    """

    def __init__(
        self,
        model: MultibodyModel,
        lie: LieStructure,
        p: np.ndarray,
        q0: np.ndarray,
        v0: np.ndarray,
        singular_tol: float,
    ):
        self.model, self.lie, self.p, self.singular_tol = model, lie, p, singular_tol
        D0, _ = lie.check(q0, v0, p)
        D0 = np.atleast_2d(np.asarray(D0, dtype=float))
        self.sigma0 = float(np.linalg.svd(D0, compute_uv=False)[-1])
        self.det0 = float(np.linalg.det(D0))

    def reason(self, D: np.ndarray, low: np.ndarray, det_prev: float) -> str | None:
        """Why the relative degree fails for ``D`` and ``low``, or ``None``.

        Parameters
        ----------
        D : numpy.ndarray, shape (m, m)
            Decoupling matrix at the state.
        low : numpy.ndarray
            Lower-order input coefficients at the state.
        det_prev : float
            ``det`` of the decoupling matrix at the previous state.
        """
        if not (np.all(np.isfinite(D)) and np.all(np.isfinite(low))):
            return "the decoupling matrix is not finite"
        scale = max(1.0, float(np.max(np.abs(D), initial=0.0)))
        if low.size and not np.max(np.abs(low)) <= 1e-9 * scale:
            return (
                f"a lower-order input coefficient is non-zero ({np.max(np.abs(low)):.3g}): "
                "the relative degree dropped"
            )
        smin = float(np.linalg.svd(D, compute_uv=False)[-1])
        if not smin > self.singular_tol * self.sigma0:
            return (
                f"the decoupling matrix is near-singular (smallest singular value {smin:.3g}, "
                f"{self.sigma0:.3g} at t0; singular_tol = {self.singular_tol:g})"
            )
        if np.sign(np.linalg.det(D)) != np.sign(det_prev):
            return (
                "the decoupling matrix changed the sign of its determinant since the previous "
                "step: it was singular in between"
            )
        return None

    def check_state(
        self, q: np.ndarray, v: np.ndarray, det_prev: float
    ) -> tuple[str | None, float]:
        """:meth:`reason` at ``(q, v)``, and the determinant there (the next ``det_prev``).

        Parameters
        ----------
        q, v : numpy.ndarray
            The state.
        det_prev : float
            ``det`` of the decoupling matrix at the previous state.
        """
        D, low = self.lie.check(q, v, self.p)
        D = np.atleast_2d(np.asarray(D, dtype=float))
        low = np.asarray(low, dtype=float).reshape(-1)
        why = self.reason(D, low, det_prev)
        return why, float(np.linalg.det(D)) if np.all(np.isfinite(D)) else det_prev

    def check_trajectory(
        self, X: np.ndarray, done: int, t0: float, dt: float, raise_first: bool
    ) -> np.ndarray:
        """Check the states ``X[:done]`` (row ``k``: the state at ``t0 + (k + 1) dt``).

        Parameters
        ----------
        X : numpy.ndarray, shape (K, 2 n)
            ``(q, v)`` per row.
        done : int
            Number of rows to check.
        t0, dt : float
            Start time and step (for the reported time).
        raise_first : bool
            Raise :class:`IllPosedOutput` at the first bad state instead of flagging.

        Returns
        -------
        numpy.ndarray of bool, shape (K,)
            Whether each state is well posed (unchecked rows: ``True``).
        """
        ok = np.ones(X.shape[0], dtype=bool)
        if not self.lie.state_dependent or done == 0:
            return ok
        n, m = self.model.n, self.model.m
        fn = self.lie.check.map(done)
        D, low = fn(X[:done, :n].T, X[:done, n : 2 * n].T, np.tile(self.p[:, None], done))
        D = np.asarray(D, dtype=float).reshape(m, m, done, order="F")
        low = np.asarray(low, dtype=float).reshape(-1, done, order="F")
        det_prev = self.det0
        for k in range(done):
            Dk = D[:, :, k]
            why = self.reason(Dk, low[:, k], det_prev)
            if np.all(np.isfinite(Dk)):
                det_prev = float(np.linalg.det(Dk))
            if why is not None:
                ok[k] = False
                if raise_first:
                    raise self.error(t0 + (k + 1) * dt, X[k, :n], X[k, n : 2 * n], why, t0)
        return ok

    def error(self, t: float, q, v, why: str, t0: float) -> IllPosedOutput:
        """The exception for an ill-posed state (both relative degrees named).

        Parameters
        ----------
        t : float
            Time of the state.
        q, v : array_like
            The state.
        why : str
            The reason (:meth:`reason`).
        t0 : float
            The start time (where the solver's relative degree was found).
        """
        try:
            here = self.model.relative_degree(q, v, self.p)
        except ModelError:
            here = ()
        degree = self.lie.relative_degree
        return IllPosedOutput(
            f"servo-constraint problem of model {self.model.name} is ill-posed at t = {t:.9g} s "
            f"(q = {np.asarray(q).tolist()}, v = {np.asarray(v).tolist()}): {why}; relative "
            f"degree {degree} at t0 = {t0:g}, {here or 'undefined'} here",
            t=t,
            q=q,
            v=v,
            degree=degree,
            degree_here=here,
        )
