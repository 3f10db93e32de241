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
from typing import Any, Protocol, runtime_checkable

import numpy as np

from servofunnel.core.blocks import SampleBlock

__all__ = ["Controller", "Feedforward", "FeedforwardLookup", "expand_names", "is_online"]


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
        """Prepare a run starting at ``t0`` with sampling period ``dt``.

        Parameters
        ----------
        t0 : float, default 0.0
            Start time of the run, in s.
        dt : float, optional
            Sampling (control) period in s, ``> 0`` (required by controllers that need
            it); ``None`` leaves it unset.
        """

    @abstractmethod
    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return the input for ``[t, t + dt)`` given the measurement ``y`` at ``t``.

        Parameters
        ----------
        t : float
            Sample instant in s.
        y : numpy.ndarray
            Measured outputs at ``t``, shape ``(m,)``.

        Returns
        -------
        numpy.ndarray
            The input held on ``[t, t + dt)``, shape ``(m,)``.
        """

    @property
    @abstractmethod
    def last(self) -> dict[str, np.ndarray]:
        """Signals logged by the most recent :meth:`step` (views, overwritten next step)."""

    def sample_block(self, dt: float) -> SampleBlock | None:
        """Return this controller's update as a symbolic block, or ``None``.

        The block's ``inp`` is the measurement ``y_k`` (m entries), its ``out`` the input
        ``u_k`` (m entries), its ``log`` the signals named ``log_names`` in that order.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0) the block is built for.

        Returns
        -------
        SampleBlock or None
            The block, or ``None`` when the controller has no symbolic form (the default).
        """
        return None


@runtime_checkable
class Feedforward(Protocol):
    """An online feedforward: solved one step per sample, or offline on a whole grid.

    :class:`~servofunnel.core.feedforward.ServoConstraintFeedforward` is one. The
    two-degree-of-freedom controller and the real-time loop test for it with
    ``isinstance(ffw, Feedforward)`` (or :func:`is_online`).

    Attributes
    ----------
    m : int
        Number of inputs.
    dt : float
        The sampling period the solver was built for, in s.
    t : float
        Time ``t_n`` of the online state (the next :meth:`step` takes ``t_n``).
    last_iterations : int
        Newton iterations of the latest step.
    """

    m: int
    dt: float

    @property
    def t(self) -> float:  # pragma: no cover - protocol
        """Time of the online state."""
        ...

    @property
    def last_iterations(self) -> int:  # pragma: no cover - protocol
        """Newton iterations of the latest step."""
        ...

    def reset(self, t0: float | None = None) -> None:
        """Restart the online solve (at ``t0`` if given).

        Parameters
        ----------
        t0 : float, optional
            New start time in s; ``None`` restarts at the solver's own start time.
        """

    def step(self, t: float | None = None) -> np.ndarray:
        """Solve ``t_n -> t_{n+1}``; ``t`` (if given) must equal :attr:`t`; return ``u_n``.

        Parameters
        ----------
        t : float, optional
            The caller's sample instant in s, checked against :attr:`t`; ``None`` skips
            the check.

        Returns
        -------
        numpy.ndarray
            The feedforward input ``u_n``, shape ``(m,)``.
        """

    def solve(self, t_end: float) -> Any:
        """Solve offline on ``t0 .. t_end`` (a trajectory with ``t``, ``u``, ``iterations``).

        Parameters
        ----------
        t_end : float
            End time of the grid in s (>= the start time).

        Returns
        -------
        object
            The trajectory, with arrays ``t``, ``u`` and ``iterations``.
        """


@runtime_checkable
class FeedforwardLookup(Protocol):
    """A feedforward read at any time, e.g. :class:`~servofunnel.core.feedforward.FeedforwardTable`.

    Attributes
    ----------
    m : int
        Number of inputs.
    """

    m: int

    def __call__(self, t: Any) -> np.ndarray:
        """Return the input at ``t`` (``(m,)``) or at each of ``t`` (``(N, m)``)."""


def is_online(feedforward: Any) -> bool:
    """Return whether ``feedforward`` is an online :class:`Feedforward` (not a lookup).

    Parameters
    ----------
    feedforward : object
        A feedforward or ``None``.
    """
    return feedforward is not None and isinstance(feedforward, Feedforward)


def expand_names(base: str, k: int) -> list[str]:
    """Return ``[base]`` for ``k == 1`` and ``[base[0], base[1], ...]`` otherwise.

    Parameters
    ----------
    base : str
        The signal name, e.g. ``"u"``.
    k : int
        Number of entries of the signal (>= 1).

    Returns
    -------
    list of str
        ``k`` flattened names.
    """
    return [base] if k == 1 else [f"{base}[{i}]" for i in range(k)]
