"""Linear time-invariant systems ``x' = A x + B u``, ``y = C x + D u``.

What :meth:`servofunnel.core.model.MultibodyModel.linearize` returns and
:mod:`servofunnel.core.normal_form` analyses: validated matrices with signal names, the
eigenvalues, an exact reduction onto coordinates that drop an unobserved invariant
subspace (a rigid-body mode), and the conversion to python-control.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from servofunnel.errors import ModelError

__all__ = ["LinearSystem"]


def _names(names: Sequence[str] | None, k: int, prefix: str, label: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i}" for i in range(k))
    out = tuple(str(s) for s in names)
    if len(out) != k:
        raise ModelError(f"{label} must have {k} entries, got {len(out)}")
    return out


@dataclass(frozen=True, eq=False)
class LinearSystem:
    """A linear time-invariant system ``x' = A x + B u``, ``y = C x + D u``.

    Parameters
    ----------
    A : array_like, shape (n, n)
        System matrix.
    B : array_like, shape (n, m)
        Input matrix.
    C : array_like, shape (p, n)
        Output matrix.
    D : array_like, shape (p, m), optional
        Feedthrough (default zeros).
    state_names, input_names, output_names : sequence of str, optional
        Signal names (default ``x0, x1, ...``, ``u0, ...``, ``y0, ...``).

    Raises
    ------
    ModelError
        If a matrix has the wrong shape or non-finite entries, or a name list has the
        wrong length.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None
    state_names: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    output_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ModelError(f"A must be square, got shape {A.shape}")
        B = np.asarray(self.B, dtype=float)
        B = B.reshape(n, -1) if B.ndim < 2 else B
        C = np.asarray(self.C, dtype=float)
        C = C.reshape(-1, n) if C.ndim < 2 else C
        if B.shape[0] != n:
            raise ModelError(f"B must have {n} rows (the number of states), got shape {B.shape}")
        if C.shape[1] != n:
            raise ModelError(f"C must have {n} columns (the number of states), got shape {C.shape}")
        m, p = B.shape[1], C.shape[0]
        D = np.zeros((p, m)) if self.D is None else np.asarray(self.D, dtype=float).reshape(p, m)
        for label, X in (("A", A), ("B", B), ("C", C), ("D", D)):
            if not np.all(np.isfinite(X)):
                raise ModelError(f"{label} must have finite entries")
            X.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "state_names", _names(self.state_names, n, "x", "state_names"))
        object.__setattr__(self, "input_names", _names(self.input_names, m, "u", "input_names"))
        object.__setattr__(self, "output_names", _names(self.output_names, p, "y", "output_names"))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def n_out(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``A``, sorted by real part, then imaginary part."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.lexsort((ev.imag, ev.real))]

    def to_statespace(self) -> Any:
        """Return the system as a :class:`control.StateSpace` (python-control).

        Raises
        ------
        ImportError
            If python-control is not installed.
        """
        try:
            import control
        except ImportError as exc:
            raise ImportError(
                "LinearSystem.to_statespace() needs python-control; install it with "
                "`pip install control` (or the extra `servofunnel[control]`)"
            ) from exc
        return control.ss(
            self.A,
            self.B,
            self.C,
            self.D,
            states=list(self.state_names),
            inputs=list(self.input_names),
            outputs=list(self.output_names),
        )

    def reduce(
        self, W, state_names: Sequence[str] | None = None, tol: float = 1e-9
    ) -> LinearSystem:
        """Restrict the system to the coordinates ``z = W x``.

        Exact when the kernel of ``W`` is invariant under ``A`` and lies in the kernel of
        ``C`` (e.g. a rigid-body mode of a free chain that the output does not see):
        then ``z' = W A V z + W B u``, ``y = C V z + D u`` for any right inverse ``V`` of
        ``W``; the Moore-Penrose inverse is used.

        Parameters
        ----------
        W : array_like, shape (k, n)
            Full-row-rank map from the states to the reduced coordinates.
        state_names : sequence of str, optional
            Names of the reduced coordinates.
        tol : float
            Relative tolerance of the invariance checks.

        Raises
        ------
        ModelError
            If ``W`` has the wrong shape or rank, or its kernel is not ``A``-invariant or
            not in the kernel of ``C``.
        """
        W = np.atleast_2d(np.asarray(W, dtype=float))
        if W.ndim != 2 or W.shape[1] != self.n or W.shape[0] > self.n:
            raise ModelError(f"W must have shape (k, {self.n}) with k <= {self.n}, got {W.shape}")
        if np.linalg.matrix_rank(W) != W.shape[0]:
            raise ModelError("W must have full row rank")
        V = np.linalg.pinv(W)
        K = np.eye(self.n) - V @ W  # projector onto ker W
        scale = max(1.0, float(np.max(np.abs(self.A))))
        if np.max(np.abs(W @ self.A @ K), initial=0.0) > tol * scale:
            raise ModelError(
                "reduce: the kernel of W is not invariant under A (reduction not exact)"
            )
        cscale = max(1.0, float(np.max(np.abs(self.C), initial=0.0)))
        if np.max(np.abs(self.C @ K), initial=0.0) > tol * cscale:
            raise ModelError("reduce: the output C sees the kernel of W (reduction not exact)")
        A = W @ self.A @ V
        A[np.abs(A) < 1e-14 * scale] = 0.0
        C = self.C @ V
        C[np.abs(C) < 1e-14 * cscale] = 0.0
        return LinearSystem(
            A,
            W @ self.B,
            C,
            self.D,
            state_names=state_names,
            input_names=self.input_names,
            output_names=self.output_names,
        )
