"""The controller's safety layer, without sockets or clocks: one call per measurement.

:class:`SafetyLayer` turns measurement ``(seq, y)`` into the command to send (or into
"no reply"), in this order (``docs/rt-protocol.md``, "Controller safety"):

1. **Sequence rules.** ``seq`` not above the last one handled: *stale* (duplicate or
   out of order), dropped, no reply. ``seq`` more than the window above it (``seq_window``
   seconds of samples): a *sequence jump*, refused as a fault ``seq_jump``; the online
   feedforward is never stepped over it. Otherwise the skipped samples in between are
   caught up (the feedforward does not depend on measurements).
2. **Faults.** A non-finite measurement, a
   :class:`~servofunnel.core.feedforward.NewtonFailure`, the error leaving the funnel
   (``controller.last["outside"]`` or a
   :class:`~servofunnel.core.feedback.FunnelViolation`, including its subclass
   ``ErrorVariableViolation``; handled by type) or a non-finite controller output
   (returned, or raised as ``NonFiniteOutput``) is a fault. The first fault latches and
   applies the policy: ``"hold"`` the last good command (flag ``CMD_HOLD``), ``"zero"``
   (``CMD_ZERO``), or ``"stop"`` (``CMD_STOP | CMD_ZERO``, the run ends). Hold and zero
   are **bounded**: ``hold_max`` seconds after the fault the run stops. Every new kind of
   fault is an event with its time and values.
3. **Supervision goes on.** While a fault is latched, the controller is still stepped on
   every finite measurement, so the logged ``e``, ``psi``, ``y_ref`` are the true signals
   (its output is discarded); a funnel exit during a hold is an event of its own. For a
   non-finite measurement the controller's logged signals are NaN (:attr:`computed` is
   False), never the stale values of an earlier sample, and the online feedforward is
   stepped over it as over a skipped sample (the next sample's time is its own).
4. **Limits.** The command is clipped to ``[-u_max, u_max]`` (``CMD_SATURATED``), then
   rate-limited to ``du_max`` per second over the time since the last command sent
   (``CMD_RATE_LIMITED``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from servofunnel.core.controller import NonFiniteMeasurement, NonFiniteOutput
from servofunnel.core.feedback import FunnelViolation
from servofunnel.core.feedforward import NewtonFailure
from servofunnel.core.protocols import is_online
from servofunnel.rt import protocol as P
from servofunnel.rt.transport import RTRunError
from servofunnel.sim.results import Event

__all__ = ["FAULT_POLICIES", "SafetyLayer", "SafetyOptions", "check_limits"]

FAULT_POLICIES = ("hold", "zero", "stop")
"""Accepted values of ``on_fault``, in the order of the exported C constants
``*_ON_FAULT_HOLD/ZERO/STOP``."""


def check_limits(
    u_max: float, du_max: float, on_fault: str, error: type[Exception] = RTRunError
) -> None:
    """Validate the command limits and the fault policy (the loop's and the C export's).

    Parameters
    ----------
    u_max : float
        Command limit, input units (> 0; ``inf`` for none).
    du_max : float
        Rate limit, input units per s (> 0; ``inf`` for none).
    on_fault : str
        One of :data:`FAULT_POLICIES`.
    error : type of Exception, optional
        The exception raised (default :class:`RTRunError`).

    Raises
    ------
    Exception
        Of class ``error``, naming the option (``--u-max``, ``--du-max``, ``--on-fault``)
        and its accepted range.
    """
    if not u_max > 0:
        raise error(f"--u-max: must be > 0 (input units), got {u_max}")
    if not du_max > 0:
        raise error(f"--du-max: must be > 0 (input units per s), got {du_max}")
    if on_fault not in FAULT_POLICIES:
        raise error(f"--on-fault: must be one of {', '.join(FAULT_POLICIES)}, got {on_fault!r}")


@dataclass
class SafetyOptions:
    """Limits and policies of :class:`SafetyLayer`.

    Parameters
    ----------
    u_max : float
        Command limit, ``|u_i| <= u_max`` (> 0; ``inf`` for none).
    du_max : float
        Rate limit in input units per second (> 0; ``inf`` for none).
    on_fault : {"hold", "zero", "stop"}
        Policy on a fault.
    hold_max : float
        Seconds a ``hold`` or ``zero`` policy may last before the run is stopped (> 0,
        finite).
    seq_window : float
        Largest accepted jump of ``seq`` over the last handled one, in seconds of samples
        (> 0; at least one sample).
    """

    u_max: float = math.inf
    du_max: float = math.inf
    on_fault: str = "stop"
    hold_max: float = 0.1
    seq_window: float = 0.1

    def check_safety(self, dt: float) -> None:
        """Validate the safety options.

        Parameters
        ----------
        dt : float
            Sampling period in s.

        Raises
        ------
        RTRunError
            Naming the option and its accepted range.
        """
        check_limits(self.u_max, self.du_max, self.on_fault)
        if not (math.isfinite(self.hold_max) and self.hold_max > 0):
            raise RTRunError(f"--hold-max: must be a finite number > 0 s, got {self.hold_max}")
        if not (math.isfinite(self.seq_window) and self.seq_window > 0):
            raise RTRunError(f"--seq-window: must be a finite number > 0 s, got {self.seq_window}")


def _online_feedforward(ctrl: Any) -> Any:
    """The controller's feedforward if it is solved online (stepped once per sample)."""
    ffw = getattr(ctrl, "feedforward", None)
    return ffw if is_online(ffw) else None


