"""What an exported controller consists of, read off a Python controller object.

:func:`controller_spec` takes a :class:`~servofunnel.core.twodof.TwoDOFController` (or a
bare feedback controller) and returns a :class:`ControllerSpec`: the feedforward (online
servo-constraint solver, lookup table, or none), the feedback's sample block with its
exogenous data built symbolically (reference derivatives from the reference's symbolic
form, the funnel radius with ``s, q, c`` as run-time parameters), the combination's
tuning factors, and the names and order of every logged signal.

Seams used (all public unless noted): ``SampleBlock`` ``fn(t, x, inp, w, p)`` of the
feedback (``w = [y_ref, ..., y_ref^(r-1), psi]``, its documented layout),
``Reference.symbolic(t, order)``, the funnel's ``s, q, c``; of the online feedforward
``q0, v0, u0, row_scale, p, dt, t0, method, max_iter, tol`` and its residual and
Jacobian CasADi functions (``_res_fn``, ``_jac_fn``: there is no public accessor yet;
:func:`feedforward_functions` is the one place that reads them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core.feedback.funnel import ConstantFunnel, ExponentialFunnel
from servofunnel.core.feedforward import ServoConstraintFeedforward
from servofunnel.core.protocols import expand_names
from servofunnel.core.twodof import LOG_FIELDS, TwoDOFController
from servofunnel.errors import UserError

__all__ = ["ControllerSpec", "ExportError", "controller_spec", "feedforward_functions"]


class ExportError(UserError):
    """The controller cannot be exported (the message says which part and why)."""


@dataclass
class ControllerSpec:
    """Everything the C generator needs, as numbers and CasADi functions.

    Attributes
    ----------
    name : str
        Human-readable name (the experiment's).
    m, ny : int
        Inputs (= tracked outputs) and measurement entries (``r m`` for measured
        derivatives).
    dt, t0 : float
        Sampling period and the start time of the feedforward's initial state.
    ffw_mode : {"none", "online", "table"}
        Kind of feedforward.
    fb_kind : str
        ``"none"``, ``"funnel"``, ``"funnel_r"``, ``"sampled_funnel"`` (or the block name).
    fb_fn : casadi.Function
        ``fb(t, x, y, p_fb, p_funnel) -> (x_next, u_fb, log_fb, y_ref)``.
    fb_x0, fb_p : numpy.ndarray
        Initial feedback state and default feedback parameters.
    fb_p_names : list of str
        Names of ``fb_p``.
    fb_log_names : tuple of str
        Names of ``log_fb``.
    funnel : tuple of float
        Default ``(s, q, c)``.
    funnel_kind : {"exponential", "constant"}
        Shape of the funnel radius: ``psi = s exp(-q t) + c`` or ``psi = c``.
    f_act : float
        Actuator scaling of the feedforward input (the paper's tuning factor).
    f_fric : float
        Friction offset added with the feedforward, in input units.
    friction_mode : {"constant", "reference"}
        ``f_fric`` added as is, or as ``f_fric * sign(y_ref(t))``.
    log_names : tuple of str
        The controller's log, in the Python controller's order.
    log_sources : list of str
        C expression of each log entry (filled by the generator's conventions).
    iters_index : int
        Index in ``log_names`` of ``newton_iters`` (-1 when there is none).
    ffw_res, ffw_jac : casadi.Function or None
        Residual and Jacobian of the online feedforward's step
        ``f(z, hist, coef, t, yr, dt, p)`` (online mode only).
    ffw_st0 : numpy.ndarray or None
        Initial history of the online feedforward, ``[q0, v0, q0, v0, u0]``.
    ffw_rs : numpy.ndarray or None
        Row scaling of the feedforward residual.
    ffw_p : numpy.ndarray or None
        Model parameters of the feedforward (one zero when it has none).
    ffw_bdf2 : bool
        Whether the feedforward's ``method`` is ``"bdf2"`` (else ``"euler"``).
    nq : int
        Number of coordinates ``n`` of the feedforward model (0 without one).
    nz : int
        Size of the Newton unknown of one feedforward step (``2 n + m`` by default).
    n_yr : int
        Number of reference entries the residual reads (its input ``yr``).
    max_iter : int
        Newton iteration limit per step (>= 1).
    tol : float
        Newton tolerance on the scaled residual (> 0).
    table_u : numpy.ndarray or None
        Feedforward table, shape ``(N, m)`` (table mode only).
    table_t0, table_dt, table_t_end : float
        Start time, grid spacing and end time of the table, in s.
    table_linear : bool
        ``interpolation == "linear"`` of the table (else ``"hold"``).
    """

    name: str
    m: int
    ny: int
    dt: float
    t0: float
    ffw_mode: str
    fb_kind: str
    fb_fn: ca.Function
    fb_x0: np.ndarray
    fb_p: np.ndarray
    fb_p_names: list[str]
    fb_log_names: tuple[str, ...]
    funnel: tuple[float, float, float]
    funnel_kind: str
    f_act: float
    f_fric: float
    friction_mode: str
    log_names: tuple[str, ...]
    log_sources: list[str] = field(default_factory=list)
    iters_index: int = 0
    # online feedforward
    ffw_res: ca.Function | None = None
    ffw_jac: ca.Function | None = None
    ffw_st0: np.ndarray | None = None
    ffw_rs: np.ndarray | None = None
    ffw_p: np.ndarray | None = None
    ffw_bdf2: bool = False
    nq: int = 0
    nz: int = 0
    n_yr: int = 0
    max_iter: int = 10
    tol: float = 1e-10
    # table feedforward
    table_u: np.ndarray | None = None
    table_t0: float = 0.0
    table_dt: float = 0.0
    table_t_end: float = 0.0
    table_linear: bool = False


def feedforward_functions(ffw: Any) -> tuple[ca.Function, ca.Function]:
    """The residual ``(F, S)`` and Jacobian CasADi functions of an online feedforward.

    ``f(z, hist, coef, t, yr, dt, p)``; read from the solver object (the one seam into
    its internals: a public accessor is preferred when it exists).

    Parameters
    ----------
    ffw : ServoConstraintFeedforward
        The online solver.

    Raises
    ------
    ExportError
        If the solver exposes neither form.
    """
    residual = getattr(ffw, "residual", None) or getattr(ffw, "_residual", None)
    pairs = [(getattr(residual, "res", None), getattr(residual, "jac", None))]
    pairs.append((getattr(ffw, "_res_fn", None), getattr(ffw, "_jac_fn", None)))
    for res, jac in pairs:
        if isinstance(res, ca.Function) and isinstance(jac, ca.Function):
            return res, jac
    raise ExportError(
        "feedforward: the solver exposes no residual/Jacobian CasADi functions to export"
    )


def _funnel_params(funnel: Any) -> tuple[tuple[float, float, float], str]:
    if isinstance(funnel, ExponentialFunnel):
        return (funnel.s, funnel.q, funnel.c), "exponential"
    if isinstance(funnel, ConstantFunnel):
        return (0.0, 0.0, funnel.c), "constant"
    raise ExportError(
        f"feedback.funnel: only exponential and constant funnels can be exported, got {funnel!r}"
    )


def _fb_param_names(fb: Any, n: int) -> list[str]:
    names = ["max_gain", "sign", *getattr(fb, "_law_param_names", ())]
    names = names[:n]
    names += [f"observer[{i}]" for i in range(n - len(names))]
    return names


def _feedback_part(fb: Any, dt: float, m: int):
    """The feedback's block with its exogenous data written symbolically."""
    ref = fb.reference
    block = fb.sample_block(dt)
    if block is None:
        raise ExportError(f"feedback {type(fb).__name__}: has no symbolic sample block")
    r = int(getattr(fb, "relative_degree", 1))
    (s, q, c), kind = _funnel_params(fb.funnel)
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", block.n_x)
    y = ca.SX.sym("y", block.n_in)
    pfb = ca.SX.sym("p_fb", block.p.size)
    pf = ca.SX.sym("p_funnel", 3)
    refs = []
    for j in range(r):
        rj = ref.symbolic(t, j)
        if rj is None:
            raise ExportError(
                f"reference: has no symbolic form (order {j}); only symbolic references export"
            )
        refs.append(ca.reshape(rj, m, 1))
    # the funnel's own expression, with s, q, c as parameters (same operations)
    psi = pf[0] * ca.exp(-pf[1] * t) + pf[2] if kind == "exponential" else pf[2]
    w = ca.vertcat(*refs, psi)
    if w.numel() != block.n_w:
        raise ExportError(
            f"feedback {type(fb).__name__}: exogenous data has {block.n_w} entries, expected "
            f"[y_ref .. y_ref^({r - 1}), psi] = {w.numel()}"
        )
    x_next, u_fb, log = block.fn(t, x, y, w, pfb)
    return block, (s, q, c), kind, t, x, y, pfb, pf, x_next, u_fb, log, refs[0]


def controller_spec(
    ctrl: Any, *, name: str = "controller", dt: float | None = None
) -> ControllerSpec:
    """Describe ``ctrl`` for the C generator.

    Parameters
    ----------
    ctrl : TwoDOFController or a feedback controller
        The controller to export (a bare feedback is wrapped in a ``TwoDOFController``).
    name : str
        Name written into the generated files.
    dt : float, optional
        Sampling period in s; default the online feedforward's ``dt`` (required otherwise).

    Raises
    ------
    ExportError
        For a part that cannot be exported (learning feedforward, callable reference or
        funnel, feedback without a symbolic block, a feedforward whose reference is not
        symbolic) or a missing or inconsistent ``dt``.
    """
    if not isinstance(ctrl, TwoDOFController):
        if hasattr(ctrl, "sample_block") and hasattr(ctrl, "funnel"):
            ctrl = TwoDOFController(None, ctrl)
        else:
            raise ExportError(
                f"controller: only TwoDOFController and funnel feedbacks export, got "
                f"{type(ctrl).__name__}"
            )
    ffw, fb = ctrl.feedforward, ctrl.feedback
    m = ctrl.m
    online = ffw is not None and hasattr(ffw, "solve")
    if online and not isinstance(ffw, ServoConstraintFeedforward):
        raise ExportError(
            f"feedforward: a {type(ffw).__name__} solved online has no exported C step; "
            "export its solution as a table (controller.feedforward.mode = \"table\", or a "
            "FeedforwardTable in the API)"
        )
    if online:
        if dt is not None and not math.isclose(float(dt), ffw.dt, rel_tol=1e-12):
            raise ExportError(f"dt: the online feedforward has dt = {ffw.dt}, got {dt}")
        dt = float(ffw.dt)
    if dt is None or not (math.isfinite(dt) and dt > 0):
        raise ExportError(f"dt: must be a finite sampling period > 0 s, got {dt!r}")
    dt = float(dt)
    if fb is not None:
        (block, funnel, fkind, t, x, y, pfb, pf, x_next, u_fb, log, y_ref) = _feedback_part(
            fb, dt, m
        )
        fb_log_names = block.log_names
        fb_x0, fb_p = np.asarray(block.x0, float), np.asarray(block.p, float)
        fb_p_names = _fb_param_names(fb, fb_p.size)
        ny, fb_kind = block.n_in, block.name
    else:
        funnel, fkind = (0.0, 0.0, 1.0), "constant"
        t = ca.SX.sym("t")
        x, y, pfb, pf = (
            ca.SX.sym("x", 0),
            ca.SX.sym("y", m),
            ca.SX.sym("p_fb", 1),
            ca.SX.sym("p_funnel", 3),
        )
        rs = ctrl.reference.symbolic(t, 0)
        if rs is None:
            raise ExportError("reference: has no symbolic form; only symbolic references export")
        y_ref = ca.reshape(rs, m, 1)
        x_next, u_fb, log = ca.SX(0, 1), ca.SX.zeros(m), ca.SX.zeros(1)
        fb_log_names, fb_x0, fb_p, fb_p_names = ("unused",), np.zeros(0), np.zeros(1), ["unused"]
        ny, fb_kind = m, "none"
    fb_fn = ca.Function(
        "fb",
        [t, x, y, pfb, pf],
        [
            ca.densify(ca.SX(x_next)),
            ca.densify(ca.SX(u_fb)),
            ca.densify(ca.SX(log)),
            ca.densify(y_ref),
        ],
        ["t", "x", "y", "p_fb", "p_funnel"],
        ["x_next", "u_fb", "log", "y_ref"],
    )
    spec = ControllerSpec(
        name=name,
        m=m,
        ny=int(ny),
        dt=dt,
        t0=float(getattr(ffw, "t0", 0.0) if online else 0.0),
        ffw_mode="online" if online else ("table" if ffw is not None else "none"),
        fb_kind=fb_kind,
        fb_fn=fb_fn,
        fb_x0=fb_x0,
        fb_p=fb_p,
        fb_p_names=fb_p_names,
        fb_log_names=tuple(fb_log_names),
        funnel=tuple(float(v) for v in funnel),
        funnel_kind=fkind,
        f_act=ctrl.f_act,
        f_fric=ctrl.f_fric,
        friction_mode=ctrl.friction_mode,
        log_names=tuple(ctrl.log_names),
    )
    if online:
        if not ffw.reference_compiled:
            raise ExportError("feedforward: its reference has no symbolic form (cannot compile)")
        spec.ffw_res, spec.ffw_jac = feedforward_functions(ffw)
        if getattr(getattr(ffw, "lie", None), "state_dependent", False):
            raise ExportError(
                "feedforward: the model's relative degree depends on the state; the exported "
                "step does not check it along the solution (not exportable yet)"
            )
        n = ffw.n
        spec.nq = n
        spec.nz = int(getattr(ffw, "nz", 2 * n + m))
        spec.n_yr = int(spec.ffw_res.numel_in(4))
        spec.ffw_st0 = np.concatenate([ffw.q0, ffw.v0, ffw.q0, ffw.v0, ffw.u0]).astype(float)
        spec.ffw_rs = np.asarray(ffw.row_scale, float)
        spec.ffw_p = np.asarray(ffw.p, float) if np.size(ffw.p) else np.zeros(1)
        spec.ffw_bdf2 = ffw.method == "bdf2"
        spec.max_iter, spec.tol = int(ffw.max_iter), float(ffw.tol)
    elif ffw is not None:
        if not hasattr(ffw, "trajectory"):
            raise ExportError(
                f"feedforward: {type(ffw).__name__} cannot be exported (online solver or "
                "FeedforwardTable only)"
            )
        spec.table_u = np.ascontiguousarray(np.asarray(ffw.trajectory.u, float))
        spec.table_t0, spec.table_dt, spec.table_t_end = ffw.t0, ffw.dt, ffw.t_end
        spec.table_linear = ffw.interpolation == "linear"
    spec.log_sources, spec.iters_index = _log_sources(spec, fb is not None, ffw is not None)
    return spec


def _log_sources(spec: ControllerSpec, has_fb: bool, has_ffw: bool) -> tuple[list[str], int]:
    """C expression of each log entry (variables of the generated step function)."""
    m = spec.m
    idx = {n: i for i, n in enumerate(spec.fb_log_names)}
    out: list[str] = []
    iters_index = -1
    for base, vec in LOG_FIELDS:
        names = expand_names(base, m) if vec else [base]
        for j, nm in enumerate(names):
            if base == "newton_iters":
                iters_index = len(out)
                out.append("0.0")
            elif base == "u":
                out.append(f"u[{j}]")
            elif base == "u_ffw":
                out.append(f"c->u_ffw[{j}]" if has_ffw else "0.0")
            elif has_fb:
                out.append(f"fblog[{idx[nm]}]")
            elif base == "y_ref":
                out.append(f"yref[{j}]")
            elif base == "e":
                out.append(f"(y[{j}] - yref[{j}])")
            elif base == "psi":
                out.append("NAN")
            else:
                out.append("0.0")
    for nm in spec.log_names[len(out) :]:
        out.append(f"fblog[{idx[nm]}]")
    if len(out) != len(spec.log_names):
        raise ExportError("controller: log layout does not match its log names")
    return out, iters_index
