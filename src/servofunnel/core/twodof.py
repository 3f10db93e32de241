"""The two-degree-of-freedom controller: feedforward plus funnel feedback.

One job: :class:`TwoDOFController`, with its fused online step (feedforward Newton step, law
and combination in one C call) next to the two-call path it must equal.

.. math::

    u_k = f_{act}\\, u_{ffw,k} + f_{fric} + u_{fb,k}

``u_ffw`` comes from the servo-constraint inverse model of the nominal plant
(:class:`~servofunnel.core.feedforward.ServoConstraintFeedforward`, solved online one step per
sample, or read from a precomputed :class:`~servofunnel.core.feedforward.FeedforwardTable`);
``u_fb`` from a feedback controller such as
:class:`~servofunnel.core.feedback.FunnelController`. Either part may be omitted.

The tuning factors are the paper's (its feedforward tuning sets): ``f_act`` scales the
nominal torque to the actuator's input unit, ``f_fric`` is a constant offset compensating
Coulomb friction.
The paper writes ``f_fric`` as a constant, and so does this class by default
(``friction_mode="constant"``); physically it compensates friction *in the direction of
motion*, which ``friction_mode="reference"`` implements as
``f_fric * sign(y_ref(t))`` for a velocity output such as the paper's ``y = phi1'``
(the reference *is* the commanded velocity of the frictional coordinate; zero while it
is zero). Both tuning factors
belong to the feedforward branch and are ignored when there is none.

All signals are logged under fixed names (:data:`LOG_FIELDS`); a part that is absent
logs zeros (``psi`` logs NaN without a funnel), so results of every controller share one
schema.

The combination is a law of :class:`~servofunnel.core.controller.SampledController` that
contains the feedback's law: :meth:`TwoDOFController.step` is one compiled call (feedback
and combination) after the online feedforward's step, with the base's checks of every
step. The online feedforward advances one grid point per :meth:`~TwoDOFController.step`,
and ``step(t, y)`` checks that ``t`` is that grid point (an error otherwise: the solver
would silently run out of step); after skipped samples, :meth:`~TwoDOFController.resync`
advances it explicitly.

Fused online step
-----------------
With the online servo-constraint feedforward on its C driver (a compiled reference, no
per-step well-posedness check), :meth:`TwoDOFController.step` is ONE ctypes call
(:data:`_FUSED_C`): it checks ``t`` and ``y``, checks that ``t`` is the feedforward's
grid point, takes the feedforward's Newton step on the feedforward's *own* context and
state buffers (``sf_ffw_step``), writes ``[u_ffw, iters]`` into the law's exogenous
input and evaluates the law with its checks (the controller's ``NAME_fast``). There is
one state: the feedforward object's ``t``, ``steps_done``, ``last_iterations``, its
catch-up :meth:`~servofunnel.core.feedforward.ServoConstraintFeedforward.step` (used by
:meth:`~TwoDOFController.resync` and the real-time loop) and its failure policy all
see the same numbers as after the two-call path. The fused call is the base's compiled
step (:meth:`~servofunnel.core.controller.SampledController.step` is unchanged); a Newton
failure or a time that is not the grid point is flagged by it and handled as the
feedforward's own step handles it (same results, same errors). A
:class:`~servofunnel.core.feedforward.FeedforwardTable` is read in the same C call (its
scalar read-out, bit for bit); any other feedforward takes the two-call path.
"""

from __future__ import annotations

import ctypes
import functools
import math
import string
import warnings

import casadi as ca
import numpy as np

from servofunnel.core.controller import (
    MeasurementError,
    RelativeDegreeWarning,
    SampledController,
    Signal,
    relative_degree_mismatch,
)
from servofunnel.core.feedforward.learning import feedforward_signal, reset_feedforward
from servofunnel.core.feedforward.newton import STATUS, NewtonFailure
from servofunnel.core.feedforward.table import FeedforwardTable
from servofunnel.core.kernels import compile_functions
from servofunnel.core.protocols import Feedforward, FeedforwardLookup, expand_names, is_online
from servofunnel.core.reference import Reference

__all__ = ["LOG_FIELDS", "TwoDOFController"]

