"""The conformance kit: drive a bench through the rules of ``docs/rt-protocol.md``.

:func:`run_check` plays a controller against the bench at an address and returns one
:class:`RuleResult` per rule (``PASS``, ``FAIL`` or ``SKIP`` with the reason); the command
``servofunnel bench check udp://HOST:PORT`` prints them. The rule names are the ones in
the specification's rule index (``docs/rt-protocol.md``, "Conformance"). One session:

1. before the run: malformed datagrams (no reply), hellos with a wrong rate, ``m`` and
   version (an error each, which also tells the kit the bench's ``m`` and rate), then the
   right hello (a welcome);
2. the clocking mode is detected: a bench-clocked bench sends measurement 0 unasked, a
   polled one must not (it answers requests);
3. ``samples`` samples are driven; every measurement's echoed input (``u_applied``) and
   ``HELD`` bit are checked against what the kit sent, so that a bench that applied a
   duplicate, late, future, non-finite or malformed command is caught; a second
   controller's hello during the run must get ``busy``;
4. the session ends with a STOP for a sample that already had its command (``end="stop"``)
   or by going silent (``end="watchdog"``: the watchdog must trip, zero the input, latch,
   and END must follow). A bench serves one run, so the two endings need two sessions.

The timing rules are tolerant by design: a command the bench received late may be held
(``HELD``), which is never a failure; only an input the kit did not send for that sample,
a missing error or a missing END is.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from servofunnel.rt import protocol as P
from servofunnel.rt.transport import resolve_ipv4

__all__ = ["RULES", "RuleResult", "run_check"]

RULES: dict[str, str] = {
    "malformed-ignored": "malformed datagrams before a run get no reply and start nothing",
    "hello-rate": "a hello with another rate is refused with error 'rate'",
    "hello-m": "a hello with another m is refused with error 'm'",
    "hello-version": "a hello without a common version is refused with error 'version'",
    "welcome": "the right hello is answered by a welcome (version, m, rate)",
    "start": "bench-clocked: measurement 0 comes unasked; polled: only after request 0",
    "measurement-seq": "measurement seq rises strictly (polled: equals the request)",
    "zoh-echo": "each measurement echoes the command applied, or HELD and the held input",
    "duplicate-dropped": "a second command for the same sample is not applied",
    "late-dropped": "a command arriving after its sample is over is not applied",
    "future-dropped": "a command for a sample not yet measured is not applied",
    "nonfinite-dropped": "a command with a non-finite input is not applied",
    "malformed-dropped": "a truncated command, or one with another m, is not applied",
    "busy": "a hello from another address during the run gets error 'busy'",
    "hello-repeat": "a repeated hello from the controller is answered with the welcome",
    "stop-accepted": "STOP for a sample that already had its command ends the run (END)",
    "end-final": "END has the END bit, seq = samples run, and nothing follows it",
    "watchdog-trips": "silence longer than the watchdog sets WATCHDOG",
    "watchdog-zero": "after a trip the input is zero",
    "watchdog-latched": "commands after a trip are not applied",
    "watchdog-end": "after a trip the run ends with END (WATCHDOG set)",
}
"""Rule name -> what it checks (the specification's conformance index)."""

_HDR = struct.Struct("<4sBBHQII")
START_WAIT = 1.0
"""Seconds the kit waits after the welcome for an unasked measurement 0 (bench-clocked)."""


@dataclass
class RuleResult:
    """The outcome of one rule.

    Parameters
    ----------
    rule : str
        Rule name (a key of :data:`RULES`).
    outcome : {"PASS", "FAIL", "SKIP"}
        The verdict.
    detail : str
        What was seen.
    """

    rule: str
    outcome: str
    detail: str = ""

    def line(self) -> str:
        """One line: ``PASS rule: what it checks (detail)``.

        Returns
        -------
        str
        """
        tail = f" ({self.detail})" if self.detail else ""
        return f"{self.outcome} {self.rule}: {RULES[self.rule]}{tail}"


class _Kit:
    def __init__(self, addr: tuple[str, int], timeout: float):
        self.ip = resolve_ipv4(addr[0], name="address")
        self.addr = (self.ip, addr[1])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0", 0))
        self.timeout = timeout
        self.res: dict[str, RuleResult] = {}
        self.m = 1
        self.rate = 0.0
        self.buf = bytearray(4096)

    def verdict(self, rule: str, ok: bool, detail: str = "") -> bool:
        old = self.res.get(rule)
        if old is None or (old.outcome == "PASS" and not ok):
            self.res[rule] = RuleResult(rule, "PASS" if ok else "FAIL", detail)
        return ok

    def send(self, data, sock: socket.socket | None = None) -> None:
        (sock or self.sock).sendto(bytes(data), self.addr)

    def recv(self, timeout: float, sock: socket.socket | None = None) -> bytes | None:
        s = sock or self.sock
        end = time.monotonic() + timeout
        while True:
            rem = end - time.monotonic()
            if rem <= 0:
                return None
            s.settimeout(rem)
            try:
                nb, addr = s.recvfrom_into(self.buf)
            except (TimeoutError, ConnectionRefusedError):
                continue
            if addr[0] == self.ip:  # replies from any port of the bench's host
                return bytes(self.buf[:nb])

    def hello(self, m: int, rate: float, vmin=P.VERSION_MIN, vmax=P.VERSION_MAX) -> bytes:
        return P.pack_hello(m, rate, vmin, vmax)

    def command(self, seq: int, u, flags: int = 0, m: int | None = None) -> bytes:
        m = self.m if m is None else m
        u = list(u) if np.ndim(u) else [float(u)] * m
        return _HDR.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, m, seq, flags, 0) + struct.pack(
            f"<{m}d", *u
        )

    def measurement(self, data: bytes):
        y, ua = np.zeros(self.m), np.zeros(self.m)
        r = P.parse_measurement(data, len(data), self.m, y, ua)
        return None if r is None else (r[0], r[1], r[2], y, ua)


