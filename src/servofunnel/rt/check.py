"""The conformance kit: drive a bench through the rules of ``docs/rt-protocol.md``.

One job (hence its length): one session of a controller that injects every case of the
specification's rule index, the security rules included, and judges the bench's answers.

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

The security rules (specification section 14): a second hello never changes who drives
the bench (always checked); a hello from an address the bench's allow-list does not name
gets no reply (checked when the kit is told such an address of its machine,
``denied_from``); and, with the bench's key (``key``), the authentication rules: an
untagged hello gets the error ``auth``, a hello with a wrong tag no reply, every datagram of
the bench verifies, and a command with a wrong or missing tag, a replayed command of the
run and a replayed hello (with a command) of another run are never applied. A bench that
answers the kit's first, untagged hello with ``auth`` *announces* authentication: without
the key the kit then checks what needs no key and skips the rest, saying why.

The timing rules are tolerant by design: a command the bench received late may be held
(``HELD``), which is never a failure; only an input the kit did not send for that sample,
a missing error or a missing END is.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from servofunnel.rt import protocol as P
from servofunnel.rt.auth import NONCE, TAG, Auth
from servofunnel.rt.transport import RTRunError, resolve_ipv4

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
    "busy-no-takeover": "after another address's hello, measurements still come to the "
    "controller, none to the other, and its commands are still applied",
    "allow-denied": "a hello from an address not on the allow-list gets no reply and never "
    "starts or takes over the run",
    "auth-hello-untagged": "a hello without a tag gets error 'auth' (untagged) and starts nothing",
    "auth-hello-bad-tag": "a hello with a wrong tag gets no reply and starts nothing",
    "auth-tags": "every datagram of the bench carries a tag that verifies with the key",
    "auth-bad-tag-dropped": "a command with a wrong or missing tag is not applied",
    "auth-replay-seq": "a replayed command of the run (an earlier sample's, tag intact) is not "
    "applied",
    "auth-replay-run": "a replayed hello of another run gets 'busy' (no re-key), and that "
    "run's commands are not applied",
}
"""Rule name -> what it checks (the specification's conformance index)."""

_HDR = struct.Struct("<4sBBHQII")
START_WAIT = 1.0
"""Seconds the kit waits after the welcome for an unasked measurement 0 (bench-clocked)."""
QUIET = 0.3
"""Seconds of silence after which a datagram that must not be answered counts as unanswered."""
AUTH_RULES = tuple(r for r in RULES if r.startswith("auth-"))
SECURITY_RULES = ("busy-no-takeover", "allow-denied", *AUTH_RULES)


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
    def __init__(self, addr: tuple[str, int], timeout: float, key: bytes | None = None):
        self.ip = resolve_ipv4(addr[0], name="address")
        self.addr = (self.ip, addr[1])
        self.sock = self.socket()
        self.timeout = timeout
        self.res: dict[str, RuleResult] = {}
        self.skip: dict[str, str] = {}  # rule -> why it is skipped (overrides the default)
        self.m = 1
        self.rate = 0.0
        self.buf = bytearray(4096)
        self.key = key
        self.auth = Auth(key) if key else None  # the kit's run (None: not authenticated)
        self.replay: Auth | None = None  # another run, whose hello the kit replays
        self.verified = 0
        self.first: bytes | None = None  # a message consumed by the mode detection

    @staticmethod
    def socket(host: str = "0.0.0.0") -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, 0))
        return s

    def verdict(self, rule: str, ok: bool, detail: str = "") -> bool:
        old = self.res.get(rule)
        if old is None or (old.outcome == "PASS" and not ok):
            self.res[rule] = RuleResult(rule, "PASS" if ok else "FAIL", detail)
        return ok

    def send(self, data, sock: socket.socket | None = None) -> None:
        (sock or self.sock).sendto(bytes(data), self.addr)

    def send_msg(self, data, sock: socket.socket | None = None) -> None:
        """Send a message of the run (sealed when the link is authenticated)."""
        if self.auth is not None and self.auth.ready:
            data = self.auth.seal(bytes(data))
        self.send(data, sock)

    def send_hello(self, hello: bytes, sock=None, auth: Auth | None = None) -> None:
        """Send a hello, sealed with ``auth`` (default: the kit's run) when authenticated."""
        auth = auth or self.auth
        self.send(auth.seal_hello(hello) if auth is not None else hello, sock)

    def recv(self, timeout: float, sock: socket.socket | None = None) -> bytes | None:
        """The next datagram from the bench's host, as received (None after ``timeout``)."""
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

    def recv_msg(self, timeout: float, sock=None, auth: Auth | None = None) -> bytes | None:
        """The next message whose tag verifies (authenticated link), else as received.

        On the kit's own socket a verified reply to the replayed hello of another run is
        judged (``auth-replay-run``) and not returned; a datagram that verifies under
        neither run fails ``auth-tags``."""
        if sock is None and self.first is not None:
            r, self.first = self.first, None
            return r
        auth = auth or self.auth
        end = time.monotonic() + timeout
        while True:
            r = self.recv(end - time.monotonic(), sock)
            if r is None or auth is None:
                return r
            msg = _open(auth, r)
            if msg is not None:
                self.verified += 1
                return msg
            if sock is None and self.replay is not None and self._replay_reply(r):
                continue
            self.verdict(
                "auth-tags",
                False,
                f"a {len(r)}-byte datagram (kind "
                f"{r[5] if len(r) > 5 else '?'}) does not verify with the key",
            )

    def _replay_reply(self, r: bytes) -> bool:
        msg = _open(self.replay, r)
        if msg is None:
            return False
        e = P.parse_error(msg, len(msg))
        if P.parse_welcome(msg, len(msg)) is not None:
            self.verdict(
                "auth-replay-run",
                False,
                "the replayed hello of another run was welcomed: the bench re-keyed to that run",
            )
        else:
            self.verdict(
                "auth-replay-run",
                e is not None and e[0] == P.ERR_BUSY,
                f"reply to the replayed hello: {'not an error' if e is None else e}",
            )
        return True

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

    def quiet(self, sock: socket.socket, wait: float = QUIET) -> list[int]:
        """Sizes of the datagrams ``sock`` received within ``wait`` s (none expected)."""
        got = []
        while (r := self.recv(wait, sock)) is not None:
            got.append(len(r))
            wait = 0.01
        return got


