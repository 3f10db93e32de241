"""The sampled-data simulator: one bench, one controller, one compiled sample map.

One job: composing a bench and a controller into one compiled sample map and running it
(its length is the sampling semantics, the Python path that mirrors the compiled one, and
the result assembly; the twin stepped from outside lives in :mod:`~servofunnel.sim.twin`).

Sampling semantics
------------------
This module owns the one definition (also in ``docs/architecture.md``; the real-time
loop in :mod:`servofunnel.rt` follows it). Samples are taken at ``t_k = k * dt``,
``k = 0 .. N-1`` with ``N = round(duration / dt) + 1`` (with pre-actuation,
``run(t_pre=...)``, ``k`` starts at ``-ceil(t_pre / dt)``). At every ``t_k``, in this order:

1. **measure** - the sensor chain reads the plant's continuous state at ``t_k`` and
   produces ``y_k`` (quantisation, finite-difference velocity, filter, noise);
2. **compute** - the controller computes ``u_k = step(t_k, y_k)``;
3. **apply** - the actuator takes ``u_k``; with a delay of ``d`` samples the input acting
   over ``[t_k, t_{k+1})`` is ``u_{k-d}`` (zero before the first arrives), converted to
   torque, saturated and possibly lagged;
4. **hold** - the plant integrates over ``[t_k, t_{k+1})`` in fixed substeps with that
   input held (zero-order hold).

Everything logged at index ``k`` refers to ``t_k``: the measurement, the true output, the
controller's signals, the torque applied over the following period, the plant state.

Implementation
--------------
The bench's sensor, actuator and plant blocks and the controller's block
(:class:`~servofunnel.core.blocks.SampleBlock`) are composed symbolically into one function
``sample(t_k, X_k, w_k, p) -> (X_{k+1}, log_k)``, generated as C and run for all samples
by a small C loop that stops at the first event (error outside the funnel, divergence,
non-finite state). A controller without a symbolic form (``sample_block`` returns
``None``), or any controller with ``backend="python"``, is called from Python between two
compiled halves of the same map, :meth:`Simulator.measure` and :meth:`Simulator.advance`:
slower, same semantics. Those two halves are also the public seam of the bench stepped
alone (:class:`~servofunnel.sim.twin.BenchTwin`).

Parameters and reproducibility
------------------------------
Every number of a run is an entry of ``p`` (the blocks' parameter vectors, the sampling
period among them), taken from the bench and controller at build and :meth:`rebind
<Simulator.rebind>`. Some entries are *derived*: computed from the others when the
blocks are made, never given by the user, e.g. the plant's ``M^{-1}`` for a constant mass
matrix (:meth:`Plant.block_parameters
<servofunnel.sim.bench.plant.Plant.block_parameters>`), so the loop multiplies where it
divided. Equal inputs and seeds give bit-equal runs; since that hoisting, results differ
from the earlier versions' at rounding level (on 15 s runs of the torsional bench:
``u``, ``y`` bit-identical on the full bench, up to 2.6e-13 on the frictionless
equal-physics loop; the plant state up to 4.9e-12; quoted in :mod:`the plant's docstring
<servofunnel.sim.bench.plant>`).

Statuses and events are those of :mod:`servofunnel.sim.status`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock
from servofunnel.core.feedforward import NewtonFailure
from servofunnel.core.kernels import backend, compile_functions
from servofunnel.core.protocols import Controller, expand_names
from servofunnel.sim.metrics import run_windows
from servofunnel.sim.results import Event, Result, collect_versions
from servofunnel.sim.sample_loop import SAMPLE_LOOP_C, bind_sample_loop, run_sample_loop
from servofunnel.sim.status import STATUSES

__all__ = ["BACKENDS", "SampleLayout", "Simulator", "describe_bench", "simulate"]

BACKENDS: tuple[str, ...] = ("auto", "compiled", "python")
"""How the controller runs: ``"auto"`` (compiled if it has a symbolic sample block, else
Python), ``"compiled"`` (required), ``"python"`` (its ``step`` method, even if it has a
block)."""


_STOP_FLAGS = ("outside", "diverged")


# inline the blocks' bodies into the composed map (False: plain calls, for the test that
# both give the same bits)
_INLINE_BLOCKS = True


def _inline(fn: ca.Function, *args: ca.MX) -> list[ca.MX]:
    """Call a block's function with its body inlined into the composed MX graph.

    The generated code then has no call, argument pointers or copies of inputs and
    outputs at this level (with the plant's substep inlined into the plant block too, the
    warm 15 s 2 kHz full-bench loop went from 12.2 to 9.4 ms); functions the body itself
    calls (e.g. the plant's substep branch) stay calls. The operations and their order
    are the block's own: results are bit-identical to the plain call.
    """
    return fn.call(list(args), _INLINE_BLOCKS, False)


def _group(names: tuple[str, ...], log: np.ndarray) -> dict[str, np.ndarray]:
    """Regroup flat log rows ``a``, ``b[0]``, ``b[1]`` into named signals, without copies.

    ``log`` is signal-major: ``log[i]`` holds signal ``names[i]`` for every sample. A scalar
    signal is the row ``log[i]``; a vector signal whose entries are consecutive rows in
    index order (as :func:`~servofunnel.core.protocols.expand_names` writes them) is the
    view ``log[i:i + k].T``; only a vector in another order is copied into columns.
    """
    out: dict[str, list[tuple[int, int]]] = {}
    for i, name in enumerate(names):
        if name.endswith("]") and "[" in name:
            base, idx = name[:-1].split("[", 1)
            out.setdefault(base, []).append((int(idx), i))
        else:
            out.setdefault(name, []).append((-1, i))
    signals: dict[str, np.ndarray] = {}
    for base, cols in out.items():
        if len(cols) == 1 and cols[0][0] == -1:
            signals[base] = log[cols[0][1]]
            continue
        cols.sort(key=lambda c: c[0])
        rows = [r for _, r in cols]
        k, r0 = len(rows), rows[0]
        if [c for c, _ in cols] == list(range(k)) and rows == list(range(r0, r0 + k)):
            signals[base] = log[r0 : r0 + k].T
        else:
            signals[base] = np.column_stack([log[r] for r in rows])
    return signals


@dataclass(frozen=True)
class SampleLayout:
    """Where each block's part lies in the composed state, exogenous and parameter vectors.

    Attributes
    ----------
    names : tuple of str
        Log columns of the composed map (of :meth:`Simulator.advance` on the Python path).
    n_x, n_w, n_p : int
        Lengths of the composed state ``X``, per-sample exogenous data ``w`` and
        parameters ``P``.
    x_slices, w_slices, p_slices : dict of str to slice
        Block name (``"plant"``, ``"sensor"``, ``"controller"``, ``"actuator"``; for ``P``
        also ``"model"`` and ``"limit"``; for ``w`` also ``"reference"`` on the Python
        path) -> its slice.
    """

    names: tuple[str, ...]
    n_x: int
    n_w: int
    n_p: int
    x_slices: dict[str, slice]
    w_slices: dict[str, slice]
    p_slices: dict[str, slice]


class Simulator:
    """A bench and a controller composed into one compiled sample map.

    Build once, run many times (different durations, seeds, initial states, and
    parameter values through ``bench``-independent ``p`` overrides).

    Parameters
    ----------
    bench : Bench
        The simulated bench (:func:`servofunnel.sim.bench.torsional_bench` or your own):
        provides ``model`` (true plant model), ``plant`` (with ``p`` and ``x0``) and
        ``blocks(dt, substeps)`` returning the sensor, actuator and plant blocks.
    controller : Controller or None
        Any controller of the common protocol (``None``: bench only, see
        :class:`BenchTwin`).
    rate : float
        Sampling rate in Hz (> 0).
    substeps : int, optional
        Plant integration substeps per sample (default: the bench's).
    divergence_limit : float, optional
        A run whose true output exceeds this magnitude ends with status
        ``"diverged"``. Default ``1e3 * (1 + max |y_ref|)`` per run.
    command_limit : float, optional
        A run whose controller command ``u_k`` exceeds this magnitude in any channel ends
        with status ``"diverged"`` (input units, > 0). An actuator that saturates keeps the
        plant bounded whatever the command, so the output limit alone would not see a
        controller that diverged, e.g. a feedforward whose internal dynamics are unstable
        (``unstable_zero_dynamics="allow"``). Default ``1e6`` times the actuator's largest
        saturation; no limit if the actuator does not saturate (the output limit then
        catches a diverging command); ``math.inf``: no limit.
    stop_on_exit : bool
        End the run when the error leaves the funnel (default). If false, the run
        continues under the controller's boundary policy; every exit is a
        ``left_funnel`` event and every re-entry a ``reentered_funnel`` event, and the
        status is ``"left_funnel"`` if the funnel was left at all.
    backend : {"auto", "compiled", "python"}
        How the controller runs (see :data:`BACKENDS`). ``"python"`` calls its ``step``
        between :meth:`measure` and :meth:`advance`, e.g. to check a symbolic block
        against the controller's own code.
    max_memory : float
        Bytes a run's arrays may take (the log and the exogenous data, about
        ``16 (n_log + n_w)`` bytes per sample); :meth:`run` refuses a longer run before
        allocating. Default 4 GiB; ``math.inf``: no limit.

    Raises
    ------
    ValueError
        On a non-positive rate or substep count, an unknown backend, or
        ``backend="compiled"`` for a controller without a symbolic sample block.
    """

    def __init__(
        self,
        bench: Any,
        controller: Controller | None,
        rate: float,
        *,
        substeps: int | None = None,
        divergence_limit: float | None = None,
        command_limit: float | None = None,
        stop_on_exit: bool = True,
        backend: str = "auto",
        max_memory: float = 4 * 2**30,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if not np.isfinite(rate) or rate <= 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate}")
        if substeps is not None and (int(substeps) != substeps or substeps < 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps}")
        self.bench = bench
        self.controller = controller
        self.rate = float(rate)
        self.dt = 1.0 / self.rate
        self.divergence_limit = divergence_limit
        if command_limit is not None and not float(command_limit) > 0:
            raise ValueError(f"command_limit must be > 0, got {command_limit!r}")
        self.command_limit = command_limit
        self._limits = (math.inf, math.inf)  # (output, command) of the last run's P
        self.stop_on_exit = bool(stop_on_exit)
        if not max_memory > 0:
            raise ValueError(f"max_memory must be > 0 bytes, got {max_memory!r}")
        self.max_memory = float(max_memory)
        self._signatures: dict[str, str] | None = None
        self.model = bench.model
        self._substeps = substeps
        sensor, actuator, plant = bench.blocks(self.dt, substeps)
        self.blocks = {"sensor": sensor, "actuator": actuator, "plant": plant}
        use_block = controller is not None and backend != "python"
        cblock = controller.sample_block(self.dt) if use_block else None
        if backend == "compiled" and cblock is None:
            raise ValueError(
                "backend='compiled': the controller has no symbolic sample block "
                "(its sample_block returns None); use 'auto' or 'python'"
            )
        _check_measurement_size(sensor, controller, cblock)
        self.backend = backend
        self.compiled_controller = cblock is not None
        if cblock is not None:
            self.blocks["controller"] = cblock
        self._build()

    # ----------------------------------------------------------------- building
    def _build(self) -> None:
        b = self.blocks
        sensor, actuator, plant = b["sensor"], b["actuator"], b["plant"]
        ctrl: SampleBlock | None = b.get("controller")
        model = self.model
        n, m = model.n, model.m
        order = ["plant", "sensor", "controller", "actuator"]
        x_sl: dict[str, slice] = {}
        w_sl: dict[str, slice] = {}
        p_sl: dict[str, slice] = {}
        ix = iw = ip = 0
        for name in order:
            blk = b.get(name)
            if blk is None:
                continue
            x_sl[name] = slice(ix, ix + blk.n_x)
            ix += blk.n_x
            w_sl[name] = slice(iw, iw + blk.n_w)
            iw += blk.n_w
            p_sl[name] = slice(ip, ip + blk.fn.numel_in(4))
            ip += blk.fn.numel_in(4)
        # extra parameters: model params (true output) and divergence limit
        p_sl["model"] = slice(ip, ip + model.p_default.size)
        ip += model.p_default.size
        p_sl["limit"] = slice(ip, ip + 1)
        ip += 1
        p_sl["u_limit"] = slice(ip, ip + 1)
        ip += 1
        # extra exogenous: the reference (for y_ref/e when the controller has no block)
        if ctrl is None:
            w_sl["reference"] = slice(iw, iw + m)
            iw += m

        # composed in MX: each block stays its own (SX or MX) function in the generated
        # code, and short-circuit branches inside blocks survive composition
        t = ca.MX.sym("t")
        X = ca.MX.sym("X", ix)
        W = ca.MX.sym("W", iw)
        P = ca.MX.sym("P", ip)
        U = ca.MX.sym("U", m)  # controller output (Python path only)

        def part(v, name, sl):
            s = sl.get(name)
            return v[s] if s is not None and s.stop > s.start else ca.MX(0, 1)

        xp = part(X, "plant", x_sl)
        qv = xp[: 2 * n]
        xs_next, y, ls = _inline(
            sensor.fn,
            t,
            part(X, "sensor", x_sl),
            qv,
            part(W, "sensor", w_sl),
            part(P, "sensor", p_sl),
        )
        y_true = _inline(model.functions["h"], qv[:n], qv[n:], part(P, "model", p_sl))[0]

        def rest(u, xc_next, lc):
            xa_next, tau, la = _inline(
                actuator.fn,
                t,
                part(X, "actuator", x_sl),
                u,
                part(W, "actuator", w_sl),
                part(P, "actuator", p_sl),
            )
            xp_next, _, lp = _inline(
                plant.fn, t, xp, tau, part(W, "plant", w_sl), part(P, "plant", p_sl)
            )
            parts = [xp_next, xs_next]
            if ctrl is not None:
                parts.append(xc_next)
            parts.append(xa_next)
            X_next = ca.vertcat(*parts)
            diverged = ca.if_else(
                ca.logic_or(
                    ca.norm_inf(y_true) > P[p_sl["limit"].start],
                    ca.norm_inf(u) > P[p_sl["u_limit"].start],
                ),
                1.0,
                0.0,
            )
            return X_next, ca.vertcat(y, y_true, lc, la, ls, lp, qv, diverged)

        yn = expand_names("y", model.n_out)
        ytn = expand_names("y_true", model.n_out)
        tail_names = (
            tuple(s if s.split("[")[0] == "tau" else f"actuator.{s}" for s in actuator.log_names)
            + tuple(f"sensor.{s}" for s in sensor.log_names)
            + tuple(f"plant.{s}" for s in plant.log_names)
            + tuple(expand_names("q", n))
            + tuple(expand_names("v", n))
            + ("diverged",)
        )
        if ctrl is not None:
            xc_next, u, lc = _inline(
                ctrl.fn,
                t,
                part(X, "controller", x_sl),
                y,
                part(W, "controller", w_sl),
                part(P, "controller", p_sl),
            )
            X_next, log = rest(u, xc_next, lc)
            names = (*yn, *ytn, *ctrl.log_names, *tail_names)
            fns = [ca.Function("sf_sample", [t, X, W, P], [X_next, log])]
            extra = SAMPLE_LOOP_C
        else:
            X_next, log = rest(U, None, ca.MX(0, 1))
            names = (*yn, *ytn, *tail_names)
            fns = [
                ca.Function("sf_measure", [t, X, W, P], [y]),
                ca.Function("sf_advance", [t, X, U, W, P], [X_next, log]),
            ]
            extra = ""
        self._layout = SampleLayout(names, ix, iw, ip, x_sl, w_sl, p_sl)
        self._lib = compile_functions(fns, extra)
        if ctrl is not None:
            self._kernel = self._lib.kernel("sf_sample")
            if self._lib.lib is not None:
                self._run_c = bind_sample_loop(self._lib)
            else:
                self._run_c = None
        else:
            self._measure = self._lib.kernel("sf_measure")
            self._advance = self._lib.kernel("sf_advance")

    def rebind(
        self,
        bench: Any,
        controller: Controller,
        *,
        check_plant: bool = True,
        rate: float | None = None,
    ) -> str | None:
        """Bind this compiled map to another bench and controller of the same structure.

        Building a simulator costs more than a run (the composed map's code is generated,
        hashed and compiled). A study that varies only numbers (true parameters, gains,
        the funnel, noise, the sampling rate) can reuse the compiled map: the new pair's
        blocks must have exactly the same functions (the same objects when the
        components build them through :func:`~servofunnel.core.blocks.cached_function`,
        else compared as serialised CasADi functions); their parameter vectors, initial
        states and exogenous data are then taken from the new pair. The sampling period
        is one of those numbers (an entry of ``P``), so a new ``rate`` rebinds too as long
        as the structure stays (a delay of ``d`` samples, the substep count, the filter
        kind do not depend on the rate).

        Parameters
        ----------
        bench : Bench
            The new bench.
        controller : Controller
            The new controller (must have a symbolic block, as the bound one).
        check_plant : bool
            Also build and compare the new plant block. With ``False`` the bound plant
            function is kept and only its parameters and initial state are taken from
            the new bench: pass it only when the plant's structure is known to be
            unchanged, e.g. after one successful check for the same plant configuration.
        rate : float, optional
            New sampling rate in Hz (> 0); default: keep :attr:`rate`. The bench's checks
            for the new period (filter below Nyquist, substeps fine enough) apply.

        Returns
        -------
        str or None
            ``None`` if rebound; else the name of the first block that differs
            (``"controller"``, ``"sensor"``, ``"actuator"``, ``"plant"``) and nothing
            is changed.

        Raises
        ------
        ValueError
            If ``rate`` is not a finite number > 0.
        BenchError
            If the bench refuses the new period (see :meth:`Bench.blocks
            <servofunnel.sim.bench.bench.Bench.blocks>`).
        """
        if rate is None:
            dt = self.dt
        else:
            if not np.isfinite(rate) or rate <= 0:
                raise ValueError(f"rate must be > 0 Hz, got {rate}")
            dt = 1.0 / float(rate)
        if not self.compiled_controller:
            return "controller"
        cblock = controller.sample_block(dt)
        if cblock is None:
            return "controller"
        substeps = self._substeps if self._substeps is not None else bench.plant.substeps
        if check_plant:
            sensor, actuator, plant = bench.blocks(dt, substeps)
        else:
            sensor = bench.sensor.sample_block(dt, bench.model, bench.plant.p)
            actuator = bench.actuator.sample_block(dt, substeps, bench.model.m)
            old = self.blocks["plant"]
            p = bench.plant.block_parameters(dt)
            if p.size != old.p.size:
                return "plant"
            plant = replace(old, p=p, x0=bench.plant.x0())
        new = {"sensor": sensor, "actuator": actuator, "controller": cblock, "plant": plant}
        for k in ("controller", "sensor", "actuator", "plant"):  # the cheap blocks first
            if not self._same_function(k, new[k]):
                return k
        self.bench, self.model, self.controller = bench, bench.model, controller
        self.blocks = {k: new[k] for k in self.blocks}
        if rate is not None:
            self.rate, self.dt = float(rate), dt
        return None

    def _same_function(self, name: str, block: SampleBlock) -> bool:
        """Whether ``block`` has the bound block's function (identity, else its code)."""
        bound = self.blocks[name].fn
        if block.fn is bound:
            return True
        if self._signatures is None:
            self._signatures = {}
        sig = self._signatures.get(name)
        if sig is None:
            sig = self._signatures[name] = bound.serialize()
        return block.fn.serialize() == sig

    # ------------------------------------------------------------ public seam
    @property
    def layout(self) -> SampleLayout:
        """The composed vectors' layout (see :class:`SampleLayout`)."""
        return self._layout

    def exogenous(self, t_grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-sample exogenous data ``w_k`` of every block on ``t_grid``.

        Parameters
        ----------
        t_grid : numpy.ndarray, shape (N,)
            The sample instants.
        rng : numpy.random.Generator
            Source of the measurement noise (draws in a fixed block order, so equal seeds
            give equal data).

        Returns
        -------
        numpy.ndarray, shape (N, n_w)
            Row ``k`` is ``w_k``. The reference columns (Python path) are left zero.
        """
        W = np.zeros((len(t_grid), self._layout.n_w))
        self._fill_exogenous(W, np.asarray(t_grid, dtype=float), rng)
        return W

    def _python_half(self, what: str):
        kernel = getattr(self, what, None)
        if kernel is None:
            raise RuntimeError(
                f"Simulator.{what[1:]}: only on the Python path (controller None or "
                "backend='python'); this simulator runs the compiled controller"
            )
        return kernel

    def measure(self, t: float, X: np.ndarray, w: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Step 1 of the sampling semantics: the measurement ``y_k`` at ``t_k``.

        Parameters
        ----------
        t : float
            The sample instant ``t_k`` in s.
        X : numpy.ndarray, shape (n_x,)
            The composed state at ``t_k`` (:meth:`initial_state`, then :meth:`advance`).
        w : numpy.ndarray, shape (n_w,)
            Row ``k`` of :meth:`exogenous`.
        P : numpy.ndarray, shape (n_p,)
            :meth:`parameters`.

        Returns
        -------
        numpy.ndarray, shape (n_out,)
            A view of an internal buffer, overwritten by the next call.

        Raises
        ------
        RuntimeError
            On the compiled path (the measurement is inside the compiled map).
        """
        (y,) = self._python_half("_measure")(t, X, w, P)
        return y.reshape(-1)

    def advance(
        self, t: float, X: np.ndarray, u: np.ndarray, w: np.ndarray, P: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Steps 3-4: apply ``u_k`` over ``[t_k, t_{k+1})``; the next state and the log of k.

        Parameters
        ----------
        t, X, w, P
            As for :meth:`measure`.
        u : numpy.ndarray, shape (m,)
            The controller output ``u_k`` (actuator input units).

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            ``X_{k+1}`` (shape ``(n_x,)``) and the log of sample ``k`` (shape
            ``(len(layout.names),)``, columns :attr:`layout` ``.names``). Both are views of
            internal buffers, overwritten by the next call; ``X`` is not changed.

        Raises
        ------
        RuntimeError
            On the compiled path.
        """
        xn, lg = self._python_half("_advance")(t, X, u, w, P)
        return xn.reshape(-1), lg.reshape(-1)

    # ------------------------------------------------------------------ running
    def initial_state(self, q0=None, v0=None) -> np.ndarray:
        """Return the composed initial state ``X_0`` for plant initial values ``(q0, v0)``.

        The sensor, controller and actuator parts start from their blocks' ``x0``.

        Parameters
        ----------
        q0, v0 : array_like, shape (n,), optional
            Plant coordinates and velocities (SI units of the model's coordinates);
            ``None`` (default) uses the model's ``q0`` / ``v0``
            (see :meth:`servofunnel.sim.bench.plant.Plant.x0`).
        """
        lay = self._layout
        X0 = np.zeros(lay.n_x)
        plant = self.bench.plant
        X0[lay.x_slices["plant"]] = plant.x0(q0, v0)
        for name in ("sensor", "controller", "actuator"):
            blk = self.blocks.get(name)
            if blk is not None:
                X0[lay.x_slices[name]] = blk.x0
        return X0

    def parameters(self, y_ref_max: float) -> np.ndarray:
        """Return the parameter vector ``p`` of the composed map.

        Parameters
        ----------
        y_ref_max : float
            Peak magnitude ``max |y_ref|`` of the run's reference (output units, >= 0);
            sets the divergence limit ``1e3 * (1 + y_ref_max)`` unless
            ``divergence_limit`` was given.
        """
        lay = self._layout
        P = np.zeros(lay.n_p)
        for name, blk in self.blocks.items():
            P[lay.p_slices[name]] = blk.p
        P[lay.p_slices["model"]] = self.bench.plant.p
        limit = self.divergence_limit
        P[lay.p_slices["limit"]] = limit if limit is not None else 1e3 * (1.0 + y_ref_max)
        P[lay.p_slices["u_limit"]] = self._command_limit()
        # what the run's "diverged" event reports against
        self._limits = (float(P[lay.p_slices["limit"]][0]), float(P[lay.p_slices["u_limit"]][0]))
        return P

    def _command_limit(self) -> float:
        """The command magnitude beyond which a run counts as diverged (see the class)."""
        if self.command_limit is not None:
            return float(self.command_limit)
        sat = getattr(getattr(self.bench, "actuator", None), "saturation", None)
        if sat is None:
            return math.inf
        return 1e6 * float(np.max(np.abs(np.asarray(sat, dtype=float))))

    def run(
        self, duration: float, seed: int = 0, *, q0=None, v0=None, t_pre: float = 0.0
    ) -> Result:
        """Simulate ``duration`` seconds; return a :class:`~servofunnel.sim.results.Result`.

        A run that leaves the funnel (when ``stop_on_exit``), diverges or produces a
        non-finite state ends early with that status and keeps every sample up to the
        event.

        Parameters
        ----------
        duration : float
            Simulated time in s (finite, > 0); the grid has ``round(duration / dt) + 1``
            samples starting at ``t = 0``.
        seed : int
            Seed of all randomness (measurement noise); equal seeds give bit-equal runs.
            Default 0.
        q0, v0 : array_like, shape (n,), optional
            Plant initial coordinates and velocities (default: the bench's, at rest).
        t_pre : float
            Pre-actuation (s, finite, >= 0; default 0): the run starts at
            ``-K dt`` with ``K = ceil(t_pre / dt)`` and the plant at ``(q0, v0)`` there, so a
            feedforward table that starts before ``t = 0`` (e.g.
            :class:`~servofunnel.core.feedforward.stable_inversion.StableInversionFeedforward`)
            is applied from its first entry while the reference is still at rest. The
            samples before ``t = 0`` are logged; the metric windows are those of the
            ``duration`` seconds from ``t = 0`` (unchanged).

        Raises
        ------
        ValueError
            If ``duration`` is not a finite number > 0, ``seed`` not an integer >= 0,
            ``t_pre`` not a finite number >= 0, or ``q0`` / ``v0`` not numbers (their
            shape and finiteness are checked by the plant,
            :class:`~servofunnel.sim.bench.integrators.BenchError`).
        """
        duration = _real(duration, "duration")
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be > 0 s, got {duration}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        t_pre = _real(t_pre, "t_pre")
        if not np.isfinite(t_pre) or t_pre < 0:
            raise ValueError(f"t_pre must be a finite number >= 0 s, got {t_pre}")
        q0, v0 = _vector(q0, "q0"), _vector(v0, "v0")
        self._t_start = time.perf_counter()
        lay = self._layout
        k_pre = math.ceil(t_pre / self.dt - 1e-9) if t_pre > 0 else 0
        N = k_pre + round(duration / self.dt) + 1
        need = 16.0 * N * (len(lay.names) + lay.n_w + 8)  # log + W (+ controller columns)
        if need > self.max_memory:
            raise ValueError(
                f"duration {duration:g} s at {self.rate:g} Hz = {N} samples need about "
                f"{need / 2**30:.3g} GiB, above max_memory = {self.max_memory / 2**30:.3g} GiB "
                "(shorten the run or raise max_memory)"
            )
        t_grid = (np.arange(N) - k_pre) * self.dt
        # every column is written (blocks, reference); signal-major storage, so that each
        # block's columns W[:, i:j] are contiguous rows for numpy to write
        W = np.empty((lay.n_w, N)).T
        events: list[Event] = []
        ref = getattr(self.controller, "reference", None)
        failure: Event | None = None
        try:
            self._fill_exogenous(W, t_grid, np.random.default_rng(seed))
        except NewtonFailure as exc:
            y_ref_max = self._y_ref_max(ref, t_grid)  # over the whole grid, as planned
            # The feedforward, solved before the run, has no input for the step ending at
            # exc.t: run the samples before it (as the online solver would have), then end
            # with the failure, its time and residual.
            failure = Event(
                t=float(exc.t),
                kind="newton_failed",
                message=str(exc),
                values={"iterations": float(exc.iterations), "residual": float(exc.residual)},
            )
            N = max(0, min(N, round((exc.t - t_grid[0]) / self.dt) - 1))
            t_grid, W = t_grid[:N], W[:N]
            if N:
                self._fill_exogenous(W, t_grid, np.random.default_rng(seed))
            else:
                return self._result(
                    t_grid,
                    np.zeros((len(lay.names), 0)),
                    "newton_failed",
                    [failure],
                    seed,
                    duration,
                )
        if "reference" in lay.w_slices:
            W[:, lay.w_slices["reference"]] = np.asarray(ref(t_grid)).reshape(N, -1)
        if failure is None:
            y_ref_max = self._y_ref_max_of(W, ref, t_grid)
        X = self.initial_state(q0, v0)
        P = self.parameters(y_ref_max)
        if self.compiled_controller:
            names = lay.names
            log, status_code, k_done = self._run_compiled(t_grid, X, W, P)
        else:
            log, status_code, k_done, names = self._run_python(t_grid, X, W, P)
        _, kinds = self._stop_indices(names)
        log = log[:, :k_done]
        status = "ok"
        if status_code == 1:
            status = "nonfinite"
            events.append(
                Event(
                    t=float(t_grid[k_done - 1]),
                    kind="nonfinite",
                    message=f"plant state became non-finite after t = {t_grid[k_done - 1]:.6g} s",
                    values={},
                )
            )
        elif status_code >= 2:
            status = kinds[status_code - 2]
        if failure is not None and status == "ok":
            status = "newton_failed"
            events.append(failure)
        res = self._result(t_grid[:k_done], log, status, events, seed, duration, names=names)
        return res

    def _y_ref_max_of(self, W: np.ndarray, ref, t_grid: np.ndarray) -> float:
        """``max |y_ref|`` on the grid, read from the exogenous data where it is there.

        The reference columns (Python path) or the controller's ``y_ref`` signal hold
        ``ref(t_grid)`` already: the reference is not evaluated a second time.
        """
        if ref is None:
            return 0.0
        lay = self._layout
        if "reference" in lay.w_slices:
            return float(np.max(np.abs(W[:, lay.w_slices["reference"]])))
        signals = getattr(self.controller, "signals", None)
        if "controller" in lay.w_slices and callable(signals):
            i = lay.w_slices["controller"].start
            for sg in signals():
                if sg.name == "y_ref":
                    return float(np.max(np.abs(W[:, i : i + sg.size])))
                i += sg.size
        return self._y_ref_max(ref, t_grid)

    def _y_ref_max(self, ref, t_grid: np.ndarray) -> float:
        """``max |y_ref|`` on the grid, kept for repeated runs on the same grid."""
        if ref is None:
            return 0.0
        key = (id(ref), len(t_grid), t_grid[0], self.dt)  # the grid: N, its start and dt
        cached = getattr(self, "_y_ref_max_cache", None)
        if cached is not None and cached[0] == key and cached[1] is ref:
            return cached[2]
        value = float(np.max(np.abs(ref(t_grid))))
        self._y_ref_max_cache = (key, ref, value)
        return value

    def _fill_exogenous(self, W: np.ndarray, t_grid: np.ndarray, rng) -> None:
        """Per-sample data of every block on ``t_grid``, into the columns of ``W``."""
        lay = self._layout
        for name in ("plant", "sensor", "controller", "actuator"):
            blk = self.blocks.get(name)
            if blk is not None and blk.n_w:
                blk.exo_into(t_grid, rng, W[:, lay.w_slices[name]])

    def _stop_indices(self, names: tuple[str, ...]) -> tuple[np.ndarray, list[str]]:
        """Log columns whose non-zero value ends a run, and the status each one means."""
        idx, kinds = [], []
        for flag in _STOP_FLAGS:
            if flag == "outside" and not self.stop_on_exit:
                continue
            if flag in names:
                idx.append(names.index(flag))
                kinds.append("left_funnel" if flag == "outside" else flag)
        return np.array(idx, dtype=np.int64), kinds

    def _run_compiled(self, t_grid, X, W, P):
        lay = self._layout
        N = len(t_grid)
        log = np.empty((len(lay.names), N))  # signal-major; read only up to k_done
        stop, _ = self._stop_indices(lay.names)
        loop = self._run_c if self._run_c is not None else self._kernel  # C, else the VM
        return (log, *run_sample_loop(loop, t_grid, X, W, P, log, stop))

    def _run_python(self, t_grid, X, W, P):
        lay = self._layout
        ctrl = self.controller
        N = len(t_grid)
        ctrl.reset(float(t_grid[0]), self.dt)
        cnames = tuple(ctrl.log_names)
        names = lay.names[: 2 * self.model.n_out] + cnames + lay.names[2 * self.model.n_out :]
        log = np.zeros((N, len(names)))
        n_head = 2 * self.model.n_out
        n_c = len(cnames)
        stop, _ = self._stop_indices(names)
        code = 0
        k = 0
        for k in range(N):
            t = float(t_grid[k])
            (y,) = self._measure(t, X, W[k], P)
            u = ctrl.step(t, np.array(y).reshape(-1))
            xn, lg = self._advance(t, X, u, W[k], P)
            lg = lg.reshape(-1)
            log[k, :n_head] = lg[:n_head]
            last = ctrl.last
            flat = np.concatenate(
                [np.atleast_1d(last[nm.split("[")[0]]) for nm in _unique_bases(cnames)]
            )
            log[k, n_head : n_head + n_c] = flat
            log[k, n_head + n_c :] = lg[n_head:]
            hit = [j for j, i in enumerate(stop) if log[k, i] != 0.0]
            if hit:
                code = 2 + hit[0]
                break
            xn = xn.reshape(-1)
            if not np.all(np.isfinite(xn)):
                code = 1
                break
            X[:] = xn
        return log.T, code, k + 1, names

    def _result(self, t, log, status, events, seed, duration, names=None) -> Result:
        names = names or self._layout.names
        signals = (
            _group(tuple(names), log) if len(t) else {n: np.zeros(0) for n in _unique_bases(names)}
        )
        if "e" not in signals and "y_ref" in signals:
            signals["e"] = signals["y"] - signals["y_ref"]
        if "y_ref" in signals and "y_true" in signals:
            signals["e_true"] = signals["y_true"] - signals["y_ref"]
        if not self.stop_on_exit and "outside" in signals and len(t):
            crossings = _funnel_crossings(np.asarray(t), signals, self.controller)
            events.extend(crossings)
            if crossings and status == "ok":
                status = "left_funnel"
        elif status == "left_funnel" and len(t):
            msg, values = _exit_description(np.asarray(t), signals, len(t) - 1, self.controller)
            events.append(Event(t=float(t[-1]), kind="left_funnel", message=msg, values=values))
        if status == "diverged" and len(t):
            yt = np.max(np.abs(np.atleast_2d(signals["y_true"].T).T[-1]))
            uk = np.max(np.abs(np.atleast_2d(signals["u"].T).T[-1])) if "u" in signals else 0.0
            y_limit, u_limit = self._limits
            if uk > u_limit and not yt > y_limit:
                msg = (
                    f"|u| = {uk:.6g} exceeded the command limit {u_limit:.6g} at t = "
                    f"{t[-1]:.6g} s (the controller diverged; the actuator saturates)"
                )
                values = {"u": float(uk), "limit": u_limit}
            else:
                msg = f"|y_true| = {yt:.6g} exceeded the divergence limit at t = {t[-1]:.6g} s"
                values = {"y_true": float(yt)}
            events.append(Event(t=float(t[-1]), kind="diverged", message=msg, values=values))
        if status not in STATUSES:  # pragma: no cover - a status outside the one table
            raise AssertionError(f"simulator produced status {status!r}, not in sim.status")
        ref = getattr(self.controller, "reference", None)
        transient, stationary = run_windows(float(duration), getattr(ref, "tf", None))
        meta = {
            "transient": list(transient),
            "stationary": list(stationary),
            "stop_on_exit": self.stop_on_exit,
            "rate": self.rate,
            "dt": self.dt,
            "duration": float(duration),
            "t_pre": float(-t[0]) if len(t) and t[0] < 0 else 0.0,
            "seed": int(seed),
            "compiled": bool(self.compiled_controller),
            "wall_time": time.perf_counter() - self._t_start,
            "backend": backend(),
            "bench": describe_bench(self.bench),
            "model": getattr(self.model, "name", type(self.model).__name__),
            "controller": type(self.controller).__name__ if self.controller is not None else None,
            "versions": collect_versions(),
        }
        estimate = feedforward_estimate(self.controller)
        if estimate is not None:
            meta["feedforward_estimate"] = estimate
        # the signals are views of this run's log (no copies): nothing else holds it
        return Result(
            t=np.asarray(t), signals=signals, status=status, events=events, meta=meta, copy=False
        )


def _check_measurement_size(sensor: SampleBlock, controller: Any, cblock: Any) -> None:
    """Refuse a controller whose measurement input differs in size from the sensor's output.

    CasADi would otherwise broadcast a one-entry measurement over a longer input (a lone
    ``y`` taken as ``[y, y, y]``), and the Python path would hand ``step`` the wrong size.
    """
    if controller is None:
        return
    n_in = cblock.n_in if cblock is not None else getattr(controller, "n_in", None)
    if n_in is not None and int(n_in) != sensor.n_out:
        raise ValueError(
            f"the controller {type(controller).__name__} takes a measurement of {int(n_in)} "
            f"entries, the bench's sensor delivers {sensor.n_out}; use a sensor that delivers "
            "them or a controller that estimates them (e.g. derivatives='estimate')"
        )


def feedforward_estimate(controller: Any) -> dict[str, Any] | None:
    """The step-doubling error estimate of a controller's offline feedforward solve.

    Parameters
    ----------
    controller : Controller or None
        A controller with a ``feedforward`` (a
        :class:`~servofunnel.core.feedforward.ServoConstraintFeedforward` whose
        ``last_trajectory`` is set, or a table with a ``trajectory``), or a feedforward
        itself.

    Returns
    -------
    dict or None
        ``{"error_estimate_max", "estimate_exceeds", "error_tol", "method", "dt"}`` (the
        maximum in input units, NaN written as ``None``), or ``None`` when there is no
        solved trajectory with an estimate.
    """
    ffw = getattr(controller, "feedforward", controller)
    traj = getattr(ffw, "last_trajectory", None) or getattr(ffw, "trajectory", None)
    if traj is None or getattr(traj, "error_estimate", None) is None:
        return None
    est = float(traj.error_estimate_max)
    return {
        "error_estimate_max": est if np.isfinite(est) else None,
        "estimate_exceeds": bool(traj.estimate_exceeds),
        "error_tol": getattr(ffw, "error_tol", None),
        "method": traj.method,
        "dt": float(traj.dt),
    }


_CODE = "given in code"


def _plain(v: Any) -> Any:
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray) and v.size <= 64:
        return v.tolist()
    if isinstance(v, (list, tuple)) and len(v) <= 64:
        items = [_plain(x) for x in v]
        return items if all(x is not _SKIP for x in items) else _SKIP
    return _SKIP


_SKIP = object()


def _values_of(obj: Any, prefix: str, out: dict[str, dict[str, Any]]) -> None:
    """Every plain public attribute of ``obj`` as ``prefix.name`` (one level of parts)."""
    attrs = getattr(obj, "__dict__", None)
    if attrs is None and hasattr(obj, "__dataclass_fields__"):
        attrs = {k: getattr(obj, k) for k in obj.__dataclass_fields__}
    for k, v in (attrs or {}).items():
        if k.startswith("_"):
            continue
        pv = _plain(v)
        if pv is not _SKIP:
            out[f"{prefix}.{k}"] = {"value": pv, "source": _CODE}


def describe_bench(bench: Any) -> dict[str, dict[str, Any]]:
    """Every value of a bench with its source, for a run's metadata.

    Parameters
    ----------
    bench : Bench
        The simulated bench.

    Returns
    -------
    dict
        ``{name: {"value": ..., "source": ...}}``: the bench's own ``description`` (a
        preset such as :func:`~servofunnel.sim.bench.torsional_bench` documents every
        value) if it has one; for a bench composed in code, the model's name and
        parameters, the plant's integrator, substeps and friction elements, and the plain
        attributes of actuator and sensor, each with source ``"given in code"``.
    """
    own = dict(getattr(bench, "description", None) or {})
    if own:
        return own
    out: dict[str, dict[str, Any]] = {}
    model = getattr(bench, "model", None)
    if model is not None:
        out["model"] = {"value": getattr(model, "name", type(model).__name__), "source": _CODE}
    plant = getattr(bench, "plant", None)
    if plant is not None:
        names = getattr(model, "param_names", ())
        for name, value in zip(names, np.asarray(getattr(plant, "p", ())).ravel()):
            out[f"model.{name}"] = {"value": float(value), "source": _CODE}
        table = getattr(plant, "table", None)  # the integrator, by its name
        if getattr(table, "name", None):
            out["plant.method"] = {"value": str(table.name), "source": _CODE}
        substeps = _plain(getattr(plant, "substeps", None))
        if substeps is not _SKIP and substeps is not None:
            out["plant.substeps"] = {"value": substeps, "source": _CODE}
        for j, fr in enumerate(getattr(plant, "friction", ()) or ()):
            _values_of(fr, f"plant.friction[{j}]", out)
    for part in ("actuator", "sensor"):
        obj = getattr(bench, part, None)
        if obj is not None:
            out[part] = {"value": type(obj).__name__, "source": _CODE}
            _values_of(obj, part, out)
    return out


def _real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)


def _vector(value: Any, name: str) -> np.ndarray | None:
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of numbers, got {value!r}") from None
    return arr


def _exit_description(
    t: np.ndarray, signals: dict[str, np.ndarray], k: int, controller: Any
) -> tuple[str, dict[str, float]]:
    """Message and values of a funnel exit at sample ``k``: the controller names the error
    variable that reached its bound (``||w_3|| = 1`` for a higher-order funnel), else
    ``||e||`` against ``psi``."""
    e = np.asarray(signals["e"]).reshape(len(t), -1)
    psi = np.asarray(signals.get("psi", np.full(len(t), np.nan))).reshape(len(t), -1)[:, 0]
    values = {"e_norm": float(np.linalg.norm(e[k])), "psi": float(psi[k])}
    describe = getattr(controller, "violation", None)
    if callable(describe):
        at_k = {n: np.asarray(v).reshape(len(t), -1)[k] for n, v in signals.items()}
        try:
            v = describe(float(t[k]), signals=at_k)
        except (KeyError, IndexError, TypeError, ValueError):  # signals it does not log
            v = None
        if v is not None and getattr(v, "variable", "||e||") != "||e||":
            values.update(value=float(v.value), bound=float(v.bound))
            return (
                f"{v.variable} = {v.value:.6g} reached its bound {v.bound:.6g} at "
                f"t = {t[k]:.6g} s (|e| = {values['e_norm']:.6g}, psi = {values['psi']:.6g})",
                values,
            )
    return (
        f"|e| = {values['e_norm']:.6g} reached psi = {values['psi']:.6g} at t = {t[k]:.6g} s",
        values,
    )


def _funnel_crossings(
    t: np.ndarray, signals: dict[str, np.ndarray], controller: Any = None
) -> list[Event]:
    """Every exit from the funnel (``left_funnel``) and re-entry (``reentered_funnel``).

    Uses the controller's ``outside`` flag; the controller names the variable at an exit.
    """
    out = np.asarray(signals["outside"]).reshape(len(t), -1)[:, 0] != 0.0
    prev = np.concatenate([[False], out[:-1]])
    e = np.asarray(signals["e"]).reshape(len(t), -1)
    psi = np.asarray(signals.get("psi", np.full(len(t), np.nan))).reshape(len(t), -1)[:, 0]
    events = []
    for k in np.flatnonzero(out != prev):
        en, pk, tk = float(np.linalg.norm(e[k])), float(psi[k]), float(t[k])
        if out[k]:
            kind, msg = "left_funnel", _exit_description(t, signals, int(k), controller)[0]
            msg += " (the run continued: stop_on_exit = false)"
        else:
            kind, msg = "reentered_funnel", f"|e| = {en:.6g} back below psi = {pk:.6g}"
            msg += f" at t = {tk:.6g} s"
        events.append(Event(t=tk, kind=kind, message=msg, values={"e_norm": en, "psi": pk}))
    return events


def _unique_bases(names) -> list[str]:
    seen: list[str] = []
    for nm in names:
        base = nm.split("[")[0]
        if base not in seen:
            seen.append(base)
    return seen


def simulate(
    bench: Any,
    controller: Controller,
    rate: float,
    duration: float,
    seed: int = 0,
    *,
    substeps: int | None = None,
    q0=None,
    v0=None,
    stop_on_exit: bool = True,
    divergence_limit: float | None = None,
) -> Result:
    """Simulate ``controller`` on ``bench`` at ``rate`` Hz for ``duration`` s.

    Convenience for ``Simulator(bench, controller, rate, ...).run(duration, seed)``.
    Building compiles the composed sample map once (cached on disk by content, so a
    later process reuses it); keep a :class:`Simulator` to run many times.

    Parameters
    ----------
    bench : Bench
        Simulated bench (true plant, sensor chain, actuator).
    controller : Controller
        The controller; its reference defines ``y_ref`` and ``e``.
    rate : float
        Sampling rate in Hz.
    duration : float
        Simulated time in s.
    seed : int
        Seed of all randomness (measurement noise); equal seeds give bit-equal runs.
    substeps : int, optional
        Plant substeps per sample (default: the bench's).
    q0, v0 : array_like, optional
        Plant initial state (default: the bench's, at rest).
    stop_on_exit : bool
        End the run when the error leaves the funnel.
    divergence_limit : float, optional
        Magnitude of the true output beyond which the run counts as diverged.

    Returns
    -------
    Result
    """
    sim = Simulator(
        bench,
        controller,
        rate,
        substeps=substeps,
        stop_on_exit=stop_on_exit,
        divergence_limit=divergence_limit,
    )
    return sim.run(duration, seed, q0=q0, v0=v0)
