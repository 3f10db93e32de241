"""The loop's C fast path against its Python path: the same bytes, rows, counters, events.

Two identical runs of the loop (``rt.loop._Run``, no sockets: a recording endpoint) on two
identical fused controllers get the same stream of datagrams, one with the fast path and
one without. The streams mix nominal measurements with duplicates, gaps, sequence jumps,
NaN measurements, END / WATCHDOG / FAULT / HELD bits, values that saturate and that hit the
rate limit, bad tags and funnel exits (drawn by hypothesis, derandomized). Every sent
datagram, every log row (but the two timestamps the clock gives), every counter, every
event, the run's end and the controller's state must be equal, and the fast path must have
handled cycles itself (else the comparison would prove nothing).
"""

from __future__ import annotations

import os
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import servofunnel as sf
from servofunnel.core.kernels import backend
from servofunnel.rt import protocol as P
from servofunnel.rt.auth import Auth
from servofunnel.rt.fastpath import FastCycle, _library, make_fast_cycle
from servofunnel.rt.log import ChunkLog
from servofunnel.rt.loop import LoopOptions, _columns, _Run

DT = 1e-3
N = 120  # planned samples

pytestmark = pytest.mark.skipif(backend() != "c", reason="the fast path needs a C compiler")

_CTRL: dict = {}


def controllers(
    on_boundary: str, kind: str = "fused"
) -> tuple[sf.TwoDOFController, sf.TwoDOFController]:
    """Two identical controllers (built once, reset per run): ``"fused"`` (online
    feedforward and funnel feedback in one C step, which refuses a time off the
    feedforward's grid) or ``"feedback"`` (the funnel feedback alone: no such check)."""
    if (on_boundary, kind) not in _CTRL:
        pair = []
        for _ in range(2):
            ref = sf.paper_reference()
            funnel = sf.ExponentialFunnel(5.0, 0.3, 0.3)
            fb = sf.FunnelController(ref, funnel, on_boundary=on_boundary)
            if kind == "fused":
                ffw = sf.ServoConstraintFeedforward(sf.torsional_oscillator(), ref, DT)
                pair.append(sf.TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16))
            else:
                pair.append(sf.TwoDOFController(None, fb, f_fric=0.16))
        _CTRL[on_boundary, kind] = tuple(pair)
    for c in _CTRL[on_boundary, kind]:
        c.reset(0.0, DT)
    return _CTRL[on_boundary, kind]


class Recorder:
    """An endpoint without a socket: the receive buffer, and every datagram sent."""

    def __init__(self):
        self.buf = bytearray(2048)
        self.sent: list[bytes] = []
        self.foreign = 0

    def send(self, data) -> bool:
        self.sent.append(bytes(data))
        return True


def make_run(tmp, ctrl, opts, key):
    ep = Recorder()
    names, _ = _columns(ctrl)
    log = ChunkLog(tmp, names, chunk=7, background=False)  # small chunks: the log moves on
    run = _Run(ep, ctrl, DT, N, opts, log)
    bench = None
    if key is not None:  # the handshake, by hand, with the same nonces for both runs
        bench = Auth(key)
        with mock.patch("servofunnel.rt.auth.os.urandom", lambda k: bytes(range(k))):
            h = bytearray(run.auth.seal_hello(P.pack_hello(1, 1 / DT)))
            assert bench.open_hello(h, len(h)) == 40
            w = bytearray(bench.seal_welcome(P.pack_welcome(1, 1 / DT, 2)))
        assert run.auth.open_reply(w, len(w), with_nonce=True) == 32
    return run, ep, log, bench


# one datagram of the stream: what to do with the sequence, the value, the status bits
# (mostly nominal, then what the nominal cycle must hand on without a fault, then faults
# and ends: after a fault the run is in Python for good)
OPS = st.sampled_from(
    ["next"] * 30
    + ["dup", "gap", "held", "badtag", "old", "late"] * 3
    + ["jump", "nan", "end", "watchdog", "fault", "big", "exit"]
)


