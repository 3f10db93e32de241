"""The safety layer, without sockets: every limit, policy, sequence rule and flag.

Each test fails when its feature is disabled (checked by disabling each once; the
mutation script ``tests/mutants.py`` keeps doing so). A scripted controller stands in
for the real one: its output, its logged signals and the exception it raises are set per
sample, so every expected command is known in closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.controller import NonFiniteOutput
from servofunnel.core.feedback import FunnelViolation
from servofunnel.core.feedback.higher_order import ErrorVariableViolation
from servofunnel.core.feedforward import NewtonFailure
from servofunnel.rt import protocol as P
from servofunnel.rt.safety import SafetyLayer, SafetyOptions
from servofunnel.rt.transport import RTRunError

DT = 1e-3


class Feedforward:
    """Counts its steps; an online feedforward by the core's ``Feedforward`` protocol."""

    m = 1
    dt = DT
    last_iterations = 0

    def __init__(self):
        self.steps = 0

    @property
    def t(self):
        return self.steps * DT

    def reset(self, t0=None):  # pragma: no cover - only its presence matters
        self.steps = 0

    def solve(self, t_end):  # pragma: no cover - only its presence matters
        raise AssertionError

    def step(self, t=None):
        self.steps += 1


class Scripted:
    """u = gain * (r - y) with r = 1, unless ``out`` or ``raises`` say otherwise."""

    m = 1

    def __init__(self, gain=1.0, psi=10.0):
        self.gain, self.psi = gain, psi
        self.out: dict[int, float] = {}
        self.raises: dict[int, Exception] = {}
        self.feedforward = Feedforward()
        self._last = {"e": np.zeros(1), "psi": np.array([psi]), "outside": np.zeros(1)}
        self.calls = 0

    @property
    def last(self):
        return self._last

    def step(self, t, y):
        self.calls += 1
        k = round(t / DT)
        self.feedforward.step()
        e = float(y[0]) - 1.0
        self._last["e"][0] = e
        self._last["outside"][0] = 1.0 if abs(e) >= self.psi else 0.0
        if k in self.raises:
            raise self.raises[k]
        return np.array([self.out.get(k, -self.gain * e)])


def layer(ctrl=None, **kw):
    return SafetyLayer(ctrl or Scripted(), DT, SafetyOptions(**kw))


def y(v):
    return np.array([float(v)])


def test_u_max_clips_both_signs_and_flags():
    c = Scripted()
    c.out = {0: 5.0, 1: -7.0, 2: 1.5}
    s = layer(c, u_max=2.0)
    assert s.step(0, y(0)) == P.CMD_SATURATED and s.u[0] == 2.0
    assert s.step(1, y(0)) == P.CMD_SATURATED and s.u[0] == -2.0
    assert s.step(2, y(0)) == 0 and s.u[0] == 1.5
    assert s.counts["saturated"] == 2


@given(u=st.floats(-1e6, 1e6), u_max=st.floats(1e-3, 1e3))
@settings(max_examples=100, deadline=None)
def test_command_never_exceeds_u_max(u, u_max):
    c = Scripted()
    c.out = {0: u}
    s = layer(c, u_max=u_max)
    flags = s.step(0, y(0))
    assert abs(s.u[0]) <= u_max
    assert bool(flags & P.CMD_SATURATED) == (abs(u) > u_max)


def test_du_max_limits_the_step_and_scales_with_skipped_samples():
    c = Scripted()
    c.out = {0: 0.0, 1: 1.0, 2: 1.0, 10: -1.0}
    s = layer(c, du_max=10.0)  # 0.01 per sample
    assert s.step(0, y(0)) == 0 and s.u[0] == 0.0
    assert s.step(1, y(0)) == P.CMD_RATE_LIMITED and s.u[0] == pytest.approx(0.01)
    assert s.step(2, y(0)) == P.CMD_RATE_LIMITED and s.u[0] == pytest.approx(0.02)
    # 7 samples skipped: eight periods since the last command -> 0.08
    assert s.step(10, y(0)) == P.CMD_RATE_LIMITED and s.u[0] == pytest.approx(0.02 - 0.08)
    assert s.counts["rate_limited"] == 3