def _refusal(kit: _Kit, data: bytes, rule: str, code: int) -> bool:
    kit.send(data)
    r = kit.recv(kit.timeout)
    e = P.parse_error(r, len(r)) if r is not None else None
    if e is None:
        return kit.verdict(rule, False, "no error reply" if r is None else "reply is not an error")
    return kit.verdict(rule, e[0] == code, f"error code {e[0]}, expected {code}")


def _handshake(kit: _Kit) -> bool:
    for junk in (b"hello?", b"XFRT" + bytes(20), kit.hello(1, 1000.0)[:30]):
        kit.send(junk)
    r = kit.recv(0.3)
    kit.verdict("malformed-ignored", r is None, "" if r is None else f"{len(r)}-byte reply")
    kit.send(kit.hello(1, 1e-3))
    r = kit.recv(kit.timeout)
    e = P.parse_error(r, len(r)) if r is not None else None
    if e is None:
        kit.verdict("hello-rate", False, "no error reply to a hello at 0.001 Hz")
        return False
    kit.m, kit.rate = e[1], e[2]
    if not (1 <= kit.m <= 256 and math.isfinite(kit.rate) and kit.rate > 0):
        kit.verdict("hello-rate", False, f"the error names m = {kit.m}, rate {kit.rate}")
        return False
    if e[0] == P.ERR_M:  # the kit guessed m = 1 wrongly; now ask with the bench's m
        _refusal(kit, kit.hello(kit.m, 1e-3), "hello-rate", P.ERR_RATE)
    else:
        kit.verdict("hello-rate", e[0] == P.ERR_RATE, f"error code {e[0]}")
    if kit.m < 256:
        _refusal(kit, kit.hello(kit.m + 1, kit.rate), "hello-m", P.ERR_M)
    _refusal(kit, kit.hello(kit.m, kit.rate, 200, 250), "hello-version", P.ERR_VERSION)
    kit.send(kit.hello(kit.m, kit.rate))
    r = kit.recv(kit.timeout)
    w = P.parse_welcome(r, len(r)) if r is not None else None
    ok = w is not None and w[0] == kit.m and w[1] == kit.rate and w[2] == P.VERSION
    return kit.verdict("welcome", ok, "no welcome" if w is None else f"welcome {w}")


