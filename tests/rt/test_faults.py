"""Fault tests: a fault-injecting UDP proxy between ``rt`` and ``bench serve``; a killed
controller; a bench that goes silent. Only counts, flags and logic are asserted."""

from __future__ import annotations

import os
import random
import select
import signal
import socket
import threading
import time

import numpy as np

from servofunnel.rt.log import load_log
from tests.rt.rt_procs import start_bench, start_rt
from tests.rt.test_processes import rows, wait_for


class Proxy(threading.Thread):
    """Forward datagrams between a controller and a bench, injecting faults.

    Per datagram and direction, with probability ``p`` each: drop it, duplicate it, hold
    it back and send it after the next one (reorder), or send a malformed copy first
    (truncated). ``silence_after``: stop forwarding bench -> controller after that many s.
    """

    def __init__(self, bench_port, p=0.0, silence_after=None, seed=1):
        super().__init__(daemon=True)
        self.bench = ("127.0.0.1", bench_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.p, self.silence_after, self.rng = p, silence_after, random.Random(seed)
        self.counts = {
            d: dict(drop=0, dup=0, reorder=0, malformed=0) for d in ("to_ctrl", "to_bench")
        }
        self.ctrl = None
        self.held = {"to_ctrl": None, "to_bench": None}
        self.stop = False
        self.t0 = None

    def _out(self, direction, data):
        if direction == "to_bench":
            self.up.sendto(data, self.bench)
        elif self.ctrl is not None:
            self.sock.sendto(data, self.ctrl)

    def _forward(self, direction, data):
        c = self.counts[direction]
        held = self.held[direction]
        r = self.rng.random()
        if r < self.p:
            c["drop"] += 1
        elif r < 2 * self.p:
            c["dup"] += 1
            self._out(direction, data)
            self._out(direction, data)
        elif r < 3 * self.p and held is None:
            c["reorder"] += 1
            self.held[direction] = data
            return
        elif r < 4 * self.p:
            c["malformed"] += 1
            self._out(direction, data[:-3])
            self._out(direction, data)
        else:
            self._out(direction, data)
        if held is not None:
            self._out(direction, held)
            self.held[direction] = None

    def run(self):
        while not self.stop:
            ready = select.select([self.sock, self.up], [], [], 0.05)[0]
            for s in ready:
                data, addr = s.recvfrom(2048)
                if s is self.sock:
                    self.ctrl = addr
                    self.t0 = self.t0 or time.monotonic()
                    self._forward("to_bench", data)
                else:
                    if (
                        self.silence_after is not None
                        and self.t0 is not None
                        and time.monotonic() - self.t0 > self.silence_after
                    ):
                        continue
                    self._forward("to_ctrl", data)


def test_dropped_duplicated_reordered_malformed(tmp_path):
    bench, port = start_bench(tmp_path / "bench", "--duration", "2", "--watchdog", "0.5")
    proxy = Proxy(port, p=0.01)
    proxy.start()
    ctrl = start_rt(tmp_path / "ctrl", proxy.port, "--duration", "2")
    out_c, _ = ctrl.communicate(timeout=60)
    out_b, _ = bench.communicate(timeout=60)
    proxy.stop = True
    assert ctrl.returncode == 0, out_c
    assert bench.returncode == 0, out_b
    c, b = load_log(tmp_path / "ctrl"), load_log(tmp_path / "bench")
    cc, bc = c.meta["counters"], b.meta["counters"]
    tc, tb = proxy.counts["to_ctrl"], proxy.counts["to_bench"]
    assert min(tc.values()) > 0 and min(tb.values()) > 0  # every fault was injected
    # malformed datagrams are ignored and counted, exactly
    assert cc["malformed"] == tc["malformed"]
    assert bc["malformed"] == tb["malformed"]
    # duplicates and reordered (overtaken) measurements are dropped as stale
    assert tc["dup"] <= cc["stale"] <= tc["dup"] + tc["reorder"]
    # samples are handled in strictly increasing order on the t_k grid
    assert np.all(np.diff(c.seq) > 0) and np.array_equal(c.t, c.seq * 1e-3)
    # the bench never used a command twice nor one from another sample
    assert bc["duplicate"] >= tb["dup"]
    assert c.status == "ok" and not np.any(c.outside)


def test_controller_killed_bench_trips_and_log_readable(tmp_path):
    bench, port = start_bench(
        tmp_path / "bench", "--duration", "10", "--watchdog", "0.1", "--after-trip", "0.2"
    )
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", "10", "--chunk", "200")
    # event-driven: wait until the controller's log holds two chunks (no fixed sleep)
    wait_for(lambda: rows(tmp_path / "ctrl") >= 400, what="two chunks of the controller's log")
    os.kill(ctrl.pid, signal.SIGKILL)
    ctrl.wait()
    out_b, _ = bench.communicate(timeout=30)
    assert bench.returncode == 1, out_b
    b = load_log(tmp_path / "bench")
    assert b.status == "watchdog", out_b
    ev = next(e for e in b.events if e.kind == "watchdog")
    assert "no valid command" in ev.message
    k_trip = round(ev.t * 1000)
    assert np.all(b.u[k_trip:] == 0.0) and np.all(b.watchdog[k_trip:] == 1.0)
    assert len(b) - k_trip <= 0.2 * 1000 + 2  # the run ended after --after-trip
    c = load_log(tmp_path / "ctrl")  # killed: read from its chunks
    assert c.status == "incomplete" and len(c) > 0 and len(c) % 200 == 0
    assert np.array_equal(c.t, c.seq * 1e-3)
    from servofunnel.experiments.build import show_run

    assert "status: running (incomplete" in show_run(tmp_path / "ctrl")


def test_bench_stops_sending_controller_exits_cleanly(tmp_path):
    bench, port = start_bench(
        tmp_path / "bench", "--duration", "10", "--watchdog", "0.2", "--after-trip", "0"
    )
    proxy = Proxy(port, silence_after=1.0)
    proxy.start()
    ctrl = start_rt(tmp_path / "ctrl", proxy.port, "--duration", "10", "--timeout", "0.3")
    out_c, _ = ctrl.communicate(timeout=60)
    bench.communicate(timeout=30)
    proxy.stop = True
    assert ctrl.returncode == 1, out_c
    assert "bench_timeout" in out_c
    c = load_log(tmp_path / "ctrl")
    assert c.status == "bench_timeout" and len(c) > 100
    assert (tmp_path / "ctrl" / "_COMPLETE").exists()


def _pause(pid, seconds):
    """Stop a process for ``seconds`` (SIGSTOP, SIGCONT): a scheduler stall, made on demand."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def test_a_stalled_bench_does_not_trip_its_watchdog_on_the_controller(tmp_path):
    # the bench's process is stopped for 3x its watchdog while the controller answers
    # every measurement it was sent: the bench's own lateness is not the controller's
    # silence (it counted as such before the watchdog ran from unanswered measurements)
    # (0.4 s and 1.2 s: a loaded test machine can stall the controller itself for 0.1 s;
    # the controller's own timeout is raised above the stall)
    bench, port = start_bench(tmp_path / "bench", "--duration", "3", "--watchdog", "0.4")
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", "3", "--timeout", "5")
    wait_for(lambda: rows(tmp_path / "bench") >= 1, what="the bench's first log chunk")
    _pause(bench.pid, 1.2)
    out_b, _ = bench.communicate(timeout=60)
    out_c, _ = ctrl.communicate(timeout=60)
    b = load_log(tmp_path / "bench")
    assert not [e for e in b.events if e.kind == "watchdog"], out_b
    assert bench.returncode == 0 and b.status == "ok", out_b
    assert np.all(b.watchdog == 0.0) and len(b) == 3001
    assert ctrl.returncode == 0, out_c


def test_a_stalled_controller_trips_the_bench_watchdog(tmp_path):
    bench, port = start_bench(
        tmp_path / "bench", "--duration", "5", "--watchdog", "0.1", "--after-trip", "0.2"
    )
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", "5")
    wait_for(lambda: rows(tmp_path / "ctrl") >= 1, what="the controller's first log chunk")
    _pause(ctrl.pid, 0.3)
    out_b, _ = bench.communicate(timeout=60)
    ctrl.communicate(timeout=60)
    b = load_log(tmp_path / "bench")
    assert bench.returncode == 1 and b.status == "watchdog", out_b
    ev = next(e for e in b.events if e.kind == "watchdog")
    assert ev.values["silent_s"] > 0.1 and "no valid command" in ev.message
    k_trip = round(ev.t * 1000)
    assert np.all(b.u[k_trip:] == 0.0) and np.all(b.watchdog[k_trip:] == 1.0)
