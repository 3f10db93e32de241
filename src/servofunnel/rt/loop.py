"""The controller side of the real-time loop: answer a bench over UDP.

One job (hence its length): the controller's side of the protocol, handshake to STOP.

The protocol, both clocking modes and every rule are specified in ``docs/rt-protocol.md``;
this module follows it. In short:

* **handshake:** hellos every ``hello_interval`` s until the bench answers with a welcome
  (or, bench-clocked, with a first measurement), an error (the run ends
  ``bench_refused``, naming the mismatch) or ``connect_timeout`` passes;
* **bench-clocked** (default): the bench samples at ``t_k`` and sends measurement ``k``;
  the loop waits for it (sleeping in ``select`` until ``spin_us`` before its expected
  arrival, then polling), computes ``u_k = controller.step(t_k, y_k)`` and replies at
  once. The controller's time is ``t_k = k * dt`` from the sample index;
* **self-clocked** (``self_clocked=True``, polled bench): absolute deadlines ``T0 + k dt``
  (sleep, then spin ``spin_us``), a request for sample ``k`` at each, its measurement
  awaited until ``reply_timeout`` periods after the deadline.

Safety per measurement is :class:`~servofunnel.rt.safety.SafetyLayer` (sequence rules,
faults and their bounded policies, limits). The bench's status bits are acted on: a
tripped watchdog or a bench fault ends the run ``bench_fault``; an END before the last
sample ends it ``ended_early``; ``HELD`` is counted. Statuses are those of
:mod:`servofunnel.sim.status`; a run that ends early never ends ``ok``. SIGINT and SIGTERM
end the loop with STOP commands and a closed log (status ``interrupted``); the log is
written by a background thread (:class:`~servofunnel.rt.log.ChunkLog`).
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.core.protocols import expand_names
from servofunnel.rt import protocol as P
from servofunnel.rt.auth import Auth, link_line
from servofunnel.rt.fastpath import STEPPED, make_fast_cycle
from servofunnel.rt.log import ChunkLog
from servofunnel.rt.safety import FAULT_POLICIES, SafetyLayer, SafetyOptions
from servofunnel.rt.setup import RealtimeSetup
from servofunnel.rt.timing import TimingArrays, format_summary, timing_report
from servofunnel.rt.transport import Endpoint, RTRunError, parse_udp_address, wait_until
from servofunnel.sim.results import Event
from servofunnel.sim.status import STATUSES

__all__ = [
    "FAULT_POLICIES",
    "LoopOptions",
    "RTRunError",
    "RealtimeSetup",
    "parse_udp_address",
    "run_controller",
    "wait_until",
]

STOP_REPEATS = 3
"""The final STOP command is sent this many times (it may be lost; repeats are harmless)."""


class Terminate(Exception):
    """Raised by the SIGTERM handler to leave a loop."""


def raise_terminate(signum, frame):
    """SIGTERM handler: raise :class:`Terminate` in the main thread."""
    raise Terminate()


@dataclass
class LoopOptions(SafetyOptions):
    """Options of :func:`run_controller` (the safety options, and timing and transport).

    Parameters
    ----------
    u_max, du_max, on_fault, hold_max, seq_window
        See :class:`~servofunnel.rt.safety.SafetyOptions`.
    self_clocked : bool
        Keep the period with absolute deadlines and request measurements (polled bench).
    timeout : float
        Seconds without a valid measurement after which the run ends ``bench_timeout``.
    connect_timeout : float
        Seconds to wait for the bench's welcome.
    hello_interval : float
        Seconds between hellos while connecting.
    spin_us : float
        Busy-wait before each deadline (self-clocked) or before each expected
        measurement (bench-clocked), in us (< half the period).
    reply_timeout : float
        Self-clocked: how long after the deadline a measurement is awaited, as a fraction
        of the period (0 < value < 1).
    chunk : int
        Rows per log chunk.
    duration : float, optional
        Seconds to run (default: the experiment's).
    bind : tuple of (str, int), optional
        Local address (default: any, ephemeral port).
    key : bytes, optional
        Pre-shared key: authenticate every datagram (HMAC-SHA256, ``docs/rt-protocol.md``
        section 14); from :func:`servofunnel.rt.auth.load_key`, never logged.
    fast_path : bool
        Handle nominal measurements in one C call (:mod:`servofunnel.rt.fastpath`) when
        the controller has a compiled step (default True); False: always the Python path.
        Both send the same commands and log the same rows.
    """

    self_clocked: bool = False
    timeout: float = 1.0
    connect_timeout: float = 10.0
    hello_interval: float = 0.2
    spin_us: float = 100.0
    reply_timeout: float = 0.8
    chunk: int = 1000
    duration: float | None = None
    bind: tuple[str, int] | None = None
    key: bytes | None = field(default=None, repr=False)
    fast_path: bool = True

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
        self.check_safety(dt)
        for name, v in (
            ("--timeout", self.timeout),
            ("--connect-timeout", self.connect_timeout),
            ("--hello-interval", self.hello_interval),
        ):
            if not (math.isfinite(v) and v > 0):
                raise RTRunError(f"{name}: must be a finite number > 0 s, got {v}")
        if not 0 <= self.spin_us < 0.5e6 * dt:
            raise RTRunError(
                f"--spin-us: must be in [0, {0.5e6 * dt:g}) us (half the period), "
                f"got {self.spin_us}"
            )
        if not 0 < self.reply_timeout < 1:
            raise RTRunError(
                f"--reply-timeout: must be in (0, 1) periods, got {self.reply_timeout}"
            )
        if isinstance(self.chunk, bool) or int(self.chunk) != self.chunk or self.chunk < 1:
            raise RTRunError(f"--chunk: must be an integer >= 1 rows, got {self.chunk}")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise RTRunError(f"--duration: must be > 0 s, got {self.duration}")


def _columns(ctrl: Any) -> tuple[list[str], dict[str, Any]]:
    m = ctrl.m
    names = ["t", "seq", "t_bench", *expand_names("y", m), *expand_names("u_bench", m)]
    cols: dict[str, Any] = {"seq": 1, "t_bench": 2, "y": slice(3, 3 + m)}
    cols["u_bench"] = slice(3 + m, 3 + 2 * m)
    for base, v in ctrl.last.items():
        key = "u_ctrl" if base == "u" else base
        k = np.size(v)
        j = len(names)
        names += expand_names(key, k)
        cols["ctrl:" + base] = slice(j, j + k)
    j = len(names)
    names += expand_names("u", m)
    cols["u"] = slice(j, j + m)
    for extra in ("flags", "bench_status", *(f"rt.{x}_ns" for x in TIMES)):
        cols[extra] = len(names)
        names.append(extra)
    return names, cols


TIMES = ("start", "recv", "compute_end", "send")


class _Run:
    """One run: the endpoint, the safety layer, the log; handles each datagram."""

    def __init__(self, ep: Endpoint, ctrl: Any, dt: float, n: int, opts: LoopOptions, log):
        self.ep, self.ctrl, self.dt, self.n, self.opts, self.log = ep, ctrl, dt, n, opts, log
        self.m = int(ctrl.m)
        self.safety = SafetyLayer(ctrl, dt, opts)
        self.packer = P.CommandPacker(self.m)
        self.timing = TimingArrays(n + 16)
        self.y = np.zeros(self.m)
        self.u_bench = np.zeros(self.m)
        self.counts = {"malformed": 0, "future": 0, "no_reply": 0, "bench_held": 0}
        self.polled = 0  # bench-clocked: measurements that arrived while polling (spinning)
        self.auth = Auth(opts.key) if opts.key else None
        self.end: str | None = None  # the run's status once it must end
        self.want = -1  # self-clocked: the sample requested
        self.start = 0
        self.t0 = 0
        _, self.cols = _columns(ctrl)
        self._views = [(v, self.cols["ctrl:" + k]) for k, v in ctrl.last.items()]
        self.fast, self.cycle_path = make_fast_cycle(self)
        self.handle = self.on_datagram if self.fast is None else self.on_datagram_fast
        self._send_col = self.cols["rt.send_ns"]

    def event(self, kind: str, message: str, values: dict | None = None) -> None:
        t = max(self.safety.last_seq, 0) * self.dt
        self.log.event(Event(t=t, kind=kind, message=message, values=values or {}))

    def finish(self, status: str, kind: str, message: str, values: dict | None = None) -> bool:
        self.event(kind, message, values)
        self.end = status
        return True

    def tx(self, data) -> None:
        """Send a message of the run (sealed when the link is authenticated)."""
        if self.auth is None:
            self.ep.send(data)
        elif self.auth.ready:  # before the welcome there is no run to send in
            self.ep.send(self.auth.seal(data))

    def on_datagram(self, nb: int, recv: int) -> bool:
        """Handle the datagram in the endpoint's buffer; True: stop waiting."""
        buf = self.ep.buf
        if self.auth is not None:
            if nb >= 24 and buf[5] == P.KIND_ERROR:
                nb = self.auth.open_reply(buf, nb, with_nonce=False)
            else:
                nb = self.auth.open(buf, nb)
            if nb < 0:
                return False
        parsed = P.parse_measurement(buf, nb, self.m, self.y, self.u_bench)
        if parsed is None:
            h = P.parse_header(buf, nb, any_version=True)
            if h is not None and h[0] == P.KIND_ERROR:
                return self.refused(nb)
            if h is None or h[0] != P.KIND_WELCOME:  # a repeated welcome is harmless
                self.counts["malformed"] += 1
            return False
        seq, t_bench, status = parsed
        return self._handle(seq, t_bench, status, recv, None)

    def on_datagram_fast(self, nb: int, recv: int) -> bool:
        """:meth:`on_datagram` with the nominal case in one C call (``fastpath``)."""
        log, ta = self.log, self.timing
        r = self.fast.call(nb, recv, log.i, ta.count)
        if r >= 0:  # handled in C: command ready in fast.tx, log row filled but the send
            self.safety.last_seq = r
            self.ep.send(self.fast.tx)
            send = time.perf_counter_ns() - self.t0
            i = ta.count
            if i < ta.n:
                ta.send[i] = send
                ta.count = i + 1
            log.buf[log.i, self._send_col] = send
            if log.commit():
                self.fast.rebase()
            return True
        fast = self.fast
        fast.pull()
        try:
            if r == STEPPED:  # the controller stepped in C and flagged: finish it here
                seq, t_bench, status, flags = fast.pending
                return self._handle(seq, t_bench, status, recv, flags)
            return self.on_datagram(nb, recv)
        finally:
            fast.push()

    def _handle(self, seq: int, t_bench: float, status: int, recv: int, stepped) -> bool:
        """A parsed measurement (``stepped``: the flags of the controller's step run in C)."""
        last = self.safety.last_seq
        if status & P.MEAS_END:
            return self.bench_end(seq, status)
        if status & (P.MEAS_WATCHDOG | P.MEAS_FAULT):
            what = "watchdog tripped" if status & P.MEAS_WATCHDOG else "bench fault"
            return self.finish(
                "bench_fault",
                "bench_fault",
                f"the bench reports {what} (status bits {status:#x}) in measurement {seq}; "
                "STOP sent, log closed",
                {"seq": seq, "status": status},
            )
        if self.want >= 0 and seq != self.want:  # self-clocked: only the sample requested
            if seq > self.want:
                self.counts["future"] += 1  # a reply to a request not made (yet)
            else:
                self.safety.counts["stale"] += 1
            return False
        if status & P.MEAS_HELD:
            self.counts["bench_held"] += 1
        flags = self.safety.step(seq, self.y, stepped)
        if flags is None:
            return False
        cend = time.perf_counter_ns()
        self.tx(self.packer.pack(seq, self.safety.u, flags))
        send = time.perf_counter_ns()
        if self.safety.accepted:  # a refused jump is an event, not a sample of the log
            self.record(seq, t_bench, status, flags, recv, cend, send)
        if self.safety.events:
            for ev in self.safety.events:
                self.log.event(ev)
            self.safety.events.clear()
        if self.safety.stop:
            self.end = self.safety.fault or "fault"
            return True
        if self.safety.last_seq >= self.n - 1:
            self.end = self.safety.fault or "ok"
            return True
        return self.safety.last_seq > last or self.want >= 0

    def bench_end(self, seq: int, status: int) -> bool:
        # the bench ran every planned sample (the last measurements may have been lost:
        # skipped samples, as anywhere else in the run)
        done = self.safety.last_seq >= self.n - 1 or seq >= self.n
        if status & (P.MEAS_WATCHDOG | P.MEAS_FAULT):
            return self.finish(
                "bench_fault",
                "bench_fault",
                f"the bench ended the run after {seq} samples with status bits {status:#x} "
                f"({'watchdog' if status & P.MEAS_WATCHDOG else 'fault'})",
                {"samples": seq, "status": status},
            )
        if done:
            self.end = self.safety.fault or "ok"
            return True
        return self.finish(
            "ended_early",
            "ended_early",
            f"the bench ended the run after {seq} samples; {self.n} were planned "
            f"(last handled seq {self.safety.last_seq})",
            {"samples": seq, "planned": self.n},
        )

    def refused(self, nb: int) -> bool:
        code, m, rate, vmin, vmax = P.parse_error(self.ep.buf, nb) or (0, 0, 0.0, 0, 0)
        name = P.ERROR_NAMES.get(code, f"code {code}")
        if code == P.ERR_AUTH:
            return self.finish(
                "bench_refused",
                "bench_refused",
                "the bench refused the run (auth): it authenticates its link; give --key-file "
                "with the bench's key",
                {"code": code},
            )
        return self.finish(
            "bench_refused",
            "bench_refused",
            f"the bench refused the run ({name}): it has m = {m}, rate {rate:g} Hz, "
            f"protocol versions {vmin}..{vmax}; this controller: m = {self.m}, rate "
            f"{1 / self.dt:g} Hz, versions {P.VERSION_MIN}..{P.VERSION_MAX}",
            {"code": code},
        )

    def record(self, seq, t_bench, status, flags, recv, cend, send) -> None:
        ta, t0 = self.timing, self.t0
        i = ta.count
        start = self.start if self.opts.self_clocked else recv
        if i < ta.n:
            ta.seq[i], ta.start[i], ta.recv[i] = seq, start - t0, recv - t0
            ta.compute_end[i], ta.send[i] = cend - t0, send - t0
            ta.count = i + 1
        log, c = self.log, self.cols
        row = log.buf[log.i]
        row[0] = seq * self.dt
        row[1], row[2] = seq, t_bench
        row[c["y"]] = self.y
        row[c["u_bench"]] = self.u_bench
        fresh = self.safety.computed
        for v, sl in self._views:
            row[sl] = v if fresh else math.nan
        row[c["u"]] = self.safety.u
        row[c["flags"]], row[c["bench_status"]] = flags, status
        row[c["rt.start_ns"]], row[c["rt.recv_ns"]] = start - t0, recv - t0
        row[c["rt.compute_end_ns"]], row[c["rt.send_ns"]] = cend - t0, send - t0
        log.commit()

    def connect(self, rate: float) -> bool:
        """Hello until welcome, error, a measurement or the connect timeout; True: go on."""
        hello = P.pack_hello(self.m, rate)
        t_end = time.perf_counter_ns() + int(self.opts.connect_timeout * 1e9)
        step = int(self.opts.hello_interval * 1e9)
        state = {"welcome": False}

        def first(nb: int, recv: int) -> bool:
            buf = self.ep.buf
            if self.auth is not None:  # only a verified welcome or error starts or ends it
                kind = buf[5] if nb >= 24 else 0
                if kind not in (P.KIND_WELCOME, P.KIND_ERROR):
                    self.counts["malformed"] += 1
                    return False
                nb = self.auth.open_reply(buf, nb, with_nonce=kind == P.KIND_WELCOME)
                if nb < 0:
                    return False
            w = P.parse_welcome(self.ep.buf, nb)
            if w is not None:
                if w[0] != self.m or abs(w[1] - rate) > 1e-9 * rate:
                    return self.finish(
                        "bench_refused",
                        "bench_refused",
                        f"the bench welcomed m = {w[0]} at {w[1]:g} Hz; this controller "
                        f"has m = {self.m} at {rate:g} Hz",
                    )
                state["welcome"] = True
                return True
            h = P.parse_header(self.ep.buf, nb, any_version=True)
            if h is not None and h[0] == P.KIND_ERROR:
                return self.refused(nb)
            if not self.opts.self_clocked and h is not None and h[0] == P.KIND_MEASUREMENT:
                state["welcome"] = True  # bench-clocked: a measurement is an implicit welcome
                self.handle(nb, recv)
                return True
            self.counts["malformed"] += 1
            return False

        if self.auth is not None:
            hello = self.auth.seal_hello(hello)
        while True:
            self.ep.send(hello)
            now = time.perf_counter_ns()
            if self.ep.receive_until(min(now + step, t_end), first):
                return state["welcome"] and self.end is None
            if time.perf_counter_ns() >= t_end:
                self.finish(
                    "bench_timeout",
                    "bench_timeout",
                    f"no welcome from the bench within --connect-timeout "
                    f"{self.opts.connect_timeout:g} s (is it running, at this address?)",
                )
                return False

    def timed_out(self) -> None:
        self.finish(
            "bench_timeout",
            "bench_timeout",
            f"no valid measurement for --timeout {self.opts.timeout:g} s after seq "
            f"{self.safety.last_seq}: the bench stopped sending; STOP sent, log closed",
        )

    def bench_clocked(self) -> None:
        """Answer measurements until the run ends (sleeping until ``spin_us`` before the
        expected arrival, then polling; never longer than twice the spin)."""
        dt_ns = round(self.dt * 1e9)
        spin = int(self.opts.spin_us * 1e3)
        timeout = int(self.opts.timeout * 1e9)
        base = None  # earliest arrival pattern: min_k(arrival_k - k dt)
        if self.fast is not None:
            self.fast.push()
        while self.end is None:
            k = self.safety.last_seq
            now = time.perf_counter_ns()
            if spin and base is not None:
                expected = base + (k + 1) * dt_ns
                if self.ep.receive_until(expected - spin, self.handle):
                    base = self._base(base, dt_ns)
                    continue
                t_spin = time.perf_counter_ns() + 2 * spin
                got = False
                while not got and time.perf_counter_ns() < t_spin:
                    got = self.ep.drain(self.handle)
                if got:
                    self.polled += 1
                    base = self._base(base, dt_ns)
                    continue
            if not self.ep.receive_until(now + timeout, self.handle):
                if self.safety.last_seq == k:
                    self.timed_out()
                    return
            base = self._base(base, dt_ns)

    def _base(self, base: int | None, dt_ns: int) -> int | None:
        ta = self.timing
        if ta.count == 0:
            return base
        i = ta.count - 1
        b = int(ta.recv[i]) + self.t0 - int(ta.seq[i]) * dt_ns
        return b if base is None else min(base, b)

    def self_clocked(self) -> None:
        """Request and answer sample ``k`` at each absolute deadline."""
        dt_ns = round(self.dt * 1e9)
        spin = int(self.opts.spin_us * 1e3)
        reply_ns = int(self.opts.reply_timeout * dt_ns)
        req = bytearray(P.HEADER.size)
        T0 = time.perf_counter_ns() + 2 * dt_ns
        self.t0 = T0
        last_ok = T0
        fast = self.fast
        if fast is not None:
            fast.push()
        for k in range(self.n):
            deadline = T0 + k * dt_ns
            self.start = wait_until(deadline, spin)
            self.want = k
            if fast is not None:
                fast.request(k, self.start)
            self.tx(P.pack_request(req, self.m, k))
            got = self.ep.receive_until(deadline + reply_ns, self.handle)
            if self.end is not None:
                return
            if got and self.safety.last_seq == k:
                last_ok = time.perf_counter_ns()
                continue
            self.counts["no_reply"] += 1
            if time.perf_counter_ns() - last_ok > self.opts.timeout * 1e9:
                self.timed_out()
                return
        self.end = self.safety.fault or "ok"


def _cycle_line(run: _Run) -> str:
    """Which path handled the measurements (the summary's ``cycle:`` line)."""
    fast = run.fast
    if fast is None:
        return run.cycle_path
    if run.auth is not None and not run.auth.c_state:
        return f"Python (authentication in {run.auth.backend})"
    n = run.safety.counts["handled"]
    return f"C fast path ({fast.cycles} of {n} measurements handled in C, the others in Python)"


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
        The bench's UDP address (replies are accepted from any port of its host).
    out : str or os.PathLike
        Run directory.
    opts : LoopOptions, optional
        Loop options (defaults: bench-clocked, no limits, ``on_fault="stop"``).
    setup : RealtimeSetup, optional
        Process settings, applied just before the loop (default: SCHED_FIFO where
        permitted, timer slack, gc frozen).
    meta : dict, optional
        Extra metadata for the log (e.g. ``config``, ``name``).

    Returns
    -------
    tuple of (Result, str)
        The saved run and a text report (settings, counters, timing summary).

    Raises
    ------
    RTRunError
        On invalid options, or if the local address cannot be bound (before anything is
        written).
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
    ep = Endpoint(opts.bind or ("0.0.0.0", 0), name="--bind")
    try:
        ep.set_peer(bench)
    except RTRunError:
        ep.close()
        raise
    meta = dict(meta or {})
    meta.update(
        role="controller",
        rate=rate,
        dt=dt,
        bench=f"udp://{bench[0]}:{bench[1]}",
        mode="self-clocked" if opts.self_clocked else "bench-clocked",
        protocol_version=P.VERSION,
        u_max=opts.u_max,
        du_max=opts.du_max,
        on_fault=opts.on_fault,
        hold_max=opts.hold_max,
        seq_window=opts.seq_window,
        authenticated=bool(opts.key),
    )
    ctrl.reset(0.0, dt)
    names, _ = _columns(ctrl)
    log = ChunkLog(out, names, chunk=opts.chunk, meta=meta, background=True)
    run = _Run(ep, ctrl, dt, n, opts, log)
    old_term = signal.signal(signal.SIGTERM, raise_terminate)
    report = setup.apply(helpers=log.threads)
    run.t0 = time.perf_counter_ns()
    try:
        if run.connect(rate):
            if opts.self_clocked:
                run.self_clocked()
            else:
                run.bench_clocked()
    except (KeyboardInterrupt, Terminate) as exc:
        what = "SIGTERM" if isinstance(exc, Terminate) else "SIGINT (Ctrl-C)"
        run.finish("interrupted", "interrupted", f"{what}: STOP sent, log closed")
    finally:
        setup.restore()
        signal.signal(signal.SIGTERM, old_term)
        if run.fast is not None:
            run.fast.pull()  # the counts of the cycles handled in C
        last = max(run.safety.last_seq, 0)
        stop = run.packer.pack(last, np.zeros(run.m), P.CMD_STOP | P.CMD_ZERO)
        for _ in range(STOP_REPEATS):
            run.tx(stop)
        ep.close()
    status_end = run.end or "ok"
    if status_end not in STATUSES:
        status_end = "fault"
    counts = {**run.safety.counts, **run.counts, "foreign": ep.foreign}
    if run.auth is not None:
        counts["bad_tag"] = run.auth.bad_tag
    link = link_line(run.auth)
    per = timing_report(run.timing, dt, self_clocked=opts.self_clocked)
    log.counters = dict(counts)
    cycle = _cycle_line(run)
    summary = format_summary(per, title="controller timing")
    complete = len(per["missed"]) == log.committed
    res = log.close(
        status_end,
        extra={f"rt.{k}": v for k, v in per.items()} if complete else None,
        meta={
            "counters": counts,
            "setup": report,
            "missed_deadlines": int(np.sum(per["missed"])),
            "timing_summary": summary,
            "cycle": cycle,
        },
    )
    if opts.self_clocked:
        wait = f"wait: sleep, then spin {opts.spin_us:g} us before each deadline"
    elif opts.spin_us:
        wait = (
            f"wait: select until {opts.spin_us:g} us before each expected measurement, then "
            f"poll the socket for up to {2 * opts.spin_us:g} us (--spin-us); {run.polled} of "
            f"{len(res)} measurements arrived while polling"
        )
    else:
        wait = "wait: blocking select only (--spin-us 0)"
    lines = [
        *report,
        wait,
        link,
        f"cycle: {cycle}",
        "counters: " + ", ".join(f"{k} {v}" for k, v in counts.items()),
        f"samples: {len(res)} of {n} planned",
        f"status: {res.status}",
    ]
    lines += [f"event: {e.kind} at t = {e.t:.6g} s: {e.message}" for e in res.events]
    return res, "\n".join(lines) + "\n" + summary
