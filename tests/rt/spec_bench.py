"""A second bench, written from ``docs/rt-protocol.md`` alone (it imports nothing of
``servofunnel.rt``): the check that the document suffices, and, with one rule broken at a
time (``broken=...``), the test bed of the conformance kit.

The plant is an integrator, ``y_{k+1} = y_k + dt * u_k``. The bench runs in a thread on
127.0.0.1 and records what it applied (``applied[k]``) and how its run ended (``status``).

Security (section 14), from the text: ``allow`` (the hosts whose hello is accepted) and
``key`` (HMAC-SHA256 with the standard library's ``hmac``, the tag layout of the section's
table, an untagged hello answered with error ``auth``, a verified hello of another run
refused with ``busy``).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import select
import socket
import struct
import threading
import time

HDR = struct.Struct("<4sBBHQII")  # magic, version, kind, m, seq, bits, reserved
MAGIC, V = b"SFRT", 2
MEAS, CMD, HELLO, REQ, WELCOME, ERROR = 1, 2, 3, 4, 5, 6
WATCHDOG, HELD, END, FAULT = 1, 2, 4, 8
STOP = 4
E_VERSION, E_M, E_RATE, E_BUSY, E_AUTH = 1, 2, 3, 4, 5
TAG = NONCE = 16


def mac(key, *parts):
    """The first 16 bytes of HMAC-SHA256 with ``key`` over the concatenated ``parts``."""
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()[:TAG]


BROKEN = (
    "reply_malformed",
    "no_rate_check",
    "no_m_check",
    "no_version_check",
    "welcome_wrong_version",
    "polled_unasked",
    "seq_repeat",
    "echo_zero",
    "accept_duplicate",
    "accept_late",
    "accept_future",
    "accept_nonfinite",
    "accept_truncated",
    "no_busy",
    "no_hello_repeat",
    "strict_stop",
    "measure_after_end",
    "no_watchdog",
    "watchdog_no_zero",
    "watchdog_unlatched",
    "no_end_after_trip",
    "no_held_bit",
    # security (section 14)
    "busy_takeover",  # answers 'busy' but then sends to (and obeys) the new address
    "ignore_allow",  # the allow-list is not enforced
    "accept_untagged_hello",  # authenticated, yet an untagged hello is handled as usual
    "accept_bad_hello_tag",  # the hello's tag is not verified
    "tag_without_nonces",  # the bench's tags of the run leave out the nonces
    "accept_bad_tag",  # a command's tag is not verified (the last 16 bytes are cut off)
    "trust_tagged",  # a verified command is applied to the current sample whatever its seq
    "rekey",  # a verified hello with another nonce from the controller starts a new run
)


class SpecBench(threading.Thread):
    """Bench side of the protocol; see the module docstring.

    ``end_after``: send END after that many samples (an early end); ``status_at``:
    extra status bits at some samples; ``y_at``: measured value overrides (e.g. NaN);
    ``seq_offset_at``: from that sample on, add an offset to seq (a jump);
    ``reply_port``: send from a second socket (another port) than the one listening;
    ``seq_ahead``: polled, answer request j with measurement j + seq_ahead.
    """

    def __init__(
        self,
        rate=500.0,
        m=1,
        polled=False,
        samples=100_000,
        watchdog=1.0,
        after_trip=0.1,
        broken=(),
        versions=(2, 2),
        end_after=None,
        status_at=None,
        y_at=None,
        seq_jump=None,
        reply_port=False,
        seq_ahead=0,
        wait=10.0,
        allow=None,
        key=None,
    ):
        super().__init__(daemon=True)
        for b in broken:
            assert b in BROKEN, b
        self.rate, self.m, self.polled, self.samples = rate, m, polled, samples
        self.dt = 1.0 / rate
        self.watchdog, self.after_trip, self.broken = watchdog, after_trip, set(broken)
        self.versions, self.end_after = versions, end_after
        self.status_at, self.y_at = status_at or {}, y_at or {}
        self.seq_jump, self.seq_ahead, self.wait = seq_jump, seq_ahead, wait
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.out = self.sock
        if reply_port:
            self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.out.bind(("127.0.0.1", 0))
        self.client = None
        self.k = 0  # the plant is at t_k
        self.sent = -1
        self.y = [0.0] * m
        self.u = [0.0] * m  # input held
        self.echo = [0.0] * m  # input over the last interval
        self.got = None  # command accepted for sample `sent`
        self.last_cmd = -1  # seq of the last command accepted
        self.held_last = False
        self.tripped = False
        self.stopped = False
        self.last_valid = None
        self.unanswered = None  # when the first measurement after the last command left
        self.applied: dict[int, list[float]] = {}
        self.trip_time = math.nan
        self.halt = False  # set by the test to end a bench that would run on
        self.mute = False  # set by the test: the bench goes silent (no END)
        self.status = None
        self.counts = {"hello": 0, "busy": 0, "stop": 0, "late": 0, "requests": 0}
        self.counts.update(denied=0, bad_tag=0)
        self.allow, self.key = allow, key
        self.c_nonce = self.b_nonce = b""
        self.hello_nonce = b""  # the c_nonce of the hello being answered

    # -- messages ------------------------------------------------------------
    def send_to(self, data, addr):
        if self.mute:
            return
        try:
            self.out.sendto(data, addr)
        except OSError:
            pass

    def error(self, code, addr, tagged=True):
        msg = HDR.pack(MAGIC, V, ERROR, self.m, 0, code, 0)
        msg += struct.pack("<dHHI", self.rate, *self.versions, 0)
        if self.key is not None and tagged:
            msg += mac(self.key, self.hello_nonce, msg)
        self.send_to(msg, addr)

    def seal(self, msg):
        """A message of the run with its tag (no key: as is)."""
        if self.key is None:
            return msg
        if "tag_without_nonces" in self.broken:
            return msg + mac(self.key, msg)
        return msg + mac(self.key, self.c_nonce, self.b_nonce, msg)

    def opened(self, data):
        """A message of the run without its tag, or None if the tag does not verify."""
        if self.key is None:
            return data
        if "accept_bad_tag" in self.broken:
            return data[:-TAG]
        msg, tag = data[:-TAG], data[-TAG:]
        if len(data) <= TAG or not hmac.compare_digest(
            tag, mac(self.key, self.c_nonce, self.b_nonce, msg)
        ):
            self.counts["bad_tag"] += 1
            return None
        return msg

    def authentic_hello(self, data, addr):
        """Section 14 for a hello: the hello without nonce and tag, or None (dropped)."""
        if len(data) == 40 and "accept_untagged_hello" not in self.broken:
            if data[:4] == MAGIC and data[5] == HELLO:
                self.error(E_AUTH, addr, tagged=False)  # an unauthenticated controller
            return None
        if len(data) == 40:
            return data
        if len(data) != 40 + NONCE + TAG:
            return None
        msg, nonce, tag = data[:40], data[40:56], data[56:]
        good = hmac.compare_digest(tag, mac(self.key, b"SFRT-hello", msg, nonce))
        if not good and "accept_bad_hello_tag" not in self.broken:
            self.counts["bad_tag"] += 1
            return None
        self.hello_nonce = nonce
        return msg

    def hello(self, data, addr) -> bool:
        if self.allow is not None and addr[0] not in self.allow:
            self.counts["denied"] += 1
            if "ignore_allow" not in self.broken:
                return False
        if self.key is not None:
            data = self.authentic_hello(data, addr)
            if data is None:
                return False
        if len(data) not in (32, 40) or data[:4] != MAGIC:
            return False
        _, ver, kind, m, _, _, _ = HDR.unpack_from(data)
        if kind != HELLO:
            return False
        self.counts["hello"] += 1
        if len(data) == 40:
            rate, vmin, vmax, _ = struct.unpack_from("<dHHI", data, 24)
        else:
            (rate,), vmin, vmax = struct.unpack_from("<d", data, 24), ver, ver
        other_run = self.key is not None and self.hello_nonce != self.c_nonce
        if self.client is not None and addr == self.client and other_run:
            if "rekey" not in self.broken:  # a replayed hello of an earlier run
                self.counts["busy"] += 1
                self.error(E_BUSY, addr)
                return False
            self.b_nonce = b""  # (broken) a new run with the replayed nonce
        elif self.client is not None and addr != self.client and "no_busy" not in self.broken:
            self.counts["busy"] += 1
            self.error(E_BUSY, addr)
            if "busy_takeover" in self.broken:
                self.client = addr
            return False
        if self.client == addr and "no_hello_repeat" in self.broken:
            return False
        hi = min(vmax, self.versions[1])
        if hi < max(vmin, self.versions[0]) and "no_version_check" not in self.broken:
            self.error(E_VERSION, addr)
            return False
        if m != self.m and "no_m_check" not in self.broken:
            self.error(E_M, addr)
            return False
        if abs(rate - self.rate) > 1e-9 * self.rate and "no_rate_check" not in self.broken:
            self.error(E_RATE, addr)
            return False
        ver = 3 if "welcome_wrong_version" in self.broken else V
        w = HDR.pack(MAGIC, ver, WELCOME, self.m, 0, 0, 0) + struct.pack("<d", self.rate)
        if self.key is not None:
            if not self.b_nonce:  # the run starts (a repeated hello: the same welcome)
                self.c_nonce, self.b_nonce = self.hello_nonce, os.urandom(NONCE)
            w += self.b_nonce + mac(self.key, self.c_nonce, w, self.b_nonce)
        self.send_to(w, addr)
        self.client = addr
        return True

    def measure(self, k, bits=0):
        if self.sent < 0:  # the watchdog runs from the first measurement
            self.last_valid = time.monotonic()
        bits |= self.status_at.get(k, 0)
        if self.tripped:
            bits |= WATCHDOG
        if k > 0 and self.held_last and "no_held_bit" not in self.broken:
            bits |= HELD
        seq = k
        if self.seq_jump is not None and k >= self.seq_jump[0]:
            seq = k + self.seq_jump[1]
        if self.seq_ahead:
            seq = k + self.seq_ahead
        y = [self.y_at.get(k, v) for v in self.y]
        echo = [0.0] * self.m if "echo_zero" in self.broken else self.echo
        msg = HDR.pack(MAGIC, V, MEAS, self.m, seq, bits, 0)
        msg = self.seal(msg + struct.pack(f"<{1 + 2 * self.m}d", k * self.dt, *y, *echo))
        self.send_to(msg, self.client)
        if self.unanswered is None:
            self.unanswered = time.monotonic()
        if "seq_repeat" in self.broken and k == 10:
            self.send_to(msg, self.client)
        self.sent = k

    def advance(self):
        """Leave t_k: apply the accepted command for k, or hold."""
        if self.got is not None and self.sent == self.k:
            self.u = self.got
            self.held_last = False
        else:
            self.held_last = True
        if self.tripped and not {"watchdog_no_zero", "watchdog_unlatched"} & self.broken:
            self.u = [0.0] * self.m
        self.got = None
        self.applied[self.k] = list(self.u)
        self.echo = list(self.u)
        self.y = [y + self.dt * u for y, u in zip(self.y, self.u)]
        self.k += 1

    def command(self, data, addr):
        n = 24 + 8 * self.m
        if len(data) < 24 or data[:4] != MAGIC:
            return
        if data[5] == HELLO:
            return self.hello(data, addr)
        data = self.opened(data)
        if data is None or len(data) < 24:
            return
        _, ver, kind, m, seq, flags, _ = HDR.unpack_from(data)
        if kind == REQ:
            return self.request(seq, m)
        if kind != CMD or ver != V:
            return
        if (len(data) != n or m != self.m) and "accept_truncated" not in self.broken:
            return
        if len(data) < n:
            data = data + bytes(n - len(data))
        u = list(struct.unpack_from(f"<{self.m}d", data, 24))
        trusted = self.key is not None and "trust_tagged" in self.broken and not flags & STOP
        if trusted and seq <= self.sent and self.got is None and not self.tripped:
            self.got = u  # (broken) "the tag proves it is the controller's"
            self.last_cmd = seq
            self.last_valid = time.monotonic()
            self.unanswered = None
            return
        if seq > self.sent:
            if "accept_future" in self.broken and not flags & STOP:
                self.got = u
            return
        if flags & STOP:
            if "strict_stop" in self.broken and seq <= self.last_cmd:
                return  # version 1's literal rule: STOP only for a seq not yet commanded
            self.counts["stop"] += 1
            self.stopped = True
            return
        if self.tripped and "watchdog_unlatched" not in self.broken:
            return
        if not all(math.isfinite(v) for v in u) and "accept_nonfinite" not in self.broken:
            return
        fresh = seq == self.sent and self.got is None
        if fresh or (seq == self.sent and "accept_duplicate" in self.broken):
            self.got = u
            self.last_cmd = seq
            self.last_valid = time.monotonic()
            self.unanswered = None
        elif seq < self.sent and "accept_late" in self.broken:
            self.got = u
            self.last_valid = time.monotonic()
            self.unanswered = None
        else:
            self.counts["late"] += 1

    def request(self, j, m):
        if not self.polled or m != self.m:
            return
        self.counts["requests"] += 1
        if j < self.k or (j == self.sent):
            return
        while self.k < j:
            self.advance()
        self.check_watchdog()
        if j >= self.samples:
            self.stopped = True
            return
        self.measure(j)

    def check_watchdog(self):
        if "no_watchdog" in self.broken or self.tripped or self.last_valid is None:
            return
        # polled: from the last command; bench-clocked: from the first measurement sent
        # after it (the bench's own lateness is not the controller's silence)
        since = self.last_valid if self.polled else self.unanswered
        if since is not None and time.monotonic() - since > self.watchdog:
            self.tripped = True
            self.trip_time = time.monotonic()
            if "watchdog_no_zero" not in self.broken:
                self.u = [0.0] * self.m

    def receive(self, until):
        while True:
            rem = until - time.monotonic()
            socks = [self.sock] if self.out is self.sock else [self.sock, self.out]
            r = select.select(socks, [], [], max(rem, 0))[0]
            if not r:
                return
            for s in r:
                data, addr = s.recvfrom(4096)
                if addr[0] == self.client[0]:
                    self.command(data, addr)
                elif len(data) > 5 and data[:4] == MAGIC and data[5] == HELLO:
                    self.hello(data, addr)  # another host: busy (or denied)
            if self.stopped or self.halt or rem <= 0:
                return

    # -- the run ----------------------------------------------------------------
    def run(self):
        t_end = time.monotonic() + self.wait
        while self.client is None and not self.halt and time.monotonic() < t_end:
            if select.select([self.sock], [], [], 0.05)[0]:
                data, addr = self.sock.recvfrom(4096)
                if not self.hello(data, addr) and "reply_malformed" in self.broken:
                    if data[:4] != MAGIC:
                        self.send_to(b"?", addr)
        if self.client is None:
            self.status = "no_hello"
            return
        if self.polled:
            if "polled_unasked" in self.broken:
                self.measure(0)
            self.run_polled()
        else:
            self.run_clocked()
        self.finish()

    def ended_by_trip(self):
        return self.tripped and time.monotonic() - self.trip_time > self.after_trip

    def run_clocked(self):
        t0 = time.monotonic() + 2 * self.dt
        for k in range(self.samples):
            self.receive(t0 + k * self.dt)
            if self.stopped or self.halt:
                return
            if k > 0:
                self.advance()
            self.check_watchdog()
            if self.ended_by_trip() and "no_end_after_trip" not in self.broken:
                return
            if self.end_after is not None and k >= self.end_after:
                return
            self.measure(k)

    def run_polled(self):
        while not (self.stopped or self.halt):
            self.receive(time.monotonic() + self.watchdog / 4)
            self.check_watchdog()
            if self.ended_by_trip() and "no_end_after_trip" not in self.broken:
                return
            if self.end_after is not None and self.k >= self.end_after:
                return

    def finish(self):
        if "no_end_after_trip" in self.broken and self.tripped:
            self.status = "tripped, no END"
            return
        bits = END | (WATCHDOG if self.tripped else 0)
        msg = HDR.pack(MAGIC, V, MEAS, self.m, self.k, bits, 0)
        msg += struct.pack(f"<{1 + 2 * self.m}d", self.k * self.dt, *self.y, *self.echo)
        msg = self.seal(msg)
        for _ in range(3):
            self.send_to(msg, self.client)
        if "measure_after_end" in self.broken:
            self.measure(self.k)
        self.status = "watchdog" if self.tripped else "stop" if self.stopped else "done"


def start(**kw) -> SpecBench:
    """Start a spec bench thread; returns it (its ``port`` is bound)."""
    b = SpecBench(**kw)
    b.start()
    return b