def datagrams(ops, values, bench_auth: Auth | None, nonce_auth: Auth | None):
    """The datagrams of a stream (the same bytes for both runs)."""
    mp = P.MeasurementPacker(1)
    seq, out = -1, []
    for op, v in zip(ops, values, strict=True):
        status, s = 0, seq + 1
        y = float(np.sin(s * 0.01)) + v
        if op == "dup":
            s = max(seq, 0)
        elif op == "old":
            s = max(seq - 3, 0)
        elif op == "gap":
            s = seq + 3
        elif op == "jump":
            s = seq + 200  # beyond the 0.1 s window
        elif op == "nan":
            y = float("nan")
        elif op == "big":
            y = 40.0 * v  # far outside the funnel when v is not small
        elif op == "exit":
            y = 6.0 if v >= 0 else -6.0  # |e| >= psi(t) ~ 5.3
        else:
            status = {
                "end": P.MEAS_END,
                "watchdog": P.MEAS_WATCHDOG,
                "fault": P.MEAS_FAULT,
                "held": P.MEAS_HELD,
            }.get(op, 0)
        data = bytes(mp.pack(s, s * DT, [y], [0.25 * v], status))
        if bench_auth is not None:
            data = bytes(bench_auth.seal(bytearray(data)))
            if op == "badtag":
                data = data[:-1] + bytes([data[-1] ^ 1])
        if op not in ("dup", "old", "badtag", "jump", "late") and s > seq:
            seq = s
        # and the request it answers (self-clocked): "late" answers one the loop gave up
        want = seq + 1 if op in ("dup", "old") else seq + 2 if op == "late" else s
        out.append((data, want))
    return out


def drive(run, ep, data) -> int:
    """Feed the datagrams until the run ends; the number handled. Self-clocked, each one
    answers a request (of its own seq, or of the next one for a stale datagram)."""
    for k, (d, want) in enumerate(data):
        recv = 10**9 + k * 10**6
        if run.opts.self_clocked:
            run.want, run.start = want, recv - 700
            if run.fast is not None:
                run.fast.request(want, run.start)
        ep.buf[: len(d)] = d
        run.handle(len(d), recv)
        if run.end is not None:
            return k + 1
    return len(data)


def outcome(run, ep, log):
    if run.fast is not None:
        run.fast.pull()
    log.flush()
    parts = sorted(log.log_dir.glob("part-*.npy"))
    rows = np.concatenate([np.load(p) for p in parts]) if parts else np.zeros((0, 1))
    clock = [log.index["rt.compute_end_ns"], log.index["rt.send_ns"]]
    rows = np.delete(rows, clock, axis=1) if len(rows) else rows
    events = [(e.t, e.kind, e.message, e.values) for e in log.events + run.safety.events]
    counts = {**run.safety.counts, **run.counts}
    if run.auth is not None:
        counts["bad_tag"] = run.auth.bad_tag
    ffw = run.ctrl.feedforward
    ffw_state = (ffw.steps_done, ffw.t) if ffw is not None else None
    state = (run.ctrl._x.tolist(), ffw_state, run.ctrl._first)
    return ep.sent, rows, events, counts, run.end, run.safety.fault, state, run.safety.last_seq


def compare(
    tmp_path, ops, values, *, on_boundary="saturate", kind="fused", auth=False, ctypes=False, **kw
):
    key = os.urandom(32) if auth else None
    a, b = controllers(on_boundary, kind)
    res = []
    for ctrl, fast in ((a, True), (b, False)):
        opts = LoopOptions(fast_path=fast, key=key, **kw)
        run, ep, log, bench = make_run(tmp_path / f"run{fast}", ctrl, opts, key)
        assert (run.fast is not None) == fast
        if fast and ctypes:  # the C cycle called through ctypes (without the C API)
            run.fast = FastCycle(run, (_library()[0], None), ctrl.c_step())
            assert type(run.fast.call) is not type(len)
        data = datagrams(ops, values, bench, run.auth)
        drive(run, ep, data)
        res.append(outcome(run, ep, log))
        if fast:
            cycles = run.fast.cycles
    fa, py = res
    assert fa[0] == py[0]  # every datagram sent, byte for byte
    np.testing.assert_array_equal(fa[1], py[1])  # every log row (NaN = NaN)
    assert fa[2:] == py[2:]  # events, counters, end, fault, controller state, last seq
    return cycles, fa


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    ops=st.lists(OPS, min_size=10, max_size=80),
    kind=st.sampled_from(["fused", "feedback"]),
    self_clocked=st.booleans(),
    data=st.data(),
    u_max=st.sampled_from([float("inf"), 0.2, 0.17, 1.0]),
    du_max=st.sampled_from([float("inf"), 20.0, 200.0]),
    on_fault=st.sampled_from(["hold", "zero", "stop"]),
    auth=st.booleans(),
)
def test_fast_path_equals_python_path(
    tmp_path_factory, ops, kind, self_clocked, data, u_max, du_max, on_fault, auth
):
    values = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=len(ops), max_size=len(ops)))
    compare(
        tmp_path_factory.mktemp("fp"),
        ops,
        values,
        kind=kind,
        auth=auth,
        self_clocked=self_clocked,
        u_max=u_max,
        du_max=du_max,
        on_fault=on_fault,
        hold_max=0.01,
    )