def _open(auth: Auth, r: bytes) -> bytes | None:
    """``r`` without its tag if it verifies under ``auth``'s run (a welcome starts it)."""
    buf = bytearray(r)
    kind = r[5] if len(r) >= 24 else 0
    if kind in (P.KIND_ERROR, P.KIND_WELCOME):
        saved = auth.bad_tag
        n = auth.open_reply(buf, len(buf), with_nonce=kind == P.KIND_WELCOME)
        if n < 0 and auth.ready:  # not a reply of this hello: a message of the run?
            auth.bad_tag = saved
            n = auth.open(buf, len(buf))
    else:
        n = auth.open(buf, len(buf))
    return None if n < 0 else bytes(buf[:n])


def _refusal(kit: _Kit, data: bytes, rule: str, code: int) -> bool:
    kit.send_hello(data)
    r = kit.recv_msg(kit.timeout)
    e = P.parse_error(r, len(r)) if r is not None else None
    if e is None:
        return kit.verdict(rule, False, "no error reply" if r is None else "reply is not an error")
    return kit.verdict(rule, e[0] == code, f"error code {e[0]}, expected {code}")


_NO_KEY = "the bench authenticates (it answered error 'auth'): run the kit with --key-file"


def _probe(kit: _Kit):
    """The first, untagged hello (a wrong rate): what the error says about the bench.

    Returns the error (code, m, rate, vmin, vmax), or None when the session cannot go on.
    An ``auth`` error announces authentication; any other error says that the bench does
    not authenticate (the kit then goes on unauthenticated)."""
    kit.send(kit.hello(1, 1e-3))
    r = kit.recv(kit.timeout)
    e = P.parse_error(r, len(r)) if r is not None and len(r) == P.hello_size() else None
    if e is not None and e[0] == P.ERR_AUTH:
        kit.verdict("auth-hello-untagged", True, "error 'auth'")
        if kit.auth is None:  # announced: check what needs no key, skip the rest
            kit.m, kit.rate = e[1], e[2]
            _bad_tag_hello(kit)
            for rule in RULES:
                kit.skip.setdefault(rule, _NO_KEY)
            return None
        return e
    if kit.auth is not None and r is None:  # silent: perhaps it wants a tag and says nothing
        kit.verdict("auth-hello-untagged", False, "no reply (expected error 'auth')")
        kit.send_hello(kit.hello(1, 1e-3))
        r = kit.recv_msg(kit.timeout)
        e = P.parse_error(r, len(r)) if r is not None else None
        if e is not None:
            return e
    if kit.auth is not None:
        what = "no reply" if r is None else "no error" if e is None else f"error {e[0]}"
        kit.verdict(
            "auth-hello-untagged",
            False,
            f"an untagged hello got {what}, not error 'auth': the bench does not authenticate",
        )
        kit.auth = None
        for rule in AUTH_RULES:
            kit.skip.setdefault(rule, "the bench does not authenticate")
    else:
        for rule in AUTH_RULES:
            kit.skip.setdefault(
                rule,
                "the link is not authenticated (the bench answered an untagged hello); "
                "run with --key-file against a bench that authenticates",
            )
    if e is None:
        kit.verdict("hello-rate", False, "no error reply to a hello at 0.001 Hz")
    return e