class SafetyLayer:
    """A controller and its safety rules; :meth:`step` handles one measurement.

    Parameters
    ----------
    ctrl : Controller
        Reset controller (``step``, ``last``, ``m``).
    dt : float
        Sampling period in s.
    opts : SafetyOptions
        Limits and policies (validated here).

    Attributes
    ----------
    u : numpy.ndarray
        The command for the last measurement handled.
    fault : str or None
        Kind of the latched fault.
    stop : bool
        The run must end (policy stop, or a hold that reached ``hold_max``).
    computed : bool
        Whether ``ctrl.last`` holds the signals of the last measurement handled.
    accepted : bool
        Whether the last measurement handled was taken as a sample (False for a refused
        sequence jump: it is answered by the fault policy but is not a sample).
    last_seq : int
        Last ``seq`` handled (-1 before the first).
    counts : dict
        ``handled, skipped, stale, seq_jump, faults, saturated, rate_limited``.
    events : list of Event
        Events so far (the loop moves them to its log).
    """

    def __init__(self, ctrl: Any, dt: float, opts: SafetyOptions):
        opts.check_safety(dt)
        self.ctrl, self.dt, self.opts = ctrl, float(dt), opts
        self.m = int(ctrl.m)
        self.u = np.zeros(self.m)
        self.u_prev = np.zeros(self.m)
        self.u_good = np.zeros(self.m)
        self.fault: str | None = None
        self.fault_t = math.nan
        self.stop = False
        self.computed = False
        self.accepted = False
        self.last_seq = -1
        self.window = max(1, round(opts.seq_window / dt))
        self.hold_samples = max(1, round(opts.hold_max / dt))
        self.counts = {
            k: 0
            for k in (
                "handled",
                "skipped",
                "stale",
                "seq_jump",
                "faults",
                "saturated",
                "rate_limited",
            )
        }
        self.events: list[Event] = []
        self._kinds: set[str] = set()
        self._ffw = _online_feedforward(ctrl)
        self._scalar = self.m == 1

    def _event(self, kind: str, t: float, message: str, values: dict | None = None) -> None:
        if kind not in self._kinds:
            self._kinds.add(kind)
            self.events.append(Event(t=t, kind=kind, message=message, values=values or {}))

    def _fault(self, kind: str, t: float, message: str, values: dict | None = None) -> None:
        self.counts["faults"] += 1
        if self.fault is None:
            self.fault, self.fault_t = kind, t
            message = f"{message}; policy: {self.opts.on_fault}"
            if self.opts.on_fault == "stop":
                self.stop = True
            else:
                message += f" for at most --hold-max {self.opts.hold_max:g} s"
        self._event(kind, t, message, values)

    def _advance_ffw(self, n: int, t: float, why: str) -> None:
        """Step the online feedforward over ``n`` samples without a measurement (if any)."""
        if self._ffw is None:
            return
        try:
            for _ in range(n):
                self._ffw.step()
        except NewtonFailure as exc:
            self._fault("newton_failed", t, f"feedforward {why}: {exc}")

    def _finite(self, v: np.ndarray) -> bool:
        return math.isfinite(v[0]) if self._scalar else bool(np.all(np.isfinite(v)))

    def _control(self, seq: int, t: float, y: np.ndarray, stepped: int | None) -> bool:
        """Step the controller (or finish the step the caller ran, ``stepped``); return
        whether its output is a good command (in :attr:`u`)."""
        if not (math.isfinite(y[0]) if self._scalar else self._finite(y)):
            self._fault("nonfinite", t, f"non-finite measurement y = {y.tolist()} at seq {seq}")
            self._advance_ffw(1, t, "over a bad sample")  # as a skipped one: the next is on time
            return False
        try:
            u = self.ctrl.step(t, y) if stepped is None else self.ctrl._finish(t, stepped)
        except FunnelViolation as exc:
            self._fault("left_funnel", t, str(exc))
            self.computed = True
            return False
        except NewtonFailure as exc:
            self._fault("newton_failed", t, str(exc))
            return False
        except (NonFiniteMeasurement, NonFiniteOutput) as exc:  # the controller's own checks
            self._fault("nonfinite", t, str(exc))
            return False
        self.computed = True
        last = self.ctrl.last
        out = last.get("outside")
        if out is not None and out[0]:
            e = float(np.linalg.norm(last["e"]))
            psi = float(last["psi"][0])
            self._fault(
                "left_funnel",
                t,
                f"|e| = {e:.6g} reached psi = {psi:.6g} at t = {t:.6g} s",
                {"e_norm": e, "psi": psi},
            )
            return False
        if self._scalar:
            u0 = u[0]
            if not math.isfinite(u0):
                self._fault("nonfinite", t, f"non-finite controller output u = {u.tolist()}")
                return False
            if self.fault is None:
                self.u[0] = u0
                return True
            return False
        if not self._finite(u):
            self._fault("nonfinite", t, f"non-finite controller output u = {u.tolist()}")
            return False
        if self.fault is None:
            self.u[:] = u
            return True
        return False

    def step(self, seq: int, y: np.ndarray, stepped: int | None = None) -> int | None:
        """Handle measurement ``seq``: the command goes to :attr:`u`; return its flags.

        Parameters
        ----------
        seq : int
            The measurement's sample index.
        y : numpy.ndarray
            The measured outputs.
        stepped : int, optional
            The caller already ran the controller's compiled step on this measurement (the
            C fast path, :mod:`servofunnel.rt.fastpath`, for the next sample, with no fault
            latched) and it returned these flags: the step is finished with the
            controller's ``_finish`` (raising what ``step`` would) instead of run again.

        Returns
        -------
        int or None
            The command's ``CMD_*`` flags, or ``None`` if the measurement is stale (no
            reply is sent).
        """
        if seq <= self.last_seq:
            self.counts["stale"] += 1
            return None
        opts, dt = self.opts, self.dt
        t = seq * dt
        gap = seq - self.last_seq - 1
        self.computed = False
        if gap >= self.window:
            self.counts["seq_jump"] += 1
            self._fault(
                "seq_jump",
                t,
                f"measurement seq {seq} is {gap + 1} samples after the last one handled "
                f"({self.last_seq}); the window is {self.window} samples (--seq-window "
                f"{opts.seq_window:g} s): refused, the feedforward is not advanced",
                {"seq": seq, "last_seq": self.last_seq},
            )
            ok = False
            gap = 0
            self.accepted = False
        else:
            self.accepted = True
            self.last_seq = seq
            if gap > 0:
                self.counts["skipped"] += gap
                self._advance_ffw(gap, t, "while catching up")
            ok = self._control(seq, t, y, stepped)
        flags = 0
        if (
            self.fault is not None
            and not self.stop
            and round((t - self.fault_t) / dt) >= self.hold_samples  # samples since the fault
        ):
            self.stop = True
            self.events.append(
                Event(
                    t=t,
                    kind="hold_expired",
                    message=f"policy {opts.on_fault} lasted --hold-max {opts.hold_max:g} s "
                    f"after the fault {self.fault} at t = {self.fault_t:.6g} s: run stopped",
                )
            )
        u = self.u
        if self.stop:
            u[:] = 0.0
            flags = P.CMD_STOP | P.CMD_ZERO
        else:
            if not ok:
                if opts.on_fault == "zero":
                    u[:] = 0.0
                    flags |= P.CMD_ZERO
                else:
                    u[:] = self.u_good
                    flags |= P.CMD_HOLD
            over = abs(u[0]) > opts.u_max if self._scalar else np.any(np.abs(u) > opts.u_max)
            if over:
                np.clip(u, -opts.u_max, opts.u_max, out=u)
                flags |= P.CMD_SATURATED
                self.counts["saturated"] += 1
            if opts.du_max < math.inf and self.counts["handled"]:
                lim = opts.du_max * dt * (gap + 1)
                du = u - self.u_prev
                if np.any(np.abs(du) > lim):
                    u[:] = self.u_prev + np.clip(du, -lim, lim)
                    flags |= P.CMD_RATE_LIMITED
                    self.counts["rate_limited"] += 1
            if ok:
                if self._scalar:
                    self.u_good[0] = u[0]
                else:
                    self.u_good[:] = u
        if self._scalar:
            self.u_prev[0] = u[0]
        else:
            self.u_prev[:] = u
        self.counts["handled"] += 1
        return flags
