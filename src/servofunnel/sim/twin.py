"""The bench alone, stepped one sample at a time: the digital twin of the real-time loop.

:class:`BenchTwin` drives the same compiled sensor/actuator/plant map as the simulator's
Python path through the simulator's public seam (:meth:`Simulator.measure
<servofunnel.sim.simulator.Simulator.measure>`, :meth:`~servofunnel.sim.simulator.
Simulator.advance`, :meth:`~servofunnel.sim.simulator.Simulator.exogenous`), so a twin
stepped by hand with a controller reproduces :func:`~servofunnel.sim.simulator.simulate`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from servofunnel.sim.simulator import Simulator

__all__ = ["BenchTwin"]

_TRUTH = ("y_true", "tau", "q", "v")


class BenchTwin:
    """The bench alone, stepped one sample at a time (for a real-time digital twin).

    :meth:`measure` returns ``y_k`` at the current ``t_k`` (step 1 of the sampling
    semantics), :meth:`apply` takes ``u_k`` and advances the plant to ``t_{k+1}`` (steps
    3-4). Ground truth of the last :meth:`apply` is in :attr:`truth`.

    Parameters
    ----------
    bench : Bench
        The simulated bench.
    rate : float
        Sampling rate in Hz (> 0).
    substeps : int, optional
        Plant substeps per sample (default: the bench's).

    Attributes
    ----------
    truth : dict of str to numpy.ndarray
        ``y_true``, ``tau``, ``q``, ``v`` of the sample last applied (arrays updated in
        place by :meth:`apply`; zero before the first).
    """

    def __init__(self, bench: Any, rate: float, *, substeps: int | None = None):
        self._sim = Simulator(
            bench, None, rate, substeps=substeps, divergence_limit=math.inf, command_limit=math.inf
        )
        self.dt = self._sim.dt
        self.model = bench.model
        names = self._sim.layout.names
        self._truth_idx: dict[str, np.ndarray] = {}
        for base in _TRUTH:
            idx = [i for i, nm in enumerate(names) if nm.split("[")[0] == base]
            if idx:
                self._truth_idx[base] = np.array(idx)
        self.truth = {k: np.zeros(len(i)) for k, i in self._truth_idx.items()}
        self.reset()

    def reset(self, seed: int = 0, *, q0=None, v0=None, duration: float = 3600.0) -> None:
        """Start again at ``t = 0``; noise for up to ``duration`` seconds drawn from ``seed``.

        Parameters
        ----------
        seed : int
            Seed of the measurement noise; equal seeds give bit-equal runs. Default 0.
        q0, v0 : array_like, shape (n,), optional
            Plant initial coordinates and velocities (default: the bench's, at rest).
        duration : float
            Length in s (> 0) of the precomputed noise; the twin can be stepped for
            ``round(duration / dt)`` samples. Default 3600 s.

        Raises
        ------
        ValueError
            If ``duration`` is not finite and > 0.
        """
        if not math.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be > 0 s, got {duration}")
        sim = self._sim
        self.k = 0
        self.X = sim.initial_state(q0, v0)
        self.P = sim.parameters(0.0)
        n = round(duration / self.dt) + 1
        self.W = sim.exogenous(np.arange(n) * self.dt, np.random.default_rng(seed))
        for arr in self.truth.values():
            arr[:] = 0.0

    @property
    def t(self) -> float:
        """The current sample instant ``t_k``."""
        return self.k * self.dt

    def _row(self) -> np.ndarray:
        if self.k >= len(self.W):
            raise IndexError(
                f"BenchTwin: sample {self.k} (t = {self.t:.6g} s) is past the precomputed "
                f"{len(self.W)} samples; reset with a longer duration"
            )
        return self.W[self.k]

    def measure(self) -> np.ndarray:
        """Return the measurement ``y_k`` at ``t_k`` (a view, overwritten next call).

        Raises
        ------
        IndexError
            Past the ``duration`` given to :meth:`reset`.
        """
        return self._sim.measure(self.t, self.X, self._row(), self.P)

    def apply(self, u: np.ndarray) -> None:
        """Apply ``u_k`` (held over ``[t_k, t_{k+1})``) and advance the plant to ``t_{k+1}``.

        Parameters
        ----------
        u : numpy.ndarray, shape (m,)
            Controller output ``u_k`` in the actuator's input units (passed through the
            bench's actuator: delay, saturation, gain).

        Raises
        ------
        FloatingPointError
            If the plant state becomes non-finite.
        IndexError
            Past the ``duration`` given to :meth:`reset`.
        """
        xn, lg = self._sim.advance(self.t, self.X, u, self._row(), self.P)
        if not np.all(np.isfinite(xn)):
            raise FloatingPointError(f"plant state became non-finite at t = {self.t:.6g} s")
        for base, idx in self._truth_idx.items():
            self.truth[base][:] = lg[idx]
        self.X[:] = xn
        self.k += 1