def _bad_tag_hello(kit: _Kit) -> None:
    side = kit.socket()
    try:
        h = kit.hello(kit.m, kit.rate) if kit.rate > 0 else kit.hello(1, 1000.0)
        kit.send(h + os.urandom(NONCE + TAG), side)
        got = kit.quiet(side)
        kit.verdict("auth-hello-bad-tag", not got, f"replies of {got} bytes" if got else "")
    finally:
        side.close()


def _denied_hello(kit: _Kit, denied: socket.socket | None) -> None:
    """A hello the bench would accept, from an address its allow-list does not name."""
    if denied is None:
        return
    kit.send_hello(kit.hello(kit.m, kit.rate), denied, Auth(kit.key) if kit.auth else None)
    got = kit.quiet(denied)
    kit.verdict("allow-denied", not got, f"replies of {got} bytes" if got else "before the run")


def _handshake(kit: _Kit, denied: socket.socket | None = None) -> bool:
    for junk in (b"hello?", b"XFRT" + bytes(20), kit.hello(1, 1000.0)[:30]):
        kit.send(junk)
    r = kit.recv(QUIET)
    kit.verdict("malformed-ignored", r is None, "" if r is None else f"{len(r)}-byte reply")
    e = _probe(kit)
    if e is None:
        return False
    kit.m, kit.rate = e[1], e[2]
    if not (1 <= kit.m <= 256 and math.isfinite(kit.rate) and kit.rate > 0):
        kit.verdict("hello-rate", False, f"the error names m = {kit.m}, rate {kit.rate}")
        return False
    if kit.auth is not None or e[0] == P.ERR_M:  # now with the bench's m (and a tag)
        _refusal(kit, kit.hello(kit.m, 1e-3), "hello-rate", P.ERR_RATE)
    else:
        kit.verdict("hello-rate", e[0] == P.ERR_RATE, f"error code {e[0]}")
    if kit.auth is not None:
        _bad_tag_hello(kit)
    if kit.m < 256:
        _refusal(kit, kit.hello(kit.m + 1, kit.rate), "hello-m", P.ERR_M)
    _refusal(kit, kit.hello(kit.m, kit.rate, 200, 250), "hello-version", P.ERR_VERSION)
    _denied_hello(kit, denied)
    kit.send_hello(kit.hello(kit.m, kit.rate))
    r = kit.recv_msg(kit.timeout)
    w = P.parse_welcome(r, len(r)) if r is not None else None
    ok = w is not None and w[0] == kit.m and w[1] == kit.rate and w[2] == P.VERSION
    if w is None and r is not None and denied is not None:
        e = P.parse_error(r, len(r))
        if e is not None and e[0] == P.ERR_BUSY:
            kit.verdict("allow-denied", False, "the denied address's hello started the run")
    return kit.verdict("welcome", ok, "no welcome" if w is None else f"welcome {w}")