class _Drive:
    """Drive samples; model what the bench may apply and check every echo."""

    def __init__(self, kit: _Kit, polled: bool):
        self.kit, self.polled = kit, polled
        self.dt = 1.0 / kit.rate
        self.last = -1
        self.accepted = np.zeros(kit.m)  # the input the bench holds (per the echoes)
        self.pending: dict[int, np.ndarray] = {}  # seq -> the one command it may apply
        self.forbidden: dict[int, tuple[str, np.ndarray]] = {}  # seq+1 -> rule, bad input
        self.tripped = False

    def next(self, k: int):
        """Measurement ``k`` (polled: requested); None if it did not come."""
        kit = self.kit
        if self.polled:
            kit.send(_HDR.pack(P.MAGIC, P.VERSION, P.KIND_REQUEST, kit.m, k, 0, 0))
        end = time.monotonic() + kit.timeout
        while time.monotonic() < end:
            r = kit.recv(end - time.monotonic())
            if r is None:
                return None
            meas = kit.measurement(r)
            if meas is None:
                if P.parse_welcome(r, len(r)) is not None:
                    kit.verdict("hello-repeat", True, "welcome again")
                continue
            seq, status = meas[0], meas[2]
            if status & P.MEAS_END:
                return meas
            ok = seq > self.last and (not self.polled or seq == k)
            kit.verdict("measurement-seq", ok, f"seq {seq} after {self.last}")
            if not ok:
                continue
            self.check(meas)
            self.last = seq
            return meas
        return None

    def check(self, meas) -> None:
        seq, _, status, _, ua = meas
        kit = self.kit
        held = bool(status & P.MEAS_HELD)
        if status & P.MEAS_WATCHDOG:
            self.tripped = True
        bad = self.forbidden.pop(seq, None)
        if bad is not None:
            applied = np.array_equal(ua, bad[1], equal_nan=True)
            kit.verdict(bad[0], not applied, f"echo {ua.tolist()} at {seq}")
        cmd = self.pending.pop(seq - 1, None)
        if self.tripped:
            return
        if seq == 0:  # nothing was applied before the first sample: zero
            kit.verdict("zoh-echo", not np.any(ua), f"at 0: echo {ua.tolist()}")
        elif held:
            ok = np.array_equal(ua, self.accepted)
            kit.verdict(
                "zoh-echo",
                ok,
                f"HELD at {seq}: echo {ua.tolist()}, held input {self.accepted.tolist()}",
            )
        else:
            ok = cmd is not None and np.array_equal(ua, cmd)
            kit.verdict(
                "zoh-echo",
                ok,
                f"at {seq}: echo {ua.tolist()}, sent {None if cmd is None else cmd.tolist()}",
            )
            if ok:
                self.accepted = cmd

    def answer(self, k: int, u: np.ndarray) -> None:
        self.kit.send(self.kit.command(k, u))
        self.pending[k] = np.array(u, dtype=float)

    def forbid(self, seq_measured: int, rule: str, u) -> None:
        self.forbidden[seq_measured] = (rule, np.array(u, dtype=float) * np.ones(self.kit.m))


def _value(k: int, m: int) -> np.ndarray:
    return np.full(m, 1e-3 * ((k % 5) + 1))


