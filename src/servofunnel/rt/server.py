"""The simulated bench as a UDP server: the digital twin in real time.

One job: the bench side of the protocol around the twin (handshake, both clocking modes,
watchdog, status bits, log); transport and protocol are in their own modules.

:func:`serve` implements the *bench* side of ``docs/rt-protocol.md`` around a
:class:`~servofunnel.sim.BenchTwin` of the experiment's bench, at the experiment's rate:

* **handshake:** a hello is answered with a welcome (version negotiated) or an error
  (version, ``m`` or rate mismatch); the run starts at the first accepted hello. During
  the run a repeated hello from the controller is answered with the welcome again; a hello
  from any other address gets the error ``busy`` and never changes who drives the bench;
* **bench-clocked** (default): at every absolute deadline ``T0 + k dt`` the bench sends
  measurement ``k``. Until then it receives commands, also while it spins before the
  deadline (it is never deaf), and it drains its socket before it judges the watchdog.
  A command answering ``k`` that arrives before the next deadline is applied at once: the
  twin advances over ``[t_k, t_{k+1})`` with it (the twin waits for the command, so it
  realises exactly the timing the controller assumes);
* **polled** (``polled=True``): no clock; a request for sample ``j`` advances the twin
  to ``t_j`` (holding over samples without a command) and is answered with measurement
  ``j``.

**Zero-order hold.** If no valid command for sample ``k`` has arrived when the twin must
leave ``t_k``, the last accepted command is held (zero before the first and after a
watchdog trip), ``held = 1`` is logged and ``MEAS_HELD`` set in the next measurement. Late
commands are dropped and counted, never replayed; every measurement echoes the input
that was applied (``u_applied``).

**Watchdog.** No valid command for ``watchdog`` seconds after a measurement was sent
(bench-clocked: counted from the first measurement after the last applied command, so the
bench's own lateness is not held against the controller): input zero (latched),
``MEAS_WATCHDOG`` in every later measurement, an event, and the run ends ``after_trip``
seconds later with status ``watchdog``.

**End.** The run ends after its samples, on a STOP from the controller (status
``controller_stop``), on a trip, or on SIGINT/SIGTERM (``interrupted``); the bench then
sends END three times. The port is bound before the run directory is created, so a
port in use is one error line and leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.core.protocols import expand_names
from servofunnel.rt import protocol as P
from servofunnel.rt.auth import Auth, link_line
from servofunnel.rt.log import ChunkLog
from servofunnel.rt.loop import Terminate, raise_terminate
from servofunnel.rt.setup import RealtimeSetup
from servofunnel.rt.timing import format_summary, summarize
from servofunnel.rt.transport import Endpoint, RTRunError, wait_until
from servofunnel.sim.results import Event

__all__ = ["END_REPEATS", "serve"]

END_REPEATS = 3
"""END is sent this many times."""


class _Bench:
    """The bench's state: the twin, the held command, the watchdog, the counters."""

    def __init__(
        self,
        twin: Any,
        log: ChunkLog,
        cols: dict,
        ep: Endpoint,
        rate: float,
        auth: Auth | None = None,
        allow: tuple = (),
    ):
        m = int(twin.model.m)
        self.twin, self.log, self.c, self.ep, self.m, self.rate = twin, log, cols, ep, m, rate
        self.dt = 1.0 / rate
        self.u = np.zeros(m)  # last accepted command (held)
        self.u_in = np.zeros(m)
        self.u_applied = np.zeros(m)  # input over the last interval (echoed)
        self.zero = np.zeros(m)
        self.y = np.zeros(m)
        self.k = 0  # twin is at t_k, y_k prepared
        self.sent = -1  # last measurement sent
        self.applied = False  # command for k applied (twin then at k+1)
        self.tripped = False
        self.stop = False
        self.client: tuple | None = None
        self.version = P.VERSION
        self.last_valid = 0
        self.unanswered = -1  # when the first measurement after the last command was sent
        self.last_cmd_seq = -1
        self.held_last = False
        self.trip_t = math.nan
        self.t0 = 0
        self._send_ns = math.nan
        self._start_ns = math.nan
        self.counts = dict.fromkeys(
            (
                "sent",
                "accepted",
                "held",
                "late",
                "duplicate",
                "malformed",
                "future",
                "hello",
                "refused_hello",
                "requests",
                "stop",
                "unreachable",
            ),
            0,
        )
        self.packer = P.MeasurementPacker(m)
        self.y[:] = twin.measure()
        self.auth, self.allow = auth, tuple(allow)
        self.counts["denied"] = 0
        if auth is not None:
            self.counts["bad_tag"] = 0
        self.early_events: list[Event] = []  # before the log exists

    def note(self, ev: Event) -> None:
        """Log an event (kept until the log exists)."""
        if self.log is None:
            self.early_events.append(ev)
        else:
            self.log.event(ev)

    def tx(self, data) -> bool:
        """Send a message of the run to the controller (sealed when authenticated)."""
        return self.ep.send(self.auth.seal(data) if self.auth is not None else data)

    def foreign_datagram(self, nb: int, addr: tuple) -> None:
        """A datagram from another address than the controller's: a hello is answered (or
        denied and logged) as any hello during a run; anything else is only counted."""
        buf = self.ep.buf
        if nb >= 24 and buf[:4] == P.MAGIC and buf[5] == P.KIND_HELLO:
            self.hello(nb, addr)

    def allowed(self, addr: tuple) -> bool:
        """Whether ``addr`` is on the allow-list (every address if there is none)."""
        return not self.allow or any(
            addr[0] == ip and (port is None or addr[1] == port) for ip, port in self.allow
        )

    # -- handshake ----------------------------------------------------------------
    def hello(self, nb: int, addr: tuple) -> bool:
        """Answer a hello from ``addr``; True if it starts (or continues) the run."""
        if not self.allowed(addr):
            self.counts["denied"] += 1
            if self.counts["denied"] <= 10:  # counted always, logged ten times at most
                self.note(
                    Event(
                        t=max(self.k, 0) * self.dt,
                        kind="denied",
                        message=f"hello from udp://{addr[0]}:{addr[1]}, not on the --allow "
                        "list: dropped, no reply",
                        values={"host": addr[0], "port": addr[1]},
                    )
                )
            return False
        untagged = nb == P.hello_size() and P.parse_hello(self.ep.buf, nb) is not None
        if self.auth is not None and untagged:  # an unauthenticated controller: say why
            self.counts["refused_hello"] += 1
            self.ep.sock.sendto(P.pack_error(P.ERR_AUTH, self.m, self.rate), addr)
            return False
        if self.auth is not None:
            nb = self.auth.open_hello(self.ep.buf, nb)
            if nb < 0:
                self.counts["bad_tag"] = self.auth.bad_tag
                return False
        h = P.parse_hello(self.ep.buf, nb)
        if h is None:
            self.counts["malformed"] += 1
            return False
        m, rate, vmin, vmax = h
        self.counts["hello"] += 1
        same_run = self.auth is None or self.auth.same_run()
        if self.client is not None and (addr != self.client or not same_run):
            code = P.ERR_BUSY
        elif (version := P.negotiate(vmin, vmax)) is None:
            code = P.ERR_VERSION
        elif m != self.m:
            code = P.ERR_M
        elif not (math.isfinite(rate) and abs(rate - self.rate) <= 1e-9 * self.rate):
            code = P.ERR_RATE
        else:
            self.version = version
            w = P.pack_welcome(self.m, self.rate, version)
            self.ep.sock.sendto(self.auth.seal_welcome(w) if self.auth else w, addr)
            self.client = addr
            return True
        self.counts["refused_hello"] += 1
        err = P.pack_error(code, self.m, self.rate)
        self.ep.sock.sendto(self.auth.seal_error(err) if self.auth else err, addr)
        return False

    # -- the twin -----------------------------------------------------------------
    def advance(self, u: np.ndarray, held: bool, recv_ns: float) -> None:
        """Apply ``u`` over [t_k, t_{k+1}), log sample k, prepare y_{k+1}."""
        tw, c = self.twin, self.c
        tw.apply(u)
        row = self.log.buf[self.log.i]
        row[0] = self.k * self.dt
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
        self.u_applied[:] = u
        self.held_last = held
        self.k += 1
        self.applied = False
        self.y[:] = tw.measure()

    def hold(self) -> None:
        self.counts["held"] += 1
        self.advance(self.zero if self.tripped else self.u, True, math.nan)

    # -- datagrams during the run ---------------------------------------------------
    def on_datagram(self, nb: int, now: int) -> bool:
        """Handle a datagram from the controller's host; True if the run must end."""
        buf, addr = self.ep.buf, self.ep.last_addr
        if self.auth is not None and not (nb >= 24 and buf[5] == P.KIND_HELLO):
            nb = self.auth.open(buf, nb)
            if nb < 0:
                self.counts["bad_tag"] = self.auth.bad_tag
                return False
        parsed = P.parse_command(buf, nb, self.m, self.u_in)
        if parsed is None:
            h = P.parse_header(buf, nb, any_version=True)
            if h is not None and h[0] == P.KIND_HELLO:
                self.hello(nb, addr)
            elif h is not None and h[0] == P.KIND_REQUEST and h[1] == self.m:
                return self.request(h[2], now)
            else:
                self.counts["malformed"] += 1
            return False
        seq, flags = parsed
        if seq > self.sent:
            self.counts["future"] += 1
            return False
        if flags & P.CMD_STOP:  # accepted for any seq <= the last measurement sent
            self.counts["stop"] += 1
            self.stop = True
            return True
        if self.tripped:
            return False
        if seq == self.k and seq == self.sent and not self.applied:
            if not np.all(np.isfinite(self.u_in)):
                self.counts["malformed"] += 1
                return False
            self.u[:] = self.u_in
            self.counts["accepted"] += 1
            self.last_valid = now
            self.unanswered = -1
            self.last_cmd_seq = seq
            self.applied = True
            self.advance(self.u, False, now - self.t0)
        elif seq <= self.last_cmd_seq:
            self.counts["duplicate"] += 1
        else:
            self.counts["late"] += 1
        return False

    polled = False
    n = 0
    wd_ns = 0
    wait_ns = 0

    def request(self, j: int, now: int) -> bool:
        if not self.polled:
            self.counts["malformed"] += 1
            return False
        self.counts["requests"] += 1
        if j < self.k or (j == self.sent and j == self.k):
            self.counts["duplicate"] += 1
            if j == self.sent and j == self.k:  # answered again: same measurement
                self.tx(self.packer.buffer)
            return False
        self.check_watchdog(now, self.wd_ns)
        while self.k < j:  # advance with the held command over samples not commanded
            self.hold()
        if j >= self.n:
            return True
        self.measure(j, now)
        return False

    def measure(self, k: int, start: int) -> None:
        if self.sent < 0:  # the watchdog runs from the first measurement
            self.last_valid = start
        st = (P.MEAS_WATCHDOG if self.tripped else 0) | (
            P.MEAS_HELD if k > 0 and self.held_last else 0
        )
        self._start_ns = start - self.t0
        self.packer.pack(k, k * self.dt, self.y, self.u_applied, st)
        send = time.perf_counter_ns()  # just before the syscall
        self._send_ns = send - self.t0
        if self.unanswered < 0:  # the time it left, which can be long after ``start``
            self.unanswered = send
        if not self.tx(self.packer.buffer):
            self.counts["unreachable"] += 1  # the controller's port is closed (it died)
        self.sent = k
        self.counts["sent"] += 1

    def check_watchdog(self, now: int, wd_ns: int) -> None:
        """Trip if the controller has been silent for more than ``wd_ns``.

        Bench-clocked, the silence runs from the first measurement sent after the last
        applied command, so a bench that was itself late (descheduled between deadlines)
        does not count its own delay against the controller; polled (the controller sets
        the pace), from the last applied command."""
        if self.tripped:
            return
        if self.sent < 0:  # before the first measurement: wait as long as for the hello
            wd_ns = max(wd_ns, self.wait_ns)
            since = self.last_valid
        elif self.polled:
            since = self.last_valid
        elif self.unanswered < 0:  # every measurement sent has been answered
            return
        else:
            since = self.unanswered  # never before the last applied command
        if now - since > wd_ns:
            self.tripped = True
            self.trip_t = self.k * self.dt
            self.u[:] = 0.0
            silent = (now - since) / 1e9
            self.log.event(
                Event(
                    t=self.trip_t,
                    kind="watchdog",
                    message=f"no valid command for {silent:.6g} s (limit {wd_ns / 1e9:g} s; "
                    f"last accepted command seq {self.last_cmd_seq}): input set to zero",
                    values={"silent_s": silent, "last_seq": self.last_cmd_seq},
                )
            )

    ended = False

    def at_deadline(self, k: int, start: int, wd_ns: int) -> bool:
        """Sample instant ``k``: drain the socket first (commands that arrived while the
        bench was busy count), then hold if command ``k-1`` is missing, then judge the
        watchdog. True if the run must end (a STOP was among the datagrams)."""
        if self.ended or self.ep.drain(self.on_datagram):
            return True
        if k > 0 and not self.applied and self.k == k - 1:
            self.hold()
        self.check_watchdog(start, wd_ns)
        return False

    def poll(self) -> None:
        """Handle pending datagrams (called while spinning); sets :attr:`ended`."""
        if not self.ended and self.ep.drain(self.on_datagram):
            self.ended = True

    def end_bits(self) -> int:
        return P.MEAS_END | (P.MEAS_WATCHDOG if self.tripped else 0)