class _Drive:
    """Drive samples; model what the bench may apply and check every echo."""

    def __init__(self, kit: _Kit, polled: bool):
        self.kit, self.polled = kit, polled
        self.dt = 1.0 / kit.rate
        self.last = -1
        self.accepted = np.zeros(kit.m)  # the input the bench holds (per the echoes)
        self.pending: dict[int, np.ndarray] = {}  # seq -> the one command it may apply
        self.forbidden: dict[int, list[tuple[str, np.ndarray]]] = {}  # seq+1 -> rule, input
        self.tripped = False
        self.sealed: dict[int, bytes] = {}  # seq -> the datagram of its command (replays)

    def next(self, k: int):
        """Measurement ``k`` (polled: requested); None if it did not come."""
        kit = self.kit
        if self.polled:
            kit.send_msg(_HDR.pack(P.MAGIC, P.VERSION, P.KIND_REQUEST, kit.m, k, 0, 0))
        end = time.monotonic() + kit.timeout
        while time.monotonic() < end:
            r = kit.recv_msg(end - time.monotonic())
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
        for rule, bad in self.forbidden.pop(seq, ()):
            # held, the echo is the input held (zoh-echo judges it), even if it equals `bad`
            applied = np.array_equal(ua, bad, equal_nan=True) and not (
                held and np.array_equal(ua, self.accepted)
            )
            kit.verdict(rule, not applied, f"echo {ua.tolist()} at {seq}")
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
        kit = self.kit
        msg = kit.command(k, u)
        if kit.auth is not None:
            msg = kit.auth.seal(msg)
            self.sealed[k] = msg
        kit.send(msg)
        self.pending[k] = np.array(u, dtype=float)

    def forbid(self, seq_measured: int, rule: str, u) -> None:
        bad = np.array(u, dtype=float) * np.ones(self.kit.m)
        self.forbidden.setdefault(seq_measured, []).append((rule, bad))


def _value(k: int, m: int) -> np.ndarray:
    return np.full(m, 1e-3 * ((k % 5) + 1))