def _drive(kit: _Kit, polled: bool, samples: int, end: str) -> None:
    d = _Drive(kit, polled)
    m = kit.m
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("0.0.0.0", 0))
    k = 0
    meas = d.next(0)
    if meas is None or meas[0] != 0:
        kit.verdict("start", False, "no measurement 0" if meas is None else f"seq {meas[0]}")
        return
    kit.verdict("start", True, "polled" if polled else "bench-clocked")
    late_k = None
    while k < samples:
        u = _value(k, m)
        if k % 100 == 20:  # duplicate: the second must not be applied
            d.answer(k, u)
            kit.send(kit.command(k, u * 7))
            d.forbid(k + 1, "duplicate-dropped", u * 7)
        elif k % 100 == 40:  # late: answered after the next sample began
            late_k = k
        elif k % 100 == 60:  # a command for a future sample first (far ahead: a kit that
            kit.send(kit.command(k + 10**6, u * 11))  # lags never reaches it)
            d.forbid(k + 1, "future-dropped", u * 11)
            d.answer(k, u)
        elif k % 100 == 70:
            kit.send(kit.command(k, [math.nan] * m))
            d.forbid(k + 1, "nonfinite-dropped", [math.nan] * m)
        elif k % 100 == 80:
            kit.send(kit.command(k, u * 13)[:-3])
            d.forbid(k + 1, "malformed-dropped", u * 13)
        elif k % 100 == 85 and m < 256:
            kit.send(kit.command(k, [0.5] * (m + 1), m=m + 1))
            d.forbid(k + 1, "malformed-dropped", [0.5] * m)
        elif k % 100 == 90:
            kit.send(kit.hello(m, kit.rate), busy)
            r = kit.recv(kit.timeout, busy)
            e = P.parse_error(r, len(r)) if r is not None else None
            kit.verdict("busy", e is not None and e[0] == P.ERR_BUSY, f"reply {e}")
            d.answer(k, u)
        elif k == 30:
            kit.send(kit.hello(m, kit.rate))
            d.answer(k, u)
        else:
            d.answer(k, u)
        meas = d.next(k + 1)
        if late_k == k:
            kit.send(kit.command(k, u * 17))
            d.forbid(k + 2, "late-dropped", u * 17)
            late_k = None
        if meas is None:
            kit.verdict("measurement-seq", False, f"no measurement {k + 1}")
            return
        if meas[2] & P.MEAS_END:
            kit.verdict("end-final", False, f"END after {meas[0]} of {samples} samples")
            return
        k = meas[0]
    _hello_repeat(kit, busy, k)
    if end == "stop":
        _stop(kit, d, k)
    else:
        _watchdog(kit, d, k)


def _hello_repeat(kit: _Kit, busy: socket.socket, k: int) -> None:
    busy.close()
    if "hello-repeat" not in kit.res and k > 30:
        kit.verdict("hello-repeat", False, "no welcome after the repeated hello at sample 30")


def _stop(kit: _Kit, d: _Drive, k: int) -> None:
    # STOP for a sample whose command the bench has applied (seen: the next measurement is
    # not HELD), the case a literal reading of the version-1 acceptance rule dropped
    for _ in range(50):
        d.answer(k, _value(k, kit.m))
        meas = d.next(k + 1)
        if meas is None or meas[2] & P.MEAS_END:
            kit.verdict("stop-accepted", False, "the run ended before the STOP could be sent")
            return
        if not meas[2] & P.MEAS_HELD:
            break
        k = meas[0]
    kit.send(kit.command(k, np.zeros(kit.m), P.CMD_STOP | P.CMD_ZERO))
    end = None
    t_end = time.monotonic() + kit.timeout
    while time.monotonic() < t_end:
        r = kit.recv(t_end - time.monotonic())
        meas = kit.measurement(r) if r is not None else None
        if meas is not None and meas[2] & P.MEAS_END:
            end = meas
            break
    if end is None:
        kit.verdict("stop-accepted", False, "no END after STOP")
        return
    if not kit.verdict(
        "stop-accepted", not end[2] & P.MEAS_WATCHDOG, f"END bits {end[2]:#x} (not a watchdog end)"
    ):
        return
    ok = end[0] >= k
    after = []
    t_end = time.monotonic() + 0.3
    while time.monotonic() < t_end:
        r = kit.recv(t_end - time.monotonic())
        meas = kit.measurement(r) if r is not None else None
        if meas is not None and not meas[2] & P.MEAS_END:
            after.append(meas[0])
    kit.verdict("end-final", ok and not after, f"END seq {end[0]}, measurements after: {after}")


