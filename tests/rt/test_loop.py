"""The controller loop against the bench written from the specification (``spec_bench``):
the cases of the protocol review (STOP, status bits and END, reply port, polled start,
polled reply rules, mismatch refusals), the sequence window and the bounded hold.

The loop runs in this process and the bench in a thread, at 500 Hz. Only counts, statuses,
events and logged values are asserted, never timing; where a sample can be late on a
loaded machine, the assertion allows it (a skipped or held sample) and says so.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from servofunnel.rt.loop import LoopOptions, run_controller
from servofunnel.rt.setup import RealtimeSetup
from servofunnel.sim.status import exit_code
from tests.rt import spec_bench
from tests.rt.test_safety import Feedforward

RATE = 500.0
DT = 1 / RATE


class PControl:
    """u = -(y - 1) on the bench's integrator; a wide funnel psi = 10."""

    m = 1

    def __init__(self):
        self.feedforward = Feedforward()
        self._last = {
            "e": np.zeros(1),
            "y_ref": np.ones(1),
            "psi": np.full(1, 10.0),
            "outside": np.zeros(1),
        }

    def reset(self, t0=0.0, dt=None):
        self.feedforward.steps = 0

    @property
    def last(self):
        return self._last

    def step(self, t, y):
        self.feedforward.step()
        e = float(y[0]) - 1.0
        self._last["e"][0] = e
        self._last["outside"][0] = float(abs(e) >= 10.0)
        return np.array([-e])


def run(tmp_path, bench, duration=0.5, **kw):
    opts = LoopOptions(timeout=kw.pop("timeout", 1.0), connect_timeout=5.0, **kw)
    ctrl = PControl()
    try:
        res, report = run_controller(
            ctrl,
            RATE,
            duration,
            ("127.0.0.1", bench.port),
            tmp_path / "ctrl",
            opts=opts,
            setup=RealtimeSetup(fifo=None, freeze_gc=False),
        )
    finally:
        bench.halt = True
        bench.join(5)
    return res, report, ctrl


def kinds(res):
    return [e.kind for e in res.events]


@pytest.mark.parametrize("reply_port", [False, True], ids=["same-port", "other-port"])
def test_bench_clocked_run_and_stop(tmp_path, reply_port):
    """Case 1 (STOP for an answered sample ends the bench's run) and case 3 (a bench that
    replies from another port than it listens on)."""
    b = spec_bench.start(rate=RATE, reply_port=reply_port)
    res, report, _ = run(tmp_path, b)
    n = round(0.5 * RATE) + 1
    c = res.meta["counters"]
    assert res.status == "ok", report
    assert c["handled"] + c["skipped"] == n and c["foreign"] == 0
    assert b.status == "stop" and b.counts["stop"] >= 1  # not the watchdog
    # every input the bench applied was sent by the controller for that sample (or held)
    sent = dict(zip(res.seq.astype(int), res.u))
    for k, u in b.applied.items():
        assert u[0] == sent.get(k, u[0]) or u[0] == b.applied.get(k - 1, [0.0])[0]


def test_self_clocked_against_a_bench_that_waits_for_request_0(tmp_path):
    """Case 4: the polled bench sends nothing before request 0."""
    b = spec_bench.start(rate=RATE, polled=True)
    res, report, _ = run(tmp_path, b, self_clocked=True)
    assert res.status == "ok", report
    assert res.meta["counters"]["handled"] > 0.5 * (0.5 * RATE)  # load may skip samples
    assert np.array_equal(res.t, res.seq * DT)
    assert b.status == "stop"


def test_a_reply_with_another_seq_than_requested_is_not_used(tmp_path):
    """Case 5: a polled bench answering request j with measurement j + 1000."""
    b = spec_bench.start(rate=RATE, polled=True, seq_ahead=1000, watchdog=10.0)
    res, _, _ = run(tmp_path, b, self_clocked=True, timeout=0.2)
    c = res.meta["counters"]
    assert c["handled"] == 0 and c["future"] > 0
    assert res.status == "bench_timeout" and len(res) == 0