@pytest.mark.parametrize(
    ("policy", "flags", "u"),
    [
        ("hold", P.CMD_HOLD, 0.5),
        ("zero", P.CMD_ZERO, 0.0),
        ("stop", P.CMD_STOP | P.CMD_ZERO, 0.0),
    ],
)
def test_each_fault_policy(policy, flags, u):
    c = Scripted()
    c.out = {0: 0.5}
    s = layer(c, on_fault=policy, hold_max=1.0)
    assert s.step(0, y(0)) == 0
    assert s.step(1, y(math.nan)) == flags and s.u[0] == u
    assert s.fault == "nonfinite" and s.stop == (policy == "stop")
    assert [e.kind for e in s.events] == ["nonfinite"] and policy in s.events[0].message


def test_hold_is_bounded_by_hold_max():
    c = Scripted()
    c.out = dict.fromkeys(range(100), 0.5)
    s = layer(c, on_fault="hold", hold_max=0.01)  # ten samples
    s.step(0, y(0))
    s.step(1, y(math.nan))
    for k in range(2, 11):
        assert s.step(k, y(0)) == P.CMD_HOLD and not s.stop
    assert s.step(11, y(0)) == P.CMD_STOP | P.CMD_ZERO and s.stop and s.u[0] == 0.0
    ev = s.events[-1]
    assert ev.kind == "hold_expired" and ev.t == pytest.approx(0.011) and "nonfinite" in ev.message


def test_signals_during_a_hold_are_the_true_ones_and_a_later_exit_is_an_event():
    c = Scripted(psi=2.0)
    s = layer(c, on_fault="hold", hold_max=1.0)
    s.step(0, y(1.0))
    s.step(1, y(math.nan))
    assert not s.computed  # the loop logs NaN for the controller's signals here
    for k, v in ((2, 1.5), (3, 2.5)):
        assert s.step(k, y(v)) == P.CMD_HOLD
        assert s.computed and c.last["e"][0] == v - 1.0  # not frozen at the fault
    s.step(4, y(3.5))  # |e| = 2.5 >= psi: the funnel is left during the hold
    assert [e.kind for e in s.events] == ["nonfinite", "left_funnel"]


def test_outside_flag_is_a_fault():
    c = Scripted(psi=0.5)
    s = layer(c)
    assert s.step(0, y(1.0)) == 0
    assert s.step(1, y(2.0)) == P.CMD_STOP | P.CMD_ZERO
    assert s.fault == "left_funnel" and s.events[0].values["psi"] == 0.5


@pytest.mark.parametrize(
    ("exc", "kind"),
    [
        (FunnelViolation(0.001, np.array([1.0]), 0.5), "left_funnel"),
        (ErrorVariableViolation(0.001, np.array([1.0]), 0.5, [1.0]), "left_funnel"),
        (NewtonFailure(0.001, DT, 10, 1.0, 1e-10, 10, "singular Jacobian"), "newton_failed"),
        (NonFiniteOutput("u = [nan]", 0.001), "nonfinite"),
    ],
)
def test_controller_exceptions_are_faults_by_type(exc, kind):
    c = Scripted()
    c.raises = {1: exc}
    s = layer(c, on_fault="zero", hold_max=1.0)
    s.step(0, y(1.0))
    assert s.step(1, y(1.0)) == P.CMD_ZERO and s.fault == kind


def test_other_exceptions_propagate():
    c = Scripted()
    c.raises = {0: KeyError("a bug")}
    with pytest.raises(KeyError):
        layer(c).step(0, y(0))


def test_nonfinite_controller_output_is_a_fault():
    c = Scripted()
    c.out = {1: math.inf}
    s = layer(c, on_fault="zero")
    s.step(0, y(1))
    assert s.step(1, y(1)) == P.CMD_ZERO and s.fault == "nonfinite"


def test_duplicate_and_out_of_order_measurements_get_no_reply():
    c = Scripted()
    s = layer(c)
    assert s.step(5, y(1)) is not None
    assert s.step(5, y(1)) is None and s.step(3, y(1)) is None
    assert s.counts["stale"] == 2 and s.counts["handled"] == 1 and c.calls == 1


