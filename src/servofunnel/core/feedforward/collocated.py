"""Combined control of a non-minimum-phase output: stable inversion + collocated funnel.

Funnel feedback needs a minimum-phase output of relative degree one, so it cannot act on
a non-minimum-phase output ``y`` directly. The stable inversion
(:class:`~servofunnel.core.feedforward.stable_inversion.StableInversionFeedforward`)
gives not only the input but the whole state trajectory of the inverse model that makes
``y`` follow ``y_ref``; a collocated output, e.g. the velocity of the driven coordinate,
is minimum phase, and its value along that trajectory is a reference the funnel can
track. :func:`collocated_plan` turns one solved trajectory into both parts of a
:class:`~servofunnel.core.twodof.TwoDOFController`: the feedforward table (pre-actuated:
it starts before ``t0``; run the simulator with ``t_pre``) and the collocated reference.
If the collocated output follows its reference and the model is right, the internal
state follows the inverse model's, and so does ``y``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from servofunnel.core.feedforward.table import FeedforwardTable
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory
from servofunnel.core.reference import CallableReference

__all__ = ["collocated_plan"]


def collocated_plan(
    trajectory: FeedforwardTrajectory,
    *,
    coordinate: int = 0,
    t_end: float | None = None,
    advance: int = 0,
    interpolation: str = "hold",
) -> tuple[FeedforwardTable, CallableReference]:
    """The feedforward table and the collocated velocity reference of a stable inversion.

    Parameters
    ----------
    trajectory : FeedforwardTrajectory
        A solved inverse (:meth:`StableInversionFeedforward.solve`), at rest at its end.
    coordinate : int
        Index of the coordinate whose velocity ``v[coordinate]`` the feedback measures
        (``0 <= coordinate < n``; default 0, the driven flywheel of the torsional bench).
    t_end : float, optional
        Extend the table to this time (s) with the last input (the rest input), so that a
        run may continue after ``tf + T_post``; default: the trajectory's own end.
    advance : int
        Read the table ``advance`` samples ahead (``>= 0``): compensates an actuator
        delay of that many samples (the bench's default ``delay = 1``).
    interpolation : {"hold", "linear"}
        Passed to :class:`~servofunnel.core.feedforward.table.FeedforwardTable`.

    Returns
    -------
    table : FeedforwardTable
        ``u_ffw`` from ``trajectory.t[0] - advance dt`` to ``t_end``.
    reference : CallableReference
        ``v[coordinate]`` of the inverse model at the grid instants, linearly
        interpolated, constant before the first and after the last (``m = 1``, order 0
        only: for a relative-degree-one funnel).

    Raises
    ------
    ValueError
        If ``coordinate``, ``advance`` or ``t_end`` is out of range, or the trajectory
        holds a non-finite value.
    """
    n = trajectory.q.shape[1]
    if (
        isinstance(coordinate, bool)
        or not isinstance(coordinate, int | np.integer)
        or not (0 <= coordinate < n)
    ):
        raise ValueError(f"coordinate must be an integer in 0..{n - 1}, got {coordinate!r}")
    if isinstance(advance, bool) or not isinstance(advance, int | np.integer) or advance < 0:
        raise ValueError(f"advance must be an integer >= 0 (samples), got {advance!r}")
    for name in ("u", "q", "v"):
        if not np.all(np.isfinite(getattr(trajectory, name))):
            raise ValueError(f"trajectory.{name} holds non-finite values")
    dt = float(trajectory.dt)
    last = float(trajectory.t[-1]) + dt
    if t_end is None:
        t_end = last
    t_end = float(t_end)
    if not math.isfinite(t_end) or t_end < last - 1e-9 * dt:
        raise ValueError(
            f"t_end must be finite and >= the trajectory's end {last:g} s, got {t_end}"
        )
    K = max(0, math.ceil((t_end - last) / dt - 1e-9)) + advance

    def pad(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.repeat(a[-1:], K, axis=0)])

    t = np.concatenate([trajectory.t, trajectory.t[-1] + dt * np.arange(1, K + 1)])
    ext = replace(
        trajectory,
        t=t - advance * dt,
        u=pad(trajectory.u),
        q=pad(trajectory.q),
        v=pad(trajectory.v),
        iterations=pad(trajectory.iterations),
        residual=pad(trajectory.residual),
        converged=pad(trajectory.converged),
    )
    tk = np.asarray(trajectory.t, dtype=float).copy()
    vk = np.asarray(trajectory.v[:, coordinate], dtype=float).copy()
    reference = CallableReference(lambda s: np.interp(s, tk, vk), 1, vectorized=True)
    return FeedforwardTable(ext, interpolation), reference
