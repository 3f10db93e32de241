"""The offline solution of the servo-constraint DAE on a grid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FeedforwardTrajectory", "step_doubling"]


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
    formulation : str
        ``"direct"`` or ``"projected"`` (see :mod:`servofunnel.core.feedforward.residual`).
    error_estimate : numpy.ndarray, shape (N+1, m), or None
        Step-doubling (Richardson) estimate of ``|u[k] - u_exact(t_{k+1})|``: the
        difference to a solve with step ``2 dt`` at the common instants, divided by
        ``2^p - 1`` (``p`` the method's order), held over the two fine steps of each
        coarse step; ``None`` if not requested.
    error_estimate_max : float
        ``max`` of :attr:`error_estimate` (NaN if not requested).
    estimate_exceeds : bool
        Whether :attr:`error_estimate_max` exceeds the solver's ``error_tol``.
    well_posed : numpy.ndarray of bool, shape (N+1,)
        Whether the relative degree held at the state reached by step ``k`` (always true
        unless ``on_ill_posed="flag"``).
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
    formulation: str = "direct"
    error_estimate: np.ndarray | None = None
    error_estimate_max: float = float("nan")
    estimate_exceeds: bool = False
    well_posed: np.ndarray | None = None


def step_doubling(
    u: np.ndarray, u_coarse: np.ndarray, ok: np.ndarray, order: int
) -> tuple[np.ndarray, float]:
    """Richardson estimate of the input error from a solve with twice the step.

    Parameters
    ----------
    u : numpy.ndarray, shape (K, m)
        Fine solution: ``u[k]`` approximates the input at ``t0 + (k + 1) dt``.
    u_coarse : numpy.ndarray, shape (J, m)
        Coarse solution (step ``2 dt``): ``u_coarse[j]`` approximates it at
        ``t0 + (j + 1) 2 dt``, i.e. at the instant of ``u[2 j + 1]``.
    ok : numpy.ndarray of bool, shape (J,)
        Which coarse steps converged (the others give NaN).
    order : int
        The method's order ``p``: the estimate is ``|u - u_coarse| / (2^p - 1)``.

    Returns
    -------
    estimate : numpy.ndarray, shape (K, m)
        Held over both fine steps of each coarse step (the last value beyond).
    maximum : float
        Its maximum over the finite entries (NaN if none).
    """
    done = u_coarse.shape[0]
    diff = np.abs(u[1 : 2 * done : 2] - u_coarse) / (2.0**order - 1.0)
    diff[~ok] = np.nan
    est = np.full(u.shape, np.nan)
    est[0 : 2 * done : 2] = diff
    est[1 : 2 * done : 2] = diff
    est[2 * done :] = diff[-1] if done else np.nan
    return est, float(np.nanmax(est)) if np.any(np.isfinite(est)) else float("nan")
