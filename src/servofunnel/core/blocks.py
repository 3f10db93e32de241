"""Symbolic one-sample updates: the contract between components and the simulator.

Every component that runs once per sample (sensor chain, controller, actuator, plant)
can describe its update over one sampling period as a CasADi function with the fixed
signature

.. code-block:: text

    fn(t, x, inp, w, p) -> (x_next, out, log)

    t      scalar      the sample instant t_k
    x      (n_x,)      the component's discrete state at t_k
    inp    (n_in,)     its input at t_k (e.g. the measurement for a controller)
    w      (n_w,)      exogenous per-sample data computed before the run in numpy
                       (reference values, funnel radius, feedforward table, noise)
    p      (n_p,)      constant numeric parameters (true plant parameters, gains)
    x_next (n_x,)      the state at t_{k+1}
    out    (n_out,)    its output at t_k (e.g. the input u_k for a controller)
    log    (n_log,)    signals recorded at t_k, named by ``log_names``

The simulator (:mod:`servofunnel.sim.simulator`) composes the blocks of a bench and a controller
into one sample map, generates C for it once, and runs all samples in compiled code.
Keeping numbers in ``p`` and ``w`` (not baked into the expressions) means one compiled
kernel serves every run with the same structure: a parameter sweep recompiles nothing.
The sampling period is such a number too: a block that depends on ``dt`` (a filter's
coefficient, a substep ``h = dt / n``) reads it from ``p``, so a sweep over rates
recompiles nothing either. What changes the *size* or the *code* of an update stays
structural: a delay of ``d`` samples (the state size), the substep count, which filter.

Building a block's expressions costs milliseconds; a component that knows its structure
builds its function once per structure through :func:`cached_function` and, for every
further instance of that structure, only computes ``p`` and ``x0``.

A block is a description: it holds no run state. ``x0`` is the initial state a runner
copies before the first sample.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

__all__ = ["SampleBlock", "cached_function", "function_cache_info", "make_block"]

Exogenous = Callable[[np.ndarray, np.random.Generator], np.ndarray]

# The block functions by structure key (cached_function); insertion-ordered, oldest
# dropped first. Keys are tuples that start with the component's name.
_FUNCTIONS: dict[tuple, ca.Function] = {}
_FUNCTIONS_SIZE = 256
_STATS = {"hits": 0, "builds": 0}


def cached_function(key: tuple, build: Callable[[], ca.Function]) -> ca.Function:
    """Return the block function of structure ``key``, calling ``build()`` only once per key.

    Parameters
    ----------
    key : tuple
        Hashable description of everything the function's *code* depends on (sizes,
        kinds, the model's serialised functions), none of the numbers that are passed in
        ``p``. Two components with equal keys must build identical functions.
    build : callable
        ``build() -> casadi.Function``, called on a miss.

    Returns
    -------
    casadi.Function
        The same object for every call with an equal key (while it stays in the cache of
        the last 256 structures), so that ``fn is other.fn`` proves equal code.
    """
    fn = _FUNCTIONS.get(key)
    if fn is not None:
        _STATS["hits"] += 1
        return fn
    fn = build()
    _STATS["builds"] += 1
    if len(_FUNCTIONS) >= _FUNCTIONS_SIZE:
        _FUNCTIONS.pop(next(iter(_FUNCTIONS)))
    _FUNCTIONS[key] = fn
    return fn


def function_cache_info() -> dict[str, int]:
    """Counters of :func:`cached_function` in this process (tests and benchmarks).

    Returns
    -------
    dict
        ``{"hits": ..., "builds": ..., "size": ...}``: calls answered from the cache,
        functions built, and structures held now.
    """
    return {**_STATS, "size": len(_FUNCTIONS)}


@dataclass(frozen=True)
class SampleBlock:
    """Symbolic update of one component over one sampling period.

    Attributes
    ----------
    name : str
        Component name (used as a prefix in logs).
    fn : casadi.Function
        ``fn(t, x, inp, w, p) -> (x_next, out, log)``, all column vectors.
    x0 : numpy.ndarray
        Initial discrete state, shape ``(n_x,)``.
    p : numpy.ndarray
        Parameter values, shape ``(n_p,)``.
    log_names : tuple of str
        Names of the ``log`` entries.
    exogenous : callable or None
        ``exogenous(t_grid, rng) -> array (N, n_w)``: the per-sample data ``w`` for all
        samples of a run, computed before the run. ``None`` when ``n_w == 0``.
    exogenous_into : callable or None
        ``exogenous_into(t_grid, rng, out)``: the same data written into ``out`` (a
        possibly strided ``(N, n_w)`` view, e.g. the block's columns of the composed
        exogenous array), so a runner assembles no temporary. Optional.
    """

    name: str
    fn: ca.Function
    x0: np.ndarray
    p: np.ndarray
    log_names: tuple[str, ...] = ()
    exogenous: Exogenous | None = field(default=None, compare=False)
    exogenous_into: Callable[[np.ndarray, np.random.Generator, np.ndarray], None] | None = field(
        default=None, compare=False
    )

    def __post_init__(self):
        fn = self.fn
        if fn.n_in() != 5 or fn.n_out() != 3:
            raise TypeError(
                f"block {self.name}: fn must be fn(t, x, inp, w, p) -> (x_next, out, log)"
            )
        if fn.numel_in(1) != np.size(self.x0):
            raise ValueError(
                f"block {self.name}: x0 has {np.size(self.x0)} entries, fn expects {fn.numel_in(1)}"
            )
        if fn.numel_out(0) != fn.numel_in(1):
            raise ValueError(
                f"block {self.name}: x_next has {fn.numel_out(0)} entries, x has {fn.numel_in(1)}"
            )
        if fn.numel_in(4) != np.size(self.p):
            raise ValueError(
                f"block {self.name}: p has {np.size(self.p)} entries, fn expects {fn.numel_in(4)}"
            )
        if fn.numel_out(2) != len(self.log_names):
            raise ValueError(
                f"block {self.name}: {len(self.log_names)} log names "
                f"for {fn.numel_out(2)} log entries"
            )
        if fn.numel_in(3) > 0 and self.exogenous is None:
            raise ValueError(
                f"block {self.name}: fn takes {fn.numel_in(3)} exogenous inputs but none given"
            )

    @property
    def n_x(self) -> int:
        return self.fn.numel_in(1)

    @property
    def n_in(self) -> int:
        return self.fn.numel_in(2)

    @property
    def n_w(self) -> int:
        return self.fn.numel_in(3)

    @property
    def n_out(self) -> int:
        return self.fn.numel_out(1)

    def exo(self, t_grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return the exogenous data for ``t_grid`` as an array ``(N, n_w)``.

        Parameters
        ----------
        t_grid : numpy.ndarray, shape (N,)
            The sample instants ``t_k`` of the run, in seconds.
        rng : numpy.random.Generator
            Random generator passed to :attr:`exogenous` (for noise); unused when
            ``n_w == 0``.

        Raises
        ------
        ValueError
            If :attr:`exogenous` returns data that cannot be reshaped to ``(N, n_w)``.
        """
        if self.n_w == 0:
            return np.zeros((len(t_grid), 0))
        w = np.asarray(self.exogenous(t_grid, rng), dtype=float).reshape(len(t_grid), self.n_w)
        return w

    def exo_into(self, t_grid: np.ndarray, rng: np.random.Generator, out: np.ndarray) -> None:
        """Write the exogenous data for ``t_grid`` into ``out`` (shape ``(N, n_w)``).

        Uses :attr:`exogenous_into` when the block has it, else copies :meth:`exo`.

        Parameters
        ----------
        t_grid : numpy.ndarray, shape (N,)
            The sample instants of the run, in seconds.
        rng : numpy.random.Generator
            Random generator (as for :meth:`exo`; the same draws in the same order).
        out : numpy.ndarray, shape (N, n_w)
            Destination; may be a strided view.
        """
        if self.n_w == 0:
            return
        if self.exogenous_into is not None:
            self.exogenous_into(t_grid, rng, out)
        else:
            out[...] = self.exo(t_grid, rng)