#: Logged signals of the two-degree-of-freedom controller, in order; vector-valued ones
#: (length m) are expanded with :func:`~servofunnel.core.protocols.expand_names`.
LOG_FIELDS: tuple[tuple[str, bool], ...] = (
    ("y_ref", True),
    ("e", True),
    ("psi", False),
    ("gain", False),
    ("outside", False),
    ("u_ffw", True),
    ("u_fb", True),
    ("u", True),
    ("newton_iters", False),
)


# One online step in one C call (module docstring): f[0] the law kernel's context,
# f[1] its NAME_fast, f[2] the feedforward's sf_ctx, f[3] sf_ffw_step, f[4] u_ffw in the
# feedforward's solution z, f[5] the law's [u_ffw, iters] input, f[6] the law's y input,
# f[7] the sf_ctx itself read as (t0, dt), f[8] its step counter n, f[9] its iters and
# f[10] its status (of the previous step). Returns the law's flags (bits 0-3, -1), or 4
# (t or y not finite: nothing done), 16 (Newton step failed: the law not evaluated), 32
# (t is not the feedforward's time t0 + n dt to 1e-9 dt: nothing done); plus 64 when
# the previous step had failed and this one converged (``last_converged`` is then set
# again: it always equals ``status == 0``).
_FUSED_C = string.Template(
    """
#include <math.h>
typedef int (*sf_fused_ffw_fn)(void*);
typedef int (*sf_fused_law_fn)(void*, double);
int sf_twodof_fused_${NY}_${M}(void** f, double t) {
  const double* y = (const double*)f[6];
  const double* c = (const double*)f[7];
  long long n = *(const long long*)f[8];
  double* w = (double*)f[5];
  const double* u = (const double*)f[4];
  int i;
  if (!isfinite(t)) return 4;
  for (i = 0; i < ${NY}; ++i) if (!isfinite(y[i])) return 4;
  if (!(fabs(t - (c[0] + (double)n * c[1])) <= 1e-9 * c[1])) return 32;
  int failed_before = *(const int*)f[10];
  if (((sf_fused_ffw_fn)f[3])(f[2])) return 16;
  for (i = 0; i < ${M}; ++i) w[i] = u[i];
  w[${M}] = (double)*(const int*)f[9];
  int flags = ((sf_fused_law_fn)f[1])(f[0], t);
  return (failed_before && flags >= 0) ? (flags | 64) : flags;
}
"""
)

# The same for a FeedforwardTable: the read-out of FeedforwardTable._at in C (same
# arithmetic; no floating-point contraction under the default flags, kernels.cflags),
# then the law. f[0], f[1] as above, f[2] the table's u (K x m, row-major), f[3] the
# law's [u_ffw, iters] input, f[4] its y input, f[5] (t0, dt, t_end, K, linear).
# Returns the law's flags, 4 (t or y not finite) or 32 (t outside the span: nothing done).
_TABLE_C = string.Template(
    """
#include <math.h>
typedef int (*sf_table_law_fn)(void*, double);
int sf_twodof_table_${NY}_${M}(void** f, double t) {
  const double* y = (const double*)f[4];
  const double* c = (const double*)f[5];
  const double* u = (const double*)f[2];
  double* w = (double*)f[3];
  long long K = (long long)c[3], k, kmax;
  int i;
  if (!isfinite(t)) return 4;
  for (i = 0; i < ${NY}; ++i) if (!isfinite(y[i])) return 4;
  double slack = 1e-9 * c[1];
  if (!(c[0] - slack <= t && t <= c[2] + slack)) return 32;
  double s = (t - c[0]) / c[1];
  if (c[4] == 0.0) {
    k = (long long)floor(s + 1e-9);
    if (k < 0) k = 0;
    if (k > K - 1) k = K - 1;
    for (i = 0; i < ${M}; ++i) w[i] = u[k * ${M} + i];
  } else if (K == 1) {
    for (i = 0; i < ${M}; ++i) w[i] = u[i];
  } else {
    double x = s - 1.0;
    kmax = K - 2;
    k = (long long)floor(x);
    if (k < 0) k = 0;
    if (k > kmax) k = kmax;
    double fr = x - (double)k;
    if (fr < 0.0) fr = 0.0;
    if (fr > 1.0) fr = 1.0;
    for (i = 0; i < ${M}; ++i) w[i] = (1.0 - fr) * u[k * ${M} + i] + fr * u[(k + 1) * ${M} + i];
  }
  w[${M}] = 0.0;
  return ((sf_table_law_fn)f[1])(f[0], t);
}
"""
)