def _drive(kit: _Kit, polled: bool, samples: int, end: str, denied=None) -> None:
    d = _Drive(kit, polled)
    m = kit.m
    busy = kit.socket()
    k = 0
    meas = d.next(0)
    if meas is None or meas[0] != 0:
        kit.verdict("start", False, "no measurement 0" if meas is None else f"seq {meas[0]}")
        return
    kit.verdict("start", True, "polled" if polled else "bench-clocked")
    late_k = None
    busy_at = None
    keyed = kit.auth is not None
    while k < samples:
        u = _value(k, m)
        if k % 100 == 20:  # duplicate: the second must not be applied
            d.answer(k, u)
            kit.send_msg(kit.command(k, u * 7))
            d.forbid(k + 1, "duplicate-dropped", u * 7)
        elif k % 100 == 40:  # late: answered after the next sample began
            late_k = k
        elif k % 100 == 60:  # a command for a future sample first (far ahead: a kit that
            kit.send_msg(kit.command(k + 10**6, u * 11))  # lags never reaches it)
            d.forbid(k + 1, "future-dropped", u * 11)
            d.answer(k, u)
        elif k % 100 == 70:
            kit.send_msg(kit.command(k, [math.nan] * m))
            d.forbid(k + 1, "nonfinite-dropped", [math.nan] * m)
        elif k % 100 == 80:
            kit.send_msg(kit.command(k, u * 13)[:-3])
            d.forbid(k + 1, "malformed-dropped", u * 13)
        elif k % 100 == 85 and m < 256:
            kit.send_msg(kit.command(k, [0.5] * (m + 1), m=m + 1))
            d.forbid(k + 1, "malformed-dropped", [0.5] * m)
        elif k % 100 == 90:
            other = Auth(kit.key) if keyed else None  # another controller (its own nonce)
            kit.send_hello(kit.hello(m, kit.rate), busy, other)
            r = kit.recv_msg(kit.timeout, busy, other)
            e = P.parse_error(r, len(r)) if r is not None else None
            kit.verdict("busy", e is not None and e[0] == P.ERR_BUSY, f"reply {e}")
            busy_at = k
            d.answer(k, u)
        elif k % 100 == 45 and denied is not None:  # not answered: judged at the end
            kit.send_hello(kit.hello(m, kit.rate), denied, Auth(kit.key) if keyed else None)
            d.answer(k, u)
        elif k % 100 == 5 and keyed:  # a value of its own, replayed 5 samples later
            d.answer(k, u * 29)
        elif k % 100 == 10 and keyed and k - 5 in d.sealed:
            kit.send(d.sealed[k - 5])  # the datagram of sample k - 5 again, tag intact
            d.forbid(k + 1, "auth-replay-seq", _value(k - 5, m) * 29)
            d.answer(k, u)
        elif k % 100 == 50 and keyed:  # a wrong tag: must not be applied (nor answered)
            kit.send(kit.command(k, u * 19) + os.urandom(TAG))
            d.forbid(k + 1, "auth-bad-tag-dropped", u * 19)
        elif k % 100 == 55 and keyed:  # no tag at all
            kit.send(kit.command(k, u * 23))
            d.forbid(k + 1, "auth-bad-tag-dropped", u * 23)
        elif k % 100 == 95 and keyed:  # another run's hello replayed, then its command
            kit.replay, run_b = _earlier_run(kit)
            kit.send_hello(kit.hello(m, kit.rate), auth=kit.replay)
            kit.send(run_b.seal(kit.command(k, u * 31)))
            d.forbid(k + 1, "auth-replay-run", u * 31)
            d.answer(k, u)
        elif k == 30:
            kit.send_hello(kit.hello(m, kit.rate))
            d.answer(k, u)
        else:
            d.answer(k, u)
        meas = d.next(k + 1)
        if late_k == k:
            kit.send_msg(kit.command(k, u * 17))
            d.forbid(k + 2, "late-dropped", u * 17)
            late_k = None
        if meas is None:
            kit.verdict("measurement-seq", False, f"no measurement {k + 1}")
            if busy_at is not None and "busy-no-takeover" not in kit.res:
                kit.verdict(
                    "busy-no-takeover", False, f"no measurement after the hello at {busy_at}"
                )
            break
        if meas[2] & P.MEAS_END:
            kit.verdict("end-final", False, f"END after {meas[0]} of {samples} samples")
            break
        if busy_at is not None and meas[0] > busy_at + 1:
            kit.verdict("busy-no-takeover", True, f"measurement {meas[0]} came to the kit")
        k = meas[0]
    else:
        _hello_repeat(kit, k)
        if end == "stop":
            _stop(kit, d, k)
        else:
            _watchdog(kit, d, k)
    got = kit.quiet(busy, 0.05)
    if busy_at is not None and got:
        kit.verdict("busy-no-takeover", False, f"the other address received {len(got)} more")
    busy.close()
    if denied is not None and (got := kit.quiet(denied, 0.05)):
        kit.verdict("allow-denied", False, f"during the run: replies of {got} bytes")
    if kit.replay is not None and "auth-replay-run" not in kit.res:
        kit.verdict("auth-replay-run", False, "no reply to the replayed hello of another run")
    if keyed and kit.verified and "auth-tags" not in kit.res:
        kit.verdict("auth-tags", True, f"{kit.verified} datagrams verified")