@pytest.mark.parametrize("end_after", [0, 50])
def test_an_early_end_is_never_ok(tmp_path, end_after):
    """Case 2: END before the last sample (also after 0 samples)."""
    b = spec_bench.start(rate=RATE, end_after=end_after)
    res, report, _ = run(tmp_path, b)
    assert res.status == "ended_early" and exit_code(res.status) == 1, report
    ev = res.events[-1]
    assert ev.kind == "ended_early" and ev.values == {"samples": end_after, "planned": 251}
    assert len(res) <= end_after


@pytest.mark.parametrize("bits", [spec_bench.WATCHDOG, spec_bench.FAULT], ids=["watchdog", "fault"])
def test_bench_watchdog_or_fault_bit_ends_the_run(tmp_path, bits):
    """Case 2: the status bits are acted on."""
    b = spec_bench.start(rate=RATE, status_at={30: bits})
    res, report, _ = run(tmp_path, b)
    assert res.status == "bench_fault", report
    assert kinds(res) == ["bench_fault"] and res.events[0].values["seq"] == 30
    assert len(res) <= 30 and b.status == "stop"


def test_held_bits_are_counted(tmp_path):
    b = spec_bench.start(rate=RATE, status_at={10: spec_bench.HELD, 20: spec_bench.HELD})
    res, _, _ = run(tmp_path, b, duration=0.2)
    assert res.meta["counters"]["bench_held"] >= 2 and res.status == "ok"


@pytest.mark.parametrize(
    ("kw", "word"), [({"rate": 400.0}, "rate"), ({"versions": (3, 4)}, "version"), ({"m": 2}, "m")]
)
def test_mismatches_are_refused_with_the_reason(tmp_path, kw, word):
    """Case 7: rate, version and m mismatches get an error reply, named in the event."""
    b = spec_bench.start(**{"rate": RATE, **kw})
    res, _, _ = run(tmp_path, b)
    assert res.status == "bench_refused" and len(res) == 0
    assert f"({word})" in res.events[0].message


def test_a_seq_jump_is_refused_and_the_feedforward_not_stepped(tmp_path):
    b = spec_bench.start(rate=RATE, seq_jump=(100, 98_000))
    res, report, ctrl = run(tmp_path, b, duration=1.0)
    assert res.status == "seq_jump", report
    assert res.meta["counters"]["seq_jump"] >= 1
    assert ctrl.feedforward.steps < 200  # not 98,000
    assert res.seq.max() < 100


def test_hold_is_bounded_and_the_log_keeps_the_true_signals(tmp_path):
    """A NaN measurement at sample 100 under ``hold``: the run stops 25 samples later
    (hold_max 0.05 s) with status ``nonfinite``; the log has NaN for the controller's
    signals at the fault and the true, changing error afterwards (not frozen)."""
    b = spec_bench.start(rate=RATE, y_at={100: math.nan})
    res, report, _ = run(tmp_path, b, duration=1.0, on_fault="hold", hold_max=0.05)
    assert res.status == "nonfinite", report
    assert kinds(res)[:2] == ["nonfinite", "hold_expired"]
    k = res.seq.astype(int)
    assert k.max() <= 125
    i = int(np.flatnonzero(k == 100)[0]) if 100 in k else None
    if i is not None:  # the NaN sample itself may have been lost on a loaded machine
        assert math.isnan(res.e[i]) and res.flags[i] == 1  # CMD_HOLD
    hold = (k > 100) & (k < 125)
    after = res.e[hold]
    assert np.all(np.isfinite(after)) and len(np.unique(after)) > 1
    assert np.all(res.flags[hold] == 1) and np.all(res.u[hold] == res.u[k < 100][-1])
    assert np.all(res.flags[k >= 125] == 6) and np.all(res.u[k >= 125] == 0.0)  # STOP | ZERO


def test_bench_silence_is_a_timeout(tmp_path):
    b = spec_bench.start(rate=RATE)
    threading.Timer(0.3, lambda: setattr(b, "mute", True)).start()
    res, _, _ = run(tmp_path, b, duration=5.0, timeout=0.2)
    assert res.status == "bench_timeout" and kinds(res) == ["bench_timeout"]