def _clocked(b: _Bench, n: int, dt_ns: int, spin: int, wd_ns: int, after_trip: float) -> int:
    k_stop = n
    ep = b.ep
    for k in range(n + int(after_trip * 1e9 / dt_ns) + 1):
        deadline = b.t0 + k * dt_ns
        if ep.receive_until(deadline - spin, b.on_datagram):
            return b.k
        start = wait_until(deadline, spin, b.poll)
        if b.at_deadline(k, start, wd_ns):
            return b.k
        if b.tripped:
            k_stop = min(k_stop, k + round(after_trip * 1e9 / dt_ns))
        if k >= min(n, k_stop):
            return k
        b.measure(k, start)
    return b.k


def _polled(b: _Bench, n: int, wd_ns: int, after_trip: float) -> int:
    b.polled, b.n, b.wd_ns = True, n, wd_ns
    ep = b.ep
    while True:
        now = time.perf_counter_ns()
        if ep.receive_until(now + max(wd_ns // 4, 1_000_000), b.on_datagram):
            return b.k
        now = time.perf_counter_ns()
        b.check_watchdog(now, wd_ns)
        if b.tripped and (now - b.last_valid) > wd_ns + after_trip * 1e9:
            return b.k


@contextlib.contextmanager
def _bound(listen: tuple[str, int]) -> Iterator[Endpoint]:
    """The bench's endpoint, with SIGTERM raising :class:`Terminate` while it is open."""
    ep = Endpoint(listen, name="--listen")
    old_term = signal.signal(signal.SIGTERM, raise_terminate)
    try:
        yield ep
    finally:
        signal.signal(signal.SIGTERM, old_term)
        ep.close()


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
    allow: tuple = (),
    key: bytes | None = None,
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
        Busy-wait before each deadline, us (in ``[0, period / 2)``); commands are
        received during the spin.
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
    allow : sequence of (str, int or None)
        Controller addresses (IPv4, port or ``None`` for any) whose hello is accepted;
        required when ``listen`` is not a loopback address. A hello from anyone else is
        dropped, counted (``denied``) and logged, and never changes who drives the bench.
    key : bytes, optional
        Pre-shared key: authenticate every datagram (HMAC-SHA256; never logged).

    Returns
    -------
    tuple of (Result, str)
        The bench's saved run and a text report.

    Raises
    ------
    RTRunError
        On an invalid option, a port that cannot be bound, or when no hello arrives
        within ``wait`` seconds (nothing is left behind in either case).
    """
    cfg = exp.config
    rate = float(cfg["rate"])
    dt = 1.0 / rate
    duration = float(cfg["duration"] if duration is None else duration)
    for name, v, lo in (("--duration", duration, 0), ("--watchdog", watchdog, 0)):
        if not (math.isfinite(v) and v > lo):
            raise RTRunError(f"{name}: must be a finite number > {lo} s, got {v}")
    if not (math.isfinite(after_trip) and after_trip >= 0):
        raise RTRunError(f"--after-trip: must be >= 0 s, got {after_trip}")
    if not 0 <= spin_us < 0.5e6 * dt:
        raise RTRunError(f"--spin-us: must be in [0, {0.5e6 * dt:g}) us, got {spin_us}")
    if not (math.isfinite(wait) and wait > 0):
        raise RTRunError(f"--wait: must be > 0 s, got {wait}")
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise RTRunError(f"--chunk: must be an integer >= 1 rows, got {chunk}")
    if not allow and not listen[0].startswith("127.") and listen[0] != "localhost":
        raise RTRunError(
            f"--allow: required when listening on a non-loopback address ({listen[0]}): "
            "name the controller, e.g. --allow 192.168.1.20"
        )
    n = round(duration / dt) + 1
    from servofunnel.experiments.build import build_bench
    from servofunnel.sim import BenchTwin

    with _bound(listen) as ep:  # bound before anything is written
        twin = BenchTwin(build_bench(cfg), rate)
        twin.reset(int(cfg["seed"] if seed is None else seed), duration=duration + 1.0 + after_trip)
        m, nq = int(twin.model.m), int(twin.model.n)
        groups = (("y", m), ("y_true", m), ("tau", m), ("q", nq), ("v", nq), ("u", m))
        names = ["t", "seq"] + [c for base, k in groups for c in expand_names(base, k)]
        extras = ("held", "watchdog", "rt.start_ns", "rt.send_ns", "rt.cmd_recv_ns")
        cols: dict[str, Any] = {"seq": 1}
        j = 2
        for base, k in groups:
            cols[base] = slice(j, j + k)
            j += k
        for extra in extras:
            cols[extra] = len(names)
            names.append(extra)
        if ready is not None:
            ready(ep.address)
        # wait for an acceptable hello (nothing is written before it)
        auth = Auth(key) if key else None
        b = _Bench(twin, None, cols, ep, rate, auth, allow)  # type: ignore[arg-type]
        t_wait = time.perf_counter_ns() + int(wait * 1e9)
        got = ep.receive_until(t_wait, lambda nb, now: b.hello(nb, ep.last_addr))
        if not got:
            raise RTRunError(f"no acceptable controller hello within --wait {wait:g} s")
        ep.set_peer(b.client, name="hello")
        ep.on_foreign = b.foreign_datagram
        if any(port is not None for _, port in allow):
            ep.exact_port = True  # the allow-list names the port: only that port is heard
        meta = {
            "role": "bench",
            "name": exp.name,
            "config": cfg,
            "rate": rate,
            "dt": dt,
            "watchdog": watchdog,
            "mode": "polled" if polled else "bench-clocked",
            "protocol_version": b.version,
            "controller": f"udp://{b.client[0]}:{b.client[1]}",
            "authenticated": auth is not None,
            "transient": list(cfg["transient"]),
            "stationary": list(cfg["stationary"]),
        }
        b.log = log = ChunkLog(out, names, chunk=chunk, meta=meta, background=True)
        for ev in b.early_events:
            log.event(ev)
        setup = setup or RealtimeSetup()
        report = setup.apply(helpers=log.threads)
        dt_ns = round(dt * 1e9)
        wd_ns = int(watchdog * 1e9)
        status = "ok"
        b.t0 = time.perf_counter_ns() + 2 * dt_ns
        b.last_valid = b.t0
        b.wait_ns = int(wait * 1e9)
        try:
            if polled:
                _polled(b, n, wd_ns, after_trip)
            else:
                _clocked(b, n, dt_ns, int(spin_us * 1e3), wd_ns, after_trip)
        except (KeyboardInterrupt, Terminate) as exc:
            what = "SIGTERM" if isinstance(exc, Terminate) else "SIGINT (Ctrl-C)"
            msg = f"{what}: bench stopped, input zero"
            log.event(Event(t=b.k * dt, kind="interrupted", message=msg))
            status = "interrupted"
        except FloatingPointError as exc:
            log.event(Event(t=b.k * dt, kind="nonfinite", message=f"bench state: {exc}"))
            status = "nonfinite"
        finally:
            setup.restore()
            bits = b.end_bits() | (P.MEAS_FAULT if status == "nonfinite" else 0)
            b.packer.pack(b.k, b.k * dt, b.y, b.u_applied, bits)
            for _ in range(END_REPEATS):
                b.tx(b.packer.buffer)
        if b.tripped and status == "ok":
            status = "watchdog"
        elif b.stop and status == "ok" and b.k < n:  # a STOP after the last sample: ok
            status = "controller_stop"
            log.event(
                Event(
                    t=b.k * dt,
                    kind="controller_stop",
                    message=f"controller sent STOP at sample {b.k} of {n}; input zero, run ended",
                )
            )
        counts = {**b.counts, "foreign": ep.foreign}
        if auth is not None:
            counts["bad_tag"] = auth.bad_tag
        log.counters = dict(counts)
        res = log.close(
            status,
            meta={
                "counters": counts,
                "setup": report,
                "samples_planned": n,
                "samples_done": b.k,
            },
        )
        held = res["held"] if len(res) else np.zeros(0)
        rtt = (res["rt.cmd_recv_ns"] - res["rt.send_ns"]) / 1e3 if len(res) else np.zeros(0)
        late = (
            (res["rt.start_ns"] - res["t"] * 1e9) / 1e3 if len(res) and not polled else np.zeros(0)
        )
        summary = format_summary({"round_trip_us": rtt, "lateness_us": late}, title="bench timing")
        s = summarize(rtt)
        lines = [
            *report,
            f"protocol version {b.version}, controller udp://{b.client[0]}:{b.client[1]}",
            link_line(auth),
            "counters: " + ", ".join(f"{k} {v}" for k, v in counts.items()),
            f"samples: {b.k} of {n} planned; held {int(np.sum(held))}",
            f"round trip median {s['median']:.1f} us",
            f"status: {res.status}",
        ]
        if b.tripped:
            lines.append(f"watchdog tripped at t = {b.trip_t:.6g} s")
        lines += [f"event: {e.kind} at t = {e.t:.6g} s: {e.message}" for e in res.events]
        return res, "\n".join(lines) + "\n" + summary
