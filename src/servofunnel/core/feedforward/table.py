"""Lookup table over an offline feedforward solution (how the paper ran at 2 kHz).

A :class:`~servofunnel.core.feedforward.trajectory.FeedforwardTrajectory` stores ``u[k]``, the input
held over ``[t_k, t_{k+1})``; the scheme computes it as ``u_{k+1}``, the approximation of
the continuous inverse-model input at ``t_{k+1}``. :class:`FeedforwardTable` reads it at
arbitrary times:

``"hold"``
    ``u(t) = u[k]`` for ``t`` in ``[t_k, t_{k+1})``. At the solver's own rate this is
    exactly the online feedforward. At a finer rate (``dt / L``) it repeats each value
    ``L`` times: the plant receives the same piecewise-constant input as with the coarse
    online feedforward, i.e. the input that brings the nominal model onto ``y_ref`` at
    the coarse instants ``t_k`` (not in between).
``"linear"``
    Piecewise-linear interpolation through the points ``(t_{k+1}, u[k])`` (each value at
    the time it approximates), constant ``u[0]`` on ``[t_0, t_1]``. At a finer rate this
    is a smoother, ``O(dt)``-closer approximation of the continuous inverse input; it is
    not the input the discrete scheme was solved for.

Times outside ``[t_0, t_N + dt]`` (the span the table covers) raise ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np

from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory

__all__ = ["FeedforwardTable", "feedforward_on_grid"]


class FeedforwardTable:
    """Vectorised lookup of an offline feedforward trajectory.

    Parameters
    ----------
    trajectory : FeedforwardTrajectory
        The offline solution (:meth:`ServoConstraintFeedforward.solve`).
    interpolation : {"hold", "linear"}
        Read-out rule (module docstring).

    Raises
    ------
    ValueError
        If ``interpolation`` is not one of the two rules or the trajectory is empty.
    """

    def __init__(self, trajectory: FeedforwardTrajectory, interpolation: str = "hold"):
        if interpolation not in ("hold", "linear"):
            raise ValueError(f"interpolation must be 'hold' or 'linear', got {interpolation!r}")
        if trajectory.t.size == 0:
            raise ValueError("trajectory must have at least one grid point")
        self.trajectory = trajectory
        self.interpolation = interpolation
        self.dt = float(trajectory.dt)
        self.t0 = float(trajectory.t[0])
        self.t_end = float(trajectory.t[-1]) + self.dt
        # an own read-only copy: the scalar read-out returns views of its rows
        self._u = np.array(trajectory.u, dtype=float)
        self._u.setflags(write=False)
        self.m = self._u.shape[1]

    def __call__(self, t) -> np.ndarray:
        """Return the feedforward input at ``t``.

        Parameters
        ----------
        t : float or array_like of shape (N,)
            Times in ``[t_0, t_N + dt]``.

        Returns
        -------
        numpy.ndarray
            Shape ``(m,)`` for scalar ``t``, ``(N, m)`` for an array.

        Raises
        ------
        ValueError
            If a time lies outside the table's span or is not finite.
        """
        if isinstance(t, float):
            return self._at(t)
        ta = np.asarray(t, dtype=float)
        scalar = ta.ndim == 0
        ta = ta.reshape(-1)
        slack = 1e-9 * self.dt
        if ta.size and (
            not np.all(np.isfinite(ta))
            or ta.min() < self.t0 - slack
            or ta.max() > self.t_end + slack
        ):
            raise ValueError(
                f"t must lie in the table's span [{self.t0}, {self.t_end}], got values in "
                f"[{ta.min()}, {ta.max()}]"
            )
        K = self._u.shape[0]
        s = (ta - self.t0) / self.dt
        if self.interpolation == "hold":
            # a tiny relative slack so that t_k computed as t0 + k dt selects u[k]
            k = np.clip(np.floor(s + 1e-9).astype(int), 0, K - 1)
            out = self._u[k]
        else:
            x = s - 1.0  # position on the knots (t_{k+1}, u[k]) in units of dt
            k = np.clip(np.floor(x).astype(int), 0, max(K - 2, 0))
            frac = np.clip(x - k, 0.0, 1.0)[:, None]
            if K == 1:
                out = np.repeat(self._u[:1], ta.size, axis=0)
            else:
                out = (1.0 - frac) * self._u[k] + frac * self._u[k + 1]
        return out[0] if scalar else out

    def _at(self, t: float) -> np.ndarray:
        """The read-out at one float ``t``: the array path's arithmetic, bit for bit.

        Returns a read-only row of the table (hold) or a new row (linear).
        """
        slack = 1e-9 * self.dt
        if not (self.t0 - slack <= t <= self.t_end + slack):  # also false for NaN
            raise ValueError(
                f"t must lie in the table's span [{self.t0}, {self.t_end}], got values in "
                f"[{t}, {t}]"
            )
        K = self._u.shape[0]
        s = (t - self.t0) / self.dt
        if self.interpolation == "hold":
            return self._u[min(max(math.floor(s + 1e-9), 0), K - 1)]
        if K == 1:
            return self._u[0].copy()
        x = s - 1.0
        k = min(max(math.floor(x), 0), max(K - 2, 0))
        frac = min(max(x - k, 0.0), 1.0)
        return (1.0 - frac) * self._u[k] + frac * self._u[k + 1]


def feedforward_on_grid(feedforward, t_grid: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The feedforward input held over each ``[t_k, t_k + dt)`` of a sampling grid.

    Parameters
    ----------
    feedforward : ServoConstraintFeedforward or FeedforwardTable
        An online solver (solved here once over the grid; it does not depend on
        measurements, so this equals stepping it online sample by sample) or a table.
    t_grid : numpy.ndarray, shape (N,)
        The sample instants, equally spaced by the solver's ``dt`` for a solver.
    m : int
        Number of inputs.

    Returns
    -------
    u : numpy.ndarray, shape (N, m)
        The input for each sample.
    iterations : numpy.ndarray, shape (N,)
        Newton iterations of each step (zeros for a table).

    Raises
    ------
    ValueError
        If a solver's ``dt`` differs from the grid spacing.
    """
    n = len(t_grid)
    if hasattr(feedforward, "solve"):
        dt = float(t_grid[1] - t_grid[0]) if n > 1 else float(feedforward.dt)
        if not np.isclose(dt, feedforward.dt, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"online feedforward was built for dt = {feedforward.dt}, "
                f"the run samples at dt = {dt}"
            )
        traj = feedforward.solve(float(t_grid[-1]))
        k = np.minimum(np.arange(n), len(traj.t) - 1)
        return np.asarray(traj.u)[k].reshape(n, m), np.asarray(traj.iterations)[k].reshape(n)
    return np.asarray(feedforward(t_grid), dtype=float).reshape(n, m), np.zeros(n)