@pytest.mark.parametrize("kind", ["fused", "feedback", "fused, via ctypes"])
@pytest.mark.parametrize("auth", [False, True])
@pytest.mark.parametrize("on_boundary", ["saturate", "raise"])
def test_a_run_mostly_in_c_with_clips_rate_limits_and_a_funnel_exit(
    tmp_path, auth, on_boundary, kind
):
    """A designed stream: nominal samples that saturate and hit the rate limit (flags in
    the commands built in C), a duplicate, an older one, a gap, a HELD bit and (with
    authentication) a bad tag, all handed to Python, then a funnel exit."""
    ops = ["next"] * 12 + ["dup", "old", "gap", "held", "badtag"] + ["next"] * 20
    ops += ["exit", "next"]
    vals = ([0.0, 0.3, -0.3, 0.9, -0.9, 0.0] * 7)[: len(ops)]
    cycles, (sent, _, events, counts, _, fault, *_) = compare(
        tmp_path,
        ops,
        vals,
        on_boundary=on_boundary,
        kind=kind.split(",")[0],
        ctypes="ctypes" in kind,
        auth=auth,
        u_max=0.2,
        du_max=60.0,
        on_fault="hold",
        hold_max=0.05,
    )
    assert cycles >= 25  # most of the stream went through C
    flags = [P.parse_command(s, 32, 1, np.zeros(1)) for s in sent]
    bits = [f for _, f in flags if f is not None]
    assert any(f & P.CMD_SATURATED for f in bits) and any(f & P.CMD_RATE_LIMITED for f in bits)
    assert (
        counts["saturated"] > 0 and counts["rate_limited"] > 0 and counts["stale"] == 2 + (not auth)
    )
    assert counts["skipped"] == 2 and counts["bench_held"] == 1
    assert counts.get("bad_tag", 1) == 1  # (unauthenticated: taken, its seq then repeated)
    assert fault == "left_funnel" and [e[1] for e in events][:1] == ["left_funnel"]
    assert bits[-1] & P.CMD_HOLD


def test_the_summary_says_which_path_ran(tmp_path):
    a, _ = controllers("saturate")
    for fast, word in ((True, "C fast path"), (False, "Python (fast path off)")):
        run, *_ = make_run(tmp_path / str(fast), a, LoopOptions(fast_path=fast), None)
        assert make_fast_cycle(run)[1] == word


def test_a_controller_without_a_compiled_step_runs_in_python(tmp_path):
    from tests.rt.test_safety import Scripted

    ctrl = Scripted()
    ep = Recorder()
    names, _ = _columns(ctrl)
    log = ChunkLog(tmp_path, names, chunk=7, background=False)
    run = _Run(ep, ctrl, DT, N, LoopOptions(), log)
    assert run.fast is None and run.cycle_path == "Python (the controller has no compiled step)"


def test_the_cycle_is_a_builtin_function_that_checks_its_arguments(tmp_path):
    """The C cycle is entered as a builtin function (no ctypes call per cycle); bad
    arguments raise TypeError, never reach C."""
    a, _ = controllers("saturate")
    run, *_ = make_run(tmp_path, a, LoopOptions(), None)
    call = run.fast.call
    assert type(call) is type(len)  # builtin_function_or_method
    with pytest.raises(TypeError):
        call(1, 2, 3)
    with pytest.raises(TypeError):
        call("48", 0, 0, 0)
    assert call(48, 0, 0, 0) == -1  # nothing handled yet: the Python path's turn
