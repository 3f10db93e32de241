"""The true plant of the simulated bench: fixed-substep explicit Runge-Kutta with friction.

:class:`Plant` turns a :class:`~servofunnel.core.model.MultibodyModel` (with its *true*
parameters) and optional dry-friction elements into a
:class:`~servofunnel.core.blocks.SampleBlock` that advances the continuous state over one
sampling period ``[t_k, t_k + dt)``:

* state ``x = [q; v; stuck]``: coordinates, velocities, then one stick indicator per
  friction element (1.0 while that coordinate sticks, else 0.0);
* input ``inp``: the torque (generalised input ``u`` of the model) for each of the
  ``substeps`` substeps, ``substeps * m`` entries, substep-major (the actuator block's
  output);
* output: empty; log: the mean friction force of each friction element over the period
  (the friction impulse divided by ``dt``, names ``friction`` or ``friction[i]``);
* parameters ``p = [true model parameters; Fc, Fs, vs, viscous of each friction
  element; derived entries; dt]``, so one compiled kernel serves every parameter value
  and every rate (the substep ``h = dt / substeps`` is computed in the compiled code; the
  substep count is structure). The derived entries are never given by the user: they
  are computed from the model parameters by :meth:`Plant.block_parameters` (see
  *Parameter-only quantities*); change the parameters through a new :class:`Plant`,
  not by editing the model entries of ``p``.

Integration
-----------
``substeps`` equal substeps of one explicit Runge-Kutta method (a
:class:`~servofunnel.sim.bench.integrators.ButcherTable`), the torque held constant on each
substep. Never adaptive: the cost per sample and the size of the symbolic sample map are
fixed, and results are bit-reproducible.

Accuracy without friction, measured against the exact zero-order-hold solution
(``expm`` of the augmented matrix) for the torsional oscillator with its nominal
parameters, random torques ``|u| <= 1`` N m held over each sample, 2 s from
``x0 = (0.05, -0.05, 0.1, 0)`` (velocities reach 1.27 rad/s); max-norm error over all
samples and the whole state (see ``tests/bench/test_plant.py``):

===========  =========  ==========  ==========
method       substeps   1 kHz       2 kHz
===========  =========  ==========  ==========
rk4          4          3.8e-10     2.3e-11
rk4          2          6.1e-09     3.8e-10
rk4          1          9.8e-08     6.0e-09
rk3          4          3.4e-07     4.2e-08
heun         4          2.3e-04     5.7e-05
euler        4          1.3e-01     6.3e-02
===========  =========  ==========  ==========

rk4 with 4 substeps (the default) is accurate to a relative 3e-10 (1 kHz) and 2e-11
(2 kHz), six orders of magnitude below one encoder count. The convergence orders
measured by halving the substep (500 Hz, 4 -> 8 -> 16 substeps) are 1.04, 2.00, 3.00,
4.00 for euler, heun, rk3, rk4.

Stick-slip friction (one symbolic function, no chattering)
----------------------------------------------------------
For the friction coordinates ``i`` (selection matrix ``E``, ``G = E^T M^{-1} E``), every
substep does:

1. **Mode.** A coordinate sticks iff its velocity is exactly zero (the indicator in the
   state mirrors this). For the sticking set ``D = diag(stuck)`` the constraint forces
   ``lambda`` that keep their accelerations zero solve the masked system
   ``(D G D + (I - D)) lambda = -D E^T M^{-1} F``, where ``F = f + B u + E F_slip``
   includes the slip friction of the other friction coordinates. A sticking coordinate
   with ``|lambda_i| > Fs_i`` breaks away in direction ``s_i = sign(-lambda_i)`` (the
   direction of the net applied force). This is repeated ``n_f`` times (once per friction
   element), so a breakaway that changes the load on another stuck coordinate is seen in
   the same substep; for a single friction element the decision is exact, for several it
   is a fixed-point approximation of the complementarity problem (each pass only
   releases).
2. **Stages.** The Runge-Kutta stages use the mode fixed at the start of the substep:
   slipping coordinates feel ``F_slip = -s_i (Fc + (Fs - Fc) exp(-(v/vs)^2)) - c_v v``
   with ``s_i`` held (smooth inside the stages); sticking coordinates get the constraint
   force recomputed at each stage and their acceleration set to exactly zero, so their
   velocity stays exactly 0 and their coordinate keeps its value to the bit.
3. **Stop.** A slipping coordinate whose velocity reaches zero or changes sign over the
   substep (``s_i v_i <= 0``) stops inside it. The crossing instant ``theta h`` is the
   root of the quadratic through ``v_i(0)``, ``v_i'(0)`` and ``v_i(h)`` (linear
   interpolation if the coordinate does not decelerate at the start; both exact for a
   constant deceleration), and the substep is split there: slip over ``[0, theta h]``,
   stuck at ``theta h``, then the remainder ``(1 - theta) h`` with a fresh mode decision
   (stay stuck, or break away in the reverse direction). Whenever a coordinate becomes
   stuck, an impulse through the mass matrix, ``Delta v = M^{-1} E P`` with
   ``(D' G D' + (I - D')) P = -D' v_f`` (``D'`` = sticking or stopping), sets its velocity
   to zero while keeping the already stuck ones at zero; the velocity is then set to
   exactly 0. The impulse only removes the interpolation error of the crossing (measured
   on the torsional bench: below 1e-7 rad/s, i.e. a few 1e-5 N m averaged over a
   sample).

A stuck coordinate is re-examined at the start of every substep, so it breaks away within
one substep of the moment the load exceeds ``Fs`` (inside that substep the holding force
may exceed ``Fs`` by the load change over one substep) and, while the load stays below,
never moves: there is no chattering around zero velocity. The cost is three stage
sequences per substep (the full substep and the two parts of a split one, selected by
``casadi.if_else``); everything is one SX expression, generated and compiled like any
other block.

Parameter-only quantities
-------------------------
Where the mass matrix does not depend on ``q`` (checked symbolically,
``casadi.depends_on(M, q)``; the torsional oscillator, mass-spring chains), everything the
map needs that depends on the parameters alone is computed once per run instead of in
every Runge-Kutta stage of every substep: ``M^{-1}`` (``casadi.solve`` of the model's own
symbolic ``M``, its structural nonzeros) and the masked solves' inverses: with
``G = E^T M^{-1} E``, ``G_SS^{-1}`` for every non-empty stuck set ``S`` (``1 / G`` for
one friction element; ``2**n_f - 1`` sets, up to four elements; the stuck set itself is
known only in the loop, which selects the product for it). They are the *derived
entries* of ``p``, evaluated by a CasADi function of the model parameters in
:meth:`Plant.block_parameters` (so at every build and rebind of a simulator); the stages
then multiply where they solved (divided). Beyond four friction elements only ``M^{-1}``
is hoisted and the small masked solve stays. For a ``q``-dependent mass matrix nothing
changes.

Rounding: a product with a rounded reciprocal is not the quotient, so results are
deterministic and reproducible but not bit-identical to the versions that solved in the
loop (``Plant(..., hoist=False)`` keeps that arithmetic, bit for bit). Measured on
15 s runs, seeds 0, 3, 17 (the torsional bench at 2 kHz with the README's combined
controller; its equal-physics variant; a funnel-only run at 1 kHz with ``I1 = 0.15``,
``Fc = 1.5``), maximum differences from the division arithmetic: full bench ``u``, ``y``
bit-identical (encoder quantisation), ``q`` 1.1e-12 rad, ``v`` 4.2e-12 rad/s; equal
physics ``u`` 2.6e-13 N m, ``y`` 1.8e-13, ``q`` 2.3e-13 rad; 1 kHz funnel run ``u``, ``y``
bit-identical, ``q`` 2.0e-12 rad. The cost: the warm 15 s 2 kHz equal-physics run went
from about 7.0 ms to 5.4 ms CPU, the full bench from about 9.3 ms to 8.0 ms.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock, cached_function, make_block
from servofunnel.core.model import MultibodyModel
from servofunnel.core.protocols import expand_names
from servofunnel.sim.bench.friction import CoulombFriction
from servofunnel.sim.bench.integrators import BenchError, ButcherTable, butcher_table

__all__ = ["Plant"]

_MAX_HOISTED_MASKS = 4
"""Up to this many friction elements the masked solves' inverses are derived parameters
(``2**n_f - 1`` stuck sets); beyond, ``G`` is hoisted and the masked solve stays."""


def _positive_dt(dt: float) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise BenchError(f"dt must be a number of seconds, got {dt!r}") from None
    if not np.isfinite(dt) or dt <= 0:
        raise BenchError(f"dt must be finite and > 0 s, got {dt}")
    return dt


def _substeps(n, label: str = "substeps") -> int:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise BenchError(f"{label} must be an integer >= 1, got {n!r}")
    return int(n)


class Plant:
    """The true plant: model, true parameters, friction, fixed-step integrator.

    Parameters
    ----------
    model : MultibodyModel
        The plant's model (symbolic); the bench's *true* dynamics.
    p : array_like, optional
        True parameter values, ``model.param_names`` order. Default
        ``model.p_default`` (the nominal values: the plant equals the nominal model
        unless told otherwise).
    friction : sequence of CoulombFriction
        Dry-friction elements, at most one per coordinate. Default none.
    method : str or ButcherTable
        Explicit Runge-Kutta method (``euler``, ``heun``, ``rk3``, ``rk4``). Default
        ``rk4``: for the smooth, lightly damped dynamics of a multibody system the
        classical fourth-order method is the cheapest one that is exact to rounding at
        the control rates used here (see the accuracy table in the module docstring).
    substeps : int
        Fixed substeps per sampling period (>= 1). Default 4: with rk4 the error at
        1-2 kHz is at rounding level, and the friction stop/breakaway instants are
        resolved to a quarter of a sampling period.
    hoist : bool
        Where the mass matrix does not depend on ``q``, compute ``M^{-1}`` (and the
        friction solves' inverses) once per run as derived parameters, so the loop
        multiplies instead of solving (default). ``False`` keeps the solves in every
        stage: the arithmetic of earlier versions, bit for bit (see the module
        docstring, *Parameter-only quantities*).

    Raises
    ------
    BenchError
        For a wrong parameter vector, an unknown method, ``substeps < 1``, a friction
        element that is not a :class:`CoulombFriction`, names an unknown coordinate, or
        two elements on the same coordinate.
    """

    def __init__(
        self,
        model: MultibodyModel,
        p: Sequence[float] | np.ndarray | None = None,
        friction: Sequence[CoulombFriction] = (),
        method: str | ButcherTable = "rk4",
        substeps: int = 4,
        hoist: bool = True,
    ):
        if not isinstance(model, MultibodyModel):
            raise BenchError(f"Plant.model must be a MultibodyModel, got {type(model).__name__}")
        self.model = model
        if p is None:
            pv = model.p_default.copy()
        else:
            pv = np.asarray(p, dtype=float).reshape(-1)
            if pv.shape != model.p_default.shape:
                raise BenchError(
                    f"Plant.p must have {model.p_default.size} entries "
                    f"({list(model.param_names)}), got {pv.size}"
                )
            if not np.all(np.isfinite(pv)):
                raise BenchError("Plant.p must be finite")
        self.p = pv
        model.check_mass_matrix(model.q0, pv)
        friction = tuple(friction)
        for i, fr in enumerate(friction):
            if not isinstance(fr, CoulombFriction):
                raise BenchError(
                    f"Plant.friction[{i}] must be a CoulombFriction, got {type(fr).__name__}"
                )
        idx = tuple(fr.resolve(model.coordinate_names) for fr in friction)
        if len(set(idx)) != len(idx):
            raise BenchError(
                f"Plant.friction: at most one element per coordinate, got coordinates {idx}"
            )
        self.friction = friction
        self.friction_index = idx
        self.table = butcher_table(method)
        self.substeps = _substeps(substeps)
        q = ca.SX.sym("q", model.n)
        pm = ca.SX.sym("pm", model.p_default.size)
        self.constant_mass = not ca.depends_on(model.functions["M"](q, pm), q)
        """Whether the mass matrix is independent of ``q`` (checked symbolically)."""
        self.hoisted = bool(hoist) and self.constant_mass
        """Whether ``M^{-1}`` is a derived entry of the block's parameters (see
        :meth:`derived`): ``hoist`` and :attr:`constant_mass`."""

    # ------------------------------------------------------------------ helpers
    @property
    def n_x(self) -> int:
        """Length of the plant state ``[q; v; stuck]``."""
        return 2 * self.model.n + len(self.friction)

    @property
    def block_p(self) -> np.ndarray:
        """The block's parameter vector: true model parameters, then friction parameters."""
        parts = [self.p] + [fr.params() for fr in self.friction]
        return np.concatenate(parts) if parts else np.zeros(0)

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of the entries of :attr:`block_p`."""
        names = list(self.model.param_names)
        for i in self.friction_index:
            cname = self.model.coordinate_names[i]
            names += [f"friction[{cname}].{k}" for k in CoulombFriction.param_names]
        return tuple(names)

    def _derived_expressions(self, pm) -> tuple[ca.Sparsity, ca.SX]:
        """The parameter-only quantities of a constant mass matrix, as SX of ``pm``.

        Returns the sparsity of ``M^{-1}`` and the derived vector: the nonzeros of
        ``M^{-1}`` (``casadi.solve`` of the model's own symbolic ``M``, so there is one
        source of truth), then, with up to :data:`_MAX_HOISTED_MASKS` friction elements,
        for every non-empty stuck set ``S`` (bit ``j`` of ``mask`` set for element ``j``,
        masks in increasing order) the entries of ``G_SS^{-1}`` (column-major), with
        ``G = E^T M^{-1} E``: the masked solves' inverses (``1 / G_jj`` for one element).
        Empty for a ``q``-dependent mass matrix.
        """
        n = self.model.n
        if not self.hoisted:
            return ca.Sparsity(n, n), ca.SX(0, 1)
        M = self.model.functions["M"](ca.SX.sym("q", n), pm)
        Minv = ca.solve(M, ca.SX.eye(n))
        parts = [Minv.nz[:]] if Minv.nnz() else []
        for S in self._stuck_sets():
            cs = [self.friction_index[j] for j in S]
            G_SS = ca.densify(Minv[cs, cs])
            inv = 1.0 / G_SS if len(S) == 1 else ca.solve(G_SS, ca.SX.eye(len(S)))
            parts.append(ca.vec(ca.densify(inv)))
        d = ca.vertcat(*parts) if parts else ca.SX(0, 1)
        return Minv.sparsity(), d

    def _stuck_sets(self) -> list[tuple[int, ...]]:
        """The non-empty stuck sets whose masked-solve inverse is hoisted (by mask)."""
        nf = len(self.friction_index)
        if nf > _MAX_HOISTED_MASKS:
            return []
        return [tuple(j for j in range(nf) if mask >> j & 1) for mask in range(1, 2**nf)]

    def _hoisted(self, pd) -> tuple[ca.SX, dict | None] | None:
        """``(M^{-1}, {stuck set: G_SS^{-1}} or None)`` as SX of the derived entries
        ``pd``; ``None`` unless :attr:`hoisted`."""
        if not self.hoisted:
            return None
        sp, _ = self._derived_expressions(ca.SX.sym("pm", self.model.p_default.size))
        k = sp.nnz()
        Minv = ca.SX(sp, pd[:k]) if k else ca.SX(sp)
        sets = self._stuck_sets()
        if not sets:
            return Minv, None
        ginv = {}
        for S in sets:
            m = len(S)
            ginv[S] = ca.reshape(pd[k : k + m * m], m, m)
            k += m * m
        return Minv, ginv

    @property
    def n_derived(self) -> int:
        """Number of derived parameter entries (0 unless :attr:`hoisted`)."""
        return int(self._derived_function().size1_out(0))

    def _derived_function(self) -> ca.Function:
        fns = self.model.functions
        key = (
            "plant_derived",
            self.hoisted,
            fns["M"].serialize(),
            self.model.p_default.size,
            tuple(self.friction_index),
        )

        def build() -> ca.Function:
            pm = ca.SX.sym("pm", self.model.p_default.size)
            return ca.Function("plant_derived", [pm], [self._derived_expressions(pm)[1]])

        return cached_function(key, build)

    def derived(self) -> np.ndarray:
        """The derived entries of the block's parameters, computed from :attr:`p`.

        Where the mass matrix does not depend on ``q``, everything the sample map needs
        that depends only on the parameters is computed here once per run (per
        :meth:`block_parameters`) instead of in every Runge-Kutta stage: the nonzeros of
        ``M^{-1}`` and the masked solves' inverses ``G_SS^{-1}`` (``1 / G`` for one
        friction element). The loop then multiplies where it divided.

        Returns
        -------
        numpy.ndarray
            The derived vector (empty unless :attr:`hoisted`: a ``q``-dependent mass
            matrix, or ``hoist=False``).

        Raises
        ------
        BenchError
            If an entry is not finite (a singular mass matrix).
        """
        d = np.asarray(self._derived_function()(self.p), dtype=float).reshape(-1)
        if not np.all(np.isfinite(d)):
            raise BenchError(f"Plant: M^-1 of the parameters {self.p.tolist()} is not finite")
        return d

    def x0(self, q0=None, v0=None) -> np.ndarray:
        """Return the full plant state for coordinates ``q0`` and velocities ``v0``.

        Parameters
        ----------
        q0, v0 : array_like, optional
            ``n`` entries each; default ``model.q0`` and ``model.v0``.

        Returns
        -------
        numpy.ndarray
            ``[q0; v0; stuck]`` with ``stuck_i = 1`` where the friction coordinate's
            velocity is exactly zero.

        Raises
        ------
        BenchError
            If a vector has the wrong length or non-finite entries.
        """
        n = self.model.n
        out = []
        for label, val, default in (("q0", q0, self.model.q0), ("v0", v0, self.model.v0)):
            arr = default.copy() if val is None else np.asarray(val, dtype=float).reshape(-1)
            if arr.shape != (n,):
                raise BenchError(f"Plant.x0: {label} must have {n} entries, got {arr.size}")
            if not np.all(np.isfinite(arr)):
                raise BenchError(f"Plant.x0: {label} must be finite")
            out.append(arr)
        stuck = np.array([1.0 if out[1][i] == 0.0 else 0.0 for i in self.friction_index])
        return np.concatenate([out[0], out[1], stuck])

    # ---------------------------------------------------------------- symbolics
    def _dynamics(self, q, v, tau, pm):
        fns = self.model.functions
        M = fns["M"](q, pm)
        F0 = fns["f"](q, v, pm) + ca.mtimes(fns["B"](q, pm), tau)
        return M, F0

    def _masked_solve(self, G, d, rhs, ginv=None):
        """Solve ``(D G D + I - D) z = D rhs``; entries outside the mask are exactly 0.

        With ``ginv`` (``{stuck set S: G_SS^{-1}}``, derived parameters) it multiplies:
        ``z_S = G_SS^{-1} rhs_S`` for the stuck set the mask ``d`` selects.
        """
        nf = len(d)
        if ginv is not None:
            z = [ca.SX(0.0) for _ in range(nf)]
            for S, inv in ginv.items():
                on = [d[j] if j in S else ca.logic_not(d[j]) for j in range(nf)]
                cond = on[0]
                for c in on[1:]:
                    cond = ca.logic_and(cond, c)
                zs = ca.mtimes(inv, ca.vertcat(*[rhs[j] for j in S]))
                for r, j in enumerate(S):
                    z[j] = ca.if_else(cond, zs[r], z[j])
            return ca.vertcat(*z)
        if nf == 1:
            z = [ca.if_else(d[0], rhs[0] / G[0, 0], 0.0)]
            return ca.vertcat(*z)
        D = ca.diag(ca.vertcat(*d))
        K = ca.mtimes([D, G, D]) + ca.SX.eye(nf) - D
        z = ca.solve(K, ca.mtimes(D, rhs))
        return ca.vertcat(*[ca.if_else(d[i], z[i], 0.0) for i in range(nf)])

    def _phase(self, q, v, tau, pm, pf, h, force_stop=None, frac=None, hoist=None):
        """Integrate over ``h`` with the mode decided at the start (steps 1-3 of the scheme).

        Returns ``(q, v, stuck, friction impulse, stopped, theta)``: ``stopped[j]`` marks
        coordinates that stopped during the phase, ``theta[j]`` their crossing instant as a
        fraction of ``h`` (linear interpolation of the velocity; 1 where none stopped).
        ``force_stop[j]`` ends the phase with coordinate ``j`` stuck even without a sign
        change (used to end the first part of a split substep exactly at the crossing).
        With ``frac`` the phase is ``frac * h`` long (a part of a split substep; see
        :meth:`ButcherTable.step <servofunnel.sim.bench.integrators.ButcherTable.step>`).
        ``hoist = (M^{-1}, {S: G_SS^{-1}})`` (see :meth:`_hoisted`) replaces the solves
        with ``M`` and the masked solves by products (constant mass matrix).
        """
        model = self.model
        n = model.n
        idx = self.friction_index
        nf = len(idx)
        E = np.zeros((n, nf))
        for j, i in enumerate(idx):
            E[i, j] = 1.0
        E = ca.DM(E)

        def slip_forces(vv, d, s):
            return ca.vertcat(
                *[
                    ca.if_else(
                        d[j],
                        0.0,
                        CoulombFriction.slip_force(
                            vv[i], s[j], pf[j], self.friction[j].Fs != self.friction[j].Fc
                        ),
                    )
                    for j, i in enumerate(idx)
                ]
            )

        ginv = None
        if hoist is not None:
            Minv, ginv = hoist
            MinvE_c = ca.mtimes(Minv, E)
            G_c = ca.mtimes(E.T, MinvE_c)

        def constraint(qq, vv, d, s):
            M, F0 = self._dynamics(qq, vv, tau, pm)
            if hoist is None:
                X = ca.solve(M, ca.horzcat(F0, E))
                a0, MinvE = X[:, 0], X[:, 1:]
                G = ca.mtimes(E.T, MinvE)
            else:
                a0, MinvE, G = ca.mtimes(Minv, F0), MinvE_c, G_c
            Fs_ = slip_forces(vv, d, s)
            bf = ca.mtimes(E.T, a0) + ca.mtimes(G, Fs_)
            lam = self._masked_solve(G, d, -bf, ginv)
            return a0, MinvE, Fs_, lam

        # 1. mode at the start of the phase
        d = [v[i] == 0 for i in idx]
        s = [ca.sign(v[i]) for i in idx]
        for _ in range(nf):
            _, _, _, lam = constraint(q, v, d, s)
            exceed = [ca.logic_and(d[j], ca.fabs(lam[j]) > pf[j][1]) for j in range(nf)]
            s = [ca.if_else(exceed[j], ca.sign(-lam[j]), s[j]) for j in range(nf)]
            d = [ca.if_else(exceed[j], 0.0, d[j]) for j in range(nf)]

        # 2. Runge-Kutta stages with the mode held; y = [q; v; friction impulse]
        def rhs(_t, y):
            qq, vv = y[:n], y[n : 2 * n]
            a0, MinvE, Fs_, lam = constraint(qq, vv, d, s)
            a = a0 + ca.mtimes(MinvE, Fs_ + lam)
            a = ca.vertcat(*[a[k] for k in range(n)])
            for j, i in enumerate(idx):
                a[i] = ca.if_else(d[j], 0.0, a[i])
            return ca.vertcat(vv, a, Fs_ + lam)

        y = self.table.step(rhs, 0.0, ca.vertcat(q, v, ca.SX.zeros(nf)), h, frac)
        if frac is not None:
            h = frac * h
        q1 = ca.vertcat(*[y[k] for k in range(n)])
        v1 = ca.vertcat(*[y[n + k] for k in range(n)])
        J = y[2 * n :]
        for j, i in enumerate(idx):
            q1[i] = ca.if_else(d[j], q[i], q1[i])
            v1[i] = ca.if_else(d[j], 0.0, v1[i])

        # 3. stop: a slipping coordinate that reached zero velocity or reversed
        stop = [ca.logic_and(ca.logic_not(d[j]), s[j] * v1[i] <= 0) for j, i in enumerate(idx)]
        # crossing instant: root of the quadratic through v(0), v'(0) and v(h); linear
        # interpolation where the quadratic does not apply (no deceleration at the start)
        a_start = rhs(0.0, ca.vertcat(q, v, ca.SX.zeros(nf)))[n : 2 * n]
        theta = []
        for j, i in enumerate(idx):
            sv0, sv1, sa0 = s[j] * v[i], s[j] * v1[i], s[j] * a_start[i] * h
            lin = sv0 / (sv0 - sv1)
            c2 = sv1 - sv0 - sa0
            disc = sa0 * sa0 - 4.0 * c2 * sv0
            quad = 2.0 * sv0 / (-sa0 + ca.sqrt(ca.fmax(disc, 0.0)))
            th = ca.if_else(ca.logic_and(sa0 < 0, disc >= 0), quad, lin)
            theta.append(ca.if_else(stop[j], ca.fmin(1.0, ca.fmax(0.0, th)), 1.0))
        if force_stop is not None:
            stop = [
                ca.logic_or(stop[j], ca.logic_and(ca.logic_not(d[j]), force_stop[j]))
                for j in range(nf)
            ]
        d2 = [ca.logic_or(d[j], stop[j]) for j in range(nf)]
        any_stop = stop[0]
        for j in range(1, nf):
            any_stop = ca.logic_or(any_stop, stop[j])
        if hoist is None:
            M1 = self.model.functions["M"](q1, pm)
            MinvE1 = ca.solve(M1, E)
            G1 = ca.mtimes(E.T, MinvE1)
        else:
            MinvE1, G1 = MinvE_c, G_c
        vf = ca.vertcat(*[v1[i] for i in idx])
        P = self._masked_solve(G1, d2, -vf, ginv)
        v1 = ca.if_else(any_stop, v1 + ca.mtimes(MinvE1, P), v1)
        v1 = ca.vertcat(*[v1[k] for k in range(n)])
        for j, i in enumerate(idx):
            v1[i] = ca.if_else(d2[j], 0.0, v1[i])
        J = J + ca.if_else(any_stop, P, ca.SX.zeros(nf))
        stuck = ca.vertcat(*[ca.if_else(d2[j], 1.0, 0.0) for j in range(nf)])
        return q1, v1, stuck, J, stop, theta, any_stop

    def _substep_function(self) -> ca.Function:
        """One substep with stick-slip friction as a function with a real branch.

        ``substep(q, v, tau, pm, pf, pd, h) -> (q, v, stuck, friction impulse)`` (the
        substep length ``h`` and the derived entries ``pd`` are inputs, so one function
        serves every rate and parameter value). If a
        coordinate stops inside the substep, the substep is split at the (first)
        crossing instant: slip up to the crossing, stuck there, then the remainder with
        a fresh mode decision (stay stuck, or break away in the other direction).

        The split costs two more stage sequences but is rare (a stop or reversal), so it
        is generated as a short-circuit conditional: the compiled code evaluates it only
        in the substeps that need it, not in every substep as a symbolic ``if_else``
        would.
        """
        model = self.model
        n, m = model.n, model.m
        nf = len(self.friction_index)
        q, v = ca.SX.sym("q", n), ca.SX.sym("v", n)
        tau, pm = ca.SX.sym("tau", m), ca.SX.sym("pm", model.p_default.size)
        pfs = ca.SX.sym("pf", 4 * nf)
        pf = [pfs[4 * j : 4 * j + 4] for j in range(nf)]
        nd = self.n_derived
        pd = ca.SX.sym("pd", nd)
        hoist = self._hoisted(pd)
        h = ca.SX.sym("h")
        qA, vA, stA, JA, stopA, thA, anyA = self._phase(q, v, tau, pm, pf, h, hoist=hoist)
        th = thA[0]
        for j in range(1, nf):
            th = ca.fmin(th, thA[j])
        first = ca.vertcat(*[ca.logic_and(stopA[j], thA[j] <= th) for j in range(nf)])
        # common subexpressions (e.g. the first stage and the crossing's start slope) once
        outA = ca.cse([ca.vertcat(qA, vA, stA, JA), th, first, anyA])
        fA = ca.Function("plant_slip", [q, v, tau, pm, pfs, pd, h], outA)
        ths, firsts = ca.SX.sym("th"), ca.SX.sym("first", nf)
        fstop = [firsts[j] for j in range(nf)]
        # the parts ths h and (1 - ths) h, as fractions of h (see ButcherTable.step)
        qB, vB, _, JB, _, _, _ = self._phase(
            q, v, tau, pm, pf, h, force_stop=fstop, frac=ths, hoist=hoist
        )
        qC, vC, stC, JC, _, _, _ = self._phase(qB, vB, tau, pm, pf, h, frac=1.0 - ths, hoist=hoist)
        # both branches are SX functions of the same arguments (the slip phase's output
        # ``A`` unused by the split): no MX wrapper copying inputs and outputs
        A = ca.SX.sym("slip", outA[0].numel())
        args = [q, v, tau, pm, pfs, pd, h, A, ths, firsts]
        keep = ca.Function("plant_keep", args, [A])
        split = ca.Function("plant_split", args, [ca.cse(ca.vertcat(qC, vC, stC, JB + JC))])
        Q, V = ca.MX.sym("q", n), ca.MX.sym("v", n)
        T, PM, PF = ca.MX.sym("tau", m), ca.MX.sym("pm", pm.numel()), ca.MX.sym("pf", 4 * nf)
        PD, H = ca.MX.sym("pd", nd), ca.MX.sym("h")
        outA, thM, firstM, anyM = fA(Q, V, T, PM, PF, PD, H)
        # the branch is a conditional *function* of the slip phase's outputs, so the slip
        # phase is evaluated once (a short-circuit ``if_else`` of expressions would
        # re-evaluate it inside the chosen branch)
        branch = ca.Function.conditional("plant_branch", [keep], split)
        out = branch(anyM, Q, V, T, PM, PF, PD, H, outA, thM, firstM)
        return ca.Function("plant_substep", [Q, V, T, PM, PF, PD, H], [out])

    def _substep_smooth(self, q, v, tau, pm, h, hoist=None):
        n = self.model.n

        def rhs(_t, y):
            qq, vv = y[:n], y[n:]
            M, F0 = self._dynamics(qq, vv, tau, pm)
            a = ca.solve(M, F0) if hoist is None else ca.mtimes(hoist[0], F0)
            return ca.vertcat(vv, a)

        y = self.table.step(rhs, 0.0, ca.vertcat(q, v), h)
        return y[:n], y[n:]

    def sample_block(self, dt: float, substeps: int | None = None) -> SampleBlock:
        """Return the plant's update over one sampling period as a :class:`SampleBlock`.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).
        substeps : int, optional
            Substeps per period; default :attr:`substeps`. The actuator block must
            deliver the same number of torque values.

        Returns
        -------
        SampleBlock
            ``fn(t, x, inp, w, p) -> (x_next, [], friction mean)``, with
            ``x0 = self.x0()`` and ``p = self.block_parameters(dt)`` (``block_p``, the
            derived entries, then ``dt``). The function depends only on the structure
            (model functions, friction coordinates, method, substeps, :attr:`hoisted`),
            not on ``dt`` or any parameter value: it is built once per structure and
            shared.
        """
        dt = _positive_dt(dt)
        ns = self.substeps if substeps is None else _substeps(substeps)
        log_names = tuple(expand_names("friction", len(self.friction))) if self.friction else ()
        fn = cached_function(self._structure_key(ns), lambda: self._sample_function(ns))
        return SampleBlock(
            name="plant", fn=fn, x0=self.x0(), p=self.block_parameters(dt), log_names=log_names
        )

    def block_parameters(self, dt: float) -> np.ndarray:
        """The sample block's parameter vector for sampling period ``dt``.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).

        Returns
        -------
        numpy.ndarray
            ``[block_p; derived(); dt]``: the true model parameters, the friction
            parameters, the derived entries computed from them (:meth:`derived`; empty for
            a ``q``-dependent mass matrix), and the period (the substep is
            ``dt / substeps``, computed in the compiled code).
        """
        return np.concatenate([self.block_p, self.derived(), [_positive_dt(dt)]])

    def _structure_key(self, ns: int) -> tuple:
        """Everything the symbolic sample map depends on (parameter *values* and ``dt`` do not).

        The model's functions (serialised), whether ``M^{-1}`` is hoisted into the
        derived parameters (:attr:`hoisted`), which coordinates have friction and
        whether each has a Stribeck term, the Butcher table and the substeps.
        """
        fns = self.model.functions
        tab = self.table
        return (
            "plant",
            tuple(fns[k].serialize() for k in ("M", "f", "B")),
            self.model.p_default.size,
            self.hoisted,
            tuple(self.friction_index),
            tuple(bool(f.Fs != f.Fc) for f in self.friction),
            tab.name,
            np.asarray(tab.A, dtype=float).tobytes(),
            np.asarray(tab.b, dtype=float).tobytes(),
            np.asarray(tab.c, dtype=float).tobytes(),
            int(ns),
        )

    def _sample_function(self, ns: int) -> ca.Function:
        """The sample map of this structure; ``dt`` is the last entry of ``p``, the
        derived entries (if :attr:`hoisted`) just before it."""
        if self.friction:
            return self._friction_sample_function(ns)
        model = self.model
        n, m = model.n, model.m
        npm = model.p_default.size
        nd = self.n_derived
        n_p = self.block_p.size + nd + 1

        def body(t, x, inp, w, p):
            pm = p[:npm]
            hoist = self._hoisted(p[n_p - 1 - nd : n_p - 1])
            h = p[n_p - 1] / ns
            q, v = x[:n], x[n : 2 * n]
            for k in range(ns):
                q, v = self._substep_smooth(q, v, inp[k * m : (k + 1) * m], pm, h, hoist)
            return ca.vertcat(q, v), ca.SX(0, 1), ca.SX(0, 1)

        return make_block("plant", n_x=self.n_x, n_in=ns * m, n_w=0, n_p=n_p, body=body).fn

    def _friction_sample_function(self, ns: int) -> ca.Function:
        """The sample map with stick-slip friction, built symbolically (cached by structure)."""
        model = self.model
        n, m = model.n, model.m
        npm = model.p_default.size
        nf = len(self.friction)
        nd = self.n_derived
        n_p = self.block_p.size + nd + 1
        sub = self._substep_function()
        t = ca.MX.sym("t")
        x = ca.MX.sym("x", self.n_x)
        inp = ca.MX.sym("inp", ns * m)
        w = ca.MX.sym("w", 0)
        p = ca.MX.sym("p", n_p)
        pm, pf, dt = p[:npm], p[npm : npm + 4 * nf], p[n_p - 1]
        pd = p[npm + 4 * nf : n_p - 1]
        h = dt / ns
        q, v, stuck = x[:n], x[n : 2 * n], x[2 * n :]
        J = ca.MX.zeros(nf)
        for k in range(ns):
            # inlined (the substep's slip phase and branch called from here): no argument
            # copies per substep; the same operations, bit-identical
            out = sub.call([q, v, inp[k * m : (k + 1) * m], pm, pf, pd, h], True, False)[0]
            q, v = out[:n], out[n : 2 * n]
            stuck, J = out[2 * n : 2 * n + nf], J + out[2 * n + nf :]
        return ca.Function(
            "plant",
            [t, x, inp, w, p],
            [ca.vertcat(q, v, stuck), ca.MX(0, 1), J / dt],
            ["t", "x", "inp", "w", "p"],
            ["x_next", "out", "log"],
        )

    def __repr__(self) -> str:
        fr = ", ".join(
            f"{self.model.coordinate_names[i]}: Fc={f.Fc:g}, Fs={f.Fs:g}"
            for f, i in zip(self.friction, self.friction_index)
        )
        return (
            f"Plant({self.model.name!r}, method={self.table.name}, substeps={self.substeps}, "
            f"friction=[{fr}])"
        )
