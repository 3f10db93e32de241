"""The controller side of the real-time loop: answer a bench over UDP.

Two clocking modes (protocol in ``docs/rt-protocol.md``):

* **bench-clocked** (default): the bench samples at ``t_k`` and sends measurement ``k``;
  the loop blocks in ``recv``, computes ``u_k = controller.step(t_k, y_k)`` and replies
  with command ``k`` at once. The controller's time is ``t_k = k * dt`` from the sample
  index (the bench's own ``t`` field is logged as ``t_bench``).
* **self-clocked** (``self_clocked=True``, for polled benches): the loop keeps absolute
  deadlines ``T0 + k dt`` (sleep until ``spin`` before the deadline, then spin), sends a
  request for sample ``k``, waits for its measurement until ``reply_timeout`` after the
  deadline, and replies.

Sampling semantics are those of :mod:`servofunnel.sim.simulator`: a measurement that never arrives
(lost, or dropped as stale) is a skipped sample; before the next one the online
feedforward is advanced over the skipped steps (it does not depend on measurements), so
controller and bench stay on the same ``t_k`` grid. Duplicated and out-of-order
measurements (``seq`` not above the last one handled) are dropped and counted; malformed
datagrams are ignored and counted.

Safety, per cycle, in this order: a non-finite measurement, a
:class:`~servofunnel.core.feedforward.NewtonFailure`, or the error leaving the funnel
(``controller.last["outside"]``, or a ``FunnelViolation``) triggers the fault policy
(``"hold"`` the last good command, ``"zero"``, or ``"stop"`` the run); a fault latches
for the rest of the run and is logged as an event with its reason. Every command is then
clipped to ``[-u_max, u_max]`` and rate-limited to ``du_max`` per second. SIGINT and
SIGTERM end the loop with a zero command flagged ``CMD_STOP`` and a closed log.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import select
import signal
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.core.feedforward import NewtonFailure
from servofunnel.errors import UserError
from servofunnel.rt import protocol as P
from servofunnel.rt.log import ChunkLog
from servofunnel.rt.timing import TimingArrays, format_summary, timing_report
from servofunnel.sim.results import Event

__all__ = [
    "FAULT_POLICIES",
    "LoopOptions",
    "RTRunError",
    "RealtimeSetup",
    "parse_udp_address",
    "run_controller",
    "wait_until",
]

FAULT_POLICIES = ("hold", "zero", "stop")
_PR_SET_TIMERSLACK = 29


class RTRunError(UserError):
    """A real-time option is out of range (the message names it and the accepted values)."""


class _Terminate(Exception):
    """Raised by the SIGTERM handler to leave the loop."""


def parse_udp_address(text: str, *, name: str = "--bench") -> tuple[str, int]:
    """Parse ``udp://HOST:PORT`` or ``HOST:PORT``.

    Parameters
    ----------
    text : str
        The address.
    name : str
        Option name for the error message.

    Returns
    -------
    tuple of (str, int)

    Raises
    ------
    RTRunError
        If the address is not of that form or the port is outside 0..65535.
    """
    s = text[len("udp://") :] if text.startswith("udp://") else text
    host, sep, port = s.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise RTRunError(f"{name}: expected udp://HOST:PORT with PORT in 0..65535, got {text!r}")
    return host.strip("[]"), int(port)


def wait_until(deadline_ns: int, spin_ns: int) -> int:
    """Sleep until ``spin_ns`` before an absolute ``perf_counter_ns`` deadline, then spin.

    Parameters
    ----------
    deadline_ns : int
        Absolute deadline (``time.perf_counter_ns`` clock).
    spin_ns : int
        Length of the final busy-wait in ns (>= 0).

    Returns
    -------
    int
        The time of return (>= ``deadline_ns``).
    """
    now = time.perf_counter_ns()
    rem = deadline_ns - now - spin_ns
    if rem > 0:
        time.sleep(rem * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


@dataclass
class RealtimeSetup:
    """Process settings for a real-time run; :meth:`apply` reports what took effect.

    Parameters
    ----------
    cpu : int, optional
        Pin the process to this CPU (``os.sched_setaffinity``).
    fifo : int, optional
        ``SCHED_FIFO`` priority 1..99 (needs ``CAP_SYS_NICE`` or an rtprio limit; if not
        permitted the run continues under the normal scheduler, and says so).
    timer_slack_ns : int, optional
        ``prctl(PR_SET_TIMERSLACK)`` in ns (Linux; default 1 ns), ``None`` to leave it.
    freeze_gc : bool
        Collect, freeze and disable the garbage collector for the run.

    Attributes
    ----------
    report : list of str
        One line per setting: what was applied, or why not.
    """

    cpu: int | None = None
    fifo: int | None = None
    timer_slack_ns: int | None = 1
    freeze_gc: bool = True
    report: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.cpu is not None and (int(self.cpu) != self.cpu or self.cpu < 0):
            raise RTRunError(f"--cpu: must be a CPU index >= 0, got {self.cpu!r}")
        if self.fifo is not None and not 1 <= int(self.fifo) <= 99:
            raise RTRunError(f"--fifo: must be a SCHED_FIFO priority in 1..99, got {self.fifo!r}")
        if self.timer_slack_ns is not None and self.timer_slack_ns < 1:
            raise RTRunError(f"timer slack: must be >= 1 ns, got {self.timer_slack_ns!r}")

    def apply(self) -> list[str]:
        """Apply the settings to the calling process.

        Returns
        -------
        list of str
            :attr:`report`.

        Raises
        ------
        RTRunError
            If ``cpu`` is not one of the CPUs available to the process.
        """
        rep = self.report
        if self.cpu is not None:
            avail = sorted(os.sched_getaffinity(0))
            if self.cpu not in avail:
                raise RTRunError(f"--cpu: CPU {self.cpu} is not available (available: {avail})")
            os.sched_setaffinity(0, {int(self.cpu)})
            rep.append(f"affinity: pinned to CPU {self.cpu}")
        if self.fifo is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(self.fifo)))
                rep.append(f"scheduler: SCHED_FIFO priority {self.fifo}")
            except (PermissionError, OSError) as exc:
                rep.append(
                    f"scheduler: SCHED_FIFO {self.fifo} not permitted ({exc.strerror or exc}); "
                    "continuing with SCHED_OTHER"
                )
        if self.timer_slack_ns is not None:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
                rc = libc.prctl(
                    _PR_SET_TIMERSLACK, ctypes.c_ulong(int(self.timer_slack_ns)), 0, 0, 0
                )
                rep.append(
                    f"timer slack: {self.timer_slack_ns} ns"
                    if rc == 0
                    else f"timer slack: prctl failed (errno {ctypes.get_errno()})"
                )
            except (OSError, AttributeError) as exc:
                rep.append(f"timer slack: not available ({exc})")
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
            rep.append("gc: collected, frozen and disabled for the run")
        return rep

    def restore(self) -> None:
        """Re-enable the garbage collector (other settings last until the process ends)."""
        if self.freeze_gc:
            gc.unfreeze()
            gc.enable()


@dataclass
class LoopOptions:
    """Options of :func:`run_controller`.

    Parameters
    ----------
    self_clocked : bool
        Keep the period with absolute deadlines and request measurements (polled bench).
    u_max : float
        Command limit, ``|u_i| <= u_max`` (> 0; ``inf`` for none).
    du_max : float
        Rate limit in input units per second (> 0; ``inf`` for none).
    on_fault : {"hold", "zero", "stop"}
        Policy on a fault (see the module docstring).
    timeout : float
        Seconds without a valid measurement after which the run ends (bench stopped).
    connect_timeout : float
        Seconds to wait for the first measurement (the hello is repeated every 0.2 s).
    spin_us : float
        Self-clocked: busy-wait before each deadline in us (< half the period).
    reply_timeout : float
        Self-clocked: how long after the deadline a measurement is awaited, as a fraction
        of the period (0 < value < 1).
    chunk : int
        Rows per log chunk.
    duration : float, optional
        Seconds to run (default: the experiment's).
    bind : tuple of (str, int), optional
        Local address (default: any, ephemeral port).
    """

    self_clocked: bool = False
    u_max: float = math.inf
    du_max: float = math.inf
    on_fault: str = "stop"
    timeout: float = 1.0
    connect_timeout: float = 10.0
    spin_us: float = 100.0
    reply_timeout: float = 0.8
    chunk: int = 1000
    duration: float | None = None
    bind: tuple[str, int] | None = None

    def check(self, dt: float) -> None:
        """Validate against the sampling period ``dt``.

        Parameters
        ----------
        dt : float
            Sampling period in s.

        Raises
        ------
        RTRunError
            Naming the option and its accepted range.
        """
        if not self.u_max > 0:
            raise RTRunError(f"--u-max: must be > 0 (input units), got {self.u_max}")
        if not self.du_max > 0:
            raise RTRunError(f"--du-max: must be > 0 (input units per s), got {self.du_max}")
        if self.on_fault not in FAULT_POLICIES:
            raise RTRunError(
                f"--on-fault: must be one of {', '.join(FAULT_POLICIES)}, got {self.on_fault!r}"
            )
        if not (math.isfinite(self.timeout) and self.timeout > 0):
            raise RTRunError(f"--timeout: must be > 0 s, got {self.timeout}")
        if not (math.isfinite(self.connect_timeout) and self.connect_timeout > 0):
            raise RTRunError(f"--connect-timeout: must be > 0 s, got {self.connect_timeout}")
        if not 0 <= self.spin_us < 0.5e6 * dt:
            raise RTRunError(
                f"--spin-us: must be in [0, {0.5e6 * dt:g}) us (half the period; a "
                f"longer spin is a busy-wait that Linux throttles under SCHED_FIFO), "
                f"got {self.spin_us}"
            )
        if not 0 < self.reply_timeout < 1:
            raise RTRunError(
                f"--reply-timeout: must be in (0, 1) periods, got {self.reply_timeout}"
            )
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise RTRunError(f"--duration: must be > 0 s, got {self.duration}")


class _Cycle:
    """One controller, its safety layer and its log: handles measurement ``k``."""

    def __init__(self, ctrl: Any, dt: float, opts: LoopOptions, log: ChunkLog, cols: dict, n: int):
        self.ctrl, self.dt, self.opts, self.log = ctrl, dt, opts, log
        m = ctrl.m
        self.m = m
        self.u = np.zeros(m)
        self.u_prev = np.zeros(m)
        self.u_good = np.zeros(m)
        self.fault: str | None = None
        self.stop = False
        self.last_seq = -1
        self.counts = {
            "handled": 0,
            "skipped": 0,
            "stale": 0,
            "malformed": 0,
            "faults": 0,
            "saturated": 0,
            "rate_limited": 0,
            "no_reply": 0,
            "foreign": 0,
        }
        ffw = getattr(ctrl, "feedforward", None)
        self._ffw_online = ffw if ffw is not None and hasattr(ffw, "solve") else None
        self.packer = P.CommandPacker(m)
        self.timing = TimingArrays(n)
        self._c = cols
        self._views = [(v, cols["ctrl:" + name]) for name, v in ctrl.last.items()]

    def _fault(self, kind: str, t: float, message: str, values: dict | None = None) -> None:
        self.counts["faults"] += 1
        if self.fault is None:
            self.fault = kind
            self.log.event(
                Event(
                    t=t,
                    kind=kind,
                    message=f"{message}; policy: {self.opts.on_fault}",
                    values=values or {},
                )
            )
            if self.opts.on_fault == "stop":
                self.stop = True

    def compute(self, seq: int, y: np.ndarray) -> int:
        """Compute the command for sample ``seq`` into :attr:`u`; return its flags."""
        ctrl, opts, dt = self.ctrl, self.opts, self.dt
        t = seq * dt
        gap = seq - self.last_seq - 1
        flags = 0
        if self.fault is None and gap > 0:
            self.counts["skipped"] += gap
            if self._ffw_online is not None:
                try:
                    for _ in range(gap):
                        self._ffw_online.step()
                except NewtonFailure as exc:
                    self._fault("newton_failed", t, f"feedforward while catching up: {exc}")
        self.last_seq = seq
        ok = False
        scalar = self.m == 1  # scalar fast path: float tests instead of numpy reductions
        if self.fault is None:
            if not (math.isfinite(y[0]) if scalar else np.all(np.isfinite(y))):
                self._fault("nonfinite", t, f"non-finite measurement y = {y.tolist()} at seq {seq}")
            else:
                try:
                    u = ctrl.step(t, y)
                    last = ctrl.last
                    if "outside" in last and last["outside"][0] != 0:
                        e = last["e"]
                        psi = float(last["psi"][0])
                        self._fault(
                            "left_funnel",
                            t,
                            f"|e| = {float(np.linalg.norm(e)):.6g} reached psi = "
                            f"{psi:.6g} at t = {t:.6g} s",
                            {"e_norm": float(np.linalg.norm(e)), "psi": psi},
                        )
                    elif not (math.isfinite(u[0]) if scalar else np.all(np.isfinite(u))):
                        self._fault(
                            "nonfinite", t, f"non-finite controller output u = {u.tolist()}"
                        )
                    else:
                        self.u[:] = u
                        ok = True
                except NewtonFailure as exc:
                    self._fault("newton_failed", t, str(exc))
                except RuntimeError as exc:  # FunnelViolation (on_boundary = "raise")
                    if type(exc).__name__ != "FunnelViolation":
                        raise
                    self._fault("left_funnel", t, str(exc))
        if not ok:
            if self.stop or opts.on_fault == "zero":
                self.u[:] = 0.0
                flags |= P.CMD_ZERO | (P.CMD_STOP if self.stop else 0)
            else:
                self.u[:] = self.u_good
                flags |= P.CMD_HOLD
        if not self.stop:
            u = self.u
            over = abs(u[0]) > opts.u_max if scalar else np.any(np.abs(u) > opts.u_max)
            if opts.u_max < math.inf and over:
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
                self.u_good[:] = u
        self.u_prev[:] = self.u
        self.counts["handled"] += 1
        return flags

    def record(
        self,
        seq: int,
        t_bench: float,
        y: np.ndarray,
        status: int,
        flags: int,
        start: int,
        recv: int,
        cend: int,
        send: int,
    ) -> None:
        """Store timestamps and one log row for the cycle just answered."""
        ta = self.timing
        i = ta.count
        if i < ta.n:
            ta.seq[i], ta.start[i], ta.recv[i], ta.compute_end[i], ta.send[i] = (
                seq,
                start,
                recv,
                cend,
                send,
            )
            ta.count = i + 1
        log, c = self.log, self._c
        row = log.buf[log.i]
        row[0] = seq * self.dt
        row[c["seq"]] = seq
        row[c["t_bench"]] = t_bench
        row[c["y"]] = y
        for v, sl in self._views:
            row[sl] = v
        row[c["u"]] = self.u
        row[c["flags"]] = flags
        row[c["bench_status"]] = status
        row[c["rt.start_ns"]] = start
        row[c["rt.recv_ns"]] = recv
        row[c["rt.compute_end_ns"]] = cend
        row[c["rt.send_ns"]] = send
        log.commit()


def _columns(ctrl: Any) -> tuple[list[str], dict[str, Any]]:
    m = ctrl.m

    def vec(base: str, k: int) -> list[str]:
        return [base] if k == 1 else [f"{base}[{i}]" for i in range(k)]

    names = ["t", "seq", "t_bench", *vec("y", m)]
    cols: dict[str, Any] = {}
    for base, v in ctrl.last.items():
        key = "u_ctrl" if base == "u" else base
        k = np.size(v)
        j = len(names)
        names += vec(key, k)
        cols["ctrl:" + base] = slice(j, j + k)
    j = len(names)
    names += vec("u", m)
    cols["u"] = slice(j, j + m)
    cols["y"] = slice(3, 3 + m)
    for extra in (
        "flags",
        "bench_status",
        "rt.start_ns",
        "rt.recv_ns",
        "rt.compute_end_ns",
        "rt.send_ns",
    ):
        cols[extra] = len(names)
        names.append(extra)
    cols["seq"], cols["t_bench"] = 1, 2
    return names, cols


def run_controller(
    ctrl: Any,
    rate: float,
    duration: float,
    bench: tuple[str, int],
    out: str | Path,
    *,
    opts: LoopOptions | None = None,
    setup: RealtimeSetup | None = None,
    meta: dict | None = None,
) -> tuple[Any, str]:
    """Run ``ctrl`` against a bench over UDP; write the log to ``out``.

    Parameters
    ----------
    ctrl : Controller
        The controller (``reset``, ``step``, ``last``, ``m``), e.g. from
        :func:`servofunnel.experiments.build.build_controller`.
    rate : float
        Sampling rate in Hz (> 0).
    duration : float
        Seconds to run; the run ends after sample ``round(duration * rate)`` or when the
        bench ends it.
    bench : tuple of (str, int)
        The bench's UDP address.
    out : str or os.PathLike
        Run directory.
    opts : LoopOptions, optional
        Loop options (defaults: bench-clocked, no limits, ``on_fault="stop"``).
    setup : RealtimeSetup, optional
        Process settings, applied just before the loop (default: timer slack, gc frozen).
    meta : dict, optional
        Extra metadata for the log (e.g. ``config``, ``name``).

    Returns
    -------
    tuple of (Result, str)
        The saved run and a text report (settings, counters, timing summary).

    Raises
    ------
    RTRunError
        On invalid options.
    """
    if not (math.isfinite(rate) and rate > 0):
        raise RTRunError(f"rate: must be > 0 Hz, got {rate}")
    dt = 1.0 / rate
    opts = opts or LoopOptions()
    opts.check(dt)
    if opts.duration is not None:
        duration = opts.duration
    setup = setup or RealtimeSetup()
    n = round(duration / dt) + 1
    names, cols = _columns(ctrl)
    meta = dict(meta or {})
    meta.update(
        role="controller",
        rate=rate,
        dt=dt,
        bench=f"udp://{bench[0]}:{bench[1]}",
        mode="self-clocked" if opts.self_clocked else "bench-clocked",
        u_max=opts.u_max,
        du_max=opts.du_max,
        on_fault=opts.on_fault,
    )
    log = ChunkLog(out, names, chunk=opts.chunk, meta=meta)
    ctrl.reset(0.0, dt)
    cyc = _Cycle(ctrl, dt, opts, log, cols, n + 16)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(opts.bind or ("0.0.0.0", 0))
    sock.connect(bench)
    rbuf = bytearray(2048)
    y = np.zeros(ctrl.m)
    status_end = "ok"
    old_term = signal.signal(signal.SIGTERM, _raise_terminate)
    report = setup.apply()
    t_origin = time.perf_counter_ns()
    try:
        if opts.self_clocked:
            status_end = _self_clocked(cyc, sock, rbuf, y, n, dt, opts, t_origin)
        else:
            status_end = _bench_clocked(cyc, sock, rbuf, y, n, dt, opts, t_origin)
    except (KeyboardInterrupt, _Terminate) as exc:
        what = "SIGTERM" if isinstance(exc, _Terminate) else "SIGINT (Ctrl-C)"
        log.event(
            Event(
                t=max(cyc.last_seq, 0) * dt,
                kind="interrupted",
                message=f"{what}: zero command sent, log closed",
            )
        )
        status_end = "interrupted"
    finally:
        setup.restore()
        signal.signal(signal.SIGTERM, old_term)
        try:  # final zero command, flagged STOP
            sock.send(
                cyc.packer.pack(max(cyc.last_seq, 0), np.zeros(ctrl.m), P.CMD_STOP | P.CMD_ZERO)
            )
        except OSError:
            pass
        sock.close()
    if status_end == "ok" and cyc.fault is not None:
        status_end = cyc.fault
    per = timing_report(cyc.timing, dt, self_clocked=opts.self_clocked)
    log.counters = dict(cyc.counts)
    summary = format_summary(per, title="controller timing")
    complete = len(per["missed"]) == log.rows + log.i
    res = log.close(
        status_end,
        extra={f"rt.{k}": v for k, v in per.items()} if complete else None,
        meta={
            "counters": dict(cyc.counts),
            "setup": report,
            "missed_deadlines": int(np.sum(per["missed"])),
            "timing_summary": summary,
        },
    )
    lines = [
        *report,
        "counters: " + ", ".join(f"{k} {v}" for k, v in cyc.counts.items()),
        f"status: {res.status}",
    ]
    lines += [f"event: {e.kind} at t = {e.t:.6g} s: {e.message}" for e in res.events]
    return res, "\n".join(lines) + "\n" + summary


def _raise_terminate(signum, frame):
    raise _Terminate()


def _handle(
    cyc: _Cycle,
    sock: socket.socket,
    rbuf: bytearray,
    nbytes: int,
    y: np.ndarray,
    start: int,
    recv: int,
    want: int = -1,
) -> int:
    """Parse one datagram; answer it if it is the next measurement. Returns a code:
    0 handled, 1 ignored (malformed/stale), 2 bench ended the run, 3 stop after this."""
    parsed = P.parse_measurement(rbuf, nbytes, cyc.m, y)
    if parsed is None:
        cyc.counts["malformed"] += 1
        return 1
    seq, t_bench, status = parsed
    if status & P.MEAS_END:
        return 2
    if seq <= cyc.last_seq or seq < want:  # self-clocked: only the sample requested
        cyc.counts["stale"] += 1
        return 1
    flags = cyc.compute(seq, y)
    cend = time.perf_counter_ns()
    try:
        sock.send(cyc.packer.pack(seq, cyc.u, flags))
    except ConnectionRefusedError:
        return 2  # the bench's port closed: it ended the run
    send = time.perf_counter_ns()
    cyc.record(
        seq, t_bench, y, status, flags, start - cyc.t0, recv - cyc.t0, cend - cyc.t0, send - cyc.t0
    )
    return 3 if cyc.stop else 0


def _connect(
    cyc: _Cycle, sock: socket.socket, rbuf: bytearray, opts: LoopOptions, rate: float
) -> int:
    """Send hellos until a datagram arrives; return its size."""
    hello = P.pack_hello(cyc.m, rate)
    t_end = time.monotonic() + opts.connect_timeout
    sock.settimeout(0.2)
    while True:
        sock.send(hello)
        try:
            return sock.recv_into(rbuf)
        except (TimeoutError, ConnectionRefusedError):
            if time.monotonic() > t_end:
                raise _NoBench(
                    f"no measurement from the bench within --connect-timeout "
                    f"{opts.connect_timeout:g} s (is it running, at this address and rate?)"
                ) from None


def _gone(cyc: _Cycle, t: float) -> str:
    cyc.log.event(
        Event(
            t=t,
            kind="bench_timeout",
            message="the bench's port is closed (bench ended without END)",
        )
    )
    return "bench_timeout"


class _NoBench(Exception):
    pass


def _bench_clocked(cyc, sock, rbuf, y, n, dt, opts, t_origin) -> str:
    cyc.t0 = t_origin
    try:
        nb = _connect(cyc, sock, rbuf, opts, 1.0 / dt)
    except _NoBench as exc:
        cyc.log.event(Event(t=0.0, kind="bench_timeout", message=str(exc)))
        return "bench_timeout"
    sock.settimeout(opts.timeout)
    recv = time.perf_counter_ns()
    while True:
        code = _handle(cyc, sock, rbuf, nb, y, recv, recv)
        if code == 2:
            return "ok"
        if code == 3:
            return cyc.fault or "ok"
        if cyc.last_seq >= n - 1:
            return "ok"
        try:
            nb = sock.recv_into(rbuf)
        except (TimeoutError, ConnectionRefusedError) as exc:
            t = max(cyc.last_seq, 0) * dt
            why = "no datagram" if isinstance(exc, TimeoutError) else "the bench's port is closed"
            cyc.log.event(
                Event(
                    t=t,
                    kind="bench_timeout",
                    message=f"{why} for --timeout {opts.timeout:g} s after seq {cyc.last_seq}: "
                    "bench stopped sending; zero command sent, log closed",
                )
            )
            return "bench_timeout"
        recv = time.perf_counter_ns()


def _self_clocked(cyc, sock, rbuf, y, n, dt, opts, t_origin) -> str:
    cyc.t0 = t_origin
    req = bytearray(P.HEADER.size)
    dt_ns = round(dt * 1e9)
    spin = int(opts.spin_us * 1e3)
    reply_ns = int(opts.reply_timeout * dt_ns)
    try:
        _connect(cyc, sock, rbuf, opts, 1.0 / dt)  # any reply: the bench is there
    except _NoBench as exc:
        cyc.log.event(Event(t=0.0, kind="bench_timeout", message=str(exc)))
        return "bench_timeout"
    T0 = time.perf_counter_ns() + 2 * dt_ns
    cyc.t0 = T0
    sock.setblocking(False)
    fds = (sock,)
    last_ok = time.perf_counter_ns()
    for k in range(n):
        deadline = T0 + k * dt_ns
        start = wait_until(deadline, spin)
        try:
            sock.send(P.pack_request(req, cyc.m, k))
        except ConnectionRefusedError:
            return _gone(cyc, k * dt)
        got = False
        while True:
            rem = deadline + reply_ns - time.perf_counter_ns()
            if rem <= 0:
                break
            # select has microsecond timeouts (a socket timeout rounds up to milliseconds)
            if not select.select(fds, (), (), rem * 1e-9)[0]:
                break
            try:
                nb = sock.recv_into(rbuf)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            recv = time.perf_counter_ns()
            code = _handle(cyc, sock, rbuf, nb, y, start, recv, k)
            if code == 2:
                return "ok"
            if code == 3:
                return cyc.fault or "ok"
            if code == 0:
                got = True
                last_ok = recv
                break
        if not got:
            cyc.counts["no_reply"] += 1
            if time.perf_counter_ns() - last_ok > opts.timeout * 1e9:
                cyc.log.event(
                    Event(
                        t=k * dt,
                        kind="bench_timeout",
                        message=f"no valid measurement for --timeout {opts.timeout:g} s "
                        f"(last seq {cyc.last_seq}); zero command sent, log closed",
                    )
                )
                return "bench_timeout"
    return "ok"