def _fusable(ffw) -> bool:
    """Whether ``ffw`` is an online servo-constraint solver the fused step can drive."""
    return (
        getattr(ffw, "_ctx", None) is not None
        and getattr(ffw, "_c_step", None) is not None
        and getattr(ffw, "reference_compiled", False)
        and not getattr(ffw, "_check_each_step", True)
    )


def _log_names(m: int) -> tuple[str, ...]:
    names: list[str] = []
    for base, vec in LOG_FIELDS:
        names += expand_names(base, m) if vec else [base]
    return tuple(names)


class TwoDOFController(SampledController):
    """``u = f_act * u_ffw + f_fric + u_fb`` with either part optional.

    Parameters
    ----------
    feedforward : Feedforward or FeedforwardLookup, optional
        Online solver (``step`` solves one Newton step, e.g.
        :class:`~servofunnel.core.feedforward.ServoConstraintFeedforward`) or lookup table
        (:class:`~servofunnel.core.feedforward.FeedforwardTable`).
    feedback : SampledController, optional
        Feedback controller with a ``reference`` attribute (e.g. ``FunnelController``);
        its law becomes part of this controller's law, its ``on_boundary`` policy applies.
    f_act : float
        Actuator scale applied to ``u_ffw`` (the paper's P_ffw sets). Default 1.
    f_fric : float
        Friction offset added when a feedforward is present. Default 0.
    friction_mode : {"constant", "reference"}
        ``"constant"``: ``f_fric`` added as is (the paper); ``"reference"``:
        ``f_fric * sign(y_ref)``, the commanded direction of motion when the output is
        the velocity of the frictional coordinate.
    reference : Reference, optional
        The reference for the logged error when it cannot be taken from the parts.

    Raises
    ------
    ValueError
        If neither part is given, the parts disagree on ``m``, or a factor is not finite.
    TypeError
        If the feedback is not a :class:`~servofunnel.core.controller.SampledController`.

    Warns
    -----
    RelativeDegreeWarning
        When the feedforward's model gives the output a relative degree other than the
        feedback's design (e.g. the first-order funnel law on an angle output).
    """

    block_name = "twodof"

    def __init__(
        self,
        feedforward: Feedforward | FeedforwardLookup | None = None,
        feedback: SampledController | None = None,
        *,
        f_act: float = 1.0,
        f_fric: float = 0.0,
        friction_mode: str = "constant",
        reference: Reference | None = None,
    ):
        if feedforward is None and feedback is None:
            raise ValueError("TwoDOFController needs a feedforward, a feedback, or both")
        if feedback is not None and not isinstance(feedback, SampledController):
            raise TypeError(
                "TwoDOFController.feedback must be a SampledController (e.g. FunnelController), "
                f"got {feedback!r}"
            )
        for name, value in (("f_act", f_act), ("f_fric", f_fric)):
            try:
                ok = math.isfinite(float(value))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"{name} must be finite, got {value}")
        if friction_mode not in ("constant", "reference"):
            raise ValueError(
                f"friction_mode must be 'constant' or 'reference', got {friction_mode!r}"
            )
        ref = reference
        if ref is None and feedback is not None:
            ref = getattr(feedback, "reference", None)
        if ref is None and feedforward is not None:
            ref = getattr(feedforward, "reference", None)
        if ref is None:
            raise ValueError("no reference: pass reference= or parts that carry one")
        m = int(ref.m)
        for part, label in ((feedforward, "feedforward"), (feedback, "feedback")):
            if part is not None and getattr(part, "m", m) != m:
                raise ValueError(f"{label} has m = {part.m}, the reference has m = {m}")
        super().__init__(
            m=m, on_boundary=feedback.on_boundary if feedback is not None else "saturate"
        )
        self.feedforward = feedforward
        self.feedback = feedback
        self.f_act = float(f_act)
        self.f_fric = float(f_fric) if feedforward is not None else 0.0
        self.friction_mode = friction_mode
        self.reference = ref
        if feedback is not None:
            self.needs_dt = feedback.needs_dt
            self.relative_degree = feedback.relative_degree
        fixed = {base for base, _ in LOG_FIELDS}
        # the feedback's own extra signals (e.g. ||w|| of a sampled-data funnel) are kept,
        # after the fixed fields
        self._fb_fields = tuple(
            f for f in (feedback.log_fields() if feedback is not None else ()) if f[0] not in fixed
        )
        self._signals = self._make_signals()
        self._fused = None
        self._fused_args: tuple = ()
        self._law_fast = None
        self._fused_runtime: tuple = ()
        model = getattr(feedforward, "model", None)
        if feedback is not None and model is not None:
            msg = relative_degree_mismatch(feedback, model)
            if msg:
                warnings.warn(msg, RelativeDegreeWarning, stacklevel=2)

    def _make_signals(self) -> tuple[Signal, ...]:
        ref, m = self.reference, self.m
        sig: list[Signal] = []
        if self.feedforward is not None:
            sig.append(feedforward_signal(self.feedforward, m, "twodof_ffw"))
            if self.friction_mode == "reference":
                sig.append(
                    Signal(
                        "twodof_sign",
                        1,
                        grid=lambda tg: np.sign(np.asarray(ref(tg)).reshape(len(tg), m)[:, 0]),
                        symbolic=lambda t: _sign0(ref.symbolic(t)),
                        at=lambda t: np.sign(ref(t)[0]),
                    )
                )
        if self.feedback is not None:
            sig += self.feedback.signals()
        else:
            sig.append(
                Signal(
                    "y_ref", m, grid=ref, symbolic=lambda t: ref.symbolic(t), at=lambda t: ref(t)
                )
            )
        return tuple(sig)

    # ------------------------------------------------------------------ the law
    @property
    def n_x(self) -> int:
        """The feedback's state size (0 without feedback)."""
        return self.feedback.n_x if self.feedback is not None else 0

    @property
    def n_in(self) -> int:
        """The feedback's measurement size (``m`` without feedback)."""
        return self.feedback.n_in if self.feedback is not None else self.m

    def log_fields(self) -> tuple[tuple[str, int], ...]:
        """:data:`LOG_FIELDS` (vectors of size m), then the feedback's extra fields."""
        return (*((b, self.m if vec else 1) for b, vec in LOG_FIELDS), *self._fb_fields)

    def signals(self):
        """``twodof_ffw = [u_ffw (m), newton_iters]``, ``twodof_sign``, the feedback's."""
        return self._signals

    def parameters(self, dt):
        """``[f_act, f_fric]`` and the feedback's parameters.

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        fb = self.feedback.parameters(dt) if self.feedback is not None else np.zeros(0)
        return np.concatenate([[self.f_act, self.f_fric], fb])

    def initial_state(self, dt):
        """The feedback's initial state.

        Parameters
        ----------
        dt : float or None
            Sampling period in s.
        """
        return self.feedback.initial_state(dt) if self.feedback is not None else np.zeros(0)

    def law(self, t, x, y, w, p):
        """The feedback's law (if any), plus ``f_act u_ffw + f_fric`` (if a feedforward).

        Parameters
        ----------
        t, x, y, p : casadi.SX
            Sample time, state, measurement and parameters (:meth:`SampledController.law`).
        w : dict of str to casadi.SX
            The exogenous signals by name (:meth:`signals`).
        """
        m, fb = self.m, self.feedback
        if fb is not None:
            x_next, u_fb, lfb = fb.law(t, x, y, w, p[2:])
            named = {f[0]: v for f, v in zip(fb.log_fields(), lfb, strict=True)}
            y_ref = named["y_ref"]
            e = named.get("e", y[:m] - y_ref)
            psi = named.get("psi", ca.SX(np.nan))
            gain, outside = named.get("gain", ca.SX(0.0)), named.get("outside", ca.SX(0.0))
            extra = [named[f[0]] for f in self._fb_fields]
        else:
            x_next = ca.SX(0, 1)
            u_fb = ca.SX.zeros(m)
            y_ref = w["y_ref"]
            e = y - y_ref
            psi, gain, outside = ca.SX(np.nan), ca.SX(0.0), ca.SX(0.0)
            extra = []
        u = u_fb
        if self.feedforward is not None:
            ffw = w["twodof_ffw"]
            u_ffw, iters = ffw[:m], ffw[m]
            fric = w["twodof_sign"][0] if self.friction_mode == "reference" else 1.0
            u = u + p[0] * u_ffw + p[1] * fric
        else:
            u_ffw, iters = ca.SX.zeros(m), ca.SX(0.0)
        return x_next, u, (y_ref, e, psi, gain, outside, u_ffw, u_fb, u, iters, *extra)

    def violation(self, t, initial=False, signals=None):
        """The feedback's violation, read from this controller's log.

        Parameters
        ----------
        t : float
            The sample time.
        initial : bool
            Whether it is the first sample of a run.
        signals : dict, optional
            Logged signals by base name (default :attr:`last`).
        """
        if self.feedback is None:
            return super().violation(t, initial, signals)
        return self.feedback.violation(t, initial, self.last if signals is None else signals)

    # ------------------------------------------------------------------ runs
    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Reset both parts for a run starting at ``t0`` with period ``dt``.

        Parameters
        ----------
        t0 : float
            Start time of the run in seconds (default 0); the online feedforward restarts
            at ``t0``.
        dt : float or None
            Sampling (control) period in seconds, ``> 0`` (required when the feedback
            needs it); ``None`` (default) leaves it unset.
        """
        super().reset(t0, dt)
        reset_feedforward(self.feedforward, self.t0)
        if self._fused is None:
            self._fused = self._build_fused()

    def _build_fused(self):
        """The fused online step (module docstring), or ``None`` where it does not apply."""
        ffw = self.feedforward
        fast = self._fast_c  # the law's compiled step (its addresses go into the table)
        if fast is None or [s.name for s in self._runtime] != ["twodof_ffw"]:
            return None
        if type(ffw) is FeedforwardTable:
            return self._build_fused_table(ffw, fast)
        if not is_online(ffw) or not _fusable(ffw):
            return None
        m, ny = self.m, self.n_in
        lib = compile_functions([], _FUSED_C.substitute(NY=ny, M=m)).lib
        if lib is None:  # pragma: no cover - a law kernel compiled, so this one does too
            return None
        fn = getattr(lib, f"sf_twodof_fused_{ny}_{m}")
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_double]
        ctx = ffw._ctx
        base = ctypes.addressof(ctx)
        vp = ctypes.c_void_p
        table = (vp * 11)(
            fast.args[0],  # the law kernel's context (SampledController binds it first)
            ctypes.cast(fast.func, vp).value,
            base,
            ctypes.cast(ffw._c_step, vp).value,
            ffw._u.ctypes.data,
            self._w.ctypes.data,
            self._y.ctypes.data,
            base,
            base + type(ctx).n.offset,
            base + type(ctx).iters.offset,
            base + type(ctx).status.offset,
        )
        # the buffers the table points into are kept alive with it
        self._fused_args = (table, ffw, ffw._u, self._w, self._y, lib)
        self._law_fast = fast
        fused = functools.partial(fn, ctypes.addressof(table))
        self._take_over(fused)
        return fused

    def _take_over(self, fused) -> None:
        """Make ``fused`` the base's compiled step.

        The base's step then calls it instead of the law's, no longer steps the
        feedforward through the signal's fill, and leaves the finiteness checks of ``t``
        and ``y`` before the feedforward advances to the C call (bit 4).
        """
        self._set_fast(fused)
        self._rt = ()
        self._fused_runtime = self._runtime
        self._runtime = ()

    def _build_fused_table(self, table: FeedforwardTable, fast):
        """The fused step with a lookup table (:data:`_TABLE_C`)."""
        m, ny = self.m, self.n_in
        lib = compile_functions([], _TABLE_C.substitute(NY=ny, M=m)).lib
        if lib is None:  # pragma: no cover - a law kernel compiled, so this one does too
            return None
        fn = getattr(lib, f"sf_twodof_table_{ny}_{m}")
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_double]
        u = np.ascontiguousarray(table._u, dtype=float)
        consts = np.array(
            [table.t0, table.dt, table.t_end, float(u.shape[0]), table.interpolation == "linear"],
            dtype=float,
        )
        vp = ctypes.c_void_p
        ptrs = (vp * 6)(
            fast.args[0],
            ctypes.cast(fast.func, vp).value,
            u.ctypes.data,
            self._w.ctypes.data,
            self._y.ctypes.data,
            consts.ctypes.data,
        )
        self._fused_args = (ptrs, u, consts, self._w, self._y, lib)
        self._law_fast = fast
        fused = functools.partial(fn, ctypes.addressof(ptrs))
        self._take_over(fused)
        return fused

    def _flags(self, t: float, flags: int) -> None:
        """The fused step's own flags (16, 32, 64), then the base's (bits 0-3, -1)."""
        if flags > 0 and flags & 112:
            flags = self._fused_flags(t, flags)
            if not flags:
                return
        if self._fused is None:
            super()._flags(t, flags)
            return
        self._runtime = self._fused_runtime  # the names in the base's messages
        try:
            super()._flags(t, flags)
        finally:
            self._runtime = ()

    def _fused_flags(self, t: float, flags: int) -> int:
        """Handle a declined fused step (16, 32) or a recovery (64); the law's flags."""
        ffw = self.feedforward
        if flags & 64:  # the previous step had failed (flagged), this one converged
            ffw.last_converged = True
            return flags & 15
        if flags & 32:  # nothing advanced: the feedforward raises its own error
            if type(ffw) is FeedforwardTable:
                self._w[: self.m] = ffw(t)
                self._w[self.m] = 0.0
                return self._law_fast(t)
            ffw.step(t)
        else:  # 16: the Newton step failed
            ctx = ffw._ctx
            ffw.last_converged = False
            ffw.any_failed = True
            if ffw.on_failure == "raise":
                k = int(ctx.n) - (1 if ctx.commit_failed else 0)
                raise NewtonFailure(
                    ffw.t0 + (k + 1) * ffw.dt,
                    ffw.dt,
                    int(ctx.iters),
                    float(ctx.rnorm),
                    ffw.tol,
                    ffw.max_iter,
                    STATUS[int(ctx.status)],
                )
        # on_failure="flag" (the committed failed step's input), then the law
        w = self._w
        w[: self.m] = ffw._u
        w[self.m] = float(ffw.last_iterations)
        return self._law_fast(t)

    def resync(self, t: float) -> int:
        """Advance the online feedforward to the grid point ``t`` (after skipped samples).

        The next :meth:`step` must then be at ``t``. Without an online feedforward this
        does nothing.

        Parameters
        ----------
        t : float
            A grid point ``t0 + k dt`` at or after the feedforward's current time.

        Returns
        -------
        int
            The number of feedforward steps taken.

        Raises
        ------
        MeasurementError
            If ``t`` is not finite, lies before the feedforward's time, or is not on its
            grid (to ``1e-9 dt``).
        NewtonFailure
            From a feedforward step (the feedforward is then at the failing step).
        """
        ffw = self.feedforward
        if not is_online(ffw):
            return 0
        try:
            tf = float(t)
        except (TypeError, ValueError):
            tf = math.nan
        k = (tf - ffw.t) / ffw.dt if math.isfinite(tf) else math.nan
        n = round(k) if math.isfinite(k) else -1
        if n < 0 or abs(k - n) > 1e-9 * max(1.0, abs(k)):
            raise MeasurementError(
                f"TwoDOFController.resync: t = {t!r} must be a grid point t0 + k dt at or "
                f"after the feedforward's time {ffw.t!r} (dt = {ffw.dt!r})",
                tf if math.isfinite(tf) else None,
            )
        for _ in range(n):
            ffw.step()
        return n


def _sign0(expr):
    return None if expr is None else ca.sign(ca.reshape(expr, -1, 1)[0])
