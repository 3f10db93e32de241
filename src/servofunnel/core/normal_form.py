"""Byrnes–Isidori normal form of linear systems, zero dynamics, exact inversion.

For a linear system ``x' = A x + B u``, ``y = C x`` with ``m`` inputs and outputs and a
uniform (vector) relative degree ``r`` — ``C A^k B = 0`` for ``k < r - 1`` and the
high-frequency gain ``Gamma = C A^{r-1} B`` invertible — the coordinates

.. math::

    \\xi = (y, y', \\dots, y^{(r-1)}) = (C, CA, \\dots, CA^{r-1})\\, x, \\qquad \\eta = N x,
    \\qquad N B = 0,

turn the system into

.. math::

    y^{(r)} = R\\,\\xi + S\\,\\eta + \\Gamma u, \\qquad \\eta' = Q\\,\\eta + P\\,\\xi .

For ``r = 1``: ``y' = R y + S eta + Gamma u``, ``eta' = Q eta + P y``.
``eta' = Q eta`` (the output held at zero) are the zero dynamics; the eigenvalues of
``Q`` are the invariant zeros of ``(A, B, C)``. With all of them in the open left half
plane the system is minimum phase, and the servo-constraint (inverse-model) feedforward
may be integrated forward in time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

from servofunnel.core.linear import LinearSystem
from servofunnel.errors import ModelError

__all__ = [
    "ExactInverse",
    "NormalForm",
    "NormalFormError",
    "byrnes_isidori",
    "uniform_relative_degree",
]

Verdict = Literal["minimum phase", "non-minimum phase", "critical"]


class NormalFormError(ModelError):
    """The system has no (uniform) relative degree, or a basis is unsuitable."""


def uniform_relative_degree(sys: LinearSystem, tol: float = 1e-10) -> int:
    """The uniform relative degree ``r`` of a square linear system.

    Parameters
    ----------
    sys : LinearSystem
        With as many outputs as inputs and ``D = 0``.
    tol : float
        Relative threshold for ``C A^k B`` to count as zero (relative to
        ``max(1, |A|^k) |B| |C|``) and for the invertibility of ``Gamma`` (reciprocal
        condition number).

    Returns
    -------
    int
        ``r`` with ``C A^k B = 0`` for ``k < r - 1`` and ``C A^{r-1} B`` invertible.

    Raises
    ------
    NormalFormError
        If the system is not square, has feedthrough, the outputs have different
        relative degrees, or the high-frequency gain is singular.
    """
    if sys.m != sys.n_out:
        raise NormalFormError(
            f"normal form needs as many outputs as inputs, got {sys.n_out} outputs and "
            f"{sys.m} inputs"
        )
    if np.any(sys.D != 0):
        raise NormalFormError("normal form needs D = 0 (no direct feedthrough)")
    a = max(1.0, float(np.linalg.norm(sys.A, 2)))
    bc = max(float(np.linalg.norm(sys.B, 2) * np.linalg.norm(sys.C, 2)), np.finfo(float).tiny)
    CAk = sys.C.copy()
    for k in range(sys.n):
        G = CAk @ sys.B
        nz = np.max(np.abs(G), axis=1) > tol * bc * a**k
        if np.any(nz):
            if not np.all(nz):
                raise NormalFormError(
                    "outputs have different relative degrees ("
                    + ", ".join(
                        f"{name}: {'' if z else '> '}{k + 1}"
                        for name, z in zip(sys.output_names, nz)
                    )
                    + "); a uniform relative degree is required"
                )
            rc = 1.0 / np.linalg.cond(G) if G.size else 0.0
            if rc < tol:
                raise NormalFormError(
                    f"the high-frequency gain C A^{k} B is singular (reciprocal condition "
                    f"number {rc:.3g}); no vector relative degree"
                )
            return k + 1
        CAk = CAk @ sys.A
    raise NormalFormError(f"no output depends on the input within {sys.n} derivatives")


@dataclass(frozen=True, eq=False)
class ExactInverse:
    """The exact input that makes the linear system's output follow ``y_ref``.

    Attributes
    ----------
    t : numpy.ndarray, shape (N,)
        Time grid.
    u : numpy.ndarray, shape (N, m)
        Input.
    eta : numpy.ndarray, shape (N, n - r m)
        Internal state.
    x : numpy.ndarray, shape (N, n)
        State of the original system, ``x = T^{-1} [xi_ref; eta]``.
    """

    t: np.ndarray
    u: np.ndarray
    eta: np.ndarray
    x: np.ndarray


@dataclass(frozen=True, eq=False)
class NormalForm:
    """Byrnes–Isidori normal form of a linear system with uniform relative degree ``r``.

    ``y^{(r)} = R xi + S eta + Gamma u``, ``eta' = Q eta + P xi``, with
    ``xi = (y, ..., y^{(r-1)}) = Xi x`` (output-derivative chain, block-major) and
    ``eta = N x``; ``T = [Xi; N]``.

    Attributes
    ----------
    R : numpy.ndarray, shape (m, r m)
    S : numpy.ndarray, shape (m, n - r m)
    Q : numpy.ndarray, shape (n - r m, n - r m)
    P : numpy.ndarray, shape (n - r m, r m)
    Gamma : numpy.ndarray, shape (m, m)
        High-frequency gain ``C A^{r-1} B``.
    N : numpy.ndarray, shape (n - r m, n)
        Internal-state map, ``N B = 0``.
    Xi : numpy.ndarray, shape (r m, n)
        Output-derivative map ``(C; CA; ...; CA^{r-1})``.
    r : int
        Relative degree.
    tol : float
        Tolerance for the verdict (an eigenvalue with ``|Re| <= tol * max(1, |lambda|)``
        is on the imaginary axis).
    rigid_modes : numpy.ndarray, shape (n, k)
        Orthonormal columns spanning the rigid-body modes the output does not see,
        ``ker A ∩ ker C`` (e.g. the common rotation of a free drive train with a
        velocity output): each adds a zero-dynamics eigenvalue 0, which makes the verdict
        ``'critical'`` although :meth:`LinearSystem.reduce
        <servofunnel.core.linear.LinearSystem.reduce>` removes it exactly.
    """

    R: np.ndarray
    S: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    Gamma: np.ndarray
    N: np.ndarray
    Xi: np.ndarray
    r: int
    tol: float = 1e-9
    rigid_modes: np.ndarray | None = None

    @property
    def m(self) -> int:
        """Number of inputs and outputs."""
        return self.Gamma.shape[0]

    @property
    def T(self) -> np.ndarray:
        """The coordinate change ``[xi; eta] = T x``."""
        return np.vstack([self.Xi, self.N])

    @property
    def T_inv(self) -> np.ndarray:
        """``x = T^{-1} [xi; eta]``."""
        return np.linalg.inv(self.T)

    @property
    def zero_dynamics_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``Q`` (the invariant zeros), sorted by real, then imaginary part."""
        if self.Q.size == 0:
            return np.zeros(0, dtype=complex)
        ev = np.linalg.eigvals(self.Q).astype(complex)
        return ev[np.lexsort((ev.imag, ev.real))]

    @property
    def minimum_phase(self) -> Verdict:
        """``'minimum phase'`` (all ``Re < 0``), ``'non-minimum phase'`` (some ``Re > 0``)
        or ``'critical'`` (none positive, some on the imaginary axis, within ``tol``)."""
        return _verdict(self.zero_dynamics_eigenvalues, self.tol)

    @property
    def reduced_minimum_phase(self) -> Verdict:
        """The verdict of the zero dynamics without the :attr:`rigid_modes`.

        One eigenvalue 0 per rigid-body mode is removed from
        :attr:`zero_dynamics_eigenvalues`; this is the verdict of the system reduced by
        :meth:`reduction` (the reduction is exact).
        """
        ev = list(self.zero_dynamics_eigenvalues)
        for _ in range(0 if self.rigid_modes is None else self.rigid_modes.shape[1]):
            if ev:
                ev.pop(int(np.argmin(np.abs(ev))))
        return _verdict(np.asarray(ev, dtype=complex), self.tol)

    def reduction(self) -> np.ndarray:
        """A map ``W`` (orthonormal rows) onto coordinates without the rigid-body modes.

        ``sys.reduce(W)`` is exact (``ker W`` is the span of :attr:`rigid_modes`, which is
        ``A``-invariant and unseen by ``C``). For a drive train, the shaft twists
        ``phi_i - phi_{i+1}`` with the velocities span the same coordinates and may be
        passed instead.

        Returns
        -------
        numpy.ndarray, shape (n - k, n)
        """
        n = self.Xi.shape[1]
        if self.rigid_modes is None or self.rigid_modes.shape[1] == 0:
            return np.eye(n)
        return scipy.linalg.null_space(self.rigid_modes.T).T

    @property
    def verdict(self) -> str:
        """The verdict in words, with the hint to ``reduce()`` when rigid-body modes decide it."""
        v = self.minimum_phase
        k = 0 if self.rigid_modes is None else self.rigid_modes.shape[1]
        if v != "critical" or k == 0:
            return v
        red = self.reduced_minimum_phase
        return (
            f"critical, because of {k} rigid-body mode(s) the output does not see (zero "
            f"eigenvalue(s) of the zero dynamics, e.g. a common rotation of a free chain); "
            f"reduced: {red}. Reduce the model to coordinates without them, e.g. the shaft "
            "twists and velocities: sys.reduce(W) with W = normal_form.reduction()"
        )

    @property
    def is_minimum_phase(self) -> bool:
        """True if every zero-dynamics eigenvalue has a negative real part."""
        return self.minimum_phase == "minimum phase"

    def coordinates(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(xi, eta)`` for a state ``x``, i.e. ``[xi; eta] = T x``.

        Parameters
        ----------
        x : array_like, shape (n,) or (N, n)
            State of the original system (a single state or a stack of ``N`` states).

        Returns
        -------
        xi : numpy.ndarray, shape (r m,) or (N, r m)
            Output-derivative coordinates ``Xi x``.
        eta : numpy.ndarray, shape (n - r m,) or (N, n - r m)
            Internal-state coordinates ``N x``.
        """
        x = np.asarray(x, dtype=float)
        z = x @ self.T.T
        k = self.Xi.shape[0]
        return z[..., :k], z[..., k:]

    def state(self, xi, eta) -> np.ndarray:
        """Return ``x = T^{-1} [xi; eta]``, the inverse of :meth:`coordinates`.

        Parameters
        ----------
        xi : array_like, shape (r m,) or (N, r m)
            Output-derivative coordinates ``(y, ..., y^{(r-1)})``, block-major.
        eta : array_like, shape (n - r m,) or (N, n - r m)
            Internal-state coordinates; stacked like ``xi`` (same leading shape).

        Returns
        -------
        numpy.ndarray, shape (n,) or (N, n)
            State of the original system.
        """
        z = np.concatenate([np.asarray(xi, dtype=float), np.asarray(eta, dtype=float)], axis=-1)
        return z @ self.T_inv.T

    def exact_inverse(
        self,
        t,
        yref: Callable[[float], float | np.ndarray],
        yref_dot: Callable[[float], float | np.ndarray]
        | Sequence[Callable[[float], float | np.ndarray]],
        eta0=None,
        *,
        rtol: float = 1e-11,
        atol: float = 1e-13,
    ) -> ExactInverse:
        """Exact feedforward for a reference output (the reference solution for tests).

        For ``r = 1``: ``u(t) = Gamma^{-1} (y_ref'(t) - R y_ref(t) - S eta(t))`` with
        ``eta' = Q eta + P y_ref(t)``, ``eta(t[0]) = eta0``; in general
        ``u = Gamma^{-1} (y_ref^{(r)} - R xi_ref - S eta)``, ``eta' = Q eta + P xi_ref``
        with ``xi_ref = (y_ref, ..., y_ref^{(r-1)})``. The internal dynamics are
        integrated by :func:`scipy.integrate.solve_ivp` (DOP853, ``rtol`` 1e-11 by
        default) and evaluated at the grid points; the result is exact up to that
        integration error. Started from ``x(t[0]) = state(xi_ref(t[0]), eta0)``, the
        system driven by ``u`` has ``y == y_ref`` (for non-minimum-phase zero dynamics
        this forward integration diverges; use stable inversion instead).

        Accuracy: for the torsional oscillator on the paper's 15 s reference sampled at
        2 kHz, ``u`` agrees with an ``rtol = 1e-13`` solution to 2e-9 N m (peak
        ``u`` 1.01 N m); the output part of ``x`` is ``y_ref`` itself (exact).

        Parameters
        ----------
        t : array_like, shape (N,)
            Strictly increasing time grid; ``t[0]`` is the initial time.
        yref : callable
            ``yref(t) -> (m,)`` (or a scalar for ``m = 1``). Callables that also accept
            the whole grid (returning shape (N,) or (N, m)) are evaluated on it in one
            call; the integrator calls them with scalar times.
        yref_dot : callable or sequence of callables
            For ``r = 1`` the derivative ``y_ref'``; for ``r > 1`` the ``r`` callables
            ``[y_ref', y_ref'', ..., y_ref^{(r)}]``.
        eta0 : array_like, shape (n - r m,), optional
            Initial internal state (default zeros); from a state ``x0``:
            ``coordinates(x0)[1]``.
        rtol, atol : float
            Tolerances of the integration.

        Returns
        -------
        ExactInverse

        Raises
        ------
        NormalFormError
            If the grid is not strictly increasing, ``eta0`` has the wrong length, the
            number of derivative callables is not ``r``, or the integration fails.
        """
        t = np.asarray(t, dtype=float).reshape(-1)
        if t.size < 1 or np.any(np.diff(t) <= 0):
            raise NormalFormError("t must be a non-empty, strictly increasing grid")
        derivs = [yref_dot] if callable(yref_dot) else list(yref_dot)
        if len(derivs) != self.r or not all(callable(d) for d in derivs):
            raise NormalFormError(
                f"yref_dot must be {'a callable' if self.r == 1 else f'{self.r} callables'} "
                f"(the derivatives of y_ref up to order r = {self.r}), got {len(derivs)}"
            )
        fns = [yref, *derivs]
        m = self.m
        k = self.Q.shape[0]

        def ev(fn, s: float) -> np.ndarray:
            val = np.asarray(fn(s), dtype=float).reshape(-1)
            if val.shape != (m,):
                raise NormalFormError(f"reference callables must return {m} values, got {val.size}")
            return val

        def xi_of(s: float) -> np.ndarray:
            return np.concatenate([ev(fn, s) for fn in fns[: self.r]])

        eta0 = np.zeros(k) if eta0 is None else np.asarray(eta0, dtype=float).reshape(-1)
        if eta0.shape != (k,):
            raise NormalFormError(f"eta0 must have {k} entries, got {eta0.size}")
        if k == 0 or t.size == 1:
            eta = np.tile(eta0, (t.size, 1))
        else:
            Q, P = self.Q, self.P
            sol = solve_ivp(
                lambda s, e: Q @ e + P @ xi_of(s),
                (t[0], t[-1]),
                eta0,
                method="DOP853",
                t_eval=t,
                rtol=rtol,
                atol=atol,
            )
            if not sol.success:
                raise NormalFormError(f"integration of the internal dynamics failed: {sol.message}")
            eta = sol.y.T
        grid = [_on_grid(fn, t, m) for fn in fns]
        for j, g in enumerate(grid):
            if g is None:
                grid[j] = np.array([ev(fns[j], s) for s in t]).reshape(t.size, m)
        xi = np.hstack(grid[: self.r])
        yr = grid[self.r]
        rhs = yr - xi @ self.R.T - eta @ self.S.T
        u = np.linalg.solve(self.Gamma, rhs.T).T
        return ExactInverse(t=t, u=u, eta=eta, x=self.state(xi, eta))


def _on_grid(fn: Callable, t: np.ndarray, m: int) -> np.ndarray | None:
    """``fn`` evaluated on the whole grid if it is vectorised, shape (N, m); else None."""
    try:
        val = np.asarray(fn(t), dtype=float)
    except (TypeError, ValueError):
        return None
    if val.shape == (t.size, m):
        return val
    if m == 1 and val.shape == (t.size,):
        return val.reshape(-1, 1)
    return None


def _null_rows(X: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal rows spanning ``{w : w X = 0}``."""
    if X.shape[1] == 0:
        return np.eye(X.shape[0])
    return scipy.linalg.null_space(X.T, rcond=tol).T


def byrnes_isidori(sys: LinearSystem, basis=None, tol: float = 1e-10) -> NormalForm:
    """Byrnes–Isidori normal form of a square linear system with uniform relative degree.

    Parameters
    ----------
    sys : LinearSystem
        ``x' = A x + B u``, ``y = C x`` with ``m`` inputs and outputs.
    basis : array_like, shape (n - r m, n), optional
        The internal-state map ``N`` (``eta = N x``): must satisfy ``N B = 0`` and make
        ``T = [C; CA; ...; CA^{r-1}; N]`` invertible. Default: orthonormal rows spanning
        the part of the left kernel of ``B`` orthogonal to ``C, ..., C A^{r-2}``.
    tol : float
        Relative tolerance of the rank and ``N B = 0`` checks.

    Returns
    -------
    NormalForm

    Raises
    ------
    NormalFormError
        If the relative degree is not uniform (see :func:`uniform_relative_degree`),
        ``basis`` has the wrong shape, violates ``N B = 0`` or leaves ``T`` singular.
    """
    r = uniform_relative_degree(sys, tol=tol)
    A, B, C = sys.A, sys.B, sys.C
    n, m = sys.n, sys.m
    blocks = [C]
    for _ in range(r - 1):
        blocks.append(blocks[-1] @ A)
    Xi = np.vstack(blocks)
    k = n - r * m
    if basis is None:
        L = _null_rows(B, tol)  # rows w with w B = 0, orthonormal
        inner = Xi[: (r - 1) * m] @ L.T  # coordinates of C..CA^{r-2} in that basis
        K = _null_rows(inner.T, tol) if inner.size else np.eye(L.shape[0])
        N = K @ L
        if N.shape[0] != k:
            raise NormalFormError(
                f"cannot build the internal-state map: expected {k} rows, found {N.shape[0]} "
                f"(is B of full column rank?)"
            )
    else:
        N = np.atleast_2d(np.asarray(basis, dtype=float))
        if k == 0 and N.size == 0:
            N = np.zeros((0, n))
        if N.shape != (k, n):
            raise NormalFormError(f"basis must have shape ({k}, {n}) (n - r m, n), got {N.shape}")
        nb = np.max(np.abs(N @ B), initial=0.0)
        scale = max(np.finfo(float).tiny, float(np.linalg.norm(N, 2) * np.linalg.norm(B, 2)))
        if nb > tol * scale:
            raise NormalFormError(f"basis must satisfy N B = 0, got max |N B| = {nb:.3g}")
    T = np.vstack([Xi, N])
    rc = 1.0 / np.linalg.cond(T)
    if not rc > tol:
        raise NormalFormError(
            f"T = [C; ...; C A^(r-1); N] is singular (reciprocal condition number {rc:.3g}); "
            f"the rows of basis must complement the output derivatives"
        )
    Ti = np.linalg.inv(T)
    Txi, Teta = Ti[:, : r * m], Ti[:, r * m :]
    CAr = blocks[-1] @ A
    Gamma = blocks[-1] @ B
    NA = N @ A
    return NormalForm(
        R=CAr @ Txi,
        S=CAr @ Teta,
        Q=NA @ Teta,
        P=NA @ Txi,
        Gamma=Gamma,
        N=N,
        Xi=Xi,
        r=r,
        rigid_modes=_rigid_modes(A, C, tol),
    )


def _verdict(ev: np.ndarray, tol: float) -> Verdict:
    margin = tol * np.maximum(1.0, np.abs(ev))
    if np.any(ev.real > margin):
        return "non-minimum phase"
    if np.any(np.abs(ev.real) <= margin):
        return "critical"
    return "minimum phase"


def _rigid_modes(A: np.ndarray, C: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal basis of ``ker A ∩ ker C`` (modes at rest that the output does not see)."""
    scale = max(1.0, float(np.max(np.abs(A), initial=0.0)), float(np.max(np.abs(C), initial=0.0)))
    return scipy.linalg.null_space(np.vstack([A, C]) / scale, rcond=max(tol, 1e-12))