def _earlier_run(kit: _Kit) -> tuple[Auth, Auth]:
    """Both sides of a run that is not the kit's (same key, other nonces), as recorded by
    an eavesdropper: the controller's (its hello is replayed) and the bench's."""
    c, b = Auth(kit.key), Auth(kit.key)
    h = bytearray(c.seal_hello(kit.hello(kit.m, kit.rate)))
    b.open_hello(h, len(h))
    w = bytearray(b.seal_welcome(P.pack_welcome(kit.m, kit.rate, P.VERSION)))
    c.open_reply(w, len(w), with_nonce=True)
    replay = Auth(kit.key)
    replay.c_nonce = c.c_nonce  # the kit replays c's hello: the same nonce
    return replay, c


def _hello_repeat(kit: _Kit, k: int) -> None:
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
    kit.send_msg(kit.command(k, np.zeros(kit.m), P.CMD_STOP | P.CMD_ZERO))
    end = None
    t_end = time.monotonic() + kit.timeout
    while time.monotonic() < t_end:
        r = kit.recv_msg(t_end - time.monotonic())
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
        r = kit.recv_msg(t_end - time.monotonic())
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
            kit.send_msg(kit.command(k, np.full(kit.m, 0.25)))  # must not be applied
    if trip is None:
        kit.verdict("watchdog-trips", False, "no WATCHDOG bit while silent")
    if "watchdog-end" not in kit.res:
        kit.verdict("watchdog-end", False, "no END after the trip")


def run_check(
    addr: tuple[str, int],
    *,
    end: str = "stop",
    samples: int = 200,
    timeout: float = 2.0,
    key: bytes | None = None,
    denied_from: str | None = None,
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
    key : bytes, optional
        The bench's pre-shared key: the kit authenticates its link and checks the
        authentication rules (without it they are skipped, saying why).
    denied_from : str, optional
        A local IPv4 address of this machine that the bench's allow-list does not name
        (e.g. ``127.0.0.2`` for a bench on loopback with ``--allow 127.0.0.1``): the kit
        sends hellos from it (rule ``allow-denied``; skipped without it).

    Returns
    -------
    list of RuleResult
        One per rule of :data:`RULES`, in that order.

    Raises
    ------
    RTRunError
        If ``addr`` cannot be resolved or ``denied_from`` cannot be bound.
    """
    kit = _Kit(addr, timeout, key)
    denied = None
    if denied_from is not None:
        ip = resolve_ipv4(denied_from, name="--denied-from")
        try:
            denied = kit.socket(ip)
        except OSError as exc:
            kit.sock.close()
            raise RTRunError(
                f"--denied-from: cannot send from {ip} ({exc.strerror or exc}); give an "
                "address of this machine (on loopback any 127.x.y.z)"
            ) from None
    else:
        kit.skip["allow-denied"] = (
            "give --denied-from HOST, an address of this machine that the bench's --allow "
            "does not name"
        )
    try:
        if _handshake(kit, denied):
            r = kit.recv_msg(START_WAIT)  # bench-clocked: measurement 0 comes unasked
            meas = kit.measurement(r) if r is not None else None
            if meas is not None:
                kit.first = r  # consumed by the mode detection: handed to the driver
            _drive(kit, meas is None, samples, end, denied)
    finally:
        kit.sock.close()
        if denied is not None:
            denied.close()
    skipped = "an earlier rule failed, or the session ended before it"
    if end == "stop":
        skips = {r: "ends by STOP: run again with --end watchdog" for r in RULES if "watchdog" in r}
    else:
        skips = {"stop-accepted": "ends by watchdog", "end-final": "ends by watchdog"}
    skips.update(kit.skip)
    return [kit.res.get(r) or RuleResult(r, "SKIP", skips.get(r, skipped)) for r in RULES]