def test_skipped_samples_advance_the_feedforward():
    c = Scripted()
    s = layer(c)
    s.step(0, y(1))
    s.step(5, y(1))
    assert s.counts["skipped"] == 4 and c.feedforward.steps == 2 + 4


def test_a_nonfinite_measurement_steps_the_feedforward_over_it():
    """The controller is not stepped on a NaN measurement, so the online feedforward is,
    as over a skipped sample: the next sample is at the feedforward's own time (a fused
    controller would otherwise refuse it, its time off the solver's grid)."""
    c = Scripted()
    s = layer(c, on_fault="hold")
    for k in range(3):
        s.step(k, y(1))
    assert s.step(3, y(float("nan"))) == P.CMD_HOLD and c.calls == 3
    assert c.feedforward.steps == 4 and s.fault == "nonfinite"
    s.step(4, y(1))
    assert c.feedforward.steps == 5 and c.calls == 4


def test_a_seq_jump_is_refused_without_stepping_the_feedforward():
    c = Scripted()
    s = layer(c, on_fault="hold", seq_window=0.1)  # 100 samples
    for k in range(2001):
        s.step(k, y(1))
    steps = c.feedforward.steps
    assert s.step(100_000, y(1)) == P.CMD_HOLD
    assert s.fault == "seq_jump" and s.last_seq == 2000 and c.feedforward.steps == steps
    assert s.events[0].values == {"seq": 100_000, "last_seq": 2000}
    assert s.step(2100, y(1)) == P.CMD_HOLD and c.feedforward.steps == steps + 100  # 99 + 1


def test_options_are_checked_with_their_names():
    for kw, name in (
        ({"u_max": 0.0}, "--u-max"),
        ({"du_max": -1.0}, "--du-max"),
        ({"on_fault": "pray"}, "--on-fault"),
        ({"hold_max": math.inf}, "--hold-max"),
        ({"seq_window": 0.0}, "--seq-window"),
    ):
        with pytest.raises(RTRunError, match=name):
            layer(**kw)


def test_bench_drains_its_socket_before_judging_the_watchdog(tmp_path):
    """A command that waited in the socket while the bench was busy (here: 1 s, ten times
    the watchdog) counts: the bench applies it and does not trip."""
    import select
    import socket
    import time

    from servofunnel.rt.log import ChunkLog
    from servofunnel.rt.server import _Bench
    from servofunnel.rt.transport import Endpoint

    class Model:
        m, n = 1, 1

    class Twin:
        model, dt = Model, DT

        def __init__(self):
            self.truth = {}

        def apply(self, u):
            self.u = float(u[0])

        def measure(self):
            return np.zeros(1)

    ep = Endpoint(("127.0.0.1", 0))
    ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctrl.bind(("127.0.0.1", 0))
    cols = {"seq": 1, "held": 8, "watchdog": 9, "rt.start_ns": 10, "rt.send_ns": 11}
    cols["rt.cmd_recv_ns"] = 12
    for j, name in enumerate(("y", "y_true", "tau", "q", "v", "u"), start=2):
        cols[name] = slice(j, j + 1)
    log = ChunkLog(tmp_path / "b", [f"c{i}" if i else "t" for i in range(13)], chunk=10)
    b = _Bench(Twin(), log, cols, ep, 1 / DT)
    b.client = ctrl.getsockname()
    ep.set_peer(b.client)
    b.measure(0, time.perf_counter_ns())  # measurement 0 sent: the watchdog runs
    ctrl.sendto(bytes(P.CommandPacker(1).pack(0, [0.5])), ep.address)
    assert select.select([ep.sock], [], [], 10)[0]  # the command waits in the bench's socket
    now = time.perf_counter_ns()
    # measurement 0 left 1 s ago and nothing was read since, as if the bench had stalled
    b.last_valid = b.unanswered = now - 1_000_000_000
    assert b.at_deadline(1, now, wd_ns=100_000_000) is False
    assert not b.tripped and b.counts["accepted"] == 1 and b.twin.u == 0.5
    ep.close()
    ctrl.close()
