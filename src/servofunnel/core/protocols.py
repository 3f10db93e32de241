"""The controller protocol shared by simulation and the real-time loop.

One object, two ways to run it:

* ``reset(t0, dt)`` then ``step(t_k, y_k) -> u_k`` once per sample, from Python. This is
  what the real-time loop (:mod:`servofunnel.rt`) calls; implementations call compiled
  kernels and allocate nothing per step. After each step ``last`` holds the logged
  signals (a dict of views into preallocated arrays, overwritten by the next step).
* ``sample_block(dt)`` returns the same update as a symbolic
  :class:`~servofunnel.core.blocks.SampleBlock`, which the simulator composes with the bench
  and runs in compiled code. A controller that cannot describe itself symbolically
  returns ``None``; the simulator then calls ``step`` from Python (slower, documented).

Timing (see :mod:`servofunnel.sim.simulator` for the full sampling semantics): ``step(t_k, y_k)``
receives the measurement taken at ``t_k`` and returns the input that is held over
``[t_k, t_k + dt)`` (after any actuator delay).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from servofunnel.core.blocks import SampleBlock

__all__ = ["Controller"]


class Controller(ABC):
    """Base class of all controllers (feedforward, feedback, combined).

    Attributes
    ----------
    m : int
        Number of inputs (= number of tracked outputs).
    log_names : tuple of str
        Names of the signals in :attr:`last`, always including ``"u"`` (flattened: for
        ``m > 1`` the entries are ``"u[0]"``, ``"u[1]"``, ...; see :func:`expand_names`).
    """

    m: int
    log_names: tuple[str, ...]

    @abstractmethod
    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Prepare a run starting at ``t0`` with sampling period ``dt``."""

    @abstractmethod
    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return the input for ``[t, t + dt)`` given the measurement ``y`` at ``t``."""

    @property
    @abstractmethod
    def last(self) -> dict[str, np.ndarray]:
        """Signals logged by the most recent :meth:`step` (views, overwritten next step)."""

    def sample_block(self, dt: float) -> SampleBlock | None:
        """Return this controller's update as a symbolic block, or ``None``.

        The block's ``inp`` is the measurement ``y_k`` (m entries), its ``out`` the input
        ``u_k`` (m entries), its ``log`` the signals named ``log_names`` in that order.
        """
        return None


def expand_names(base: str, k: int) -> list[str]:
    """Return ``[base]`` for ``k == 1`` and ``[base[0], base[1], ...]`` otherwise."""
    return [base] if k == 1 else [f"{base}[{i}]" for i in range(k)]