def _watchdog(kit: _Kit, d: _Drive, k: int) -> None:
    t_end = time.monotonic() + 10 * kit.timeout
    trip = None
    while time.monotonic() < t_end:
        if d.polled:
            time.sleep(d.dt)  # a polled bench's clock is the requests: pace them
        meas = d.next(k + 1)
        if meas is None:
            continue
        if meas[2] & P.MEAS_END:
            kit.verdict("watchdog-end", bool(meas[2] & P.MEAS_WATCHDOG), f"bits {meas[2]:#x}")
            break
        k = meas[0]
        if meas[2] & P.MEAS_WATCHDOG:
            if trip is None:
                trip = k
                kit.verdict("watchdog-trips", True, f"at sample {k}")
            elif k > trip + 1:
                kit.verdict("watchdog-latched", np.all(meas[4] == 0), f"echo {meas[4].tolist()}")
            kit.verdict(
                "watchdog-zero",
                k == trip or bool(np.all(meas[4] == 0)),
                f"echo {meas[4].tolist()} at {k}",
            )
            kit.send(kit.command(k, np.full(kit.m, 0.25)))  # must not be applied
    if trip is None:
        kit.verdict("watchdog-trips", False, "no WATCHDOG bit while silent")
    if "watchdog-end" not in kit.res:
        kit.verdict("watchdog-end", False, "no END after the trip")


def run_check(
    addr: tuple[str, int], *, end: str = "stop", samples: int = 200, timeout: float = 2.0
) -> list[RuleResult]:
    """Run the conformance kit against the bench at ``addr``.

    Parameters
    ----------
    addr : tuple of (str, int)
        The bench's UDP address.
    end : {"stop", "watchdog"}
        How the session ends (a bench serves one run: check both with two sessions).
    samples : int
        Samples to drive (>= 100 to reach every injected case).
    timeout : float
        Seconds to wait for any expected reply.

    Returns
    -------
    list of RuleResult
        One per rule of :data:`RULES`, in that order.
    """
    kit = _Kit(addr, timeout)
    try:
        if _handshake(kit):
            r = kit.recv(START_WAIT)  # bench-clocked: measurement 0 comes unasked
            meas = kit.measurement(r) if r is not None else None
            _drive_with_first(kit, meas is None, samples, end, r)
    finally:
        kit.sock.close()
    skipped = "an earlier rule failed, or the session ended before it"
    if end == "stop":
        skips = {r: "ends by STOP: run again with --end watchdog" for r in RULES if "watchdog" in r}
    else:
        skips = {"stop-accepted": "ends by watchdog", "end-final": "ends by watchdog"}
    return [kit.res.get(r) or RuleResult(r, "SKIP", skips.get(r, skipped)) for r in RULES]


def _drive_with_first(kit: _Kit, polled: bool, samples: int, end: str, first) -> None:
    if first is not None and kit.measurement(first) is not None:
        # the first measurement was consumed by mode detection: hand it to the driver
        orig = kit.recv
        state = {"first": first}

        def recv(timeout, sock=None):
            if sock is None and state["first"] is not None:
                r, state["first"] = state["first"], None
                return r
            return orig(timeout, sock)

        kit.recv = recv  # type: ignore[method-assign]
    _drive(kit, polled, samples, end)
