"""The simulated bench as a UDP server: the digital twin in real time.

:func:`serve` waits for a controller's hello, then runs a
:class:`~servofunnel.sim.simulator.BenchTwin` of the experiment's bench at the experiment's rate:

* **bench-clocked** (default): at every absolute deadline ``T0 + k dt`` (sleep, then spin
  the last ``spin_us``) the bench sends measurement ``k``. A command answering ``k``
  (``seq == k``) that arrives before the next deadline is accepted and applied at once:
  the twin advances over ``[t_k, t_{k+1})`` with it (its own actuator delay line and
  saturation as configured, exactly as in the offline simulation) and prepares ``y_{k+1}``.
* **polled** (``polled=True``, for a self-clocked controller): the bench has no clock of
  its own; a request for sample ``j`` advances the twin to ``t_j`` and is answered with
  measurement ``j``.

**Zero-order hold of commands.** If no valid command for sample ``k`` has arrived when
the twin must leave ``t_k`` (the next deadline, or a request for a later sample), the
bench holds the last accepted command over ``[t_k, t_{k+1})`` (zero before the first one
and after a watchdog trip), logs ``held = 1`` and sets ``MEAS_HELD`` in the next
measurement. A command that arrives later than that (``seq < k``) is dropped and counted
as late: holding, not replaying, keeps the plant's input causal.

**Watchdog.** When no valid command has arrived for ``watchdog`` seconds, the bench
trips: the input is set to zero and stays zero (latched; commands are ignored), the
status bit ``MEAS_WATCHDOG`` is set, an event ``watchdog`` with the cause is logged, and
the run ends ``after_trip`` seconds later (to record the coast-down).

Ground truth (``y_true``, torque, ``q``, ``v``) is logged for every sample with the
command that was applied, in the chunked log of :mod:`servofunnel.rt.log`.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.rt import protocol as P
from servofunnel.rt.log import ChunkLog
from servofunnel.rt.loop import RealtimeSetup, RTRunError, _raise_terminate, _Terminate, wait_until
from servofunnel.rt.timing import format_summary, summarize
from servofunnel.sim.results import Event

__all__ = ["serve"]


def _vec(base: str, k: int) -> list[str]:
    return [base] if k == 1 else [f"{base}[{i}]" for i in range(k)]


class _Bench:
    def __init__(self, twin: Any, log: ChunkLog, cols: dict, m: int):
        self.twin, self.log, self.c, self.m = twin, log, cols, m
        self.u = np.zeros(m)  # last accepted command (held)
        self.u_in = np.zeros(m)
        self.zero = np.zeros(m)
        self.y = np.zeros(m)
        self.k = 0  # twin is at t_k, y_k prepared
        self.sent = -1  # last measurement sent
        self.applied = False  # command for k applied (twin then at k+1)
        self.tripped = False
        self.stop = False
        self.last_valid = 0
        self.last_cmd_seq = -1
        self.held_last = False
        self.trip_t = math.nan
        self._send_ns = math.nan
        self._start_ns = math.nan
        self.counts = {
            "sent": 0,
            "accepted": 0,
            "held": 0,
            "late": 0,
            "duplicate": 0,
            "malformed": 0,
            "future": 0,
            "foreign": 0,
            "hello": 0,
            "requests": 0,
            "refused": 0,
        }
        self.y[:] = twin.measure()

    def advance(self, u: np.ndarray, held: bool, recv_ns: float) -> None:
        """Apply ``u`` over [t_k, t_{k+1}), log sample k, prepare y_{k+1}."""
        tw, c = self.twin, self.c
        tw.apply(u)
        row = self.log.buf[self.log.i]
        row[0] = self.k * tw.dt
        row[c["seq"]] = self.k
        row[c["y"]] = self.y
        tr = tw.truth
        for name in ("y_true", "tau", "q", "v"):
            if name in tr:
                row[c[name]] = tr[name]
        row[c["u"]] = u
        row[c["held"]] = 1.0 if held else 0.0
        row[c["watchdog"]] = 1.0 if self.tripped else 0.0
        row[c["rt.cmd_recv_ns"]] = recv_ns
        row[c["rt.send_ns"]] = self._send_ns
        row[c["rt.start_ns"]] = self._start_ns
        self.log.commit()
        self.held_last = held
        self.k += 1
        self.applied = False
        self.y[:] = tw.measure()

    def hold(self) -> None:
        self.counts["held"] += 1
        self.advance(self.zero if self.tripped else self.u, True, math.nan)

    def command(self, data: bytearray, nb: int, now: int, t0: int) -> None:
        parsed = P.parse_command(data, nb, self.m, self.u_in)
        if parsed is None:
            h = P.parse_header(data, nb)
            if h is not None and h[0] == P.KIND_HELLO:
                self.counts["hello"] += 1
            else:
                self.counts["malformed"] += 1
            return
        seq, flags = parsed
        if seq > self.sent:
            self.counts["future"] += 1
            return
        if flags & P.CMD_STOP:
            self.stop = True
            return
        if self.tripped:
            return
        if seq == self.k and seq == self.sent and not self.applied:
            if not np.all(np.isfinite(self.u_in)):
                self.counts["malformed"] += 1
                return
            self.u[:] = self.u_in
            self.counts["accepted"] += 1
            self.last_valid = now
            self.last_cmd_seq = seq
            self.applied = True
            self.advance(self.u, False, now - t0)
        elif seq <= self.last_cmd_seq:
            self.counts["duplicate"] += 1
        else:
            self.counts["late"] += 1


def serve(
    exp: Any,
    out: str | Path,
    *,
    listen: tuple[str, int] = ("127.0.0.1", 0),
    duration: float | None = None,
    watchdog: float = 0.1,
    after_trip: float = 0.5,
    polled: bool = False,
    spin_us: float = 100.0,
    wait: float = 60.0,
    seed: int | None = None,
    setup: RealtimeSetup | None = None,
    chunk: int = 1000,
    ready=None,
) -> tuple[Any, str]:
    """Serve the experiment's simulated bench over UDP for one run.

    Parameters
    ----------
    exp : Experiment
        From :func:`servofunnel.experiments.build.load_experiment` (bench and rate).
    out : str or os.PathLike
        Run directory for the bench's log (ground truth, applied commands, timing).
    listen : tuple of (str, int)
        Address to bind (port 0: any free port; it is reported through ``ready``).
    duration : float, optional
        Seconds to run (default: the experiment's duration).
    watchdog : float
        Trip after this many seconds without a valid command (> 0).
    after_trip : float
        Seconds recorded after a trip before the run ends (>= 0).
    polled : bool
        Answer requests instead of keeping the clock (for a self-clocked controller).
    spin_us : float
        Busy-wait before each deadline, us (in ``[0, period / 2)``).
    wait : float
        Seconds to wait for the controller's hello (> 0).
    seed : int, optional
        Noise seed (default: the experiment's).
    setup : RealtimeSetup, optional
        Process settings (affinity, SCHED_FIFO, timer slack, gc).
    chunk : int
        Rows per log chunk.
    ready : callable, optional
        Called with the bound ``(host, port)`` once the socket is listening.

    Returns
    -------
    tuple of (Result, str)
        The bench's saved run and a text report.

    Raises
    ------
    RTRunError
        On an invalid option or when no hello arrives within ``wait`` seconds.
    """
    from servofunnel.experiments.build import build_bench
    from servofunnel.sim.simulator import BenchTwin

    cfg = exp.config
    rate = float(cfg["rate"])
    dt = 1.0 / rate
    duration = float(cfg["duration"] if duration is None else duration)
    if not (math.isfinite(duration) and duration > 0):
        raise RTRunError(f"--duration: must be > 0 s, got {duration}")
    if not (math.isfinite(watchdog) and watchdog > 0):
        raise RTRunError(f"--watchdog: must be > 0 s, got {watchdog}")
    if not (math.isfinite(after_trip) and after_trip >= 0):
        raise RTRunError(f"--after-trip: must be >= 0 s, got {after_trip}")
    if not 0 <= spin_us < 0.5e6 * dt:
        raise RTRunError(f"--spin-us: must be in [0, {0.5e6 * dt:g}) us, got {spin_us}")
    if not wait > 0:
        raise RTRunError(f"--wait: must be > 0 s, got {wait}")
    n = round(duration / dt) + 1
    twin = BenchTwin(build_bench(cfg), rate)
    twin.reset(int(cfg["seed"] if seed is None else seed), duration=duration + 1.0 + after_trip)
    model = twin.model
    m, nq = int(model.m), int(model.n)
    names = [
        "t",
        "seq",
        *_vec("y", m),
        *_vec("y_true", m),
        *_vec("tau", m),
        *_vec("q", nq),
        *_vec("v", nq),
        *_vec("u", m),
        "held",
        "watchdog",
        "rt.start_ns",
        "rt.send_ns",
        "rt.cmd_recv_ns",
    ]
    cols: dict[str, Any] = {}
    j = 2
    for base, k in (("y", m), ("y_true", m), ("tau", m), ("q", nq), ("v", nq), ("u", m)):
        cols[base] = slice(j, j + k)
        j += k
    for extra in ("held", "watchdog", "rt.start_ns", "rt.send_ns", "rt.cmd_recv_ns"):
        cols[extra] = names.index(extra)
    cols["seq"] = 1
    meta = {
        "role": "bench",
        "name": exp.name,
        "config": cfg,
        "rate": rate,
        "dt": dt,
        "watchdog": watchdog,
        "mode": "polled" if polled else "bench-clocked",
        "transient": list(cfg["transient"]),
        "stationary": list(cfg["stationary"]),
    }
    log = ChunkLog(out, names, chunk=chunk, meta=meta)
    b = _Bench(twin, log, cols, m)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(listen)
    if ready is not None:
        ready(sock.getsockname())
    rbuf = bytearray(2048)
    packer = P.MeasurementPacker(m)
    setup = setup or RealtimeSetup()
    old_term = signal.signal(signal.SIGTERM, _raise_terminate)
    # wait for the hello
    sock.settimeout(wait)
    t_wait = time.monotonic() + wait
    client = None
    while client is None:
        try:
            nb, addr = sock.recvfrom_into(rbuf)
        except TimeoutError:
            sock.close()
            signal.signal(signal.SIGTERM, old_term)
            raise RTRunError(f"no controller hello within --wait {wait:g} s") from None
        h = P.parse_hello(rbuf, nb)
        if h is not None and h[0] == m and abs(h[1] - rate) <= 1e-9 * rate:
            client = addr
        else:
            b.counts["malformed" if h is None else "hello"] += 1
            sock.settimeout(max(t_wait - time.monotonic(), 1e-3))
    sock.connect(client)
    report = setup.apply()
    dt_ns = round(dt * 1e9)
    spin = int(spin_us * 1e3)
    wd_ns = int(watchdog * 1e9)
    status = "ok"
    t_trip = None
    T0 = time.perf_counter_ns() + 2 * dt_ns
    b.last_valid = T0
    if polled:  # answer the hello with measurement 0 (the controller's sign of life)
        sock.send(packer.pack(0, 0.0, b.y, 0))
        b.sent = 0
    k_end = n
    try:
        if polled:
            k_end = _polled(b, sock, rbuf, packer, n, dt, wd_ns, after_trip, T0)
        else:
            k_end = _clocked(b, sock, rbuf, packer, n, dt_ns, spin, wd_ns, after_trip, T0)
    except (KeyboardInterrupt, _Terminate) as exc:
        what = "SIGTERM" if isinstance(exc, _Terminate) else "SIGINT (Ctrl-C)"
        log.event(
            Event(t=b.k * dt, kind="interrupted", message=f"{what}: bench stopped, input zero")
        )
        status = "interrupted"
    except FloatingPointError as exc:
        log.event(Event(t=b.k * dt, kind="nonfinite", message=str(exc)))
        status = "nonfinite"
    finally:
        setup.restore()
        signal.signal(signal.SIGTERM, old_term)
        try:
            for _ in range(3):
                sock.send(packer.pack(b.k, 0.0, b.y, P.MEAS_END))
        except OSError:
            pass
        sock.close()
    if b.tripped:
        t_trip = b.trip_t
        status = "watchdog" if status == "ok" else status
    elif b.stop and status == "ok":
        log.event(
            Event(
                t=b.k * dt,
                kind="controller_stop",
                message=f"controller sent STOP at sample {b.k}; input zero, run ended",
            )
        )
    log.counters = dict(b.counts)
    res = log.close(
        status,
        meta={
            "counters": dict(b.counts),
            "setup": report,
            "samples_planned": n,
            "samples_done": b.k,
            "k_end": k_end,
        },
    )
    held = res["held"] if len(res) else np.zeros(0)
    rtt = (res["rt.cmd_recv_ns"] - res["rt.send_ns"]) / 1e3 if len(res) else np.zeros(0)
    late = (res["rt.start_ns"] - res["t"] * 1e9) / 1e3 if len(res) and not polled else np.zeros(0)
    summary = format_summary({"round_trip_us": rtt, "lateness_us": late}, title="bench timing")
    s = summarize(rtt)
    lines = [
        *report,
        "counters: " + ", ".join(f"{k} {v}" for k, v in b.counts.items()),
        f"held samples: {int(np.sum(held))} of {len(res)}",
        f"round trip median {s['median']:.1f} us",
        f"status: {res.status}",
    ]
    if t_trip is not None:
        lines.append(f"watchdog tripped at t = {t_trip:.6g} s")
    lines += [f"event: {e.kind} at t = {e.t:.6g} s: {e.message}" for e in res.events]
    return res, "\n".join(lines) + "\n" + summary


def _check_watchdog(b: _Bench, now: int, wd_ns: int, dt: float) -> None:
    if not b.tripped and now - b.last_valid > wd_ns:
        b.tripped = True
        b.trip_t = b.k * dt
        b.u[:] = 0.0
        b.log.event(
            Event(
                t=b.trip_t,
                kind="watchdog",
                message=f"no valid command for {(now - b.last_valid) / 1e9:.6g} s "
                f"(limit {wd_ns / 1e9:g} s; "
                f"last accepted command seq {b.last_cmd_seq}): input set to zero",
                values={"silent_s": (now - b.last_valid) / 1e9, "last_seq": b.last_cmd_seq},
            )
        )


def _clocked(b, sock, rbuf, packer, n, dt_ns, spin, wd_ns, after_trip, T0) -> int:
    dt = dt_ns / 1e9
    k_stop = n
    sock.setblocking(False)
    fds = (sock,)
    for k in range(n + int(after_trip / dt) + 1):
        deadline = T0 + k * dt_ns
        while True:  # receive commands until shortly before the deadline
            rem = deadline - spin - time.perf_counter_ns()
            if rem <= 0:
                break
            # select has microsecond timeouts (a socket timeout rounds up to milliseconds)
            if not select.select(fds, (), (), rem * 1e-9)[0]:
                break
            try:
                nb = sock.recv_into(rbuf)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            b.command(rbuf, nb, time.perf_counter_ns(), T0)
            if b.stop:
                return b.k
        start = wait_until(deadline, spin)
        if k > 0 and not b.applied and b.k == k - 1:
            b.hold()
        _check_watchdog(b, start, wd_ns, dt)
        if b.tripped:
            k_stop = min(k_stop, k + round(after_trip / dt))
        if k >= min(n, k_stop):
            return k
        st = (P.MEAS_WATCHDOG if b.tripped else 0) | (P.MEAS_HELD if k > 0 and b.held_last else 0)
        b._start_ns = start - T0
        packer.pack(k, k * dt, b.y, st)
        b._send_ns = time.perf_counter_ns() - T0  # just before the syscall
        try:
            sock.send(packer.buffer)
        except ConnectionRefusedError:  # the controller's port is closed (it died)
            b.counts["refused"] += 1
        b.sent = k
        b.counts["sent"] += 1
    return b.k


def _polled(b, sock, rbuf, packer, n, dt, wd_ns, after_trip, T0) -> int:
    k_stop = n
    while True:
        sock.settimeout(max(wd_ns * 1e-9 / 4, 1e-3))
        try:
            nb = sock.recv_into(rbuf)
        except TimeoutError:
            nb = 0
        except ConnectionRefusedError:
            continue
        now = time.perf_counter_ns()
        _check_watchdog(b, now, wd_ns, dt)
        if b.tripped:
            if k_stop == n:
                k_stop = b.k
            if (now - b.last_valid) / 1e9 > wd_ns / 1e9 + after_trip:
                return b.k
        if nb == 0:
            continue
        h = P.parse_header(rbuf, nb)
        if h is not None and h[0] == P.KIND_REQUEST and h[1] == b.m:
            b.counts["requests"] += 1
            j = h[2]
            if j < b.k:
                b.counts["duplicate"] += 1
                continue
            while b.k < j:  # advance with the held command over the samples not commanded
                b.hold()
            if j >= n:
                return b.k
            st = P.MEAS_WATCHDOG if b.tripped else 0
            b._start_ns = now - T0
            packer.pack(j, j * dt, b.y, st)
            b._send_ns = time.perf_counter_ns() - T0
            try:
                sock.send(packer.buffer)
            except ConnectionRefusedError:
                b.counts["refused"] += 1
            b.sent = j
            b.counts["sent"] += 1
        else:
            b.command(rbuf, nb, now, T0)
            if b.stop:
                return b.k