def make_block(
    name: str,
    *,
    n_x: int,
    n_in: int,
    n_w: int,
    n_p: int,
    body: Callable[[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX], tuple[ca.SX, ca.SX, ca.SX]],
    x0: Sequence[float] | np.ndarray | None = None,
    p: Sequence[float] | np.ndarray | None = None,
    log_names: Sequence[str] = (),
    exogenous: Exogenous | None = None,
) -> SampleBlock:
    """Build a :class:`SampleBlock` from a Python function on SX symbols.

    ``body(t, x, inp, w, p)`` returns ``(x_next, out, log)`` as SX column vectors
    (``casadi.SX(0, 1)`` for empty ones).

    Parameters
    ----------
    name : str
        Component name; also the name of the generated ``casadi.Function``, so it must
        be a valid C identifier.
    n_x : int
        Size of the discrete state ``x``, ``>= 0``.
    n_in : int
        Size of the per-sample input ``inp``, ``>= 0``.
    n_w : int
        Size of the exogenous per-sample data ``w``, ``>= 0``; ``exogenous`` is
        required when ``n_w > 0``.
    n_p : int
        Size of the constant parameter vector ``p``, ``>= 0``.
    body : callable
        ``body(t, x, inp, w, p) -> (x_next, out, log)`` on SX symbols of sizes 1,
        ``n_x``, ``n_in``, ``n_w`` and ``n_p``; ``x_next`` must have ``n_x`` entries
        and ``log`` one entry per name in ``log_names`` (each is reshaped to a column).
    x0 : array_like, shape (n_x,), optional
        Initial discrete state; default zeros.
    p : array_like, shape (n_p,), optional
        Parameter values; default zeros.
    log_names : sequence of str
        Names of the ``log`` entries (default none).
    exogenous : callable, optional
        ``exogenous(t_grid, rng) -> array (N, n_w)``, the per-sample data ``w`` for a
        run (see :class:`SampleBlock`); default ``None`` (only valid for ``n_w == 0``).

    Raises
    ------
    TypeError, ValueError
        From :class:`SampleBlock` if the sizes of ``x0``, ``p``, ``x_next`` or
        ``log_names`` do not match, or ``exogenous`` is missing for ``n_w > 0``.
    """
    t = ca.SX.sym("t")
    xs = ca.SX.sym("x", n_x)
    us = ca.SX.sym("inp", n_in)
    ws = ca.SX.sym("w", n_w)
    ps = ca.SX.sym("p", n_p)
    x_next, out, log = body(t, xs, us, ws, ps)
    x_next = ca.reshape(ca.SX(x_next), -1, 1) if ca.SX(x_next).numel() else ca.SX(0, 1)
    out = ca.reshape(ca.SX(out), -1, 1) if ca.SX(out).numel() else ca.SX(0, 1)
    log = ca.reshape(ca.SX(log), -1, 1) if ca.SX(log).numel() else ca.SX(0, 1)
    fn = ca.Function(
        name,
        [t, xs, us, ws, ps],
        [x_next, out, log],
        ["t", "x", "inp", "w", "p"],
        ["x_next", "out", "log"],
    )
    return SampleBlock(
        name=name,
        fn=fn,
        x0=np.zeros(n_x) if x0 is None else np.asarray(x0, dtype=float).reshape(-1),
        p=np.zeros(n_p) if p is None else np.asarray(p, dtype=float).reshape(-1),
        log_names=tuple(log_names),
        exogenous=exogenous,
    )
